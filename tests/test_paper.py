"""The paper as printed: its printed matrices run as printed, the rounding bounds that
separate rounding from structure, the errata, and the report artefacts (formats, ties)."""
import json
import tomllib

import numpy as np
import pytest

from edopt import load_problem, parse_problem
from edopt.cli import main
from edopt.paper import R_WT1, WT1, WT2, WT3, paper_case, perron_ratio
from edopt.design.plan import plan
from edopt.report.index import write_index
from edopt.report.verification import write_report
from edopt.run.continuous import simulate
from edopt.verify.rounding import rounding_bounds
from edopt.verify.verification import Check, SegmentVerification, Verification, verify

from conftest import PAPER, ROOT


def _run(p):
    pl = plan(p)
    return verify(pl, simulate(p, pl))


@pytest.fixture(scope="module")
def printed1():
    return _run(load_problem(PAPER / "case1-printed.toml"))


@pytest.fixture(scope="module")
def printed4():
    return _run(load_problem(PAPER / "case4-printed.toml"))


def test_paper_cases_are_limit_free_and_printed_files_carry_the_printed_matrices():
    for f in sorted(PAPER.glob("*.toml")):
        p = load_problem(f)
        assert not p.has_dg_limits and not p.has_coupled_limits, f.name
    p4 = load_problem(PAPER / "case4-printed.toml")
    pl = plan(p4, ground_truth=False)
    for s, om in zip(pl.segments, (WT1, WT2, WT3), strict=True):
        np.testing.assert_array_equal(s.omega.weights.toarray(), om)
        np.testing.assert_array_equal(s.R.weights.toarray(), R_WT1)  # kept throughout
        assert s.omega.method == "given"


def test_printed_R_fixes_the_ratio_3_5_2():
    G = load_problem(PAPER / "case1.toml").G.toarray()
    np.testing.assert_allclose(perron_ratio(R_WT1, G), [3, 5, 2], atol=1e-4)


def _with_omega(text: str, om: np.ndarray) -> str:
    rows = ",\n".join("[" + ", ".join(repr(float(x)) for x in r) + "]" for r in om)
    return text.replace('objective = "min-norm"  # eq. (opti1), solved by eq. (Wm)',
                        f"omega = [\n{rows}\n]")


def test_rounding_bound_is_attained_by_the_worst_rounding():
    """Ω* + δ on every edge (the worst sign for a nonnegative F⁻¹ and 𝒜v): the simulated MC
    error equals the bound δ·‖F⁻¹𝒜v‖∞/ρ(𝒜) and the certificate residual its bound."""
    base = load_problem(PAPER / "case1.toml")
    exact = plan(base, ground_truth=False).segments[0].omega.weights.toarray()
    delta = 0.5e-4
    worst = exact + delta * base.A.toarray()
    v = _run(parse_problem(tomllib.loads(_with_omega((PAPER / "case1.toml").read_text(), worst))))
    b = rounding_bounds(v.problem, v.plan.segments[0])
    s = v.segments[0]
    np.testing.assert_allclose(s.check("VF01").value, b.mc, rtol=1e-6, atol=0)
    np.testing.assert_allclose(s.check("VF09").value, b.omega_residual, rtol=1e-9, atol=0)
    np.testing.assert_allclose(s.check("VF03").value, b.pm, rtol=1e-6, atol=0)
    # R is edopt's exact design here: the UG outputs move only through P_M
    assert s.check("VF06").value <= b.ug * (1 + 1e-6)


def test_random_rounding_stays_within_the_bounds():
    base = load_problem(PAPER / "case1.toml")
    exact = plan(base, ground_truth=False).segments[0].omega.weights.toarray()
    rng = np.random.default_rng(7)
    dom = rng.uniform(-0.5e-4, 0.5e-4, exact.shape) * base.A.toarray()
    v = _run(parse_problem(tomllib.loads(_with_omega((PAPER / "case1.toml").read_text(), exact + dom))))
    b = rounding_bounds(v.problem, v.plan.segments[0])
    s = v.segments[0]
    for code in ("VF01", "VF02", "VF03", "VF05", "VF06", "VF09"):
        assert s.check(code).value <= b.bound(code), code
    assert s.check("VF01").value > 1e-7  # a real deviation, not noise


def test_case1_printed_separates_rounding_from_structure(printed1):
    s = printed1.segments[0]
    b = rounding_bounds(printed1.problem, printed1.plan.segments[0])
    # Ω of (Wt1) is its Lemma design rounded: within every bound
    for code in ("VF01", "VF02", "VF03", "VF09"):
        assert not s.check(code).passed and s.check(code).value <= b.bound(code), code
    # the printed R is not: its residual is 1e4 × what rounding explains
    assert s.check("VF10").value > 1e3 * b.R_residual
    assert s.check("VF06").value > 500 and s.check("VF06").value > 100 * b.ug
    # the documented way to accept rounding: --tol with the bounds; the rest still fails
    tol = {c: float(f"{b.bound(c):.2g}") * 1.01 for c in ("VF01", "VF02", "VF03", "VF09")}
    v = verify(printed1.plan, printed1.trajectory, tolerances=tol)
    assert {c.code for _, c in v.failures} == {"VF05", "VF06", "VF08", "VF10"}


def test_case4_printed_wt2_is_beyond_rounding(printed4):
    segs = printed4.plan.segments
    b = [rounding_bounds(printed4.problem, s) for s in segs]
    assert printed4.rounding == tuple(b)  # verify carries them; the report only reads them
    assert segs[0].cert_omega.residual <= b[0].omega_residual  # (Wt1): rounding
    assert segs[2].cert_omega.residual <= b[2].omega_residual  # (Wt3): rounding
    assert segs[1].cert_omega.residual > 2 * b[1].omega_residual  # (Wt2): not


def test_printed_reports_say_which_deviation_is_rounding(tmp_path, printed4):
    out = write_report(printed4, tmp_path / "r")
    md = (out / "report.md").read_text()
    assert "### Rounding level or structural" in md
    row = next(r for r in md.splitlines() if r.startswith("| [400, 800) s | VF09 |"))
    assert "**structural**" in row
    row = next(r for r in md.splitlines() if r.startswith("| [800, 1200) s | VF09 |"))
    assert "| rounding level |" in row
    # an MC error within its bound under the non-rounded (Wt2) is not called rounding
    row = next(r for r in md.splitlines() if r.startswith("| [400, 800) s | VF01 |"))
    assert "**structural**" in row and "VF09" in row
    data = json.loads((out / "verification.json").read_text())
    assert len(data["rounding_bounds"]) == 3 and data["rounding_bounds"][1]["decimals"] == 4


def test_every_paper_case_has_a_claim_and_the_paper_figure_numbers():
    for f in sorted(PAPER.glob("*.toml")):
        c = paper_case(load_problem(f).name)
        assert c is not None and c.claim.startswith("“") and c.ran, f.name
        n = int(f.stem[4])
        assert c.figures == (f"Fig. {6 + 2 * n}", f"Fig. {7 + 2 * n}"), f.name  # Figs. 8–15


def test_errata_with_their_evidence(tmp_path):
    names = ("case1", "case1-printed", "case2", "case4", "case4-printed")
    entries = [(f"problems/paper/{c}.toml", _run(load_problem(PAPER / f"{c}.toml")), c) for c in names]
    write_index(entries, tmp_path)
    md = (tmp_path / "index.md").read_text()
    errata = md.split("## Errata and gaps", 1)[1]
    for needle in ("0 < t ≤ 400 s", "Fig. 13", "leading eigenvector", "balanced",
                   "12 unknowns for 8 equations (rank 8)", "3 : 5 : 2", "5.93e-04",
                   "O(|E|)", "VF14 = 0.448 $/kWh (SG5 (above max ρ = 0.6 $/kWh))"):
        assert needle in errata, needle
    html = (tmp_path / "index.html").read_text()
    assert "<td class='fail'>FAILED</td>" in html and "text-align:left" in html
    assert "|:---|" in md


def test_worst_breaks_ties_by_code_then_segment():
    def seg(i, checks):
        return SegmentVerification(i, 400.0 * i, 400.0 * (i + 1), "fixed", tuple(checks), None)
    mk = lambda code, v: Check(code, code, v, 1e-4, False)  # noqa: E731
    # VF06 and VF05 miss by the same amount up to noise; VF05 in segment 2 wins by code,
    # and between two VF05s the earlier segment
    v = Verification(None, (seg(0, [mk("VF06", 189.4933687793615)]),
                            seg(1, [mk("VF06", 189.49336877936), mk("VF05", 189.4933687794)]),
                            seg(2, [mk("VF05", 189.49336877937)])), None, {}, (), "X")
    s, c = v.worst()
    assert (c.code, s.index) == ("VF05", 1)


@pytest.mark.parametrize("fmt", ["svg", "pdf"])  # PNG: the committed reports' test
def test_figure_formats_without_dates_or_versions(tmp_path, fmt, printed1):
    from edopt.report.figures import figures
    a = write_report(printed1, tmp_path / "a", fmt=fmt)
    again = figures(printed1, fmt)
    for key in ("fig_a_mc", "fig_g_error"):
        data = (a / f"{key}.{fmt}").read_bytes()
        assert data == again[key]  # deterministic
        assert b"Matplotlib v" not in data and b"matplotlib.org" not in data
        assert b"CreationDate" not in data and b"<dc:date>" not in data
    html = (a / "report.html").read_text()
    md = (a / "report.md").read_text()
    assert f"](fig_a_mc.{fmt})" in md
    if fmt == "svg":
        assert "<svg" in html and "data:image/png" not in html
    else:
        assert "data:image/png;base64," in html and "<svg" not in html


def test_cli_format_option(tmp_path, capsys):
    assert main(["verify", str(PAPER / "case1.toml"), "--out", str(tmp_path / "v"), "--format", "svg"]) == 0
    assert (tmp_path / "v" / "fig_f_ug.svg").exists() and not (tmp_path / "v" / "fig_f_ug.png").exists()
    with pytest.raises(SystemExit) as e:  # argparse's usage error
        main(["verify", str(PAPER / "case1.toml"), "--format", "gif"])
    assert e.value.code == 2
    assert "invalid choice: 'gif'" in capsys.readouterr().err


def test_limits_folder_holds_the_limited_paper_cases():
    for n in (1, 2, 3, 4):
        lim = load_problem(ROOT / "problems" / "limits" / f"case{n}-limited.toml")
        free = load_problem(PAPER / f"case{n}.toml")
        np.testing.assert_array_equal(lim.p_min, 0.0)
        np.testing.assert_array_equal(lim.p_max, 120.0)
        np.testing.assert_array_equal(lim.alpha, free.alpha)
        assert [e.time for e in lim.events] == [e.time for e in free.events]
        assert paper_case(lim.name) is not None


# (case, segment, code, the number as the documentation's claims page prints it)
CLAIMS_NUMBERS = [("case1-printed", 0, "VF01", "4.22e-5"), ("case1-printed", 0, "VF06", "563"),
                  ("case1-printed", 0, "VF10", "0.502"), ("case2", 1, "VF01", "0.459"),
                  ("case2", 1, "VF14", "0.448"), ("case2", 1, "VF03", "257"),
                  ("case2", 1, "VF06", "308"), ("case3", 1, "VF06", "189"),
                  ("case4-printed", 1, "VF09", "1.72e-4"), ("case4-printed", 2, "VF06", "1904")]


@pytest.mark.parametrize("case, seg, code, text", CLAIMS_NUMBERS)
def test_claims_page_quotes_the_committed_reports(case, seg, code, text):
    data = json.loads((ROOT / "reports" / "paper" / case / "verification.json").read_text())
    value = next(c["value"] for c in data["segments"][seg]["checks"] if c["code"] == code)
    np.testing.assert_allclose(value, float(text), rtol=5e-3, atol=0)
    from edopt.cli.docs import fill
    table = fill((ROOT / "docs" / "explanation" / "claims.md").read_text())
    assert f"{code} {text}" in table or f"{text} " in table, (case, code, text)
