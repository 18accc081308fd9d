"""State estimators of the NMPC: an extended Kalman filter on the disturbance-augmented model."""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from mpc_casadi.core.buffers import BufferedCall
from mpc_casadi.core.dynamics import AugmentedDynamics, DiscreteModel, with_jacobians
from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.model import Model
from mpc_casadi.core.parameters import parameter_vector
from mpc_casadi.core.validation import (
    all_finite,
    as_matrix,
    as_vector,
    check_psd,
    positive_float,
    positive_int,
)
from mpc_casadi.estimation.mhe import MovingHorizonEstimator


def _cov(value: Any, n: int, name: str, default: np.ndarray) -> np.ndarray:
    if value is None:
        return np.diag(default)
    arr = np.asarray(value, dtype=float)
    if arr.ndim <= 1:
        arr = np.diag(as_vector(arr, name, n))
    arr = as_matrix(arr, name, (n, n))
    check_psd(arr, name)
    return 0.5 * (arr + arr.T)


def _covariance_step(step: ca.Function, nz: int) -> ca.Function:
    """``(z, u[, p], P, Q) -> (z⁺, A P Aᵀ + Q)`` from ``step = (z, u[, p]) -> (z⁺, A, B)``.

    The EKF time update as one call (``A = ∂z⁺/∂z`` never leaves CasADi); the matrix inputs are
    read transposed, as in :func:`_joseph_update`.
    """
    sym = ca.SX if step.is_a("SXFunction") else ca.MX
    ins = [sym.sym(step.name_in(i), step.sparsity_in(i)) for i in range(step.n_in())]
    zf, A, _ = step.call(ins)
    Pt, Qt = sym.sym("Pt", nz, nz), sym.sym("Qt", nz, nz)
    Pn = ca.mtimes([A, Pt.T, A.T]) + Qt.T
    opts = {"cse": True} if sym is ca.SX else {}
    return ca.Function("ekf_predict", [*ins, Pt, Qt], [zf, Pn], [*step.name_in(), "Pt", "Qt"],
                       ["zf", "P"], opts)


def _with_output(fun: ca.Function, out: ca.Function, parametric: bool) -> ca.Function:
    """``fun`` (``-> (z⁺, P⁺)``) with what :meth:`DisturbanceEKF._adopt` checks, in one call.

    Outputs ``(z⁺, ½(P⁺ + P⁺ᵀ), h(z⁺), ∂h/∂z(z⁺), in_range)``; two more inputs ``lo``, ``hi``
    (the plausible output range; ``in_range`` is 1 when ``lo ≤ h(z⁺) ≤ hi`` entry by entry, 0
    otherwise and for NaN). The EKF adopts an estimate only after checking its output (and
    keeps ``h`` and ``∂h/∂z`` for the next update): evaluating them, the symmetrised
    covariance and the range test in the update's own call saves one CasADi call and five
    NumPy operations per update (the same operations on the same values: equal results).
    ``parametric``: ``out``'s ``p`` is one more input, before ``lo``.
    """
    sym = ca.SX if fun.is_a("SXFunction") else ca.MX
    ins = [sym.sym(fun.name_in(i), fun.sparsity_in(i)) for i in range(fun.n_in())]
    zn, Pn = fun.call(ins)
    extra = [sym.sym("p_out", out.sparsity_in(1))] if parametric else []
    yh, C = out.call([zn, *extra])
    ny = yh.shape[0]
    lo, hi = sym.sym("lo", ny), sym.sym("hi", ny)
    flag = ca.mmin(ca.logic_and(yh >= lo, yh <= hi)) if ny else sym(1.0)
    opts = {"cse": True} if sym is ca.SX else {}
    return ca.Function(
        f"{fun.name()}_checked", [*ins, *extra, lo, hi], [zn, 0.5 * (Pn + Pn.T), yh, C, flag],
        [*fun.name_in(), *(["p_out"] if parametric else []), "lo", "hi"],
        ["zn", "P_sym", "yh", "C", "in_range"], opts)


def _joseph_update(nz: int, ny: int) -> ca.Function:
    """``(z, P, y, ŷ, C, R) -> (z⁺, P⁺)``: the EKF measurement update as one SX function.

    ``K = P Cᵀ (C P Cᵀ + R)⁻¹``, ``z⁺ = z + K (y − ŷ)``, ``P⁺ = (I − K C) P (I − K C)ᵀ + K R Kᵀ``
    (Joseph form). The matrix inputs are read as the transposes of numpy's C-ordered arrays
    (:class:`~mpc_casadi.core.buffers.BufferedCall`) and transposed back here. One call replaces
    about ten numpy products and a LAPACK solve per step (the same formulas; the
    ``ny × ny`` solve by CasADi's QR instead of LU: equal to rounding). A singular ``C P Cᵀ + R``
    gives non-finite values, which :meth:`DisturbanceEKF._adopt` does not adopt.
    """
    z, y, yh = ca.SX.sym("z", nz), ca.SX.sym("y", ny), ca.SX.sym("yh", ny)
    Pt, Ct, Rt = ca.SX.sym("Pt", nz, nz), ca.SX.sym("Ct", nz, ny), ca.SX.sym("Rt", ny, ny)
    P, C, R = Pt.T, Ct.T, Rt.T
    PCt = ca.mtimes(P, C.T)
    S = ca.mtimes(C, PCt) + R
    K = ca.solve(S, PCt.T).T
    IKC = ca.SX.eye(nz) - ca.mtimes(K, C)
    Pn = ca.mtimes([IKC, P, IKC.T]) + ca.mtimes([K, R, K.T])
    return ca.Function("ekf_joseph", [z, Pt, y, yh, Ct, Rt],
                       [z + ca.mtimes(K, y - yh), Pn], {"cse": True})


class DisturbanceEKF:
    """Extended Kalman filter of ``z = [x; d]`` from the measured outputs only.

    The disturbance ``d`` is constant in the model (``d⁺ = d``) and enters as an output offset
    (``kind="output"``: ``y = g(x) + d``) or an input offset (``kind="input"``: the plant is
    driven by ``u + d``); it absorbs a constant model error, which makes the controller
    offset-free. The Jacobians of the one-period step and of the output come from CasADi AD and
    are built once here.

    Use: :meth:`correct` with the measurement of step k (returns ẑ(k|k)), then :meth:`predict`
    with the input applied over the next period (ẑ(k+1|k)).

    A model with parameters is filtered at the values of :meth:`set_parameters` (default: the
    nominal ones): ``f(x, u, p)`` and ``g(x, p)`` with ``p`` given per step (``predict(u, p)``).

    Parameters
    ----------
    model
        Continuous :class:`Model` or :class:`DiscreteModel` of the plant.
    dt
        Sample period [s] (a discrete model's own ``dt`` must divide it).
    kind
        ``"output"`` or ``"input"`` disturbance (``"none"``: a plain EKF of x).
    Q
        Process noise covariance of z (nz×nz, or a vector = its diagonal). Default: 1e-6 on the
        states, 1e-4 on the disturbances.
    R
        Measurement noise covariance (ny×ny or diagonal). Default 1e-4·I.
    P0
        Initial covariance (default: 1e-2 on the states, 1 on the disturbances).
    x0, d0
        Initial estimates (default 0).
    substeps
        RK4 steps per period for a continuous model.

    """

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
        substeps: int = 1,
        integrator: str = "rk4",
    ) -> None:
        self.dynamics = AugmentedDynamics(model, kind)
        self.dt = positive_float(dt, "dt")
        positive_int(substeps, "substeps")
        dyn = self.dynamics
        nx, nd, nz, ny = dyn.nx, dyn.nd, dyn.nz, dyn.ny
        self.Q = _cov(Q, nz, "Q", np.r_[np.full(nx, 1e-6), np.full(nd, 1e-4)])
        self.R = _cov(R, ny, "R", np.full(ny, 1e-4))
        check_psd(self.R, "R", strict=True)
        self.P0 = _cov(P0, nz, "P0", np.r_[np.full(nx, 1e-2), np.full(nd, 1.0)])
        self._x0 = np.zeros(nx) if x0 is None else as_vector(x0, "x0", nx)
        self._d0 = np.zeros(nd) if d0 is None else as_vector(d0, "d0", nd)
        self._parametric = dyn.n_p > 0
        self._p = dyn.p_nominal.copy()
        self._step = with_jacobians(
            dyn.step_function(self.dt, substeps, integrator, parametric=self._parametric)
        )
        self._out = dyn.output_jac_p if self._parametric else dyn.output_jac
        self._step_call = BufferedCall(self._step)
        self._out_call = BufferedCall(self._out)
        pred = _covariance_step(self._step, nz)
        self._predict_call = BufferedCall(
            pred, tuple((pred.numel_in(i),) for i in range(pred.n_in() - 2)) + ((nz, nz),) * 2
        )
        joseph_shapes = ((nz,), (nz, nz), (ny,), (ny,), (ny, nz), (ny, ny))
        self._correct_call = BufferedCall(_joseph_update(nz, ny), joseph_shapes)
        # the same updates with h(ẑ⁺) and ∂h/∂z at the new estimate (for _adopt's check)
        par = ((dyn.n_p,),) if self._parametric else ()
        self._correct_out_call = BufferedCall(
            _with_output(_joseph_update(nz, ny), self._out, self._parametric),
            joseph_shapes + par + ((ny,), (ny,)),
        )
        self._predict_out_call = None if self._parametric else BufferedCall(
            _with_output(pred, self._out, False),
            tuple((pred.numel_in(i),) for i in range(pred.n_in() - 2)) + ((nz, nz),) * 2
            + ((ny,), (ny,)),
        )
        self._eye = np.eye(nz)
        self.reset()

    @property
    def p(self) -> np.ndarray:
        """The parameter values the filter uses (empty without parameters)."""
        return self._p.copy()

    def set_parameters(self, p: Any) -> None:
        """Use the parameter values ``p`` from now on (typed errors for bad shapes or NaN)."""
        self._p = parameter_vector(p, self.dynamics.n_p, "p")
        self._cache = None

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
        return self._z.copy()

    @property
    def x_hat(self) -> np.ndarray:
        """Current state estimate."""
        return self._z[: self.dynamics.nx].copy()

    @property
    def d_hat(self) -> np.ndarray:
        """Current disturbance estimate."""
        return self._z[self.dynamics.nx :].copy()

    @property
    def P(self) -> np.ndarray:
        """Current error covariance."""
        return self._P.copy()

    initialized = True  # started from x0: no measurement is needed before the first solve

    def reset(self, x0: Any = None, d0: Any = None) -> None:
        """Back to the initial estimate and covariance."""
        dyn = self.dynamics
        x = self._x0 if x0 is None else as_vector(x0, "x0", dyn.nx)
        d = self._d0 if d0 is None else as_vector(d0, "d0", dyn.nd)
        self._z = np.concatenate([x, d])
        self._cache: tuple[np.ndarray, np.ndarray] | None = None
        self._P = self.P0.copy()
        self._bad = False
        self._prior: tuple[np.ndarray, np.ndarray] | None = None
        self.rejected_updates = 0

    def set_plausible_output(self, y_min: Any, y_max: Any) -> None:
        """Never adopt an estimate whose output h(ẑ) lies outside ``[y_min, y_max]``."""
        ny = self.dynamics.ny
        self._y_range = (as_vector(y_min, "y_min", ny), as_vector(y_max, "y_max", ny))

    _y_range: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def recovering(self) -> bool:
        """True after a rejected update, until a measurement re-initialises the filter."""
        return self._bad

    def _adopt(self, z: np.ndarray, P: np.ndarray, checked: Any = None) -> bool:
        """Take ``(z, P)`` when finite and plausible; else keep the last good estimate.

        ``checked``: the outputs ``(½(P + Pᵀ), h(z), ∂h/∂z, in_range)`` of an update that
        evaluated them itself (:func:`_with_output`; ``P`` is then not used).
        """
        if checked is not None:
            P_sym, yh, C, in_range = checked
            if not (all_finite(z, P_sym) and in_range[0] == 1.0 and all_finite(C)):
                self.rejected_updates += 1
                self._bad = True
                return False
            self._z = z
            self._P = P_sym.copy()
            self._cache = (yh.copy(), C.copy())
            return True
        ok = all_finite(z, P)
        cache = None
        if ok and self._y_range is not None:
            yh, C = self._out_call(*((z, self._p) if self._parametric else (z,)))
            lo, hi = self._y_range
            ok = bool(np.logical_and.reduce((yh >= lo) & (yh <= hi))) and all_finite(C)
            cache = (yh.copy(), C.copy())
        if not ok:
            self.rejected_updates += 1
            self._bad = True
            return False
        self._z = z
        self._P = 0.5 * (P + P.T)
        self._cache = cache
        return True

    def reinitialize(self, y: np.ndarray) -> None:
        """Restart the covariance and take ``y`` as a fresh measurement (after a real jump)."""
        self._P = self.P0.copy()
        self._bad = False
        self.correct(y)

    def _output(self) -> tuple[np.ndarray, np.ndarray]:
        """h(ẑ) and its Jacobian, evaluated once per estimate (the preparation phase may)."""
        if self._cache is None:
            args = (self._z, self._p) if self._parametric else (self._z,)
            yh, C = self._out_call(*args)
            self._cache = (yh.copy(), C.copy())
        return self._cache

    def predicted_output(self) -> np.ndarray:
        """The output expected now, h(ẑ)."""
        return self._output()[0].copy()

    def correct(self, y: np.ndarray | None) -> np.ndarray:
        """Measurement update with ``y`` (validated, length ny; None: no measurement).

        An update giving a non-finite or implausible estimate is not adopted (the last good
        estimate stays; :attr:`rejected_updates` counts it); the first measurement after such
        an episode re-initialises the filter from the last good estimate (covariance ``P0``).
        """
        if y is not None:
            if self._bad:
                self._P = self.P0.copy()
                self._cache = None
                self._bad = False
            prior = (self._z, self._P)
            checked = None
            try:
                yh, C = self._output()
                # Joseph form (stays PSD), one CasADi call: see _joseph_update; with the
                # plausibility range, what _adopt checks comes from the same call
                if self._y_range is None:
                    zn, Pn = self._correct_call(self._z, self._P, y, yh, C, self.R)
                else:
                    args = (self._z, self._P, y, yh, C, self.R)
                    zn, *checked = self._correct_out_call(
                        *((*args, self._p) if self._parametric else args), *self._y_range)
                    Pn = None
                z, P = zn.copy(), Pn  # _adopt keeps a new, symmetrised P only
            except (np.linalg.LinAlgError, ValueError):
                z = P = np.full(1, np.nan)
                checked = None
            if self._adopt(z, P, checked):  # type: ignore[arg-type]
                self._prior = prior
        return self._z.copy()

    def predict(self, u: np.ndarray, p: Any = None) -> np.ndarray:
        """Time update over one period with the applied input ``u``; returns ẑ(k+1|k).

        ``p``: the parameter values over the period (None: those of :meth:`set_parameters`).
        A non-finite or implausible prediction is not adopted. When the model itself evaluates
        finitely at the estimate (``f(x̂, u)`` of a continuous model: only the integrator's
        inner stages left the model's domain, as RK4 does near the boundary of ``ẋ = −√x + u``)
        the estimate is held over the period with its covariance grown by ``Q``, so that the
        next measurement keeps informing it. Otherwise the estimate goes back to the one
        before this step's measurement update (the update left the model's domain), see
        :meth:`correct`.
        """
        # z⁺ = F(z, u) and A P Aᵀ + Q in one CasADi call (_covariance_step)
        pv = None
        checked = None
        if self._parametric:
            pv = self._p if p is None else parameter_vector(p, self.dynamics.n_p, "p")
            zf, Pn = self._predict_call(self._z, u, pv, self._P, self.Q)
        elif self._y_range is None:
            zf, Pn = self._predict_call(self._z, u, self._P, self.Q)
        else:  # with what _adopt checks, in the same call
            zf, *checked = self._predict_out_call(  # type: ignore[misc]
                self._z, u, self._P, self.Q, *self._y_range)
            Pn = None
        if not self._adopt(zf.copy(), Pn, checked):  # type: ignore[arg-type]
            if self._model_defined(self._z, u, pv):  # hold the estimate over the period
                self._P = self._P + self.Q
            elif self._prior is not None:  # back to the estimate before the update
                self._z, self._P = self._prior
                self._cache = None
        self._prior = None
        return self._z.copy()

    def _model_defined(self, z: np.ndarray, u: np.ndarray, p: np.ndarray | None) -> bool:
        """True when a continuous model's ``f(x, u)`` and the output are finite at ``z`` (ẑ)."""
        dyn = self.dynamics
        if dyn.discrete or not all_finite(z, u):
            return False
        x = z[: dyn.nx]
        ue = u + z[dyn.nx :] if dyn.kind == "input" else u
        with np.errstate(all="ignore"):
            try:
                xdot = dyn.model.f_p(x, ue, self._p if p is None else p)
            except Exception:  # an evaluation error: not defined here
                return False
            if not all_finite(np.asarray(xdot, dtype=float)):
                return False
            return all_finite(*self._output())  # the estimate's output (cached for later)


class StateFeedback:
    """Perfect state feedback: the "measurement" passed to the controller is the full state x."""

    initialized = True

    def __init__(
        self, model: Model | DiscreteModel, dt: float, x0: Any = None, *, substeps: int = 1,
        integrator: str = "rk4",
    ) -> None:
        self.dynamics = AugmentedDynamics(model, "none")
        self.dt = positive_float(dt, "dt")
        nx = self.dynamics.nx
        self._x0 = np.zeros(nx) if x0 is None else as_vector(x0, "x0", nx)
        self._step = self.dynamics.step_function(self.dt, substeps, integrator, parametric=True)
        self._p = self.dynamics.p_nominal.copy()
        self.reset()

    @property
    def p(self) -> np.ndarray:
        """The parameter values of the open-loop prediction."""
        return self._p.copy()

    def set_parameters(self, p: Any) -> None:
        """Use the parameter values ``p`` from now on."""
        self._p = parameter_vector(p, self.dynamics.n_p, "p")

    kind = "none"

    @property
    def measurement_size(self) -> int:
        """Length of the measurement vector: the number of states."""
        return self.dynamics.nx

    @property
    def z_hat(self) -> np.ndarray:
        """Current state."""
        return self._z.copy()

    x_hat = z_hat

    @property
    def d_hat(self) -> np.ndarray:
        """No disturbance states (an empty vector)."""
        return np.zeros(0)

    def reset(self, x0: Any = None, d0: Any = None) -> None:
        """Back to the initial state."""
        del d0
        nx = self.dynamics.nx
        self._z = self._x0.copy() if x0 is None else as_vector(x0, "x0", nx).copy()

    def reinitialize(self, y: np.ndarray) -> None:
        """Take ``y`` as the state."""
        self._z = np.asarray(y, dtype=float).copy()

    def predicted_output(self) -> np.ndarray:
        """The state expected now."""
        return self._z.copy()

    def correct(self, y: np.ndarray | None) -> np.ndarray:
        """The measured state is the estimate (None: keep the prediction)."""
        if y is not None:
            if y.shape != self._z.shape:
                raise DimensionError(f"state measurement must have length {self._z.shape[0]}")
            self._z = y.copy()
        return self._z.copy()

    def predict(self, u: np.ndarray, p: Any = None) -> np.ndarray:
        """Open-loop prediction over one period (``p``: parameters, None: the current ones)."""
        pv = self._p if p is None else parameter_vector(p, self.dynamics.n_p, "p")
        self._z = np.asarray(self._step(self._z, u, pv)).reshape(-1)
        return self._z.copy()


def offset_free_kinds(
    model: Model | DiscreteModel, dt: float, x0: np.ndarray, u0: np.ndarray, *,
    substeps: int = 1, integrator: str = "rk4",
) -> list[str]:
    """Disturbance kinds whose augmented model is detectable at ``(x0, u0)``.

    The constant disturbance mode (eigenvalue 1) must be observable: ``rank [A_z − I; C_z] =
    nz`` for the one-period Jacobians of the augmented model. An output disturbance fails this
    on a plant with an integrating output (Delphin2's depth): a force error then makes a ramp,
    not an offset, and only an input disturbance can explain it. A kind whose Jacobians are not
    finite at ``(x0, u0)`` (e.g. ``x0`` on the boundary of the model's domain, where ``√x`` has
    an infinite slope) cannot be tested there and is not listed.
    """
    kinds = []
    for kind in ("output", "input"):
        dyn = AugmentedDynamics(model, kind)
        jac = with_jacobians(dyn.step_function(dt, substeps, integrator))
        z0 = np.concatenate([x0, np.zeros(dyn.nd)])
        with np.errstate(all="ignore"):
            A = np.asarray(jac(z0, u0)[1])
            C = np.asarray(dyn.output_jac(z0)[1])
        M = np.vstack([A - np.eye(dyn.nz), C])
        if not np.isfinite(M).all():
            continue
        if np.linalg.matrix_rank(M, tol=1e-9 * max(1.0, float(np.abs(M).max()))) == dyn.nz:
            kinds.append(kind)
    return kinds


def make_estimator(
    spec: Any, model: Model | DiscreteModel, dt: float, x0: np.ndarray, substeps: int,
    integrator: str, u0: np.ndarray | None = None,
) -> DisturbanceEKF | StateFeedback | MovingHorizonEstimator:
    """The controller's estimator from a spec, a kind, or an instance (EKF, MHE, state).

    None: an output-disturbance EKF, or an input-disturbance one when only that is detectable
    (:func:`offset_free_kinds`), so that the controller is offset-free.
    """
    if spec is None:
        u = np.zeros(model.nu) if u0 is None else u0
        kinds = offset_free_kinds(model, dt, x0, u, substeps=substeps, integrator=integrator)
        spec = kinds[0] if kinds else "output"
    if spec == "output" or spec == "input":
        return DisturbanceEKF(model, dt, spec, x0=x0, substeps=substeps, integrator=integrator)
    if spec == "state":
        return StateFeedback(model, dt, x0, substeps=substeps, integrator=integrator)
    if isinstance(spec, (DisturbanceEKF, StateFeedback, MovingHorizonEstimator)):
        if spec.dynamics.nx != model.nx or spec.dynamics.nu != model.nu:
            raise DimensionError(
                f"estimator is for {spec.dynamics.nx} states / {spec.dynamics.nu} inputs, the "
                f"model has {model.nx} / {model.nu}"
            )
        if isinstance(spec, MovingHorizonEstimator) and abs(spec.dt - dt) > 1e-12 * dt:
            raise ValidationError(f"the MHE samples every {spec.dt} s, the controller every {dt} s")
        return spec
    raise ValidationError(
        f"estimator must be None, 'output', 'input', 'state', a DisturbanceEKF, a "
        f"MovingHorizonEstimator or a StateFeedback, got {spec!r}"
    )


__all__ = ["DisturbanceEKF", "StateFeedback", "make_estimator", "offset_free_kinds"]
