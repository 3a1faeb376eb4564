"""edopt.util.matvec.MatVec: M @ x bit for bit, without scipy's dispatch (issue 30)."""
import numpy as np
import pytest
import scipy.sparse as sp

from edopt.util import matvec as mv


def _cases():
    rng = np.random.default_rng(4)
    for m, n, dens in ((1, 1, 1.0), (7, 3, 0.5), (40, 40, 0.1), (300, 200, 0.02), (5, 9, 0.0)):
        M = sp.random_array((m, n), density=dens, rng=rng, format="csr")
        M.data = rng.standard_normal(M.nnz) * 10.0 ** rng.integers(-8, 9, M.nnz)  # skewed
        yield M
        M32 = sp.csr_array((M.data, M.indices.astype(np.int32), M.indptr.astype(np.int32)),
                           shape=M.shape)
        yield M32
    # explicit zeros and duplicate-free unsorted indices: the kernel sums in stored order
    yield sp.csr_array((np.array([0.0, 1e16, 1.0, -1e16]), np.array([3, 0, 1, 2]),
                        np.array([0, 4])), shape=(1, 4))


def test_matvec_equals_scipy_bit_for_bit():
    rng = np.random.default_rng(5)
    count = 0
    for M in _cases():
        f = mv.MatVec(M)
        assert f._fast  # scipy's kernel is there (else this test checks only the fallback)
        for _ in range(3):
            x = rng.standard_normal(M.shape[1]) * 10.0 ** rng.integers(-5, 6, M.shape[1])
            y = f(x)
            np.testing.assert_array_equal(y, M @ x)
            count += 1
    assert count == 33


def test_matvec_reuses_its_output_and_falls_back(monkeypatch):
    M = sp.csr_array(np.array([[1.0, 2.0], [0.0, 3.0]]))
    f = mv.MatVec(M)
    y1 = f(np.array([1.0, 1.0]))
    assert y1.tolist() == [3.0, 3.0]
    y2 = f(np.array([2.0, 0.0]))
    assert y2 is y1 and y2.tolist() == [2.0, 0.0]  # the same buffer, overwritten
    monkeypatch.setattr(mv, "_csr_matvec", None)
    g = mv.MatVec(M)
    assert not g._fast and g(np.array([1.0, 1.0])).tolist() == [3.0, 3.0]


def test_subtract_combination_is_w_minus_hV_in_place_and_refuses_overlap():
    """w −= h @ V in w's own memory (C- and F-ordered V, strided w), equal to numpy's
    to rounding; a w that is a row of V is refused (gemv would read what it writes)."""
    from edopt.util.matvec import subtract_combination
    rng = np.random.default_rng(4)
    for V in (rng.random((6, 40)), np.asfortranarray(rng.random((6, 40)))):
        h = rng.random(6)
        for w in (rng.random(40), rng.random(80)[::2]):
            want = w - h @ V
            subtract_combination(V, h, w)
            np.testing.assert_allclose(w, want, rtol=1e-14, atol=1e-14)
    B = rng.random((5, 40))
    subtract_combination(B[:4], rng.random(4), B[4])  # the next row: fine
    with pytest.raises(ValueError, match="overlaps"):
        subtract_combination(B[:4], rng.random(4), B[3])
