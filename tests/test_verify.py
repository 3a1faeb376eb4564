"""Verification verdicts, codes, the report files, the committed reports, the CLI."""
import json
import re

import numpy as np
import pytest

from edopt import load_problem
from edopt.cli import main
from edopt.report.verification import FIGURES, write_report
from edopt.verify.verification import CHECKS
from edopt.pipeline import verify_problem

from conftest import PAPER, ROOT

EXPECTED = {  # verdicts for every shipped paper case
    "case1": True, "case1-printed": False, "case1-fastest": True, "case2": False, "case2-redesign": True,
    "case3": False, "case3-redesign": True, "case4": True, "case4-printed": False,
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


@pytest.mark.parametrize("folder, expected", [("paper", EXPECTED), ("limits", LIMITS_EXPECTED)])
def test_committed_reports_regenerate_byte_for_byte(tmp_path, monkeypatch, folder, expected):
    """reports/X is exactly what `edopt report problems/X --out reports/X` writes: every
    .md, .json, .html and .png file, byte for byte (run from the repository root, as the
    README says, since the index names the files by the paths given)."""
    monkeypatch.chdir(ROOT)
    assert main(["report", f"problems/{folder}", "--out", str(tmp_path)]) == 1
    committed = ROOT / "reports" / folder
    new = sorted(f.relative_to(tmp_path) for f in tmp_path.rglob("*") if f.is_file())
    old = sorted(f.relative_to(committed) for f in committed.rglob("*") if f.is_file())
    assert new == old
    for rel in new:
        assert (tmp_path / rel).read_bytes() == (committed / rel).read_bytes(), rel
    for case, ok in expected.items():
        assert json.loads((committed / case / "verification.json").read_text())["passed"] is ok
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
