"""Synthetic problems and graphs for tests and benchmarks (seeded, reproducible)."""
from __future__ import annotations

import numpy as np

from .problem import Problem

__all__ = ["random_strong_digraph", "random_problem", "MIN_IMPORT"]

#: Least import of every subgrid at the optimum, per DG [kW] (random_problem's promise).
MIN_IMPORT = 10.0


def random_strong_digraph(m: int, edges_per_node: float = 3.0, *, seed=0) -> np.ndarray:
    """Edges (receiver, sender) of a random strongly connected digraph on m nodes.

    A random Hamiltonian cycle guarantees strong connectivity; the remaining
    ``(edges_per_node − 1)·m`` edges are drawn uniformly (self-loops and duplicates
    dropped), so the edge count is about ``edges_per_node·m``.
    """
    rng = np.random.default_rng(seed)
    if m == 1:
        return np.zeros((0, 2), np.int64)
    perm = rng.permutation(m)
    cycle = np.stack([perm, np.roll(perm, -1)], axis=1)
    k = int(round(max(edges_per_node - 1.0, 0.0) * m))
    extra = rng.integers(0, m, size=(k, 2))
    e = np.concatenate([cycle, extra]).astype(np.int64)
    e = e[e[:, 0] != e[:, 1]]
    key = np.unique(e[:, 0] * m + e[:, 1])
    return np.stack([key // m, key % m], axis=1)


def random_problem(m: int, *, dgs: int = 4, mu: int = 3, seed=0, edges_per_node: float = 3.0,
                   limits: bool = False, n_pinned: int = 1, horizon: float = 1200.0) -> Problem:
    """A random cluster ED problem: m subgrids of ``dgs`` DGs, μ UGs.

    Costs α ∈ [0.003, 0.005], β ∈ [0.08, 0.16]; bus loads drawn from [40, 160] kW and then
    raised where needed so that *each subgrid imports*: at the optimum without coupled
    limits every P_M,j* >= :data:`MIN_IMPORT` kW per DG.  With W > 0 entrywise this makes
    every UG target Wᵀ P_M* > 0, so the Lemma can design both Ω and R (eq. (sle)).
    Complete intra-cluster digraphs (balanced); a random strongly connected inter-cluster
    digraph; a directed UG ring with extra chords; W with random positive rows; with
    ``limits``, every DG has 0 <= P_i <= 120 kW.

    Notes
    -----
    The optimum is the analytic one: γ_j = W_j ρ (eq. (MCc)) and
    P_i* = clip((γ_j − β_i)/(2α_i), p_min, p_max), so P_M,j* = D_j − Σ_{i∈j} P_i*.  A
    subgrid short of the promise has each of its bus loads raised by the same amount; the
    random stream is the same as without the correction, so a seed that kept the promise
    gives the same problem as before.
    """
    rng = np.random.default_rng(seed)
    n = m * dgs
    sub = np.repeat(np.arange(m), dgs)
    alpha = rng.uniform(0.003, 0.005, n)
    beta = rng.uniform(0.08, 0.16, n)
    load = rng.uniform(40.0, 160.0, n)
    W = rng.uniform(0.05, 1.0, (m, mu))
    W /= W.sum(axis=1, keepdims=True)
    prices = np.sort(rng.uniform(0.1, 0.8, mu))
    local = np.array([(a, b) for a in range(dgs) for b in range(dgs) if a != b],
                     np.int64).reshape(-1, 2)
    intra = (local[None, :, :] + (np.arange(m) * dgs)[:, None, None]).reshape(-1, 2)
    flex_edges = random_strong_digraph(m, edges_per_node, seed=rng.integers(1 << 31))
    ug_edges = random_strong_digraph(mu, 2.0, seed=rng.integers(1 << 31)) if mu > 1 else \
        np.zeros((0, 2), np.int64)
    pinned = np.zeros(m, bool)
    pinned[rng.choice(m, size=min(n_pinned, m), replace=False)] = True
    ug_pinned = np.zeros(mu, bool)
    ug_pinned[0] = True
    p_min = np.zeros(n) if limits else np.full(n, -np.inf)
    p_max = np.full(n, 120.0) if limits else np.full(n, np.inf)
    # keep the promise constructively: D_j >= Σ_i P_i*(W_j ρ) + MIN_IMPORT·dgs
    gamma = (W @ prices)[sub]
    P_opt = np.clip((gamma - beta) / (2 * alpha), p_min, p_max)
    short = np.bincount(sub, weights=P_opt - load, minlength=m) + MIN_IMPORT * dgs
    load = load + np.maximum(short, 0.0)[sub] / dgs
    return Problem(
        name=f"random-m{m}-seed{seed}",
        dg_names=tuple(f"S{j}.G{i % dgs}" for i, j in enumerate(sub)),
        dg_subgrid=sub, alpha=alpha, beta=beta, p_min=p_min, p_max=p_max, load=load,
        subgrid_names=tuple(f"S{j}" for j in range(m)), flexible=np.arange(m) * dgs,
        intra_edges=intra, ug_names=tuple(f"U{k}" for k in range(mu)), prices=prices, W=W,
        flex_edges=flex_edges, pinned=pinned, ug_edges=ug_edges, ug_pinned=ug_pinned,
        horizon=horizon)
