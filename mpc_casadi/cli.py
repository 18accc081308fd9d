"""The ``mpc-casadi`` command line: reproduce the paper, compare backends, generate C code."""

from __future__ import annotations

import argparse
import importlib
import math
import os
import re
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

from mpc_casadi.core.errors import MpcCasadiError, ValidationError

PROG = "mpc-casadi"
TRACEBACK_HINT = " (MPC_CASADI_TRACEBACK=1 shows the traceback)"

_SPEC = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*$")


class UsageError(ValidationError):
    """A command-line argument is wrong (exit code 2)."""


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr (exit code 2)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _number(kind: type, minimum: float | None = None, *, strict: bool = False) -> Any:
    """An argparse ``type``: a finite ``kind`` (float or int) ≥ (or >, ``strict``) ``minimum``.

    ``nan``, ``inf`` and out-of-range values become a one-line usage error (exit code 2).
    """
    what = "a finite number" if kind is float else "an integer"
    if minimum is not None:
        what += f" {'>' if strict else '≥'} {minimum:g}"

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        if not math.isfinite(value) or (
            minimum is not None and (value <= minimum if strict else value < minimum)
        ):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


def _checked_out(path: Path) -> Path:
    """Create the output folder and check it is writable, before any work is done."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise UsageError(
            f"--out {str(path)!r} is not a writable folder ({exc.strerror or exc})"
        ) from None
    return path


def _reproduce(args: argparse.Namespace) -> int:
    from mpc_casadi.delphin2.paper_study import StudyConfig, claims_summary, format_table, run_study

    out = _checked_out(args.out)
    cfg = StudyConfig.quick() if args.quick else StudyConfig()
    if args.depth_offset:
        from dataclasses import replace

        cfg = replace(cfg, depth_offset=args.depth_offset)
    result = run_study(cfg, out, progress=not args.no_progress)
    print(format_table(result.rows))
    print()
    print(claims_summary(result.rows))
    print()
    for name, path in result.files.items():
        print(f"wrote {name:5s} {path}")
    return 0


def _backend_specs(text: str) -> list[Any]:
    """The ``--backends`` list, every name checked against the installed backends."""
    from mpc_casadi.qp.crossval import BackendSpec, default_specs
    from mpc_casadi.qp.solvers import available_backends

    if not text:
        return default_specs()
    names = [b.strip() for b in text.split(",")]
    available = available_backends()
    unknown = [b for b in names if b not in available]
    if unknown:
        raise UsageError(
            f"--backends: unknown or unavailable {unknown}; available here: "
            f"{', '.join(available)}"
        )
    return [BackendSpec.of(b) for b in names]


def _compare(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from mpc_casadi.delphin2.scenarios import AGGRESSIVE, constrained_dive, controller_for
    from mpc_casadi.sim.loop_compare import (
        compare_closed_loop,
        compare_legend,
        step_time_vs_horizon,
        write_outputs,
    )

    specs = _backend_specs(args.backends)
    out = _checked_out(args.out)
    duration = 20.0 if args.quick else 60.0
    scenario = constrained_dive(duration=duration, buoyancy_change_at=duration / 2)
    horizons = (25, 50) if args.quick else (25, 50, 100, 200, 400)
    timed = [s for s in specs if s.name in ("hildreth", "osqp", "proxqp", "qpsolvers:daqp")]
    result = compare_closed_loop(scenario, specs, progress=not args.no_progress)
    ref_run = result.runs[result.reference]
    times = step_time_vs_horizon(
        lambda spec, n: controller_for(spec, replace(AGGRESSIVE, Np=n)),
        ref_run.y_meas,
        ref_run.r,
        horizons,
        timed,
        progress=not args.no_progress,
    )
    print(result.table())
    print("\ncolumns:")
    print(compare_legend())
    print("\nmedian controller step [µs] against Np (replaying the reference run's measurements):")
    print(f"{'backend':22}" + "".join(f"{n:>9}" for n in horizons))
    for label, by_n in times.items():
        print(f"{label:22}" + "".join(f"{by_n[n] * 1e6:>9.0f}" for n in horizons))
    files = write_outputs(result, out, times)
    print()
    for name, path in files.items():
        print(f"wrote {name:11s} {path}")
    bad = [r.backend for r in result.rows if r.loop_limit_violations]
    if bad:
        print(f"LIMIT VIOLATIONS in closed loop: {bad}")
        return 1
    return 0


def load_controller(spec: str) -> Any:
    """Call the factory named by ``spec`` (``package.module:function``) and return its controller.

    Raises
    ------
    UsageError
        If the spec is malformed, the module or function does not exist, the call fails, or it
        returns neither an :class:`~mpc_casadi.MPCController` nor an
        :class:`~mpc_casadi.nmpc.NMPCController`.

    """
    from mpc_casadi.linear.controller import MPCController
    from mpc_casadi.nmpc.controller import NMPCController

    if not isinstance(spec, str) or not _SPEC.match(spec):
        raise UsageError(
            f"--controller must look like package.module:function, got {spec!r}"
        )
    module_name, func_name = spec.split(":")
    try:
        obj: Any = importlib.import_module(module_name)
    except ImportError as exc:
        raise UsageError(f"--controller {spec!r}: cannot import {module_name!r} ({exc})") from None
    for part in func_name.split("."):
        if not hasattr(obj, part):
            raise UsageError(f"--controller {spec!r}: {module_name!r} has no {func_name!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise UsageError(f"--controller {spec!r}: {func_name!r} is not callable")
    try:
        ctrl = obj()
    except MpcCasadiError:
        raise
    except Exception as exc:
        raise UsageError(
            f"--controller {spec!r}: calling {func_name}() failed: {type(exc).__name__}: {exc}"
        ) from None
    if not isinstance(ctrl, (MPCController, NMPCController)):
        raise UsageError(
            f"--controller {spec!r}: {func_name}() must return an MPCController or an "
            f"NMPCController, got {type(ctrl).__name__}"
        )
    return ctrl


def _osqp_settings(args: argparse.Namespace, ctrl: Any) -> Any:
    """The controller's (or default) OSQPSettings with the ``--osqp-*`` options (None: none)."""
    from dataclasses import replace

    from mpc_casadi.qp.solvers.osqp_ import OSQPSettings

    given = {
        k: v
        for k, v in (
            ("rho", args.osqp_rho),
            ("max_iter", args.osqp_max_iter),
            ("eps_abs", args.osqp_eps_abs),
            ("eps_rel", args.osqp_eps_rel),
        )
        if v is not None
    }
    if not given:
        return None
    if args.variant != "osqp":
        raise UsageError(f"--osqp-* options need --variant osqp, got --variant {args.variant}")
    base = ctrl.backend.settings if ctrl.backend_name == "osqp" else OSQPSettings()
    try:
        return replace(base, **given)
    except ValidationError as exc:
        raise UsageError(f"--osqp-*: {exc}") from None


def _nmpc_codegen(args: argparse.Namespace, ctrl: Any, label: str, r: Any) -> int:
    """``codegen`` of an NMPCController: the RTI step's bundle (DAQP in C, double or float)."""
    import subprocess

    from mpc_casadi.codegen.nmpc_bundle import write_nmpc_bundle
    from mpc_casadi.codegen.nmpc_generator import check_nmpc_scope

    wrong = [
        (args.variant not in ("hildreth", "daqp"),
         f"--variant {args.variant} (the NMPC step solves its QP with DAQP)"),
        (args.prefix != "mpc", "--prefix (the NMPC step's symbols are nmpc_*)"),
        (args.with_model, "--with-model (the NMPC bundle has the model already)"),
        (any(v is not None for v in (args.osqp_rho, args.osqp_max_iter, args.osqp_eps_abs,
                                     args.osqp_eps_rel)), "--osqp-* options"),
    ]
    bad = [what for cond, what in wrong if cond]
    if bad:
        raise UsageError(f"not available for an NMPC controller: {'; '.join(bad)}")
    check_nmpc_scope(ctrl)  # a CodegenError (one line, exit 1) before anything is written
    out = _checked_out(args.out)
    bundle, files = write_nmpc_bundle(ctrl, out, label=label, expand=args.expand, r=r,
                                      precision=args.precision)
    print(f"generated {len(files)} files in {out} ({label}, NMPC RTI, daqp, {args.precision}"
          f"{', expanded SX' if args.expand else ''})")
    print("dims: " + ", ".join(f"{k}={v}" for k, v in bundle.dims.items()
                               if not k.startswith("SZ_")))
    if args.build:
        proc = subprocess.run(["make", "-C", str(out)], capture_output=True, text=True)
        if proc.returncode != 0:
            print(proc.stdout + proc.stderr)
            return proc.returncode
        example = out / "nmpc_example"
        run = subprocess.run([str(example)], capture_output=True, text=True, timeout=60)
        print(f"built and ran {example}:")
        print(run.stdout.strip())
        return run.returncode
    return 0


def _codegen(args: argparse.Namespace) -> int:
    import subprocess

    from mpc_casadi.codegen import generate
    from mpc_casadi.nmpc.controller import NMPCController

    if args.controller and args.with_model:
        raise UsageError("--with-model adds the Delphin2 model: use --tuning, not --controller")
    if args.expand and not args.nmpc and not args.controller:
        raise UsageError("--expand is for an NMPC controller (--nmpc or --controller)")
    if args.nmpc:
        from mpc_casadi.delphin2.nmpc_study import NMPC_FIG2, delphin2_nmpc

        ctrl = delphin2_nmpc(NMPC_FIG2)  # the preset with its derived innovation gate
        return _nmpc_codegen(args, ctrl, "Delphin2 NMPC, Np=50, Nc=8", [1.0, 0.0])
    if args.controller:
        ctrl = load_controller(args.controller)
        if isinstance(ctrl, NMPCController):
            return _nmpc_codegen(args, ctrl, args.controller, None)
        if args.expand:
            raise UsageError("--expand is for an NMPC controller")
        model = None
        label = args.controller
    else:
        from mpc_casadi.delphin2 import delphin2_model
        from mpc_casadi.delphin2.presets import ONBOARD, PAPER_FIG2, delphin2_controller

        tuning = args.tuning or "onboard"
        ctrl = delphin2_controller({"onboard": ONBOARD, "paper": PAPER_FIG2}[tuning])
        model = delphin2_model(thruster_lag=True) if args.with_model else None
        label = f"{tuning} controller"
    osqp_settings = _osqp_settings(args, ctrl)
    out = _checked_out(args.out)
    result = generate(
        ctrl,
        out,
        prefix=args.prefix,
        precision=args.precision,
        variant=args.variant,
        include_model=model,
        osqp_settings=osqp_settings,
    )
    print(
        f"generated {len(result.files)} files in {result.out_dir} "
        f"({label}, {args.variant}, {args.precision}, prefix {args.prefix!r})"
    )
    print("dims: " + ", ".join(f"{k}={v}" for k, v in result.dims.items()))
    if args.variant == "osqp":
        st = result.settings
        print(
            f"osqp: rho={st['osqp_rho']:g}, max_iter={st['osqp_max_iter']}, "
            f"eps_abs={st['osqp_eps_abs']:g}, eps_rel={st['osqp_eps_rel']:g}"
        )
    if args.build:
        proc = subprocess.run(["make", "-C", str(result.out_dir)], capture_output=True, text=True)
        if proc.returncode != 0:
            print(proc.stdout + proc.stderr)
            return proc.returncode
        example = result.out_dir / f"{args.prefix}_example"
        run = subprocess.run([str(example)], capture_output=True, text=True, timeout=60)
        print(f"built and ran {example}:")
        print(run.stdout.strip())
        return run.returncode
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from mpc_casadi.core.errors import MpcCasadiError
    from mpc_casadi.studies import Study, run_study

    try:
        study = Study.from_toml(args.study)
        out = args.out if args.out is not None else Path("results") / "studies" / study.name
        result = run_study(
            study,
            out,
            scheduler=args.scheduler,
            workers=args.workers,
            progress=not args.no_progress,
            resume=not args.no_resume,
        )
    except MpcCasadiError as exc:
        print(f"mpc-casadi sweep: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # e.g. no scheduler at the given address
        print(f"mpc-casadi sweep: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    print(result.summary())
    for note in result.notes:
        print(f"note: {note}")
    table = result.summary_table()
    if not table.empty:
        print(table.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    if "controller_step" in result.table.columns:
        counts = result.table["controller_step"].fillna("-").value_counts()
        print("controller step: " + ", ".join(f"{k} ({v} cases)" for k, v in counts.items()))
    for name, path in result.files.items():
        print(f"wrote {name:7s} {path}")
    if not args.no_maps:
        for path in result.write_maps():
            print(f"wrote map     {path}")
    return 0


def _tune(args: argparse.Namespace) -> int:
    from mpc_casadi.core.errors import MpcCasadiError
    from mpc_casadi.studies.autotune import TuneSpec, run_tuning

    try:
        spec = TuneSpec.from_toml(args.spec)
        out = args.out if args.out is not None else Path("results") / "tuning" / spec.name
        result = run_tuning(
            spec, out, trials=args.trials, workers=args.workers, scheduler=args.scheduler,
            progress=not args.no_progress,
        )
    except MpcCasadiError as exc:
        print(f"mpc-casadi tune: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    print(result)
    for name, path in result.files.items():
        print(f"wrote {name:9s} {path}")
    return 0


def _nmpc(args: argparse.Namespace) -> int:
    from mpc_casadi.delphin2.nmpc_study import (
        NMPCTankConfig,
        format_rows,
        goal_summary,
        run_tank_comparison,
    )

    cfg = NMPCTankConfig.quick() if args.quick else NMPCTankConfig()
    result = run_tank_comparison(cfg, args.out, progress=not args.no_progress)
    print(format_rows(result.rows))
    print()
    print(goal_summary(result.rows))
    print()
    for name, path in result.files.items():
        print(f"wrote {name:7s} {path}")
    return 1 if any(r["limit_violations"] for r in result.rows) else 0


def _add_out(p: argparse.ArgumentParser, default: str, what: str = "output folder") -> None:
    p.add_argument(
        "--out",
        type=Path,
        default=Path(default),
        metavar="DIR",
        help=f"{what}, created if missing and checked before any work (default: %(default)s)",
    )


def _add_no_progress(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with all sub-commands."""
    from mpc_casadi.core.version import __version__

    parser = _Parser(
        prog=PROG,
        description="Build, cross-check and deploy MPC controllers from CasADi models.",
    )
    parser.add_argument(
        "--version", action="version", version=f"%(prog)s {__version__}",
        help="print the version and exit",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    p = sub.add_parser("reproduce", help="reproduce the Delphin2 paper's tank study in simulation")
    _add_out(p, "results/paper_reproduction")
    p.add_argument("--quick", action="store_true", help="small grid: Np ∈ {25, 50}, 40 s runs")
    p.add_argument(
        "--depth-offset",
        type=_number(float),
        default=0.0,
        metavar="M",
        help="constant depth transducer offset in m (default: %(default)s)",
    )
    _add_no_progress(p)
    p.set_defaults(func=_reproduce)
    from mpc_casadi.sim.loop_compare import compare_legend

    p = sub.add_parser(
        "compare",
        help="cross-validate QP backends on the Delphin2 controller",
        description="Every QP backend on the same constrained Delphin2 scenario: the reference "
        "backend's QPs replayed through each backend, then each backend in its own closed loop.",
        epilog="columns of the table:\n" + compare_legend(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_out(p, "results/compare")
    p.add_argument(
        "--backends",
        default="",
        metavar="A,B",
        help="comma-separated backend names (default: every available backend)",
    )
    p.add_argument("--quick", action="store_true", help="20 s scenario, Np ∈ {25, 50} timing")
    _add_no_progress(p)
    p.set_defaults(func=_compare)
    p = sub.add_parser(
        "codegen", help="generate the controller step (linear MPC or NMPC) as a C99 library"
    )
    _add_out(p, "results/codegen", "bundle folder")
    which = p.add_mutually_exclusive_group()
    which.add_argument(
        "--tuning",
        choices=("onboard", "paper"),
        default=None,
        help="Delphin2 preset: onboard (4-state, Np=100) or paper (Fig. 2, 6-state) "
        "(default: onboard)",
    )
    which.add_argument(
        "--controller",
        metavar="MODULE:FUNCTION",
        help="your own controller: a callable (e.g. mypkg.tuning:make_controller) that takes no "
        "arguments and returns an MPCController or an NMPCController (RTI, in the scope of "
        "the generated NMPC step); the module is imported from sys.path",
    )
    which.add_argument(
        "--nmpc",
        action="store_true",
        help="the Delphin2 NMPC (RTI, Np=50, Nc=8, the Fig. 2 weights, DAQP, the derived "
        "innovation gate): its whole step in C (sources, Makefile, CMakeLists.txt, README, "
        "example)",
    )
    p.add_argument(
        "--precision",
        choices=("double", "float"),
        default="double",
        help="C floating-point type of the generated code (default: %(default)s)",
    )
    p.add_argument(
        "--variant",
        choices=("hildreth", "osqp", "daqp"),
        default="hildreth",
        help="QP solver in C: hildreth (the paper's procedure; needs backend='hildreth'), osqp "
        "(OSQP's embedded code on the same condensed QP) or daqp (DAQP's dual active-set C, "
        "vendored, static workspaces; double only) (default: %(default)s)",
    )
    p.add_argument("--prefix", default="mpc", help="symbol prefix (default: %(default)s)")
    p.add_argument(
        "--osqp-rho", type=_number(float, 0.0, strict=True), metavar="RHO",
        help="variant osqp: fixed ADMM step ρ (default: the controller's OSQP settings, or 0.1)",
    )
    p.add_argument(
        "--osqp-max-iter", type=_number(int, 1), metavar="N",
        help="variant osqp: ADMM iteration cap (default: 20000)",
    )
    p.add_argument(
        "--osqp-eps-abs", type=_number(float, 0.0), metavar="EPS",
        help="variant osqp: absolute tolerance (default: 1e-6)",
    )
    p.add_argument(
        "--osqp-eps-rel", type=_number(float, 0.0), metavar="EPS",
        help="variant osqp: relative tolerance (default: 1e-6)",
    )
    p.add_argument(
        "--with-model",
        action="store_true",
        help="add CasADi-generated C of the nonlinear Delphin2 model for on-board prediction",
    )
    p.add_argument(
        "--expand",
        action="store_true",
        help="NMPC only: the condensed QP as one SX graph (faster step, ~5x the code, slow gcc)",
    )
    p.add_argument(
        "--build",
        action="store_true",
        help="compile the bundle with its Makefile and run the example",
    )
    p.set_defaults(func=_codegen)
    p = sub.add_parser("sweep", help="run a parameter study (STUDY.toml) on Dask, to Parquet")
    p.add_argument("study", type=Path, help="study file (TOML)")
    p.add_argument(
        "--out", type=Path, default=None, help="output folder (default: results/studies/NAME)"
    )
    p.add_argument(
        "--scheduler",
        default=None,
        help="serial, threads, processes, local (default: a LocalCluster on all cores) or "
        "tcp://HOST:PORT (default from $DASK_SCHEDULER_ADDRESS)",
    )
    p.add_argument(
        "--workers", type=_number(int, 1), default=None, help="local workers (default: cores)"
    )
    p.add_argument("--no-resume", action="store_true", help="discard rows already written")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-maps", action="store_true", help="do not draw the maps")
    p.set_defaults(func=_sweep)
    p = sub.add_parser(
        "tune", help="automatic tuning (TUNE.toml) with optuna: Pareto figure, best tunings"
    )
    p.add_argument("spec", type=Path, help="tuning file (TOML)")
    p.add_argument(
        "--out", type=Path, default=None, help="output folder (default: results/tuning/NAME)"
    )
    p.add_argument("--trials", type=int, default=None, help="total trials (default: the spec's)")
    p.add_argument(
        "--workers", type=int, default=1,
        help="parallel trials as Dask tasks on a shared optuna journal (default: 1, in-process)",
    )
    p.add_argument(
        "--scheduler", default=None, help="for --workers > 1: local (default) or tcp://HOST:PORT"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_tune)
    p = sub.add_parser(
        "nmpc", help="Delphin2 tank test: nonlinear MPC (RTI) against the linear MPC of the study"
    )
    _add_out(p, "results/nmpc_delphin2", "output folder")
    p.add_argument("--quick", action="store_true", help="one case (Np = 50), 40 s (smoke test)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_nmpc)
    return parser


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``mpc-casadi`` console script.

    Returns 0 on success, 1 when the work failed (one line on stderr, no traceback), 2 for a
    wrong command line; ``MPC_CASADI_TRACEBACK=1`` re-raises errors with their traceback.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except UsageError as exc:
        print(f"{PROG} {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except Exception as exc:  # one line, never a traceback (unless asked for)
        if os.environ.get("MPC_CASADI_TRACEBACK") == "1":
            raise
        hint = "" if isinstance(exc, (MpcCasadiError, OSError)) else TRACEBACK_HINT
        print(
            f"{PROG} {args.command}: error: {type(exc).__name__}: {_one_line(exc)}{hint}",
            file=sys.stderr,
        )
        return 1
    except KeyboardInterrupt:
        print(f"{PROG} {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
