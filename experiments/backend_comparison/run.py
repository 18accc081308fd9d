"""Cross-validate every QP backend on the Delphin2 controller (as ``mpc-casadi compare``)."""

from __future__ import annotations

import sys
from pathlib import Path

from mpc_casadi.cli import main

if __name__ == "__main__":
    out = Path(__file__).parent / "results"
    sys.exit(main(["compare", "--out", str(out), *sys.argv[1:]]))
