"""Delphin2 nonlinear-MPC presets and the NMPC-against-linear-MPC tank tests."""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from mpc_casadi.core.constraints import InputConstraints
from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.validation import one_of, positive_float, positive_int
from mpc_casadi.delphin2.model import delphin2_model, hover_trim
from mpc_casadi.delphin2.parameters import Delphin2Parameters
from mpc_casadi.delphin2.presets import (
    CONTROL_PERIOD,
    ONBOARD_LIMITS,
    Delphin2Tuning,
    delphin2_controller,
    tank_simulator,
)
from mpc_casadi.sim.closed_loop import ClosedLoopResult, run_closed_loop
from mpc_casadi.sim.metrics import step_metrics
from mpc_casadi.sim.simulator import Simulator

__all__ = [
    "CONTROLLER_KINDS",
    "NMPC_ESTIMATORS",
    "NMPC_FIG2",
    "NMPC_SOLVERS",
    "ControllerSpec",
    "NMPCTankConfig",
    "NMPCTankResult",
    "TankTest",
    "delphin2_nmpc",
    "format_rows",
    "goal_summary",
    "model_error_tests",
    "pitch_manoeuvre",
    "plot_comparison",
    "run_tank_comparison",
    "run_tank_test",
]

CONTROLLER_KINDS: tuple[str, ...] = ("linear", "nmpc")
"""Allowed values of :attr:`ControllerSpec.kind`."""

NMPC_SOLVERS: tuple[str, ...] = ("rti", "sqp", "ipopt")
"""Allowed values of :attr:`ControllerSpec.solver` for the NMPC."""

NMPC_ESTIMATORS: tuple[str, ...] = ("input", "output")
"""Allowed values of :attr:`ControllerSpec.estimator`: where the EKF's constant disturbance acts."""


@dataclass(frozen=True)
class ControllerSpec:
    """One Delphin2 depth–pitch controller: the study's linear MPC or the NMPC, same tuning.

    Parameters
    ----------
    kind
        ``"linear"``: the paper's offset-free linear MPC of :mod:`.delphin2_mpc` (Hildreth, the
        onboard fallback). ``"nmpc"``: :class:`mpc_casadi.nmpc.NMPCController` on the full
        nonlinear 6-state model (quadratic drag, cos θ, thruster lag) with nominal parameters.
    Np, Nc
        Prediction and control horizons in 0.1 s samples (``Nc=None``: every move free).
    r
        Move weight R̄ = r·I (the study's ``r``; the NMPC's ``du_weight``).
    solver
        NMPC only: ``"rti"``, ``"sqp"`` or ``"ipopt"``.
    constrained_moves
        How many moves carry the input limits (None: all; the onboard linear MPC used 1).
    thruster_lag
        Linear only: the 6-state model (True) or the 4-state onboard model (False).
    backend
        QP backend; None: ``"hildreth"`` (the paper's) for the linear MPC, and for the NMPC's
        RTI/SQP subproblems :func:`mpc_casadi.nmpc.default_nmpc_backend` (DAQP through
        qpsolvers when installed: a new QP every step, solved set-up included in 0.9–2.4 ms
        at N = 50–100, Nc = N; ProxQP's answers were downgraded to ``solved_inaccurate`` on
        9 % of the buoyancy-error steps).
    max_iter
        NMPC only: SQP / IPOPT iteration limit.
    shooting_dt
        NMPC only: length of a shooting interval [s], a multiple of 0.1 s (None: 0.1 s). A
        coarser grid stretches the horizon to ``Np·shooting_dt`` at the same problem size.
    estimator
        NMPC only: ``"input"`` (EKF with a constant input-disturbance force on each thruster, the
        default here) or ``"output"`` (the NMPC's generic output-disturbance EKF). Depth
        integrates the heave force, so a buoyancy error is a ramp at the output: only the input
        disturbance removes its offset (measured in experiment 3 of
        ``experiments/nmpc_delphin2``: 0.64 m offset with ``"output"`` at −50 % buoyancy).

    """

    kind: str = "nmpc"
    Np: int = 50
    Nc: int | None = 8
    r: float = 1.25
    solver: str = "rti"
    constrained_moves: int | None = None
    thruster_lag: bool = True
    backend: str | None = None
    max_iter: int = 20
    shooting_dt: float | None = None
    estimator: str = "input"

    def __post_init__(self) -> None:
        one_of(self.kind, "kind", CONTROLLER_KINDS)
        one_of(self.solver, "solver", NMPC_SOLVERS)
        positive_int(self.Np, "Np")
        if self.Nc is not None:
            positive_int(self.Nc, "Nc")
            if self.Nc > self.Np:
                raise ValidationError(f"Nc must be ≤ Np, got Nc={self.Nc} > Np={self.Np}")
        elif self.kind == "linear":
            raise ValidationError("the linear MPC needs an explicit Nc, got Nc=None")
        positive_float(self.r, "r")
        positive_int(self.max_iter, "max_iter")
        one_of(self.estimator, "estimator", NMPC_ESTIMATORS)
        if self.shooting_dt is not None:
            if self.kind == "linear":
                raise ValidationError("shooting_dt applies to the NMPC only")
            positive_float(self.shooting_dt, "shooting_dt")

    @property
    def qp_backend(self) -> str:
        """The QP backend used: :attr:`backend`, or the default of :attr:`kind`."""
        if self.backend is not None:
            return self.backend
        if self.kind == "linear":
            return "hildreth"
        from mpc_casadi.nmpc import default_nmpc_backend

        return default_nmpc_backend()

    @property
    def horizon_s(self) -> float:
        """Prediction horizon in seconds."""
        return self.Np * (self.shooting_dt or CONTROL_PERIOD)

    @property
    def label(self) -> str:
        """A short name for tables and legends, e.g. ``"NMPC-RTI Np=50 du_weight=1.25"``."""
        if self.kind == "linear":
            extra = "" if self.thruster_lag else " 4-state"
            moves = "" if self.constrained_moves == 1 else " all-move limits"
            return f"linear Np={self.Np} du_weight={self.r:g}{extra}{moves}"
        moves = "" if self.constrained_moves is None else f" limits on {self.constrained_moves}"
        grid = "" if self.shooting_dt is None else f" grid {self.shooting_dt:g} s"
        est = "" if self.estimator == "input" else f" {self.estimator}-disturbance EKF"
        return f"NMPC-{self.solver.upper()} Np={self.Np} du_weight={self.r:g}{grid}{moves}{est}"

    def linear_tuning(self) -> Delphin2Tuning:
        """The :class:`Delphin2Tuning` of a linear spec."""
        return Delphin2Tuning(
            Np=self.Np,
            Nc=int(self.Nc or self.Np),
            r=self.r,
            thruster_lag=self.thruster_lag,
            constrained_moves=self.constrained_moves,
            backend=self.qp_backend,
        )

    def build(
        self,
        *,
        u0: Any = None,
        x0: Any = None,
        constraints: InputConstraints = ONBOARD_LIMITS,
    ) -> Any:
        """Build the controller, starting from input ``u0`` (and NMPC state guess ``x0``)."""
        if self.kind == "linear":
            return delphin2_controller(self.linear_tuning(), constraints=constraints, u0=u0)
        return delphin2_nmpc(self, constraints=constraints, u0=u0, x0=x0)


NMPC_FIG2 = ControllerSpec(kind="nmpc", Np=50, Nc=8, r=1.25, solver="rti")
"""The NMPC (RTI) at the tuning of the paper's Fig. 2 (Np = 50, Nc = 8, R̄ = 1.25·I)."""


def delphin2_nmpc(
    spec: ControllerSpec = NMPC_FIG2,
    params: Delphin2Parameters | None = None,
    *,
    constraints: InputConstraints = ONBOARD_LIMITS,
    u0: Any = None,
    x0: Any = None,
    **kwargs: Any,
) -> Any:
    """Build the Delphin2 NMPC: full nonlinear model, Q = I on (Z, θ), R̄ = r·I on the moves.

    Offset-free through an EKF of the model with a constant disturbance (``spec.estimator``,
    default: a force on each thruster).

    Parameters
    ----------
    spec
        Horizons, weight and solver (``spec.kind`` must be ``"nmpc"``).
    params
        The controller's model parameters (default: nominal; the plant may differ).
    constraints
        Hard input limits (default: the onboard 0.7–10 N, ±2 N per step).
    u0
        Initial input (default: the lower thrust limit, the vehicle floating at the surface).
    x0
        Initial state guess (default: at rest on the surface with the actual thrust at ``u0``).
    **kwargs
        Passed on to :class:`mpc_casadi.nmpc.NMPCController` (e.g. ``record``, ``fallback``).

    Returns
    -------
    mpc_casadi.nmpc.NMPCController
        A controller with ``make_step(y, r)``, usable in :func:`mpc_casadi.run_closed_loop`.

    """
    if spec.kind != "nmpc":
        raise ValidationError(f"delphin2_nmpc needs an 'nmpc' spec, got kind={spec.kind!r}")
    from mpc_casadi.nmpc import NMPCController, NMPCSettings

    model = delphin2_model(params, thruster_lag=True)
    u0 = np.asarray(constraints.u_min if u0 is None else u0, dtype=float).reshape(-1)
    x0 = np.r_[0.0, 0.0, 0.0, 0.0, u0] if x0 is None else np.asarray(x0, dtype=float)
    settings = NMPCSettings(
        Np=spec.Np,
        dt=CONTROL_PERIOD,
        Nc=spec.Nc,
        output_weight=1.0,
        du_weight=spec.r,
        shooting_dt=spec.shooting_dt,
        solver=spec.solver,
        max_iter=spec.max_iter,
        constrained_moves=spec.constrained_moves,
    )
    kwargs.setdefault("estimator", spec.estimator)
    return NMPCController(
        model, settings, constraints=constraints, backend=spec.qp_backend, x0=x0, u0=u0, **kwargs
    )


@dataclass(frozen=True)
class TankTest:
    """One closed-loop test of a Delphin2 controller on the nonlinear plant.

    Parameters
    ----------
    name
        Short identifier (table key).
    start_depth
        The vehicle starts at rest at this depth [m]: floating on the surface with both thrusters
        at their 0.7 N floor (0 m, the paper's tank test) or hovering at the nominal trim thrust.
    depth_setpoint
        Depth demand from t = 0 [m].
    pitch_schedule
        ``((t0, θ0), (t1, θ1), …)``: pitch demand θi [deg] from ti [s] on (0° before the first).
    duration
        Test length [s].
    plant
        Plant parameters (default nominal): the controllers always use the nominal model.
    depth_noise, pitch_noise_deg, seed
        Sensor noise (σ in m and deg) and its seed, as in the study.
    settle_band
        Band of the settling time, as a fraction of the depth step (the paper's 10 %).
    offset_window
        The steady offset is the mean depth error over the last ``offset_window`` seconds.

    """

    name: str = "tank_1m"
    start_depth: float = 0.0
    depth_setpoint: float = 1.0
    pitch_schedule: tuple[tuple[float, float], ...] = ()
    duration: float = 60.0
    plant: Delphin2Parameters | None = None
    depth_noise: float = 0.01
    pitch_noise_deg: float = 0.2
    seed: int = 0
    settle_band: float = 0.10
    offset_window: float = 20.0

    def __post_init__(self) -> None:
        positive_float(self.duration, "duration")
        positive_float(self.start_depth, "start_depth", allow_zero=True)
        positive_float(self.depth_setpoint, "depth_setpoint", allow_zero=True)
        if self.depth_setpoint == self.start_depth:
            raise ValidationError("depth_setpoint must differ from start_depth (a depth step)")
        positive_float(self.offset_window, "offset_window")
        times = [float(t) for t, _ in self.pitch_schedule]
        if times != sorted(times):
            raise ValidationError(f"pitch_schedule times must increase, got {times}")

    @property
    def steps(self) -> int:
        """Control periods in the test."""
        return round(self.duration / CONTROL_PERIOD)

    def setpoint(self, t: float) -> np.ndarray:
        """The set-point ``[Z, θ]`` (m, rad) at time ``t``."""
        pitch = 0.0
        for t_i, theta_i in self.pitch_schedule:
            if t + 1e-9 >= t_i:
                pitch = float(theta_i)
        return np.array([self.depth_setpoint, np.deg2rad(pitch)])

    def initial_input(self) -> np.ndarray:
        """Thrust at t = 0: the floor at the surface, the nominal hover trim below it."""
        if self.start_depth == 0.0:
            return np.asarray(ONBOARD_LIMITS.u_min, dtype=float).copy()
        return hover_trim(None, thruster_lag=True)[1]

    def initial_state(self) -> np.ndarray:
        """The plant's (and the NMPC's guessed) initial state."""
        return np.r_[self.start_depth, 0.0, 0.0, 0.0, self.initial_input()]

    def simulator(self) -> Simulator:
        """The nonlinear plant with thruster lag, surface and noisy sensors, at its start."""
        sim = tank_simulator(
            self.plant,
            depth_noise=self.depth_noise,
            pitch_noise_deg=self.pitch_noise_deg,
            seed=self.seed,
            u0=self.initial_input(),
        )
        sim.reset(self.initial_state())
        return sim


PAPER_TANK_TEST = TankTest()
"""The paper's tank test: from the surface to 1 m at 0° pitch, 60 s, σ = 1 cm and 0.2°."""


def pitch_manoeuvre(duration: float = 60.0) -> TankTest:
    """Depth 1 → 3 m with pitch demands +30°, −30°, then 0°, each for a third of the run.

    At ±30° the linear model's cos θ ≈ 1 overestimates the vertical thrust by 1/cos 30° − 1 =
    15 % (1 − cos 30° = 13.4 % of the thrust). A steady hover beyond +18.2° / −22.2° needs a
    thrust below the 0.7 N floor, so ±30° can only be approached while moving in heave: the
    constraints are active by design.
    """
    third = positive_float(duration, "duration") / 3.0
    return TankTest(
        name="pitch_pm30_1to3m",
        start_depth=1.0,
        depth_setpoint=3.0,
        pitch_schedule=((0.0, 30.0), (third, -30.0), (2 * third, 0.0)),
        duration=duration,
    )


def model_error_tests(base: TankTest = PAPER_TANK_TEST) -> list[TankTest]:
    """The tank test with the plant off the controllers' nominal model, from the start.

    Net buoyancy ±50 %, heave mass ±20 %, thruster time constant ×2 (the plant variations of the
    robustness scenarios), the nominal plant first.
    """
    p = Delphin2Parameters()
    cases = {
        "nominal": p,
        "buoyancy_-50pct": p.with_changes(B=0.5 * p.B),
        "buoyancy_+50pct": p.with_changes(B=1.5 * p.B),
        "mass_-20pct": p.with_changes(M=0.8 * p.M),
        "mass_+20pct": p.with_changes(M=1.2 * p.M),
        "thruster_lag_x2": p.with_changes(T_T=2.0 * p.T_T),
    }
    return [replace(base, name=name, plant=params) for name, params in cases.items()]


def _at_limit(res: ClosedLoopResult, tol: float = 1e-6) -> np.ndarray:
    lim = res.limits
    return (
        (res.u <= lim["u_min"] + tol)
        | (res.u >= lim["u_max"] - tol)
        | (res.du <= lim["du_min"] + tol)
        | (res.du >= lim["du_max"] - tol)
    )


def _round(value: float, digits: int) -> float | None:
    return None if not np.isfinite(value) else round(float(value), digits)


def run_tank_test(
    spec: ControllerSpec, test: TankTest = PAPER_TANK_TEST
) -> tuple[dict[str, Any], ClosedLoopResult]:
    """Run one controller through one tank test.

    Parameters
    ----------
    spec
        The controller.
    test
        The test (plant, start, set-points, sensors).

    Returns
    -------
    row, result
        The table row (metrics on the true depth and pitch) and the recorded time series.

    """
    ctrl = spec.build(u0=test.initial_input(), x0=test.initial_state())
    sim = test.simulator()
    res = run_closed_loop(ctrl, sim, test.setpoint, test.steps)
    z, theta = res.y_true[:, 0], res.y_true[:, 1]
    m = step_metrics(
        res.t, z, test.start_depth, test.depth_setpoint, band=test.settle_band
    )
    err = res.y_true - res.r
    tail = res.t >= res.t[-1] - test.offset_window + 1e-9
    at_limit = _at_limit(res)
    solved = sum(s == "solved" for s in res.statuses)
    row = {
        "test": test.name,
        "controller": spec.label,
        "kind": spec.kind,
        "solver": spec.solver if spec.kind == "nmpc" else "qp",
        "qp_backend": spec.qp_backend if spec.solver != "ipopt" or spec.kind == "linear" else "-",
        "Np": spec.Np,
        "du_weight": spec.r,
        "horizon_s": round(spec.horizon_s, 3),
        "overshoot_pct": round(m.overshoot_pct, 3),
        "settling_s": _round(m.settling_time, 2),
        "stable": m.stable,
        "final_depth_m": round(float(np.mean(z[-10:])), 4),
        "offset_m": round(float(np.mean(err[tail, 0])), 4),
        "depth_rms_m": round(float(np.sqrt(np.mean(err[:, 0] ** 2))), 4),
        "pitch_rms_deg": round(float(np.rad2deg(np.sqrt(np.mean(err[:, 1] ** 2)))), 3),
        "final_pitch_deg": round(float(np.rad2deg(np.mean(theta[-10:]))), 3),
        "max_abs_pitch_deg": round(float(np.rad2deg(np.max(np.abs(theta)))), 3),
        "at_limit_pct": round(100.0 * float(np.mean(np.any(at_limit, axis=1))), 2),
        "limit_violations": res.limit_violations(),
        "solved_pct": round(100.0 * solved / len(res.statuses), 2),
        "median_step_ms": round(1e3 * float(np.nanmedian(res.step_time)), 3),
        "p95_step_ms": round(1e3 * float(np.nanpercentile(res.step_time, 95)), 3),
    }
    return row, res


@dataclass(frozen=True)
class NMPCTankConfig:
    """Experiment 1: the paper's tank test, NMPC (RTI) against the study's linear MPC.

    ``cases`` are (Np, r) pairs run by both controllers at Nc = 8; ``linear_all_moves`` adds the
    linear MPC with its limits on all Nc moves (the NMPC's default), to separate the effect of the
    model from that of the constraint horizon. ``coarse_grid_dt`` adds, for each case, the NMPC
    with the same number of shooting intervals on a coarser grid (a longer horizon in seconds at
    the same problem size; None: not run).
    """

    cases: tuple[tuple[int, float], ...] = ((50, 1.25), (75, 1.25), (100, 3.8725), (100, 12.0))
    Nc: int = 8
    nmpc_solver: str = "rti"
    linear_all_moves: bool = True
    coarse_grid_dt: float | None = 0.2
    test: TankTest = PAPER_TANK_TEST
    figure_cases: tuple[tuple[int, float], ...] = ((50, 1.25), (100, 3.8725))

    def __post_init__(self) -> None:
        if not self.cases:
            raise ValidationError("cases must hold at least one (Np, r) pair")
        for n, r in self.cases:
            positive_int(n, "Np")
            positive_float(r, "r")
            if n < self.Nc:
                raise ValidationError(f"every Np must be ≥ Nc={self.Nc}, got Np={n}")
        one_of(self.nmpc_solver, "nmpc_solver", NMPC_SOLVERS)
        if self.coarse_grid_dt is not None:
            positive_float(self.coarse_grid_dt, "coarse_grid_dt")

    @classmethod
    def quick(cls) -> NMPCTankConfig:
        """One case (Np = 50, r = 1.25), 40 s, no all-move linear run: a smoke test."""
        quick_test = replace(PAPER_TANK_TEST, duration=40.0)
        return cls(
            cases=((50, 1.25),), linear_all_moves=False, test=quick_test,
            figure_cases=((50, 1.25),),
        )

    def specs(self) -> list[ControllerSpec]:
        """Every controller of the experiment, in run order."""
        out: list[ControllerSpec] = []
        for n, r in self.cases:
            out.append(ControllerSpec("linear", n, self.Nc, r, constrained_moves=1))
            if self.linear_all_moves:
                out.append(ControllerSpec("linear", n, self.Nc, r, constrained_moves=None))
            out.append(ControllerSpec("nmpc", n, self.Nc, r, solver=self.nmpc_solver))
            if self.coarse_grid_dt is not None:
                out.append(
                    ControllerSpec(
                        "nmpc", n, self.Nc, r, solver=self.nmpc_solver,
                        shooting_dt=self.coarse_grid_dt,
                    )
                )
        return out


@dataclass
class NMPCTankResult:
    """Rows of experiment 1, the runs of the figure cases ((Np, r) → label → run), the files."""

    rows: list[dict[str, Any]]
    figure_runs: dict[tuple[int, float], dict[str, ClosedLoopResult]]
    files: dict[str, Path] = field(default_factory=dict)


def run_tank_comparison(
    cfg: NMPCTankConfig | None = None,
    out_dir: str | Path | None = None,
    *,
    progress: bool = True,
) -> NMPCTankResult:
    """Run experiment 1; with ``out_dir``, write its table (CSV, JSON), goals and figure.

    Parameters
    ----------
    cfg
        What to run (default: :class:`NMPCTankConfig()`).
    out_dir
        Output folder (created), or None to write nothing.
    progress
        Show a tqdm progress bar.

    Returns
    -------
    NMPCTankResult
        The table rows, the figure-case runs and the written files.

    """
    from tqdm import tqdm

    cfg = cfg or NMPCTankConfig()
    rows: list[dict[str, Any]] = []
    figure_runs: dict[tuple[int, float], dict[str, ClosedLoopResult]] = {}
    specs = cfg.specs()
    for spec in tqdm(specs, desc="tank tests", unit="run", disable=not progress):
        row, res = run_tank_test(spec, cfg.test)
        rows.append(row)
        if (spec.Np, spec.r) in cfg.figure_cases and not (
            spec.kind == "linear" and spec.constrained_moves is None
        ):
            figure_runs.setdefault((spec.Np, spec.r), {})[spec.label] = res
    result = NMPCTankResult(rows, figure_runs)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        result.files = write_rows(rows, out, "tank_test", config=asdict(cfg))
        result.files["summary"] = out / "tank_test_goals.txt"
        result.files["summary"].write_text(goal_summary(rows) + "\n")
        for (n, r), runs in figure_runs.items():
            result.files[f"figure_Np{n}"] = plot_comparison(
                runs,
                out / f"tank_test_Np{n}_r{r:g}.png",
                title=(
                    f"Tank test 0 → {cfg.test.depth_setpoint:g} m, Np = {n}, R̄ = {r:g}·I: "
                    "linear MPC vs NMPC (nonlinear plant)"
                ),
            )
    return result


def write_rows(
    rows: Sequence[dict[str, Any]], out: Path, stem: str, *, config: Any = None
) -> dict[str, Path]:
    """Write ``<stem>.csv`` and ``<stem>.json`` (with ``config``) into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    csv_path, json_path = out / f"{stem}.csv", out / f"{stem}.json"
    with csv_path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    json_path.write_text(json.dumps({"config": config, "rows": list(rows)}, indent=2, default=str))
    return {"csv": csv_path, "json": json_path}


def format_rows(rows: Sequence[dict[str, Any]], cols: Sequence[str] | None = None) -> str:
    """A fixed-width text table of ``rows`` (default: the main columns)."""
    cols = cols or (
        "test",
        "controller",
        "overshoot_pct",
        "settling_s",
        "offset_m",
        "depth_rms_m",
        "pitch_rms_deg",
        "at_limit_pct",
        "limit_violations",
        "median_step_ms",
    )
    width = {c: max(len(c), *(len(str(r.get(c))) for r in rows)) for c in cols}
    head = "  ".join(f"{c:>{width[c]}}" for c in cols)
    lines = [head, "-" * len(head)]
    for row in rows:
        cells = ("-" if row.get(c) is None else str(row.get(c)) for c in cols)
        lines.append("  ".join(f"{v:>{width[c]}}" for v, c in zip(cells, cols, strict=True)))
    return "\n".join(lines)


def goal_summary(rows: Sequence[dict[str, Any]], max_overshoot_pct: float = 5.0) -> str:
    """Experiment 1's goals per (Np, r): NMPC overshoot ≤ 5 %, settling no slower than linear.

    Every NMPC row is set against the linear MPC (limits on the first move, as onboard) of the
    same (Np, r).
    """
    lines = [f"goal: NMPC overshoot ≤ {max_overshoot_pct:g} %, settling no slower than linear"]
    for n, w in sorted({(r["Np"], r["du_weight"]) for r in rows}):
        sel = [r for r in rows if (r["Np"], r["du_weight"]) == (n, w)]
        lin = next(
            (r for r in sel if r["kind"] == "linear" and "all-move" not in r["controller"]), None
        )
        if lin is None:
            continue
        for nm in (r for r in sel if r["kind"] == "nmpc"):
            os_ok = nm["overshoot_pct"] <= max_overshoot_pct
            ts_lin, ts_nm = lin["settling_s"], nm["settling_s"]
            ts_ok = ts_nm is not None and (ts_lin is None or ts_nm <= ts_lin)
            lines.append(
                f"  {nm['controller']}: overshoot {lin['overshoot_pct']:.2f} % (linear) → "
                f"{nm['overshoot_pct']:.2f} % [{'met' if os_ok else 'NOT met'}]; settling "
                f"{'-' if ts_lin is None else ts_lin} s → {'-' if ts_nm is None else ts_nm} s "
                f"[{'met' if ts_ok else 'NOT met'}]"
            )
    return "\n".join(lines)


def plot_comparison(
    runs: dict[str, ClosedLoopResult], path: str | Path, *, title: str = ""
) -> Path:
    """Depth, pitch and both thrusts of several closed-loop runs, with set-points and limits.

    Parameters
    ----------
    runs
        Label → run (same test).
    path
        Image file to write.
    title
        Figure title.

    Returns
    -------
    pathlib.Path
        The written file.

    """
    from mpc_casadi.sim.plotting import _pyplot

    plt = _pyplot()
    fig, axes = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    first = next(iter(runs.values()))
    styles = ["-", "-", "--", ":"]
    for i, (label, res) in enumerate(runs.items()):
        ls = styles[i % len(styles)]
        axes[0].plot(res.t, res.y_true[:, 0], ls, lw=1.4, label=label)
        axes[1].plot(res.t, np.rad2deg(res.y_true[:, 1]), ls, lw=1.4, label=label)
        for j, ax in enumerate(axes[2:]):
            ax.step(res.t, res.u[:, j], ls, where="post", lw=1.2, label=label)
    axes[0].plot(first.t, first.r[:, 0], "k--", lw=0.9, label="set-point")
    axes[1].plot(first.t, np.rad2deg(first.r[:, 1]), "k--", lw=0.9, label="set-point")
    axes[0].invert_yaxis()
    axes[0].set_ylabel("depth Z [m] (down)")
    axes[1].set_ylabel("pitch θ [deg]")
    lim = first.limits
    for j, (ax, name) in enumerate(zip(axes[2:], ("front T0", "rear T1"), strict=True)):
        for key in ("u_min", "u_max"):
            ax.axhline(lim[key][j], color="k", ls="--", lw=0.8)
        ax.plot([], [], "k--", lw=0.8, label="thrust limits")
        ax.set_ylabel(f"{name} demand [N]")
    axes[-1].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
