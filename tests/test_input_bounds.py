"""Inputs the loader accepted but the numerics could not honour (issue 25, items 3, 7, 9):
magnitudes outside the sound range, events closer than a segment can be judged, a UTF-8
byte-order mark; and a duplicate UG name (item 1) is an error row, not a traceback."""
from pathlib import Path

import numpy as np
import pytest

from edopt import ProblemError, load_problem
from edopt.cli import main
from edopt.model.rules import EVENT_GAP_REL, MAGNITUDE_RANGE

CASE1 = Path(__file__).resolve().parents[1] / "problems" / "paper" / "case1.toml"
CASE3 = CASE1.with_name("case3.toml")


def _write(tmp_path, text, name="p.toml", encoding="utf-8"):
    f = tmp_path / name
    f.write_text(text, encoding=encoding)
    return f


def test_byte_order_mark_is_not_content(tmp_path):
    f = _write(tmp_path, CASE1.read_text(), encoding="utf-8-sig")
    assert f.read_bytes()[:3] == b"\xef\xbb\xbf"
    assert load_problem(f).m == load_problem(CASE1).m == 8


@pytest.mark.parametrize("old,new,field,worst", [
    ("load = 40.0", "load = 1e300", "load", "1e+300"),
    ("alpha = 0.004", "alpha = 1e-300", "alpha", "1e-300"),
    ("horizon = 1200.0", "horizon = 1e13", "horizon", "1e+13"),
])
def test_magnitudes_outside_the_sound_range_are_named(tmp_path, old, new, field, worst):
    text = CASE1.read_text()
    assert old in text
    with pytest.raises(ProblemError) as info:
        load_problem(_write(tmp_path, text.replace(old, new, 1)))
    rec = [r for r in info.value.records if r.code == "value.range"]
    assert [r.field for r in rec] == [field]
    lo, hi = MAGNITUDE_RANGE
    assert f"outside [{lo:g}, {hi:g}] in magnitude, e.g. {worst}" in rec[0].message
    assert "rescale the units" in rec[0].message


def test_events_closer_than_a_judgeable_segment(tmp_path, capsys):
    text = CASE3.read_text()
    assert "time = 800.0" in text
    bad = _write(tmp_path, text.replace("time = 800.0", "time = 400.000000001"))
    with pytest.raises(ProblemError) as info:
        load_problem(bad)
    rec = [r for r in info.value.records if r.code == "event.gap"]
    assert len(rec) == 1 and rec[0].field == "event[1].time"
    assert f"segments must last at least {EVENT_GAP_REL:g} of the horizon (0.0012 s)" in rec[0].message
    assert main(["validate", str(bad)]) == 2
    assert "event.gap" not in capsys.readouterr().err  # codes are data; the message is printed
    ok = _write(tmp_path, text.replace("time = 800.0", "time = 400.01"), "ok.toml")
    assert len(load_problem(ok).segments) == 3


def test_duplicate_utility_grid_name_is_an_error_not_a_traceback(tmp_path, capsys):
    text = CASE1.read_text()
    i = text.index('name = "UG2"')
    bad = _write(tmp_path, text[:i] + 'name = "UG1"' + text[i + len('name = "UG2"'):])
    assert main(["validate", str(bad)]) == 2
    err = capsys.readouterr()
    assert "utility_grid name 'UG1': duplicate name" in err.out + err.err
    assert "Traceback" not in err.out + err.err


@pytest.mark.parametrize("where,reason", [("afile", "exists and is not a directory"),
                                          ("afile/sub", "Not a directory")])
def test_sweep_out_that_cannot_be_written_is_exit_2_before_any_work(tmp_path, capsys, where, reason):
    (tmp_path / "afile").write_text("keep me")
    spec = Path(__file__).resolve().parents[1] / "problems" / "sweeps" / "tiny.toml"
    out = tmp_path / where
    assert main(["sweep", str(spec), "--out", str(out), "--executor", "serial", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"edopt: error: --out: cannot write {out}: {reason}" in err and "Traceback" not in err
    assert (tmp_path / "afile").read_text() == "keep me" and sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_a_single_input_error_is_one_line_and_several_one_line_each(tmp_path, capsys):
    assert main(["solve", str(CASE1), "--at", "nan"]) == 2
    assert capsys.readouterr().err == "edopt: error: time t = nan is outside [0, horizon = 1200.0]\n"
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "r")]) == 2
    assert capsys.readouterr().err == f"edopt: error: {tmp_path}: no problem files (*.toml) found\n"
    text = CASE1.read_text().replace("K1 = 1.0", "K1 = -1.0").replace("K2 = 1.0", "K2 = -1.0")
    assert main(["solve", str(_write(tmp_path, text))]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 2 and all(ln.startswith("edopt: error: ") for ln in lines)
    assert "K1: must be a finite number > 0, found -1.0" in lines[0]


def test_report_keeps_the_other_files_when_one_has_a_duplicate_ug_name(tmp_path, capsys):
    text = CASE1.read_text()
    i = text.index('name = "UG2"')
    bad = _write(tmp_path, text[:i] + 'name = "UG1"' + text[i + len('name = "UG2"'):], "dup.toml")
    out = tmp_path / "r"
    assert main(["report", str(CASE1), str(bad), "--out", str(out), "-q"]) == 2
    assert "Traceback" not in capsys.readouterr().err
    assert (out / "case1" / "report.md").read_text().splitlines()[2].startswith("**PASSED")
    index = (out / "index.md").read_text()
    assert "**INVALID**" in index and "utility_grid name 'UG1': duplicate name" in index


def test_a_lower_limit_of_plus_inf_or_an_upper_of_minus_inf_is_refused():
    """The schema refuses them in a file; a Problem built in code (replace) is checked too:
    with p_min = +inf the analytic route's P was inf and its residuals claimed 0, and a
    pm_min of +inf counted as no coupled limit (found by review)."""
    from dataclasses import replace
    from edopt import ProblemError
    from edopt.model.synth import random_problem
    p = random_problem(2, dgs=2, mu=2, seed=1)
    cases = {"p_min": (dict(p_min=np.full(p.n, np.inf), p_max=np.full(p.n, np.inf)), "dg 'S0.G0'"),
             "p_max": (dict(p_max=np.r_[1.0, -np.inf, 1.0, 1.0], p_min=np.r_[0.0, -np.inf, 0.0, 0.0]),
                       "dg 'S0.G1'"),
             "pm_min": (dict(pm_min=np.full(p.m, np.inf), pm_max=np.full(p.m, np.inf)), "subgrid 'S0'"),
             "ug_max": (dict(ug_max=np.full(p.mu, -np.inf), ug_min=np.full(p.mu, -np.inf)), "utility_grid")}
    for name, (kw, field) in cases.items():
        with pytest.raises(ProblemError) as e:
            replace(p, initial=None, **kw)
        issues = [i for i in e.value.records if i.code == "limits.infinite"]
        assert issues and issues[0].field.startswith(field) and name in issues[0].message, name
