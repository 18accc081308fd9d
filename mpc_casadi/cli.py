"""The ``mpc-casadi`` command line: reproduce the paper, compare backends, generate C code."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path


def _reproduce(args: argparse.Namespace) -> int:
    from mpc_casadi.models.delphin2_study import (
        StudyConfig,
        claims_summary,
        format_table,
        run_study,
    )

    cfg = StudyConfig.quick() if args.quick else StudyConfig()
    if args.depth_offset:
        from dataclasses import replace

        cfg = replace(cfg, depth_offset=args.depth_offset)
    result = run_study(cfg, args.out, progress=not args.no_progress)
    print(format_table(result.rows))
    print()
    print(claims_summary(result.rows))
    print()
    for name, path in result.files.items():
        print(f"wrote {name:5s} {path}")
    return 0


def _compare(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from mpc_casadi.crossval import BackendSpec, default_specs
    from mpc_casadi.loop_compare import compare_closed_loop, step_time_vs_horizon, write_outputs
    from mpc_casadi.models.delphin2_scenarios import AGGRESSIVE, constrained_dive, controller_for
    from mpc_casadi.quiet import c_stdout_silenced

    duration = 20.0 if args.quick else 60.0
    scenario = constrained_dive(duration=duration, buoyancy_change_at=duration / 2)
    specs = (
        default_specs()
        if not args.backends
        else [BackendSpec.of(b) for b in args.backends.split(",")]
    )
    horizons = (25, 50) if args.quick else (25, 50, 100, 200, 400)
    timed = [s for s in specs if s.name in ("hildreth", "osqp", "proxqp", "qpsolvers:daqp")]
    with c_stdout_silenced():  # OSQP prints "Polishing not needed" from C at every solve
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
    print("\nmedian controller step [µs] against Np (replaying the reference run's measurements):")
    print(f"{'backend':22}" + "".join(f"{n:>9}" for n in horizons))
    for label, by_n in times.items():
        print(f"{label:22}" + "".join(f"{by_n[n] * 1e6:>9.0f}" for n in horizons))
    files = write_outputs(result, args.out, times)
    print()
    for name, path in files.items():
        print(f"wrote {name:11s} {path}")
    bad = [r.backend for r in result.rows if r.loop_limit_violations]
    if bad:
        print(f"LIMIT VIOLATIONS in closed loop: {bad}")
        return 1
    return 0


def _codegen(args: argparse.Namespace) -> int:
    import subprocess

    from mpc_casadi.codegen import generate
    from mpc_casadi.models import delphin2_model
    from mpc_casadi.models.delphin2_mpc import ONBOARD, PAPER_FIG2, delphin2_controller

    tuning = {"onboard": ONBOARD, "paper": PAPER_FIG2}[args.tuning]
    ctrl = delphin2_controller(tuning)
    model = delphin2_model(thruster_lag=True) if args.with_model else None
    result = generate(
        ctrl,
        args.out,
        prefix=args.prefix,
        precision=args.precision,
        variant=args.variant,
        include_model=model,
    )
    print(
        f"generated {len(result.files)} files in {result.out_dir} "
        f"({args.tuning} controller, {args.variant}, {args.precision}, prefix {args.prefix!r})"
    )
    print("dims: " + ", ".join(f"{k}={v}" for k, v in result.dims.items()))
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


def _nmpc(args: argparse.Namespace) -> int:
    from mpc_casadi.models.delphin2_nmpc import (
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
    p.add_argument("--out", type=Path, default=Path(default), help=f"{what} (default: %(default)s)")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with all sub-commands."""
    parser = argparse.ArgumentParser(
        prog="mpc-casadi",
        description="Build, cross-check and deploy MPC controllers from CasADi models.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    p = sub.add_parser("reproduce", help="reproduce the Delphin2 paper's tank study in simulation")
    _add_out(p, "results/paper_reproduction", "output folder")
    p.add_argument("--quick", action="store_true", help="small grid (smoke test)")
    p.add_argument(
        "--depth-offset",
        type=float,
        default=0.0,
        help="constant depth transducer offset in m (default 0)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_reproduce)
    p = sub.add_parser("compare", help="cross-validate QP backends on the Delphin2 controller")
    _add_out(p, "results/compare", "output folder")
    p.add_argument(
        "--backends",
        default="",
        help="comma-separated backend names (default: every available backend)",
    )
    p.add_argument("--quick", action="store_true", help="20 s scenario, Np ∈ {25, 50} timing")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_compare)
    p = sub.add_parser("codegen", help="generate the controller step as a C99 library")
    _add_out(p, "results/codegen", "bundle folder")
    p.add_argument(
        "--tuning",
        choices=("onboard", "paper"),
        default="onboard",
        help="Delphin2 preset: onboard (4-state, Np=100) or paper (Fig. 2, 6-state)",
    )
    p.add_argument("--precision", choices=("double", "float"), default="double")
    p.add_argument("--variant", choices=("hildreth", "osqp"), default="hildreth")
    p.add_argument("--prefix", default="mpc", help="symbol prefix (default: %(default)s)")
    p.add_argument(
        "--with-model",
        action="store_true",
        help="add CasADi-generated C of the nonlinear model for on-board prediction",
    )
    p.add_argument(
        "--build",
        action="store_true",
        help="compile the bundle with its Makefile and run the example",
    )
    p.set_defaults(func=_codegen)
    p = sub.add_parser(
        "nmpc", help="Delphin2 tank test: nonlinear MPC (RTI) against the linear MPC of the study"
    )
    _add_out(p, "results/nmpc_delphin2", "output folder")
    p.add_argument("--quick", action="store_true", help="one case (Np = 50), 40 s (smoke test)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_nmpc)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``mpc-casadi`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
