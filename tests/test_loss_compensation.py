"""The loss-compensated estimator (running sums, :mod:`edopt.run.sampled`) against the
centralized optimum: under packet loss the invariant holds and P_M settles at the power
deficit, where the plain rule (keep the last value) settles off it."""
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from edopt import OptionError, analytic_optimum, load_problem
from edopt.design.plan import plan
from edopt.run.sampled import full_state, simulate_sampled
from edopt.verify.verification import verify

from conftest import PAPER

ATOL_MC = 1e-9  # $/kWh
ATOL_P = 1e-6  # kW


def _unlimited(p):
    return replace(p, p_min=np.full(p.n, -np.inf), p_max=np.full(p.n, np.inf), initial=None)


@pytest.mark.parametrize("delay", [0, 2])
def test_running_sums_keep_the_invariant_and_p_m_reaches_the_deficit(delay):
    p = _unlimited(load_problem(PAPER / "case1.toml"))
    pl = plan(p, ground_truth=True)
    a = analytic_optimum(p)  # the closed-form optimum (eq. (MCc)): an independent answer
    plain = simulate_sampled(p, pl, sample=0.1, delay=delay, loss=0.3, seed=5)
    comp = simulate_sampled(p, pl, sample=0.1, delay=delay, loss=0.3, seed=5,
                            loss_compensation="running-sum")
    # the plain rule: the MCs reach Wρ, P_M does not (the invariant drifted)
    np.testing.assert_allclose(plain.lam[:, -1], a.lam, atol=ATOL_MC)
    assert np.max(np.abs(plain.P_M[:, -1] - a.P_M)) > 0.1  # kW
    # compensated: MCs, P_M and the UGs at the optimum, the invariant as at t = 0
    np.testing.assert_allclose(comp.lam[:, -1], a.lam, atol=ATOL_MC)
    np.testing.assert_allclose(comp.P_M[:, -1], a.P_M, atol=ATOL_P)
    np.testing.assert_allclose(comp.P_UG[:, -1], a.P_UG, atol=ATOL_P)
    inv = p.Q.T @ (comp.chi - (comp.loads - comp.P)) + comp.P_M
    np.testing.assert_allclose(inv[:, -1], inv[:, 0], atol=ATOL_P)  # nothing in flight at the end
    ver = verify(pl, comp)
    assert ver.passed, [(c.code, c.value) for _, c in ver.failures]
    assert ver.segments[0].check("VF11").value < 1e-9  # the drift, in-flight mass included
    assert comp.execution["loss_compensation"] == "running-sum"


def test_without_loss_the_compensated_run_is_the_plain_run_bit_for_bit():
    p = load_problem(PAPER / "case2-redesign.toml")
    pl = plan(p, ground_truth=False)
    base = simulate_sampled(p, pl, sample=0.2, delay=2)
    # the lossy code path with a loss no draw can hit: pending = the value, bit for bit
    same = simulate_sampled(p, pl, sample=0.2, delay=2, loss=1e-300, seed=3,
                            loss_compensation="running-sum")
    for x, y in zip(full_state(base), full_state(same)):
        np.testing.assert_array_equal(x, y)


def test_bad_loss_compensation_is_named():
    p = load_problem(PAPER / "case1.toml")
    pl = plan(p, ground_truth=False)
    with pytest.raises(OptionError, match="loss_compensation: choose one of none, running-sum"):
        simulate_sampled(p, pl, sample=0.1, loss=0.1, loss_compensation="resend")


def test_cli_loss_compensation_needs_sample_and_passes_at_p_0_3():
    exe = [sys.executable, "-m", "edopt"]
    f = str(PAPER / "case1.toml")
    r = subprocess.run(exe + ["verify", f, "--loss-compensation", "running-sum"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "need --sample H" in r.stderr
    r = subprocess.run(exe + ["verify", f, "--sample", "0.1", "--loss", "0.3", "--seed", "1",
                              "--loss-compensation", "running-sum"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "loss compensation running-sum" in r.stdout
    r = subprocess.run(exe + ["verify", f, "--sample", "0.1", "--loss", "0.3", "--seed", "1", "-q"],
                       capture_output=True, text=True)
    assert r.returncode == 1  # the plain rule fails VF03/VF06 at p = 0.3
