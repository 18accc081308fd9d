"""Observers on Wang's augmented model: the onboard dual-LQR design and a steady-state Kalman."""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.linalg

from .errors import ValidationError
from .linear import LinearModel
from .validation import as_matrix, as_vector, check_psd, one_of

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
    then :meth:`predict` with the input change actually applied. A measurement of ``None`` (a
    dropout) skips the correction.
    """

    def __init__(self, model: LinearModel, gain: Any, form: str = "predictor") -> None:
        if not model.is_discrete:
            raise ValidationError("the observer needs a discrete (augmented) model")
        self.model = model
        self.L = as_matrix(gain, "observer gain L", (model.nx, model.ny))
        self.form = one_of(form, "form", OBSERVER_FORMS)
        self.x_hat = np.zeros(model.nx)
        self._innovation = np.zeros(model.ny)
        self._initialized = False
        self._ny = model.ny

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
        return cls(model, gain, form)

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

    def reinitialize(self, y: np.ndarray) -> None:
        """Restart the estimate at rest on the measurement ``y`` (Δx = 0, outputs = y)."""
        self.x_hat = np.zeros(self.model.nx)
        self.x_hat[-self._ny:] = y
        self._innovation = np.zeros(self._ny)
        self._initialized = True

    def make_step(self, y: np.ndarray | None) -> np.ndarray:
        """Take the measurement of this step and return the estimate to control with.

        ``y`` must already be validated (finite, length ny); ``None`` means no measurement.
        """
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

    def predict(self, du_applied: np.ndarray) -> None:
        """Time update with the input change that was actually applied."""
        m = self.model
        self.x_hat = m.A @ self.x_hat + m.B @ du_applied + self.L @ self._innovation
        self._innovation = np.zeros(self._ny)


def _cov(value: Any, n: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim <= 1:
        arr = np.diag(as_vector(arr, name, n))
    arr = as_matrix(arr, name, (n, n))
    check_psd(arr, name)
    return arr
