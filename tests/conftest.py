from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "problems" / "paper"
ALL_PROBLEMS = sorted((ROOT / "problems").rglob("*.toml"))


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
