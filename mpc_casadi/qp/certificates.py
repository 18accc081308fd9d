"""Infeasibility certificates of a QP: check one a backend gives, or compute one with an LP."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog

from mpc_casadi.qp.problem import QPProblem

CERT_RADIUS = 1e6
"""A primal certificate must rule out every point with ‖x‖∞ < CERT_RADIUS·(bound scale)."""
CERT_DUAL_TOL = 1e-9
"""Relative tolerance on P d = 0 and on the constraints along a dual-infeasibility direction d."""
CERT_DESCENT_TOL = 1e-6
"""A dual certificate must have qᵀd < −CERT_DESCENT_TOL·‖q‖∞·‖d‖∞."""


@dataclass(frozen=True)
class CertificateCheck:
    """Outcome of checking an infeasibility certificate.

    Attributes
    ----------
    valid
        The certificate proves the claim (within the documented tolerances).
    detail
        What was measured (or why it failed), for logs and ``QPSolution.info``.

    """

    valid: bool
    detail: str


def _bound_scale(p: QPProblem) -> float:
    vals = [np.abs(v[np.isfinite(v)]) for v in (p.h, p.b, p.lb, p.ub) if v is not None]
    vals = [v.max() for v in vals if v.size]
    return float(max(vals)) if vals else 0.0


def _box_radius(p: QPProblem) -> float:
    """max_i max(|lb_i|, |ub_i|) when every variable has both bounds finite, else inf."""
    if p.lb is None or p.ub is None or not (np.isfinite(p.lb).all() and np.isfinite(p.ub).all()):
        return np.inf
    return float(max(np.abs(p.lb).max(), np.abs(p.ub).max())) if p.n else 0.0


def check_primal_certificate(
    p: QPProblem,
    z: np.ndarray | None,
    y: np.ndarray | None,
    z_box: np.ndarray | None,
) -> CertificateCheck:
    r"""Check a Farkas certificate of primal infeasibility.

    With multipliers z ≥ 0 (rows of G with finite h), y (rows of A), and signed box multipliers
    z_box (positive part on finite upper bounds, negative part on finite lower bounds), every
    feasible x satisfies :math:`r^T x \le \sigma` with r = Gᵀz + Aᵀy + z_box and support
    σ = hᵀz + bᵀy + ubᵀmax(z_box, 0) + lbᵀmin(z_box, 0). So σ < 0 rules out every x with
    ‖x‖∞ < |σ|/‖r‖₁. The certificate is accepted when that radius is at least
    :data:`CERT_RADIUS` times the scale of the bound data, or covers the whole box when every
    variable is bounded (then the proof is exact). Multipliers of the wrong sign, or on infinite
    bounds, are dropped before the test (they cannot help a proof).
    """
    n = p.n
    r = np.zeros(n)
    sigma = 0.0
    size = 0.0
    if p.G is not None and z is not None:
        zc = np.where(np.isfinite(p.h), np.maximum(np.asarray(z, dtype=float), 0.0), 0.0)
        r += p.G.T @ zc
        sigma += float(np.where(zc > 0, p.h, 0.0) @ zc)
        size = max(size, float(zc.max(initial=0.0)))
    if p.A is not None and y is not None:
        yv = np.asarray(y, dtype=float)
        r += p.A.T @ yv
        sigma += float(p.b @ yv)
        size = max(size, float(np.abs(yv).max(initial=0.0)))
    if z_box is not None:
        zb = np.asarray(z_box, dtype=float)
        if p.ub is not None:
            up = np.where(np.isfinite(p.ub), np.maximum(zb, 0.0), 0.0)
            r += up
            sigma += float(np.where(up > 0, p.ub, 0.0) @ up)
            size = max(size, float(up.max(initial=0.0)))
        if p.lb is not None:
            lo = np.where(np.isfinite(p.lb), np.minimum(zb, 0.0), 0.0)
            r += lo
            sigma += float(np.where(lo < 0, p.lb, 0.0) @ lo)
            size = max(size, float(-lo.min(initial=0.0)))
    if not np.isfinite(sigma) or not np.all(np.isfinite(r)) or size <= 0.0:
        return CertificateCheck(False, "empty or non-finite certificate")
    if sigma >= 0.0:
        return CertificateCheck(False, f"support σ = {sigma:.3g} ≥ 0 proves nothing")
    r1 = float(np.abs(r).sum())
    radius = np.inf if r1 == 0.0 else -sigma / r1
    need = min(CERT_RADIUS * max(_bound_scale(p), np.finfo(float).tiny), _box_radius(p))
    detail = f"σ = {sigma:.3g}, ‖r‖₁ = {r1:.3g}: no feasible x with ‖x‖∞ < {radius:.3g}"
    return CertificateCheck(bool(radius >= need), detail + f" (needed {need:.3g})")


def check_dual_certificate(p: QPProblem, d: np.ndarray | None) -> CertificateCheck:
    """Check a direction of unboundedness: P d ≈ 0, qᵀd < 0 and every constraint holds along d.

    Along d (scaled to ‖d‖∞ = 1): ‖P d‖∞ ≤ :data:`CERT_DUAL_TOL`·‖P‖, G d ≤ tol·‖G‖ on rows with
    finite h, |A d| ≤ tol·‖A‖, d ≤ tol where ub is finite, d ≥ −tol where lb is finite, and
    qᵀd < −:data:`CERT_DESCENT_TOL`·‖q‖∞.
    """
    if d is None:
        return CertificateCheck(False, "no direction")
    d = np.asarray(d, dtype=float).reshape(-1)
    if d.shape[0] != p.n or not np.all(np.isfinite(d)) or not np.any(d):
        return CertificateCheck(False, "empty or non-finite direction")
    d = d / np.abs(d).max()
    tol = CERT_DUAL_TOL
    worst: list[tuple[str, float, float]] = [
        ("‖Pd‖", float(np.abs(p.P @ d).max()), tol * max(float(np.abs(p.P).max()), 1e-300))
    ]
    if p.G is not None and p.m_ineq:
        fin = np.isfinite(p.h)
        if fin.any():
            worst.append(("max Gd", float((p.G[fin] @ d).max()), tol * float(np.abs(p.G).max())))
    if p.A is not None and p.m_eq:
        worst.append(("‖Ad‖", float(np.abs(p.A @ d).max()), tol * float(np.abs(p.A).max())))
    if p.ub is not None and np.isfinite(p.ub).any():
        worst.append(("max d (upper bounds)", float(d[np.isfinite(p.ub)].max()), tol))
    if p.lb is not None and np.isfinite(p.lb).any():
        worst.append(("max −d (lower bounds)", float(-d[np.isfinite(p.lb)].min()), tol))
    qd = float(p.q @ d)
    worst.append(("qᵀd", qd, -CERT_DESCENT_TOL * float(np.abs(p.q).max())))
    bad = [f"{name} = {val:.3g} > {lim:.3g}" for name, val, lim in worst if not val <= lim]
    if not float(np.abs(p.q).max()) > 0:
        bad.append("q = 0: no descent direction")
    return CertificateCheck(not bad, "; ".join(bad) or f"qᵀd = {qd:.3g} with P d ≈ 0")


def find_primal_certificate(
    p: QPProblem, time_limit: float = 1.0
) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None] | None:
    """Compute a Farkas certificate with an LP (SciPy's HiGHS), or None if there is none.

    Solves min σ over z ≥ 0, y, z_box with Gᵀz + Aᵀy + z_box = 0 and the multipliers in the unit
    box: the optimum is negative exactly when the problem is primal infeasible.
    """
    n = p.n
    cols: list[np.ndarray] = []
    cost: list[np.ndarray] = []
    bounds: list[tuple[float, float]] = []
    idx: dict[str, np.ndarray] = {}

    def add(name: str, M: np.ndarray, c: np.ndarray, lo: float, hi: float) -> None:
        start = sum(c_.shape[0] for c_ in cost)
        idx[name] = np.arange(start, start + c.shape[0])
        cols.append(M)
        cost.append(c)
        bounds.extend([(lo, hi)] * c.shape[0])

    if p.G is not None and p.m_ineq:
        fin = np.flatnonzero(np.isfinite(p.h))
        idx["G_rows"] = fin
        add("z", p.G[fin].T, p.h[fin], 0.0, 1.0)
    if p.A is not None and p.m_eq:
        add("y", p.A.T, p.b, -1.0, 1.0)
    eye = np.eye(n)
    if p.ub is not None:
        fin = np.flatnonzero(np.isfinite(p.ub))
        idx["ub_rows"] = fin
        add("up", eye[:, fin], p.ub[fin], 0.0, 1.0)
    if p.lb is not None:
        fin = np.flatnonzero(np.isfinite(p.lb))
        idx["lb_rows"] = fin
        add("lo", -eye[:, fin], -p.lb[fin], 0.0, 1.0)
    if not cost or sum(c.shape[0] for c in cost) == 0:
        return None
    res = linprog(
        np.concatenate(cost), A_eq=np.hstack(cols), b_eq=np.zeros(n), bounds=bounds,
        method="highs", options={"time_limit": float(time_limit)},
    )
    if res.status != 0 or not res.fun < 0:
        return None
    v = res.x
    z = y = z_box = None
    if "z" in idx:
        z = np.zeros(p.m_ineq)
        z[idx["G_rows"]] = v[idx["z"]]
    if "y" in idx:
        y = v[idx["y"]]
    if "up" in idx or "lo" in idx:
        z_box = np.zeros(n)
        if "up" in idx:
            z_box[idx["ub_rows"]] += v[idx["up"]]
        if "lo" in idx:
            z_box[idx["lb_rows"]] -= v[idx["lo"]]
    return z, y, z_box


def find_dual_certificate(p: QPProblem, time_limit: float = 1.0) -> np.ndarray | None:
    """Compute a direction of unboundedness with an LP (SciPy's HiGHS), or None if there is none.

    Solves min qᵀd over ‖d‖∞ ≤ 1 with P d = 0, A d = 0, G d ≤ 0 (rows with finite h) and the sign
    of d fixed by the finite bounds.
    """
    n = p.n
    if not n:
        return None
    lo = np.full(n, -1.0)
    hi = np.full(n, 1.0)
    if p.ub is not None:
        hi[np.isfinite(p.ub)] = 0.0
    if p.lb is not None:
        lo[np.isfinite(p.lb)] = 0.0
    A_eq = [p.P] + ([p.A] if p.A is not None and p.m_eq else [])
    A_ub = None
    if p.G is not None and p.m_ineq and np.isfinite(p.h).any():
        A_ub = p.G[np.isfinite(p.h)]
    A_eq_m = np.vstack(A_eq)
    res = linprog(
        p.q, A_ub=A_ub, b_ub=None if A_ub is None else np.zeros(A_ub.shape[0]),
        A_eq=A_eq_m, b_eq=np.zeros(A_eq_m.shape[0]), bounds=list(zip(lo, hi, strict=True)),
        method="highs", options={"time_limit": float(time_limit)},
    )
    if res.status != 0 or not res.fun < 0:
        return None
    return np.asarray(res.x, dtype=float)
