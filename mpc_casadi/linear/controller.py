"""The MPC controller: measurement and set-point in, applied input out, with a fallback ladder."""

from __future__ import annotations

from typing import Any

import numpy as np

from mpc_casadi.core.constraints import InputConstraints, OutputConstraints, SoftOutputConstraints
from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.linear_model import LinearModel, as_linear_model
from mpc_casadi.core.model import Model
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.core.validation import (
    as_vector,
)
from mpc_casadi.estimation.observer import AugmentedObserver
from mpc_casadi.linear.disturbance import augment_disturbance, disturbance_matrix
from mpc_casadi.linear.formulation import Formulation, build_formulation
from mpc_casadi.linear.settings import MPCSettings
from mpc_casadi.qp.problem import QPSolution
from mpc_casadi.shell.controller import ControllerShell, preview_or_vector, resolve_screening
from mpc_casadi.shell.defaults import ScreeningLimits, output_reach
from mpc_casadi.shell.fallback import (
    _BUDGET_STATUSES,
    DEFAULT_PLAUSIBLE_MAGNITUDE,
    NO_RETRY_STATUSES,
    FallbackSettings,
)
from mpc_casadi.shell.screening import SignalScreen


def _split_output_constraints(
    value: Any,
) -> tuple[SoftOutputConstraints | None, OutputConstraints | None]:
    """Sort ``output_constraints`` into its soft and hard parts."""
    items = value if isinstance(value, (tuple, list)) else (value,)
    soft = hard = None
    for item in items:
        if item is None:
            continue
        if isinstance(item, SoftOutputConstraints) and soft is None:
            soft = item
        elif isinstance(item, OutputConstraints) and hard is None:
            hard = item
        else:
            raise ValidationError(
                "output_constraints must be a SoftOutputConstraints, an OutputConstraints or a "
                f"tuple of one of each, got {value!r}"
            )
    return soft, hard


class MPCController(ControllerShell):
    """Offset-free linear MPC on Wang's augmented model, for any discrete (A, B, C).

    Parameters
    ----------
    plant
        Discrete linear model of the plant (use :meth:`LinearModel.discretize` or
        :meth:`from_casadi`), or a discrete :class:`control.StateSpace` with ``D = 0``.
    settings
        Horizons, weights and formulation.
    constraints
        Hard input limits (default: none).
    backend
        Name of a QP backend from :mod:`mpc_casadi.qp.solvers` (default ``"hildreth"``).
    backend_settings
        The backend's settings dataclass (default: its defaults).
    observer
        An :class:`AugmentedObserver` on the augmented model (default: the onboard dual-LQR
        design with Q = I, R = 50·I).
    u0
        Initial input, inside the amplitude bounds (default: the point of [u_min, u_max] nearest 0).
    fallback
        Acceptance rule and fallback ladder.
    output_constraints
        Output limits: a :class:`SoftOutputConstraints` (exact L1 penalty, always feasible), an
        :class:`OutputConstraints` (hard rows; infeasible QPs go down the fallback ladder), or
        a tuple of one of each.
    record
        Keep a :class:`StepRecord` per step in :attr:`log`: ``True`` keeps the last
        :data:`DEFAULT_LOG_SIZE` records (so a long deployment does not grow without bound), an
        integer keeps that many, ``False`` none. :attr:`counters` always count every step.
    measured_disturbance
        The plant's measured-disturbance input matrix ``B_d`` (nx × nd, discrete, e.g. from
        :func:`mpc_casadi.linear.disturbance.split_inputs`): the plant is
        ``x(k+1) = A x + B u + B_d d``. The measured ``d(k)`` given to :meth:`make_step` is fed
        forward over the horizon (held constant) and into the observer's time update.
        None (default): no measured disturbance.

    """

    def __init__(
        self,
        plant: LinearModel | Any,
        settings: MPCSettings,
        constraints: InputConstraints | None = None,
        *,
        backend: str = "hildreth",
        backend_settings: Any = None,
        observer: AugmentedObserver | None = None,
        u0: Any = None,
        fallback: FallbackSettings | None = None,
        record: bool | int = True,
        output_constraints: Any = None,
        measured_disturbance: Any = None,
    ) -> None:
        from mpc_casadi.qp.solvers import make_backend

        plant = as_linear_model(plant, "plant")
        if not plant.is_discrete:
            raise ValidationError("plant must be discrete: call plant.discretize(dt) first")
        if not isinstance(settings, MPCSettings):
            raise ValidationError(f"settings must be MPCSettings, got {type(settings).__name__}")
        self.plant = plant
        self.settings = settings
        self.constraints = (constraints or InputConstraints.unconstrained(plant.nu)).broadcast(
            plant.nu
        )
        self.fallback = fallback or FallbackSettings()
        soft, hard = _split_output_constraints(output_constraints)
        Bd = None
        if measured_disturbance is not None:
            Bd = disturbance_matrix(measured_disturbance, plant)
        self.measured_disturbance = Bd
        self.formulation: Formulation = build_formulation(
            plant, settings, self.constraints, soft, hard, Bd
        )
        self._Bda = None if Bd is None else augment_disturbance(plant, Bd)
        aug = self.formulation.augmented
        if observer is None:
            observer = AugmentedObserver.dual_lqr(aug)
        elif observer.model.nx != aug.nx or observer.model.ny != aug.ny:
            raise DimensionError(
                f"observer is for {observer.model.nx} states / {observer.model.ny} outputs, "
                f"the augmented model has {aug.nx} / {aug.ny}"
            )
        self.observer = observer
        self._init_shell(
            self.fallback, self._screening_limits(), plant.ny, plant.ny, record
        )
        if self._Bda is not None:
            big = np.full(self._Bda.shape[1], DEFAULT_PLAUSIBLE_MAGNITUDE)
            self._d_screen = SignalScreen(
                "d", big.shape[0], -big, big, self.fallback.on_invalid_input == "raise"
            )
        self.backend_name = backend
        self.backend = make_backend(backend, self.formulation.template(), backend_settings)
        fb = self.fallback
        if fb.solve_time_periods > 0:
            self.backend.set_time_limit(fb.solve_time_periods * float(plant.dt))
        self._u0 = self._initial_input(u0)
        self.reset()

    def _screening_limits(self) -> ScreeningLimits:
        """Gate and plausibility ranges: the fallback settings, derived where None."""
        p, c = self.plant, self.constraints
        scale = output_reach(p.A, p.B, p.C, c.u_min, c.u_max)
        zero = np.zeros(p.ny)
        return resolve_screening(self.fallback, p.ny, p.ny, scale, scale, zero, zero)

    # -- construction helpers -------------------------------------------------------------------
    @classmethod
    def from_casadi(
        cls,
        model: Model,
        x_op: Any,
        u_op: Any,
        dt: float,
        settings: MPCSettings,
        constraints: InputConstraints | None = None,
        *,
        p: Any = None,
        **kwargs: Any,
    ) -> MPCController:
        """Linearise a CasADi model at ``(x_op, u_op)``, discretise (ZOH), build the controller.

        Without ``u0`` the controller starts from the trim input ``u_op`` (clipped into the
        amplitude bounds), so a plant held at its operating point stays there. ``p``: the
        model parameters to linearise at (None: the nominal values).
        """
        plant = model.linearize(x_op, u_op, p).discretize(dt)
        if kwargs.get("u0") is None:
            kwargs["u0"] = cls._initial_input_near(u_op, constraints, plant.nu)
        return cls(plant, settings, constraints, **kwargs)

    @staticmethod
    def _initial_input_near(
        target: Any, constraints: InputConstraints | None, nu: int
    ) -> np.ndarray:
        """The point of [u_min, u_max] nearest ``target`` (a scalar or one value per input)."""
        c = (constraints or InputConstraints.unconstrained(nu)).broadcast(nu)
        return np.clip(as_vector(target, "u_op", nu), c.u_min, c.u_max)

    def _initial_input(self, u0: Any) -> np.ndarray:
        c = self.constraints
        if u0 is None:
            return self._initial_input_near(0.0, c, c.nu)
        return c.check_input(u0, "u0").copy()

    # -- loop -----------------------------------------------------------------------------------
    @property
    def nu(self) -> int:
        """Number of inputs."""
        return self.plant.nu

    @property
    def ny(self) -> int:
        """Number of outputs."""
        return self.plant.ny

    @property
    def initial_input(self) -> np.ndarray:
        """The input the controller starts from (and returns to on :meth:`reset`)."""
        return self._u0.copy()

    @property
    def u(self) -> np.ndarray:
        """The input applied at the last step (the controller's internal input; no windup)."""
        return self._u.copy()

    def reset(self, u0: Any = None, x_hat: Any = None) -> None:
        """Restart: input back to ``u0``; observer, plan, log and counters cleared."""
        self._u = self._u0.copy() if u0 is None else self.constraints.check_input(u0, "u0").copy()
        self._enter()
        try:
            self.observer.reset(x_hat)
            self.backend.reset_warm_start()
            self._d_last: np.ndarray | None = None
            self._reset_shell()
        finally:
            self._exit()

    def make_step(self, y: Any, r: Any, d: Any = None) -> np.ndarray:
        """One control step: measured outputs ``y`` and set-point ``r`` in, applied input out.

        ``r`` is a constant set-point (length ny) or a preview of the reference over the
        prediction horizon, shape (Np, ny): row i is the set-point for y(k+i+1).
        ``d`` is the measured disturbance d(k) (length nd; only with ``measured_disturbance``):
        its move since the last step is fed forward; None, or a NaN with the ``"hold"`` policy,
        means no move. With ``FallbackSettings(partial_measurements=True)`` a NaN in some
        outputs of ``y`` means that those outputs have no sample this period. The screening,
        gate, fallback ladder and records are the shell's
        (:class:`~mpc_casadi.shell.controller.ControllerShell`).

        Returns
        -------
        ndarray
            The input to apply now, inside the amplitude and rate limits.

        """
        return ControllerShell.make_step(self, y, r, d)

    @property
    def _plan(self) -> np.ndarray | None:
        """The current plan ΔU (Nc·nu, flat), None when holding."""
        plan = self._ladder.plan
        return None if plan is None else plan.reshape(-1)

    # -- the shell's hooks ----------------------------------------------------------------------
    def _screen_setpoint(self, r: Any) -> tuple[np.ndarray | None, bool]:
        """A constant set-point (ny,) or a preview (Np, ny); see :meth:`make_step`."""
        return preview_or_vector(self._r_screen, r, self.settings.Np)

    def _disturbance_move(self, d: Any) -> np.ndarray | None:
        """Δd(k) of the measured disturbance (None: no move, or no disturbance configured)."""
        if self._Bda is None:
            if d is not None:
                raise ValidationError(
                    "d was given but the controller has no measured disturbance; build it "
                    "with MPCController(..., measured_disturbance=Bd)"
                )
            return None
        if d is None:
            return None
        d_arr, ok = self._d_screen.check(d)
        if not ok:  # "hold": keep the last valid value (no move)
            self.counters.invalid_disturbance += 1
            return None
        last, self._d_last = self._d_last, d_arr.copy()
        return None if last is None else d_arr - last

    def _estimator_initialized(self) -> bool:
        return self.observer.initialized

    def _predicted_output(self) -> np.ndarray:
        return self.observer.predicted_output()

    def _reacquire(self, y: np.ndarray) -> None:
        self.observer.reinitialize(y)
        self.backend.reset_warm_start()

    def _estimate(
        self, y: np.ndarray | None, mask: np.ndarray | None, reacquired: bool
    ) -> np.ndarray:
        del reacquired
        obs = self.observer
        return obs.make_step(y) if mask is None else obs.make_step(y, mask)

    def _solve(
        self, x_hat: np.ndarray, r: np.ndarray, u_prev: np.ndarray, dd: Any
    ) -> tuple[np.ndarray | None, SolverStatus, dict[str, Any]]:
        backend = self.backend
        retried = False
        info: dict[str, Any] = {}
        try:
            backend.update(**self.formulation.vectors(x_hat, r, u_prev, dd))
            sol = backend.solve()
            accepted = self.fallback.accepts(sol)
            if not accepted and self.fallback.cold_retry and sol.status not in NO_RETRY_STATUSES:
                retried = True
                self.counters.cold_retries += 1
                backend.reset_warm_start()
                sol = backend.solve()
                accepted = self.fallback.accepts(sol)
        except Exception as exc:  # recorded with the retry flag, then the ladder falls back
            if retried:
                self.last_error = f"{type(exc).__name__}: {exc}"
                return None, SolverStatus.NUMERICAL_ERROR, {"cold_retry": True}
            raise
        info = {
            "iterations": sol.iterations,
            "solve_time": sol.solve_time,
            "primal_residual": sol.residuals.primal,
            "budget_overrun": sol.status in _BUDGET_STATUSES,
            "cold_retry": retried,
        }
        if not accepted:
            return None, sol.status, info
        return self.formulation.delta_u(sol.x).reshape(-1, self.nu).copy(), sol.status, info

    def _on_fallback(self) -> None:
        self.backend.reset_warm_start()

    def _advance(self, u: np.ndarray, du_applied: np.ndarray, dd: Any) -> None:
        del u
        if dd is None:
            self.observer.predict(du_applied)
        else:
            self.observer.predict(du_applied, self._Bda @ dd)

    def _accepted(self, sol: QPSolution) -> bool:
        return self.fallback.accepts(sol)
