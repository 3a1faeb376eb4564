"""Graphs whose Perron vectors span more than 1e300, with ρ known by construction (issue 26).

A weighted clique K_k (every off-diagonal weight c) has ρ = c(k − 1) and Perron vector 1.
Hang directed tails on it: a tail leaves clique node h, visits new nodes t = 1 … L (node
t hears node t − 1 with weight a_t) and returns to h (h hears node L).  With
r_t = a_t / (c(k − 1)) the vector x = 1 on the clique, x_t = r_1 ⋯ r_t on the tail gives
Collatz–Wielandt ratios equal to c(k − 1) in every row but the tails' return rows, where
the ratio exceeds it by at most c(k − 1)·r_1 ⋯ r_L.  So

    c(k − 1) <= ρ <= c(k − 1)·(1 + max_tail r_1 ⋯ r_L)

(the lower bound: ρ of a nonnegative matrix is at least that of a principal submatrix),
and the generator draws the r_t until the product is below 1e-300: ρ = c(k − 1) exactly
in floating point, while the Perron vector spans more than 300 decades (it underflows
the double range).  Node labels are shuffled.  :func:`check` runs
:func:`edopt.design.spectra.perron_root` on one such graph and, for a unit-weight one,
the whole design (:func:`edopt.design.weights.design_graph`, ρ to its own tolerance
:data:`edopt.design.spectra.RHO_TOL`), whose certificate must carry a converged ρ.
``edopt selftest`` runs it on every problem (class ``perron``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

__all__ = ["PerronCase", "perron_case", "check", "SPAN_DECADES", "RHO_RTOL"]

#: Decades every tail's vector product must fall below (the vector spans more).
SPAN_DECADES = 300.0
#: Agreement asked of ρ (relative): the bracket's requested width and rounding.
RHO_RTOL = 1e-12


@dataclass(frozen=True, eq=False)
class PerronCase:
    """A nonnegative N (csr) with ρ(N) = ``rho`` exactly in floating point."""

    N: sp.csr_array
    rho: float
    unit: bool  # all weights 1 (a binary adjacency the design accepts)
    description: str


def perron_case(rng: np.random.Generator, *, unit: bool | None = None) -> PerronCase:
    """One clique-with-tails graph (module docstring); ``unit`` forces unit weights."""
    unit = bool(rng.random() < 0.5) if unit is None else unit
    k = int(rng.integers(3, 42))
    c = 1.0 if unit else float(10.0 ** rng.uniform(-3, 3))
    rho = c * (k - 1)
    rows, cols, vals = [], [], []
    for i in range(k):
        for j in range(k):
            if i != j:
                rows.append(i), cols.append(j), vals.append(c)
    m = k
    tails = int(rng.integers(1, 4))
    for _ in range(tails):
        h = int(rng.integers(k))
        prev, decades = h, 0.0
        while decades < SPAN_DECADES + 5.0:
            # ratio r_t = a_t / ρ: unit weights fix r = 1/(k − 1); else a_t <= ρ/2
            r = 1.0 / (k - 1) if unit else float(10.0 ** rng.uniform(-3, np.log10(0.5)))
            rows.append(m), cols.append(prev), vals.append(r * rho)
            decades += -np.log10(r)
            prev, m = m, m + 1
        rows.append(h), cols.append(prev), vals.append(1.0 if unit else float(rng.uniform(0.1, 1)) * rho)
    perm = rng.permutation(m)
    N = sp.csr_array((vals, (perm[rows], perm[cols])), shape=(m, m))
    return PerronCase(N, rho, unit, f"clique K{k} (weight {c:.3g}) with {tails} tail(s), "
                      f"m = {m}, ρ = {rho:.6g}")


def check(rng: np.random.Generator, i: int, run) -> None:
    """One case: ρ, its bracket and ``converged`` against the exact ρ; ``run`` is the
    campaign's recorder (``count``, ``value``, ``fail``)."""
    from ..design.spectra import perron_root

    case = perron_case(rng)
    run.count("perron")
    r = perron_root(case.N)
    err = abs(r.rho - case.rho) / case.rho
    run.value("perron", err)
    msgs = []
    if not r.converged or err > RHO_RTOL:
        msgs.append(f"ρ = {r.rho!r} (converged {r.converged}, route {r.route}), exact {case.rho!r}")
    if not (r.lower <= case.rho * (1 + 4e-16) and r.upper >= case.rho * (1 - 4e-16)):
        msgs.append(f"bracket [{r.lower!r}, {r.upper!r}] misses ρ = {case.rho!r}")
    span = float(np.ptp(r.log_x)) / np.log(10.0)
    if not span > SPAN_DECADES:
        msgs.append(f"the vector spans {span:.0f} decades, expected > {SPAN_DECADES:g}")
    if case.unit and not msgs:
        from ..design.spectra import RHO_TOL
        from ..design.weights import design_graph

        m = case.N.shape[0]
        d = design_graph(case.N, np.random.default_rng(i).uniform(0.1, 1.0, m))
        c = d.certificate
        if not (c.ok and c.rho_converged) or abs(d.rho - case.rho) > RHO_TOL * case.rho \
                or not c.rho_lower <= case.rho * (1 + 4e-16) <= c.rho_upper * (1 + 8e-16):
            msgs.append(f"design: ρ = {d.rho!r} in [{c.rho_lower!r}, {c.rho_upper!r}], "
                        f"certificate ok {c.ok}, rho_converged {c.rho_converged}")
    if msgs:
        run.fail("perron", i, "; ".join(msgs) + f" — {case.description}")
