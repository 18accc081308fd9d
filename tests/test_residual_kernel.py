"""The compiled QPProblem.residuals against a straightforward NumPy reference kept here."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from mpc_casadi.qp import _residual_kernel
from mpc_casadi.qp.problem import QPProblem, Residuals

pytestmark = pytest.mark.skipif(_residual_kernel.load() is None, reason="no C compiler")

FIELDS = ("primal", "dual", "gap", "objective", "complementarity", "sign", "z_sign",
          "primal_scale", "dual_scale", "gap_scale")


def _fin(v: np.ndarray) -> np.ndarray:
    return v[np.isfinite(v)]


def _amax(v: np.ndarray) -> float:
    return float(np.max(np.abs(v))) if v.size else 0.0


def reference(p: QPProblem, x, z=None, y=None, zb=None) -> dict[str, float]:
    """QPProblem.residuals written out plainly: every term from its definition."""
    x = np.asarray(x, dtype=float)
    if not np.isfinite(x).all():
        return dict(primal=np.inf, dual=np.inf, gap=np.inf)
    n = p.n
    Px = p.P @ x
    grad = Px + p.q
    xPx, qx = float(x @ Px), float(p.q @ x)
    gap, primal, compl, sign, z_sign = xPx + qx, 0.0, 0.0, 0.0, 0.0
    p_scale, d_scale, g_scale = 0.0, max(_amax(Px), _amax(p.q)), max(abs(xPx), abs(qx))
    if p.G is not None and p.m_ineq:
        Gx = p.G @ x
        slack = p.h - Gx
        fin = np.isfinite(p.h)
        primal = max(primal, float(np.max(Gx - p.h)))
        p_scale = max(p_scale, _amax(Gx), _amax(_fin(p.h)))
        if z is not None:
            z = np.asarray(z, dtype=float)
            z_sign = -float(np.min(z))
            if z_sign < 0 or np.any(z != 0):
                grad = grad + p.G.T @ z
                d_scale = max(d_scale, _amax(p.G.T @ z))
                hz = float(np.sum(p.h[fin] * z[fin]))
                gap += hz
                g_scale = max(g_scale, abs(hz))
                compl = max(compl, _amax(z[fin] * slack[fin]))
                if not fin.all():
                    sign = max(sign, _amax(z[~fin]))
            sign = max(sign, z_sign)
    if p.A is not None and p.m_eq:
        Ax = p.A @ x
        primal = max(primal, _amax(Ax - p.b))
        p_scale = max(p_scale, _amax(Ax), _amax(p.b))
        if y is not None:
            grad = grad + p.A.T @ y
            d_scale = max(d_scale, _amax(p.A.T @ y))
            gap += float(p.b @ y)
            g_scale = max(g_scale, abs(float(p.b @ y)))
    if p.lb is not None or p.ub is not None:
        p_scale = max(p_scale, _amax(x))
    if p.lb is not None:
        primal = max(primal, float(np.max(p.lb - x)))
        p_scale = max(p_scale, _amax(_fin(p.lb)))
    if p.ub is not None:
        primal = max(primal, float(np.max(x - p.ub)))
        p_scale = max(p_scale, _amax(_fin(p.ub)))
    if zb is not None and (p.lb is not None or p.ub is not None) and np.any(zb != 0):
        grad = grad + zb
        d_scale = max(d_scale, _amax(zb))
        for bound, mult, s in ((p.ub, np.maximum(zb, 0), 1.0), (p.lb, np.minimum(zb, 0), -1.0)):
            if bound is None:
                sign = max(sign, _amax(mult))
                continue
            fin = np.isfinite(bound)
            term = float(np.sum(bound[fin] * mult[fin]))
            gap += term
            g_scale = max(g_scale, abs(term))
            compl = max(compl, _amax(mult[fin] * s * (bound[fin] - x[fin])))
            if not fin.all():
                sign = max(sign, _amax(mult[~fin]))
    return dict(primal=primal, dual=_amax(grad) if n else 0.0, gap=abs(gap),
                objective=0.5 * xPx + qx, complementarity=compl, sign=sign, z_sign=z_sign,
                primal_scale=p_scale, dual_scale=d_scale, gap_scale=g_scale)


def _close(res: Residuals, ref: dict[str, float]) -> None:
    for name, want in ref.items():
        got = getattr(res, name)
        assert got == pytest.approx(want, rel=1e-12, abs=1e-13 * (1 + abs(want))), name


def _random_problem(rng, n, mG, mA, lb, ub, inf_rows):
    M = rng.standard_normal((n, n))
    kw = {}
    if mG:
        h = rng.standard_normal(mG)
        if inf_rows:
            h[rng.integers(0, mG, size=max(1, mG // 4))] = np.inf
        kw.update(G=rng.standard_normal((mG, n)), h=h)
    if mA:
        kw.update(A=rng.standard_normal((mA, n)), b=rng.standard_normal(mA))
    if lb:
        v = -1.0 - rng.random(n)
        if inf_rows:
            v[0] = -np.inf
        kw["lb"] = v
    if ub:
        v = 1.0 + rng.random(n)
        if inf_rows:
            v[-1] = np.inf
        kw["ub"] = v
    return QPProblem(M @ M.T, rng.standard_normal(n), **kw)


@pytest.mark.parametrize("structure", [
    (6, 0, 0, False, False, False), (6, 9, 0, False, False, False),
    (6, 9, 0, False, False, True), (5, 4, 2, True, True, True), (5, 0, 2, True, False, False),
    (4, 3, 0, False, True, True), (7, 12, 3, True, True, False), (16, 64, 0, False, False, False),
])
def test_kernel_equals_reference(structure):
    rng = np.random.default_rng(abs(hash(structure)) % 2**32)
    p = _random_problem(rng, *structure)
    assert p._kernel()
    n = p.n
    for trial in range(25):
        x = rng.standard_normal(n) * (10.0 ** rng.integers(-3, 3))
        z = rng.standard_normal(p.m_ineq) if p.G is not None else None
        if z is not None and trial % 3 == 0:
            z = np.abs(z) * (rng.random(p.m_ineq) < 0.3)  # mostly zero, non-negative
        if z is not None and trial % 7 == 0:
            z = np.zeros(p.m_ineq)
        y = rng.standard_normal(p.m_eq) if p.A is not None else None
        zb = rng.standard_normal(n) if trial % 2 else None
        res = p.residuals(x, z, y, zb)
        _close(res, reference(p, x, z, y, zb))
        fallback = p._residuals_numpy(x, z, y, zb)  # the NumPy code agrees too
        _close(res, {k: getattr(fallback, k) for k in FIELDS})
        assert res.data_norm == pytest.approx(
            max([_amax(_fin(v)) for v in (p.h, p.b, p.lb, p.ub) if v is not None] + [0.0]))
        assert res.q_norm == pytest.approx(_amax(p.q))


def test_kernel_non_finite_and_nan_multipliers():
    rng = np.random.default_rng(3)
    p = _random_problem(rng, 5, 6, 0, True, True, True)
    x = rng.standard_normal(5)
    bad = x.copy()
    bad[2] = np.nan
    res = p.residuals(bad, np.zeros(6))
    assert (res.primal, res.dual, res.gap) == (np.inf, np.inf, np.inf)
    z = np.abs(rng.standard_normal(6))
    z[1] = np.nan
    res = p.residuals(x, z)
    ref = p._residuals_numpy(x, z, None, None)
    assert np.isnan(res.dual) and np.isnan(ref.dual)
    for name in ("primal", "complementarity", "sign", "primal_scale", "dual_scale"):
        a, b = getattr(res, name), getattr(ref, name)
        assert a == pytest.approx(b, rel=1e-12) or (np.isnan(a) and np.isnan(b)), name
    with pytest.raises(ValueError, match="length"):
        p.residuals(x, np.ones(3))


def test_kernel_follows_updates_and_pickles():
    rng = np.random.default_rng(5)
    p = _random_problem(rng, 4, 5, 0, False, False, False)
    x, z = rng.standard_normal(4), np.abs(rng.standard_normal(5))
    p.residuals(x, z)
    q = p.with_vectors({"h": p.h + 1.0, "q": -p.q})
    assert q._kernel() is p._kernel()  # shared: same matrices
    _close(q.residuals(x, z), reference(q, x, z))
    _close(p.residuals(x, z), reference(p, x, z))
    p.h[0] += 2.0  # changed in place: the kernel copies the vectors on every call
    _close(p.residuals(x, z), reference(p, x, z))
    r = pickle.loads(pickle.dumps(q))
    assert "_residual_kernel" not in r.__getstate__()
    _close(r.residuals(x, z), reference(q, x, z))
