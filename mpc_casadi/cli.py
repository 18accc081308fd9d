"""The ``mpc-casadi`` command line: reproduce the paper, compare backends, generate C code."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path


def _reproduce(args: argparse.Namespace) -> int:
    from mpc_casadi.models.delphin2_study import StudyConfig, format_table, run_study

    cfg = StudyConfig.quick() if args.quick else StudyConfig()
    if args.depth_offset:
        from dataclasses import replace

        cfg = replace(cfg, depth_offset=args.depth_offset)
    result = run_study(cfg, args.out, progress=not args.no_progress)
    print(format_table(result.rows))
    print()
    for name, path in result.files.items():
        print(f"wrote {name:5s} {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with all sub-commands."""
    parser = argparse.ArgumentParser(
        prog="mpc-casadi",
        description="Build, cross-check and deploy MPC controllers from CasADi models.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    p = sub.add_parser("reproduce", help="reproduce the Delphin2 paper's tank study in simulation")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("results/paper_reproduction"),
        help="output folder (default: %(default)s)",
    )
    p.add_argument("--quick", action="store_true", help="small grid (smoke test)")
    p.add_argument(
        "--depth-offset",
        type=float,
        default=0.0,
        help="constant depth transducer offset in m (default 0)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_reproduce)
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
