"""Long fuzz of the generated C step under ASan/UBSan: random y, r with NaN/inf/huge values.

Every applied input must stay inside the amplitude and rate limits; any sanitizer report or
limit violation makes the run fail (non-zero exit). Prints the harness's counts per build.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

from mpc_casadi.codegen import SANITIZE_FLAGS, build_executable, generate
from mpc_casadi.delphin2.presets import ONBOARD, PAPER_FIG2, delphin2_controller

PRESETS = {"onboard": ONBOARD, "fig2": PAPER_FIG2}
ENV = {"ASAN_OPTIONS": "detect_leaks=1:abort_on_error=1", "UBSAN_OPTIONS": "print_stacktrace=1"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=200_000)
    ap.add_argument("--seed", type=int, default=12345)
    ap.add_argument("--reset-every", type=int, default=5000)
    args = ap.parse_args()
    failed = 0
    with tempfile.TemporaryDirectory() as d:
        for name, tuning in PRESETS.items():
            for precision in ("double", "float"):
                res = generate(delphin2_controller(tuning), Path(d) / f"{name}_{precision}",
                               precision=precision)
                exe = build_executable(res, "harness_fuzz.c", Path(d) / f"fuzz_{name}_{precision}",
                                       extra_flags=SANITIZE_FLAGS)
                proc = subprocess.run(
                    [str(exe), str(args.steps), str(args.seed), str(args.reset_every)],
                    capture_output=True, text=True, env=ENV, check=False,
                )
                counts = " ".join(proc.stdout.split())
                print(f"{name} {precision}: exit {proc.returncode}: {counts}")
                if proc.returncode != 0 or proc.stderr.strip():
                    failed += 1
                    print(proc.stderr[-3000:], file=sys.stderr)
    print("status codes: 0 solved, 1 solved_inaccurate, 2 max_iter, 6 numerical_error, "
          "8 invalid_input (no solve: no valid set-point/measurement yet)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
