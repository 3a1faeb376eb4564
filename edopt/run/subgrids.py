"""The subgrid systems of the clipped loop, advanced exactly over one step.

With x_r = [χ, P_M, P_UG] the clipped loop reads x_r' = A x_r − E Ṗ with
E = [diag(1 − b̄); 𝒬ᵀ diag(b̄); 0], so y = x_r + E P obeys the *fixed* linear system
y' = A y − A E P(t) driven by the clipped outputs P(t) (eqs. (pm2), (ER1), (agg), (ci2)).
A is block diagonal by subgrid (L̃ and 𝒬ᵀB̃ act within a subgrid) except for the UG rows,
which only receive: each subgrid's local system [z_j, w_j, u_j] is small.

:class:`SubgridSystems` checks that structure on the matrices, batches the subgrids by
size, and advances y over a step h exactly: y(h) = e^{hA} y(0) + Σ_r Ψ_r p_r with
Ψ_r = ∫_0^h e^{A(h−s)}(−AE)s^r ds per subgrid, p_r the Taylor coefficients of P.
Subgrids with identical local blocks (F_loc, G_loc) share one (n_j+1)-row propagator,
applied to all of them as one GEMM; their UG rows differ only by the coupling c_j (the UG
rows read c_j·P_M,j), so the UG response is Σ_q U_q (Σ_j c_jq x_j) through μ unit templates
U_q; other subgrids go through per-subgrid stacks (einsum).  The propagators are cached per
step length.  A switch at s* inside the step adds the response of its own subgrid to its
input σ(p_i(s) − limit) on [s*, h] (:meth:`SubgridSystems.respond`).

Used by :mod:`edopt.run.clipped`; imports :mod:`edopt.run.taylor` (R_CAP, amax) and
:mod:`edopt.errors`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from ..errors import OptionError
from .taylor import R_CAP, amax

__all__ = ["CACHE_BYTES", "SHARE_MIN", "THETA_MAX", "Batch", "SubgridSystems", "phi_psi"]

#: Largest ‖h A_j‖∞ of a step (the φ-function and correction series are summed directly;
#: their rounding grows like e^θ·eps, 3e-13 at 8).
THETA_MAX = 8.0
#: Subgrids with identical local blocks share one propagator from this many on.
SHARE_MIN = 8
#: Bound on the memory of the cached propagators [bytes].
CACHE_BYTES = 256 * 2**20


def phi_psi(F: np.ndarray, G: np.ndarray, h: float, K: int):
    """Φ = e^{hF} and Ψ_k = ∫_0^h e^{F(h−s)} G s^k ds (k < K) for a stack of blocks.

    F (B, d, d), G (B, d, s) with ‖hF‖∞ <= THETA_MAX: φ_K(hF) by its series, then
    φ_k = hF φ_{k+1} + I/k! down to φ_0 = e^{hF}, and Ψ_k = k! h^{k+1} φ_{k+1}(hF) G.
    Returns Φ (B, d, d) and Ψ (K, B, d, s).
    """
    Z = h * F
    d = F.shape[1]
    eye = np.broadcast_to(np.eye(d), Z.shape)
    th = max(h * float(np.abs(F).sum(axis=2).max(initial=0.0)), 1e-300)
    phi = eye / math.factorial(K)
    T = phi.copy()
    for j in range(1, 200):
        T = Z @ T / (j + K)
        phi = phi + T
        if th ** j * math.factorial(K) / math.factorial(j + K) < 1e-18:
            break
    Psi = np.empty((K,) + G.shape)
    for k in range(K - 1, -1, -1):
        Psi[k] = math.factorial(k) * h ** (k + 1) * (phi @ G)
        phi = Z @ phi + eye / math.factorial(k)
    return phi, Psi


@dataclass(eq=False)
class Batch:
    """Subgrids of one size s propagated together.

    ``shared``: every member has the same local block (F_loc, G_loc, e), so one
    (s+1)-row propagator serves all (a GEMM) and the UG rows go through μ templates
    weighted by each member's UG coupling c_j; otherwise per-member stacks (einsum).
    """

    s: int
    J: np.ndarray      # subgrids (G,)
    dgs: np.ndarray    # (G, s) DG indices
    loc: np.ndarray    # (G, s + 1) indices in y of [χ of the DGs, P_M,j]
    C: np.ndarray      # (G, μ) UG coupling: the UG rows read c_j·P_M,j
    Floc: np.ndarray   # (1 or G, s+1, s+1)
    Gloc: np.ndarray   # (1 or G, s+1, s)
    Evec: np.ndarray   # (1 or G, s): P_M,j = y_w − e·P_j
    shared: bool
    norm: float = 0.0


class SubgridSystems:
    """The y-system y' = A y + G P(t) of the clipped loop, split into subgrid batches.

    Parameters
    ----------
    p : Problem
    A : sparse (n + m + μ, n + m + μ)
        The loop's rows and columns of [χ, P_M, P_UG] (power coordinates).
    G : sparse (n + m + μ, n)
        −A E, the input matrix of the clipped outputs.
    E : sparse (n + m + μ, n)
        [diag(1 − b̄); 𝒬ᵀ diag(b̄); 0]: y = x_r + E P.

    Raises
    ------
    OptionError
        A couples two subgrids, the UG rows read χ, or G is not subgrid-local.
    """

    def __init__(self, p, A, G, E):
        n, m, mu = p.n, p.m, p.mu
        self.n, self.m, self.mu = n, m, mu
        self.E = E
        sub = np.asarray(p.dg_subgrid)
        sizes = np.bincount(sub, minlength=m)
        order = np.argsort(sub, kind="stable")
        first = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        pos = np.empty(n, int)
        pos[order] = np.arange(n) - first[sub[order]]
        # every y entry's subgrid (−1: UG) and its place in the subgrid's local system
        ysub = np.concatenate([sub, np.arange(m), np.full(mu, -1)])
        yloc = np.concatenate([pos, sizes, np.zeros(mu, int)])
        ug = np.arange(n + m + mu) >= n + m
        lay = {"sub": sub, "pos": pos, "ysub": ysub, "yloc": yloc, "ug": ug,
               "A": A.tocoo(), "G": G.tocoo(), "E": E.tocoo()}
        self._check(lay)
        self.A_UU = A[n + m:, n + m:].toarray()
        Ac = lay["A"]
        Cfull = np.zeros((m, mu))  # the UG rows' coupling c_j to P_M,j
        sel = ug[Ac.row] & (Ac.col >= n) & (Ac.col < n + m)
        np.add.at(Cfull, (Ac.col[sel] - n, Ac.row[sel] - (n + m)), Ac.data[sel])
        self.batches: list[Batch] = []
        for s in np.unique(sizes):
            J = np.flatnonzero(sizes == s)
            if s > 0:
                dgs = order[first[J][:, None] + np.arange(s)[None, :]]
                self.batches += self._batches(int(s), J, dgs, Cfull, lay)
        self.pos = pos
        self._index()
        self._cache: dict[float, tuple] = {}

    def _check(self, lay) -> None:
        """The structure the batches rely on (eqs. (pm2), (ER1), (agg), (ci2))."""
        n = self.n
        ug, ysub = lay["ug"], lay["ysub"]
        r, c, v = lay["A"].row, lay["A"].col, lay["A"].data
        nz = v != 0
        if np.any(nz & ~ug[r] & (ug[c] | (ysub[r] != ysub[c]))):
            raise OptionError("Mp: the estimator/P_M rows couple two subgrids or read P_UG; "
                              "L̃ and 𝒬ᵀB̃ must act within each subgrid (eqs. (pm2), (ER1))")
        if np.any(nz & ug[r] & (c < n)):
            raise OptionError("Mp: the UG rows read χ; eqs. (agg), (ci2) read P_M only")
        gr, gcol, gv = lay["G"].row, lay["G"].col, lay["G"].data
        if np.any((gv != 0) & ~ug[gr] & (ysub[gr] != lay["sub"][gcol])):
            raise OptionError("Mp: the input of subgrid systems is not subgrid-local")

    def _batches(self, s: int, J: np.ndarray, dgs: np.ndarray, Cfull: np.ndarray,
                 lay) -> list[Batch]:
        """The batches of the subgrids J of size s: a shared one per class of at least
        :data:`SHARE_MIN` identical local blocks, one per-member batch for the rest."""
        n, m = self.n, self.m
        ug, ysub, yloc, sub, pos = lay["ug"], lay["ysub"], lay["yloc"], lay["sub"], lay["pos"]
        Ac, Gc, Ec = lay["A"], lay["G"], lay["E"]
        r, c, v = Ac.row, Ac.col, Ac.data
        gr, gcol, gv = Gc.row, Gc.col, Gc.data
        gi = np.full(m, -1)
        gi[J] = np.arange(len(J))
        Floc = np.zeros((len(J), s + 1, s + 1))
        sel = ~ug[r] & (gi[np.maximum(ysub[r], 0)] >= 0) & (v != 0)
        np.add.at(Floc, (gi[ysub[r[sel]]], yloc[r[sel]], yloc[c[sel]]), v[sel])
        Gloc = np.zeros((len(J), s + 1, s))
        sel = ~ug[gr] & (gi[sub[gcol]] >= 0)
        np.add.at(Gloc, (gi[sub[gcol[sel]]], yloc[gr[sel]], pos[gcol[sel]]), gv[sel])
        Evec = np.zeros((len(J), s))
        sel = (Ec.row >= n) & (Ec.row < n + m) & (gi[np.clip(Ec.row - n, 0, m - 1)] >= 0)
        np.add.at(Evec, (gi[Ec.row[sel] - n], pos[Ec.col[sel]]), Ec.data[sel])
        loc = np.concatenate([dgs, (n + J)[:, None]], axis=1)
        key = np.concatenate([Floc.reshape(len(J), -1), Gloc.reshape(len(J), -1), Evec],
                             axis=1)
        if np.all(key == key[0]):  # the common case: one class (no sort of the rows)
            cls, cnt = np.zeros(len(J), int), np.array([len(J)])
        else:
            _, cls, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
            cls = cls.ravel()
        out = []
        rest = np.zeros(len(J), bool)
        for q in range(len(cnt)):
            mem = np.flatnonzero(cls == q)
            if cnt[q] >= SHARE_MIN:
                k0 = mem[0]
                out.append(Batch(s, J[mem], dgs[mem], loc[mem], Cfull[J[mem]],
                                 Floc[k0:k0 + 1], Gloc[k0:k0 + 1], Evec[k0:k0 + 1], True))
            else:
                rest[mem] = True
        if rest.any():
            mem = np.flatnonzero(rest)
            out.append(Batch(s, J[mem], dgs[mem], loc[mem], Cfull[J[mem]],
                             Floc[mem], Gloc[mem], Evec[mem], False))
        return out

    def _index(self) -> None:
        """Each subgrid's batch and row in it, the blocks' norms and the longest step."""
        m = self.m
        sub_batch = np.full(m, -1)
        sub_row = np.full(m, -1)
        for b_i, b in enumerate(self.batches):
            sub_batch[b.J] = b_i
            sub_row[b.J] = np.arange(len(b.J))
            Ff, _ = self.full(b, np.arange(len(b.J)))
            b.norm = float(np.abs(Ff).sum(axis=2).max(initial=0.0))
            if b.shared:
                Ft, _ = self.template(b)
                b.norm = max(b.norm, float(np.abs(Ft).sum(axis=2).max(initial=0.0)))
        self.sub_batch, self.sub_row = sub_batch, sub_row
        self.F_norm = max((b.norm for b in self.batches), default=0.0)
        self.F_norm = max(self.F_norm, float(np.abs(self.A_UU).sum(axis=1).max(initial=0.0)))
        #: the longest step with ‖h A_j‖∞ <= THETA_MAX
        self.h_max = THETA_MAX / self.F_norm if self.F_norm > 0 else np.inf

    def full(self, b: Batch, rows: np.ndarray):
        """Full blocks [ξ_j (s+1); u (μ)] of the members ``rows`` of a batch:
        F = [[F_loc, 0], [c_j e_wᵀ, A_UU]], G = [[G_loc], [−c_j eᵀ]]."""
        s, mu = b.s, self.mu
        k = len(rows)
        pick = (lambda X: np.broadcast_to(X[0], (k,) + X.shape[1:])) if b.shared else \
            (lambda X: X[rows])
        F = np.zeros((k, s + 1 + mu, s + 1 + mu))
        F[:, :s + 1, :s + 1] = pick(b.Floc)
        F[:, s + 1:, s] = b.C[rows]
        F[:, s + 1:, s + 1:] = self.A_UU
        G = np.zeros((k, s + 1 + mu, s))
        G[:, :s + 1] = pick(b.Gloc)
        G[:, s + 1:] = -b.C[rows][:, :, None] * pick(b.Evec)[:, None, :]
        return F, G

    def template(self, b: Batch):
        """The shared block with μ unit UG templates: [ξ (s+1); U_q (μ) for q < μ], where
        U_q' = A_UU U_q + e_q (ξ_w − e·P); member j's UG response is Σ_q c_jq U_q."""
        s, mu = b.s, self.mu
        d = s + 1 + mu * mu
        F = np.zeros((1, d, d))
        F[0, :s + 1, :s + 1] = b.Floc[0]
        G = np.zeros((1, d, s))
        G[0, :s + 1] = b.Gloc[0]
        for q in range(mu):
            o = s + 1 + q * mu
            F[0, o:o + mu, o:o + mu] = self.A_UU
            F[0, o + q, s] = 1.0
            G[0, o + q] = -b.Evec[0]
        return F, G

    def propagators(self, h: float):
        """Per batch the propagators of step h, and e^{hA_UU} (cached per step length)."""
        key = float(f"{h:.13g}")
        if key in self._cache:
            return self._cache[key]
        K = R_CAP + 1
        s_, mu = None, self.mu
        out = []
        eUU = None
        for b in self.batches:
            s_ = b.s
            if b.shared:
                F, G = self.template(b)
                Phi, Psi = phi_psi(F, G, h, K)
                Phi, Psi = Phi[0], Psi[:, 0]
                U = s_ + 1 + np.arange(mu * mu)
                # (ξ rows) and templates [q, a, ...]
                out.append((Phi[:s_ + 1, :s_ + 1], Psi[:, :s_ + 1],
                            Phi[U, :s_ + 1].reshape(mu, mu, s_ + 1),
                            Psi[:, U].reshape(K, mu, mu, s_)))
                if eUU is None:
                    eUU = Phi[s_ + 1:s_ + 1 + mu, s_ + 1:s_ + 1 + mu].copy()
            else:
                F, G = self.full(b, np.arange(len(b.J)))
                Phi, Psi = phi_psi(F, G, h, K)
                out.append((Phi[:, :s_ + 1, :s_ + 1], Psi[:, :, :s_ + 1],
                            Phi[:, s_ + 1:, :s_ + 1], Psi[:, :, s_ + 1:]))
                if eUU is None:
                    eUU = Phi[0, s_ + 1:, s_ + 1:].copy()
        if eUU is None:
            eUU = sla.expm(h * self.A_UU)
        size = sum(sum(a.nbytes for a in o) for o in out)
        if len(self._cache) > 16 or size * (len(self._cache) + 1) > CACHE_BYTES:
            self._cache.clear()
        self._cache[key] = (out, eUU)
        return out, eUU

    def advance(self, Pin: np.ndarray, y: np.ndarray, h: float) -> np.ndarray:
        """y at the end of a step h from y, the input P(s) = Σ_r Pin[r] s^r (the clipped
        outputs' Taylor coefficients with the statuses at the step start)."""
        n, m = self.n, self.m
        props, eUU = self.propagators(h)
        R1 = Pin.shape[0]
        u_new = eUU @ y[n + m:]
        y_new = y.copy()
        for b, (Phl, Psl, TPh, TPs) in zip(self.batches, props):
            Yl = y[b.loc]
            P3 = Pin[:, b.dgs]  # (R+1, G, s)
            if b.shared:
                Yn = Yl @ Phl.T + np.tensordot(P3, Psl[:R1], axes=([0, 2], [0, 2]))
                Zy = b.C.T @ Yl
                Zp = np.einsum("gq,rgs->qrs", b.C, P3)
                u_new += np.einsum("qab,qb->a", TPh, Zy) + \
                    np.einsum("rqas,qrs->a", TPs[:R1], Zp)
            else:
                Yn = np.einsum("gab,gb->ga", Phl, Yl) + \
                    np.einsum("rgas,rgs->ga", Psl[:R1], P3)
                u_new += np.einsum("gab,gb->a", TPh, Yl) + \
                    np.einsum("rgas,rgs->a", TPs[:R1], P3)
            y_new[b.loc] = Yn
        y_new[n + m:] = u_new
        return y_new

    def respond(self, dgs: np.ndarray, sub: np.ndarray, C: np.ndarray, tau: np.ndarray,
                y: np.ndarray) -> None:
        """Add to y the response over [0, τ_k] of subgrid sub[k] to the input polynomial
        Σ_r C[r, k] σ^r on DG dgs[k] (a switch's change of its output, re-centred at the
        switch), from rest; a small Taylor recursion per switch."""
        n, m = self.n, self.m
        bat = self.sub_batch[sub]
        for b_i, b in enumerate(self.batches):
            sel = np.flatnonzero(bat == b_i)
            if len(sel) == 0:
                continue
            F, Gf = self.full(b, self.sub_row[sub[sel]])
            F = F * tau[sel][:, None, None]
            gcol = Gf[np.arange(len(sel)), :, self.pos[dgs[sel]]]
            cs = C[:, sel] * (tau[sel][None, :] ** np.arange(C.shape[0])[:, None])
            R = cs.shape[0] - 1
            th = max(float(np.abs(F).sum(axis=2).max(initial=0.0)), 1e-300)
            term = np.zeros_like(gcol)
            tot = np.zeros_like(gcol)
            # f' = A f + g c(σ), f(0) = 0, on σ ∈ [0, τ]; term_q = f_q τ^q:
            # term_{q+1} = (τA term_q + g c_q τ^{q+1})/(q+1); past the input's degree the
            # terms shrink by th/(q+1) each, so stop when they are below rounding
            # (tested every 4th term: each test costs as much as a term)
            for q in range(400):
                nxt = np.einsum("kab,kb->ka", F, term)
                if q <= R:
                    nxt += gcol * (cs[q] * tau[sel])[:, None]
                term = nxt / (q + 1)
                tot += term
                if q > R and q % 4 == 0 and th / (q + 2) < 0.5 and \
                        amax(term) <= 1e-17 * amax(tot):
                    break
            s1 = b.s + 1
            np.add.at(y, b.loc[self.sub_row[sub[sel]]], tot[:, :s1])
            y[n + m:] += tot[:, s1:].sum(axis=0)
