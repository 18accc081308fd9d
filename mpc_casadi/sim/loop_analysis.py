"""The unconstrained MPC loop as a linear system: closed-loop poles, stability and input margins."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.linear_model import LinearModel, _control, as_linear_model

if TYPE_CHECKING:
    from mpc_casadi.linear.controller import MPCController

STABILITY_TOLERANCE = 1e-9
"""A pole counts as inside the unit circle when ``|p| < 1 − STABILITY_TOLERANCE``."""


@dataclass(frozen=True)
class LoopMargins:
    """Classical margins of one plant-input channel (loop broken there, the others closed).

    ``gain_margin`` is a factor (``inf`` when the phase never crosses −180°; below 1 it is a
    *lower* margin: the loop goes unstable when the gain drops to that factor), ``phase_margin``
    in degrees, ``stability_margin`` the smallest distance of the Nyquist curve from −1; the
    crossover frequencies are in rad/s. ``disk_margin`` is python-control's symmetric disk
    margin α of the same SISO loop.
    """

    channel: str
    gain_margin: float
    phase_margin: float
    stability_margin: float
    phase_crossover: float
    gain_crossover: float
    disk_margin: float


@dataclass(frozen=True, eq=False)
class UnconstrainedLoop:
    r"""Plant, observer and unconstrained receding-horizon law as one discrete linear system.

    State ``[x_p; u(k−1); x̂]`` (plant state, last applied input, the observer's augmented
    estimate), input the set-point ``r``, outputs ``[y; u]``:

    .. math::
        x_{cl}(k+1) = A\, x_{cl}(k) + B\, r(k), \qquad [y(k); u(k)] = C\, x_{cl}(k) + D\, r(k)

    The law is the first move of eq. (11), ``Δu = K_r r − K_x x̂`` with
    ``[K_x\; K_r]`` the first ``nu`` rows of ``E⁻¹[F_q\; R_q]``, i.e. exactly what the
    controller applies whenever no constraint is active. ``controller`` (a python-control
    :class:`~control.StateSpace` from ``y`` to ``u`` at ``r = 0``, from the
    ``controller_matrices`` (A, B, C, D) on the state ``[u(k−1); x̂]``) and ``loop_at_input``
    (the ``nu × nu`` loop transfer ``−K P`` broken at the plant input) are built on demand.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    dt: float
    poles: np.ndarray
    spectral_radius: float
    stable: bool
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    plant: LinearModel
    controller_matrices: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]

    def to_control(self) -> Any:
        """The closed loop (``r → [y; u]``) as a discrete :class:`control.StateSpace`."""
        ct = _control()
        return ct.ss(
            self.A,
            self.B,
            self.C,
            self.D,
            self.dt,
            states=list(self.state_names),
            inputs=list(self.input_names),
            outputs=list(self.output_names),
            name="unconstrained_mpc_loop",
        )

    def controller(self) -> Any:
        """The controller (observer + law + input integrator) from ``y`` to ``u`` at ``r = 0``."""
        ct = _control()
        Ak, Bk, Ck, Dk = self.controller_matrices
        p = self.plant
        return ct.ss(
            Ak, Bk, Ck, Dk, self.dt, inputs=list(p.output_names), outputs=list(p.input_names)
        )

    def loop_at_input(self) -> Any:
        """The loop transfer broken at the plant input, ``L = −K P`` (negative-feedback form)."""
        ct = _control()
        P = ct.ss(self.plant.A, self.plant.B, self.plant.C, 0, self.dt)
        return -ct.series(P, self.controller())

    def input_margins(self, omega_min: float = 1e-4, points: int = 2000) -> list[LoopMargins]:
        """Loop-at-a-time margins at the plant input, one :class:`LoopMargins` per input.

        For channel j the loop is broken at input j while the other input channels stay closed.
        Its frequency response (python-control, ``points`` log-spaced frequencies from
        ``omega_min`` rad/s up to just below the Nyquist frequency π/dt) goes to
        :func:`control.stability_margins` and :func:`control.disk_margins`. The response is
        passed as data because the loop has integrator poles at z = 1 (the input integrator of
        Wang's law, and here the plant's depth integrator), on which the polynomial method of
        ``stability_margins`` returns wrong crossovers. Margins describe the distance to
        instability of a loop that is stable; for an unstable closed loop (``stable`` False)
        read them as "already past the edge", not as a safety factor.
        """
        ct = _control()
        L = self.loop_at_input()
        A, B, C, D = (np.asarray(M, dtype=float) for M in (L.A, L.B, L.C, L.D))
        nu = B.shape[1]
        omega = np.logspace(np.log10(omega_min), np.log10(np.pi / self.dt), points + 1)[:-1]
        out = []
        for j in range(nu):
            others = [i for i in range(nu) if i != j]
            Bo, Co = B[:, others], C[others]
            if np.any(D != 0):  # pragma: no cover - the plant is strictly proper (D = 0)
                raise DimensionError("the loop at the plant input must be strictly proper")
            Aj = A - Bo @ Co
            sys_j = ct.ss(Aj, B[:, [j]], C[[j]], 0.0, self.dt)
            resp = ct.frequency_response(sys_j, omega)
            h = np.asarray(resp.complex).reshape(-1)
            phase_deg = np.rad2deg(np.unwrap(np.angle(h)))
            gm, pm, sm, wpc, wgc, _wms = ct.stability_margins((np.abs(h), phase_deg, omega))
            dm = ct.disk_margins(sys_j, omega)[0]
            out.append(
                LoopMargins(
                    channel=self.plant.input_names[j],
                    gain_margin=float(gm),
                    phase_margin=float(pm),
                    stability_margin=float(sm),
                    phase_crossover=float(wpc),
                    gain_crossover=float(wgc),
                    disk_margin=float(np.min(dm)),
                )
            )
        return out


def unconstrained_loop(
    controller: MPCController, plant: LinearModel | Any = None
) -> UnconstrainedLoop:
    """Close the unconstrained controller around a linear plant and return the linear loop.

    Parameters
    ----------
    controller
        An :class:`~mpc_casadi.linear.controller.MPCController`. Its tuning, augmented model and
        observer gain (predictor or filter form) define the law; constraints and soft output
        constraints are ignored (the law is the one applied while nothing is active).
    plant
        The plant to close the loop around (LinearModel or discrete ``control.StateSpace``,
        same inputs, outputs and sample time); default: the controller's own model.

    Returns
    -------
    UnconstrainedLoop
        Matrices, poles, spectral radius and the ``stable`` verdict; margins via
        :meth:`UnconstrainedLoop.input_margins` (needs python-control).

    Notes
    -----
    The verdict is for the *linear* loop without active constraints, on ``plant``. A constrained
    controller on a nonlinear plant can differ: saturation (e.g. one-sided thrust limits) can
    destabilise a loop that is stable here or bound one that diverges here, and model mismatch
    moves every pole. A pole outside the unit circle means the unconstrained linear loop
    diverges (asymptotically by ``spectral_radius`` per step) from any start that excites it;
    a pole on the unit circle (e.g. an input direction that no output sees) counts as not
    stable. Measured on the Delphin2 tank study (seed 0, 36 Np/R̄ cases and the onboard preset): the
    nonlinear, constrained simulation found the same stable/unstable split in every case
    (Np = 25 unstable at every R̄, Np = 50 stable up to R̄ = 2.2, Np = 75 up to 21, Np = 100
    everywhere); the instability is that of the finite-horizon state feedback ``A − B K_x``
    (the observer poles are at |z| ≤ 0.905).

    """
    from mpc_casadi.linear.formulation import CondensedFormulation, SparseFormulation

    form = controller.formulation
    cond = form.condensed if isinstance(form, SparseFormulation) else form
    if not isinstance(cond, CondensedFormulation):  # pragma: no cover - future formulations
        raise ValidationError(f"unsupported formulation {type(form).__name__}")
    model = controller.plant
    p = model if plant is None else as_linear_model(plant, "plant")
    if not p.is_discrete:
        raise ValidationError("plant must be discrete: call plant.discretize(dt) first")
    if (p.nu, p.ny) != (model.nu, model.ny):
        raise DimensionError(
            f"plant has {p.nu} inputs / {p.ny} outputs, the controller {model.nu} / {model.ny}"
        )
    if not np.isclose(p.dt, model.dt):
        raise ValidationError(f"plant dt = {p.dt} differs from the controller's dt = {model.dt}")
    n = cond.n_du
    nu, ny = model.nu, model.ny
    gains = np.linalg.solve(cond.hard_E, np.hstack([cond.Fq[:n], cond.Rq[:n]]))[:nu]
    na = cond.augmented.nx
    Kx, Kr = gains[:, :na], gains[:, na:]
    aug = cond.augmented
    Aa, Ba, Ca = aug.A, aug.B, aug.C
    L = controller.observer.L
    filt = controller.observer.form == "filter"
    # controller states [u_prev; x̂], input y (r handled separately); Δu = Kr r − Kx x̂_used
    # x̂_used = x̂ (predictor) or (I − L Ca) x̂ + L y (filter)
    eye_a = np.eye(na)
    if filt:
        Pu, Py = eye_a - L @ Ca, L  # x̂_used = Pu x̂ + Py y
        next_x, next_y = Aa @ Pu - Ba @ Kx @ Pu, Aa @ Py - Ba @ Kx @ Py
        next_r = Ba @ Kr
    else:
        Pu, Py = eye_a, np.zeros((na, ny))
        next_x, next_y = Aa - L @ Ca - Ba @ Kx, L
        next_r = Ba @ Kr
    du_x, du_y, du_r = -Kx @ Pu, -Kx @ Py, Kr  # Δu = du_x x̂ + du_y y + du_r r
    nx = p.nx
    Cp = p.C
    # closed-loop state [x_p; u_prev; x̂]; y = Cp x_p
    du_state = np.hstack([du_y @ Cp, np.zeros((nu, nu)), du_x])  # Δu as a function of the state
    u_state = du_state + np.hstack([np.zeros((nu, nx)), np.eye(nu), np.zeros((nu, na))])
    A = np.vstack(
        [
            np.hstack([p.A, np.zeros((nx, nu)), np.zeros((nx, na))]) + p.B @ u_state,
            u_state,
            np.hstack([next_y @ Cp, np.zeros((na, nu)), next_x]),
        ]
    )
    B = np.vstack([p.B @ du_r, du_r, next_r])
    C = np.vstack([np.hstack([Cp, np.zeros((ny, nu + na))]), u_state])
    D = np.vstack([np.zeros((ny, ny)), du_r])
    poles = np.linalg.eigvals(A)
    rho = float(np.max(np.abs(poles))) if poles.size else 0.0
    # controller alone, y → u at r = 0: states [u_prev; x̂]
    Ak = np.block([[np.eye(nu), du_x], [np.zeros((na, nu)), next_x]])
    Bk = np.vstack([du_y, next_y])
    Ck = np.hstack([np.eye(nu), du_x])
    Dk = du_y
    names = (
        tuple(p.state_names)
        + tuple(f"{u}_prev" for u in p.input_names)
        + tuple(f"{s}_hat" for s in aug.state_names)
    )
    return UnconstrainedLoop(
        A=A,
        B=B,
        C=C,
        D=D,
        dt=float(p.dt),
        poles=poles,
        spectral_radius=rho,
        stable=rho < 1.0 - STABILITY_TOLERANCE,
        state_names=names,
        input_names=tuple(f"r_{y}" for y in p.output_names),
        output_names=tuple(p.output_names) + tuple(p.input_names),
        plant=p,
        controller_matrices=(Ak, Bk, Ck, Dk),
    )
