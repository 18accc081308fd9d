"""Peers' own examples run side by side with the toolkit: one JSON line per example and contender.

Usage: ``python experiments/peer_examples/run.py [--quick] [--json] [--only NAME]``.

The peer is do-mpc 5.1.2 (``pip install 'do-mpc==5.1.2'``, the ``bench`` extra of
pyproject.toml); without it, its rows are skipped with a message on stderr. Each example is a
module of this folder exposing ``run(quick: bool) -> list[dict]``; adding one is one line in
:data:`EXAMPLES`.
"""

from __future__ import annotations

import os

# one BLAS thread for every contender (set before numpy loads): on the shared 2-core machine
# multi-threaded BLAS made the toolkit's small dense products ~18× slower in CPU time
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

HERE = Path(__file__).resolve().parent

#: the example modules of this folder, in order (one line per example)
EXAMPLES = [
    "batch_reactor",
    "delphin2_robust",
    "mhe_param",
]

KEYS = ("example", "contender", "objective", "max_violation", "step_ms_median")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter runs, fewer plants")
    parser.add_argument("--json", action="store_true", help="one JSON line per row")
    parser.add_argument("--only", action="append", help="run only these example modules")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(HERE))
    warnings.filterwarnings("ignore", module="do_mpc")
    warnings.filterwarnings("ignore", message=".*feature.*")
    try:
        import do_mpc

        print(f"peer: do-mpc {do_mpc.__version__}", file=sys.stderr)
    except ImportError:
        print("do-mpc is not installed: its rows are skipped (pip install 'do-mpc==5.1.2', "
              "the 'bench' extra of pyproject.toml)", file=sys.stderr)
    print(f"load: {os.getloadavg()[0]:.2f} (1-min average, {os.cpu_count()} cores)",
          file=sys.stderr)
    for name in args.only or EXAMPLES:
        module = importlib.import_module(name)
        for row in module.run(args.quick):
            if args.json:
                print(json.dumps(row), flush=True)
            else:
                extra = {k: v for k, v in row.items() if k not in KEYS}
                print(f"{row['example']:34s} {row['contender']:14s} objective "
                      f"{row['objective']:+.6g}  max_violation {row['max_violation']:.3g}  "
                      f"step {row['step_ms_median']:.3g} ms  {extra}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
