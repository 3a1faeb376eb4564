"""The paper's verdicts as worded: every number the errata and the documentation's claims
page quote is held to the committed data it comes from (reports/benchmarks.md,
reports/paper/, reports/sensitivity/) or to the computation edopt does.  The pages are
read as the site shows them (their placeholders filled by edopt.cli.docs.fill), and the
same numbers are also parsed here independently."""
import json
import math
import re

import numpy as np
import pytest

from edopt.cli import main
from edopt.cli.docs import fill
from edopt.paper import R_WT1, benchmark_row, complexity_numbers

from conftest import PAPER, ROOT

BENCH = (ROOT / "reports" / "benchmarks.md").read_text()
INDEX = (ROOT / "reports" / "paper" / "index.md").read_text()
CLAIMS = fill((ROOT / "docs" / "explanation" / "claims.md").read_text())
WEIGHTS = fill((ROOT / "docs" / "explanation" / "weights.md").read_text())


def _row(group, size, method):
    """(time, notes) of a benchmark row, parsed here independently of edopt.paper."""
    pat = re.compile(r"^\| " + re.escape(group) + r" \| " + str(size) + r" \| " + re.escape(method)
                     + r" \| ([0-9.e+-]+) \| \d+ \|[^|]*\| (.*) \|$", re.M)
    m = pat.search(BENCH)
    assert m, (group, size, method)
    return float(m.group(1)), m.group(2)


def _erratum(title_start):
    part = INDEX.split("## Errata and gaps")[1]
    for block in part.split("\n### ")[1:]:
        head, _, body = block.partition("\n")
        if head.split(". ", 1)[1].startswith(title_start):
            return body
    raise AssertionError(title_start)


def _sig(x, n=3):
    return f"{x:.{n}g}"


def test_complexity_numbers_are_the_committed_benchmark_rows():
    b = complexity_numbers()
    w = "weights: min-norm Ω"
    for n in (500, 1000):
        t, notes = _row(w, n, "paper pinv (eq. Wm, dense)")
        assert b[f"pinv_{n}"] == t
        assert b[f"peak_{n}"] == float(re.search(r"peak ([0-9.]+) MiB", notes).group(1))
        assert b[f"closed_{n}"] == _row(w, n, "edopt closed form (sparse)")[0]
    assert b["exponent"] == pytest.approx(math.log2(b["pinv_1000"] / b["pinv_500"]))
    assert b["cert_1e6"] == _row("weights: min-norm design + certificate", 1000000, "edopt")[0]
    assert f"|E| = {b['edges_1e6']}" in _row("weights: ρ(𝒜) (power iteration, CW bracket)",
                                               1000000, "one sparse mat-vec")[1]
    assert b["krylov_90003"] == _row("simulation over the horizon", 90003,
                                     "edopt exact propagation (krylov)")[0]


def test_complexity_erratum_and_claims_row_quote_the_committed_run():
    b = complexity_numbers()
    text = _erratum("Section IV's complexity bounds")
    for s in (f"{_sig(b['pinv_500'])} s and {b['peak_500']:.0f} MiB peak for m = 500",
              f"{_sig(b['pinv_1000'])} s and {b['peak_1000']:.0f} MiB for m = 1000",
              f"×{_sig(b['pinv_1000'] / b['pinv_500'])} for ×2",
              f"growth exponent of {b['exponent']:.2g}, consistent with the paper's O(m³)",
              f"{_sig(b['closed_500'] * 1e3)} ms at m = 500", f"{_sig(b['closed_1000'] * 1e3)} ms at m = 1000",
              f"{_sig(b['cert_1e6'])} s with its certificate", f"({b['edges_1e6']} edges)",
              f"in {_sig(b['krylov_90003'])} s", f"{8 * 1000 ** 3 / 2 ** 20:.0f} MiB at m = 1000",
              "is m × |E|, 8 × 12 for the paper's 𝒜"):
        assert s in text, s
    assert "not O(" not in text  # an upper bound is not read as a tight one
    row = next(ln for ln in CLAIMS.splitlines() if ln.startswith("| Section IV"))
    for s in (f"{_sig(b['pinv_500'])} s → {_sig(b['pinv_1000'])} s for m = 500 → 1000",
              f"peak {b['peak_500']:.0f} → {b['peak_1000']:.0f} MiB",
              f"growth exponent {b['exponent']:.2g}, consistent with O(m³)",
              f"{_sig(b['closed_1000'] * 1e3)} ms at m = 1000"):
        assert s in row, s


def test_missing_benchmark_row_is_a_clear_error(tmp_path):
    f = tmp_path / "bench.md"
    f.write_text("\n".join(ln for ln in BENCH.splitlines() if "| 90003 | edopt exact" not in ln))
    with pytest.raises(KeyError, match="simulation over the horizon.*90003.*krylov"):
        complexity_numbers(f)
    with pytest.raises(KeyError, match="no row"):
        benchmark_row(BENCH, "weights: min-norm Ω", 7, "edopt")


def test_printed_R_erratum_numbers():
    text = _erratum("The printed R cannot")
    assert f"{np.prod([0.6, 2.5, 0.6667]) ** (1 / 3):.8g}" in text  # ρ(G∘R) as written
    assert R_WT1[0, 1] == 0.6 and R_WT1[1, 2] == 2.5 and R_WT1[2, 0] == 0.6667


def test_case4_printed_mc_error_is_within_its_rounding_bound():
    rep = (ROOT / "reports" / "paper" / "case4-printed" / "report.md").read_text()
    m = re.search(r"\| \[400, 800\) s \| VF01 \| mc_consensus \| ([0-9.e+-]+) \$/kWh \| ([0-9.e+-]+) \|", rep)
    value, bound = float(m.group(1)), float(m.group(2))
    assert value <= bound
    assert f"VF01 {value:.2e} $/kWh ≤ {bound:.2e}".replace("e-04", "e-4") in CLAIMS
    assert "evaluated at that segment's end (VF06)" in CLAIMS and "1904 kW off at 800 s" not in CLAIMS


def test_sensitivity_finding_quotes_the_committed_sweep():
    rep = (ROOT / "reports" / "sensitivity" / "report.md").read_text()
    finding = CLAIMS.split("Not a claim of the paper but edopt's finding")[1].split("\n\n")[0]
    finding = " ".join(finding.split())  # the README wraps its lines anywhere
    assert '"failures do not depend' not in CLAIMS  # not listed as a claim of the paper
    n = int(re.search(r"^\| case2 \| failed \| [^|]+\| (\d+) \|", rep, re.M).group(1))
    for case in ("case2", "case3"):
        assert re.search(rf"^\| {case} \| failed \| [^|]+\| {n} \| 0 \| {n} \|", rep, re.M)
    assert f"0/{n} pass" in finding and f"{n} scenarios per case" in finding
    pinned = re.search(r"^\| case2 \| VF01 median \| ([0-9.]+) \(0/\d+ pass\) \| ([0-9.]+) \(0/\d+ pass\) "
                       r"\| ([0-9.]+) \(0/\d+ pass\) \|", rep.split("## Axis `pinned`")[1], re.M)
    assert f"medians {pinned[1]} / {pinned[2]} / {pinned[3]} $/kWh for SG1 / SG1+SG5 / SG5" in finding
    spread = rep.split("## How far the errors move")[1]
    for case in ("case2", "case3"):
        lo, hi = re.search(rf"^\| {case} \| VF06 \[kW\] \| [^|]+\| ([0-9.e+]+) \| [^|]+\| ([0-9.e+]+) \|",
                           spread, re.M).groups()
        assert f"{lo}–{hi} kW" in finding, case
    pm = json.loads((ROOT / "reports" / "limits" / "case2-limited" / "verification.json").read_text())
    vf03 = next(c["value"] for c in pm["segments"][1]["checks"] if c["code"] == "VF03")
    assert f"{vf03:.3g} kW with 0–120 kW limits" in finding


def test_min_total_wording_is_what_its_certificate_shows(capsys):
    case1 = str(PAPER / "case1.toml")
    assert main(["weights", case1, "--objective", "min-total", "--json"]) == 1
    c = json.loads(capsys.readouterr().out)["certificate"]
    assert main(["weights", case1, "--json"]) == 0
    norm = json.loads(capsys.readouterr().out)["certificate"]
    assert not c["irreducible"] and c["reachable"] and c["hurwitz"] and c["residual"] == 0
    assert c["edges"] - c["edges_used"] == 4 and c["total_weight"] < norm["total_weight"]
    text = " ".join(WEIGHTS.split("- `min-total` (f = 1")[1].split("\n\n")[0].split())
    for s in (f"Σω {c['total_weight']:.4g} against min-norm's {norm['total_weight']:.4g}",
              f"uses {c['edges_used']} of the {c['edges']} edges", "irreducibility, a premise of Theorem 2",
              f"rate {c['rate']:.4g} 1/s", "residual 0, reachable, Hurwitz"):
        assert s in text, s


@pytest.mark.parametrize("path", sorted(PAPER.glob("*.toml")), ids=lambda p: p.stem)
def test_toml_headers_claim_only_the_times_the_paper_gives(path):
    header = "".join(ln for ln in path.read_text().splitlines(True) if ln.startswith("#"))
    n = int(path.stem[4])
    if n == 1:
        assert "Case 1 has no events and gives no horizon" in header and "400" not in header.split("NOT in")[0]
    if n == 3:
        assert "horizon 1200 s is\n# edopt's choice" in header
    if n in (2, 4):
        assert "Times from the paper" in header


@pytest.mark.parametrize("case", ["case2", "case3"])
def test_kept_R_is_worded_as_edopts_reading(case):
    rep = (ROOT / "reports" / "paper" / case / "report.md").read_text()
    assert "what the paper states" not in rep and "as the paper states it" not in rep
    assert "is edopt's first reading; the second (`" + case + "-redesign-R`) keeps Ω and redesigns R" in rep


# ------------------------------------------------------------ the errata and the readings
def _ver(case):
    return json.loads((ROOT / "reports" / "paper" / case / "verification.json").read_text())


def _values(case, code):
    """One value per segment of a check, from the committed verification.json."""
    return [next(c["value"] for c in s["checks"] if c["code"] == code) for s in _ver(case)["segments"]]


def _failed_codes(case):
    return sorted({c["code"] for s in _ver(case)["segments"] for c in s["checks"]
                   if not c["passed"] and not c["ignored"]})


def _toml(case):
    import tomllib
    return tomllib.loads((PAPER / f"{case}.toml").read_text())


def test_readings_table_is_the_committed_verifications():
    part = INDEX.split("## Readings of Cases 2 and 3")[1].split("\n## ")[0]
    rows = [[c.strip() for c in ln.strip("|").split("|")] for ln in part.splitlines()
            if ln.startswith("| Case")]
    assert [r[2] for r in rows] == ["`case2`", "`case2-redesign-R`", "`case2-redesign`",
                                    "`case3`", "`case3-redesign-R`", "`case3-redesign`"]
    for case_, reading, prob, verdict, failing, vf01, vf06 in rows:
        case = prob.strip("`")
        assert verdict == ("PASSED" if _ver(case)["passed"] else "**FAILED**"), case
        assert failing == (", ".join(_failed_codes(case)) or "-"), case
        for text, code in ((vf01, "VF01"), (vf06, "VF06")):
            worst = max(_values(case, code))
            if text.startswith("<"):
                assert worst <= float(text.split()[1]), (case, code)  # JSON holds the floor
            else:
                assert text.split()[0] == f"{worst:.3g}", (case, code, text)
        # the second reading is Ω kept, R redesigned: written so in the file
        rule = {"-redesign-R": "keep-omega", "-redesign": "redesign"}.get(case[5:], "fixed")
        assert {e["weights"] for e in _toml(case)["event"]} == {rule}, case
    # λ's steady state does not involve R: both readings of Case 2 have the same MC error
    np.testing.assert_allclose(_values("case2", "VF01"), _values("case2-redesign-R", "VF01"), rtol=1e-9, atol=0)
    np.testing.assert_allclose(_values("case2", "VF14"), _values("case2-redesign-R", "VF14"), rtol=1e-9, atol=0)
    # Case 3 fails on R alone: Ω kept with R redesigned passes
    assert not _ver("case3")["passed"] and _ver("case3-redesign-R")["passed"]
    assert set(_failed_codes("case3")) <= {"VF05", "VF06", "VF08", "VF10"}


def test_h_erratum_quotes_both_pinnings():
    text = _erratum("The sizes of the printed-R failures depend on ℋ")
    for base, every in (("case1-printed", "case1-printed-pin-all"), ("case3", "case3-pin-all")):
        assert _toml(base)["vpp"]["ug_pinned"] == ["UG1"]
        assert _toml(every)["vpp"]["ug_pinned"] == ["UG1", "UG2", "UG3"]
        a, b = max(_values(base, "VF06")), max(_values(every, "VF06"))
        assert f"by {a:.4g} kW with ℋ pinning UG 1 (`{base}`) and by {b:.4g} kW with ℋ = I (`{every}`)" in text
        assert 0 < b < a
    # the numbers: 563.2 → 142.2 kW (Case 1 printed), 189.5 → 79.2 kW (Case 3, R kept)
    np.testing.assert_allclose([max(_values(c, "VF06")) for c in
                                ("case1-printed", "case1-printed-pin-all", "case3", "case3-pin-all")],
                               [563.2, 142.2, 189.5, 79.2], rtol=0, atol=0.05)
    # one UG pinned: the UG outputs settle exactly in the printed R's ratio 3 : 5 : 2 (to its
    # rounding); every UG pinned: not
    for case, ratio in (("case1-printed", True), ("case1-printed-pin-all", False)):
        last = (ROOT / "reports" / "paper" / case / "fig_f_ug.csv").read_text().splitlines()[-1]
        u = np.array([float(x) for x in last.split(",")[1:4]])
        assert np.allclose(10 * u / u.sum(), [3, 5, 2], atol=1e-3) is ratio
    assert "563.2 kW" in _erratum("The printed R cannot")


def test_errata_numbers_are_the_committed_data():
    """Every number the errata quote, against the committed verification.json files or an
    independent computation from the problem files."""
    case1 = _toml("case1")
    edges = case1["communication"]["flexible_edges"]
    m = len(case1["subgrid"])
    receivers = [r for r, _ in edges]
    multi = sum(receivers.count(s["name"]) > 1 for s in case1["subgrid"])
    assert f"{len(edges)} unknowns for {m} equations (rank {m})" in _erratum("The Remark on when")
    assert (f"{multi} of the {m} rows have two in-edges ({len(edges)} unknowns for {m} equations, "
            f"rank {m})") in _erratum("Lemma 5's proof")
    assert "the paper's cases pin SG1 only" in _erratum("Theorem 2's proof")
    assert case1["vpp"]["pinned"] == ["SG1"]
    vf14 = max(_values("case2", "VF14"))
    assert f"VF14 = {vf14:.3g} $/kWh" in _erratum("Containment (Table I)")
    vf11 = max(_values("case1", "VF11"))
    assert vf11 <= 1e-9 and "VF11 (the invariant's drift) is < 1e-09 kW" in _erratum("The estimator's theorem")
    # UG targets of Case 1: the optimum's P_UG* (fig_f_ug.csv), and the printed R's ratio
    last = (ROOT / "reports" / "paper" / "case1" / "fig_f_ug.csv").read_text().splitlines()[-1]
    u = np.array([float(x) for x in last.split(",")[4:7]])
    assert f"[{', '.join(f'{x:.1f}' for x in u)}] kW" in _erratum("The printed R cannot")
    # Eq. (Wt2): the min-norm design for W₂ρ by rows (ω_ij = ρ v_i v_j / Σ_k v_k², eq. (Wm))
    from edopt.paper import WT2
    A = np.zeros((m, m))
    idx = {s["name"]: k for k, s in enumerate(case1["subgrid"])}
    for r, c in edges:
        A[idx[r], idx[c]] = 1
    rho = max(abs(np.linalg.eigvals(A)))
    v = np.array([0.23, 0.2, 0.55, 0.57, 0.42, 0.47, 0.38, 0.39])
    om = np.array([[rho * v[i] * v[j] / (A[i] * v ** 2).sum() if A[i, j] else 0 for j in range(m)]
                   for i in range(m)])
    dev = np.abs(om - WT2)
    i, j = np.unravel_index(np.argmax(dev), dev.shape)
    text = _erratum("Eq. (Wt2) is not")
    assert f"up to {dev.max():.2e} (SG{i + 1} ← SG{j + 1}: {om[i, j]:.5f} vs the printed {WT2[i, j]:.4f})" in text
    b = json.loads((ROOT / "reports" / "paper" / "case4-printed" / "verification.json").read_text())
    assert f"{_values('case4-printed', 'VF09')[1]:.2e}" in text
    assert f"above the {b['rounding_bounds'][1]['omega_residual']:.2e} that rounding" in text
    # Tables I/II: each list of passing/failing runs is the committed verdicts
    tables = _erratum("Tables I and II")
    runs = sorted(p.stem for p in PAPER.glob("*.toml") if "printed" not in p.stem)
    for codes, label in ((("VF01",), "(VF01, every agent's MC against its cluster's W_jρ: "),
                         (("VF02", "VF03", "VF06"), "(VF02, VF03, VF06, the optimum the VPP prescribes: "),
                         (("VF04",), "VF04, every subgrid balanced: ")):
        ok = [c for c in runs if not set(codes) & set(_failed_codes(c))]
        bad = [c for c in runs if c not in ok]
        want = (f"passes in {', '.join(f'`{c}`' for c in ok) or 'none'}; "
                f"fails in {', '.join(f'`{c}`' for c in bad) or 'none'}")
        assert label + want in tables, label

