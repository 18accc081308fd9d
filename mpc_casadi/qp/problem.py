"""The QP problem and solution types shared by every backend, with residuals computed here."""

from __future__ import annotations

import copy
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import scipy.sparse as sp

from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.core.validation import as_matrix, as_vector

CONVEXITY_TOL = 300.0 * float(np.finfo(float).eps)
"""Relative tolerance of the convexity check: λ_min(P) ≥ −CONVEXITY_TOL·‖P‖₂ (about 6.7e-14)."""


_KERNEL_KEY = "_residual_kernel"
"""Where a problem keeps its compiled residual kernel (shared by :meth:`QPProblem.with_vectors`)."""

MAX_MAGNITUDE = 1e150
"""Largest |finite entry| of any QP array: beyond it, products such as xᵀPx overflow double
precision (max ≈ 1.8e308), and solvers stall for minutes on such data (ProxQP: 26–78 s)."""


def check_magnitude(arr: np.ndarray, name: str) -> None:
    """Raise ValidationError when a finite entry of ``arr`` exceeds :data:`MAX_MAGNITUDE`."""
    if arr.size:
        a = np.abs(arr)
        big = (a > MAX_MAGNITUDE) & (a != np.inf)
        if big.any():
            idx = np.flatnonzero(big.reshape(-1))[:5].tolist()
            raise ValidationError(
                f"{name} has finite entries beyond ±{MAX_MAGNITUDE:g} (e.g. flat indices {idx}: "
                f"{arr.reshape(-1)[idx].tolist()}); scale the problem"
            )


def check_bound_vectors(
    *, h: np.ndarray | None = None, lb: np.ndarray | None = None, ub: np.ndarray | None = None
) -> None:
    """Reject impossible rows: h = −inf, lb = +inf, ub = −inf, lb > ub.

    Such a row has no point satisfying it, whatever the rest of the problem; the toolkit refuses
    it with a :class:`ValidationError` (at construction and at :meth:`QPBackend.update`) so that
    no backend ever sees it.
    """
    for name, vec, bad_value in (("h", h, -np.inf), ("lb", lb, np.inf), ("ub", ub, -np.inf)):
        if vec is not None and np.any(vec == bad_value):
            idx = np.flatnonzero(vec == bad_value).tolist()
            raise ValidationError(
                f"{name} is {bad_value} at indices {idx}: an impossible constraint row "
                f"(no x satisfies it); use a finite value, or +inf/-inf to drop a bound"
            )
    if lb is not None and ub is not None and np.any(lb > ub):
        bad = np.flatnonzero(lb > ub).tolist()
        raise ValidationError(f"lb must be ≤ ub; violated at indices {bad}")


@dataclass(frozen=True)
class QPProblem:
    r"""Convex quadratic program.

    .. math::
        \min_x \tfrac12 x^T P x + q^T x \quad \text{s.t.} \quad Gx \le h,\; Ax = b,\;
        lb \le x \le ub

    Every constraint block is optional. Arrays are validated and stored as float arrays; infinite
    entries are allowed in ``h``, ``lb`` and ``ub`` (an inactive bound: +inf in ``h`` and
    ``ub``, −inf in ``lb``); the impossible values (h = −inf, lb = +inf, ub = −inf, lb > ub) raise
    :class:`~mpc_casadi.ValidationError` (see :func:`check_bound_vectors`), and so does a
    finite entry beyond ±:data:`MAX_MAGNITUDE` (1e150). Any number of
    variables ``n ≥ 0`` is accepted; an ``n = 0`` problem is solved by the toolkit itself.
    ``P``, ``G`` and ``A`` may be scipy.sparse matrices: they are kept sparse (CSC) and the
    residuals use sparse products; a backend that takes dense data only gets
    :meth:`densified`.
    """

    P: np.ndarray
    q: np.ndarray
    G: np.ndarray | None = None
    h: np.ndarray | None = None
    A: np.ndarray | None = None
    b: np.ndarray | None = None
    lb: np.ndarray | None = None
    ub: np.ndarray | None = None

    def __post_init__(self) -> None:
        P = _as_matrix(self.P, "P")
        n = P.shape[0]
        if P.shape != (n, n):
            raise DimensionError(f"P must be square, got shape {P.shape}")
        P = 0.5 * (P + P.T)
        object.__setattr__(self, "P", sp.csc_matrix(P) if sp.issparse(P) else P)
        object.__setattr__(self, "q", as_vector(self.q, "q", n))
        for mat, vec in (("G", "h"), ("A", "b")):
            M, v = getattr(self, mat), getattr(self, vec)
            if (M is None) != (v is None):
                raise ValidationError(f"{mat} and {vec} must be given together")
            if M is not None:
                M = _as_matrix(M, mat, (None, n))
                v = as_vector(v, vec, M.shape[0], allow_inf=(vec == "h"))
                object.__setattr__(self, mat, M)
                object.__setattr__(self, vec, v)
        for name in ("lb", "ub"):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, as_vector(v, name, n, allow_inf=True))
        check_bound_vectors(h=self.h, lb=self.lb, ub=self.ub)
        for name in ("P", "q", "G", "h", "A", "b", "lb", "ub"):
            arr = getattr(self, name)
            if arr is not None:
                check_magnitude(arr.data if sp.issparse(arr) else arr, name)

    @property
    def is_sparse(self) -> bool:
        """True when P, G or A is a scipy.sparse matrix (stored as CSC)."""
        G, A = self.G, self.A
        if type(self.P) is np.ndarray and (G is None or type(G) is np.ndarray) and (
                A is None or type(A) is np.ndarray):
            return False  # the per-step dense QPs: no scipy type checks
        return any(sp.issparse(M) for M in (self.P, G, A))

    def densified(self) -> QPProblem:
        """Return the problem with dense numpy matrices (itself when it is dense already).

        The per-step structured NMPC QPs are sparse; a backend that only takes dense data
        gets this copy (see :attr:`mpc_casadi.qp.backend.QPBackend.accepts_sparse`).
        """
        if not self.is_sparse:
            return self
        dense = {k: (M.toarray() if sp.issparse(M) else M)
                 for k, M in (("P", self.P), ("G", self.G), ("A", self.A))}
        new = copy.copy(self)
        for key, val in dense.items():
            object.__setattr__(new, key, val)
        new.__dict__.pop(_KERNEL_KEY, None)  # the dense copy gets its own residual kernel
        return new

    @property
    def n(self) -> int:
        """Number of decision variables."""
        return self.P.shape[0]

    @property
    def m_ineq(self) -> int:
        """Number of rows of G."""
        return 0 if self.G is None else self.G.shape[0]

    @property
    def m_eq(self) -> int:
        """Number of rows of A."""
        return 0 if self.A is None else self.A.shape[0]

    def with_data(self, **changes: Any) -> QPProblem:
        """Return a copy with some arrays replaced (validated again)."""
        return replace(self, **changes)

    def with_vectors(self, changed: dict[str, np.ndarray]) -> QPProblem:
        """Copy with already-validated vectors replaced, without re-checking the matrices.

        This is the per-step path of :meth:`QPBackend.update`; use :meth:`with_data` otherwise.
        """
        new = object.__new__(type(self))
        d = new.__dict__
        d.update(self.__dict__)  # the residual kernel (same matrices) comes along
        d.update(changed)
        return new

    def __getstate__(self) -> dict[str, Any]:
        """Fields only: the compiled residual kernel is rebuilt where it is needed."""
        state = dict(self.__dict__)
        state.pop(_KERNEL_KEY, None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)

    def _kernel(self) -> Any:
        """The compiled residual kernel of this structure (False when not available)."""
        k = self.__dict__.get(_KERNEL_KEY)
        if k is None:
            from mpc_casadi.qp import _residual_kernel

            # dense data only: sparse (structured) problems use the sparse products below
            lib = _residual_kernel.load() if self.n and not self.is_sparse else None
            k = False if lib is None else _residual_kernel.ResidualKernel(
                lib, self.P, self.G, self.A, self.lb is not None, self.ub is not None
            )
            self.__dict__[_KERNEL_KEY] = k
        return k

    def objective(self, x: np.ndarray) -> float:
        """Evaluate ½xᵀPx + qᵀx."""
        return float(0.5 * x @ self.P @ x + self.q @ x)

    def min_eigenvalue(self) -> float:
        """Smallest eigenvalue of P (the convexity check; a sparse P is densified for it)."""
        return float(symmetric_eigenvalues(self.P).min()) if self.n else 0.0

    def is_convex(self, tol: float = CONVEXITY_TOL) -> bool:
        """Return True when P is positive semidefinite up to ``tol``·‖P‖₂.

        The default :data:`CONVEXITY_TOL` (300 machine epsilons) is the precision a symmetric
        eigenvalue solver attains on a PSD matrix; a more negative eigenvalue is a real
        non-convexity, however small (``diag(1e6, -1e-4)`` is non-convex).
        """
        if not self.n:
            return True
        eig = symmetric_eigenvalues(self.P)
        scale = float(np.abs(eig).max())
        return float(eig.min()) >= -tol * scale

    def as_inequalities(self) -> tuple[np.ndarray, np.ndarray]:
        """Stack G x ≤ h and the finite box bounds into one (G, h) pair (equalities excluded)."""
        n = self.n
        G_parts, h_parts = [], []
        if self.G is not None:
            G_parts.append(_dense(self.G))
            h_parts.append(self.h)
        eye = np.eye(n)
        if self.ub is not None:
            fin = np.isfinite(self.ub)
            G_parts.append(eye[fin])
            h_parts.append(self.ub[fin])
        if self.lb is not None:
            fin = np.isfinite(self.lb)
            G_parts.append(-eye[fin])
            h_parts.append(-self.lb[fin])
        if not G_parts:
            return np.zeros((0, n)), np.zeros(0)
        return np.vstack(G_parts), np.concatenate(h_parts)

    def residuals(
        self,
        x: np.ndarray,
        z: np.ndarray | None = None,
        y: np.ndarray | None = None,
        z_box: np.ndarray | None = None,
    ) -> Residuals:
        """Optimality residuals of a candidate primal-dual point, with the scales they compare to.

        Definitions follow the public qpsolvers benchmark: primal residual is the largest violation
        of any constraint, dual residual ‖Px + q + Gᵀz + Aᵀy + z_box‖∞, duality gap
        |xᵀPx + qᵀx + hᵀz + bᵀy + lbᵀmin(z_box, 0) + ubᵀmax(z_box, 0)|. Missing duals count as zero.
        ``z_box`` follows qpsolvers' sign convention: positive where the upper bound is active.

        Also computed: the complementarity max_i |multiplierᵢ · slackᵢ| over every finite
        inequality and bound row; the sign violation (largest negative inequality multiplier, or
        multiplier on an infinite bound); and the scales of the relative tests (OSQP's and the
        Maros–Meszaros benchmarks' definitions): ``primal_scale`` = max(‖Gx‖, ‖h‖, ‖Ax‖, ‖b‖,
        ‖x‖, ‖lb‖, ‖ub‖) (finite entries), ``dual_scale`` = max(‖Px‖, ‖q‖, ‖Gᵀz‖, ‖Aᵀy‖,
        ‖z_box‖), ``gap_scale`` = max of the absolute values of the gap's terms.
        """
        if not (type(x) is np.ndarray and x.ndim == 1 and x.dtype == np.float64):
            x = np.asarray(x, dtype=float).reshape(-1)
        if x.shape[0] != self.n:
            raise DimensionError(f"x must have length {self.n}, got {x.shape[0]}")
        kernel = self._kernel()
        if kernel:
            flag, o = kernel.run(self, x, z, y, z_box)
            if flag:
                return Residuals(np.inf, np.inf, np.inf, data_norm=o[10], q_norm=o[11])
            return Residuals(
                primal=o[0], dual=o[1], gap=o[2], objective=o[3], complementarity=o[4],
                sign=o[5], z_sign=o[6], primal_scale=o[7], dual_scale=o[8], gap_scale=o[9],
                data_norm=o[10], q_norm=o[11],
            )
        return self._residuals_numpy(x, z, y, z_box)

    def _residuals_numpy(
        self, x: np.ndarray, z: Any, y: Any, z_box: Any
    ) -> Residuals:
        """:meth:`residuals` in NumPy (without a C compiler, or ``MPC_CASADI_PURE_PYTHON``)."""
        if not np.isfinite(x).all():
            return Residuals(np.inf, np.inf, np.inf)
        # Infinite bounds need no masking in the violations: x − inf = −inf never wins the max,
        # and a −inf upper bound (an impossible row) rightly gives an infinite violation.
        primal = 0.0
        Px = self.P @ x
        grad = Px + self.q
        xPx = float(x @ Px)
        qx = float(self.q @ x)
        gap = xPx + qx
        n = self.n
        p_scale = 0.0
        d_scale = max(_amax(Px), _amax(self.q))
        g_scale = max(abs(xPx), abs(qx))
        compl = 0.0
        sign = 0.0
        z_sign = 0.0
        if self.G is not None and self.h.shape[0]:
            Gx = self.G @ x
            slack = self.h - Gx
            primal = max(primal, float(-slack.min()))
            fin_all = abs(float(np.add.reduce(self.h))) != np.inf  # no inf entry (h has no NaN)
            p_scale = max(p_scale, _amax(Gx), _amax(self.h) if fin_all else _finite_amax(self.h))
            if z is not None:
                z = np.asarray(z, dtype=float).reshape(-1)
                z_sign = -float(z.min())
                if z_sign < 0.0 or z.any():  # all-zero multipliers: nothing more to add
                    Gtz = self.G.T @ z
                    grad += Gtz
                    d_scale = max(d_scale, _amax(Gtz))
                    hz = float(self.h @ z) if fin_all else _finite_dot(self.h, z)
                    gap += hz
                    g_scale = max(g_scale, abs(hz))
                    if fin_all:
                        compl = max(compl, _amax(z * slack))
                    else:
                        fin = np.isfinite(slack)
                        compl = max(compl, _amax(z[fin] * slack[fin]))
                        sign = max(sign, _amax(z[~fin]))
                sign = max(sign, z_sign)
        if self.A is not None and self.b.shape[0]:
            Ax = self.A @ x
            primal = max(primal, float(np.abs(Ax - self.b).max()))
            p_scale = max(p_scale, _amax(Ax), _amax(self.b))
            if y is not None:
                y = np.asarray(y, dtype=float).reshape(-1)
                Aty = self.A.T @ y
                grad += Aty
                d_scale = max(d_scale, _amax(Aty))
                by = float(self.b @ y)
                gap += by
                g_scale = max(g_scale, abs(by))
        has_box = self.lb is not None or self.ub is not None
        if has_box:
            p_scale = max(p_scale, _amax(x))
        if self.lb is not None:
            primal = max(primal, float((self.lb - x).max()))
            p_scale = max(p_scale, _finite_amax(self.lb))
        if self.ub is not None:
            primal = max(primal, float((x - self.ub).max()))
            p_scale = max(p_scale, _finite_amax(self.ub))
        if z_box is not None and has_box and np.asarray(z_box).any():
            z_box = np.asarray(z_box, dtype=float).reshape(-1)
            grad += z_box
            d_scale = max(d_scale, _amax(z_box))
            up = np.maximum(z_box, 0.0)
            lo = np.minimum(z_box, 0.0)
            for bound, mult, slack_sign in ((self.ub, up, 1.0), (self.lb, lo, -1.0)):
                if bound is None:
                    sign = max(sign, _amax(mult))  # a multiplier on a bound that is not there
                    continue
                term = _finite_dot(bound, mult)
                gap += term
                g_scale = max(g_scale, abs(term))
                fin = np.isfinite(bound)
                if fin.all():
                    compl = max(compl, _amax(mult * (slack_sign * (bound - x))))
                else:
                    compl = max(compl, _amax(mult[fin] * (slack_sign * (bound[fin] - x[fin]))))
                    sign = max(sign, _amax(mult[~fin]))
        dual = float(np.abs(grad).max()) if n else 0.0
        return Residuals(
            primal=primal, dual=dual, gap=abs(gap), objective=0.5 * xPx + qx,
            complementarity=compl, sign=sign, z_sign=z_sign,
            primal_scale=p_scale, dual_scale=d_scale, gap_scale=g_scale,
        )

    def to_qpsolvers(self) -> Any:
        """Export as a :class:`qpsolvers.Problem` (requires the qpsolvers package)."""
        import qpsolvers

        return qpsolvers.Problem(self.P, self.q, self.G, self.h, self.A, self.b, self.lb, self.ub)


def _as_matrix(value: Any, name: str, shape: tuple[int | None, int | None] | None = None) -> Any:
    """A scipy.sparse matrix checked (shape, finite) and kept sparse; else :func:`as_matrix`."""
    if not sp.issparse(value):
        return as_matrix(value, name, shape)
    M = sp.csc_matrix(value, dtype=float)
    if shape is not None:
        for axis, expected in enumerate(shape):
            if expected is not None and M.shape[axis] != expected:
                raise DimensionError(f"{name} must have {expected} columns, got shape {M.shape}")
    if not np.all(np.isfinite(M.data)):
        raise ValidationError(f"{name} contains NaN or infinite entries")
    M.sort_indices()
    return M


#: Below this size the eigenvalues of P come from one dense solve (splitting costs more).
BLOCK_SPLIT_MIN = 64


def symmetric_eigenvalues(P: Any) -> np.ndarray:
    """Eigenvalues of a symmetric matrix (numpy or scipy.sparse), block by block.

    When the sparsity pattern of ``P`` splits into independent blocks (a multiple-shooting or
    multi-stage Hessian: one per stage and scenario), the eigenvalues are those of the blocks,
    so each block is solved on its own — the same values as one dense ``eigvalsh`` (up to
    rounding), at a fraction of its O(n³) cost (measured: 1.3 s → milliseconds for a
    16-scenario tree's Hessian on a loaded machine). Order: unsorted.
    """
    n = P.shape[0]
    if n < BLOCK_SPLIT_MIN:
        return np.linalg.eigvalsh(_dense(P))
    from scipy.sparse.csgraph import connected_components

    S = sp.csr_matrix(P)
    n_blocks, labels = connected_components(S, directed=False)
    if n_blocks == 1:
        return np.linalg.eigvalsh(_dense(P))
    order = np.argsort(labels, kind="stable")
    bounds = np.flatnonzero(np.diff(labels[order])) + 1
    eig = np.empty(n)
    diag = S.diagonal()
    at = 0
    for idx in np.split(order, bounds):
        if idx.size == 1:
            eig[at] = diag[idx[0]]
        else:
            eig[at:at + idx.size] = np.linalg.eigvalsh(S[idx][:, idx].toarray())
        at += idx.size
    return eig


def _dense(M: Any) -> np.ndarray:
    """A dense array of a numpy or scipy.sparse matrix."""
    return M.toarray() if sp.issparse(M) else M


def _amax(v: np.ndarray) -> float:
    """‖v‖∞ (0 for an empty vector)."""
    return float(np.abs(v).max()) if v.size else 0.0


def _finite_amax(v: np.ndarray) -> float:
    """Largest finite |entry| (0 when there is none)."""
    a = np.abs(v)
    m = float(a.max()) if a.size else 0.0
    if m == np.inf:
        fin = a[np.isfinite(a)]
        m = float(fin.max()) if fin.size else 0.0
    return m


def _finite_dot(bound: np.ndarray, mult: np.ndarray) -> float:
    """``boundᵀ mult`` counting only the finite bounds (an infinite bound has a zero multiplier)."""
    if np.isfinite(bound).all():
        return float(bound @ mult)
    return float(np.where(np.isfinite(bound), bound, 0.0) @ np.where(np.isfinite(bound), mult, 0.0))


@dataclass
class Residuals:
    """Optimality residuals of a primal-dual point, as computed by the toolkit.

    ``data_norm`` (largest finite |h, b, lb, ub|) and ``q_norm`` (‖q‖∞) come with the compiled
    computation, so that the verification need not compute them again (NaN: not computed).
    """

    primal: float
    dual: float
    gap: float
    objective: float = field(default=float("nan"), compare=False, repr=False)
    complementarity: float = field(default=float("inf"), compare=False, repr=False)
    sign: float = field(default=float("inf"), compare=False, repr=False)
    z_sign: float = field(default=float("inf"), compare=False, repr=False)
    primal_scale: float = field(default=0.0, compare=False, repr=False)
    dual_scale: float = field(default=0.0, compare=False, repr=False)
    gap_scale: float = field(default=0.0, compare=False, repr=False)
    data_norm: float = field(default=float("nan"), compare=False, repr=False)
    q_norm: float = field(default=float("nan"), compare=False, repr=False)

    def within(self, tol: float, *, gap_tol: float | None = None) -> bool:
        """Return True when primal and dual residuals are ≤ tol and the gap ≤ gap_tol (or tol)."""
        gt = tol if gap_tol is None else gap_tol
        return self.primal <= tol and self.dual <= tol and self.gap <= gt


@dataclass
class QPSolution:
    """Result of one QP solve.

    ``status`` is the shared :class:`SolverStatus`; ``native_status`` is the backend's own word.
    ``residuals`` are recomputed by the toolkit from ``x`` and the duals, never taken from the
    backend. Times are in seconds.
    """

    x: np.ndarray
    status: SolverStatus
    backend: str
    z: np.ndarray | None = None
    y: np.ndarray | None = None
    z_box: np.ndarray | None = None
    objective: float = float("nan")
    iterations: int = 0
    setup_time: float = 0.0
    solve_time: float = 0.0
    native_status: str = ""
    residuals: Residuals = field(default_factory=lambda: Residuals(np.inf, np.inf, np.inf))
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def is_solved(self) -> bool:
        """Return True when the status is the verified SOLVED."""
        return self.status.is_solved
