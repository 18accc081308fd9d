"""Condensed (Wang) and sparse QP formulations of the same linear MPC problem."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse

from mpc_casadi.core.augmented import augment
from mpc_casadi.core.constraints import (
    CondensedConstraints,
    InputConstraints,
    OutputConstraints,
    SoftOutputConstraints,
    check_dimensions,
    condense_input_constraints,
)
from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.linear_model import LinearModel, as_linear_model
from mpc_casadi.linear.disturbance import augment_disturbance
from mpc_casadi.linear.prediction import prediction_matrices
from mpc_casadi.linear.settings import MPCSettings
from mpc_casadi.linear.terminal import terminal_weight_matrix
from mpc_casadi.qp.problem import QPProblem


def _with_b(model: LinearModel, B: np.ndarray, C: np.ndarray) -> LinearModel:
    """``model`` with another input matrix and output matrix (for Φ_d-style predictions)."""
    return LinearModel(model.A, B, C, model.dt)


def _reduce_rows(cons: CondensedConstraints) -> CondensedConstraints:
    """Drop all-zero rows (moves a parameterisation fixes at zero) and exact duplicates."""
    keep, seen = [], set()
    for i in range(cons.M.shape[0]):
        if not np.any(cons.M[i]):
            continue  # Δu ≡ 0 there: the rate row reads 0 ≤ du_max (≥ 0 by validation)
        key = (cons.M[i].tobytes(), float(cons.gamma0[i]), cons.Gamma[i].tobytes())
        if key not in seen:
            seen.add(key)
            keep.append(i)
    labels = tuple(cons.labels[i] for i in keep)
    return CondensedConstraints(cons.M[keep], cons.gamma0[keep], cons.Gamma[keep], labels)


def _with_output_rows(
    cons: CondensedConstraints,
    hard: OutputConstraints,
    F: np.ndarray,
    Phi: np.ndarray,
    ny: int,
    Np: int,
    nx: int,
) -> CondensedConstraints:
    """Append hard output rows ``±Φ_i θ ≤ ±y_lim ∓ F_i x`` to the input rows."""
    if hard.ny != ny:
        raise DimensionError(f"output constraints are for {hard.ny} outputs, the model has {ny}")
    horizon = Np if hard.horizon is None else hard.horizon
    if horizon > Np:
        raise ValidationError(f"output constraint horizon must be ≤ Np={Np}, got {horizon}")
    rows, g0, Gx, labels = [], [], [], []
    for j in range(ny):
        for i in range(horizon):
            phi, f = Phi[i * ny + j], F[i * ny + j]
            if np.isfinite(hard.y_max[j]):
                rows.append(phi)
                g0.append(hard.y_max[j])
                Gx.append(-f)
                labels.append(f"y{j}[{i + 1}] <= y_max")
            if np.isfinite(hard.y_min[j]):
                rows.append(-phi)
                g0.append(-hard.y_min[j])
                Gx.append(f)
                labels.append(f"y{j}[{i + 1}] >= y_min")
    if not rows:
        return cons
    m, nu = cons.M.shape[0], cons.Gamma.shape[1]
    Gx_in = np.zeros((m, nx)) if cons.Gx is None else cons.Gx
    return CondensedConstraints(
        M=np.vstack([cons.M, np.array(rows)]),
        gamma0=np.concatenate([cons.gamma0, g0]),
        Gamma=np.vstack([cons.Gamma, np.zeros((len(rows), nu))]),
        labels=cons.labels + tuple(labels),
        Gx=np.vstack([Gx_in, np.array(Gx)]),
    )


@dataclass(frozen=True)
class CondensedFormulation:
    r"""Wang's condensed problem in ΔU (the seed paper's eqs. 8–12).

    .. math::
        \min_{ΔU} \tfrac12 ΔU^T E ΔU + ΔU^T (F_q x − R_q r) \quad\text{s.t.}\quad
        M ΔU \le γ_0 + Γ u_{prev}

    with ``E = ΦᵀQ̄Φ + R̄``, ``F_q = ΦᵀQ̄F`` and ``R_q = ΦᵀQ̄R̄_s``, the last ``ny`` columns of
    ``F_q``. This is half of the paper's cost ``(R_s − Y)ᵀQ̄(R_s − Y) + ΔUᵀR̄ΔU``, so the
    unconstrained minimiser is eq. (11).
    """

    plant: LinearModel
    augmented: LinearModel
    settings: MPCSettings
    F: np.ndarray
    Phi: np.ndarray
    Qbar: np.ndarray
    Rbar: np.ndarray
    E: np.ndarray
    Fq: np.ndarray
    Rq: np.ndarray
    constraints: CondensedConstraints
    input_constraints: InputConstraints
    soft: SoftOutputConstraints | None = None
    q0: np.ndarray | None = None
    n_du: int = 0
    soft_rows: np.ndarray | None = None  # row indices of M that are soft output rows
    hard_E: np.ndarray | None = None  # the ΔU block of E (without slacks)
    T: np.ndarray | None = None  # ΔU = T θ (move blocking, Laguerre); None: θ = ΔU
    terminal: np.ndarray | None = None  # terminal weight on the augmented state error
    Rq_preview: np.ndarray | None = None  # q = Fq x − Rq_preview r_stack for a preview r
    hard: OutputConstraints | None = None
    Bd_aug: np.ndarray | None = None  # measured disturbance: B_da = [B_d; C B_d]
    Fqd: np.ndarray | None = None  # q += Fqd Δd(k)
    Gd: np.ndarray | None = None  # h += Gd Δd(k) (output rows)

    kind = "condensed"

    @classmethod
    def build(
        cls,
        plant: LinearModel,
        settings: MPCSettings,
        input_constraints: InputConstraints,
        soft: SoftOutputConstraints | None = None,
        hard: OutputConstraints | None = None,
        disturbance: np.ndarray | None = None,
    ) -> CondensedFormulation:
        """Compute every constant matrix once, for a discrete plant model.

        With ``soft`` output constraints the decision vector is ``[θ; ε]`` (one slack per
        constrained output) and the QP gets a constant linear term ``q0``; soft and ``hard``
        output rows have state-dependent right-hand sides ``Gx x``. θ is ΔU itself, or its
        parameters when ``settings`` blocks the moves or uses Laguerre functions (ΔU = T θ).
        A terminal weight adds ``½ eᵀPe`` on the augmented state error at Np.

        ``disturbance`` is the plant's measured-disturbance matrix ``B_d`` (nx × nd): the
        measured move Δd(k) is fed forward over the horizon with d held constant afterwards
        (Δd(k+i) = 0, i ≥ 1), so ``Y = F x + Φ ΔU + Φ_d Δd(k)`` with ``Φ_d`` stacking
        ``C A^i B_da``; it enters ``q`` through ``Fqd`` and the output rows through ``Gd``.
        """
        plant = as_linear_model(plant)
        check_dimensions(input_constraints, plant.nu)
        aug = augment(plant)
        Np, Nc, ny, nu = settings.Np, settings.Nc, plant.ny, plant.nu
        F, Phi = prediction_matrices(aug, Np, Nc)
        nx = aug.nx
        Bda = None if disturbance is None else augment_disturbance(plant, disturbance)
        # Fe = [F, Φ_d]: the measured Δd(k) acts like extra state columns of every term
        Fe = F
        if Bda is not None:
            Fe = np.hstack([F, prediction_matrices(_with_b(aug, Bda, aug.C), Np, 1)[1]])
        nxe = Fe.shape[1]
        qy = settings.output_weights(ny)
        ru = settings.du_weights(nu)
        Qbar = np.tile(qy, Np)
        Rbar = np.tile(ru, Nc)
        T = settings.move_matrix(nu)
        Pt = terminal_weight_matrix(settings.terminal_weight, aug, qy, ru)
        if T is not None:
            Phi = Phi @ T
        PhiTQ = Phi.T * Qbar
        E = PhiTQ @ Phi + (np.diag(Rbar) if T is None else (T.T * Rbar) @ T)
        Fq = PhiTQ @ Fe
        Rpre = PhiTQ.copy()
        if Pt is not None:
            states = LinearModel(aug.A, aug.B, np.eye(aug.nx), aug.dt)
            Fx, Phix = prediction_matrices(states, Np, Nc)
            FxN, PhixN = Fx[-aug.nx :], Phix[-aug.nx :]
            if Bda is not None:
                states_d = _with_b(aug, Bda, np.eye(nx))
                FxN = np.hstack([FxN, prediction_matrices(states_d, Np, 1)[1][-nx:]])
            if T is not None:
                PhixN = PhixN @ T
            PhNP = PhixN.T @ Pt
            E = E + PhNP @ PhixN
            Fq = Fq + PhNP @ FxN
            Rpre[:, -ny:] += PhNP[:, -ny:]  # e_N = x_N − [0; r_N]
        E = 0.5 * (E + E.T)
        Rq = Fq[:, nx - ny : nx].copy()  # = Rpre summed over the horizon: A^i keeps [0; y]
        cons = condense_input_constraints(input_constraints, Nc, settings.n_constrained)
        if T is not None:
            cons = _reduce_rows(
                CondensedConstraints(cons.M @ T, cons.gamma0, cons.Gamma, cons.labels)
            )
        n_du = Phi.shape[1]
        common = {
            "T": T,
            "terminal": Pt,
            "hard": hard,
        }
        if hard is not None:
            cons = _with_output_rows(cons, hard, Fe, Phi, ny, Np, nxe)
        if soft is None:
            return cls._split_disturbance(
                plant,
                aug,
                settings,
                F,
                Phi,
                Qbar,
                Rbar,
                E,
                Fq,
                Rq,
                cons,
                input_constraints,
                None,
                np.zeros(n_du),
                n_du,
                np.zeros(0, dtype=int),
                E,
                Rq_preview=Rpre,
                Bd_aug=Bda,
                **common,
            )
        if soft.ny != ny:
            raise DimensionError(
                f"soft output constraints are for {soft.ny} outputs, the model has {ny}"
            )
        horizon = Np if soft.horizon is None else soft.horizon
        if horizon > Np:
            raise ValidationError(f"soft constraint horizon must be ≤ Np={Np}, got {horizon}")
        outs = soft.constrained_outputs
        ns = len(outs)
        M_in = np.hstack([cons.M, np.zeros((cons.M.shape[0], ns))])
        rows, g0, Gx, labels = [], [], [], []
        for s_idx, j in enumerate(outs):
            e = np.zeros(ns)
            e[s_idx] = 1.0
            for i in range(horizon):
                phi, f = Phi[i * ny + j], Fe[i * ny + j]
                if np.isfinite(soft.y_max[j]):
                    rows.append(np.concatenate([phi, -e]))
                    g0.append(soft.y_max[j])
                    Gx.append(-f)
                    labels.append(f"y{j}[{i + 1}] <= y_max + eps{j}")
                if np.isfinite(soft.y_min[j]):
                    rows.append(np.concatenate([-phi, -e]))
                    g0.append(-soft.y_min[j])
                    Gx.append(f)
                    labels.append(f"y{j}[{i + 1}] >= y_min - eps{j}")
            rows.append(np.concatenate([np.zeros(n_du), -e]))
            g0.append(0.0)
            Gx.append(np.zeros(nxe))
            labels.append(f"eps{j} >= 0")
        m_in = cons.M.shape[0]
        Gx_in = np.zeros((m_in, nxe)) if cons.Gx is None else cons.Gx
        full = CondensedConstraints(
            M=np.vstack([M_in, np.array(rows)]),
            gamma0=np.concatenate([cons.gamma0, g0]),
            Gamma=np.vstack([cons.Gamma, np.zeros((len(rows), nu))]),
            labels=cons.labels + tuple(labels),
            Gx=np.vstack([Gx_in, np.array(Gx)]),
        )
        E_full = scipy.linalg.block_diag(E, soft.quadratic * np.eye(ns))
        Fq_full = np.vstack([Fq, np.zeros((ns, nxe))])
        Rq_full = np.vstack([Rq, np.zeros((ns, ny))])
        Rpre_full = np.vstack([Rpre, np.zeros((ns, Rpre.shape[1]))])
        q0 = np.concatenate([np.zeros(n_du), soft.penalty[outs]])
        soft_rows = np.arange(m_in, m_in + len(rows))
        return cls._split_disturbance(
            plant,
            aug,
            settings,
            F,
            Phi,
            Qbar,
            Rbar,
            E_full,
            Fq_full,
            Rq_full,
            full,
            input_constraints,
            soft,
            q0,
            n_du,
            soft_rows,
            E,
            Rq_preview=Rpre_full,
            Bd_aug=Bda,
            **common,
        )

    @classmethod
    def _split_disturbance(cls, *args: object, **kwargs: object) -> CondensedFormulation:
        """Construct, splitting the Δd columns of ``Fq`` and ``Gx`` off into ``Fqd``, ``Gd``."""
        form = cls(*args, **kwargs)  # type: ignore[arg-type]
        if form.Bd_aug is None:
            return form
        nx = form.augmented.nx
        cons = form.constraints
        Gd = None
        if cons.Gx is not None:
            Gd = cons.Gx[:, nx:].copy()
            cons = dataclasses.replace(cons, Gx=cons.Gx[:, :nx].copy())
        return dataclasses.replace(
            form, Fq=form.Fq[:, :nx].copy(), Fqd=form.Fq[:, nx:].copy(), constraints=cons, Gd=Gd
        )

    @property
    def n_var(self) -> int:
        """Number of decision variables (Nc·nu, plus one slack per soft-constrained output)."""
        return self.E.shape[0]

    @property
    def n_slack(self) -> int:
        """Number of slack variables."""
        return self.n_var - self.n_du

    def slacks(self, solution_x: np.ndarray) -> np.ndarray:
        """The slack values ε of a solution (empty without soft constraints)."""
        return solution_x[self.n_du :]

    @property
    def nu(self) -> int:
        """Number of plant inputs."""
        return self.plant.nu

    def template(self) -> QPProblem:
        """The QP with the fixed matrices and zero vectors (a backend is set up on it once)."""
        m = self.constraints.M.shape[0]
        if m == 0:
            return QPProblem(self.E, np.zeros(self.n_var))
        return QPProblem(self.E, np.zeros(self.n_var), self.constraints.M, np.zeros(m))

    def vectors(
        self, x: np.ndarray, r: np.ndarray, u_prev: np.ndarray, dd: np.ndarray | None = None
    ) -> dict[str, np.ndarray]:
        """The per-step vectors ``q`` (and ``h`` when constrained) for state, set-point, input.

        ``r`` is a constant set-point (ny,) or a preview of the reference over the horizon
        (Np, ny): row i is the set-point for y(k+i+1). ``dd`` is the move Δd(k) of the measured
        disturbance (ignored without one; None: no move).
        """
        if r.ndim == 2:
            q = self.Fq @ x - self.Rq_preview @ r.reshape(-1)
        else:
            q = self.Fq @ x - self.Rq @ r
        if self.soft is not None:
            q = q + self.q0
        feed = dd is not None and self.Fqd is not None
        if feed:
            q = q + self.Fqd @ dd
        out = {"q": q}
        if self.constraints.M.shape[0]:
            h = self.constraints.gamma(u_prev, x)
            out["h"] = h + self.Gd @ dd if feed and self.Gd is not None else h
        return out

    def problem(
        self, x: np.ndarray, r: np.ndarray, u_prev: np.ndarray, dd: np.ndarray | None = None
    ) -> QPProblem:
        """The full QP for one step (for inspection, export and cross-validation)."""
        return self.template().with_data(**self.vectors(x, r, u_prev, dd))

    def delta_u(self, solution_x: np.ndarray) -> np.ndarray:
        """The ΔU plan (Nc·nu) contained in a solution vector (T θ when parameterised)."""
        theta = solution_x[: self.n_du]
        return theta if self.T is None else self.T @ theta

    def unconstrained(self, x: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Closed-form unconstrained ΔU (Nc·nu), eq. (11): E⁻¹(R_q r − F_q x) (times T).

        Without a measured-disturbance move (Δd = 0); add ``−E⁻¹ Fqd Δd`` for one.
        """
        n = self.n_du
        theta = scipy.linalg.solve(
            self.hard_E, self.Rq[:n] @ r - self.Fq[:n] @ x, assume_a="pos"
        )
        return theta if self.T is None else self.T @ theta

    def penalty_check(
        self, x: np.ndarray, r: np.ndarray, u_prev: np.ndarray, backend: str = "qpsolvers:quadprog"
    ) -> PenaltyCheck:
        """Check whether the soft-constraint penalty is exact at this state.

        Solves the *hard* version (ε fixed at 0) and returns, per constrained output, the sum of
        its rows' Lagrange multipliers: the L1 penalty is exact when ``penalty`` exceeds it.
        ``feasible`` is False when the hard problem is infeasible (then ε > 0 is the intended
        outcome, not a penalty that is too small).
        """
        from mpc_casadi.qp.solvers import make_backend

        if self.soft is None:
            raise ValidationError("penalty_check needs soft output constraints")
        n = self.n_du
        keep = np.ones(self.constraints.M.shape[0], dtype=bool)
        keep[self.soft_rows[np.all(self.constraints.M[self.soft_rows, :n] == 0, axis=1)]] = False
        M = self.constraints.M[keep][:, :n]
        h = self.constraints.gamma(u_prev, x)[keep]
        q = (self.Fq @ x - self.Rq @ r)[:n]
        sol = make_backend(backend, QPProblem(self.hard_E, q, M, h)).solve()
        outs = self.soft.constrained_outputs
        kept_rows = np.flatnonzero(keep)
        required = np.zeros(len(outs))
        if sol.is_solved and sol.z is not None:
            labels = np.array(self.constraints.labels)[kept_rows]
            for s_idx, j in enumerate(outs):
                mine = np.array([lab.endswith(f"eps{j}") for lab in labels])
                required[s_idx] = float(np.sum(np.maximum(sol.z[mine], 0.0)))
        penalty = self.soft.penalty[outs]
        return PenaltyCheck(
            feasible=sol.is_solved,
            required=required,
            penalty=penalty,
            exact=bool(sol.is_solved and np.all(penalty > required)),
            status=sol.status.value,
        )


@dataclass(frozen=True)
class PenaltyCheck:
    """Result of :meth:`CondensedFormulation.penalty_check` (per constrained output)."""

    feasible: bool
    required: np.ndarray
    penalty: np.ndarray
    exact: bool
    status: str


@dataclass(frozen=True)
class SparseFormulation:
    r"""The same problem with the predicted augmented states as variables.

    Variables ``z = [ΔU (Nc·nu); x_1 … x_Np (Np·n)]``; equalities ``x_{i+1} = A x_i + B Δu_i``
    (``Δu_i = 0`` for ``i ≥ Nc``), cost ``½ Σ (C x_i − r)ᵀ Q (C x_i − r) + ½ ΔUᵀ R̄ ΔU``, and the
    same rows ``M ΔU ≤ γ``. Its optimal ΔU equals the condensed one.
    """

    condensed: CondensedFormulation
    P: np.ndarray
    Aeq: np.ndarray
    qy_stack: np.ndarray  # maps r -> linear term of the state block
    Bx0: np.ndarray  # maps x(k) -> b
    qy_preview: np.ndarray | None = None  # maps a preview r_stack (Np·ny) -> linear term
    G_out: np.ndarray | None = None  # hard output rows on the predicted states
    h_out: np.ndarray | None = None
    Bd0: np.ndarray | None = None  # maps the measured Δd(k) -> b (first block B_da)

    kind = "sparse"

    @classmethod
    def build(
        cls,
        plant: LinearModel,
        settings: MPCSettings,
        input_constraints: InputConstraints,
        hard: OutputConstraints | None = None,
        disturbance: np.ndarray | None = None,
    ) -> SparseFormulation:
        """Assemble the sparse matrices once (variables ``[θ; x_1 … x_Np]``, ΔU = T θ).

        A measured disturbance ``B_d`` enters the first equality only:
        ``x_1 = A x_0 + B Δu_0 + B_da Δd(k)``.
        """
        cond = CondensedFormulation.build(
            plant, settings, input_constraints, disturbance=disturbance
        )
        aug = cond.augmented
        n, nu, ny = aug.nx, aug.nu, aug.ny
        Np, Nc = settings.Np, settings.Nc
        T = cond.T
        nth = cond.n_du
        qy = settings.output_weights(ny)
        CtQC = aug.C.T @ np.diag(qy) @ aug.C
        nvar = nth + Np * n
        R_blk = np.diag(cond.Rbar) if T is None else (T.T * cond.Rbar) @ T
        P = scipy.linalg.block_diag(R_blk, *([CtQC] * Np))
        Pt = cond.terminal
        if Pt is not None:
            P[nvar - n :, nvar - n :] += Pt
        Aeq = np.zeros((Np * n, nvar))
        Adu = np.zeros((Np * n, Nc * nu))
        for i in range(Np):
            rows = slice(i * n, (i + 1) * n)
            Aeq[rows, nth + i * n : nth + (i + 1) * n] = np.eye(n)
            if i < Nc:
                Adu[rows, i * nu : (i + 1) * nu] = -aug.B
            if i > 0:
                Aeq[rows, nth + (i - 1) * n : nth + i * n] = -aug.A
        Aeq[:, :nth] = Adu if T is None else Adu @ T
        qy_stack = np.zeros((nvar, ny))
        qy_preview = np.zeros((nvar, Np * ny))
        CtQ = aug.C.T @ np.diag(qy)
        for i in range(Np):
            qy_stack[nth + i * n : nth + (i + 1) * n] = -CtQ
            qy_preview[nth + i * n : nth + (i + 1) * n, i * ny : (i + 1) * ny] = -CtQ
        if Pt is not None:  # e_N = x_N − [0; r_N]
            qy_stack[nvar - n :] -= Pt[:, -ny:]
            qy_preview[nvar - n :, -ny:] -= Pt[:, -ny:]
        Bx0 = np.zeros((Np * n, n))
        Bx0[:n] = aug.A
        G_out = h_out = None
        if hard is not None:
            if hard.ny != ny:
                raise DimensionError(
                    f"output constraints are for {hard.ny} outputs, the model has {ny}"
                )
            horizon = Np if hard.horizon is None else hard.horizon
            if horizon > Np:
                raise ValidationError(
                    f"output constraint horizon must be ≤ Np={Np}, got {horizon}"
                )
            g_rows, h_vals = [], []
            for j in range(ny):
                for i in range(horizon):
                    row = np.zeros(nvar)
                    row[nth + i * n : nth + (i + 1) * n] = aug.C[j]
                    if np.isfinite(hard.y_max[j]):
                        g_rows.append(row)
                        h_vals.append(hard.y_max[j])
                    if np.isfinite(hard.y_min[j]):
                        g_rows.append(-row)
                        h_vals.append(-hard.y_min[j])
            if g_rows:
                G_out, h_out = np.array(g_rows), np.array(h_vals)
        Bd0 = None
        if cond.Bd_aug is not None:
            Bd0 = np.zeros((Np * n, cond.Bd_aug.shape[1]))
            Bd0[:n] = cond.Bd_aug
        return cls(cond, P, Aeq, qy_stack, Bx0, qy_preview, G_out, h_out, Bd0)

    @property
    def n_var(self) -> int:
        """Number of decision variables."""
        return self.P.shape[0]

    @property
    def nu(self) -> int:
        """Number of plant inputs."""
        return self.condensed.nu

    @property
    def input_constraints(self) -> InputConstraints:
        """The hard input limits."""
        return self.condensed.input_constraints

    @property
    def settings(self) -> MPCSettings:
        """The tuning."""
        return self.condensed.settings

    @property
    def augmented(self) -> LinearModel:
        """The augmented model."""
        return self.condensed.augmented

    def _G(self) -> np.ndarray:
        M = self.condensed.constraints.M
        G = np.hstack([M, np.zeros((M.shape[0], self.n_var - M.shape[1]))])
        return G if self.G_out is None else np.vstack([G, self.G_out])

    def _n_rows(self) -> int:
        m = self.condensed.constraints.M.shape[0]
        return m + (0 if self.G_out is None else self.G_out.shape[0])

    def template(self) -> QPProblem:
        """The QP with fixed matrices and zero vectors."""
        m = self._n_rows()
        G, h = (self._G(), np.zeros(m)) if m else (None, None)
        return QPProblem(self.P, np.zeros(self.n_var), G, h, self.Aeq, np.zeros(self.Aeq.shape[0]))

    def sparse_matrices(self) -> tuple[scipy.sparse.csc_matrix, scipy.sparse.csc_matrix]:
        """P and the stacked constraint matrix [Aeq; G] as sparse CSC (for OSQP-style solvers)."""
        return scipy.sparse.csc_matrix(self.P), scipy.sparse.csc_matrix(
            np.vstack([self.Aeq, self._G()])
        )

    def vectors(
        self, x: np.ndarray, r: np.ndarray, u_prev: np.ndarray, dd: np.ndarray | None = None
    ) -> dict[str, np.ndarray]:
        """Per-step vectors ``q``, ``b`` and ``h`` (``r``: (ny,) or a preview (Np, ny)).

        ``dd``: the measured disturbance move Δd(k) (ignored without one).
        """
        q = self.qy_preview @ r.reshape(-1) if r.ndim == 2 else self.qy_stack @ r
        b = self.Bx0 @ x
        if dd is not None and self.Bd0 is not None:
            b = b + self.Bd0 @ dd
        out = {"q": q, "b": b}
        if self._n_rows():
            h = self.condensed.constraints.gamma(u_prev)
            out["h"] = h if self.h_out is None else np.concatenate([h, self.h_out])
        return out

    def problem(
        self, x: np.ndarray, r: np.ndarray, u_prev: np.ndarray, dd: np.ndarray | None = None
    ) -> QPProblem:
        """The full QP for one step."""
        return self.template().with_data(**self.vectors(x, r, u_prev, dd))

    def delta_u(self, solution_x: np.ndarray) -> np.ndarray:
        """The ΔU plan (Nc·nu) contained in a solution vector."""
        return self.condensed.delta_u(solution_x[: self.condensed.n_var])


Formulation = CondensedFormulation | SparseFormulation


def build_formulation(
    plant: LinearModel,
    settings: MPCSettings,
    input_constraints: InputConstraints,
    soft: SoftOutputConstraints | None = None,
    hard: OutputConstraints | None = None,
    disturbance: np.ndarray | None = None,
) -> Formulation:
    """Build the formulation named by ``settings.formulation`` (plant: LinearModel/StateSpace).

    ``disturbance``: the plant's measured-disturbance input matrix ``B_d`` (nx × nd) or None.
    """
    plant = as_linear_model(plant)
    if settings.formulation == "sparse":
        if soft is not None:
            raise ValidationError(
                "soft output constraints are supported by the condensed formulation only; "
                "use MPCSettings(formulation='condensed')"
            )
        return SparseFormulation.build(plant, settings, input_constraints, hard, disturbance)
    return CondensedFormulation.build(
        plant, settings, input_constraints, soft, hard, disturbance
    )
