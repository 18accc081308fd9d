import numpy as np
import pytest

from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.qp.problem import QPProblem, Residuals


@pytest.mark.parametrize(
    ("kwargs", "err", "match"),
    [
        (dict(P=np.ones((2, 3)), q=np.zeros(2)), DimensionError, "square"),
        (dict(P=np.eye(2), q=np.zeros(3)), DimensionError, "length 2"),
        (dict(P=np.eye(2), q=[np.nan, 0.0]), ValidationError, "NaN"),
        (dict(P=np.eye(2), q=np.zeros(2), G=np.ones((1, 2))), ValidationError, "together"),
        (dict(P=np.eye(2), q=np.zeros(2), G=np.ones((1, 3)), h=[0.0]), DimensionError, "G"),
        (dict(P=np.eye(2), q=np.zeros(2), A=np.ones((1, 2)), b=[np.inf]), ValidationError, "b"),
        (dict(P=np.eye(2), q=np.zeros(2), lb=[1.0, 0.0], ub=[0.0, 1.0]), ValidationError, "[0]"),
    ],
)
def test_validation_errors(kwargs, err, match):
    with pytest.raises(err, match=match.replace("[", r"\[").replace("]", r"\]")):
        QPProblem(**kwargs)


def test_infinite_h_and_bounds_allowed_and_symmetrised():
    p = QPProblem([[2.0, 1.0], [0.0, 2.0]], [0.0, 0.0], G=[[1.0, 0.0]], h=[np.inf], ub=[np.inf, 1])
    np.testing.assert_array_equal(p.P, [[2.0, 0.5], [0.5, 2.0]])
    G, h = p.as_inequalities()
    np.testing.assert_array_equal(G, [[1.0, 0.0], [0.0, 1.0]])
    np.testing.assert_array_equal(h, [np.inf, 1.0])


def test_residuals_hand_computed():
    # min ½(x1² + x2²) − x1 s.t. x1 + x2 ≤ 0.5, x1 − x2 = 0.1, 0 ≤ x ≤ 0.2
    p = QPProblem(
        np.eye(2), [-1.0, 0.0], G=[[1.0, 1.0]], h=[0.5], A=[[1.0, -1.0]], b=[0.1],
        lb=[0.0, 0.0], ub=[0.2, 0.2],
    )
    x = np.array([0.3, 0.1])  # violates ub by 0.1, Gx − h = −0.1, Ax − b = 0.1
    r = p.residuals(x)
    assert r.primal == pytest.approx(0.1)
    assert r.dual == pytest.approx(0.7)  # Px + q = (−0.7, 0.1)
    assert r.gap == pytest.approx(abs(0.09 + 0.01 - 0.3))  # |xᵀPx + qᵀx|
    z, y, z_box = np.array([0.5]), np.array([0.2]), np.array([0.3, -0.4])
    r = p.residuals(x, z, y, z_box)
    grad = x + p.q + p.G.T @ z + p.A.T @ y + z_box  # (0.3, −0.1)
    assert r.dual == pytest.approx(np.max(np.abs(grad)))
    # gap = |xᵀPx + qᵀx + hᵀz + bᵀy + lbᵀmin(z_box,0) + ubᵀmax(z_box,0)|
    assert r.gap == pytest.approx(abs(-0.2 + 0.25 + 0.02 + 0.0 + 0.2 * 0.3))


def test_residuals_ignore_infinite_rows_and_nan_point():
    p = QPProblem(np.eye(1), [0.0], G=[[1.0], [1.0]], h=[np.inf, 1.0], lb=[-np.inf])
    assert p.residuals(np.array([2.0])).primal == pytest.approx(1.0)
    assert p.residuals(np.array([0.5]), z=np.array([7.0, 0.0])).gap == pytest.approx(0.25)
    assert p.residuals(np.array([np.nan])) == Residuals(np.inf, np.inf, np.inf)
    with pytest.raises(DimensionError):
        p.residuals(np.zeros(2))


def test_within_and_convexity():
    assert Residuals(1e-7, 1e-7, 1e-3).within(1e-6) is False
    assert Residuals(1e-7, 1e-7, 1e-3).within(1e-6, gap_tol=1e-2) is True
    assert QPProblem(np.diag([1.0, 0.0]), [0.0, 0.0]).is_convex()
    assert not QPProblem(np.diag([1.0, -1e-3]), [0.0, 0.0]).is_convex()


@pytest.mark.parametrize("sparse", [False, True])
def test_blockwise_eigenvalues_equal_the_dense_ones(sparse):
    """A block-diagonal P (permuted, so the blocks interleave) gives the dense eigenvalues, and
    one slightly negative block makes the whole problem non-convex."""
    import scipy.sparse as sp

    from mpc_casadi.qp.problem import symmetric_eigenvalues

    rng = np.random.default_rng(3)
    blocks = []
    for k in rng.integers(1, 7, 60):
        M = rng.standard_normal((k, k))
        blocks.append(M @ M.T)
    P = sp.block_diag(blocks).tocsr()
    perm = rng.permutation(P.shape[0])
    P = P[perm][:, perm]
    assert P.shape[0] >= 64  # the block path, not the small dense one
    Pm = P if sparse else P.toarray()
    dense = np.linalg.eigvalsh(P.toarray())
    np.testing.assert_allclose(np.sort(symmetric_eigenvalues(Pm)), dense, atol=1e-10)
    assert QPProblem(Pm, np.zeros(P.shape[0])).is_convex()
    bad = sp.block_diag([*blocks, np.array([[-1e-3]])]).tocsr()
    assert not QPProblem(bad if sparse else bad.toarray(), np.zeros(bad.shape[0])).is_convex()
    assert QPProblem(bad, np.zeros(bad.shape[0])).min_eigenvalue() == pytest.approx(-1e-3)
