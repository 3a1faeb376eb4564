"""Verification verdicts, codes, the report files, the committed reports, the CLI."""
import csv
import json
import re

import numpy as np
import pytest

from edopt import load_problem
from edopt.cli import main
from edopt.report.figdata import FLOORS
from edopt.report.numbers import SIGNIFICANT, data_digits
from edopt.report.verification import FIGURES, write_report
from edopt.verify.verification import CHECKS
from edopt.pipeline import verify_problem

from conftest import PAPER, ROOT

EXPECTED = {  # verdicts for every shipped paper case
    "case1": True, "case1-printed": False, "case1-fastest": True, "case2": False, "case2-redesign": True,
    "case3": False, "case3-redesign": True, "case4": True, "case4-printed": False,
    "case2-redesign-R": False, "case3-redesign-R": True, "case1-printed-pin-all": False,
    "case3-pin-all": False,
}


@pytest.fixture(scope="module")
def verifications():
    return {c: verify_problem(load_problem(PAPER / f"{c}.toml")) for c in EXPECTED}


def test_verdicts_of_every_paper_case(verifications):
    for case, ok in EXPECTED.items():
        assert verifications[case].passed is ok, case


def test_passing_cases_pass_comfortably(verifications):
    for case in ("case1", "case2-redesign", "case3-redesign", "case4"):
        for s in verifications[case].segments:
            assert s.check("VF01").value < 1e-9 and s.check("VF03").value < 1e-5
            assert s.check("VF08").value < 60.0


def _steady_mc(v, seg):
    """λ_F at rest with the plan's Ω for this segment's prices: (I + B − (𝒜∘Ω)/ρ)λ = B Wρ
    (eqs. (lam1), (ci)); an independent linear solve, not the simulation."""
    p, sp_ = v.problem, v.plan.segments[seg]
    A = p.A.toarray() * sp_.omega.weights.toarray() / sp_.omega.rho
    B = np.diag(p.pinned.astype(float))
    return np.linalg.solve(np.eye(p.m) + B - A, B @ sp_.target_prices)


def test_case2_fails_the_right_checks_with_the_right_numbers(verifications):
    v = verifications["case2"]
    assert v.segments[0].passed
    s1 = v.segments[1]
    failed = {c.code for c in s1.checks if not c.passed}
    assert {"VF01", "VF02", "VF03", "VF05", "VF06", "VF09", "VF10", "VF14"} <= failed
    assert "VF04" not in failed and "VF07" not in failed  # balance and χ still converge
    lam = _steady_mc(v, 1)
    gamma = v.segments[1].optimum.gamma
    np.testing.assert_allclose(s1.check("VF01").value, np.max(np.abs(lam - gamma)), atol=1e-9)
    np.testing.assert_allclose(lam[4], 1.048, atol=5e-4)  # SG5: Case 1's direction × 0.262
    # containment: SG5's MC above the highest price 0.6 $/kWh by exactly λ_SG5 − 0.6
    np.testing.assert_allclose(s1.check("VF14").value, lam.max() - 0.6, atol=1e-9)
    assert s1.check("VF14").where == "SG5 (above max ρ = 0.6 $/kWh)"
    s, c = v.worst()
    assert c.code == "VF05" and s.index == 1 and c.value > 290


def test_containment_holds_wherever_the_weights_fit(verifications):
    for case in ("case1", "case2-redesign", "case3", "case4", "case1-printed"):
        for s in verifications[case].segments:
            assert s.check("VF14").value == 0.0 and s.check("VF14").passed, case


def test_containment_check_detects_an_mc_below_the_lowest_price():
    """VF14 on a hand-made state: one MC 0.05 below min ρ."""
    from types import SimpleNamespace
    from edopt.verify.checks import CHECKS as REG
    p = load_problem(PAPER / "case1.toml")
    lam = np.full(p.n, 0.3)
    lam[5] = 0.1 - 0.05
    x = np.concatenate([lam, np.zeros(p.n + p.m + p.mu)])
    seg = p.segments[0]
    ctx = SimpleNamespace(problem=p, segment=seg, state=lambda: (lam, None, None, None, None),
                          run=SimpleNamespace(state_end=x))
    value, ok, where = REG["VF14"].fn(ctx, 1e-6)
    np.testing.assert_allclose(value, 0.05, atol=1e-15)
    assert not ok and where == f"{p.subgrid_names[p.dg_subgrid[5]]} (below min ρ = 0.1 $/kWh)"


def test_case3_fails_only_the_ug_allocation(verifications):
    v = verifications["case3"]
    for s in v.segments[1:]:
        failed = {c.code for c in s.checks if not c.passed}
        assert failed == {"VF05", "VF06", "VF08", "VF10"}


def test_broken_design_fails_the_right_check():
    """Weights of the max-min objective are fine; weights for another target are not:
    here Case 1 with Case 4's second-period Ω supplied explicitly."""
    text = (PAPER / "case1.toml").read_text()
    from edopt.design.weights import design_weights
    om = design_weights(load_problem(PAPER / "case4.toml"), t=500).omega.weights.toarray()
    rows = ",\n".join("[" + ", ".join(repr(float(x)) for x in r) + "]" for r in om)
    bad = text.replace('objective = "min-norm"  # eq. (opti1), solved by eq. (Wm)',
                       f"omega = [\n{rows}\n]")
    from edopt import parse_problem
    import tomllib
    v = verify_problem(parse_problem(tomllib.loads(bad)))
    s = v.segments[0]
    assert not v.passed and not s.check("VF09").passed and not s.check("VF01").passed
    assert s.check("VF09").where == "target is not the Perron vector"
    assert s.check("VF04").passed  # the balance still holds: the failure is the price


def test_tolerance_override_and_ignore():
    p = load_problem(PAPER / "case3.toml")
    v = verify_problem(p, ignore=["VF05", "ug_optimum", "VF08", "R_certificate"])
    assert v.passed and {"VF05", "VF06", "VF08", "VF10"} == set(v.ignored)
    v = verify_problem(load_problem(PAPER / "case1.toml"), tolerances={"mc_consensus": 0.0})
    assert not v.segments[0].check("VF01").passed


def test_report_files(tmp_path, verifications):
    out = write_report(verifications["case2"], tmp_path / "r")
    data = json.loads((out / "verification.json").read_text())
    assert data["passed"] is False and len(data["segments"]) == 3
    seg = data["segments"][1]
    assert {"t_start", "t_end", "checks"} <= set(seg)
    assert [c["code"] for c in seg["checks"]] == list(CHECKS)
    assert {"code", "name", "value", "tolerance", "passed"} <= set(seg["checks"][0])
    html = (out / "report.html").read_text()
    assert "<img" in html and "src='data:image/png;base64," in html  # self-contained
    assert not re.search(r"src=['\"](?!data:)", html)
    for cap in FIGURES.values():
        assert cap.split(") ")[1].split(" [")[0] in html
    md = (out / "report.md").read_text()
    assert md.splitlines()[2].startswith("**FAILED")
    for key in FIGURES:
        assert (out / f"{key}.png").stat().st_size > 5000
        assert f"]({key}.png)" in md
    assert "Verdict: the claim does not hold in this run." in md
    assert md.count("| Ω (edopt) |") == 1  # the identical Ω of a `fixed` case shown once
    assert "Ω and R are the matrices of [0, 400) s above (unchanged)." in md
    assert "The paper's counterpart: Fig. 10(a)." in md and "Fig. 11(c)" in md


LIMITS_EXPECTED = {"case1-pmax60": True, "case1-pmin30": True, "case1-coupled": False,
                   "case1-limited": True, "case2-limited": False, "case3-limited": False,
                   "case4-limited": True}
PLUG_EXPECTED = {f"case1-{k}-{r}": r != "naive" for k in ("sg8", "sg9")  # issue 28
                 for r in ("redesign", "local", "naive")}


_IMAGE = re.compile(r"data:image/[a-z+]+;base64,[A-Za-z0-9+/=]+")


def _same_number(a: float, b: float, digits: int = SIGNIFICANT) -> bool:
    """Equal at ``digits`` significant digits, allowing one unit in the last digit (a value
    on a rounding boundary)."""
    if a == b or not (np.isfinite(a) and np.isfinite(b)):
        return a == b or (np.isnan(a) and np.isnan(b))
    unit = 10.0 ** (np.floor(np.log10(max(abs(a), abs(b)))) - (digits - 1))
    return abs(a - b) <= unit * (1 + 1e-9)


def _cell(x: str):
    try:
        return float(x)
    except ValueError:
        return x


def _same_data(a, b) -> bool:
    """JSON values (or CSV cells) equal as data: strings and structure exactly, numbers at
    the written precision (:func:`_same_number`)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same_data(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same_data(x, y) for x, y in zip(a, b))
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return _same_number(float(a), float(b))
    return a == b


def _valid_image(path) -> bool:
    from PIL import Image
    with Image.open(path) as im:
        im.verify()
    return True


def assert_same_artefact(new, old, rel):
    """The freshness rule: .md as text; .json and .csv as data at the written precision;
    .html as text with its embedded images masked; .png/.svg/.pdf exist and are valid
    images (their pixels depend on matplotlib and FreeType, not compared)."""
    ext = rel.suffix
    if ext in (".png", ".svg", ".pdf"):
        assert new.stat().st_size > 0 and old.stat().st_size > 0, rel
        if ext == ".png":
            assert _valid_image(new), rel
        elif ext == ".svg":
            assert new.read_text().lstrip().startswith(("<?xml", "<svg")), rel
    elif ext == ".html":
        assert _IMAGE.sub("data:image", new.read_text()) == _IMAGE.sub("data:image", old.read_text()), rel
    elif ext == ".json":
        assert _same_data(json.loads(new.read_text()), json.loads(old.read_text())), rel
    elif ext == ".csv":
        rows = [list(csv.reader(f.read_text().splitlines())) for f in (new, old)]
        assert rows[0][:1] == rows[1][:1], rel  # the header: names and units
        floor = FLOORS.get(rel.stem)  # a figure's values near its floor have fewer digits
        assert len(rows[0]) == len(rows[1]), rel
        for ra, rb in zip(*rows):
            assert len(ra) == len(rb), rel
            for k, (a, b) in enumerate(zip(ra, rb)):
                a, b = _cell(a), _cell(b)
                if isinstance(a, float) and isinstance(b, float):
                    digits = data_digits(max(abs(a), abs(b)), floor if k else None)
                    assert _same_number(a, b, digits), (rel, ra[0], k, a, b)
                else:
                    assert a == b, (rel, ra[0], k, a, b)
    else:
        assert new.read_text() == old.read_text(), rel


def test_freshness_rule_known_answers(tmp_path):
    assert _same_number(0.123457, 0.123458) and not _same_number(0.123457, 0.123459)
    assert _same_number(1.0e-10, 1.0e-10) and not _same_number(1.0, 1.1)
    assert _same_data({"a": [1.23457e-05, "< 1e-09"]}, {"a": [1.23458e-05, "< 1e-09"]})
    assert not _same_data({"a": ["< 1e-09"]}, {"a": [1e-09]})
    a, b = tmp_path / "a.html", tmp_path / "b.html"
    a.write_text("<img src='data:image/png;base64,iVBORw=='> 1.23")
    b.write_text("<img src='data:image/png;base64,AAAA+/=='> 1.23")
    assert_same_artefact(a, b, a.relative_to(tmp_path))


@pytest.mark.parametrize("folder, expected", [("paper", EXPECTED), ("limits", LIMITS_EXPECTED),
                                              ("plug", PLUG_EXPECTED)])
def test_committed_reports_regenerate(tmp_path, monkeypatch, figures_drawn_once, folder, expected):
    """reports/X is what `edopt report problems/X --out reports/X` writes (run from the
    repository root, as the README says, since the index names the files by the paths
    given): the same files, compared by :func:`assert_same_artefact` — text and data at
    the precision they are written at, images only for being valid (each figure drawn
    once per format, :func:`figures_drawn_once`)."""
    monkeypatch.chdir(ROOT)
    assert main(["report", f"problems/{folder}", "--out", str(tmp_path)]) == 1
    committed = ROOT / "reports" / folder
    new = sorted(f.relative_to(tmp_path) for f in tmp_path.rglob("*") if f.is_file())
    old = sorted(f.relative_to(committed) for f in committed.rglob("*") if f.is_file())
    assert new == old
    for rel in new:
        assert_same_artefact(tmp_path / rel, committed / rel, rel)
    for case, ok in expected.items():
        assert json.loads((committed / case / "verification.json").read_text())["passed"] is ok
        for key in FIGURES:
            assert (committed / case / f"{key}.csv").exists()
    index = (tmp_path / "index.html").read_text()
    assert index.count("report.html'") == len(expected)


def test_verify_cli_exit_statuses(tmp_path, capsys):
    assert main(["verify", str(PAPER / "case1.toml")]) == 0
    assert "PASSED" in capsys.readouterr().out
    assert main(["verify", str(PAPER / "case2.toml"), "--json"]) == 1
    assert json.loads(capsys.readouterr().out)["passed"] is False
    assert main(["verify", str(PAPER / "case3.toml"), "--ignore", "VF05", "--ignore", "VF06",
                 "--ignore", "VF08", "--ignore", "VF10", "--out", str(tmp_path / "v")]) == 0
    assert (tmp_path / "v" / "report.html").exists()
    assert main(["verify", str(PAPER / "case1.toml"), "--tol", "bogus=1"]) == 2
    assert "unknown check 'bogus'" in capsys.readouterr().err
    assert main(["verify", str(tmp_path / "nope.toml")]) == 2


def test_report_keeps_same_stem_problems_apart(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    for d in (a, b):
        (d / "case1.toml").write_text((PAPER / "case1.toml").read_text())
    assert main(["report", str(a), str(b), "--out", str(tmp_path / "out")]) == 0
    assert (tmp_path / "out" / "a-case1" / "verification.json").exists()
    assert (tmp_path / "out" / "b-case1" / "verification.json").exists()
    index = (tmp_path / "out" / "index.md").read_text()
    assert "(a-case1/report.md)" in index and "(b-case1/report.md)" in index


def test_precision_rule_known_answers():
    from edopt.report.numbers import data_text, round_json, value_text
    assert data_text(0.123456789) == "0.123457"
    assert data_text(3e-13, 1e-12) == "< 1e-12" and data_text(0.0, 1e-12) == "< 1e-12"
    assert data_text(-2e-12, 1e-7) == "< 1e-07" and data_text(2e-7, 1e-7) == "2e-07"
    assert value_text(3e-13, 1e-9) == "< 1e-12" and value_text(0.0, 1e-9) == "< 1e-12"
    assert value_text(4.2168953e-05, 1e-6, "$/kWh") == "4.22e-05 $/kWh"
    assert round_json({"v": [0.123456789, 1], "s": "x"}) == {"v": [0.123457, 1], "s": "x"}
    # near its floor a value has no digit finer than floor/100: 1.25062e-10 over 1e-10 has
    # its hundredths digit at 1e-12, three significant digits; two decades up, five
    assert data_text(1.25062e-10, 1e-10) == "1.25e-10" and data_text(1.25062e-8, 1e-10) == "1.2506e-08"
    assert data_text(-7.77777e-7, 1e-7) == "-7.78e-07" and data_text(123.456789, 1e-7) == "123.457"
    assert data_text(9.996e-10, 1e-10) == "1e-09" and data_text(1.25062e-10) == "1.25062e-10"


def test_tie_rule_known_answers():
    from edopt.verify.checks import TIE_RTOL, argmax_first
    # case1-printed at t = 1200 s: SG4's four DGs share one MC error to ~5e-9 of it
    e = np.array([4.2168953258925335e-05, 4.216895335407145e-05, 4.2168953448440405e-05,
                  4.216895330699799e-05, 2.9e-05])
    assert argmax_first(e) == 0
    assert argmax_first([1.0, 1.0 + 10 * TIE_RTOL]) == 1  # beyond the tolerance: the largest
    assert argmax_first([2e-7, 2e-7 + 5e-11], atol=1e-10) == 0  # within the noise floor
    assert argmax_first([np.nan, 1.0]) == 1 and argmax_first([]) == 0
    assert argmax_first([np.inf, 1.0, np.inf]) == 0
