"""The synthetic generator keeps its promises (each subgrid imports; UG targets > 0)."""
import numpy as np
import pytest

from edopt.model.synth import MIN_IMPORT, random_problem


def _free_optimum_P_M(p):
    """P_M* of the optimum without coupled limits, from the closed form (eq. (MCc))."""
    g = (p.W @ p.prices)[p.dg_subgrid]
    P = np.clip((g - p.beta) / (2 * p.alpha), p.p_min, p.p_max)
    return p.subgrid_sum(p.load) - p.subgrid_sum(P)


@pytest.mark.parametrize("limits", [False, True])
def test_every_subgrid_imports_and_every_ug_target_is_positive(limits):
    worst = np.inf
    for seed in range(150):
        for m, dgs, mu in ((1, 1, 1), (2, 2, 3), (5, 1, 4), (7, 4, 2)):
            p = random_problem(m, dgs=dgs, mu=mu, seed=seed, limits=limits)
            P_M = _free_optimum_P_M(p)
            worst = min(worst, (P_M / dgs).min())
            assert np.all(p.W.T @ P_M > 0), (m, dgs, mu, seed)
    # the promise holds, and is tight: some subgrid sits on the least import
    assert worst >= MIN_IMPORT - 1e-9
    assert worst <= MIN_IMPORT + 1e-9


def test_large_limited_problem_constructs():
    p = random_problem(250, limits=True)
    assert (p.n, p.m, p.mu) == (1000, 250, 3)
    assert np.all(_free_optimum_P_M(p) >= MIN_IMPORT * 4 - 1e-9)
    assert np.all(p.p_min == 0) and np.all(p.p_max == 120)


def test_seeds_that_kept_the_promise_are_unchanged():
    """The correction draws nothing: same stream, same problem where no subgrid was short."""
    p = random_problem(150, seed=4, n_pinned=15)
    rng = np.random.default_rng(4)
    n = p.n
    rng.uniform(0.003, 0.005, n)
    rng.uniform(0.08, 0.16, n)
    np.testing.assert_array_equal(p.load, rng.uniform(40.0, 160.0, n))
