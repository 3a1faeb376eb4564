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
                                               1000000, "edopt")[1]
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
    finding = " ".join(finding.split())
    assert '"failures do not depend' not in CLAIMS  # not listed as a claim of the paper
    for case in ("case2", "case3"):
        assert re.search(rf"^\| {case} \| failed \| [^|]+\| 33 \| 0 \| 33 \|", rep, re.M)
    assert "0/33 pass" in finding
    pinned = re.search(r"^\| case2 \| VF01 median \| ([0-9.]+) \(0/\d+ pass\) \| ([0-9.]+) \(0/\d+ pass\) "
                       r"\| ([0-9.]+) \(0/\d+ pass\) \|", rep.split("## Axis `pinned`")[1], re.M)
    assert f"medians {pinned[1]} / {pinned[2]} / {pinned[3]} $/kWh for SG1 / SG1+SG5 / SG5" in finding
    spread = rep.split("## How far the errors move")[1]
    for case, text in (("case2", "192–911 kW"), ("case3", "86.5–652 kW")):
        lo, hi = re.search(rf"^\| {case} \| VF06 \[kW\] \| [^|]+\| ([0-9.]+) \| [^|]+\| ([0-9.]+) \|",
                           spread, re.M).groups()
        assert text == f"{lo}–{hi} kW" and text in finding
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
    assert "is edopt's reading" in rep
