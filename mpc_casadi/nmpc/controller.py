"""The nonlinear MPC controller: RTI, SQP or IPOPT on a multiple-shooting OCP, with fallbacks."""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp

from mpc_casadi.core.constraints import InputConstraints, SoftOutputConstraints
from mpc_casadi.core.dynamics import DiscreteModel
from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.model import Model
from mpc_casadi.core.parameters import parameter_preview
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.core.validation import all_finite, as_vector
from mpc_casadi.estimation.ekf import DisturbanceEKF, StateFeedback, make_estimator
from mpc_casadi.estimation.mhe import MovingHorizonEstimator
from mpc_casadi.nmpc.settings import NMPCSettings
from mpc_casadi.nmpc.transcription import MultipleShootingOCP, StateBounds, SubQP, unchecked_qp
from mpc_casadi.qp.problem import QPProblem
from mpc_casadi.shell.controller import ControllerShell, resolve_screening
from mpc_casadi.shell.defaults import ScreeningLimits, output_reach
from mpc_casadi.shell.fallback import FallbackSettings
from mpc_casadi.shell.records import StepRecord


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


#: A linearisation whose QP data (Hessian, gradient, constraint matrices) have an entry beyond
#: this magnitude is treated like a non-finite one: the trajectory guess sits at a singularity of
#: the model's domain (e.g. the infinite slope of ``√x`` at 0), where no QP solver in double
#: precision gives a usable answer (measured: Hessian entries of 8e41 on ``ẋ = −√x + u`` near
#: x = 4e-5 ended in ``numerical_error``); the next guess candidate is tried instead.
QP_DATA_LIMIT = 1e20

#: Memory kept by ``record`` for the solved QPs (:meth:`NMPCController.solved_problems`): the
#: newest problems whose data fit in this many bytes (at least the last one). The step records
#: themselves follow ``record``'s count; a QP at N = Nc = 50 holds about 0.4 MB, so a count of
#: QPs would reach tens of GB within ``record``'s default of 100 000 steps.
QP_LOG_BYTES = 256 * 2**20


def _problem_bytes(prob: QPProblem) -> int:
    """Bytes held by a QP's data arrays (a sparse matrix: its three arrays)."""
    total = 0
    for v in (prob.P, prob.q, prob.G, prob.h, prob.A, prob.b, prob.lb, prob.ub):
        if v is None:
            continue
        if sp.issparse(v):
            total += v.data.nbytes + v.indices.nbytes + v.indptr.nbytes
        else:
            total += getattr(v, "nbytes", 0)
    return total


def _bounded_qp_data(prob: Any) -> bool:
    """True when every entry of ``P``, ``q``, ``G`` and ``A`` of ``prob`` is ≤ QP_DATA_LIMIT."""
    for name in ("P", "q", "G", "A"):
        m = getattr(prob, name, None)
        if m is None:
            continue
        v = m.data if sp.issparse(m) else np.asarray(m)
        if v.size and not float(np.abs(v).max()) <= QP_DATA_LIMIT:
            return False
    return True


_abs = np.abs
_amax = np.maximum.reduce  # ‖·‖∞ (NaN propagates), without np.max's wrappers
def _checked_template(qp: Any) -> QPProblem:
    """``qp.template()``, refused (ValidationError) when its data are beyond QP_DATA_LIMIT.

    A condensed or sparse step QP of dense arrays whose entries are all within the limit is
    finite too: one ``max |·|`` per array decides both checks (the template's finiteness test
    and :func:`_bounded_qp_data`); anything else takes those two checks as they are.
    """
    if type(qp) is SubQP:
        arrays = {"P": qp.P, "q": qp.q0, "G": qp.G, "h": qp.h0, "A": qp.A, "b": qp.b0}
        for a in arrays.values():
            if a is not None and (type(a) is not np.ndarray or (
                    a.size and not float(_amax(_abs(a), axis=None)) <= QP_DATA_LIMIT)):
                break
        else:
            return unchecked_qp(qp.convex, arrays)
    template = qp.template()
    if not _bounded_qp_data(template):
        raise ValidationError(
            f"QP data beyond {QP_DATA_LIMIT:g} along the trajectory guess (a singularity "
            "of the model's domain)")
    return template


def _ipopt_wall_time(budget: float, own: dict[str, Any] | None) -> dict[str, Any] | None:
    """IPOPT's ``max_wall_time`` option for the step ``budget`` (None: no budget or user-set)."""
    own = own or {}
    if not budget or "ipopt.max_wall_time" in own or "max_wall_time" in own:
        return None
    return {"ipopt.max_wall_time": budget}


def default_nmpc_backend() -> str:
    """The first of :data:`NMPC_BACKENDS` installed here."""
    from mpc_casadi.qp.solvers import available_backends

    names = available_backends()
    return next((b for b in NMPC_BACKENDS if b in names), names[0])


class NMPCController(ControllerShell):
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
        full state), or a :class:`DisturbanceEKF` / :class:`StateFeedback` /
        :class:`~mpc_casadi.estimation.mhe.MovingHorizonEstimator` instance (built for the
        controller's ``dt``; its disturbance kind sets the offset-free model).
    state_bounds
        Hard state bounds ``(x_min, x_max)`` on the predicted states (±inf: none).
    output_constraints
        Soft output limits with an exact L1 penalty.
    fallback
        Acceptance rule and fallback ladder (innovation gate and set-point range included).
    record
        Keep a step record per step (True: the last 100 000; an int: that many; False: none);
        with records the newest solved QPs are kept too, up to :data:`QP_LOG_BYTES` of data
        (:meth:`solved_problems`).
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

    Notes
    -----
    Any of ``cost``, ``path_constraints``, ``terminal_constraints``, ``scaling``, ``scenarios``
    and ``hessian`` selects the general OCP (:class:`~mpc_casadi.nmpc.general.GeneralOCP`): one
    NLP in scaled variables, solved by IPOPT or by SQP/RTI on its QP subproblems (its RTI
    linearises in the feedback phase).

    """

    _absolute_plan = True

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
        self.estimator: DisturbanceEKF | StateFeedback | MovingHorizonEstimator = make_estimator(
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
            wall = _ipopt_wall_time(self.fallback.solve_time_periods * settings.dt,
                                    settings.ipopt_options)
            self.general = _general_ocp(self.ocp, model, x0, self.constraints, sb, self._P,
                                        cost, path_constraints, terminal_constraints, scaling,
                                        scenarios, hessian, wall)  # the step budget bounds it
        from mpc_casadi.nmpc.structured import (
            FormulationNotSupportedError,
            QPForm,
            choose_qp_form,
        )

        if self.general is None:
            form = choose_qp_form(self.ocp, backend, self.estimator.z_hat, self._u0)
        elif settings.formulation == "structured":
            raise FormulationNotSupportedError(
                "general costs, nonlinear constraints, scaling and scenario trees are not "
                "supported by formulation 'structured' yet; use 'condensed' or 'sparse'"
            )
        else:  # the general OCP builds its own QPs: sparse when asked for, else condensed
            form = QPForm("sparse" if settings.formulation == "sparse" else "condensed")
        #: The QP form used (``settings.formulation`` with "auto" decided).
        self.formulation = form.formulation
        self.structured, self.condensing = form.structured, form.condensing
        self.backend_name = form.backend or self.backend_name
        self._bounded: Any = None  # the last time-bounded QP backend (its guard is reused)
        if self.fallback.solve_time_periods > 0 and settings.solver != "ipopt":
            from mpc_casadi.qp.guard import prestart
            from mpc_casadi.qp.solvers import get_backend

            if get_backend(self.backend_name).bound_kind == "process":
                prestart()  # the guard's zygote now, so that no control step waits for it
        self.nlp = None
        if settings.solver == "ipopt":
            from mpc_casadi.nmpc.nlp import IpoptOCP

            wall = _ipopt_wall_time(self.fallback.solve_time_periods * settings.dt,
                                    settings.ipopt_options)
            self.nlp = IpoptOCP(self.ocp, wall)  # the step budget bounds IPOPT too
        if self.fallback.partial_measurements:
            raise ValidationError(
                "partial_measurements is not supported by the NMPC yet (its EKF corrects with "
                "complete measurements only)"
            )
        self._init_shell(
            self.fallback, self._screening_limits(est_sub), self.estimator.measurement_size,
            model.ny, record,
        )
        guard = getattr(self.estimator, "set_plausible_output", None)
        if guard is not None:
            guard(self.screening.output_min, self.screening.output_max)
        self.reset()

    def _screening_limits(self, est_sub: int) -> ScreeningLimits:
        """Gate and plausibility ranges: the fallback settings, derived where None.

        The model is linearised at ``(x0, u0)`` over one control period (the estimator's
        integrator) for the rule of :mod:`mpc_casadi.shell.defaults`.
        """
        from mpc_casadi.core.dynamics import AugmentedDynamics, with_jacobians

        s, c, nx = self.settings, self.constraints, self._nx
        dyn = AugmentedDynamics(self.model, "none")
        with np.errstate(all="ignore"):
            try:
                jac = with_jacobians(dyn.step_function(s.dt, est_sub, s.integrator))
                _, A, B = (np.asarray(v, dtype=float) for v in jac(self._x0, self._u0))
                A, B = A[:nx, :nx], B[:nx, : self._nu]
                y_op, C = (np.asarray(v, dtype=float) for v in dyn.output_jac(self._x0))
                y_op, C = y_op.reshape(-1)[: self._ny], C[: self._ny, :nx]
            except Exception:  # e.g. outside the model's domain: no derived values
                A = np.full((nx, nx), np.nan)
                B = np.full((nx, self._nu), np.nan)
                C = np.full((self._ny, nx), np.nan)
                y_op = np.full(self._ny, np.nan)
        ref_scale = output_reach(A, B, C, c.u_min, c.u_max)
        if self.estimator.kind == "none" and isinstance(self.estimator, StateFeedback):
            meas_scale = output_reach(A, B, np.eye(nx), c.u_min, c.u_max)
            meas_op = self._x0
        else:
            meas_scale, meas_op = ref_scale, y_op
        return resolve_screening(
            self.fallback, self.estimator.measurement_size, self._ny, meas_scale, ref_scale,
            meas_op, y_op,
        )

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
        """The QPs solved by the recorded steps (SQP: several per step), oldest first.

        The newest ones whose data fit in :data:`QP_LOG_BYTES` (at least the last), and no more
        than twice ``record``'s count.
        """
        return [prob for prob, _ in self._problems]

    # -- life cycle -----------------------------------------------------------------------------
    def reset(self, u0: Any = None, x0: Any = None) -> None:
        """Restart: input, estimator, trajectory guess, plan, log and counters."""
        self._enter()
        try:
            self._u = self._u0.copy() if u0 is None else self.constraints.check_input(u0).copy()
            x0 = self._x0 if x0 is None else as_vector(x0, "x0", self.model.nx)
            self.estimator.reset(x0)
            self._U = np.tile(self._u, (self.settings.Nc, 1))
            self._Z = self.ocp.simulate(self.estimator.z_hat, self._U, self._P)
            self._eps = np.zeros(self.ocp.n_slack)
            if self.general is not None:
                self.general.w = None
            self._prepared: tuple[SubQP, Any, float] | None = None
            self._last_problem: QPProblem | None = None
            self._problems: deque[tuple[QPProblem, int]] = deque()
            self._problem_bytes = 0
            self._pending: np.ndarray | None = None
            self._reseed = False
            self._anchor: tuple[np.ndarray, np.ndarray] | None = None
            self.reseeds = 0
            # started from x0; with init_samples > 1 (and a gate) it waits for agreeing samples
            self._initialized = self.fallback.init_samples == 1 or self._gate.limit is None
            self._t_feedback = 0.0
            self._built: Any = None
            self._prep_time = 0.0
            self._reset_shell()
        finally:
            self._exit()

    def _new_backend(self, problem: QPProblem) -> Any:
        """``make_backend(self.backend_name, problem, self.backend_settings)``, set up faster.

        The backend class, its default settings and the default verification settings are
        looked up and built once per backend name and settings, not per step.
        """
        kit = self.__dict__.get("_backend_kit")
        if kit is None or kit[0] != self.backend_name or kit[1] is not self.backend_settings:
            from mpc_casadi.qp.backend import VerifySettings
            from mpc_casadi.qp.solvers import get_backend

            cls = get_backend(self.backend_name)
            given = self.backend_settings
            settings = cls.settings_type() if given is None else given
            kit = (self.backend_name, given, cls, settings, VerifySettings())
            self._backend_kit = kit
        return kit[2](problem, kit[3], kit[4])

    def _build(
        self, Z: np.ndarray, U: np.ndarray, seconds: float | None = None
    ) -> tuple[SubQP, Any]:
        if self.structured is not None:
            qp = self.structured.subproblem(Z, U, self._u)
        elif self.condensing is not None:
            qp = self.condensing.subproblem(Z, U, self._u)
        else:
            lin = self.ocp.linearize(Z, U, self._P)
            if not all_finite(lin.A, lin.B, lin.defects, lin.y, lin.C):
                raise ValidationError("non-finite linearisation along the trajectory guess")
            qp = self.ocp.subproblem(lin, self._u)
        template = _checked_template(qp)
        self.ocp.share_residual_kernel(template)
        backend = self._new_backend(template)
        budget = self.fallback.solve_time_periods * self.settings.dt if seconds is None else seconds
        if budget > 0:  # every backend; a guarded one takes over the last QP's worker
            backend.set_time_limit(budget, reuse=self._bounded)
            self._bounded = backend
        return qp, backend

    def _reseed_guess(self, z: np.ndarray) -> None:
        """A new trajectory guess: the estimate under a held input (constant if that fails)."""
        self.reseeds += 1
        self._Z, self._U = next(self._seed_candidates(z))
        self._eps = np.zeros(self.ocp.n_slack)
        self._reseed = False
        if self.general is not None:  # its warm start too (rebuilt from the new guess)
            self.general.w = None

    def _seed_candidates(self, z: np.ndarray):  # type: ignore[no-untyped-def]
        """Re-seeded guesses from the estimate ``z``, in order: a simulated hold, a constant one.

        The simulated hold is skipped when it is not finite (it left the model's domain).
        """
        U = np.tile(self._u, (self.settings.Nc, 1))
        with np.errstate(all="ignore"):
            try:
                Z = self.ocp.simulate(z, U, self._P)
            except Exception:  # a model evaluation error: the constant guess below
                Z = None
        if Z is not None and np.isfinite(Z).all():
            yield Z, U
        yield np.tile(z, (self.ocp.N + 1, 1)), U.copy()

    def _guess_candidates(self, z: np.ndarray):  # type: ignore[no-untyped-def]
        """Trajectory guesses for the coming linearisation, best first, as ``(Z, U, reseed)``.

        1. the shifted guess from ``z`` (unless a re-seed is due or it is not finite);
        2. the shifted guess shortened towards the last point whose linearisation was finite
           (half and a quarter of the way from that point), from ``z``: a QP step that
           left the model's domain is cut back;
        3. the estimate under a held input, simulated (when finite), then held constant;
        4. the last point whose linearisation was finite, unchanged: its own first node, so
           that the estimate enters the QP as the initial-state step ``δz_0 = z − z_0`` (an
           estimate at which the model itself cannot be evaluated, e.g. on the boundary of
           its domain).
        """
        Z, U = self._Z, self._U
        shifted_ok = not self._reseed and all_finite(Z, U)
        if shifted_ok:
            Zc = Z.copy()
            Zc[0] = z
            yield Zc, U, False
        anchor = self._anchor
        if shifted_ok and anchor is not None and anchor[0].shape == Z.shape:
            Za, Ua = anchor
            for frac in (0.5, 0.25):
                Zc = Za + frac * (Z - Za)
                Zc[0] = z
                yield Zc, Ua + frac * (U - Ua), False
        for Zc, Uc in self._seed_candidates(z):
            yield Zc, Uc, True
        if anchor is not None:
            yield anchor[0].copy(), anchor[1].copy(), True

    def _build_from_candidates(self, z: np.ndarray) -> Any:
        """Build the QP on the first guess whose linearisation is finite (None: none is).

        Sets the guess to the candidate used; :attr:`reseeds` counts the re-seeded ones.
        """
        built: Any = None
        for Zc, Uc, reseed in self._guess_candidates(z):
            try:
                built = self._build(Zc, Uc)
            except Exception as exc:  # this guess has no finite linearisation: the next one
                self.last_error = f"{type(exc).__name__}: {exc}"
                continue
            self._Z, self._U = Zc, Uc
            self._anchor = (built[0].lin.Z, built[0].lin.U)
            if reseed:
                self.reseeds += 1
                self._eps = np.zeros(self.ocp.n_slack)
            break
        else:  # none: a re-seeded guess, and the step falls back
            self.reseeds += 1
            self._Z, self._U = next(self._seed_candidates(z))
            self._eps = np.zeros(self.ocp.n_slack)
        self._reseed = False
        return built

    def prepare(self) -> None:
        """RTI preparation: linearise along the shifted guess from the predicted state.

        Builds the QP (affine in the coming state correction and set-point) and sets up its
        backend, so that :meth:`feedback` only evaluates vectors and solves. A guess that is
        not finite or whose linearisation is not finite (e.g. outside the model's domain) is
        replaced by the first of the candidates of :meth:`_guess_candidates` whose
        linearisation is finite: the guess shortened towards the last finite linearisation
        point, the estimate under a held input (simulated, then constant), and last that point
        itself with the estimate as its initial-state step (:attr:`reseeds` counts the
        re-seeded ones).
        """
        self._enter()
        try:
            self._prepare()
        finally:
            self._exit()

    def _prepare(self) -> None:
        t0 = time.perf_counter()
        if self._pending is not None:  # the time update of the last step, then the shift
            if self.ocp.n_p:
                self.estimator.predict(self._pending, self._p_pending)
            else:
                self.estimator.predict(self._pending)
            self._pending = None
            self._shift_guess()
        z = self.estimator.z_hat
        built: Any = None
        if self.settings.solver != "ipopt" and self.general is None:
            built = self._build_from_candidates(z)
        else:
            if self._reseed or not all_finite(self._Z, self._U):
                self._reseed_guess(z)
            self._Z[0] = z
        if self._gate.limit is not None:
            self.estimator.predicted_output()  # evaluated here, used by the feedback phase
        self._prepared = (built, time.perf_counter() - t0)  # type: ignore[assignment]

    def make_step(self, y: Any, r: Any, p: Any = None, d: Any = None) -> np.ndarray:
        """One control step: measurement ``y`` and set-point ``r`` in, applied input out.

        ``p``: parameter values from this step on (a vector or a preview, see
        :meth:`set_parameters`; None: keep the current ones). The screening, gate, fallback
        ladder and records are the shell's (:class:`~mpc_casadi.shell.controller.ControllerShell`);
        ``d`` must be None (no measured disturbance).
        """
        if p is not None:
            self.set_parameters(p)
        return ControllerShell.make_step(self, y, r, d)

    def _before_step(self) -> None:
        self._take_prepared()
        self._t_feedback = time.perf_counter()

    def _take_prepared(self) -> None:
        """Use the prepared QP for this step (preparing now if :meth:`prepare` did not run)."""
        if self._prepared is None:
            self._prepare()
        self._built, self._prep_time = self._prepared  # type: ignore[misc]
        self._prepared = None

    def feedback(self, y: Any, r: Any) -> np.ndarray:
        """RTI feedback phase: correct the estimate with ``y``, solve, return the input.

        Returns
        -------
        ndarray
            The input to apply now, inside the amplitude and rate limits.

        """
        self._enter()
        try:
            t0 = time.perf_counter()
            self._take_prepared()
            self._t_feedback = t0
            return self._run_step(y, r, None, t0)
        finally:
            self._exit()

    # -- the shell's hooks ----------------------------------------------------------------------
    @property
    def _plan(self) -> np.ndarray | None:
        return self._ladder.plan

    def _estimator_initialized(self) -> bool:
        return self._initialized

    def _predicted_output(self) -> np.ndarray:
        return self.estimator.predicted_output()

    def _reacquire(self, y: np.ndarray) -> None:
        self.estimator.reinitialize(y)
        self._reseed = True

    def _estimate(self, y: np.ndarray | None, mask: Any, reacquired: bool) -> np.ndarray:
        del mask
        est = self.estimator
        if self.ocp.n_p:  # the parameters of this period, for the update and the next prediction
            est.set_parameters(self._P[0])
            self._p_pending = self._P[0].copy()
        if reacquired:  # reinitialize has used y already
            return est.z_hat
        if not self._initialized:
            if y is None:
                return est.z_hat
            est.reinitialize(y)
            self._initialized = True
            self._reseed = True
            return est.z_hat
        return est.correct(y)

    def _solve(
        self, z: np.ndarray, r: np.ndarray, u_prev: np.ndarray, dd: Any
    ) -> tuple[np.ndarray | None, SolverStatus, dict[str, Any]]:
        del u_prev, dd
        built = self._built
        info = {"iterations": 0, "qps": 0, "solve_time": 0.0, "residual": float("nan"),
                "converged": False, "step_norm": float("nan")}
        if self.general is not None:
            result, status = self._solve_general(z, r, info)
        elif self.settings.solver == "ipopt":
            result, status = self._solve_ipopt(z, r, info)
        else:
            result, status = self._solve_sqp(built, z, r, info)
        if result is None:
            return None, status, info
        Z, U, eps = result
        self._Z, self._U, self._eps = Z, U, eps
        return U.copy(), status, info

    def _on_fallback(self) -> None:
        self._reseed = True  # the next preparation starts from the estimate under a hold

    def _advance(self, u: np.ndarray, du_applied: np.ndarray, dd: Any) -> None:
        del du_applied, dd
        self._pending = u  # predict and shift in the next preparation phase

    def _make_record(
        self, u: np.ndarray, du_applied: np.ndarray, du_plan: np.ndarray, x_hat: np.ndarray,
        status: SolverStatus, source: str, info: dict[str, Any], y_ok: bool, r_ok: bool,
        stuck: bool, t0: float,
    ) -> StepRecord:
        now = time.perf_counter()
        prep_time = self._prep_time
        nx = self._nx
        return NMPCStepRecord(
            u=u.copy(), du_applied=du_applied, du_solver=du_plan, x_hat=x_hat[:nx].copy(),
            status=status, iterations=int(info.get("iterations", 0)), source=source,
            solve_time=float(info.get("solve_time", 0.0)), step_time=now - t0,
            primal_residual=float(info.get("residual", float("nan"))), measurement_ok=y_ok,
            setpoint_ok=r_ok, stuck_sensor=stuck, prep_time=float(prep_time),
            feedback_time=now - self._t_feedback, sqp_iterations=int(info.get("qps", 0)),
            d_hat=x_hat[nx:].copy(), converged=bool(info.get("converged", False)),
            step_norm=float(info.get("step_norm", float("nan"))),
        )

    def _shift_guess(self) -> None:
        """Shift the trajectory guess by one control period (kept as is on a coarser grid)."""
        if self.settings.steps_per_interval != 1:
            return
        Z, U = self._Z, self._U
        if self.general is not None:
            self.general.shift(Z[0], self._P)
        last = self.ocp.propagate(Z[-1], U[-1], self._P[-1])
        Zs, Us = np.empty_like(Z), np.empty_like(U)  # [Z[1:]; last] and [U[1:]; U[-1]]
        Zs[:-1], Zs[-1] = Z[1:], last
        Us[:-1], Us[-1] = U[1:], U[-1]
        self._Z, self._U = Zs, Us

    def _record_problem(self, prob: QPProblem) -> None:
        self._last_problem = prob
        if self.record:
            size = _problem_bytes(prob)
            self._problems.append((prob, size))
            self._problem_bytes += size
            kept = self._problems
            while len(kept) > 1 and (self._problem_bytes > QP_LOG_BYTES
                                     or len(kept) > 2 * self._log_size):
                self._problem_bytes -= kept.popleft()[1]

    def _solve_sqp(
        self, built: tuple[SubQP, Any] | None, z: np.ndarray, r: np.ndarray, info: dict
    ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray] | None, SolverStatus]:
        """RTI (one QP) or SQP (QPs until the step is below ``tol``); the last accepted iterate."""
        s = self.settings
        max_qps = 1 if s.solver == "rti" else s.max_iter
        # with a prepared QP the first iteration only reads Z[0]; later ones write new arrays
        Z, U = (self._Z, self._U) if built is not None else (self._Z.copy(), self._U.copy())
        best = None
        eps_prev = self._eps
        status = SolverStatus.NUMERICAL_ERROR
        budget = self.fallback.solve_time_periods * s.dt  # shared by the step's QPs
        t_start = time.perf_counter()
        for it in range(max_qps):
            left = budget - (time.perf_counter() - t_start)
            if budget > 0 and it > 0 and left <= 1e-3:
                status = SolverStatus.TIME_LIMIT  # the step budget is used up
                break
            if it == 0 and built is not None:
                qp, backend = built
                dz0 = z - Z[0]
            else:
                Z[0] = z
                try:
                    qp, backend, Z, U = self._build_damped(
                        Z, U, None if it == 0 else qp.lin, left if budget > 0 else None)
                except Exception as exc:  # stop at the last accepted iterate (unconverged)
                    if best is None:
                        raise
                    self.last_error = f"{type(exc).__name__}: {exc}"
                    break
                dz0 = z - Z[0]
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
            amax = np.maximum.reduce  # ‖·‖∞ (NaN propagates), without np.max's wrappers
            step = max(float(amax(np.abs(dU), axis=None, initial=0.0)),
                       float(amax(np.abs(dZ[1:]), axis=None, initial=0.0)),
                       float(amax(np.abs(eps - eps_prev), axis=None, initial=0.0)))
            eps_prev = eps
            info["step_norm"] = step
            # new arrays; an SQP's next iteration writes Z[0] of its own iterate
            best = (Z, U, eps.copy()) if max_qps == 1 else (Z.copy(), U.copy(), eps.copy())
            if s.solver == "sqp" and step <= s.tol:
                info["converged"] = True
                break
        if best is not None and s.solver == "sqp" and not info["converged"]:
            status = SolverStatus.MAX_ITER if status.has_iterate else status
            # an unconverged SQP iterate is applied only when it satisfies the dynamics
            defect = self._defect(best[0], best[1])
            info["residual"] = defect
            if not defect <= float(self.fallback.max_primal_residual):
                return None, status
        return best, status

    def _build_damped(
        self, Z: np.ndarray, U: np.ndarray, lin: Any, seconds: float | None = None
    ) -> tuple[SubQP, Any, np.ndarray, np.ndarray]:
        """The QP at the SQP iterate ``(Z, U)``, else at a point shortened towards ``lin``.

        A full step whose linearisation is not finite (it left the model's domain) is cut to
        a half, a quarter, an eighth of the way from the last linearisation point ``lin``
        (None: no shortening). ``seconds``: the solve's time limit (None: the step budget).
        Returns the QP, its backend and the point used; raises the error of the shortest step
        when none has a finite linearisation.
        """
        try:
            qp, backend = self._build(Z, U, seconds)
            return qp, backend, Z, U
        except Exception:
            if lin is None:
                raise
        err: Exception | None = None
        for frac in (0.5, 0.25, 0.125):
            Zc = lin.Z + frac * (Z - lin.Z)
            Uc = lin.U + frac * (U - lin.U)
            try:
                qp, backend = self._build(Zc, Uc, seconds)
                return qp, backend, Zc, Uc
            except Exception as exc:  # a shorter step
                err = exc
        raise err  # type: ignore[misc]

    def _defect(self, Z: np.ndarray, U: np.ndarray) -> float:
        """Largest shooting defect ‖F(z_i, u_i) − z_{i+1}‖∞ over ``1 + ‖Z‖∞`` (NaN → inf)."""
        ocp = self.ocp
        with np.errstate(all="ignore"):
            worst = 0.0
            for i in range(ocp.N):
                zn = ocp.propagate(Z[i], U[int(ocp.cidx[i])], self._P[i])
                worst = max(worst, float(np.max(np.abs(zn - Z[i + 1]))))
            value = worst / (1.0 + float(np.max(np.abs(Z))))
        return value if np.isfinite(value) else float("inf")

    def _solve_ipopt(
        self, z: np.ndarray, r: np.ndarray, info: dict
    ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray] | None, SolverStatus]:
        Z, U = self._Z.copy(), self._U.copy()
        Z[0] = z
        res = self.nlp.solve(z, r, self._u, Z, U, self._eps, self._P)  # type: ignore[union-attr]
        info["qps"] = res.iterations
        info["iterations"] = res.iterations
        info["solve_time"] = res.solve_time
        info["residual"] = res.primal_residual
        info["converged"] = res.status is SolverStatus.SOLVED
        ok = (
            res.status.value in self.fallback.accept
            and np.isfinite(res.U).all()
            and res.residuals_ok(float(self.fallback.max_primal_residual))
        )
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
            with np.errstate(all="ignore"):
                g.w = g.initial_guess(z, self._U, self._P)
            if not np.isfinite(g.w).all():  # the simulation left the domain: constant nodes
                Zc = np.tile(z, (self.ocp.N + 1, 1))
                g.w = g.encode([Zc] * g.S, [self._U] * g.S, [self._eps] * g.S)
        if s.solver == "ipopt":
            res = g.solve_ipopt(z, r, self._u, self._P, g.w)
            ok = res.status.value in self.fallback.accept and np.isfinite(res.U).all()
        else:
            max_qps = 1 if s.solver == "rti" else s.max_iter
            res = g.solve_sqp(z, r, self._u, self._P, g.w, self.backend_name,
                              self.backend_settings, self.fallback, max_qps, s.tol,
                              self._record_problem,
                              self.fallback.solve_time_periods * s.dt)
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
    hessian: Any, ipopt_options: dict[str, Any] | None = None,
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
        ipopt_options,
    )
