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
