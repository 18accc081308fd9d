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
    check_dimensions,
    condense_input_constraints,
)
from .linear import LinearModel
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

    kind = "condensed"

    @classmethod
    def build(
        cls, plant: LinearModel, settings: MPCSettings, input_constraints: InputConstraints
    ) -> CondensedFormulation:
        """Compute every constant matrix once, for a discrete plant model."""
        check_dimensions(input_constraints, plant.nu)
        aug = augment(plant)
        F, Phi = prediction_matrices(aug, settings.Np, settings.Nc)
        qy = settings.output_weights(plant.ny)
        ru = settings.input_weights(plant.nu)
        Qbar = np.tile(qy, settings.Np)
        Rbar = np.tile(ru, settings.Nc)
        PhiTQ = Phi.T * Qbar
        E = PhiTQ @ Phi + np.diag(Rbar)
        Fq = PhiTQ @ F
        Rq = Fq[:, -plant.ny :].copy()
        cons = condense_input_constraints(input_constraints, settings.Nc, settings.n_constrained)
        return cls(
            plant,
            aug,
            settings,
            F,
            Phi,
            Qbar,
            Rbar,
            0.5 * (E + E.T),
            Fq,
            Rq,
            cons,
            input_constraints,
        )

    @property
    def n_var(self) -> int:
        """Number of decision variables (Nc·nu)."""
        return self.E.shape[0]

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
        out = {"q": self.Fq @ x - self.Rq @ r}
        if self.constraints.M.shape[0]:
            out["h"] = self.constraints.gamma(u_prev)
        return out

    def problem(self, x: np.ndarray, r: np.ndarray, u_prev: np.ndarray) -> QPProblem:
        """The full QP for one step (for inspection, export and cross-validation)."""
        return self.template().with_data(**self.vectors(x, r, u_prev))

    def delta_u(self, solution_x: np.ndarray) -> np.ndarray:
        """The ΔU plan (Nc·nu) contained in a solution vector."""
        return solution_x[: self.n_var]

    def unconstrained(self, x: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Closed-form unconstrained ΔU, eq. (11): E⁻¹(R_q r − F_q x)."""
        return scipy.linalg.solve(self.E, self.Rq @ r - self.Fq @ x, assume_a="pos")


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
    plant: LinearModel, settings: MPCSettings, input_constraints: InputConstraints
) -> Formulation:
    """Build the formulation named by ``settings.formulation``."""
    if settings.formulation == "sparse":
        return SparseFormulation.build(plant, settings, input_constraints)
    return CondensedFormulation.build(plant, settings, input_constraints)
