"""What a study sweeps: parameters, grid, random samples, scenario; cases with stable seeds."""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.delphin2.presets import CONTROL_PERIOD
from mpc_casadi.studies.factory import (
    COMPILE_MIN_CASES,
    CONTROLLER_STEPS,
    FactorySpecError,
    resolve_factory,
)
from mpc_casadi.studies.plant import PLANT_FIELDS, PLANT_SCALES

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib


class StudySpecError(ValidationError):
    """A study description (TOML or keyword arguments) is invalid; the message names the key."""


TUNING_PARAMETERS: dict[str, type] = {
    "Np": int,
    "Nc": int,
    "r": float,
    "r_T0": float,
    "r_T1": float,
    "q_depth": float,
    "q_pitch": float,
    "constrained_moves": int,
    "backend": str,
    "thruster_lag": bool,
    "linearisation": str,
}
"""Controller parameters. ``r`` is R̄ on both inputs, ``r_T0``/``r_T1`` override it per input
(front, rear thruster); ``q_depth``/``q_pitch`` are Q per output; ``constrained_moves = 0``
constrains all Nc moves; ``thruster_lag`` selects the 6-state controller model."""

PLANT_PARAMETERS: dict[str, type] = {k: float for k in PLANT_SCALES} | {
    f"plant.{f}": float for f in PLANT_FIELDS
}
"""Plant parameters: the scales of :data:`~mpc_casadi.studies.plant.PLANT_SCALES` and any
Delphin2 field as ``plant.<field>`` (an absolute value). The controller keeps the nominal model."""

SENSOR_PARAMETERS: dict[str, type] = {
    "depth_noise": float,
    "pitch_noise_deg": float,
    "depth_offset": float,
    "seed": int,
}
"""Sensor noise (standard deviations, m and deg), depth offset (m) and the replicate ``seed``."""

SCENARIO_PARAMETERS: dict[str, type] = {"target_depth": float}
"""Depth of the single step when the scenario gives no set-point sequence (m)."""

PARAMETERS: dict[str, type] = (
    TUNING_PARAMETERS | PLANT_PARAMETERS | SENSOR_PARAMETERS | SCENARIO_PARAMETERS
)

DELPHIN2_CONTROLLER_KEYS = tuple(TUNING_PARAMETERS)
"""The parameters that change the Delphin2 controller (cases sharing them share it)."""

PRESETS: dict[str, dict[str, Any]] = {
    "onboard": {"Np": 100, "Nc": 8, "r": 12.0, "thruster_lag": False},
    "paper": {"Np": 50, "Nc": 8, "r": 1.25, "thruster_lag": True},
}
"""Base tunings: the controller as flown (Np = 100, R̄ = 12) and the paper's Fig. 2 one."""

DEFAULTS: dict[str, Any] = {
    "Nc": 8,
    "q_depth": 1.0,
    "q_pitch": 1.0,
    "constrained_moves": 1,
    "backend": "hildreth",
    "linearisation": "paper",
    "buoyancy_scale": 1.0,
    "mass_scale": 1.0,
    "drag_scale": 1.0,
    "lag_scale": 1.0,
    "depth_noise": 0.01,
    "pitch_noise_deg": 0.2,
    "depth_offset": 0.0,
    "seed": 0,
    "target_depth": 1.0,
}

DISTRIBUTIONS = ("uniform", "loguniform", "choice", "randint")
SAMPLINGS = ("random", "lhs")
"""How ``[random]`` parameters are drawn: independent pseudo-random draws or a Latin hypercube
(``scipy.stats.qmc.LatinHypercube``: every parameter's range cut into ``samples`` strata, one
draw in each)."""

NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}")
"""A study name: a plain file name (letters, digits, ``_``, ``.``, ``-``), never a path."""
PLANT_STEP_CHOICES = ("fused", "c", "integrator")


def _kind(key: str, where: str, factory: Any = None) -> type | None:
    """Declared type of parameter ``key`` (``None``: any scalar); StudySpecError if unknown."""
    if factory is None:
        kind = PARAMETERS.get(key)
        if kind is None:
            raise StudySpecError(
                f"{where}: unknown parameter {key!r} (known: {sorted(PARAMETERS)})"
            )
        return kind
    try:
        return factory.kind(key) if hasattr(factory, "kind") else None
    except FactorySpecError as exc:
        raise StudySpecError(f"{where}: {exc}") from None


def _coerce(key: str, value: Any, where: str, factory: Any = None) -> Any:
    """``value`` as the type of parameter ``key``; StudySpecError naming ``where`` otherwise."""
    kind = _kind(key, where, factory)
    if kind is None:  # a factory without declared types: any finite scalar
        if not isinstance(value, (bool, int, float, str)):
            raise StudySpecError(f"{where}: {key} must be a number, bool or string, got {value!r}")
        if isinstance(value, float) and not math.isfinite(value):
            raise StudySpecError(f"{where}: {key} must be finite, got {value!r}")
        return value
    ok = (
        (kind is bool and isinstance(value, bool))
        or (kind is int and isinstance(value, int) and not isinstance(value, bool))
        or (kind is float and isinstance(value, (int, float)) and not isinstance(value, bool))
        or (kind is str and isinstance(value, str))
    )
    if not ok:
        raise StudySpecError(f"{where}: {key} must be {kind.__name__}, got {value!r}")
    if kind is float:
        value = float(value)
        if not math.isfinite(value):
            raise StudySpecError(f"{where}: {key} must be finite, got {value!r}")
    return value


@dataclass(frozen=True)
class Distribution:
    """A random parameter drawn per sample.

    ``uniform``/``loguniform`` on [low, high], ``randint`` on [low, high] (inclusive) or
    ``choice`` among ``values``.
    """

    key: str
    dist: str
    low: float = 0.0
    high: float = 0.0
    values: tuple[Any, ...] = ()

    @classmethod
    def parse(cls, key: str, spec: Any, factory: Any = None) -> Distribution:
        """Build from a TOML table such as ``{dist = "loguniform", low = 1, high = 40}``."""
        where = f"random.{key}"
        kind = _kind(key, where, factory)
        if not isinstance(spec, Mapping):
            raise StudySpecError(f"{where} must be a table with 'dist', got {spec!r}")
        extra = set(spec) - {"dist", "low", "high", "values"}
        if extra:
            raise StudySpecError(f"{where}: unknown field(s) {sorted(extra)}")
        dist = spec.get("dist")
        if dist not in DISTRIBUTIONS:
            raise StudySpecError(f"{where}.dist must be one of {DISTRIBUTIONS}, got {dist!r}")
        if dist == "choice":
            values = spec.get("values")
            if not isinstance(values, list) or not values:
                raise StudySpecError(f"{where}.values must be a non-empty list, got {values!r}")
            return cls(key, dist, values=tuple(_coerce(key, v, where, factory) for v in values))
        for bound in ("low", "high"):
            if not isinstance(spec.get(bound), (int, float)) or isinstance(spec.get(bound), bool):
                raise StudySpecError(f"{where}.{bound} must be a number, got {spec.get(bound)!r}")
        low, high = float(spec["low"]), float(spec["high"])
        if not (math.isfinite(low) and math.isfinite(high)):
            raise StudySpecError(f"{where}: low and high must be finite, got {low!r}, {high!r}")
        if not low <= high:
            raise StudySpecError(f"{where}: low must be ≤ high, got {low!r} > {high!r}")
        if dist == "loguniform" and low <= 0:
            raise StudySpecError(f"{where}.low must be > 0 for loguniform, got {low!r}")
        if dist == "randint" and kind not in (int, None):
            raise StudySpecError(f"{where}: randint needs an integer parameter, not {key}")
        if dist in ("uniform", "loguniform") and kind not in (float, None):
            raise StudySpecError(f"{where}: {dist} needs a float parameter, not {key}")
        return cls(key, dist, low, high)

    def from_unit(self, q: float) -> Any:
        """The value at quantile ``q`` in [0, 1) (for Latin-hypercube samples)."""
        if self.dist == "choice":
            return self.values[min(int(q * len(self.values)), len(self.values) - 1)]
        if self.dist == "randint":
            n = int(self.high) - int(self.low) + 1
            return int(self.low) + min(int(q * n), n - 1)
        if self.dist == "loguniform":
            return float(np.exp(np.log(self.low) + q * (np.log(self.high) - np.log(self.low))))
        return float(self.low + q * (self.high - self.low))

    def draw(self, rng: np.random.Generator) -> Any:
        """One sample."""
        if self.dist == "choice":
            return self.values[int(rng.integers(len(self.values)))]
        if self.dist == "randint":
            return int(rng.integers(int(self.low), int(self.high) + 1))
        if self.dist == "loguniform":
            return float(np.exp(rng.uniform(np.log(self.low), np.log(self.high))))
        return float(rng.uniform(self.low, self.high))


@dataclass(frozen=True)
class Scenario:
    """Duration (s) and set-point sequence ``((t, depth_m, pitch_deg), ...)``.

    An empty sequence is one step to the case's ``target_depth`` at 0° from t = 0.
    """

    duration: float = 60.0
    setpoints: tuple[tuple[float, ...], ...] = ()

    def __post_init__(self) -> None:
        d = self.duration
        if not isinstance(d, (int, float)) or isinstance(d, bool) or not math.isfinite(d) or d <= 0:
            raise StudySpecError(f"scenario.duration must be a finite number > 0, got {d!r}")
        for i, sp in enumerate(self.setpoints):
            if not all(math.isfinite(v) for v in sp):
                raise StudySpecError(f"scenario.setpoints[{i}] must be finite, got {list(sp)!r}")

    @classmethod
    def parse(cls, spec: Mapping[str, Any]) -> Scenario:
        """Build from the ``[scenario]`` table."""
        extra = set(spec) - {"duration", "setpoints"}
        if extra:
            raise StudySpecError(f"scenario: unknown key(s) {sorted(extra)}")
        duration = spec.get("duration", 60.0)
        if (
            not isinstance(duration, (int, float))
            or isinstance(duration, bool)
            or not math.isfinite(duration)
            or duration <= 0
        ):
            raise StudySpecError(
                f"scenario.duration must be a finite number > 0, got {duration!r}"
            )
        raw = spec.get("setpoints", [])
        if not isinstance(raw, list):
            raise StudySpecError(
                f"scenario.setpoints must be a list of [t, depth, pitch], got {raw!r}"
            )
        pts = []
        for i, sp in enumerate(raw):
            if (
                not isinstance(sp, list)
                or len(sp) < 2
                or (pts and len(sp) != len(pts[0]))
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in sp)
            ):
                raise StudySpecError(
                    f"scenario.setpoints[{i}] must be [t_s, r_1, ...] numbers (Delphin2: "
                    f"[t_s, depth_m, pitch_deg]), all rows of one length, got {sp!r}"
                )
            pts.append(tuple(float(v) for v in sp))
        times = [p[0] for p in pts]
        if pts and (times[0] != 0.0 or times != sorted(set(times)) or times[-1] >= duration):
            raise StudySpecError(
                "scenario.setpoints times must start at 0, increase and stay below the duration, "
                f"got {times}"
            )
        return cls(float(duration), tuple(pts))

    def sequence(self, target_depth: float) -> tuple[tuple[float, ...], ...]:
        """The set-point sequence of a case."""
        return self.setpoints or ((0.0, target_depth, 0.0),)


ID_EXCLUDED_SETTINGS = ("controller_step", "compile_keys", "factory")
"""Settings that do not change a case's identity: how the controller steps (the compiled step
gives the same numbers to rounding) and the factory object (its name is part of the id)."""


def id_settings(settings: Mapping[str, Any]) -> dict[str, Any]:
    """The part of a study's run settings that identifies a case."""
    return {k: v for k, v in settings.items() if k not in ID_EXCLUDED_SETTINGS}


def case_id(params: Mapping[str, Any]) -> str:
    """Stable identifier of a case: SHA-256 of its parameters as canonical JSON (16 hex).

    A ``"_settings"`` entry is reduced to :func:`id_settings`.
    """
    params = dict(params)
    if isinstance(params.get("_settings"), Mapping):
        params["_settings"] = id_settings(params["_settings"])
    text = json.dumps(params, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def case_seed(params: Mapping[str, Any]) -> int:
    """The noise seed of a case, derived from its parameters (the same on every machine)."""
    text = json.dumps(dict(params), sort_keys=True, separators=(",", ":"))
    return int(hashlib.sha256(("seed:" + text).encode()).hexdigest()[:8], 16)


@dataclass(frozen=True)
class Study:
    """A parameter study: cases built by a factory, swept over grids and samples.

    Parameters
    ----------
    name
        Study name (used in file names; a plain file name, never a path).
    factory
        What builds each case's controller and plant: ``None`` or ``"delphin2"`` for the
        Delphin2 tank test (with ``preset``), a ``"module:function"`` reference, or a
        :class:`~mpc_casadi.studies.factory.CaseFactory` / function object (see
        :mod:`mpc_casadi.studies.factory`).
    preset
        Delphin2 only: base tuning ``"onboard"`` (default) or ``"paper"`` (see :data:`PRESETS`).
    fixed
        Parameters held at one value (override the factory's defaults / the preset).
    points
        Explicit parameter sets (TOML ``[[points]]``), each combined with every grid point
        (e.g. candidate tunings that passed a screen).
    grid
        Parameters and their lists of values; every combination is a case.
    random
        Sampled parameters (:class:`Distribution` or TOML-style tables).
    samples
        Samples per grid point (0: no sampled part).
    seed
        Seed of the samples (the noise seed of each case comes from its parameters).
    sampling
        ``"random"`` (independent draws) or ``"lhs"`` (a Latin hypercube of ``samples``
        points per grid point, :class:`scipy.stats.qmc.LatinHypercube`).
    scenario
        Duration and set-point sequence (factories: rows ``[t, r_1, ..., r_ny]``).
    plant_step
        Delphin2 only: how the plant is stepped on the workers (:data:`PLANT_STEP_CHOICES`).
    poles
        Delphin2 only: also record the unconstrained closed-loop spectral radius of each case.
    controller_step
        :data:`~mpc_casadi.studies.factory.CONTROLLER_STEPS`: ``"auto"`` (default) uses the
        compiled C step for controllers that support it and that enough cases share.

    """

    name: str = "study"
    preset: str | None = None
    fixed: Mapping[str, Any] = field(default_factory=dict)
    points: Sequence[Mapping[str, Any]] = ()
    grid: Mapping[str, Sequence[Any]] = field(default_factory=dict)
    random: Mapping[str, Any] = field(default_factory=dict)
    samples: int = 0
    seed: int = 0
    scenario: Scenario = field(default_factory=Scenario)
    plant_step: str = "fused"
    poles: bool = False
    factory: Any = None
    sampling: str = "random"
    controller_step: str = "auto"

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not NAME_PATTERN.fullmatch(self.name) or (
            ".." in self.name
        ):
            raise StudySpecError(
                "study.name must be a plain file name (letters, digits, '_', '.', '-'; no path, "
                f"at most 100 characters), got {self.name!r}"
            )
        fac = None if self.factory in (None, "delphin2") else self.factory
        if fac is None:
            if self.preset is None:
                object.__setattr__(self, "preset", "onboard")
            if self.preset not in PRESETS:
                raise StudySpecError(
                    f"study.preset must be one of {sorted(PRESETS)}, got {self.preset!r}"
                )
            resolved, dt = None, CONTROL_PERIOD
        else:
            if self.preset is not None:
                raise StudySpecError(
                    f"study.preset is for the Delphin2 factory only, got {self.preset!r} with "
                    f"factory {fac!r}"
                )
            try:
                resolved = resolve_factory(fac)
            except FactorySpecError as exc:
                raise StudySpecError(str(exc)) from None
            dt = float(resolved.dt)
        object.__setattr__(self, "_factory", resolved)
        if self.plant_step not in PLANT_STEP_CHOICES:
            raise StudySpecError(
                f"study.plant_step must be one of {PLANT_STEP_CHOICES}, got {self.plant_step!r}"
            )
        if self.sampling not in SAMPLINGS:
            raise StudySpecError(
                f"study.sampling must be one of {SAMPLINGS}, got {self.sampling!r}"
            )
        if self.controller_step not in CONTROLLER_STEPS:
            raise StudySpecError(
                f"study.controller_step must be one of {CONTROLLER_STEPS}, "
                f"got {self.controller_step!r}"
            )
        for key, where in (("samples", "study.samples"), ("seed", "study.seed")):
            v = getattr(self, key)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise StudySpecError(f"{where} must be an integer ≥ 0, got {v!r}")
        if not isinstance(self.poles, bool):
            raise StudySpecError(f"study.poles must be true or false, got {self.poles!r}")
        if isinstance(self.scenario, Mapping):
            object.__setattr__(self, "scenario", Scenario.parse(self.scenario))
        if not isinstance(self.scenario, Scenario):
            raise StudySpecError(f"study.scenario must be a Scenario, got {self.scenario!r}")
        if self.scenario.duration < dt:
            raise StudySpecError(
                f"scenario.duration must be at least one control period ({dt:g} s), "
                f"got {self.scenario.duration!r}"
            )
        for i, sp in enumerate(self.scenario.setpoints):
            if fac is None and len(sp) != 3:
                raise StudySpecError(
                    f"scenario.setpoints[{i}] must be [t_s, depth_m, pitch_deg], got {list(sp)}"
                )
        if fac is not None and not self.scenario.setpoints:
            raise StudySpecError(
                "scenario.setpoints: a factory study needs set-points [[t_s, r_1, ...], ...]"
            )
        fixed = {k: _coerce(k, v, "fixed", resolved) for k, v in dict(self.fixed).items()}
        grid: dict[str, tuple[Any, ...]] = {}
        for k, values in dict(self.grid).items():
            if not isinstance(values, (list, tuple)) or not values:
                raise StudySpecError(f"grid.{k} must be a non-empty list, got {values!r}")
            grid[k] = tuple(_coerce(k, v, f"grid.{k}", resolved) for v in values)
        if not isinstance(self.points, (list, tuple)):
            raise StudySpecError(f"points must be a list of tables, got {self.points!r}")
        pts = []
        for i, pt in enumerate(self.points):
            if not isinstance(pt, Mapping) or not pt:
                raise StudySpecError(f"points[{i}] must be a non-empty table, got {pt!r}")
            pts.append({k: _coerce(k, v, f"points[{i}]", resolved) for k, v in pt.items()})
            clash = sorted((set(pt) & set(fixed)) | (set(pt) & set(grid)))
            if clash:
                raise StudySpecError(f"points[{i}] and fixed/grid both set {clash[0]!r}")
        object.__setattr__(self, "points", tuple(pts))
        rand = {
            k: v if isinstance(v, Distribution) else Distribution.parse(k, v, resolved)
            for k, v in dict(self.random).items()
        }
        for a, b, na, nb in ((fixed, grid, "fixed", "grid"), (fixed, rand, "fixed", "random"),
                             (grid, rand, "grid", "random")):
            both = sorted(set(a) & set(b))
            if both:
                raise StudySpecError(f"{na} and {nb} both set {both[0]!r}")
        if rand and self.samples == 0:
            raise StudySpecError("study.samples must be ≥ 1 when [random] parameters are given")
        object.__setattr__(self, "fixed", fixed)
        object.__setattr__(self, "grid", grid)
        object.__setattr__(self, "random", rand)

    # -- construction ----------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Study:
        """Build from the parsed TOML document (tables study, scenario, fixed, grid, random)."""
        extra = set(data) - {"study", "scenario", "fixed", "points", "grid", "random"}
        if extra:
            raise StudySpecError(f"unknown table(s) {sorted(extra)}")
        head = dict(data.get("study", {}))
        allowed = {
            "name", "preset", "samples", "seed", "plant_step", "poles", "factory", "sampling",
            "controller_step",
        }
        bad = set(head) - allowed
        if bad:
            raise StudySpecError(f"study: unknown key(s) {sorted(bad)} (known: {sorted(allowed)})")
        for table in ("scenario", "fixed", "grid", "random"):
            if not isinstance(data.get(table, {}), Mapping):
                raise StudySpecError(f"[{table}] must be a table")
        return cls(
            **head,
            scenario=Scenario.parse(data.get("scenario", {})),
            fixed=data.get("fixed", {}),
            points=data.get("points", []),
            grid=data.get("grid", {}),
            random=data.get("random", {}),
        )

    @classmethod
    def from_toml(cls, path: str | Path) -> Study:
        """Read a study from a TOML file.

        Raises
        ------
        StudySpecError
            If the file is missing, is not valid TOML, or describes an invalid study.

        """
        p = Path(path)
        try:
            text = p.read_text()
        except OSError as exc:
            raise StudySpecError(f"cannot read study file {str(p)!r}: {exc.strerror}") from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise StudySpecError(f"{p.name}: invalid TOML: {' '.join(str(exc).split())}") from None
        if not data:
            raise StudySpecError(f"{p.name}: empty study file (it needs at least a [study] table)")
        return cls.from_dict(data)

    # -- cases -----------------------------------------------------------------------------
    @property
    def case_factory(self) -> Any:
        """The resolved factory (``None`` for the Delphin2 tank test)."""
        return self._factory  # type: ignore[attr-defined]

    @property
    def dt(self) -> float:
        """Control period of the cases (s)."""
        return CONTROL_PERIOD if self.case_factory is None else float(self.case_factory.dt)

    def base(self) -> dict[str, Any]:
        """Default parameters (Delphin2: defaults, then the preset), then ``fixed``."""
        if self.case_factory is None:
            return DEFAULTS | PRESETS[self.preset] | {"seed": self.seed} | dict(self.fixed)
        return dict(getattr(self.case_factory, "defaults", {})) | dict(self.fixed)

    def _draws(self, rng: np.random.Generator) -> list[dict[str, Any]]:
        if not self.random:
            return [{}]
        if self.sampling == "lhs":
            from scipy.stats import qmc

            unit = qmc.LatinHypercube(d=len(self.random), seed=rng).random(self.samples)
            return [
                {k: d.from_unit(float(q)) for (k, d), q in zip(self.random.items(), row,
                                                               strict=True)}
                for row in unit
            ]
        return [{k: d.draw(rng) for k, d in self.random.items()} for _ in range(self.samples)]

    def cases(self) -> list[dict[str, Any]]:
        """Every case as a parameter dictionary (points × grid × random draws), stable order."""
        base = self.base()
        keys = list(self.grid)
        combos = itertools.product(*self.grid.values())
        grid_points = [dict(zip(keys, combo, strict=True)) for combo in combos]
        rng = np.random.default_rng(self.seed)
        out = []
        for explicit in self.points or ({},):
            for point in grid_points:
                for draw in self._draws(rng):
                    out.append(base | explicit | point | draw)
        return out

    def swept(self) -> list[str]:
        """Names of the parameters that vary between cases."""
        keys = {k for p in self.points for k in p}
        return sorted(keys) + list(self.grid) + list(self.random)

    def controller_key(self, params: Mapping[str, Any]) -> tuple[Any, ...] | None:
        """The parameters of a case that change its controller (``None``: not known)."""
        fac = self.case_factory
        if fac is None:
            return tuple(params.get(k) for k in DELPHIN2_CONTROLLER_KEYS)
        return fac.controller_key(params) if hasattr(fac, "controller_key") else None

    def compile_keys(self, cases: Sequence[Mapping[str, Any]] | None = None) -> tuple[Any, ...]:
        """Controller keys shared by at least ``COMPILE_MIN_CASES`` cases (auto compiles them)."""
        counts: dict[Any, int] = {}
        for p in self.cases() if cases is None else cases:
            key = self.controller_key(p)
            if key is not None:
                counts[key] = counts.get(key, 0) + 1
        return tuple(k for k, n in counts.items() if n >= COMPILE_MIN_CASES)

    def settings(self) -> dict[str, Any]:
        """Case-independent run settings passed to the workers with every case."""
        out: dict[str, Any] = {
            "duration": self.scenario.duration,
            "setpoints": [list(p) for p in self.scenario.setpoints],
            "plant_step": self.plant_step,
            "poles": self.poles,
            "controller_step": self.controller_step,
        }
        if self.case_factory is not None:
            ref = self.factory
            out["factory"] = ref
            out["factory_name"] = ref if isinstance(ref, str) else getattr(
                self.case_factory, "name", type(ref).__name__
            )
        return out
