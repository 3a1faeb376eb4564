"""The one Arnoldi propagation (edopt.run.krylov) against dense expm: its breakdown rule and
its a posteriori estimate, for the krylov route and the clipped loop's tail alike."""
import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from edopt.run.krylov import krylov_affine, krylov_windows
from edopt.run.linear import propagate_linear


def _dense(M, g, x0, ts):
    N = len(x0)
    aug = np.zeros((N + 1, N + 1))
    aug[:N, :N] = M.toarray()
    aug[:N, N] = g
    return np.array([(sla.expm(aug * t) @ np.append(x0, 1.0))[:N] for t in ts])


def test_an_invariant_start_breaks_down_after_one_step_and_is_exact():
    M = sp.diags_array(-np.arange(1.0, 51.0)).tocsr()
    x0 = np.zeros(50)
    g = np.zeros(50)
    g[3] = 2.0  # r0 = g is an eigenvector: span{r0} is invariant
    ts = np.linspace(0.0, 5.0, 11)
    out = np.empty((len(ts), 50))
    assert krylov_affine(M, g, x0, ts, out) == 1
    np.testing.assert_allclose(out, _dense(M, g, x0, ts), rtol=0, atol=1e-13)


def test_a_large_nearly_stationary_state_is_not_frozen():
    """Breakdown is judged against ‖M‖, not the state: from x = x* + δ with ‖x*‖ = 1e8 the
    slow motion of δ is resolved (the regression of the krylov route)."""
    rng = np.random.default_rng(0)
    N = 60
    A = rng.normal(size=(N, N)) / np.sqrt(N)
    M = sp.csr_array(A - (np.abs(np.linalg.eigvals(A)).max() + 0.1) * np.eye(N))
    xs = 1e8 * rng.uniform(1, 2, N)
    g = -(M @ xs)
    x0 = xs + 0.05 * rng.normal(size=N)
    ts = np.linspace(0.0, 40.0, 41)
    ref = _dense(M, g, x0, ts)
    out = np.empty_like(ref)
    assert krylov_affine(M, g, x0, ts, out) is not None
    np.testing.assert_allclose(out - xs, ref - xs, rtol=0, atol=1e-3)
    np.testing.assert_allclose(propagate_linear(M, g, x0, ts, "krylov").T, ref, rtol=0, atol=1e-3)


def test_too_small_a_basis_gives_none_and_windows_subdivide(monkeypatch):
    from edopt.run import krylov
    rng = np.random.default_rng(1)
    N = 100
    M = sp.csr_array(sp.random(N, N, density=0.03, random_state=1) - 3 * sp.eye(N))
    g = rng.normal(size=N)
    x0 = rng.normal(size=N)
    ts = np.linspace(0.0, 20.0, 41)
    out = np.empty((len(ts), N))
    assert krylov_affine(M, g, x0, ts, out, dims=(2,)) is None
    monkeypatch.setattr(krylov, "KRYLOV_DIMS", (6, 12))  # the whole span needs more
    assert krylov_affine(M, g, x0, ts, out, dims=krylov.KRYLOV_DIMS) is None
    seen = []
    assert krylov_windows(M, g, x0, ts, out, seen.append)
    np.testing.assert_allclose(out, _dense(M, g, x0, ts), rtol=0, atol=1e-9)
    assert seen[-1] == 1.0
