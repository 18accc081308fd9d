"""Automatic tuning with optuna: weights, horizons, estimators against a spec over a plant set."""

from __future__ import annotations

import itertools
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from mpc_casadi.studies.runner import run_case
from mpc_casadi.studies.spec import Distribution, Scenario, Study, StudySpecError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

OBJECTIVES: dict[str, str] = {
    "overshoot_pct": "worst overshoot over the plant set [% of step]",
    "settling_s": "worst settling time to ±10 % over the plant set [s]",
    "at_limit_pct": "worst share of samples at a thrust limit [%]",
    "step_us": "median controller step [µs]",
    "iae": "worst integral of |error| [m·s]",
}
"""What a tuning can minimise (each the worst case over the plant set, except the step time,
the median over the set); a run that never settles scores the scenario's duration plus the
duration times its final error in band widths (at most 5)."""

SAMPLERS = ("tpe", "nsga2", "random")

CONSTRAINT_NAMES = ("overshoot", "settling", "at_limit", "step_time")
"""The spec's bounds as optuna constraints (value − bound; ≤ 0 is met)."""


@dataclass(frozen=True)
class TuneSpec:
    """An automatic tuning: search space, plant set, specification and objectives.

    Parameters
    ----------
    name
        Tuning name (the optuna study name, a plain file name).
    factory, preset
        As for :class:`~mpc_casadi.studies.Study` (default: the Delphin2 linear presets).
    search
        Tuned parameters: :class:`~mpc_casadi.studies.Distribution` or TOML-style tables
        (``uniform``/``loguniform``/``randint``/``choice``).
    fixed
        Parameters held at one value.
    plant_grid
        Plant parameters and their values; every combination is one plant of the set
        (empty: the nominal plant only).
    plants
        Extra explicit plants (tables of parameters), e.g. the nominal one.
    scenario
        Duration and set-points of every evaluation.
    objectives
        Minimised, from :data:`OBJECTIVES`; two or more give a Pareto front.
    max_overshoot_pct, max_settling_s, max_at_limit_pct, max_step_us
        The specification every plant must meet (``inf``: no bound); a trial that meets it
        is *feasible* (optuna constraints).
    trials
        Trials to run in total (a resumed tuning runs only the missing ones).
    seed, sampler
        Sampler seed and kind (:data:`SAMPLERS`).

    """

    name: str = "tuning"
    factory: Any = None
    preset: str | None = None
    search: Mapping[str, Any] = field(default_factory=dict)
    fixed: Mapping[str, Any] = field(default_factory=dict)
    plant_grid: Mapping[str, Sequence[Any]] = field(default_factory=dict)
    plants: Sequence[Mapping[str, Any]] = ()
    scenario: Scenario | Mapping[str, Any] = field(default_factory=Scenario)
    objectives: tuple[str, ...] = ("overshoot_pct", "settling_s")
    max_overshoot_pct: float = 5.0
    max_settling_s: float = 10.0
    max_at_limit_pct: float = math.inf
    max_step_us: float = math.inf
    trials: int = 40
    seed: int = 0
    sampler: str = "tpe"

    def __post_init__(self) -> None:
        if not self.search:
            raise StudySpecError("tune.search must name at least one tuned parameter")
        objectives = tuple(self.objectives)
        bad = [o for o in objectives if o not in OBJECTIVES]
        if bad or not objectives:
            raise StudySpecError(
                f"tune.objectives must be a non-empty list of {sorted(OBJECTIVES)}, got "
                f"{list(objectives)!r}"
            )
        object.__setattr__(self, "objectives", objectives)
        if self.sampler not in SAMPLERS:
            raise StudySpecError(f"tune.sampler must be one of {SAMPLERS}, got {self.sampler!r}")
        for key in ("trials", "seed"):
            v = getattr(self, key)
            if not isinstance(v, int) or isinstance(v, bool) or v < (1 if key == "trials" else 0):
                raise StudySpecError(f"tune.{key} must be an integer ≥ 1, got {v!r}")
        for key in ("max_overshoot_pct", "max_settling_s", "max_at_limit_pct", "max_step_us"):
            v = getattr(self, key)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or math.isnan(v) or v < 0:
                raise StudySpecError(f"spec.{key} must be a number ≥ 0 (inf: none), got {v!r}")
        both = sorted(set(self.search) & (set(self.fixed) | set(self.plant_grid)))
        if both:
            raise StudySpecError(f"search and fixed/plant_grid both set {both[0]!r}")
        # validate everything (names, types, ranges, scenario) through the study's own checks
        probe = self.study({})
        search = {
            k: v if isinstance(v, Distribution) else Distribution.parse(k, v, probe.case_factory)
            for k, v in dict(self.search).items()
        }
        object.__setattr__(self, "search", search)
        object.__setattr__(self, "scenario", probe.scenario)
        object.__setattr__(self, "_probe", probe)

    # -- construction ----------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TuneSpec:
        """Build from the parsed TOML (tune, spec, scenario, fixed, search, plant_grid, plants)."""
        extra = set(data) - {"tune", "spec", "scenario", "fixed", "search", "plant_grid",
                             "plants"}
        if extra:
            raise StudySpecError(f"unknown table(s) {sorted(extra)}")
        head = dict(data.get("tune", {}))
        allowed = {"name", "factory", "preset", "objectives", "trials", "seed", "sampler"}
        bad = set(head) - allowed
        if bad:
            raise StudySpecError(f"tune: unknown key(s) {sorted(bad)} (known: {sorted(allowed)})")
        spec = dict(data.get("spec", {}))
        keys = {"max_overshoot_pct", "max_settling_s", "max_at_limit_pct", "max_step_us"}
        if set(spec) - keys:
            raise StudySpecError(f"spec: unknown key(s) {sorted(set(spec) - keys)}")
        if "objectives" in head:
            head["objectives"] = tuple(head["objectives"])
        return cls(
            **head, **spec,
            scenario=data.get("scenario", {}),
            fixed=data.get("fixed", {}),
            search=data.get("search", {}),
            plant_grid=data.get("plant_grid", {}),
            plants=data.get("plants", []),
        )

    @classmethod
    def from_toml(cls, path: str | Path) -> TuneSpec:
        """Read a tuning from a TOML file (typed one-line errors)."""
        p = Path(path)
        try:
            text = p.read_text()
        except OSError as exc:
            raise StudySpecError(f"cannot read tuning file {str(p)!r}: {exc.strerror}") from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise StudySpecError(f"{p.name}: invalid TOML: {' '.join(str(exc).split())}") from None
        if not data:
            raise StudySpecError(f"{p.name}: empty tuning file (it needs [tune] and [search])")
        return cls.from_dict(data)

    def study(self, params: Mapping[str, Any]) -> Study:
        """The study that evaluates one tuning: ``params`` on every plant of the set."""
        points = [dict(p) for p in self.plants]
        if self.plant_grid and points:
            # explicit plants and the grid are alternatives: give both as points
            keys = list(self.plant_grid)
            points += [dict(zip(keys, c, strict=True))
                       for c in itertools.product(*self.plant_grid.values())]
            grid: Mapping[str, Any] = {}
        else:
            grid = self.plant_grid
        return Study(
            name=self.name, factory=self.factory, preset=self.preset,
            fixed=dict(self.fixed) | dict(params), points=points, grid=grid,
            scenario=self.scenario, controller_step="python",
        )

    def plant_count(self) -> int:
        """Number of plants each trial is evaluated on."""
        return len(self._probe.cases())  # type: ignore[attr-defined]


def _score(rows: list[dict[str, Any]], spec: TuneSpec) -> tuple[dict[str, float], list[float]]:
    """Objective values and constraint values (≤ 0 is met) of one trial's rows."""
    duration = spec.scenario.duration
    failed = [r for r in rows if r.get("error")]
    if failed:
        bad = {o: 1e6 for o in spec.objectives}
        return bad, [1e6] * 4

    def col(name: str, nan_as: float) -> np.ndarray:
        v = np.array([float(r.get(name, math.nan)) for r in rows])
        return np.where(np.isfinite(v), v, nan_as)

    step_col = "median_step_us"
    # a run that never settles scores the duration plus the duration times its final error in
    # band widths (at most 5): the search still sees which unsettled runs are closer
    target = spec.scenario.setpoints[0][1] if spec.scenario.setpoints else 1.0
    step = abs(target) or 1.0
    final_col = "final_depth_m" if "final_depth_m" in rows[0] else "final_y"
    final = col(final_col, math.inf)
    unsettled = duration * (1.0 + np.minimum(5.0, np.abs(final - target) / (0.1 * step)))
    settling = np.array([float(r.get("settling_s", math.nan)) for r in rows])
    settling = np.where(np.isfinite(settling), settling, unsettled)
    values = {
        "overshoot_pct": float(np.max(col("overshoot_pct", 1e3))),
        "settling_s": float(np.max(settling)),
        "at_limit_pct": float(np.max(col("at_limit_pct", 0.0))),
        "step_us": float(np.median(col(step_col, 0.0))),
        "iae": float(np.max(col("iae", math.inf))) if "iae" in rows[0] else math.nan,
    }
    if "iae" not in rows[0]:  # the Delphin2 rows have no IAE column
        values["iae"] = math.nan

    def excess(v: float, bound: float) -> float:
        return v - bound if math.isfinite(bound) else -1.0

    constraints = [
        excess(values["overshoot_pct"], spec.max_overshoot_pct),
        excess(values["settling_s"], spec.max_settling_s),
        excess(values["at_limit_pct"], spec.max_at_limit_pct),
        excess(values["step_us"], spec.max_step_us),
    ]
    return values, constraints


def _constraints(trial: Any) -> Sequence[float]:
    return trial.user_attrs.get("constraints", [1e6] * 4)


def _sampler(spec: TuneSpec) -> Any:
    import optuna

    # optuna ≥ 5 reads the constraints set on each trial (Trial.set_constraint); older
    # versions need the constraints function
    cons = {} if hasattr(optuna.trial.Trial, "set_constraint") else {
        "constraints_func": _constraints
    }
    if spec.sampler == "random":
        return optuna.samplers.RandomSampler(seed=spec.seed)
    if spec.sampler == "nsga2":
        return optuna.samplers.NSGAIISampler(seed=spec.seed, **cons)
    return optuna.samplers.TPESampler(
        seed=spec.seed, multivariate=True, n_startup_trials=min(10, max(2, spec.trials // 4)),
        **cons,
    )


def _suggest(trial: Any, key: str, d: Distribution) -> Any:
    if d.dist == "choice":
        return trial.suggest_categorical(key, list(d.values))
    if d.dist == "randint":
        return trial.suggest_int(key, int(d.low), int(d.high))
    return trial.suggest_float(key, d.low, d.high, log=d.dist == "loguniform")


def storage_for(out: Path) -> Any:
    """The optuna journal storage beside the tuning's Parquet (``out/optuna.journal``)."""
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    out.mkdir(parents=True, exist_ok=True)
    return JournalStorage(JournalFileBackend(str(out / "optuna.journal")))


def _objective(spec: TuneSpec, out: Path) -> Any:
    from mpc_casadi.studies.store import ResultStore, parameter_types, result_schema

    def objective(trial: Any) -> tuple[float, ...]:
        params = {k: _suggest(trial, k, d) for k, d in spec.search.items()}
        study = spec.study(params)
        settings = study.settings()
        t0 = time.process_time()
        rows = [run_case(p, settings) for p in study.cases()]
        values, cons = _score(rows, spec)
        trial.set_user_attr("constraints", cons)
        if hasattr(trial, "set_constraint"):  # optuna ≥ 5: the samplers read it from the trial
            for name, value in zip(CONSTRAINT_NAMES, cons, strict=True):
                trial.set_constraint(name, value)
        trial.set_user_attr("cpu_s", time.process_time() - t0)
        for k, v in values.items():
            trial.set_user_attr(f"worst_{k}", v)
        for r in rows:
            r["trial"] = trial.number
        fac = study.case_factory
        n_seg = max(1, len(study.scenario.setpoints))
        from mpc_casadi.studies.runner import result_columns

        metrics = result_columns(n_seg) if fac is None else fac.metric_columns(n_seg)
        cases = study.cases()
        keys = set().union(*(c.keys() for c in cases))
        types = parameter_types([{k: r[k] for k in keys if k in r} for r in rows])
        schema = result_schema(types | {"trial": int}, metrics)
        ResultStore(out / f"trial_rows_{_schema_tag(schema)}", schema).write(rows)
        return tuple(values[o] for o in spec.objectives)

    return objective


def _schema_tag(schema: Any) -> str:
    import hashlib

    return hashlib.sha256(str(schema).encode()).hexdigest()[:8]


@dataclass
class TuningResult:
    """The trials of a tuning, their Pareto front and the best tunings.

    ``table`` (also :meth:`to_frame`): one row per finished trial with its parameters, the
    worst-case metrics over the plant set, ``feasible`` (meets the spec) and ``pareto``.
    """

    spec: TuneSpec
    table: Any
    files: dict[str, Path]
    wall_s: float
    n_new: int
    notes: list[str] = field(default_factory=list)

    def to_frame(self) -> Any:
        """The trials as a pandas DataFrame."""
        return self.table.copy()

    @property
    def feasible(self) -> Any:
        """The trials that meet the spec on every plant."""
        return self.table[self.table["feasible"]]

    @property
    def pareto(self) -> Any:
        """The Pareto-optimal trials (all objectives minimised)."""
        return self.table[self.table["pareto"]]

    def best(self, n: int = 5) -> Any:
        """The best tunings: feasible first, then by the sum of objectives / spec bounds."""
        t = self.table.copy()
        if t.empty:
            return t
        t["_rank"] = _rank_score(t, self.spec)
        return t.sort_values(["feasible", "_rank"], ascending=[False, True]).head(n).drop(
            columns="_rank"
        )

    def __repr__(self) -> str:
        n = len(self.table)
        feas = int(self.table["feasible"].sum()) if n else 0
        head = (
            f"TuningResult({self.spec.name!r}: {n} trials ({self.n_new} new), {feas} feasible, "
            f"{int(self.table['pareto'].sum()) if n else 0} on the Pareto front, "
            f"{self.spec.plant_count()} plants each, {self.wall_s:.1f} s)"
        )
        if not n:
            return head
        cols = list(self.spec.search) + [f"worst_{o}" for o in self.spec.objectives]
        best = self.best(3)[[*cols, "feasible"]]
        return head + "\nbest:\n" + best.to_string(index=False, float_format=lambda v: f"{v:.4g}")

    def plot(self, ax: Any = None) -> Any:
        """Worst overshoot against worst settling of every trial; Pareto front and spec box."""
        import matplotlib.pyplot as plt

        if ax is None:
            _, ax = plt.subplots(figsize=(6.4, 4.4))
        t = self.table
        o = self.spec.objectives
        x, y = (f"worst_{o[1]}", f"worst_{o[0]}") if len(o) > 1 else ("trial", f"worst_{o[0]}")
        ok = t["feasible"]
        ax.scatter(t.loc[~ok, x], t.loc[~ok, y], s=14, c="0.6", label="trial (spec not met)")
        ax.scatter(t.loc[ok, x], t.loc[ok, y], s=18, c="tab:green", label="trial meeting the spec")
        front = t[t["pareto"]].sort_values(x)
        ax.plot(front[x], front[y], "o-", c="tab:red", mfc="none", ms=8, label="Pareto front")
        lim = {"overshoot_pct": self.spec.max_overshoot_pct,
               "settling_s": self.spec.max_settling_s, "at_limit_pct": self.spec.max_at_limit_pct,
               "step_us": self.spec.max_step_us}
        bx = lim.get(x.removeprefix("worst_"), math.inf)
        by = lim.get(y.removeprefix("worst_"), math.inf)
        if math.isfinite(by):
            ax.axhline(by, c="tab:green", ls="--", lw=1, label=f"spec: {by:g}")
        if math.isfinite(bx):
            ax.axvline(bx, c="tab:green", ls=":", lw=1, label=f"spec: {bx:g}")
        ax.set_xlabel(OBJECTIVES.get(x.removeprefix("worst_"), "trial number [-]"))
        ax.set_ylabel(OBJECTIVES[y.removeprefix("worst_")])
        ax.set_title(f"{self.spec.name}: {len(t)} trials, {self.spec.plant_count()} plants each")
        ax.set_yscale("symlog", linthresh=10.0)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        return ax


def _rank_score(t: Any, spec: TuneSpec) -> Any:
    bounds = {"overshoot_pct": spec.max_overshoot_pct, "settling_s": spec.max_settling_s,
              "at_limit_pct": spec.max_at_limit_pct, "step_us": spec.max_step_us}
    score = 0.0
    for o in spec.objectives:
        b = bounds.get(o, math.inf)
        scale = b if math.isfinite(b) and b > 0 else max(float(t[f"worst_{o}"].abs().max()), 1.0)
        score = score + t[f"worst_{o}"] / scale
    return score


def _pareto_mask(values: np.ndarray) -> np.ndarray:
    n = values.shape[0]
    mask = np.ones(n, dtype=bool)
    for i in range(n):
        dominated = np.all(values <= values[i], axis=1) & np.any(values < values[i], axis=1)
        mask[i] = not dominated.any()
    return mask


def _trials_table(spec: TuneSpec, study: Any) -> Any:
    import optuna
    import pandas as pd

    rows = []
    for tr in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,)):
        row: dict[str, Any] = {"trial": tr.number} | dict(tr.params)
        row |= {k: v for k, v in tr.user_attrs.items() if k.startswith("worst_")}
        row["cpu_s"] = tr.user_attrs.get("cpu_s", math.nan)
        row["feasible"] = all(c <= 0 for c in tr.user_attrs.get("constraints", [1.0]))
        rows.append(row)
    t = pd.DataFrame(rows)
    if t.empty:
        return t.assign(feasible=pd.Series(dtype=bool), pareto=pd.Series(dtype=bool))
    vals = t[[f"worst_{o}" for o in spec.objectives]].to_numpy(float)
    t["pareto"] = _pareto_mask(vals)
    return t


def _optimize_chunk(spec: TuneSpec, out: str, n: int, index: int = 0) -> int:
    """Run ``n`` trials of the tuning in this process (a Dask task), on the shared journal.

    Task ``index`` seeds its sampler with ``spec.seed + index`` (the same seed in every task
    would draw the same start-up trials).
    """
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    sampler = _sampler(replace(spec, seed=spec.seed + index)) if index else _sampler(spec)
    study = optuna.load_study(study_name=spec.name, storage=storage_for(Path(out)),
                              sampler=sampler)
    study.optimize(_objective(spec, Path(out)), n_trials=n)
    return n


def run_tuning(
    spec: TuneSpec | str | Path,
    out: str | Path,
    *,
    trials: int | None = None,
    workers: int = 1,
    scheduler: str | None = None,
    progress: bool = True,
) -> TuningResult:
    """Run (or resume) a tuning and write its trials, Pareto figure and best tunings.

    Parameters
    ----------
    spec
        A :class:`TuneSpec` or the path of a tuning TOML file.
    out
        Folder of the optuna journal (``optuna.journal``: resumable), the rows of every
        evaluation (``trial_rows_*/parts``), ``trials.parquet``, ``best_tunings.csv`` and
        ``.json``, ``pareto.png``.
    trials
        Total trials (default: ``spec.trials``); finished trials in ``out`` count.
    workers, scheduler
        With ``workers > 1`` the missing trials are split into ``workers`` Dask tasks on
        ``scheduler`` (default: a local cluster); each task runs optuna on the shared journal
        file, so the trials are parallel (the journal must be on a file system all workers
        see).
    progress
        Show a tqdm progress bar of the trials.

    """
    import optuna
    from tqdm import tqdm

    if not isinstance(spec, TuneSpec):
        spec = TuneSpec.from_toml(spec)
    out_dir = Path(out)
    total = spec.trials if trials is None else int(trials)
    storage = storage_for(out_dir)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    directions = ["minimize"] * len(spec.objectives)
    study = optuna.create_study(
        study_name=spec.name, storage=storage, sampler=_sampler(spec), directions=directions,
        load_if_exists=True,
    )
    done = sum(t.state.is_finished() for t in study.get_trials(deepcopy=False))
    todo = max(0, total - done)
    notes = []
    t0 = time.perf_counter()
    if todo and workers > 1:
        from mpc_casadi.studies.schedulers import resolve_scheduler

        sched = resolve_scheduler(scheduler)
        if sched in ("serial", "threads", "processes"):
            raise StudySpecError("parallel trials need a distributed scheduler: local or tcp://…")
        chunks = [todo // workers + (i < todo % workers) for i in range(workers)]
        from distributed import Client, LocalCluster

        cluster = None
        if sched == "local":
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                   dashboard_address=":0", host="127.0.0.1")
        client = Client(cluster if cluster is not None else sched)
        try:
            futs = [client.submit(_optimize_chunk, spec, str(out_dir), n, i, pure=False)
                    for i, n in enumerate(chunks) if n]
            client.gather(futs)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
        notes.append(f"{todo} trials in {len(chunks)} parallel Dask tasks on {sched}")
    elif todo:
        bar = tqdm(total=todo, desc=f"tune {spec.name}", unit="trial", disable=not progress)

        def tick(_study: Any, trial: Any) -> None:
            bar.update(1)
            feas = sum(1 for t in _study.get_trials(deepcopy=False)
                       if all(c <= 0 for c in t.user_attrs.get("constraints", [1.0])))
            bar.set_postfix(feasible=feas)

        study.optimize(_objective(spec, out_dir), n_trials=todo, callbacks=[tick])
        bar.close()
    wall = time.perf_counter() - t0
    table = _trials_table(spec, study)
    result = TuningResult(spec, table, {}, wall, todo, notes)
    result.files = write_tuning(result, out_dir)
    return result


def write_tuning(result: TuningResult, out: Path) -> dict[str, Path]:
    """Write ``trials.parquet``, ``best_tunings.csv``/``.json`` and ``pareto.png``."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    files = {
        "trials": out / "trials.parquet",
        "best_csv": out / "best_tunings.csv",
        "best_json": out / "best_tunings.json",
        "pareto": out / "pareto.png",
        "journal": out / "optuna.journal",
    }
    result.table.to_parquet(files["trials"], index=False)
    best = result.best(10)
    best.to_csv(files["best_csv"], index=False)
    files["best_json"].write_text(
        json.dumps(json.loads(best.to_json(orient="records")), indent=2) + "\n"
    )
    ax = result.plot()
    ax.figure.tight_layout()
    ax.figure.savefig(files["pareto"], dpi=120)
    plt.close(ax.figure)
    return files
