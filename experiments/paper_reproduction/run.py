"""Reproduce the seed paper's tank study in simulation (as ``mpc-casadi reproduce``)."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from mpc_casadi.delphin2.paper_study import StudyConfig, claims_summary, format_table, run_study


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    ap.add_argument("--quick", action="store_true", help="small grid")
    ap.add_argument("--seed", type=int, default=0, help="sensor-noise seed")
    args = ap.parse_args()
    cfg = StudyConfig.quick() if args.quick else StudyConfig()
    cfg = replace(cfg, seed=args.seed)
    result = run_study(cfg, args.out)
    print(format_table(result.rows))
    print(claims_summary(result.rows))
    for name, path in result.files.items():
        print(f"wrote {name:5s} {path}")


if __name__ == "__main__":
    main()
