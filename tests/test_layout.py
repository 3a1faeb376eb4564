"""The package layout is the pipeline: imports only point left in the stage order.

Parses every module of ``edopt/`` (lazy imports inside functions included), resolves relative
imports, and asserts (1) no import from a stage to a later one, (2) no import circle between
modules, (3) no private name imported across modules, (4) no module over the size limit.
"""
import ast
from pathlib import Path

import networkx as nx
ROOT = Path(__file__).resolve().parents[1] / "edopt"
# the stage order; the base modules (errors, paper, util) may be imported by any stage
STAGES = ("model", "optimum", "design", "run", "verify", "pipeline", "report", "studies", "cli")
BASE = ("errors", "paper", "util")
MAX_LINES = 600
# what the layout move left to its seam commits; each entry goes when its seam lands
KNOWN_CYCLES = []
KNOWN_PRIVATE = set()
KNOWN_LONG = set()


def _modules() -> dict[str, Path]:
    out = {}
    for f in ROOT.rglob("*.py"):
        parts = list(f.relative_to(ROOT.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = f
    return out


def _imports(name: str, path: Path):
    """(imported module, imported names) pairs of one module, relative imports resolved."""
    is_pkg = path.name == "__init__.py"
    pkg = name.split(".") if is_pkg else name.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg[: len(pkg) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.split(".")[0] == "edopt":
                yield mod, [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "edopt":
                    yield a.name, []


def _resolve(mod: str, names, modules) -> list[str]:
    """Modules an import statement reaches: ``from edopt.run import simulate`` may name a
    submodule ``edopt.run.continuous`` or a name of ``edopt.run``."""
    return [f"{mod}.{n}" if f"{mod}.{n}" in modules else mod for n in names] or [mod]


def _stage(mod: str) -> int | None:
    parts = mod.split(".")
    if len(parts) < 2 or parts[1] in BASE or parts[1] == "__main__":
        return None
    return STAGES.index(parts[1]) if parts[1] in STAGES else None


def _graph():
    modules = _modules()
    g = nx.DiGraph()
    g.add_nodes_from(modules)
    for name, path in modules.items():
        for mod, names in _imports(name, path):
            for target in _resolve(mod, names, modules):
                if target != name and not name.startswith(target + "."):  # a package's own parent
                    if g.has_edge(name, target):
                        g.edges[name, target]["names"] += names
                    else:
                        g.add_edge(name, target, names=list(names))
    return modules, g


def test_every_module_has_a_known_stage_or_is_a_base_module():
    modules = _modules()
    top = {m.split(".")[1] for m in modules if m.count(".") >= 1}
    assert top <= set(STAGES) | set(BASE) | {"__main__"}, top - set(STAGES) - set(BASE)


def test_no_import_points_to_a_later_stage():
    _, g = _graph()
    bad = []
    for a, b in g.edges:
        sa, sb = _stage(a), _stage(b)
        if a.count(".") == 0 or a == "edopt.__main__":  # the public API and the entry point
            continue
        if _stage(b) is not None and (sa is None or sb > sa):
            bad.append(f"{a} -> {b}")
    assert not bad, bad


def test_no_import_circles():
    _, g = _graph()
    # a package importing its own submodules is not a circle (its __init__ re-exports them)
    h = nx.DiGraph((a, b) for a, b in g.edges if not b.startswith(a + "."))
    cycles = list(nx.simple_cycles(h))
    assert {frozenset(c) for c in cycles} == {frozenset(c) for c in KNOWN_CYCLES}, cycles


def test_no_private_name_imported_across_modules():
    _, g = _graph()
    bad = {f"{a} imports {n} from {b}" for a, b, d in g.edges(data=True)
           for n in d["names"] if n.startswith("_") and not n.startswith("__")}
    assert bad == KNOWN_PRIVATE, sorted(bad ^ KNOWN_PRIVATE)


def test_no_module_over_the_size_limit():
    long = {m: n for m, p in _modules().items() if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert set(long) <= KNOWN_LONG, long
