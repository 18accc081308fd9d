"""The generated NMPC C step under ASan/UBSan with garbage measurements and set-points."""

from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest

from mpc_casadi.codegen import SANITIZE_FLAGS
from mpc_casadi.codegen.nmpc_bundle import build_nmpc_harness
from mpc_casadi.delphin2 import delphin2_model
from mpc_casadi.delphin2.presets import ONBOARD_LIMITS
from mpc_casadi.nmpc import NMPCController, NMPCSettings
from mpc_casadi.shell.fallback import FallbackSettings

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not installed")

ENV = {"ASAN_OPTIONS": "detect_leaks=1:abort_on_error=1", "UBSAN_OPTIONS": "print_stacktrace=1"}
#: The sanitizers without debug information: the same checks, a third of the build time.
QUICK_SANITIZE = ("-fsanitize=address,undefined", "-fno-sanitize-recover=all")


def _nmpc(Np: int, Nc: int, estimator: str = "ekf",
          fallback: FallbackSettings | None = None) -> NMPCController:
    s = NMPCSettings(Np=Np, dt=0.1, Nc=Nc, output_weight=[20.0, 50.0], solver="rti")
    kw = {"estimator": "state"} if estimator == "state" else {}
    fb = FallbackSettings(max_innovation=np.inf) if fallback is None else fallback
    return NMPCController(delphin2_model(), s, ONBOARD_LIMITS, backend="daqp",
                          x0=[0, 0, 0, 0, 0.7, 0.7], u0=[0.7, 0.7], fallback=fb, **kw)


def _fuzz(exe, steps: int, seed: int, reset_every: int, y_spread: float = 0.1) -> dict:
    proc = subprocess.run([str(exe), str(steps), str(seed), str(reset_every), str(y_spread)],
                          capture_output=True, text=True, env=ENV, timeout=3000, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]
    assert "runtime error" not in proc.stderr and "AddressSanitizer" not in proc.stderr
    assert proc.stderr.strip() == ""
    counts = {k: int(v) for k, v in (line.split() for line in proc.stdout.splitlines())}
    assert counts["steps"] == steps and counts["violations"] == 0 and counts["bad_info"] == 0
    assert counts["qp"] + counts["shifted_plan"] + counts["hold"] == steps
    assert counts["accepted"] == counts["qp"]
    return counts


def test_sanitized_fuzz_short(tmp_path):
    exe = build_nmpc_harness(_nmpc(20, 4), tmp_path, "nmpc_fuzz.c", extra_flags=QUICK_SANITIZE,
                             opt="-O1")
    c = _fuzz(exe, 3000, 7, 500)
    # the garbage reached every rung of the ladder and failed QPs, not only clean solves
    assert c["qp"] > 0.5 * c["steps"] and c["shifted_plan"] > 0 and c["hold"] > 0
    assert c.get("flag_-1", 0) > 0 and c.get("flag_0", 0) > 0 and c["reseeds"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("estimator", ["ekf", "state"])
@pytest.mark.parametrize("y_spread", [0.1, 1.0])
def test_sanitized_fuzz_long(tmp_path, estimator, y_spread):
    exe = build_nmpc_harness(_nmpc(50, 8, estimator), tmp_path, "nmpc_fuzz.c",
                             extra_flags=SANITIZE_FLAGS, opt="-O1")
    c = _fuzz(exe, 60_000, 12345, 2000, y_spread)
    assert c["qp"] > 0 and c["shifted_plan"] + c["hold"] > 0


@pytest.mark.slow
def test_sanitized_fuzz_gate_with_init_samples(tmp_path):
    """The derived innovation gate with init_samples=3 (waiting, rejection, re-acquisition in
    C) under garbage; measurements spread by 1·(1 + |y0|), about the gate's 1.16 m."""
    ctrl = _nmpc(50, 8, fallback=FallbackSettings(init_samples=3))
    exe = build_nmpc_harness(ctrl, tmp_path, "nmpc_fuzz.c", extra_flags=SANITIZE_FLAGS,
                             opt="-O1")
    c = _fuzz(exe, 20_000, 2027, 1000, 1.0)
    assert c["qp"] > 0 and c["hold"] > 0
