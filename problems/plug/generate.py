"""Write the plug-and-play variants of the paper's Case 1 (run from anywhere).

    python problems/plug/generate.py

``case1-sg8-<rule>``: paper Case 1 (problems/paper/case1.toml) where SG8 leaves the scheme
at 400 s (it trips off with its DGs and loads) and rejoins at 800 s.  ``case1-sg9-<rule>``:
Case 1 where a new subgrid SG9 (four DGs as every Case 1 subgrid, W row [0.4, 0.4, 0.2],
links SG9 <- SG3 and SG2 <- SG9, not pinned) joins at 600 s.  ``<rule>`` is the weight
rule at the events (``redesign``: central, on the graph in force; ``local``: only the rows
of the subgrids adjacent to the change re-solve eq. (sle)) with the ``conserve`` hand-over,
or ``naive``: redesign with the ``naive`` hand-over (no estimator correction at a join).

One link is added to Case 1's 𝒜, SG4 <- SG6, the relay around SG8 (6 -> 8 -> 4): without
it SG4 hears only SG8 and SG6 is heard only by SG8, so SG8's leave would disconnect 𝒜
(`edopt validate` rejects that with code plug.disconnected).  All of this is edopt's
choice, NOT in the paper (it has no plug-and-play).  See docs/how-to/plug.md.
"""
import importlib.util
from pathlib import Path

HERE = Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("paper_generate", HERE.parent / "paper" / "generate.py")
paper = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(paper)

ME = "problems/plug/generate.py"
RULES = {"redesign": ("redesign", "conserve"), "local": ("local", "conserve"),
         "naive": ("redesign", "naive")}
BYPASS = '["SG4", "SG6"]'
SG9 = ('{ name = "SG9", flexible = "SG9.DG1", topology = "complete", '
       'W = [0.4, 0.4, 0.2], pinned = false, links = [["SG9", "SG3"], ["SG2", "SG9"]], dg = ['
       + ", ".join(f'{{ name = "SG9.DG{i + 1}", alpha = {paper.ALPHA[i]}, beta = {paper.BETA[i]}, '
                   f'load = {paper.LOADS[i]} }}' for i in range(4)) + "] }")


def _with_bypass(text):
    key = "flexible_edges = ["
    assert key in text
    return text.replace(key, key + BYPASS + ", ", 1).replace(
        "# [receiver, sender]: row i, column j of A with a_ij = 1",
        "# [receiver, sender]: row i, column j of A with a_ij = 1; SG4 <- SG6 added (edopt's\n"
        "# choice): the relay around SG8, so that SG8's leave keeps 𝒜 strongly connected")


def text(kind, rule):
    weights, handover = RULES[rule]
    ho = f'handover = "{handover}"'
    w = f'weights = "{weights}"'
    if kind == "sg8":
        title = f"Case 1 with SG8 leaving at 400 s and rejoining at 800 s, rule {rule!r}"
        evs = [["time = 400.0", 'subgrid_leave = "SG8"', w, ho],
               ["time = 800.0", 'subgrid_join = "SG8"', w, ho]]
    else:
        title = f"Case 1 with a new subgrid SG9 joining at 600 s, rule {rule!r}"
        evs = [["time = 600.0", f"subgrid_join = {SG9}", w, ho]]
    return _with_bypass(paper.case(f"plug-case1-{kind}-{rule}", title, title, evs, generator=ME))


def main():
    for kind in ("sg8", "sg9"):
        for rule in RULES:
            path = HERE / f"case1-{kind}-{rule}.toml"
            path.write_text(text(kind, rule))
            print("wrote", path)


if __name__ == "__main__":
    main()
