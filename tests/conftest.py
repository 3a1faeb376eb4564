import os
from pathlib import Path

import pytest
from hypothesis import settings

# Hypothesis profiles.  `ci` (the default) is deterministic: derandomized examples, no
# example database, so every run of the suite tests the same inputs and a failure
# reproduces anywhere.  `dev` draws fresh examples and replays local failures from the
# database; `explore` draws many more where a test does not fix its own max_examples.
# Choose one with HYPOTHESIS_PROFILE=dev|explore.  A test's own @settings(max_examples=...)
# keeps its count in every profile (those tests are costly); the profile decides the rest.
settings.register_profile("ci", derandomize=True, database=None, max_examples=25,
                          deadline=None, print_blob=True)
settings.register_profile("dev", max_examples=25, deadline=None, print_blob=True)
settings.register_profile("explore", max_examples=500, deadline=None, print_blob=True)
HYPOTHESIS_PROFILE = os.environ.get("HYPOTHESIS_PROFILE", "ci")
if HYPOTHESIS_PROFILE not in ("ci", "dev", "explore"):
    raise pytest.UsageError(f"HYPOTHESIS_PROFILE={HYPOTHESIS_PROFILE!r}: choose ci (default), "
                            "dev or explore")
settings.load_profile(HYPOTHESIS_PROFILE)

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "problems" / "paper"
# every problem file; the sweep specs of problems/sweeps/ are not problems (edopt.studies.sweep)
ALL_PROBLEMS = sorted(f for f in (ROOT / "problems").rglob("*.toml") if f.parent.name != "sweeps")


@pytest.fixture
def case1_text() -> str:
    return (PAPER / "case1.toml").read_text()


@pytest.fixture
def write(tmp_path):
    """Write a TOML text to a temporary file and return its path."""
    def _write(text: str, name: str = "p.toml") -> Path:
        path = tmp_path / name
        path.write_text(text)
        return path
    return _write


def assert_generator_output_matches(script: Path, tmp_path: Path, monkeypatch) -> None:
    """Run a problems/*/generate.py into tmp_path and compare with the shipped files."""
    import importlib.util
    spec = importlib.util.spec_from_file_location(f"gen_{script.parent.name}", script)
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    monkeypatch.setattr(gen, "HERE", tmp_path)
    gen.main()
    written = sorted(tmp_path.glob("*.toml"))
    assert written
    for f in written:
        assert f.read_text() == (script.parent / f.name).read_text(), f.name


@pytest.fixture
def figures_drawn_once(monkeypatch):
    """Reports draw each figure (key, format) for real once per test and reuse its bytes.

    The freshness rule compares figures only for being valid images (their pixels depend
    on matplotlib and FreeType), and each figure's numbers are in its CSV, compared as
    data; drawing the same seven figures for thirteen cases tests nothing that drawing
    them once does, and it was most of the committed-report regenerations' time.
    """
    import edopt.report.verification as verification

    real, drawn = verification.render, {}

    def render(data, fmt="png"):
        todo = {k: d for k, d in data.items() if (k, fmt) not in drawn}
        for k, img in real(todo, fmt).items() if todo else ():
            drawn[k, fmt] = img
        return {k: drawn[k, fmt] for k in data}

    monkeypatch.setattr(verification, "render", render)
    return drawn
