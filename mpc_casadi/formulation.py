"""Condensed (Wang) and sparse QP formulations of the same linear MPC problem."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse

from .augmented import augment
from .constraints import (
    CondensedConstraints,
    InputConstraints,
    SoftOutputConstraints,
    check_dimensions,
    condense_input_constraints,
)
from .errors import DimensionError, ValidationError
from .linear import LinearModel, as_linear_model
from .prediction import prediction_matrices
from .qp import QPProblem
from .settings import MPCSettings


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

    kind = "condensed"

    @classmethod
    def build(
        cls,
        plant: LinearModel,
        settings: MPCSettings,
        input_constraints: InputConstraints,
        soft: SoftOutputConstraints | None = None,
    ) -> CondensedFormulation:
        """Compute every constant matrix once, for a discrete plant model.

        With ``soft`` output constraints the decision vector is ``[ΔU; ε]`` (one slack per
        constrained output) and the QP gets a constant linear term ``q0`` and state-dependent
        constraint right-hand sides ``Gx x``.
        """
        plant = as_linear_model(plant)
        check_dimensions(input_constraints, plant.nu)
        aug = augment(plant)
        Np, Nc, ny, nu = settings.Np, settings.Nc, plant.ny, plant.nu
        F, Phi = prediction_matrices(aug, Np, Nc)
        qy = settings.output_weights(ny)
        ru = settings.input_weights(nu)
        Qbar = np.tile(qy, Np)
        Rbar = np.tile(ru, Nc)
        PhiTQ = Phi.T * Qbar
        E = PhiTQ @ Phi + np.diag(Rbar)
        E = 0.5 * (E + E.T)
        Fq = PhiTQ @ F
        Rq = Fq[:, -ny:].copy()
        cons = condense_input_constraints(input_constraints, Nc, settings.n_constrained)
        n_du = Nc * nu
        if soft is None:
            return cls(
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
                phi, f = Phi[i * ny + j], F[i * ny + j]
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
            Gx.append(np.zeros(aug.nx))
            labels.append(f"eps{j} >= 0")
        m_in = cons.M.shape[0]
        full = CondensedConstraints(
            M=np.vstack([M_in, np.array(rows)]),
            gamma0=np.concatenate([cons.gamma0, g0]),
            Gamma=np.vstack([cons.Gamma, np.zeros((len(rows), nu))]),
            labels=cons.labels + tuple(labels),
            Gx=np.vstack([np.zeros((m_in, aug.nx)), np.array(Gx)]),
        )
        E_full = scipy.linalg.block_diag(E, soft.quadratic * np.eye(ns))
        Fq_full = np.vstack([Fq, np.zeros((ns, aug.nx))])
        Rq_full = np.vstack([Rq, np.zeros((ns, ny))])
        q0 = np.concatenate([np.zeros(n_du), soft.penalty[outs]])
        soft_rows = np.arange(m_in, m_in + len(rows))
        return cls(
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

    def vectors(self, x: np.ndarray, r: np.ndarray, u_prev: np.ndarray) -> dict[str, np.ndarray]:
        """The per-step vectors ``q`` (and ``h`` when constrained) for state, set-point, input."""
        q = self.Fq @ x - self.Rq @ r
        if self.soft is not None:
            q = q + self.q0
        out = {"q": q}
        if self.constraints.M.shape[0]:
            out["h"] = self.constraints.gamma(u_prev, x)
        return out

    def problem(self, x: np.ndarray, r: np.ndarray, u_prev: np.ndarray) -> QPProblem:
        """The full QP for one step (for inspection, export and cross-validation)."""
        return self.template().with_data(**self.vectors(x, r, u_prev))

    def delta_u(self, solution_x: np.ndarray) -> np.ndarray:
        """The ΔU plan (Nc·nu) contained in a solution vector."""
        return solution_x[: self.n_du]

    def unconstrained(self, x: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Closed-form unconstrained ΔU, eq. (11): E⁻¹(R_q r − F_q x)."""
        n = self.n_du
        return scipy.linalg.solve(self.hard_E, self.Rq[:n] @ r - self.Fq[:n] @ x, assume_a="pos")

    def penalty_check(
        self, x: np.ndarray, r: np.ndarray, u_prev: np.ndarray, backend: str = "qpsolvers:quadprog"
    ) -> PenaltyCheck:
        """Check whether the soft-constraint penalty is exact at this state.

        Solves the *hard* version (ε fixed at 0) and returns, per constrained output, the sum of
        its rows' Lagrange multipliers: the L1 penalty is exact when ``penalty`` exceeds it.
        ``feasible`` is False when the hard problem is infeasible (then ε > 0 is the intended
        outcome, not a penalty that is too small).
        """
        from mpc_casadi.solvers import make_backend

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

    kind = "sparse"

    @classmethod
    def build(
        cls, plant: LinearModel, settings: MPCSettings, input_constraints: InputConstraints
    ) -> SparseFormulation:
        """Assemble the sparse matrices once."""
        cond = CondensedFormulation.build(plant, settings, input_constraints)
        aug = cond.augmented
        n, nu, ny = aug.nx, aug.nu, aug.ny
        Np, Nc = settings.Np, settings.Nc
        qy = settings.output_weights(ny)
        CtQC = aug.C.T @ np.diag(qy) @ aug.C
        nvar = Nc * nu + Np * n
        P = scipy.linalg.block_diag(np.diag(cond.Rbar), *([CtQC] * Np))
        Aeq = np.zeros((Np * n, nvar))
        for i in range(Np):
            rows = slice(i * n, (i + 1) * n)
            Aeq[rows, Nc * nu + i * n : Nc * nu + (i + 1) * n] = np.eye(n)
            if i < Nc:
                Aeq[rows, i * nu : (i + 1) * nu] = -aug.B
            if i > 0:
                Aeq[rows, Nc * nu + (i - 1) * n : Nc * nu + i * n] = -aug.A
        qy_stack = np.zeros((nvar, ny))
        CtQ = aug.C.T @ np.diag(qy)
        for i in range(Np):
            qy_stack[Nc * nu + i * n : Nc * nu + (i + 1) * n] = -CtQ
        Bx0 = np.zeros((Np * n, n))
        Bx0[:n] = aug.A
        return cls(cond, P, Aeq, qy_stack, Bx0)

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
        return np.hstack([M, np.zeros((M.shape[0], self.n_var - M.shape[1]))])

    def template(self) -> QPProblem:
        """The QP with fixed matrices and zero vectors."""
        m = self.condensed.constraints.M.shape[0]
        G, h = (self._G(), np.zeros(m)) if m else (None, None)
        return QPProblem(self.P, np.zeros(self.n_var), G, h, self.Aeq, np.zeros(self.Aeq.shape[0]))

    def sparse_matrices(self) -> tuple[scipy.sparse.csc_matrix, scipy.sparse.csc_matrix]:
        """P and the stacked constraint matrix [Aeq; G] as sparse CSC (for OSQP-style solvers)."""
        return scipy.sparse.csc_matrix(self.P), scipy.sparse.csc_matrix(
            np.vstack([self.Aeq, self._G()])
        )

    def vectors(self, x: np.ndarray, r: np.ndarray, u_prev: np.ndarray) -> dict[str, np.ndarray]:
        """Per-step vectors ``q``, ``b`` and ``h``."""
        out = {"q": self.qy_stack @ r, "b": self.Bx0 @ x}
        if self.condensed.constraints.M.shape[0]:
            out["h"] = self.condensed.constraints.gamma(u_prev)
        return out

    def problem(self, x: np.ndarray, r: np.ndarray, u_prev: np.ndarray) -> QPProblem:
        """The full QP for one step."""
        return self.template().with_data(**self.vectors(x, r, u_prev))

    def delta_u(self, solution_x: np.ndarray) -> np.ndarray:
        """The ΔU plan (Nc·nu) contained in a solution vector."""
        return solution_x[: self.condensed.n_var]


Formulation = CondensedFormulation | SparseFormulation


def build_formulation(
    plant: LinearModel,
    settings: MPCSettings,
    input_constraints: InputConstraints,
    soft: SoftOutputConstraints | None = None,
) -> Formulation:
    """Build the formulation named by ``settings.formulation`` (plant: LinearModel/StateSpace)."""
    plant = as_linear_model(plant)
    if settings.formulation == "sparse":
        if soft is not None:
            raise ValidationError(
                "soft output constraints are supported by the condensed formulation only; "
                "use MPCSettings(formulation='condensed')"
            )
        return SparseFormulation.build(plant, settings, input_constraints)
    return CondensedFormulation.build(plant, settings, input_constraints, soft)
