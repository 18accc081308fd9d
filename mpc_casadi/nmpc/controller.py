"""The nonlinear MPC controller: RTI, SQP or IPOPT on a multiple-shooting OCP, with fallbacks."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpc_casadi.core.constraints import InputConstraints, SoftOutputConstraints
from mpc_casadi.core.dynamics import DiscreteModel
from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.model import Model
from mpc_casadi.core.parameters import parameter_preview
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.core.validation import as_vector, positive_int, to_float_array
from mpc_casadi.estimation.ekf import DisturbanceEKF, StateFeedback, make_estimator
from mpc_casadi.nmpc.settings import NMPCSettings
from mpc_casadi.nmpc.transcription import MultipleShootingOCP, StateBounds, SubQP
from mpc_casadi.qp.problem import QPProblem
from mpc_casadi.shell.fallback import FallbackSettings
from mpc_casadi.shell.records import DEFAULT_LOG_SIZE, StepCounters, StepRecord


@dataclass
class NMPCStepRecord(StepRecord):
    """A :class:`~mpc_casadi.StepRecord` with the NMPC's phases and estimates.

    ``prep_time``: the preparation phase used by this step (linearisation, QP build, backend
    setup); ``feedback_time``: measurement in → input out (estimator update, QP solve(s));
    ``sqp_iterations``: QPs solved (IPOPT: its iterations); ``iterations``: QP-solver iterations
    summed over them; ``x_hat``: the state estimate used, ``d_hat`` the disturbance estimate.
    """

    prep_time: float = 0.0
    feedback_time: float = 0.0
    sqp_iterations: int = 0
    d_hat: np.ndarray = field(default_factory=lambda: np.zeros(0))
    converged: bool = False
    step_norm: float = float("nan")


#: QP backends for the RTI/SQP subproblems, fastest first: DAQP through qpsolvers solves each
#: step's new QP in one call (set-up included), where the native ``"daqp"`` backend's set-up
#: alone took 7–9 ms and Hildreth's 24 ms on the Delphin2 problem (N = 100, Nc = N).
NMPC_BACKENDS = ("qpsolvers:daqp", "proxqp")


def default_nmpc_backend() -> str:
    """The first of :data:`NMPC_BACKENDS` installed here."""
    from mpc_casadi.qp.solvers import available_backends

    names = available_backends()
    return next((b for b in NMPC_BACKENDS if b in names), names[0])


def _per_signal(value: Any, name: str, n: int) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.shape[0] == 1:
        return np.full(n, arr[0])
    if arr.shape != (n,):
        raise DimensionError(f"{name} must be a scalar or have {n} entries, got {arr.shape[0]}")
    return arr.copy()


class NMPCController:
    """Offset-free nonlinear MPC on a CasADi model, solved by RTI, SQP or IPOPT.

    Each SQP/RTI subproblem is a :class:`~mpc_casadi.QPProblem` (condensed or sparse) solved by a
    backend from :func:`mpc_casadi.qp.solvers.make_backend`, accepted only when its status and the
    toolkit's residual check pass (:class:`~mpc_casadi.FallbackSettings`); otherwise the
    previous plan shifted by one move is applied, else the input is held. The applied input is
    always clamped to the hard limits with :meth:`InputConstraints.clamp`.

    RTI runs in two phases: :meth:`prepare` (before the measurement: shift the last solution,
    linearise along it, build the QP and its backend) and :meth:`feedback` (estimator update,
    one QP solve). :meth:`make_step` calls both when the controller is not prepared.

    Parameters
    ----------
    model
        A continuous :class:`~mpc_casadi.Model` (integrated by RK4 or a CasADi integrator) or a
        :class:`DiscreteModel`.
    settings
        Horizon, weights, solver and formulation.
    constraints
        Hard input amplitude and rate limits (default: none).
    backend, backend_settings
        QP backend name (:func:`mpc_casadi.qp.solvers.available_backends`; None:
        :func:`default_nmpc_backend`, DAQP through qpsolvers when installed) and its settings.
    x0
        Initial state estimate (and the start of the first trajectory guess).
    u0
        Initial input, inside the amplitude limits (default: the point of [u_min, u_max]
        nearest 0).
    estimator
        None (an output-disturbance EKF, or an input-disturbance one when the output kind is
        not detectable, e.g. an integrating output: always offset-free), ``"output"``,
        ``"input"`` (EKFs with that disturbance model), ``"state"`` (the measurement is the
        full state), or a :class:`DisturbanceEKF` / :class:`StateFeedback` instance.
    state_bounds
        Hard state bounds ``(x_min, x_max)`` on the predicted states (±inf: none).
    output_constraints
        Soft output limits with an exact L1 penalty.
    fallback
        Acceptance rule and fallback ladder (innovation gate and set-point range included).
    record
        Keep a step record per step (True: the last 100 000; an int: that many; False: none);
        with records the solved QPs are kept too (:meth:`solved_problems`).
    p
        Model parameter values (a model with parameters): one vector, or a preview with one row
        per node ``(Np+1, n_p)`` (or per interval, ``(Np, n_p)``); None: the nominal values.
        Changed per step by ``make_step(y, r, p=...)`` or :meth:`set_parameters`.
    cost
        :class:`NonlinearLeastSquares`, :class:`StageCost`, :class:`TerminalCost` or a list
        of them, replacing the settings' output, state and input tracking terms (the settings'
        ``du_weight`` on Δu stays). None: the tracking cost of ``settings``.
    path_constraints, terminal_constraints
        :class:`PathConstraints` / :class:`TerminalConstraints` (or lists), hard or soft.
    scaling
        A :class:`~mpc_casadi.core.scaling.Scaling`, or ``"auto"`` (from ``x0``, the input
        limits and the state bounds), used by every solver.
    scenarios
        A :class:`ScenarioTree`: robust multi-stage NMPC over uncertain parameter values.
    hessian
        :class:`HessianSettings` of the SQP/RTI subproblems (Gauss–Newton by default).

    Any of the last six selects the general OCP (:class:`~mpc_casadi.nmpc.general.GeneralOCP`):
    one NLP in scaled variables, solved by IPOPT or by SQP/RTI on its QP subproblems (its RTI
    linearises in the feedback phase).

    """

    def __init__(
        self,
        model: Model | DiscreteModel,
        settings: NMPCSettings,
        constraints: InputConstraints | None = None,
        *,
        backend: str | None = None,
        backend_settings: Any = None,
        x0: Any,
        u0: Any = None,
        estimator: Any = None,
        state_bounds: Any = None,
        output_constraints: SoftOutputConstraints | None = None,
        fallback: FallbackSettings | None = None,
        record: bool | int = True,
        p: Any = None,
        cost: Any = None,
        path_constraints: Any = None,
        terminal_constraints: Any = None,
        scaling: Any = None,
        scenarios: Any = None,
        hessian: Any = None,
    ) -> None:
        from mpc_casadi.qp.solvers import get_backend

        if not isinstance(model, (Model, DiscreteModel)):
            raise ValidationError(
                f"model must be a mpc_casadi.Model or a DiscreteModel, got {type(model).__name__}"
            )
        if not isinstance(settings, NMPCSettings):
            raise ValidationError(f"settings must be NMPCSettings, got {type(settings).__name__}")
        if output_constraints is not None and not isinstance(
            output_constraints, SoftOutputConstraints
        ):
            raise ValidationError(
                "output_constraints must be SoftOutputConstraints or None, got "
                f"{type(output_constraints).__name__}"
            )
        self.model = model
        self.settings = settings
        nu = model.nu
        self._nx, self._nu, self._ny = model.nx, model.nu, model.ny
        if constraints is not None and not isinstance(constraints, InputConstraints):
            raise ValidationError(
                f"constraints must be InputConstraints, got {type(constraints).__name__}"
            )
        self.constraints = (constraints or InputConstraints.unconstrained(nu)).broadcast(nu)
        self.fallback = fallback or FallbackSettings()
        if not isinstance(self.fallback, FallbackSettings):
            raise ValidationError(
                f"fallback must be FallbackSettings, got {type(self.fallback).__name__}"
            )
        self.backend_name = default_nmpc_backend() if backend is None else backend
        self.backend_settings = backend_settings
        if settings.solver != "ipopt":
            get_backend(self.backend_name)  # unknown names fail here, with install hints
        x0 = as_vector(x0, "x0", model.nx)
        self._x0 = x0
        m = settings.steps_per_interval
        est_sub = max(1, -(-settings.substeps // m))
        c = self.constraints
        self._u0 = np.clip(np.zeros(nu), c.u_min, c.u_max) if u0 is None else c.check_input(u0)
        self.estimator: DisturbanceEKF | StateFeedback = make_estimator(
            estimator, model, settings.dt, x0, est_sub, settings.integrator, self._u0
        )
        sb = StateBounds.of(state_bounds, model.nx)
        self.ocp = MultipleShootingOCP(
            self.estimator.dynamics, settings, self.constraints, sb, output_constraints,
            check_cost=cost is None,
        )
        self._P = self.ocp.P_nominal.copy()
        if p is not None:
            self._P = parameter_preview(p, self.ocp.n_p, self.ocp.N + 1, "p")
        self._p_pending = self._P[0].copy()
        self.general = None
        if any(v is not None for v in (cost, path_constraints, terminal_constraints, scaling,
                                       scenarios, hessian)):
            self.general = _general_ocp(self.ocp, model, x0, self.constraints, sb, self._P,
                                        cost, path_constraints, terminal_constraints, scaling,
                                        scenarios, hessian)
        self.nlp = None
        if settings.solver == "ipopt":
            from mpc_casadi.nmpc.nlp import IpoptOCP

            self.nlp = IpoptOCP(self.ocp)
        fb = self.fallback
        n_meas = self.estimator.measurement_size
        gate = _per_signal(fb.max_innovation, "max_innovation", n_meas)
        self._gate = None if np.all(np.isinf(gate)) else gate
        self._r_min = _per_signal(fb.setpoint_min, "setpoint_min", model.ny)
        self._r_max = _per_signal(fb.setpoint_max, "setpoint_max", model.ny)
        self._clip_setpoint = bool(np.any(np.isfinite(self._r_min) | np.isfinite(self._r_max)))
        if isinstance(record, bool):
            self._log_size = DEFAULT_LOG_SIZE if record else 0
        else:
            self._log_size = positive_int(record, "record")
        self.record = self._log_size > 0
        self.reset()

    # -- properties -----------------------------------------------------------------------------
    @property
    def nu(self) -> int:
        """Number of inputs."""
        return self._nu

    @property
    def ny(self) -> int:
        """Number of outputs (set-point length)."""
        return self._ny

    @property
    def u(self) -> np.ndarray:
        """The input applied at the last step."""
        return self._u.copy()

    @property
    def initial_input(self) -> np.ndarray:
        """The input the controller starts from."""
        return self._u0.copy()

    @property
    def x_hat(self) -> np.ndarray:
        """The state estimate used by the last step (the prediction after :meth:`prepare`)."""
        return self.estimator.x_hat

    @property
    def d_hat(self) -> np.ndarray:
        """Current disturbance estimate."""
        return self.estimator.d_hat

    @property
    def prepared(self) -> bool:
        """True when :meth:`prepare` has run for the coming step."""
        return self._prepared is not None

    @property
    def last_problem(self) -> QPProblem | None:
        """The last QP solved (None before the first, or with ``solver="ipopt"``)."""
        return self._last_problem

    @property
    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """The current trajectory guess: nodes ``(N+1, nz)`` and moves ``(Nc, nu)``."""
        return self._Z.copy(), self._U.copy()

    @property
    def parameters(self) -> np.ndarray:
        """The parameter values at the nodes ``(Np+1, n_p)`` used by the coming step."""
        return self._P.copy()

    def set_parameters(self, p: Any) -> None:
        """Parameter values for the coming steps: one vector or a preview ``(Np+1, n_p)``.

        Raises a :class:`~mpc_casadi.DimensionError` for a wrong shape and a
        :class:`~mpc_casadi.ValidationError` for NaN or infinite values. A prepared RTI step
        is prepared again at the new values (set them before :meth:`prepare` to keep the
        preparation out of the feedback phase).
        """
        P = parameter_preview(p, self.ocp.n_p, self.ocp.N + 1, "p")
        if np.array_equal(P, self._P):
            return
        self._P = P
        if self._prepared is not None:
            self._prepared = None

    def solved_problems(self) -> list[QPProblem]:
        """Every QP solved by the recorded steps (SQP: several per step), in order."""
        return list(self._problems)

    # -- life cycle -----------------------------------------------------------------------------
    def reset(self, u0: Any = None, x0: Any = None) -> None:
        """Restart: input, estimator, trajectory guess, plan, log and counters."""
        self._u = self._u0.copy() if u0 is None else self.constraints.check_input(u0).copy()
        x0 = self._x0 if x0 is None else as_vector(x0, "x0", self.model.nx)
        self.estimator.reset(x0)
        self._U = np.tile(self._u, (self.settings.Nc, 1))
        self._Z = self.ocp.simulate(self.estimator.z_hat, self._U, self._P)
        self._eps = np.zeros(self.ocp.n_slack)
        if self.general is not None:
            self.general.w = None
        self._plan: np.ndarray | None = None
        self._prepared: tuple[SubQP, Any, float] | None = None
        self._last_problem: QPProblem | None = None
        self._problems: list[QPProblem] = []
        self._gated: list[np.ndarray] = []
        self._r_last: np.ndarray | None = None
        self._pending: np.ndarray | None = None
        self.last_error = ""
        self.log: list[NMPCStepRecord] = []
        self.counters = StepCounters()

    def _build(self, Z: np.ndarray, U: np.ndarray) -> tuple[SubQP, Any]:
        from mpc_casadi.qp.solvers import make_backend

        lin = self.ocp.linearize(Z, U, self._P)
        qp = self.ocp.subproblem(lin, self._u)
        backend = make_backend(self.backend_name, qp.template(), self.backend_settings)
        return qp, backend

    def prepare(self) -> None:
        """RTI preparation: linearise along the shifted guess from the predicted state.

        Builds the QP (affine in the coming state correction and set-point) and sets up its
        backend, so that :meth:`feedback` only evaluates vectors and solves.
        """
        t0 = time.perf_counter()
        if self._pending is not None:  # the time update of the last step, then the shift
            if self.ocp.n_p:
                self.estimator.predict(self._pending, self._p_pending)
            else:
                self.estimator.predict(self._pending)
            self._pending = None
            self._shift_guess()
        self._Z[0] = self.estimator.z_hat
        if self._gate is not None:
            self.estimator.predicted_output()  # evaluated here, used by the feedback phase
        built: Any = None
        if self.settings.solver != "ipopt" and self.general is None:
            try:
                built = self._build(self._Z, self._U)
            except Exception as exc:  # the step then falls back; the loop never stops
                self.last_error = f"{type(exc).__name__}: {exc}"
                built = None
        self._prepared = (built, time.perf_counter() - t0)  # type: ignore[assignment]

    def make_step(self, y: Any, r: Any, p: Any = None) -> np.ndarray:
        """One control step: measurement ``y`` and set-point ``r`` in, applied input out.

        ``p``: parameter values from this step on (a vector or a preview, see
        :meth:`set_parameters`; None: keep the current ones).
        """
        t0 = time.perf_counter()
        if p is not None:
            self.set_parameters(p)
        if self._prepared is None:
            self.prepare()
        u = self.feedback(y, r)
        if self.record:
            self.log[-1].step_time = time.perf_counter() - t0
        return u

    # -- feedback -------------------------------------------------------------------------------
    def _check_signal(self, value: Any, name: str, size: int) -> tuple[np.ndarray | None, bool]:
        if isinstance(value, np.ndarray) and value.dtype == np.float64 and value.shape == (size,):
            if np.isfinite(value).all():
                return value, True
        arr = None if value is None else to_float_array(value, name).reshape(-1)
        if arr is None or arr.shape[0] != size:
            got = None if arr is None else arr.shape
            raise DimensionError(f"{name} must be a vector of length {size}, got {got}")
        if np.all(np.isfinite(arr)):
            return arr, True
        if self.fallback.on_invalid_input == "raise":
            raise ValidationError(f"{name} contains NaN or infinite entries: {arr.tolist()}")
        return None, False

    def _plausible(self, y: np.ndarray) -> bool:
        gate = self._gate
        if gate is None:
            return True
        if np.all(np.abs(y - self.estimator.predicted_output()) <= gate):
            self._gated = []
            return True
        if self._gated and not np.all(np.abs(y - self._gated[-1]) <= gate):
            self._gated = []
        self._gated.append(y)
        if len(self._gated) >= self.fallback.reacquire_after:
            self._gated = []
            self.estimator.reinitialize(y)
            self.counters.reacquired += 1
            return False  # already used by the re-initialisation
        return False


    def feedback(self, y: Any, r: Any) -> np.ndarray:
        """RTI feedback phase: correct the estimate with ``y``, solve, return the input.

        Returns
        -------
        ndarray
            The input to apply now, inside the amplitude and rate limits.

        """
        t0 = time.perf_counter()
        if self._prepared is None:
            self.prepare()
        built, prep_time = self._prepared  # type: ignore[misc]
        self._prepared = None
        y_arr, y_ok = self._check_signal(y, "y", self.estimator.measurement_size)
        r_arr, r_ok = self._check_signal(r, "r", self.ny)
        if y_ok and not self._plausible(y_arr):
            y_arr, y_ok = None, False
        if not y_ok:
            self.counters.invalid_measurement += 1
        if not r_ok:
            self.counters.invalid_setpoint += 1
            r_arr = self._r_last
        elif self._clip_setpoint:
            r_arr = np.minimum(np.maximum(r_arr, self._r_min), self._r_max)
        if self.ocp.n_p:
            self.estimator.set_parameters(self._P[0])
            self._p_pending = self._P[0].copy()
        z = self.estimator.correct(y_arr)
        u_prev = self._u
        status = SolverStatus.INVALID_INPUT
        result = None
        info = {"iterations": 0, "qps": 0, "solve_time": 0.0, "residual": float("nan"),
                "converged": False, "step_norm": float("nan")}
        if r_arr is not None:
            self._r_last = r_arr.copy()
            try:
                if self.general is not None:
                    result, status = self._solve_general(z, r_arr, info)
                elif self.settings.solver == "ipopt":
                    result, status = self._solve_ipopt(z, r_arr, info)
                else:
                    result, status = self._solve_sqp(built, z, r_arr, info)
            except Exception as exc:  # a failure is a fallback, never a crash of the loop
                status = SolverStatus.NUMERICAL_ERROR
                self.last_error = f"{type(exc).__name__}: {exc}"
                result = None
        nu = self.nu
        if result is not None:
            Z, U, eps = result
            self._plan = U.copy()
            source = "qp"
            self._Z, self._U, self._eps = Z, U, eps
        elif self._plan is not None and self._plan.shape[0] > 1:
            self._plan = self._plan[1:]
            source = "shifted_plan"
        else:
            self._plan = None
            source = "hold"
        target = self._plan[0] if self._plan is not None else u_prev
        du_plan = target - u_prev
        u = self.constraints.clamp(u_prev, du_plan)
        self._u = u
        self._pending = u  # predict and shift in the next preparation phase
        c = self.counters
        setattr(c, source, getattr(c, source) + 1)
        c.statuses[status.value] = c.statuses.get(status.value, 0) + 1
        fb_time = time.perf_counter() - t0
        if self.record:
            self.log.append(
                NMPCStepRecord(
                    u=u.copy(), du_applied=u - u_prev, du_solver=du_plan[:nu].copy(),
                    x_hat=z[: self._nx].copy(), status=status,
                    iterations=int(info["iterations"]), source=source,
                    solve_time=float(info["solve_time"]), step_time=fb_time,
                    primal_residual=float(info["residual"]), measurement_ok=y_ok,
                    setpoint_ok=r_ok, prep_time=float(prep_time), feedback_time=fb_time,
                    sqp_iterations=int(info["qps"]), d_hat=z[self._nx :].copy(),
                    converged=bool(info["converged"]), step_norm=float(info["step_norm"]),
                )
            )
            if len(self.log) > 2 * self._log_size:
                del self.log[: -self._log_size]
        return u.copy()

    def _shift_guess(self) -> None:
        """Shift the trajectory guess by one control period (kept as is on a coarser grid)."""
        if self.settings.steps_per_interval != 1:
            return
        Z, U = self._Z, self._U
        if self.general is not None:
            self.general.shift(Z[0], self._P)
        last = self.ocp.propagate(Z[-1], U[-1], self._P[-1])
        self._Z = np.vstack([Z[1:], last])
        self._U = np.vstack([U[1:], U[-1:]])

    def _record_problem(self, prob: QPProblem) -> None:
        self._last_problem = prob
        if self.record:
            self._problems.append(prob)
            if len(self._problems) > 2 * self._log_size:
                del self._problems[: -self._log_size]

    def _solve_sqp(
        self, built: tuple[SubQP, Any] | None, z: np.ndarray, r: np.ndarray, info: dict
    ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray] | None, SolverStatus]:
        """RTI (one QP) or SQP (QPs until the step is below ``tol``); the last accepted iterate."""
        s = self.settings
        max_qps = 1 if s.solver == "rti" else s.max_iter
        Z, U = self._Z.copy(), self._U.copy()
        best = None
        eps_prev = self._eps
        status = SolverStatus.NUMERICAL_ERROR
        for it in range(max_qps):
            if it == 0 and built is not None:
                qp, backend = built
                dz0 = z - Z[0]
            else:
                Z[0] = z
                try:
                    qp, backend = self._build(Z, U)
                except Exception as exc:  # keep the last accepted iterate
                    if best is None:
                        raise
                    self.last_error = f"{type(exc).__name__}: {exc}"
                    status = SolverStatus.NUMERICAL_ERROR
                    break
                dz0 = np.zeros_like(z)
            backend.update(**qp.vectors(dz0, r))
            sol = backend.solve()
            self._record_problem(backend.problem)
            info["qps"] += 1
            info["iterations"] += sol.iterations
            info["solve_time"] += sol.solve_time
            info["residual"] = sol.residuals.primal
            status = sol.status
            if not self.fallback.accepts(sol):
                break
            dU, dZ, eps = qp.step(sol.x, dz0)
            U = qp.lin.U + dU
            Z = qp.lin.Z + dZ
            step = max(float(np.max(np.abs(dU), initial=0.0)),
                       float(np.max(np.abs(dZ[1:]), initial=0.0)),
                       float(np.max(np.abs(eps - eps_prev), initial=0.0)))
            eps_prev = eps
            info["step_norm"] = step
            best = (Z.copy(), U.copy(), eps.copy())
            if s.solver == "sqp" and step <= s.tol:
                info["converged"] = True
                break
        if best is not None and s.solver == "sqp" and not info["converged"]:
            status = SolverStatus.MAX_ITER if status.has_iterate else status
        return best, status

    def _solve_ipopt(
        self, z: np.ndarray, r: np.ndarray, info: dict
    ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray] | None, SolverStatus]:
        Z, U = self._Z.copy(), self._U.copy()
        Z[0] = z
        res = self.nlp.solve(z, r, self._u, Z, U, self._eps, self._P)  # type: ignore[union-attr]
        info["qps"] = res.iterations
        info["iterations"] = res.iterations
        info["solve_time"] = res.solve_time
        info["residual"] = res.constraint_violation
        info["converged"] = res.status is SolverStatus.SOLVED
        ok = res.status.value in self.fallback.accept and np.isfinite(res.U).all()
        if not ok:
            return None, res.status
        return (res.Z, res.U, res.eps), res.status

    def _solve_general(
        self, z: np.ndarray, r: np.ndarray, info: dict
    ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray] | None, SolverStatus]:
        """The general OCP (costs, nonlinear constraints, scaling, scenarios) by its solver."""
        g = self.general
        s = self.settings
        if g.w is None:
            g.w = g.initial_guess(z, self._U, self._P)
        if s.solver == "ipopt":
            res = g.solve_ipopt(z, r, self._u, self._P, g.w)
            ok = res.status.value in self.fallback.accept and np.isfinite(res.U).all()
        else:
            max_qps = 1 if s.solver == "rti" else s.max_iter
            res = g.solve_sqp(z, r, self._u, self._P, g.w, self.backend_name,
                              self.backend_settings, self.fallback, max_qps, s.tol,
                              self._record_problem)
            ok = res.U.size > 0
        info["qps"] = res.qps
        info["iterations"] = res.iterations
        info["solve_time"] = res.solve_time
        info["residual"] = res.residual
        info["converged"] = res.converged
        info["step_norm"] = res.step_norm
        if not ok:
            return None, res.status
        return (res.Z, res.U, res.eps), res.status

    def solve_ocp(self, z: Any, r: Any, u_prev: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """Solve the OCP once at the augmented state ``z`` (no estimator, no input applied).

        For tests and studies: returns the nodes ``Z (N+1, nz)`` and moves ``U (Nc, nu)`` of the
        configured solver (RTI: one QP from the current guess). The controller's guess is
        updated, its input and estimator are not.
        """
        z = as_vector(z, "z", self.ocp.nz)
        r = as_vector(r, "r", self.ny)
        saved = self._u
        if u_prev is not None:
            self._u = as_vector(u_prev, "u_prev", self.nu)
        try:
            info = {"iterations": 0, "qps": 0, "solve_time": 0.0, "residual": float("nan"),
                    "converged": False, "step_norm": float("nan")}
            if self.general is not None:
                result, status = self._solve_general(z, r, info)
            elif self.settings.solver == "ipopt":
                result, status = self._solve_ipopt(z, r, info)
            else:
                result, status = self._solve_sqp(None, z, r, info)
        finally:
            self._u = saved
        if result is None:
            raise ValidationError(f"the OCP was not solved: {status.value}")
        self._Z, self._U, self._eps = result
        self.last_info = info
        return result[0].copy(), result[1].copy()


def _general_ocp(
    ocp: MultipleShootingOCP, model: Any, x0: np.ndarray, c: InputConstraints, sb: Any,
    P: np.ndarray, cost: Any, path: Any, terminal: Any, scaling: Any, scenarios: Any,
    hessian: Any,
) -> Any:
    """The :class:`~mpc_casadi.nmpc.general.GeneralOCP` of the new constructor arguments."""
    from mpc_casadi.core.scaling import Scaling
    from mpc_casadi.nmpc.costs import cost_terms
    from mpc_casadi.nmpc.general import GeneralOCP
    from mpc_casadi.nmpc.hessian import HessianSettings
    from mpc_casadi.nmpc.multistage import ScenarioTree
    from mpc_casadi.nmpc.nonlinear_constraints import (
        PathConstraints,
        TerminalConstraints,
        constraint_terms,
    )

    if isinstance(scaling, str):
        if scaling != "auto":
            raise ValidationError(f"scaling must be a Scaling, 'auto' or None, got {scaling!r}")
        xb = None if sb is None else (sb.x_min, sb.x_max)
        scaling = Scaling.auto(x0, (c.u_min, c.u_max), xb)
    if scaling is not None and not isinstance(scaling, Scaling):
        raise ValidationError(f"scaling must be a Scaling, 'auto' or None, got "
                              f"{type(scaling).__name__}")
    if scenarios is not None and not isinstance(scenarios, ScenarioTree):
        raise ValidationError(f"scenarios must be a ScenarioTree, got "
                              f"{type(scenarios).__name__}")
    if hessian is not None and not isinstance(hessian, HessianSettings):
        raise ValidationError(f"hessian must be HessianSettings, got {type(hessian).__name__}")
    del P
    return GeneralOCP(
        ocp, model, cost_terms(cost), constraint_terms(path, PathConstraints),
        constraint_terms(terminal, TerminalConstraints), scaling, scenarios, hessian,
    )
