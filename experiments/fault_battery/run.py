"""The fault battery: faults × {linear MPC, NMPC} × {default, onboard settings} on the tank."""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import casadi

from mpc_casadi.delphin2.fault_battery import FAULTS, SHORT_FAULTS, format_table, run_battery


def main() -> None:
    """Run the battery and print its table and goal summary."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--short", action="store_true", help="the short form of the tests")
    args = ap.parse_args()
    faults = SHORT_FAULTS if args.short else FAULTS
    t0 = time.perf_counter()
    results = run_battery(faults)
    wall = time.perf_counter() - t0
    table = format_table(results)
    out = Path(__file__).parent / "results"
    out.mkdir(exist_ok=True)
    (out / "battery.md").write_text(table + "\n")
    print(table)
    onboard = [r for r in results if r.settings == "onboard"]
    print(
        f"\nrecovered {sum(r.recovered for r in results)}/{len(results)}; onboard faulty readings "
        f"used {sum(r.faulty_used for r in onboard)}; untyped exceptions "
        f"{sum(r.untyped_errors for r in results)}; limit violations "
        f"{sum(r.input_violations for r in results)}"
    )
    print(f"wall {wall:.1f} s, load {os.getloadavg()[0]:.1f}, python {platform.python_version()}, "
          f"casadi {casadi.__version__}")


if __name__ == "__main__":
    main()
