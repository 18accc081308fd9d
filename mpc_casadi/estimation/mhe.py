"""Moving horizon estimation of states, disturbances and constant parameters, with bounds."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any

import casadi as ca
import numpy as np

from mpc_casadi.core.buffers import BufferedCall
from mpc_casadi.core.dynamics import AugmentedDynamics, DiscreteModel
from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.model import Model
from mpc_casadi.core.parameters import parameter_vector
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.core.validation import (
    as_matrix,
    as_vector,
    check_psd,
    positive_float,
    positive_int,
    to_float_array,
)
from mpc_casadi.estimation.mhe_settings import MHESettings
from mpc_casadi.qp.problem import QPProblem

#: QP backends tried for the Gauss–Newton subproblems, in this order (the first installed).
MHE_BACKENDS = ("qpsolvers:daqp", "proxqp", "daqp", "osqp", "hildreth")

_IPOPT_OK = ("Solve_Succeeded", "Solved_To_Acceptable_Level")

#: Updates kept in :attr:`MovingHorizonEstimator.log` (the last ones).
LOG_SIZE = 100_000

#: Weight μ of the bound violation in the SQP line search's merit ½‖r‖² + μ·violation.
MERIT_PENALTY = 1e6


def _covariance(value: Any, n: int, name: str, default: np.ndarray) -> np.ndarray:
    if value is None:
        return np.diag(default)
    arr = to_float_array(value, name)
    if arr.ndim <= 1:
        arr = np.diag(as_vector(arr, name, n))
    arr = as_matrix(arr, name, (n, n))
    check_psd(arr, name)
    return 0.5 * (arr + arr.T)


def _inverse_sqrt(cov: np.ndarray, floor: float = 1e-12) -> np.ndarray:
    """L with LᵀL = cov⁻¹ (eigenvalues floored at ``floor``·max so that L stays finite)."""
    lam, V = np.linalg.eigh(0.5 * (cov + cov.T))
    lam = np.maximum(lam, floor * max(float(lam.max(initial=0.0)), 1e-300))
    return (V / np.sqrt(lam)).T


def _noise_map(Q: np.ndarray, floor: float = 1e-14) -> tuple[np.ndarray, np.ndarray]:
    """Factor the PSD process-noise covariance Q = G Q_w Gᵀ with Q_w diagonal positive."""
    lam, V = np.linalg.eigh(Q)
    keep = lam > floor * max(float(lam.max(initial=0.0)), 1e-300)
    return V[:, keep], lam[keep]


@dataclass
class MHEStepRecord:
    """What one estimator update did.

    ``source``: ``"solution"`` (the solver's answer was accepted) or ``"prediction"`` (not
    accepted: the estimate is the model's prediction from the last estimate);
    ``measurement_ok``: False when the measurement was missing or not finite (skipped);
    ``window``: transitions in the window; ``iterations``: QPs (SQP/RTI) or IPOPT iterations;
    ``solve_time``: CPU seconds of the solve; ``cost``: the window's objective at the estimate.
    """

    status: SolverStatus
    source: str
    measurement_ok: bool
    window: int
    iterations: int
    solve_time: float
    cost: float
    step_norm: float = float("nan")


class MovingHorizonEstimator:
    r"""Moving horizon estimator of ``z = [x; d]`` on a window of past measurements and inputs.

    At time k with the window of the last L + 1 measurements (L ≤ ``settings.window``; a growing
    window at the start) it solves

    .. math::
        \min_{z_{k-L..k},\, w_{k-L..k-1}}\;
        \|z_{k-L} - \bar z\|^2_{P^{-1}} + \sum_i \|w_i\|^2_{Q_w^{-1}}
        + \sum_i m_i \|y_i - h(z_i)\|^2_{R^{-1}}
        \quad\text{s.t.}\quad z_{i+1} = F(z_i, u_i) + G w_i,\; z_{\min} \le z_i \le z_{\max}

    with F the one-period step of the same integrators as the NMPC (RK4 substeps or a CasADi
    integrator plugin; a :class:`DiscreteModel`'s own map), h the output, Q = G Q_w Gᵀ the
    process-noise covariance (its zero directions are noise-free: a constant parameter
    appended as a state with ``ẋ = 0`` and zero noise is estimated as a constant), R the
    measurement-noise covariance and ``m_i`` 0 for a skipped (missing or non-finite)
    measurement. The estimate is the last node z_k. (z̄, P) is the arrival cost, the prior of
    the first node, moved by ``settings.arrival_update`` each time the window slides (the
    "ekf" rule makes the MHE on a linear model exactly the Kalman filter).

    Solved by IPOPT (CasADi ``nlpsol`` on the multiple-shooting form above) or by Gauss–Newton
    SQP/RTI: the window's nodes are rolled out from ξ = (z_{k-L}, w) (so every iterate satisfies
    the model), each QP in δξ (Hessian JᵀJ of the weighted residuals, the node bounds
    linearised) is built as a :class:`~mpc_casadi.QPProblem`, solved by a backend of
    :func:`mpc_casadi.qp.solvers.make_backend` and used only when its status is accepted and the
    toolkit's primal residual passes; a backtracking line search on ½‖r‖² + μ·(bound violation)
    takes the step. When no answer is accepted the estimate is the prediction F(ẑ, u) of the
    last estimate. Warm start: the last solution shifted by one sample, the new node predicted.

    It has the interface of :class:`~mpc_casadi.estimation.ekf.DisturbanceEKF` (``correct``,
    ``predict``, ``z_hat``, ``dynamics``, …), so ``NMPCController(..., estimator=mhe)`` uses it,
    and :meth:`make_step` for stand-alone use.

    Parameters
    ----------
    model
        Continuous :class:`Model` or :class:`DiscreteModel`.
    dt
        Sample period [s].
    kind
        Disturbance model for offset-free control: ``"output"``, ``"input"`` or ``"none"``
        (see :class:`~mpc_casadi.core.dynamics.AugmentedDynamics`).
    Q, R, P0
        Process-noise (nz×nz, PSD), measurement-noise (ny×ny, PD) and initial covariances
        (nz×nz, PD), matrices or diagonals; defaults as the EKF's.
    x0, d0
        Prior mean of the first node (default 0).
    settings
        :class:`MHESettings`.
    state_bounds, disturbance_bounds
        ``(lower, upper)`` on every node's x and d (±inf: none).
    substeps, integrator
        Integration of a continuous model, as in the NMPC.
    estimate_parameters
        Estimate the model's parameters p (a :class:`Model` with ``p``) as constants of the
        window (p⁺ = p + noise): ``p0`` their prior (default: the nominal values),
        ``parameter_covariance`` its covariance (default I), ``parameter_noise`` their
        random-walk covariance per sample (default 0: constant), ``parameter_bounds``
        ``(lower, upper)``. Otherwise the parameters are given: :meth:`set_parameters` or
        ``predict(u, p)``, as for the EKF.

    """

    initialized = True  # the prior x0 serves until the first measurement

    def __init__(
        self,
        model: Model | DiscreteModel,
        dt: float,
        kind: str = "output",
        Q: Any = None,
        R: Any = None,
        P0: Any = None,
        x0: Any = None,
        d0: Any = None,
        *,
        settings: MHESettings | None = None,
        state_bounds: Any = None,
        disturbance_bounds: Any = None,
        substeps: int = 1,
        integrator: str = "rk4",
        estimate_parameters: bool = False,
        p0: Any = None,
        parameter_covariance: Any = None,
        parameter_noise: Any = None,
        parameter_bounds: Any = None,
    ) -> None:
        self.dynamics = AugmentedDynamics(model, kind)
        self.settings = MHESettings() if settings is None else settings
        if not isinstance(self.settings, MHESettings):
            raise ValidationError(
                f"settings must be MHESettings, got {type(self.settings).__name__}"
            )
        self.dt = positive_float(dt, "dt")
        positive_int(substeps, "substeps")
        dyn = self.dynamics
        nx, nd, nz, ny = dyn.nx, dyn.nd, dyn.nz, dyn.ny
        if not isinstance(estimate_parameters, bool):
            raise ValidationError(
                f"estimate_parameters must be a bool, got {estimate_parameters!r}"
            )
        if estimate_parameters and dyn.n_p == 0:
            raise ValidationError("estimate_parameters=True needs a model with parameters p")
        #: estimated model parameters (appended to z inside the window: ζ = [z; p])
        self.n_p = dyn.n_p if estimate_parameters else 0
        self._nq = dyn.n_p - self.n_p  # parameters given per step (set_parameters / predict)
        npe = self.n_p
        self._p = dyn.p_nominal.copy()
        Qz = _covariance(Q, nz, "Q", np.r_[np.full(nx, 1e-6), np.full(nd, 1e-4)])
        P0z = _covariance(P0, nz, "P0", np.r_[np.full(nx, 1e-2), np.full(nd, 1.0)])
        Qp = _covariance(parameter_noise, npe, "parameter_noise", np.zeros(npe))
        P0p = _covariance(parameter_covariance, npe, "parameter_covariance", np.ones(npe))
        self.Q = np.block([[Qz, np.zeros((nz, npe))], [np.zeros((npe, nz)), Qp]])
        self.P0 = np.block([[P0z, np.zeros((nz, npe))], [np.zeros((npe, nz)), P0p]])
        self.R = _covariance(R, ny, "R", np.full(ny, 1e-4))
        check_psd(self.R, "R", strict=True)
        check_psd(self.P0, "P0", strict=True)
        if npe:
            self._p0 = self._p.copy() if p0 is None else as_vector(p0, "p0", npe)
        else:
            if p0 is not None or parameter_bounds is not None:
                raise ValidationError("p0 and parameter_bounds need estimate_parameters=True")
            self._p0 = np.zeros(0)
        self._G, qw = _noise_map(self.Q)
        self.nw = self._G.shape[1]
        self._Lw = np.diag(1.0 / np.sqrt(qw))
        self._Lr = _inverse_sqrt(self.R)
        self._x0 = np.zeros(nx) if x0 is None else as_vector(x0, "x0", nx)
        self._d0 = np.zeros(nd) if d0 is None else as_vector(d0, "d0", nd)
        self.z_min, self.z_max = self._bounds(state_bounds, disturbance_bounds, parameter_bounds)
        self._n = nz + npe
        self._F, self._h = self._window_functions(substeps, integrator)
        sym = ca.SX if self._F.is_a("SXFunction") else ca.MX
        zs, us, qs = sym.sym("z", self._n), sym.sym("u", dyn.nu), sym.sym("q", self._nq)
        zf = self._F(zs, us, qs)
        self._Fjac = ca.Function("F_jac", [zs, us, qs], [zf, ca.jacobian(zf, zs)],
                                 ["z", "u", "q"], ["zf", "A"])
        zs, qs = ca.SX.sym("z", self._n), ca.SX.sym("q", self._nq)
        yz = self._h(zs, qs)
        self._hjac = ca.Function("h_jac", [zs, qs], [yz, ca.jacobian(yz, zs)], ["z", "q"],
                                 ["y", "C"])
        self._mapped: dict[tuple[str, int], ca.Function] = {}
        self._nlps: dict[int, Any] = {}
        self._backend_name = self.settings.backend
        if self.settings.solver != "ipopt":
            from mpc_casadi.qp.solvers import available_backends, get_backend

            if self._backend_name is None:
                names = available_backends()
                self._backend_name = next((b for b in MHE_BACKENDS if b in names), names[0])
            get_backend(self._backend_name)  # unknown names fail here, with install hints
        self._eye = np.eye(self._n)
        self.reset()

    # -- set-up helpers ---------------------------------------------------------------------
    def _bounds(
        self, state_bounds: Any, disturbance_bounds: Any, parameter_bounds: Any
    ) -> tuple[np.ndarray, np.ndarray]:
        dyn = self.dynamics
        lo, hi = [], []
        for bounds, n, name in ((state_bounds, dyn.nx, "state_bounds"),
                                (disturbance_bounds, dyn.nd, "disturbance_bounds"),
                                (parameter_bounds, self.n_p, "parameter_bounds")):
            if bounds is None:
                lo.append(np.full(n, -np.inf))
                hi.append(np.full(n, np.inf))
                continue
            if not isinstance(bounds, (tuple, list)) or len(bounds) != 2:
                raise ValidationError(f"{name} must be a pair (lower, upper), got {bounds!r}")
            b_lo = as_vector(np.broadcast_to(np.asarray(bounds[0], float), (n,)), name, n,
                             allow_inf=True)
            b_hi = as_vector(np.broadcast_to(np.asarray(bounds[1], float), (n,)), name, n,
                             allow_inf=True)
            if np.any(b_lo > b_hi):
                raise ValidationError(f"{name}: lower must be ≤ upper, got {b_lo} and {b_hi}")
            lo.append(b_lo)
            hi.append(b_hi)
        return np.concatenate(lo), np.concatenate(hi)

    def _window_functions(self, substeps: int, integrator: str) -> tuple[ca.Function, ca.Function]:
        """Step ``(ζ, u, q) -> ζ⁺`` and output ``(ζ, q) -> y`` of the window variable ζ.

        ζ = [z; p] with the estimated parameters p constant in the model (p⁺ = p, plus the
        parameter noise of Q); q: the parameters given per step (all of them when none is
        estimated).
        """
        dyn = self.dynamics
        nz, n, nq = dyn.nz, dyn.nz + self.n_p, self._nq
        step = dyn.step_function(self.dt, substeps, integrator, parametric=True)
        sym = ca.SX if step.is_a("SXFunction") else ca.MX
        zeta, u, q = sym.sym("zeta", n), sym.sym("u", dyn.nu), sym.sym("q", nq)
        p = zeta[nz:] if self.n_p else q
        F = ca.Function("F_window", [zeta, u, q], [ca.vertcat(step(zeta[:nz], u, p), zeta[nz:])],
                        ["z", "u", "q"], ["zf"])
        zeta, q = ca.SX.sym("zeta", n), ca.SX.sym("q", nq)
        p = zeta[nz:] if self.n_p else q
        h = ca.Function("h_window", [zeta, q], [dyn.output_p(zeta[:nz], p)], ["z", "q"], ["y"])
        return F, h

    def _map(self, which: str, n: int) -> ca.Function:
        key = (which, n)
        if key not in self._mapped:
            fun = self._Fjac if which == "F" else self._hjac
            self._mapped[key] = fun.map(n)
        return self._mapped[key]

    # -- the estimator interface ------------------------------------------------------------
    @property
    def kind(self) -> str:
        """Disturbance model: ``"output"``, ``"input"`` or ``"none"``."""
        return self.dynamics.kind

    @property
    def measurement_size(self) -> int:
        """Length of the measurement vector (the model's outputs)."""
        return self.dynamics.ny

    @property
    def z_hat(self) -> np.ndarray:
        """Current estimate of the augmented state [x; d]."""
        return self._z[: self.dynamics.nz].copy()

    @property
    def p_hat(self) -> np.ndarray:
        """Current estimate of the model parameters (``estimate_parameters``; else empty)."""
        return self._z[self.dynamics.nz :].copy()

    @property
    def p(self) -> np.ndarray:
        """The model parameters the estimator uses now (estimated or given)."""
        return self.p_hat if self.n_p else self._p.copy()

    def set_parameters(self, p: Any) -> None:
        """Parameter values for the coming samples (typed errors for bad shapes or NaN).

        With ``estimate_parameters`` the parameters are estimated and ``p`` is only validated
        (the NMPC passes its values every step; the estimate is :attr:`p_hat`).
        """
        value = parameter_vector(p, self.dynamics.n_p, "p")
        if not self.n_p:
            self._p = value

    @property
    def x_hat(self) -> np.ndarray:
        """Current state estimate."""
        return self._z[: self.dynamics.nx].copy()

    @property
    def d_hat(self) -> np.ndarray:
        """Current disturbance estimate."""
        return self._z[self.dynamics.nx : self.dynamics.nz].copy()

    @property
    def P(self) -> np.ndarray:
        """Arrival-cost covariance of the window's first node."""
        return self._P.copy()

    @property
    def prior(self) -> np.ndarray:
        """Arrival-cost mean z̄ of the window's first node."""
        return self._zbar.copy()

    @property
    def window_estimates(self) -> np.ndarray:
        """The last solution over the window, nodes ``(L+1, nz + n_p)`` (oldest first)."""
        return self._Zg.copy()

    @property
    def noise_estimates(self) -> np.ndarray:
        """The last solution's process noise ``G w_i`` per transition, ``(L, nz + n_p)``."""
        return self._Wg @ self._G.T

    @property
    def window_length(self) -> int:
        """Transitions currently in the window."""
        return len(self._U)

    def reset(self, x0: Any = None, d0: Any = None) -> None:
        """Back to the prior (x0, d0), P0, an empty window and an empty log."""
        dyn = self.dynamics
        x = self._x0 if x0 is None else as_vector(x0, "x0", dyn.nx)
        d = self._d0 if d0 is None else as_vector(d0, "d0", dyn.nd)
        self._restart(np.concatenate([x, d, self._p0]), self.P0.copy())
        self.log: list[MHEStepRecord] = []
        self.counters = {"solution": 0, "prediction": 0, "invalid_measurement": 0}

    def _restart(self, zbar: np.ndarray, P: np.ndarray) -> None:
        self._zbar = zbar.copy()
        self._P = P
        self._z = zbar.copy()
        self._Y: list[np.ndarray | None] = [None]  # one measurement slot per node
        self._Qv: list[np.ndarray] = [self._q()]  # given parameters per node
        self._U: list[np.ndarray] = []
        self._Zg = zbar[None, :].copy()
        self._Wg = np.zeros((0, self.nw))

    def reinitialize(self, y: np.ndarray) -> None:
        """Restart the window at the current estimate with P0 and take ``y`` (a real jump)."""
        self._restart(self._z, self.P0.copy())
        self.correct(y)

    def _q(self) -> np.ndarray:
        return np.zeros(0) if self.n_p else self._p.copy()

    def predicted_output(self) -> np.ndarray:
        """The output expected now, h(ẑ)."""
        return np.asarray(self._h(self._z, self._Qv[-1])).reshape(-1)

    def predict(self, u: Any, p: Any = None) -> np.ndarray:
        """Add the input applied over the coming period; the estimate becomes the prediction.

        The window gains a node (F(ẑ, u), its measurement to come); when it then holds more
        than ``settings.window`` transitions the oldest node leaves and the arrival cost moves.
        ``p``: the given parameters over the period (None: those of :meth:`set_parameters`).
        Returns the predicted [x; d].
        """
        u = as_vector(u, "u", self.dynamics.nu)
        if p is not None:
            value = parameter_vector(p, self.dynamics.n_p, "p")
            if not self.n_p:
                self._Qv[-1] = value
        q = self._Qv[-1]
        z_next = np.asarray(self._F(self._z, u, q)).reshape(-1)
        self._U.append(u.copy())
        self._Y.append(None)
        self._Qv.append(self._q())
        last = np.asarray(self._F(self._Zg[-1], u, q)).reshape(-1)
        self._Zg = np.vstack([self._Zg, last])
        self._Wg = np.vstack([self._Wg, np.zeros((1, self.nw))])
        if len(self._U) > self.settings.window:
            self._slide()
        self._z = z_next
        return self.z_hat

    def _slide(self) -> None:
        """Drop the oldest node; move the arrival cost (z̄, P) to the next node."""
        y_old, u_old, q_old = self._Y[0], self._U[0], self._Qv[0]
        rule = self.settings.arrival_update
        lin = self._zbar if rule == "ekf" else self._Zg[0]
        P = self._P
        if rule != "fixed":
            zc = lin.copy()
            if y_old is not None:
                yh, C = (np.asarray(a) for a in self._hjac(lin, q_old))
                yh = yh.reshape(-1)
                PCt = P @ C.T
                K = np.linalg.solve(C @ PCt + self.R, PCt.T).T
                if rule == "ekf":
                    zc = lin + K @ (y_old - yh)
                IKC = self._eye - K @ C
                P = IKC @ P @ IKC.T + K @ self.R @ K.T
            zf, A = (np.asarray(a) for a in self._Fjac(zc, u_old, q_old))
            P = A @ P @ A.T + self.Q
            self._P = 0.5 * (P + P.T)
            zbar = zf.reshape(-1) if rule == "ekf" else self._Zg[1].copy()
        else:
            zbar = self._Zg[1].copy()
        self._zbar = zbar
        self._Y.pop(0)
        self._U.pop(0)
        self._Qv.pop(0)
        self._Zg = self._Zg[1:].copy()
        self._Wg = self._Wg[1:].copy()

    def correct(self, y: Any) -> np.ndarray:
        """Measurement update: solve the window with ``y`` as the newest measurement.

        ``y`` of the wrong length raises :class:`DimensionError`; None or a non-finite ``y`` is
        skipped (weight 0, flagged in the log). Returns the estimate ẑ(k|k) = [x̂; d̂]
        (the parameter estimate is :attr:`p_hat`).
        """
        ok = y is not None
        if ok:
            arr = to_float_array(y, "y").reshape(-1)
            if arr.shape[0] != self.dynamics.ny:
                raise DimensionError(
                    f"y must be a vector of length {self.dynamics.ny}, got {arr.shape[0]}"
                )
            ok = bool(np.isfinite(arr).all())
        if ok:
            self._Y[-1] = arr.copy()
        else:
            self._Y[-1] = None
            self.counters["invalid_measurement"] += 1
        t0 = time.process_time()
        if self.settings.solver == "ipopt":
            result, status, iters, norm = self._solve_ipopt()
        else:
            result, status, iters, norm = self._solve_sqp()
        solve_time = time.process_time() - t0
        if result is not None:
            Z, W = result
            self._Zg, self._Wg = Z, W
            self._z = Z[-1].copy()
            source = "solution"
        else:
            source = "prediction"  # self._z already holds F(ẑ, u)
        self.counters[source] += 1
        self.log.append(
            MHEStepRecord(status, source, ok, len(self._U), iters, solve_time,
                          self._last_cost if result is not None else float("nan"), norm)
        )
        if len(self.log) > 2 * LOG_SIZE:
            del self.log[:-LOG_SIZE]
        return self.z_hat

    def make_step(self, y: Any, u: Any = None) -> np.ndarray:
        """One estimator step: ``u`` the input applied since the last call, ``y`` the new sample.

        The first call (or ``u=None``) adds no transition. Returns ẑ(k|k) = [x̂; d̂].
        """
        if u is not None and self.log:
            self.predict(u)
        return self.correct(y)

    # -- the window problem -----------------------------------------------------------------
    def _data(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        ny = self.dynamics.ny
        Y = np.array([np.zeros(ny) if y is None else y for y in self._Y]).reshape(-1, ny)
        mask = np.array([0.0 if y is None else 1.0 for y in self._Y])
        U = np.array(self._U).reshape(-1, self.dynamics.nu)
        Qv = np.array(self._Qv).reshape(len(self._Qv), self._nq)
        return Y, mask, U, Qv

    def cost(self, Z: np.ndarray, W: np.ndarray) -> float:
        """The window objective (½ of the weighted squares) at nodes ``Z`` and noises ``W``."""
        Y, mask, _, Qv = self._data()
        La = _inverse_sqrt(self._P)
        total = float(np.sum((La @ (Z[0] - self._zbar)) ** 2)) + float(
            np.sum((W @ self._Lw.T) ** 2)
        )
        Yh = np.asarray(self._map("h", Z.shape[0])(Z.T, Qv.T)[0]).T.reshape(Z.shape[0], -1)
        total += float(np.sum(mask[:, None] * ((Y - Yh) @ self._Lr.T) ** 2))
        return 0.5 * total

    def _gauss_newton(self, L: int) -> BufferedCall:
        """Residuals and Jacobians of the window with L transitions (built once per length).

        The nodes are rolled out from ξ = (z_first, w_0, …, w_{L−1}): z_{i+1} = F(z_i, u_i) +
        G w_i (single shooting inside the window, so every iterate satisfies the model), and
        ``(ξ, U, Qv, Y, M, z̄, La) -> (r, ∂r/∂ξ, Z, ∂Z/∂ξ)`` with the weighted residuals
        r = [La (z_first − z̄); Lw w_i; M_i Lr (y_i − h(z_i))] (cost ½‖r‖²).
        """
        key = ("gn", L)
        if key in self._mapped:
            return self._mapped[key]
        dyn = self.dynamics
        n, nw, ny, nu, nq = self._n, self.nw, dyn.ny, dyn.nu, self._nq
        sym = ca.SX if self._F.is_a("SXFunction") else ca.MX
        xi = sym.sym("xi", n + L * nw)
        U = sym.sym("U", nu, L)
        Qv = sym.sym("Qv", nq, L + 1)
        Y = sym.sym("Y", ny, L + 1)
        M = sym.sym("M", L + 1)
        zbar = sym.sym("zbar", n)
        La = sym.sym("La", n, n)
        G, Lw, Lr = ca.DM(self._G), ca.DM(self._Lw), ca.DM(self._Lr)
        z = xi[:n]
        nodes = [z]
        res = [La @ (z - zbar)]
        for i in range(L):
            w = xi[n + i * nw : n + (i + 1) * nw]
            res.append(Lw @ w)
            z = self._F(z, U[:, i], Qv[:, i]) + G @ w
            nodes.append(z)
        for i in range(L + 1):
            res.append(M[i] * (Lr @ (Y[:, i] - self._h(nodes[i], Qv[:, i]))))
        r = ca.vertcat(*res)
        Z = ca.vertcat(*nodes)
        fun = ca.Function(
            f"mhe_gn_{L}", [xi, U, Qv, Y, M, zbar, La],
            [r, ca.densify(ca.jacobian(r, xi)), Z, ca.densify(ca.jacobian(Z, xi))],
            ["xi", "U", "Qv", "Y", "M", "zbar", "La"], ["r", "J", "Z", "S"],
        )
        self._mapped[key] = BufferedCall(fun)
        return self._mapped[key]

    def _violation(self, Z: np.ndarray) -> float:
        """Sum of the bound violations of the stacked nodes ``Z`` ((L+1)·n)."""
        n_nodes = Z.shape[0] // self._n
        lo, hi = np.tile(self.z_min, n_nodes), np.tile(self.z_max, n_nodes)
        return float(np.sum(np.maximum(lo - Z, 0.0)) + np.sum(np.maximum(Z - hi, 0.0)))

    def _solve_sqp(self) -> tuple[Any, SolverStatus, int, float]:
        """Gauss–Newton SQP (RTI: one QP) with a backtracking line search.

        The merit is ½‖r‖² + μ·(bound violation), μ = :data:`MERIT_PENALTY`.
        """
        from mpc_casadi.qp.solvers import make_backend

        s = self.settings
        Y, mask, U, Qv = self._data()
        L = U.shape[0]
        n, nw = self._n, self.nw
        fun = self._gauss_newton(L)
        La = _inverse_sqrt(self._P)
        args = [U.reshape(-1), Qv.reshape(-1), Y.reshape(-1), mask, self._zbar, La.T.reshape(-1)]
        xi = np.concatenate([self._Zg[0], self._Wg.reshape(-1)])
        lo_n, hi_n = np.tile(self.z_min, L + 1), np.tile(self.z_max, L + 1)
        fin_hi, fin_lo = np.isfinite(hi_n), np.isfinite(lo_n)
        max_qps = 1 if s.solver == "rti" else s.max_iter
        best = None
        status = SolverStatus.NUMERICAL_ERROR
        norm = float("nan")
        qps = 0
        r, J, Z, S = (a.copy() for a in fun(xi, *args))
        merit = 0.5 * float(r @ r) + MERIT_PENALTY * self._violation(Z)
        for _ in range(max_qps):
            Gi = np.vstack([S[fin_hi], -S[fin_lo]])
            hi = np.concatenate([(hi_n - Z)[fin_hi], (Z - lo_n)[fin_lo]])
            qp = QPProblem(J.T @ J, J.T @ r, Gi, hi) if hi.size else QPProblem(J.T @ J, J.T @ r)
            sol = make_backend(self._backend_name, qp, s.backend_settings).solve()
            qps += 1
            status = sol.status
            h_scale = 1.0 + float(np.max(np.abs(hi), initial=0.0))
            if not (sol.status.value in s.accept and np.isfinite(sol.x).all()
                    and sol.residuals.primal <= s.max_primal_residual * h_scale):
                break
            step = sol.x
            predicted = float(qp.q @ step + 0.5 * step @ qp.P @ step)  # ≤ 0
            alpha = 1.0
            while True:  # backtracking: sufficient decrease of the merit
                xi_t = xi + alpha * step
                r_t, J_t, Z_t, S_t = (a.copy() for a in fun(xi_t, *args))
                merit_t = 0.5 * float(r_t @ r_t) + MERIT_PENALTY * self._violation(Z_t)
                if merit_t <= merit + 1e-4 * alpha * min(predicted, 0.0) or alpha < 1e-3:
                    break
                alpha *= 0.5
            norm = alpha * max(float(np.max(np.abs(step), initial=0.0)),
                               float(np.max(np.abs(Z_t - Z), initial=0.0)))
            if merit_t > merit and alpha < 1e-3:  # no descent left: keep the last iterate
                if best is None:
                    best = (Z.reshape(L + 1, n).copy(), xi[n:].reshape(L, nw).copy())
                    self._last_cost = 0.5 * float(r @ r)
                norm = 0.0
                break
            xi, r, J, Z, S, merit = xi_t, r_t, J_t, Z_t, S_t, merit_t
            best = (Z.reshape(L + 1, n).copy(), xi[n:].reshape(L, nw).copy())
            self._last_cost = 0.5 * float(r @ r)
            if norm <= s.tol:
                break
        if best is not None and s.solver == "sqp" and not norm <= s.tol:
            status = SolverStatus.MAX_ITER
        if best is not None:
            Zb = best[0]
            Zb[-1] = np.clip(Zb[-1], self.z_min, self.z_max)  # a rollout's residual violation
        return best, status, qps, norm

    def _nlp(self, L: int) -> Any:
        """IPOPT solver of the window with L transitions (built once per length)."""
        if L in self._nlps:
            return self._nlps[L]
        dyn = self.dynamics
        nz, nw, ny, nu, nq = self._n, self.nw, dyn.ny, dyn.nu, self._nq
        sym = ca.SX if self._F.is_a("SXFunction") else ca.MX
        Z = sym.sym("Z", nz, L + 1)
        W = sym.sym("W", nw, L)
        zbar = sym.sym("zbar", nz)
        La = sym.sym("La", nz, nz)
        Y = sym.sym("Y", ny, L + 1)
        M = sym.sym("M", L + 1)
        U = sym.sym("U", nu, L)
        Qv = sym.sym("Qv", nq, L + 1)
        G = ca.DM(self._G)
        Lw, Lr = ca.DM(self._Lw), ca.DM(self._Lr)
        J = ca.sumsqr(La @ (Z[:, 0] - zbar))
        g = []
        for i in range(L):
            J += ca.sumsqr(Lw @ W[:, i])
            g.append(Z[:, i + 1] - self._F(Z[:, i], U[:, i], Qv[:, i]) - G @ W[:, i])
        for i in range(L + 1):
            J += M[i] * ca.sumsqr(Lr @ (Y[:, i] - self._h(Z[:, i], Qv[:, i])))
        nlp = {
            "x": ca.vertcat(ca.vec(Z), ca.vec(W)),
            "p": ca.vertcat(zbar, ca.vec(La), ca.vec(Y), M, ca.vec(U), ca.vec(Qv)),
            "f": 0.5 * J,
            "g": ca.vertcat(*g) if g else sym(0, 1),
        }
        opts = {
            "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
            "ipopt.tol": self.settings.tol, "ipopt.max_iter": self.settings.max_iter,
            **self.settings.ipopt_options,
        }
        self._nlps[L] = ca.nlpsol(f"mhe_{L}", "ipopt", nlp, opts)
        return self._nlps[L]

    def _solve_ipopt(self) -> tuple[Any, SolverStatus, int, float]:
        Y, mask, U, Qv = self._data()
        L = U.shape[0]
        nz, nw = self._n, self.nw
        solver = self._nlp(L)
        La = _inverse_sqrt(self._P)
        p = np.concatenate([self._zbar, La.T.reshape(-1), Y.reshape(-1), mask, U.reshape(-1),
                            Qv.reshape(-1)])
        x0 = np.concatenate([self._Zg.reshape(-1), self._Wg.reshape(-1)])
        lbx = np.concatenate([np.tile(self.z_min, L + 1), np.full(L * nw, -np.inf)])
        ubx = np.concatenate([np.tile(self.z_max, L + 1), np.full(L * nw, np.inf)])
        x0 = np.clip(x0, lbx, ubx)
        args = {"x0": x0, "p": p, "lbx": lbx, "ubx": ubx, "lbg": 0.0, "ubg": 0.0}
        res = solver(**args)
        stats = solver.stats()
        iters = int(stats.get("iter_count", 0))
        ret = stats.get("return_status", "")
        x = np.asarray(res["x"]).reshape(-1)
        if ret not in _IPOPT_OK or not np.isfinite(x).all():
            status = SolverStatus.MAX_ITER if "Maximum" in ret else SolverStatus.NUMERICAL_ERROR
            return None, status, iters, float("nan")
        self._last_cost = float(res["f"])
        Z = x[: (L + 1) * nz].reshape(L + 1, nz)
        W = x[(L + 1) * nz :].reshape(L, nw)
        status = SolverStatus.SOLVED if ret == _IPOPT_OK[0] else SolverStatus.SOLVED_INACCURATE
        return (Z, W), status, iters, float("nan")

    # -- results ----------------------------------------------------------------------------
    def to_frame(self) -> Any:
        """The log as a pandas DataFrame, one row per update."""
        import pandas as pd

        rows = []
        for rec in self.log:
            row = asdict(rec)
            row["status"] = rec.status.value
            rows.append(row)
        return pd.DataFrame(rows)

    def __repr__(self) -> str:
        s = self.settings
        return (
            f"MovingHorizonEstimator(nz={self.dynamics.nz}, n_p={self.n_p}, kind={self.kind!r}, "
            f"window={s.window}, solver={s.solver!r}, arrival_update={s.arrival_update!r}, "
            f"updates={len(self.log)})"
        )


__all__ = ["MHEStepRecord", "MovingHorizonEstimator"]
