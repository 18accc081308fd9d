"""Multiple shooting: linearise the OCP along a trajectory and build its condensed or sparse QP."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import casadi as ca
import numpy as np
import scipy.linalg

from mpc_casadi.core.buffers import BufferedCall
from mpc_casadi.core.casadi_compile import maybe_compile
from mpc_casadi.core.constraints import InputConstraints, SoftOutputConstraints
from mpc_casadi.core.dynamics import AugmentedDynamics, with_jacobians
from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.validation import as_vector
from mpc_casadi.nmpc.settings import NMPCSettings
from mpc_casadi.qp.problem import _KERNEL_KEY, CONVEXITY_TOL, QPProblem


@dataclass(frozen=True)
class StateBounds:
    """Hard bounds ``x_min ≤ x_i ≤ x_max`` on the predicted states, i = 1 … N (±inf: none)."""

    x_min: np.ndarray
    x_max: np.ndarray

    @classmethod
    def of(cls, value: object, nx: int) -> StateBounds | None:
        """From None, a StateBounds or a pair ``(x_min, x_max)`` (scalars broadcast)."""
        if value is None:
            return None
        if isinstance(value, StateBounds):
            lo, hi = value.x_min, value.x_max
        else:
            try:
                lo, hi = value  # type: ignore[misc]
            except (TypeError, ValueError):
                raise ValidationError(
                    f"state_bounds must be None, a StateBounds or a pair (x_min, x_max), got "
                    f"{value!r}"
                ) from None
        lo = as_vector(lo, "x_min", nx, allow_inf=True)
        hi = as_vector(hi, "x_max", nx, allow_inf=True)
        bad = np.flatnonzero(lo > hi)
        if bad.size:
            raise ValidationError(f"x_min must be ≤ x_max; violated for states {bad.tolist()}")
        return cls(lo, hi)


@dataclass
class Linearization:
    """The OCP linearised along a trajectory (``Z`` nodes 0…N, ``U`` moves 0…Nc−1)."""

    Z: np.ndarray  # (N+1, nz)
    U: np.ndarray  # (Nc, nu)
    A: np.ndarray  # (N, nz, nz)
    B: np.ndarray  # (N, nz, nu)
    defects: np.ndarray  # (N, nz): F(z_i, u_i) − z_{i+1}
    y: np.ndarray  # (N, ny): outputs at nodes 1…N
    C: np.ndarray  # (N, ny, nz)
    P: np.ndarray | None = None  # (N+1, n_p): the parameter values linearised at


class PreparedQP(QPProblem):
    """A :class:`QPProblem` assembled by :class:`MultipleShootingOCP`, not validated again.

    Its arrays are float arrays of the right shapes by construction (the constant structure
    was validated once, when the OCP was built) and were checked finite by :func:`prepared_qp`;
    its convexity is known from the structure of the Gauss–Newton Hessian (``convex``; None:
    :meth:`is_convex` computes it). Copies made by ``with_data`` are validated ``QPProblem``
    checks as usual.
    """

    def is_convex(self, tol: float = CONVEXITY_TOL) -> bool:
        """The structural answer when known (at the default tolerance), else the eigenvalue test."""
        known = self.__dict__.get("_convex")
        if known is None or tol != CONVEXITY_TOL:
            return super().is_convex(tol)
        return bool(known)


_QP_FIELDS = tuple(f.name for f in fields(QPProblem))


def _expanded(fun: ca.Function) -> ca.Function:
    """``fun`` as one SX function with common subexpressions merged, when it can be expanded.

    The mapped interval Jacobians as one SX graph run in CasADi's virtual machine faster than
    the MX map calling the SX interval function N times, and merging the repeated
    subexpressions of the Jacobians (CasADi's ``cse``) removes 18 % of the instructions
    (Delphin2, N = 50: 44 079 → 36 329; 0.30 → 0.17 ms per call): the same operations on the
    same values, so the outputs are equal. A model with an integrator plugin (cvodes, idas, …)
    cannot be expanded and keeps the MX function.
    """
    try:
        sx = fun.expand()
    except RuntimeError:
        return fun
    ins = sx.sx_in()
    try:
        return ca.Function(fun.name(), ins, sx.call(ins), fun.name_in(), fun.name_out(),
                           {"cse": True})
    except RuntimeError:  # a CasADi without the option
        return sx


def _finite(*arrays: np.ndarray | None) -> bool:
    """True when every array is finite (one sum per array: NaN and ±inf propagate)."""
    return all(a is None or math.isfinite(float(np.add.reduce(a, axis=None))) for a in arrays)


def prepared_qp(convex: bool | None, **arrays: np.ndarray | None) -> QPProblem:
    """A :class:`PreparedQP` of finite arrays; a validated :class:`QPProblem` otherwise.

    Non-finite data (a diverged linearisation) goes through the validating constructor, which
    raises a :class:`~mpc_casadi.core.errors.ValidationError` naming the bad array.
    """
    if not _finite(*(arrays.get(k) for k in ("P", "q", "G", "h", "A", "b"))):
        return QPProblem(**arrays)
    return unchecked_qp(convex, arrays)


def unchecked_qp(convex: bool | None, arrays: dict[str, np.ndarray | None]) -> PreparedQP:
    """The :class:`PreparedQP` of ``arrays`` that the caller has checked finite already."""
    qp = object.__new__(PreparedQP)
    d = qp.__dict__
    for name in _QP_FIELDS:
        d[name] = arrays.get(name)
    d["_convex"] = convex
    return qp


@dataclass
class SubQP:
    """One QP subproblem in the step ``w = [δU; (δz_1…δz_N); ε]``, affine in ``δz_0`` and ``r``.

    ``q = q0 + Qz δz_0 + Qr r``, ``h = h0 + Hz δz_0``, ``b = b0 + Bz δz_0`` (blocks that do not
    exist are None). The preparation phase builds it; the feedback phase only evaluates these
    affine maps.
    """

    kind: str
    P: np.ndarray
    q0: np.ndarray
    Qz: np.ndarray | None
    Qr: np.ndarray
    G: np.ndarray | None
    h0: np.ndarray | None
    Hz: np.ndarray | None
    A: np.ndarray | None
    b0: np.ndarray | None
    Bz: np.ndarray | None
    lin: Linearization
    n_du: int
    n_slack: int
    cond: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (Psi, Gam, c), condensed
    convex: bool | None = None  # known from the Hessian's structure (None: check it)
    #: ``[Γ | Ψ | c]`` of nodes 1…N as one ``(N·nz, n_du + nz + 1)`` array (condensed; None:
    #: the states come from ``cond``): :meth:`step` is then one matrix-vector product
    cond_block: np.ndarray | None = None

    def vectors(self, dz0: np.ndarray, r: np.ndarray) -> dict[str, np.ndarray]:
        """The QP vectors for an initial-state step ``dz0`` and a set-point ``r``."""
        q = self.q0 + self.Qr @ r
        if self.Qz is not None:
            q = q + self.Qz @ dz0
        out = {"q": q}
        if self.G is not None:
            out["h"] = self.h0 if self.Hz is None else self.h0 + self.Hz @ dz0
        if self.A is not None:
            out["b"] = self.b0 + self.Bz @ dz0
        return out

    def template(self) -> QPProblem:
        """The QP with its matrices and the vectors at ``δz_0 = 0`` and r = 0."""
        return prepared_qp(self.convex, P=self.P, q=self.q0, G=self.G, h=self.h0, A=self.A,
                           b=self.b0)

    def problem(self, dz0: np.ndarray, r: np.ndarray) -> QPProblem:
        """The full QP for ``dz0`` and ``r``."""
        return self.template().with_data(**self.vectors(dz0, r))

    def step(self, x: np.ndarray, dz0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The solution as ``(δU (Nc, nu), δZ (N+1, nz), ε)``."""
        lin = self.lin
        Nc, nu = lin.U.shape
        N1, nz = lin.Z.shape
        dU = x[: self.n_du].reshape(Nc, nu)
        eps = x[x.shape[0] - self.n_slack :] if self.n_slack else np.zeros(0)
        dZ = np.empty((N1, nz))
        dZ[0] = dz0
        if self.cond_block is not None:  # [Γ | Ψ | c] [δU; δz_0; 1]
            n_du = self.n_du
            v = np.empty(n_du + nz + 1)
            v[:n_du] = x[:n_du]
            v[n_du:-1] = dz0
            v[-1] = 1.0
            dZ[1:] = (self.cond_block @ v).reshape(N1 - 1, nz)
        elif self.kind == "condensed":
            Psi, Gam, c = self.cond  # type: ignore[misc]
            dZ[1:] = Psi @ dz0 + Gam @ x[: self.n_du] + c
        else:
            dZ[1:] = x[self.n_du : self.n_du + (N1 - 1) * nz].reshape(N1 - 1, nz)
        return dU, dZ, eps


class MultipleShootingOCP:
    """The nonlinear OCP of :class:`NMPCSettings` on a disturbance-augmented model.

    All CasADi functions (the interval map with its Jacobians for all N intervals at once, the
    outputs with theirs, the forward simulation) are built once here; the per-step work is
    numpy on their results.
    """

    def __init__(
        self,
        dynamics: AugmentedDynamics,
        settings: NMPCSettings,
        constraints: InputConstraints,
        state_bounds: StateBounds | None = None,
        soft: SoftOutputConstraints | None = None,
        *,
        check_cost: bool = True,
    ) -> None:
        s = settings
        self.dyn, self.settings = dynamics, s
        self.constraints = constraints
        self.state_bounds = state_bounds
        self.soft = soft
        N, Nc = s.Np, s.Nc
        nz, nu, ny, nx = dynamics.nz, dynamics.nu, dynamics.ny, dynamics.nx
        self.N, self.Nc, self.nz, self.nu, self.ny, self.nx = N, Nc, nz, nu, ny, nx
        self.n_du = Nc * nu
        n_p = dynamics.n_p
        self.n_p = n_p
        #: parameter values at the nodes 0…N (interval i and node i use row i)
        self.P_nominal = np.tile(dynamics.p_nominal, (N + 1, 1))
        self.step_fn = dynamics.step_function(
            s.shooting_dt, s.substeps, s.integrator, parametric=True
        )
        self.step_jac = with_jacobians(self.step_fn)
        jac_map = self.step_jac.map(N, "serial")
        out_map = dynamics.output_jac_p.map(N, "serial")
        sim = self.step_fn.mapaccum("simulate", N)
        self.jac_map, self.out_map = jac_map, out_map  # used through linearize_fn below
        self.simulate_fn = maybe_compile(sim, "nmpc_simulate", s.compile)
        # every interval's step and Jacobians and every node's output Jacobian in one call,
        # returned as one dense column (one conversion to numpy per linearisation)
        Zs, Us = ca.MX.sym("Z", nz, N + 1), ca.MX.sym("U", nu, N)
        Ps = ca.MX.sym("P", n_p, N + 1)
        zf, A, B = jac_map(Zs[:, :N], Us, Ps[:, :N])
        y, C = out_map(Zs[:, 1:], Ps[:, 1:])

        def rows(M: Any, m: int) -> Any:  # [M_0ᵀ … M_{N−1}ᵀ]: column-major = (N, ·, m) C order
            return ca.horzcat(*(M[:, i * m : (i + 1) * m].T for i in range(N)))

        # the Jacobians block by block in numpy's (N, rows, cols) order (only a permutation of
        # the outputs: the same values), so that linearize needs no transposed copies
        packed = ca.vertcat(*(ca.vec(ca.densify(v))
                              for v in (zf, rows(A, nz), rows(B, nu), y, rows(C, nz))))
        lin_fn = ca.Function("nmpc_linearize", [Zs, Us, Ps], [packed], ["Z", "U", "P"],
                             ["packed"])
        if not s.compile:
            lin_fn = _expanded(lin_fn)
        self.linearize_fn = maybe_compile(lin_fn, "nmpc_linearize", s.compile)
        self._linearize_call = BufferedCall(
            self.linearize_fn, ((N + 1, nz), (N, nu), (N + 1, n_p))
        )
        self._step_call = BufferedCall(self.step_fn)
        sizes = np.array([nz * N, nz * nz * N, nz * nu * N, ny * N, ny * nz * N])
        self._lin_split = np.cumsum(sizes)[:-1]
        ends = np.cumsum(sizes).tolist()
        self._lin_slices = [slice(a, b) for a, b in zip([0, *ends[:-1]], ends, strict=True)]
        self.cidx = np.minimum(np.arange(N), Nc - 1)  # move used on each interval
        # weights
        qy = s.vector("output_weight", ny, "outputs")
        Qw = np.tile(qy, (N, 1))
        if s.terminal_weight is not None:
            Qw[-1] += s.vector("terminal_weight", ny, "outputs")
        self.Qw = Qw
        self.Wx = s.vector("state_weight", nx, "states")
        self.x_ref = s.vector("state_ref", nx, "states")
        self.Wu = s.vector("input_weight", nu, "inputs")
        self.u_ref = s.vector("input_ref", nu, "inputs")
        self.Rd = s.vector("du_weight", nu, "inputs")
        counts = np.bincount(self.cidx, minlength=Nc).astype(float)
        self.counts = counts
        D = np.eye(self.n_du) - np.eye(self.n_du, k=-nu)
        self.D = D
        Rbar = np.tile(self.Rd, Nc)
        Wubar = np.kron(counts, self.Wu)
        Hu = D.T @ (Rbar[:, None] * D) + np.diag(Wubar)
        self.Hu = 0.5 * (Hu + Hu.T)
        self.Rbar, self.Wubar = Rbar, Wubar
        if check_cost and not np.all(np.linalg.eigvalsh(self.Hu) > 0) and not np.any(qy > 0):
            raise ValidationError("the cost must weigh outputs, inputs or input increments")
        self._build_input_rows()
        self._input_index()
        self._build_state_rows()
        self._build_soft_rows()
        # constant blocks of every step's QP, and what the structure says about convexity
        self._weigh_states = bool(np.any(self.Wx > 0))
        self._wx_col = np.tile(self.Wx, N).reshape(-1, 1)
        self._e_node = (np.arange(1, N + 1))[:, None]  # (N, 1): node i+1 of interval i
        self._e_col = self.cidx[:, None] * nu + np.arange(nu)[None, :]  # (N, nu)
        self._G_in_cond = np.hstack([self.G_in, np.zeros((self.G_in.shape[0], self.n_slack))])
        self._Hz_in = np.zeros((self.G_in.shape[0], nz))
        self._hu_eig = np.linalg.eigvalsh(self.Hu)
        # H = Φᵀ Q Φ + Gxᵀ W_x Gx + H_u with PSD first terms: H_u ≻ 0 makes every H ≻ 0
        scale = max(1.0, float(np.abs(self._hu_eig).max(initial=0.0)))
        self._hu_definite = bool(self._hu_eig.min(initial=np.inf) > 1e-9 * scale)

    # -- constant row structure -----------------------------------------------------------------
    def _build_input_rows(self) -> None:
        """Rows ``G_in U ≤ h0_in + Γ_in u_prev`` on the absolute moves (finite bounds only)."""
        c, s = self.constraints, self.settings
        nu, n = self.nu, self.n_du
        m = s.steps_per_interval
        rows, h0, gam = [], [], []
        for j in range(s.n_constrained):
            scale = 1.0 if j == 0 else float(m)
            for k in range(nu):
                e = np.zeros(n)
                e[j * nu + k] = 1.0
                d = e.copy()
                g = np.zeros(nu)
                if j > 0:
                    d[(j - 1) * nu + k] = -1.0
                else:
                    g[k] = 1.0
                for vec, bound, sign, gv in (
                    (e, c.u_max[k], 1.0, np.zeros(nu)),
                    (e, c.u_min[k], -1.0, np.zeros(nu)),
                    (d, c.du_max[k] * scale, 1.0, g),
                    (d, c.du_min[k] * scale, -1.0, -g),
                ):
                    if np.isfinite(bound):
                        rows.append(sign * vec)
                        h0.append(sign * bound)
                        gam.append(gv)
        self.G_in = np.array(rows).reshape(-1, n)
        self.h0_in = np.array(h0)
        self.Gam_in = np.array(gam).reshape(-1, nu)

    def _build_state_rows(self) -> None:
        sb = self.state_bounds
        self.sb_up: tuple[np.ndarray, np.ndarray] = (np.zeros(0, int), np.zeros(0, int))
        self.sb_lo: tuple[np.ndarray, np.ndarray] = (np.zeros(0, int), np.zeros(0, int))
        if sb is None:
            return
        N = self.N
        up = np.flatnonzero(np.isfinite(sb.x_max))
        lo = np.flatnonzero(np.isfinite(sb.x_min))
        self.sb_up = (np.repeat(np.arange(N), up.size), np.tile(up, N))
        self.sb_lo = (np.repeat(np.arange(N), lo.size), np.tile(lo, N))

    def _build_soft_rows(self) -> None:
        soft = self.soft
        self.n_slack = 0
        if soft is None:
            return
        if soft.ny != self.ny:
            raise DimensionError(
                f"soft output constraints are for {soft.ny} outputs, the model has {self.ny}"
            )
        horizon = self.N if soft.horizon is None else soft.horizon
        if horizon > self.N:
            raise ValidationError(f"soft constraint horizon must be ≤ N={self.N}, got {horizon}")
        outs = soft.constrained_outputs
        self.n_slack = len(outs)
        up, lo = [], []
        for s_idx, j in enumerate(outs):
            for i in range(horizon):
                if np.isfinite(soft.y_max[j]):
                    up.append((i, j, s_idx))
                if np.isfinite(soft.y_min[j]):
                    lo.append((i, j, s_idx))
        self.soft_up = np.array(up, dtype=int).reshape(-1, 3)
        self.soft_lo = np.array(lo, dtype=int).reshape(-1, 3)
        self.soft_pen = soft.penalty[outs]
        self.soft_quad = soft.quadratic

    @property
    def n_var_condensed(self) -> int:
        """Number of variables of the condensed QP."""
        return self.n_du + self.n_slack

    # -- numerics ------------------------------------------------------------------------------
    def simulate(
        self, z0: np.ndarray, U: np.ndarray, P: np.ndarray | None = None
    ) -> np.ndarray:
        """Nodes ``(N+1, nz)`` of the trajectory from ``z0`` under the moves ``U (Nc, nu)``.

        ``P``: parameter values at the nodes ``(N+1, n_p)`` (None: the nominal ones).
        """
        P = self.P_nominal if P is None else P
        Zs = np.asarray(self.simulate_fn(z0, U[self.cidx].T, P[: self.N].T))
        return np.vstack([z0, Zs.T])

    def propagate(self, z: np.ndarray, u: np.ndarray, p: np.ndarray | None = None) -> np.ndarray:
        """One shooting interval ``z⁺ = F(z, u, p)`` (a new array)."""
        return self._step_call(z, u, self.P_nominal[0] if p is None else p)[0].copy()

    def linearize(
        self, Z: np.ndarray, U: np.ndarray, P: np.ndarray | None = None
    ) -> Linearization:
        """Interval Jacobians, defects and output Jacobians along ``(Z, U)`` (one CasADi call).

        ``P``: parameter values at the nodes ``(N+1, n_p)`` (None: the nominal ones).
        """
        N, nz, nu, ny = self.N, self.nz, self.nu, self.ny
        P = self.P_nominal if P is None else P
        packed = self._linearize_call(Z, U[self.cidx], P)[0].copy()  # this step's own
        sa, sb, sy, sc = self._lin_slices[1:]
        defects = packed[: N * nz].reshape(N, nz) - Z[1:]
        return Linearization(
            Z.copy(), U.copy(), packed[sa].reshape(N, nz, nz), packed[sb].reshape(N, nz, nu),
            defects, packed[sy].reshape(N, ny), packed[sc].reshape(N, ny, nz), P,
        )

    def _input_index(self) -> None:
        """Index form of ``G_in`` and ``Γ_in`` (rows with one or two ±1 entries), or None.

        Their products are then two gathers: the same numbers as the dense products (one
        rounding of ``±u_a ± u_b``, the zeros add nothing), without the ``O(m·Nc·nu)`` work.
        """
        self._in_index = None
        G, Gm = self.G_in, self.Gam_in
        if not (np.all(np.count_nonzero(G, axis=1) <= 2) and np.all(np.isin(G, (-1.0, 0.0, 1.0)))
                and np.all(np.count_nonzero(Gm, axis=1) <= 1)
                and np.all(np.isin(Gm, (-1.0, 0.0, 1.0)))):
            return
        m = G.shape[0]
        c1, c2 = np.zeros(m, dtype=np.intp), np.zeros(m, dtype=np.intp)
        s1, s2 = np.zeros(m), np.zeros(m)
        for r in range(m):
            nz = np.flatnonzero(G[r])
            if nz.size:
                c1[r], s1[r] = nz[0], G[r, nz[0]]
            if nz.size == 2:
                c2[r], s2[r] = nz[1], G[r, nz[1]]
        gk = np.argmax(np.abs(Gm), axis=1) if Gm.shape[1] else np.zeros(m, dtype=np.intp)
        gs = Gm[np.arange(m), gk] if Gm.shape[1] else np.zeros(m)
        self._in_index = (c1, s1, c2, s2, gk, gs)
        self._u_ref_tiled = np.tile(self.u_ref, self.Nc)

    def _input_terms(self, U: np.ndarray, u_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gradient of the input cost at U, and the input-row right-hand sides in δU."""
        u = U.reshape(-1)
        idx = self._in_index
        if idx is None:
            du = self.D @ u
            du[: self.nu] -= u_prev
            g = self.D.T @ (self.Rbar * du) + self.Wubar * (u - np.tile(self.u_ref, self.Nc))
            h = self.h0_in + self.Gam_in @ u_prev - self.G_in @ u
            return g, h
        nu = self.nu
        du = u.copy()  # D u: u_j − u_{j−1} per move (D = I − shift)
        du[nu:] -= u[:-nu]
        du[:nu] -= u_prev
        rd = self.Rbar * du
        g = rd.copy()  # Dᵀ rd
        g[:-nu] -= rd[nu:]
        g += self.Wubar * (u - self._u_ref_tiled)
        c1, s1, c2, s2, gk, gs = idx
        h = (self.h0_in + gs * u_prev[gk]) - (s1 * u[c1] + s2 * u[c2])
        return g, h

    def _kernel(self) -> Any:
        """The compiled condensing of this OCP (False without a C compiler; built once)."""
        k = self.__dict__.get("_ckernel")
        if k is None:
            from mpc_casadi.nmpc import _condense_kernel

            lib = _condense_kernel.load()
            monotone = bool(np.all(np.diff(self.cidx) >= 0))
            k = False if lib is None or not monotone else _condense_kernel.CondenseKernel(
                lib, self.N, self.nz, self.nu, self.ny, self.nx, self.cidx, self.Qw, self.Hu,
                self.Wx, self.x_ref, self._weigh_states,
            )
            if k and self._in_index is not None:
                k.set_input_terms(self._in_index, self.h0_in, self.Rbar, self.Wubar,
                                  self._u_ref_tiled)
            self._ckernel = k
        return k

    def condensed(self, lin: Linearization, u_prev: np.ndarray) -> SubQP:
        """The condensed QP in ``[δU; ε]`` (states eliminated along the linearisation).

        One forward pass propagates ``δz_i = Gam_i δU + Psi_i δz_0 + c_i`` as a single block
        ``[Gam | Psi | c]``; the cost terms are then single BLAS products over all nodes. With
        a C compiler the pass and the products run in one compiled call
        (:mod:`mpc_casadi.nmpc._condense_kernel`, the same products, equal to rounding).
        """
        nz, nx = self.nz, self.nx
        nU = self.n_du
        kernel = self._kernel()
        out = None
        if kernel:
            out = kernel.run(lin.A, lin.B, lin.defects, lin.C, lin.y, lin.Z, lin.U, u_prev)
        if out is not None and len(out) == 8:  # the input terms came with it (gathered rows)
            W, CW, e0, H, q0, Qz, Qr, h_in = out
            # the QP's matrix as its own array: a recorded QP then keeps the Hessian only, not
            # the whole kernel output (W and CW are this step's), which is freed and reused
            H = H.copy()
        elif out is not None:
            gu, h_in = self._input_terms(lin.U, u_prev)
            W, CW, e0, H, qy, Qz, Qr = out
            q0 = qy + gu
        else:
            gu, h_in = self._input_terms(lin.U, u_prev)
            W, CW, e0, H, q0, Qz, Qr = self._condensed_numpy(lin, gu)
        Gam, Psi, c = W[:, :, :nU], W[:, :, nU : nU + nz], W[:, :, -1]
        ns = self.n_slack
        convex = True if self._hu_definite else None  # soft_quad > 0: the slack block too
        block = W.reshape(-1, W.shape[2]) if W.flags.c_contiguous else None
        if not ns and not self.sb_up[0].size and not self.sb_lo[0].size:
            # input rows only (the usual case): a copy of the constant block (a backend may
            # scale its G in place)
            has_g = self._G_in_cond.shape[0] > 0
            return SubQP(
                "condensed", H, q0, Qz, Qr,
                self._G_in_cond.copy() if has_g else None, h_in if has_g else None,
                self._Hz_in if has_g else None, None, None, None, lin, nU, ns,
                (Psi, Gam, c), convex=convex, cond_block=block,
            )
        G_rows, h_rows, Hz_rows = [self._G_in_cond], [h_in], [self._Hz_in]
        xb = lin.Z[1:, :nx] + c[:, :nx]
        sb = self.state_bounds
        for (ii, ss), sign in ((self.sb_up, 1.0), (self.sb_lo, -1.0)):
            if ii.size:
                bound = sb.x_max[ss] if sign > 0 else sb.x_min[ss]
                G_rows.append(np.hstack([sign * Gam[ii, ss], np.zeros((ii.size, ns))]))
                h_rows.append(sign * (bound - xb[ii, ss]))
                Hz_rows.append(-sign * Psi[ii, ss])
        Phi = CW[:, :, :nU]
        Psiy = CW[:, :, nU : nU + nz]
        if ns:
            soft = self.soft
            for rows, sign in ((self.soft_up, 1.0), (self.soft_lo, -1.0)):
                if rows.shape[0]:
                    ii, jj, kk = rows.T
                    bound = soft.y_max[jj] if sign > 0 else soft.y_min[jj]
                    E = np.zeros((ii.size, ns))
                    E[np.arange(ii.size), kk] = -1.0
                    G_rows.append(np.hstack([sign * Phi[ii, jj], E]))
                    h_rows.append(sign * (bound - e0[ii, jj]))
                    Hz_rows.append(-sign * Psiy[ii, jj])
            G_rows.append(np.hstack([np.zeros((ns, nU)), -np.eye(ns)]))
            h_rows.append(np.zeros(ns))
            Hz_rows.append(np.zeros((ns, nz)))
            H = scipy.linalg.block_diag(H, self.soft_quad * np.eye(ns))
            q0 = np.concatenate([q0, self.soft_pen])
            Qz = np.vstack([Qz, np.zeros((ns, nz))])
            Qr = np.vstack([Qr, np.zeros((ns, self.ny))])
        has_g = sum(M.shape[0] for M in G_rows) > 0
        if len(G_rows) == 1:  # input rows only: a copy of the constant block (a backend may
            G, h, Hz = G_rows[0].copy(), h_rows[0], Hz_rows[0]  # scale its G in place)
        else:
            G, h, Hz = np.vstack(G_rows), np.concatenate(h_rows), np.vstack(Hz_rows)
        return SubQP(
            "condensed", H, q0, Qz, Qr,
            G if has_g else None, h if has_g else None,
            Hz if has_g else None, None, None, None, lin, nU, ns,
            (Psi, Gam, c), convex=convex, cond_block=block,
        )

    def _condensed_numpy(self, lin: Linearization, gu: np.ndarray) -> tuple[np.ndarray, ...]:
        """``(W, CW, e0, H, q0, Qz, Qr)`` of :meth:`condensed` in NumPy (no C compiler)."""
        N, nz, nx, ny = self.N, self.nz, self.nx, self.ny
        nU = self.n_du
        A, B, a = lin.A, lin.B, lin.defects
        # W_{i+1} = A_i W_i + E_i, E_i = [B_i in the columns of move cidx_i | 0 | a_i]
        W = np.zeros((N + 1, nz, nU + nz + 1))
        W[0, :, nU : nU + nz] = np.eye(nz)
        W[self._e_node, :, self._e_col] = B.transpose(0, 2, 1)
        W[1:, :, -1] = a
        tmp = np.empty((nz, nU + nz + 1))
        for i in range(N):
            np.matmul(A[i], W[i], out=tmp)
            W[i + 1] += tmp
        W = W[1:]
        Gam, Psi, c = W[:, :, :nU], W[:, :, nU : nU + nz], W[:, :, -1]
        CW = np.matmul(lin.C, W)  # (N, ny, nU + nz + 1)
        Phi2 = CW[:, :, :nU].reshape(N * ny, nU)
        PhiQ2 = Phi2 * self.Qw.reshape(-1, 1)
        e0 = lin.y + CW[:, :, -1]
        PhiQT = PhiQ2.T
        H = PhiQT @ Phi2
        H += self.Hu
        q0 = PhiQT @ e0.reshape(-1) + gu
        Qz = PhiQT @ CW[:, :, nU : nU + nz].reshape(N * ny, nz)
        Qr = -PhiQ2.reshape(N, ny, nU).sum(axis=0).T
        if self._weigh_states:
            Gam2 = Gam[:, :nx].reshape(N * nx, nU)
            GxT = (Gam2 * self._wx_col).T
            H += GxT @ Gam2
            ex = lin.Z[1:, :nx] + c[:, :nx] - self.x_ref
            q0 += GxT @ ex.reshape(-1)
            Qz += GxT @ Psi[:, :nx].reshape(N * nx, nz)
        H = 0.5 * (H + H.T)
        return W, CW, e0, H, q0, Qz, Qr

    def sparse(self, lin: Linearization, u_prev: np.ndarray) -> SubQP:
        """The sparse QP in ``[δU; δz_1 … δz_N; ε]`` with the linearised dynamics as equalities."""
        N, nz, nu, nx, ny = self.N, self.nz, self.nu, self.nx, self.ny
        nU, ns = self.n_du, self.n_slack
        n = nU + N * nz + ns
        off = nU
        P = np.zeros((n, n))
        P[:nU, :nU] = self.Hu
        CQ = lin.C * self.Qw[:, :, None]  # (N, ny, nz)
        blocks = np.matmul(CQ.transpose(0, 2, 1), lin.C)
        blocks[:, np.arange(nx), np.arange(nx)] += self.Wx
        blocks = 0.5 * (blocks + blocks.transpose(0, 2, 1))
        for i in range(N):
            sl = slice(off + i * nz, off + (i + 1) * nz)
            P[sl, sl] = blocks[i]
        gu, h_in = self._input_terms(lin.U, u_prev)
        qz = np.einsum("iyz,iy->iz", CQ, lin.y)
        qz[:, :nx] += self.Wx * (lin.Z[1:, :nx] - self.x_ref)
        q0 = np.concatenate([gu, qz.reshape(-1), np.zeros(ns)])
        Qr = np.zeros((n, ny))
        Qr[off : off + N * nz] = -CQ.transpose(0, 2, 1).reshape(N * nz, ny)
        Aeq = np.zeros((N * nz, n))
        for i in range(N):
            rows = slice(i * nz, (i + 1) * nz)
            Aeq[rows, off + i * nz : off + (i + 1) * nz] = np.eye(nz)
            j = self.cidx[i] * nu
            Aeq[rows, j : j + nu] = -lin.B[i]
            if i > 0:
                Aeq[rows, off + (i - 1) * nz : off + i * nz] = -lin.A[i]
        b0 = lin.defects.reshape(-1).copy()
        Bz = np.zeros((N * nz, nz))
        Bz[:nz] = lin.A[0]
        G_rows = [np.hstack([self.G_in, np.zeros((self.G_in.shape[0], n - nU))])]
        h_rows = [h_in]
        sb = self.state_bounds
        for (ii, ss), sign in ((self.sb_up, 1.0), (self.sb_lo, -1.0)):
            if ii.size:
                bound = sb.x_max[ss] if sign > 0 else sb.x_min[ss]
                R = np.zeros((ii.size, n))
                R[np.arange(ii.size), off + ii * nz + ss] = sign
                G_rows.append(R)
                h_rows.append(sign * (bound - lin.Z[1 + ii, ss]))
        if ns:
            soft = self.soft
            for rows, sign in ((self.soft_up, 1.0), (self.soft_lo, -1.0)):
                if rows.shape[0]:
                    ii, jj, kk = rows.T
                    bound = soft.y_max[jj] if sign > 0 else soft.y_min[jj]
                    R = np.zeros((ii.size, n))
                    for r_idx in range(ii.size):
                        i = ii[r_idx]
                        R[r_idx, off + i * nz : off + (i + 1) * nz] = sign * lin.C[i, jj[r_idx]]
                        R[r_idx, n - ns + kk[r_idx]] = -1.0
                    G_rows.append(R)
                    h_rows.append(sign * (bound - lin.y[ii, jj]))
            R = np.zeros((ns, n))
            R[:, n - ns :] = -np.eye(ns)
            G_rows.append(R)
            h_rows.append(np.zeros(ns))
            P[n - ns :, n - ns :] = self.soft_quad * np.eye(ns)
            q0[n - ns :] = self.soft_pen
        G = np.vstack(G_rows)
        has_g = G.shape[0] > 0
        # P is block diagonal: its eigenvalues are those of H_u, of the node blocks and the
        # slack weight, so the toolkit's convexity test is done block by block
        eig = np.concatenate([self._hu_eig, np.linalg.eigvalsh(blocks).reshape(-1),
                              np.full(ns, self.soft_quad if ns else 0.0)])
        convex = bool(eig.min() >= -CONVEXITY_TOL * float(np.abs(eig).max()))
        return SubQP(
            "sparse", P, q0, None, Qr, G if has_g else None,
            np.concatenate(h_rows) if has_g else None, None, Aeq, b0, Bz, lin, nU, ns,
            convex=convex,
        )

    def share_residual_kernel(self, problem: QPProblem) -> None:
        """Give a step's QP the compiled residual kernel this OCP keeps for its QP structure.

        Every step builds a new QP of the same structure; one kernel
        (:class:`~mpc_casadi.qp._residual_kernel.ResidualKernel`, rebound to each problem's
        matrices when it is used) serves them all instead of one built per step. Sparse
        problems, and machines without the kernel, keep the problem's own residuals.
        """
        d = problem.__dict__
        P, G, A = d["P"], d["G"], d["A"]
        dense = type(P) is np.ndarray and (G is None or type(G) is np.ndarray) and (
            A is None or type(A) is np.ndarray)
        if not dense or P.shape[0] == 0 or _KERNEL_KEY in d:
            return
        k = self.__dict__.get("_res_kernel")
        has_lb, has_ub = d["lb"] is not None, d["ub"] is not None
        if k is None or (k and not k.serves(P, G, A, has_lb, has_ub)):
            from mpc_casadi.qp import _residual_kernel

            lib = _residual_kernel.load()
            k = False if lib is None else _residual_kernel.ResidualKernel(
                lib, problem.P, problem.G, problem.A, has_lb, has_ub
            )
            self._res_kernel = k
        if k:
            problem.__dict__[_KERNEL_KEY] = k

    def subproblem(self, lin: Linearization, u_prev: np.ndarray) -> SubQP:
        """The QP of ``settings.formulation``."""
        if self.settings.formulation == "sparse":
            return self.sparse(lin, u_prev)
        return self.condensed(lin, u_prev)

    # -- the NLP cost, for checks --------------------------------------------------------------
    def cost(
        self, Z: np.ndarray, U: np.ndarray, eps: np.ndarray, r: np.ndarray, u_prev: np.ndarray,
        P: np.ndarray | None = None,
    ) -> float:
        """The OCP cost of a trajectory (nodes ``Z`` 0…N, moves ``U``, slacks ``eps``)."""
        P = self.P_nominal if P is None else P
        y = np.asarray(self.dyn.output_p.map(self.N)(Z[1:].T, P[1:].T)).T
        val = 0.5 * float(np.sum(self.Qw * (y - r) ** 2))
        val += 0.5 * float(np.sum(self.Wx * (Z[1:, : self.nx] - self.x_ref) ** 2))
        u = U.reshape(-1)
        du = self.D @ u
        du[: self.nu] -= u_prev
        val += 0.5 * float(self.Rbar @ du**2)
        val += 0.5 * float(self.Wubar @ (u - np.tile(self.u_ref, self.Nc)) ** 2)
        if self.n_slack:
            val += float(self.soft_pen @ eps) + 0.5 * self.soft_quad * float(eps @ eps)
        return val


__all__ = ["Linearization", "MultipleShootingOCP", "StateBounds", "SubQP"]
