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
