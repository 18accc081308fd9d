"""Observers on Wang's augmented model: the onboard dual-LQR design and a steady-state Kalman."""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.linalg

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.linear_model import LinearModel
from mpc_casadi.core.validation import as_matrix, as_vector, check_psd, one_of

OBSERVER_FORMS = ("predictor", "filter")


class AugmentedObserver:
    """Linear observer ``x̂`` of the augmented state ``[Δx_m; y]`` driven by the measured outputs.

    Forms
    -----
    ``"predictor"`` (the onboard design): the estimate used at step k is x̂(k|k−1); after the
    move, ``x̂(k+1) = A x̂ + B Δu + L (y − C x̂)``.
    ``"filter"``: the estimate used at step k is corrected first, ``x̂(k|k) = x̂ + L (y − C x̂)``,
    then ``x̂(k+1) = A x̂(k|k) + B Δu``.

    The loop calls :meth:`make_step` with the measurement (returns the estimate to control with),
    then :meth:`predict` with the input change actually applied (and the known state increment
    of a measured disturbance, ``B_da Δd``). A measurement of ``None`` (a dropout) skips the
    correction; a measurement with an output mask (multi-rate sensors) corrects with the
    available outputs only, through :meth:`gain_for`.

    Parameters
    ----------
    model
        The discrete augmented model.
    gain
        Observer gain L (n × ny).
    form
        ``"predictor"`` or ``"filter"``.
    prior_covariance, measurement_noise
        The Riccati design (steady-state prior covariance P, n × n, and R, ny × ny) behind
        ``gain``, set by :meth:`dual_lqr` and :meth:`kalman`; used to recompute the gain for a
        subset of the outputs. None: a subset uses the matching columns of ``L``.

    """

    def __init__(
        self,
        model: LinearModel,
        gain: Any,
        form: str = "predictor",
        *,
        prior_covariance: Any = None,
        measurement_noise: Any = None,
    ) -> None:
        if not model.is_discrete:
            raise ValidationError("the observer needs a discrete (augmented) model")
        self.model = model
        self.L = as_matrix(gain, "observer gain L", (model.nx, model.ny))
        self.form = one_of(form, "form", OBSERVER_FORMS)
        self.x_hat = np.zeros(model.nx)
        self._innovation = np.zeros(model.ny)
        self._initialized = False
        self._ny = model.ny
        if (prior_covariance is None) != (measurement_noise is None):
            raise ValidationError("give prior_covariance and measurement_noise together")
        self._P = None
        self._R = None
        if prior_covariance is not None:
            self._P = as_matrix(prior_covariance, "prior_covariance", (model.nx, model.nx))
            self._R = as_matrix(measurement_noise, "measurement_noise", (model.ny, model.ny))
        self._gains: dict[bytes, np.ndarray] = {}
        self._partial: np.ndarray | None = None  # correction of a masked measurement

    # -- constructors ----------------------------------------------------------------------------
    @classmethod
    def dual_lqr(
        cls, model: LinearModel, Q: Any = None, R: Any = None, form: str = "predictor"
    ) -> AugmentedObserver:
        """Gain from a discrete LQR on the dual system ``(Aᵀ, Cᵀ)`` (the onboard design).

        ``Q`` (n×n, default I) and ``R`` (ny×ny, default 50·I, the onboard value). For the
        predictor form the gain is ``L = Kᵀ = A P Cᵀ (C P Cᵀ + R)⁻¹``; for the filter form
        ``L = P Cᵀ (C P Cᵀ + R)⁻¹``.
        """
        n, ny = model.nx, model.ny
        Q = np.eye(n) if Q is None else as_matrix(Q, "Q", (n, n))
        R = 50.0 * np.eye(ny) if R is None else as_matrix(R, "R", (ny, ny))
        check_psd(Q, "Q")
        check_psd(R, "R", strict=True)
        P = scipy.linalg.solve_discrete_are(model.A.T, model.C.T, Q, R)
        S = model.C @ P @ model.C.T + R
        PCt_Sinv = scipy.linalg.solve(S, model.C @ P, assume_a="pos").T
        gain = (
            model.A @ PCt_Sinv if one_of(form, "form", OBSERVER_FORMS) == "predictor" else PCt_Sinv
        )
        return cls(model, gain, form, prior_covariance=P, measurement_noise=R)

    @classmethod
    def kalman(
        cls, model: LinearModel, process_noise: Any, measurement_noise: Any, form: str = "filter"
    ) -> AugmentedObserver:
        """Steady-state Kalman gain for process/measurement noise covariances (n×n, ny×ny).

        Vectors are taken as diagonals.
        """
        n, ny = model.nx, model.ny
        W = _cov(process_noise, n, "process_noise")
        V = _cov(measurement_noise, ny, "measurement_noise")
        return cls.dual_lqr(model, W, V, form)

    @property
    def initialized(self) -> bool:
        """True once a measurement (or an explicit estimate) has set the estimate."""
        return self._initialized

    def predicted_output(self) -> np.ndarray:
        """The output the observer expects to measure now, ``C x̂``."""
        return self.model.C @ self.x_hat

    def gain_for(self, mask: np.ndarray) -> np.ndarray:
        """The gain (n × number of available outputs) that corrects with the outputs in ``mask``.

        With a Riccati design it is the measurement update of the steady-state prior P on the
        available rows ``C_s`` of C: ``P C_sᵀ (C_s P C_sᵀ + R_s)⁻¹`` (times A for the predictor
        form), which is ``L`` itself for the full mask; without one, the columns of ``L``.
        Cached per mask.
        """
        mask = np.asarray(mask, dtype=bool)
        key = mask.tobytes()
        gain = self._gains.get(key)
        if gain is None:
            if self._P is None or self._R is None:
                gain = self.L[:, mask].copy()
            else:
                Cs = self.model.C[mask]
                S = Cs @ self._P @ Cs.T + self._R[np.ix_(mask, mask)]
                gain = scipy.linalg.solve(S, Cs @ self._P, assume_a="pos").T
                if self.form == "predictor":
                    gain = self.model.A @ gain
            self._gains[key] = gain
        return gain

    def schedule_radius(self, masks: Any) -> float:
        """Spectral radius of the estimation-error transition over one period of a schedule.

        ``masks`` lists, for each period of a repeating sampling pattern, which outputs have a
        sample (rows of booleans, ``ny`` each; a row of all True is a complete measurement).
        The masked gain (:meth:`gain_for`) uses the steady-state prior, which is not optimal
        for long gaps: a radius < 1 means the estimate converges under that schedule; an
        aggressive design (large process / small measurement noise) can exceed 1 although it
        converges with every output sampled every period.
        """
        rows = np.atleast_2d(np.asarray(masks, dtype=bool))
        if rows.shape[1] != self._ny or rows.shape[0] < 1:
            raise ValidationError(
                f"masks must have one row of {self._ny} booleans per period, got {rows.shape}"
            )
        m = self.model
        n = m.nx
        M = np.eye(n)
        for mask in rows:
            if not mask.any():
                step = m.A
            elif self.form == "filter":
                step = m.A @ (np.eye(n) - self.gain_for(mask) @ m.C[mask])
            else:
                step = m.A - self.gain_for(mask) @ m.C[mask]
            M = step @ M
        return float(np.max(np.abs(np.linalg.eigvals(M))))

    # -- loop -----------------------------------------------------------------------------------
    def reset(self, x_hat: Any = None) -> None:
        """Set the estimate (default: uninitialised; the first measurement fills the y part)."""
        if x_hat is None:
            self.x_hat = np.zeros(self.model.nx)
            self._initialized = False
        else:
            self.x_hat = as_vector(x_hat, "x_hat", self.model.nx).copy()
            self._initialized = True
        self._innovation = np.zeros(self._ny)
        self._partial = None

    def reinitialize(self, y: np.ndarray) -> None:
        """Restart the estimate at rest on the measurement ``y`` (Δx = 0, outputs = y)."""
        self.x_hat = np.zeros(self.model.nx)
        self.x_hat[-self._ny:] = y
        self._innovation = np.zeros(self._ny)
        self._initialized = True

    def make_step(self, y: np.ndarray | None, mask: np.ndarray | None = None) -> np.ndarray:
        """Take the measurement of this step and return the estimate to control with.

        ``y`` must already be validated (finite, length ny); ``None`` means no measurement.
        ``mask`` (bool, length ny): only these outputs were sampled this period (the others
        may be NaN); the correction uses them alone (:meth:`gain_for`). An uninitialised
        observer waits for a complete measurement.
        """
        self._partial = None
        if mask is not None and y is not None and not np.all(mask):
            self._innovation = np.zeros(self._ny)
            if not self._initialized or not np.any(mask):
                return self.x_hat
            corr = self.gain_for(mask) @ (y[mask] - self.model.C[mask] @ self.x_hat)
            if self.form == "filter":
                self.x_hat = self.x_hat + corr
            else:
                self._partial = corr
            return self.x_hat
        if y is not None and not self._initialized:
            self.x_hat[-self._ny :] = y
            self._initialized = True
        if y is None:
            self._innovation = np.zeros(self._ny)
        else:
            self._innovation = y - self.model.C @ self.x_hat
        if self.form == "filter":
            self.x_hat = self.x_hat + self.L @ self._innovation
            self._innovation = np.zeros(self._ny)
        return self.x_hat

    def predict(self, du_applied: np.ndarray, feedforward: np.ndarray | None = None) -> None:
        """Time update with the input change that was actually applied.

        ``feedforward``: a known extra state increment, e.g. ``B_da Δd(k)`` of a measured
        disturbance (None: none).
        """
        m = self.model
        corr = self.L @ self._innovation if self._partial is None else self._partial
        self.x_hat = m.A @ self.x_hat + m.B @ du_applied + corr
        if feedforward is not None:
            self.x_hat = self.x_hat + feedforward
        self._innovation = np.zeros(self._ny)
        self._partial = None


def _cov(value: Any, n: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim <= 1:
        arr = np.diag(as_vector(arr, name, n))
    arr = as_matrix(arr, name, (n, n))
    check_psd(arr, name)
    return arr
