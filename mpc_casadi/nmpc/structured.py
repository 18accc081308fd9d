"""The multiple-shooting QP kept in stage structure, built by one CasADi function per step."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse as sp

from mpc_casadi.core.buffers import BufferedCall
from mpc_casadi.core.casadi_compile import maybe_compile
from mpc_casadi.core.errors import ValidationError
from mpc_casadi.nmpc.transcription import MultipleShootingOCP
from mpc_casadi.qp.problem import QPProblem
from mpc_casadi.qp.staged import StageStructure, staged_qp

#: ``formulation="auto"`` without HPIPM's direct path (CasADi's ``conic`` plugin, or another
#: sparse backend) picks the structured QP when ``Nc·nu > AUTO_MOVES_PER_STATE·(nz + nu)``
#: (see :func:`auto_formulation`). Measured on the Delphin2 RTI (nz + nu = 10; CPU ms per step,
#: condensed with DAQP against the structured QP through the plugin, experiments/nmpc_speed
#: part B, loaded 2-core machine): Nc = N = 50, 4.9 against 5.1; Nc = N = 100, 6.7 against
#: 5.8; Nc = N = 200, 110 against 13; Nc = 8, condensed cheaper at every N ≤ 400.
AUTO_MOVES_PER_STATE = 15.0
#: The same threshold with HPIPM's direct path. Measured after the condensed path's speed work
#: (Delphin2 RTI, CPU ms per step, ``experiments/nmpc_speed/run.py --parts B --contenders
#: rti,rti-structured,rti-auto,ipopt --Ns 25,50,200``, load 3–5): condensed / structured at
#: Nc = 8: 1.08 / 1.27 (N = 25), 1.31 / 1.66 (N = 50), 2.14 / 3.25 (N = 200); at Nc = N:
#: 1.21 / 1.45 (25), 3.26 / 3.78 (50), 91.1 / 9.7 (200). Structured beyond 100 moves here.
#: Re-measured with HPIPM bounded in process under the default budget (branch hpipmbound;
#: before, its CPU time in the guard worker was not counted): structured / condensed CPU at
#: N = 50 over Nc (``experiments/nmpc_speed/crossover.py 50 8,16,25,35,50 60``, load 3.9)
#: 1.30, 1.40, 1.27, 1.16, 0.89 for 16, 32, 50, 70, 100 moves; at N = 100 1.04, 1.00, 0.92
#: for 80, 100, 120 moves; at N = Nc = 50 six runs gave 0.89-1.05: the crossover is at
#: 100 moves, the threshold stays.
AUTO_MOVES_PER_STATE_DIRECT = 10.0


class FormulationNotSupportedError(ValidationError):
    """A feature of the OCP that a QP formulation does not handle yet."""


def auto_formulation(N: int, Nc: int, nz: int, nu: int, has_soft: bool,
                     direct_hpipm: bool = False) -> str:
    """The formulation ``"auto"`` resolves to: ``"structured"`` or ``"condensed"``.

    The condensed QP has ``Nc·nu`` variables and a dense Hessian: its solve grows with
    ``(Nc·nu)³`` and its condensing with ``N·nz²·Nc·nu``; the structured QP's Riccati solve
    grows with ``N·(nx + nu)³`` plus a fixed cost per call. Structured when
    ``Nc·nu > k·(nz + nu)`` (many free moves), condensed otherwise, with
    ``k = AUTO_MOVES_PER_STATE_DIRECT`` when HPIPM's direct path is used (``direct_hpipm``:
    the C layer over the HPIPM library CasADi ships) and ``k = AUTO_MOVES_PER_STATE`` without
    it (CasADi's plugin, which builds HPIPM's workspace in every call, or another sparse
    backend); both measured on Delphin2 (see the constants). Soft output constraints are not
    supported by the structured form yet: always condensed then.
    """
    del N
    if has_soft:
        return "condensed"
    per_state = AUTO_MOVES_PER_STATE_DIRECT if direct_hpipm else AUTO_MOVES_PER_STATE
    return "structured" if Nc * nu > per_state * (nz + nu) else "condensed"


def resolve_formulation(formulation: str, ocp: MultipleShootingOCP, backend: str | None) -> str:
    """The QP form a controller uses: ``formulation`` with ``"auto"`` decided.

    ``"auto"`` becomes ``"structured"`` only when :func:`auto_formulation` says so and the
    backend can use it (None: HPIPM is chosen, ``"hpipm"``, or a backend that takes sparse
    data); otherwise ``"condensed"``. HPIPM's direct path counts when HPIPM would be used
    (backend None or ``"hpipm"``) and its C layer loads here.
    """
    from mpc_casadi.qp.solvers import get_backend, structured_backends
    from mpc_casadi.qp.solvers.hpipm_ import hpipm_direct_available

    choice = formulation
    if formulation == "auto":
        has_hpipm = "hpipm" in structured_backends()
        if backend is None:
            usable = bool(structured_backends())
        else:
            usable = backend in structured_backends() or get_backend(backend).accepts_sparse
        direct = has_hpipm and backend in (None, "hpipm") and hpipm_direct_available()
        choice = auto_formulation(ocp.N, ocp.Nc, ocp.nz, ocp.nu, bool(ocp.n_slack), direct)
        # the structured form does not take model parameters yet
        choice = choice if usable and not getattr(ocp, "n_p", 0) else "condensed"
    if backend in structured_backends() and choice != "structured":
        raise FormulationNotSupportedError(
            f"backend {backend!r} solves stage-structured QPs only, not formulation "
            f"{choice!r}; use formulation='structured'"
        )
    return choice


def structured_default_backend() -> str:
    """``"hpipm"`` when CasADi's plugin loads here, else OSQP (sparse data)."""
    from mpc_casadi.qp.solvers import structured_backends

    return "hpipm" if "hpipm" in structured_backends() else "osqp"


@dataclass
class QPForm:
    """How a controller builds its QP subproblems (see :func:`choose_qp_form`)."""

    formulation: str
    structured: StructuredOCP | None = None
    condensing: object | None = None  # a mpc_casadi.nmpc.condensing.CasadiCondensing
    backend: str | None = None  # the backend to use instead of the default (None: keep it)


def choose_qp_form(ocp: MultipleShootingOCP, backend: str | None, z0: np.ndarray,
                   u0: np.ndarray) -> QPForm:
    """The QP builders of a controller: structured, generated-C condensing or numpy condensing.

    ``formulation="auto"`` is decided by :func:`resolve_formulation`; the structured form gets
    HPIPM when no backend is given; ``compile=True`` with few moves gets the generated-C
    condensing (:func:`~mpc_casadi.nmpc.condensing.compiled_condensing_pays`), self-checked
    against the numpy one at the initial guess ``(z0, u0)``.
    """
    from mpc_casadi.nmpc.condensing import CasadiCondensing, compiled_condensing_pays

    s = ocp.settings
    form = QPForm(resolve_formulation(s.formulation, ocp, backend))
    if s.solver == "ipopt":
        return form
    if form.formulation == "structured":
        form.structured = StructuredOCP(ocp)
        if backend is None:
            form.backend = structured_default_backend()
    elif (form.formulation == "condensed" and s.compile and not getattr(ocp, "n_p", 0)
          and compiled_condensing_pays(ocp)):  # the generated condensing has no parameters
        U0 = np.tile(u0, (s.Nc, 1))
        form.condensing = CasadiCondensing.build(ocp, ocp.simulate(z0, U0), U0 + 0.01, u0)
    return form


@dataclass
class StagePoint:
    """The trajectory a structured QP was built at (nodes ``Z`` 0…N, moves ``U``)."""

    Z: np.ndarray
    U: np.ndarray


class StructuredSubQP:
    """One structured QP subproblem, affine in ``δz_0`` (through ``b`` and ``q``) and ``r``.

    Same interface as :class:`~mpc_casadi.nmpc.transcription.SubQP`: :meth:`vectors`,
    :meth:`template`, :meth:`problem`, :meth:`step`.
    """

    kind = "structured"
    n_slack = 0
    convex = True

    def __init__(self, owner: StructuredOCP, packed: np.ndarray, Z: np.ndarray,
                 U: np.ndarray) -> None:
        o = owner
        self._o = o
        self.lin = StagePoint(Z.copy(), U.copy())
        self.n_du = o.n_du
        s = o._split
        packed = packed.copy()  # one copy; the blocks below are views of it
        self.P = o._P_proto.with_data(packed[s[0]])
        self.q0 = packed[s[1]]
        self.Qr = packed[s[2]].reshape(o.n, o.ny)
        self.A = o._A_proto.with_data(packed[s[3]])
        self.b0 = packed[s[4]]
        self.Bz = packed[s[5]].reshape(o.nz, o.m_eq).T  # ∂(−b)/∂δz_0
        self.Qz = packed[s[6]].reshape(o.nz, o.n).T  # ∂q/∂δz_0
        lb, ub = o.lb_template.copy(), o.ub_template.copy()
        lb[o.lb_idx] = packed[s[7]]
        ub[o.ub_idx] = packed[s[8]]
        self.lb, self.ub = lb, ub

    def vectors(self, dz0: np.ndarray, r: np.ndarray) -> dict[str, np.ndarray]:
        """The QP vectors for an initial-state step ``dz0`` and a set-point ``r``."""
        q = self.q0 + self.Qr @ r
        q += self.Qz @ dz0
        return {"q": q, "b": self.b0 - self.Bz @ dz0}

    def template(self) -> QPProblem:
        """The QP at ``δz_0 = 0``, r = 0 (a :class:`~mpc_casadi.qp.staged.StagedQP`)."""
        o = self._o
        return staged_qp(o.stages, P=self.P, q=self.q0, A=self.A, b=self.b0, lb=self.lb,
                         ub=self.ub)

    def problem(self, dz0: np.ndarray, r: np.ndarray) -> QPProblem:
        """The full QP for ``dz0`` and ``r``."""
        return self.template().with_vectors(self.vectors(dz0, r))

    def step(self, x: np.ndarray, dz0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The solution as ``(δU (Nc, nu), δZ (N+1, nz), ε)``.

        The disturbance part of every node moves to the corrected estimate:
        ``δd_k = d̂ − d_k`` (the constant-disturbance dynamics, solved exactly).
        """
        o = self._o
        nx = o.nx
        dZ = np.empty((o.N + 1, o.nz))
        dZ[0] = dz0
        dZ[1:, :nx] = x[o.dx_idx]
        Zd = self.lin.Z[:, nx:]
        dZ[1:, nx:] = (Zd[0] + dz0[nx:]) - Zd[1:]
        return x[o.u_idx], dZ, np.zeros(0)


class StructuredOCP:
    """The QP of a :class:`MultipleShootingOCP` in stage structure (HPIPM's form).

    Stages k = 0…N with states ``x_k = [δx_k; s_k]`` (model states and ``s_k = δu_{k−1}``,
    the move applied on interval k−1; ``x_0`` eliminated: ``δz_0`` enters ``b``) and inputs
    ``w_k = δu_k − δu_{k−1}`` (the change of the move, ``δu_{−1} = 0``) for k < Nc; after
    Nc the state holds the last move. In these variables every cost term is stage-wise and
    block-diagonal (Δu weight on ``w_k``, input weight on ``s_{k+1}``, output and state
    weights on ``δx_k``) and every input limit is a bound (rate limits on ``w_k``, amplitude
    limits on ``s_{k+1}``): the QP has no inequality rows. The disturbance states of the
    augmented model (``d⁺ = d``) are not stage variables: ``δd_k = d̂ − d_k`` is known from
    the estimate and enters ``b`` and ``q`` as data (affine in ``δz_0``). Variables
    ``[w_0, x_1, w_1, …, x_N]``; dynamics ``A_k x_k + B_k w_k − x_{k+1} = b_k``. The QP has
    the same minimisers in ``(δU, δZ)`` as the condensed and sparse forms.

    One CasADi function (``compile=True``: generated C) maps ``(Z, U, u_prev)`` to every number
    of the QP (integration, sensitivities, Hessian and constraint nonzeros in CSC order, the
    gradient and its set-point and initial-state maps, bounds); the per-step Python work is
    slicing.
    """

    def __init__(self, ocp: MultipleShootingOCP, compile: bool = False) -> None:
        if ocp.n_slack:
            raise FormulationNotSupportedError(
                "soft output constraints are not supported by formulation 'structured' yet; "
                "use formulation='condensed' or 'sparse'"
            )
        if getattr(ocp, "n_p", 0):
            raise FormulationNotSupportedError(
                "model parameters are not supported by formulation 'structured' yet; "
                "use formulation='condensed' or 'sparse'"
            )
        self.ocp = ocp
        s = ocp.settings
        N, Nc, nz, nu, ny, nx = ocp.N, ocp.Nc, ocp.nz, ocp.nu, ocp.ny, ocp.nx
        self.N, self.Nc, self.nz, self.nu, self.ny, self.nx = N, Nc, nz, nu, ny, nx
        self.n_du = Nc * nu
        ns = nx + nu
        nxk = [0] + [ns] * N
        nuk = [nu if k < Nc else 0 for k in range(N)] + [0]
        xoff, uoff, off = [], [], 0
        for k in range(N + 1):
            xoff.append(off)
            off += nxk[k]
            uoff.append(off)
            off += nuk[k]
        n = off
        self.n = n
        dx = {k: [xoff[k] + i for i in range(nx)] for k in range(1, N + 1)}
        sx = {k: [xoff[k] + nx + i for i in range(nu)] for k in range(1, N + 1)}
        wv = {k: [uoff[k] + i for i in range(nuk[k])] for k in range(N + 1)}
        #: δu_j = s_{j+1}; δx_k at nodes 1…N
        self.u_idx = np.array([sx[j + 1] for j in range(Nc)], dtype=int)
        self.dx_idx = np.array([dx[k] for k in range(1, N + 1)], dtype=int).reshape(N, nx)
        # ---- symbols and the linearisation (the existing mapped Jacobian functions)
        Zs, Us, up = ca.MX.sym("Z", nz, N + 1), ca.MX.sym("U", nu, Nc), ca.MX.sym("u_prev", nu)
        Uint = ca.horzcat(*[Us[:, int(j)] for j in ocp.cidx])
        zf, Ajac, Bjac = ocp.jac_map(Zs[:, :N], Uint, ca.DM(0, N))  # no model parameters here
        y, Cjac = ocp.out_map(Zs[:, 1:], ca.DM(0, N))
        nd = nz - nx
        # δd_k at δz_0 = 0: the disturbance of node 0 minus that of node k (zero on a guess
        # with a constant disturbance, which the constant-disturbance dynamics keep)
        dd0 = ca.repmat(Zs[nx:, 0], 1, N + 1) - Zs[nx:, :] if nd else ca.MX(0, N + 1)
        Rd, Wu, Wx = ocp.Rd, ocp.Wu, ocp.Wx
        Qw = ocp.Qw  # (N, ny)
        # ---- Hessian: blocks placed at (rows, cols); one permutation puts them in CSC order
        hess = _Triplets()
        R, W = np.diag(Rd), np.diag(Wu)
        Cx = [Cjac[:, (k - 1) * nz : (k - 1) * nz + nx] for k in range(1, N + 1)]
        Cd = [Cjac[:, (k - 1) * nz + nx : k * nz] for k in range(1, N + 1)]
        for k in range(N + 1):
            if k >= 1:
                Ck = Cx[k - 1]
                blk = ca.mtimes(Ck.T, ca.mtimes(ca.diag(ca.DM(Qw[k - 1])), Ck))
                blk += ca.diag(ca.DM(Wx))
                hess.put(dx[k], dx[k], blk)
                hess.put(sx[k], sx[k], W)  # input weight on the move of interval k−1
            if wv[k]:
                hess.put(wv[k], wv[k], R)
        H = hess.matrix(n, n)
        # ---- gradient (at r = 0, δz_0 = 0), its set-point and initial-state maps
        d = Us - ca.horzcat(up, Us[:, : Nc - 1])  # (nu, Nc): U_j − U_{j−1}
        Rdm, Wum, uref = ca.DM(Rd), ca.DM(Wu), ca.DM(ocp.u_ref)
        parts, idx = [], []
        grad_r, grad_z = _Triplets(), _Triplets()
        for k in range(N + 1):
            if k < Nc:
                parts.append(Rdm * d[:, k])
                idx += wv[k]
            if k >= 1:
                j = int(ocp.cidx[k - 1])
                parts.append(Wum * (Us[:, j] - uref))
                idx += sx[k]
                Qk = ca.DM(Qw[k - 1])
                e = y[:, k - 1] + (ca.mtimes(Cd[k - 1], dd0[:, k]) if nd else 0)
                gz = ca.mtimes(Cx[k - 1].T, Qk * e)
                gz += ca.DM(Wx) * (Zs[:nx, k] - ca.DM(ocp.x_ref))
                parts.append(gz)
                idx += dx[k]
                grad_r.put(dx[k], list(range(ny)), -ca.mtimes(Cx[k - 1].T, ca.diag(Qk)))
                if nd:
                    grad_z.put(dx[k], list(range(nx, nz)),
                               ca.mtimes(Cx[k - 1].T, ca.mtimes(ca.diag(Qk), Cd[k - 1])))
        g = _scatter(n, idx, ca.vertcat(*parts))
        Gr = ca.densify(grad_r.matrix(n, ny))
        Gz = ca.densify(grad_z.matrix(n, nz))
        # ---- dynamics rows: stage k gives ns rows, A_k x_k + B_k w_k − x_{k+1} = b_k
        dyn, bz = _Triplets(), _Triplets()
        eye = np.eye(nu)
        b_parts = []
        for k in range(N):
            r0 = k * ns
            rz = list(range(r0, r0 + nx))
            ru = list(range(r0 + nx, r0 + ns))
            Axx = Ajac[:nx, k * nz : k * nz + nx]
            Axd = Ajac[:nx, k * nz + nx : (k + 1) * nz]
            Bk = Bjac[:nx, k * nu : (k + 1) * nu]
            if k >= 1:
                dyn.put(rz, dx[k], Axx)
                dyn.put(rz, sx[k], Bk)
                dyn.put(ru, sx[k], eye)
            if k < Nc:
                dyn.put(rz, wv[k], Bk)
                dyn.put(ru, wv[k], eye)
            nxt = dx[k + 1] + sx[k + 1]
            dyn.diagonal(rz + ru, nxt, -1.0)  # −I on x_{k+1}: diagonal only (HPIPM's form)
            a = zf[:nx, k] - Zs[:nx, k + 1]
            if nd:
                a = a + ca.mtimes(Axd, dd0[:, k])
                bz.put(rz, list(range(nx, nz)), Axd)
            if k == 0:
                bz.put(rz, list(range(nx)), Axx)
            b_parts += [-a, ca.MX.zeros(nu, 1)]
        m_eq = N * ns
        self.m_eq = m_eq
        Aeq = dyn.matrix(m_eq, n)
        beq = ca.vertcat(*b_parts)
        Bz = ca.densify(bz.matrix(m_eq, nz))
        # ---- bounds: rate limits on w_j, amplitude limits on s_{j+1}, state bounds on δx_k
        c = ocp.constraints
        m = s.steps_per_interval
        lb_idx, ub_idx, lb_parts, ub_parts = [], [], [], []
        for j in range(s.n_constrained):
            scale = 1.0 if j == 0 else float(m)
            for i in range(nu):
                for lim, U_ref, var in ((c.du_min[i] * scale, d[i, j], wv[j][i]),
                                        (c.u_min[i], Us[i, j], sx[j + 1][i])):
                    if np.isfinite(lim):
                        lb_idx.append(var)
                        lb_parts.append(lim - U_ref)
                for lim, U_ref, var in ((c.du_max[i] * scale, d[i, j], wv[j][i]),
                                        (c.u_max[i], Us[i, j], sx[j + 1][i])):
                    if np.isfinite(lim):
                        ub_idx.append(var)
                        ub_parts.append(lim - U_ref)
        sb = ocp.state_bounds
        if sb is not None:
            for k in range(1, N + 1):
                for i in range(nx):
                    if np.isfinite(sb.x_min[i]):
                        lb_idx.append(dx[k][i])
                        lb_parts.append(sb.x_min[i] - Zs[i, k])
                    if np.isfinite(sb.x_max[i]):
                        ub_idx.append(dx[k][i])
                        ub_parts.append(sb.x_max[i] - Zs[i, k])
        self.lb_idx, self.ub_idx = np.array(lb_idx, int), np.array(ub_idx, int)
        self.lb_template = np.full(n, -np.inf)
        self.ub_template = np.full(n, np.inf)
        lbv = ca.vertcat(*lb_parts) if lb_parts else ca.MX.zeros(0, 1)
        ubv = ca.vertcat(*ub_parts) if ub_parts else ca.MX.zeros(0, 1)
        # ---- one function, one packed output
        outs = [H.nz[:] if H.nnz() else ca.MX.zeros(0, 1), g, ca.vec(Gr.T),
                Aeq.nz[:], beq, ca.vec(Bz), ca.vec(Gz), lbv, ubv]
        outs = [ca.densify(ca.vec(o)) for o in outs]
        sizes = np.array([o.numel() for o in outs])
        bounds = np.concatenate([[0], np.cumsum(sizes)])
        self._split = [slice(int(bounds[i]), int(bounds[i + 1])) for i in range(len(outs))]
        packed = ca.vertcat(*outs)
        fun = ca.Function("nmpc_structured_qp", [Zs, Us, up], [packed],
                          ["Z", "U", "u_prev"], ["qp"])
        if compile or s.compile:
            self.prepare_fn = maybe_compile(fun, "nmpc_structured_qp", True)
        else:
            self.prepare_fn = _expanded(fun)
        self._call = BufferedCall(self.prepare_fn, ((N + 1, nz), (Nc, nu), (nu,)))
        Hs, As = H.sparsity(), Aeq.sparsity()
        self.h_indptr = np.array(Hs.colind(), dtype=np.int32)
        self.h_indices = np.array(Hs.row(), dtype=np.int32)
        self.a_indptr = np.array(As.colind(), dtype=np.int32)
        self.a_indices = np.array(As.row(), dtype=np.int32)
        self._P_proto = _CscPattern(self.h_indices, self.h_indptr, (n, n))
        self._A_proto = _CscPattern(self.a_indices, self.a_indptr, (m_eq, n))
        digest = hashlib.sha1()
        for arr in (self.h_indptr, self.h_indices, self.a_indptr, self.a_indices):
            digest.update(np.ascontiguousarray(arr).tobytes())
        eq_stage = np.repeat(np.arange(N), ns)
        self.stages = StageStructure(
            tuple(nxk), tuple(nuk), eq_stage, np.zeros(0, dtype=int), convex=True,
            key=f"nmpc-{n}-{m_eq}-0-{digest.hexdigest()[:16]}",
        )

    def subproblem(self, Z: np.ndarray, U: np.ndarray, u_prev: np.ndarray) -> StructuredSubQP:
        """The structured QP linearised along ``(Z, U)`` (one call of :attr:`prepare_fn`)."""
        packed = self._call(Z, U, u_prev)[0]
        return StructuredSubQP(self, packed, Z, U)


class _Triplets:
    """Blocks of a sparse MX matrix collected as (row, column, value) in column-major order."""

    def __init__(self) -> None:
        self.rows: list[int] = []
        self.cols: list[int] = []
        self.vals: list = []

    def put(self, r: list[int], c: list[int], block: ca.MX | np.ndarray) -> None:
        """The block at rows ``r`` and columns ``c``."""
        for cj in c:  # column-major, as ca.vec(block)
            for ri in r:
                self.rows.append(int(ri))
                self.cols.append(int(cj))
        self.vals.append(ca.vec(block if isinstance(block, ca.MX) else ca.DM(block)))

    def diagonal(self, r: list[int], c: list[int], value: float) -> None:
        """Entries ``(r[i], c[i]) = value``."""
        self.rows.extend(int(i) for i in r)
        self.cols.extend(int(j) for j in c)
        self.vals.append(ca.DM(np.full(len(r), value)))

    def matrix(self, nrow: int, ncol: int) -> ca.MX:
        """The matrix with exactly these entries as structural nonzeros."""
        return _sparse_matrix(nrow, ncol, self.rows, self.cols, self.vals)


def _expanded(fun: ca.Function) -> ca.Function:
    """``fun`` as one SX function when it expands, else ``fun`` (e.g. an integrator plugin).

    CasADi's SX virtual machine evaluates it 1.5–1.9× faster than the MX graph (measured on
    Delphin2: 0.38 → 0.25 ms at N = 50, Nc = 8; 2.45 → 1.29 ms at N = Nc = 200).
    """
    try:
        return fun.expand()
    except RuntimeError:
        return fun


class _CscPattern:
    """A CSC pattern checked once; :meth:`with_data` makes matrices of it without checks.

    ``scipy.sparse.csc_matrix`` validates its index arrays at every construction (measured
    32 µs for a 250 × 250 pattern); the NMPC builds two matrices of a fixed pattern per step.
    """

    def __init__(self, indices: np.ndarray, indptr: np.ndarray, shape: tuple[int, int]) -> None:
        M = sp.csc_matrix((np.zeros(indices.size), indices, indptr), shape=shape)
        M.sort_indices()
        self._cls = type(M)
        self._state = dict(M.__dict__)

    def with_data(self, data: np.ndarray) -> sp.csc_matrix:
        """The matrix of this pattern with nonzeros ``data`` (kept, not copied)."""
        M = object.__new__(self._cls)
        M.__dict__ = {**self._state, "data": data}
        return M


def _sparse_matrix(nrow: int, ncol: int, rows: list[int], cols: list[int],
                   vals: list) -> ca.MX:
    """An MX matrix with exactly the given entries as structural nonzeros, in CSC order.

    ``vals`` are blocks vectorised column-major whose concatenation matches ``rows``/``cols``.
    """
    if not rows:
        return ca.MX(nrow, ncol)
    spat = ca.Sparsity.triplet(nrow, ncol, [int(r) for r in rows], [int(c) for c in cols])
    key = np.asarray(cols, dtype=np.int64) * nrow + np.asarray(rows, dtype=np.int64)
    if np.unique(key).size != key.size:
        raise ValueError("duplicate entries in a structured QP matrix")
    order = np.argsort(key, kind="stable")
    values = ca.vertcat(*vals)
    return ca.MX(spat, values[order.tolist()])


def _scatter(n: int, idx: list[int], values: ca.MX) -> ca.MX:
    """A dense length-n column with ``values`` at ``idx`` and zeros elsewhere."""
    if np.unique(idx).size != len(idx):
        raise ValueError("duplicate gradient entries")
    col = ca.MX(ca.Sparsity.triplet(n, 1, [int(i) for i in idx], [0] * len(idx)),
                values[np.argsort(np.asarray(idx), kind="stable").tolist()])
    return ca.densify(col)


__all__ = [
    "AUTO_MOVES_PER_STATE",
    "AUTO_MOVES_PER_STATE_DIRECT",
    "FormulationNotSupportedError",
    "QPForm",
    "StagePoint",
    "StructuredOCP",
    "StructuredSubQP",
    "auto_formulation",
    "choose_qp_form",
    "resolve_formulation",
    "structured_default_backend",
]
