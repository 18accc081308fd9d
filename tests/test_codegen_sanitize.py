"""Generated C under AddressSanitizer/UBSan: closed-loop replay and a short fuzz run."""

from __future__ import annotations

import dataclasses
import subprocess

import numpy as np
import pytest

from mpc_casadi.codegen import SANITIZE_FLAGS, build_executable, generate, write_trace_file
from mpc_casadi.codegen.build import parse_trace_output
from mpc_casadi.delphin2.c_trace import errors, record
from mpc_casadi.delphin2.presets import ONBOARD, PAPER_FIG2, delphin2_controller
from mpc_casadi.qp.solvers.hildreth import HildrethSettings
from mpc_casadi.shell.fallback import FallbackSettings

ENV = {"ASAN_OPTIONS": "detect_leaks=1:abort_on_error=1", "UBSAN_OPTIONS": "print_stacktrace=1"}


def _stress():
    return delphin2_controller(
        dataclasses.replace(PAPER_FIG2, constrained_moves=None),
        backend_settings=HildrethSettings(max_iter=30, tol=1e-20, warm_start=False),
        fallback=FallbackSettings(max_primal_residual=1e-3, max_innovation=0.5),
    )


@pytest.mark.parametrize("case", ["fig2_step", "stress"])
def test_sanitized_trace_replay_matches_python(tmp_path, case):
    ctrl = delphin2_controller(PAPER_FIG2) if case == "fig2_step" else _stress()
    tr = record(ctrl, 600, scenario="step" if case == "fig2_step" else "stress")
    res = generate(ctrl, tmp_path / "b")
    exe = build_executable(res, "harness_trace.c", tmp_path / "trace_asan",
                           extra_flags=SANITIZE_FLAGS)
    trace = write_trace_file(tmp_path / "trace.txt", tr.y, tr.r)
    proc = subprocess.run([str(exe)], stdin=trace.open(), capture_output=True, text=True,
                          env=ENV, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "runtime error" not in proc.stderr and "AddressSanitizer" not in proc.stderr
    out = parse_trace_output(proc.stdout, 2)
    assert len(out["u"]) == 600
    abs_err, _ = errors(out["u"], tr.u)
    assert abs_err <= 1e-9


@pytest.mark.parametrize("precision", ["double", "float"])
def test_sanitized_fuzz_stays_inside_limits(tmp_path, precision):
    ctrl = delphin2_controller(ONBOARD)
    res = generate(ctrl, tmp_path / "b", precision=precision)
    exe = build_executable(res, "harness_fuzz.c", tmp_path / "fuzz", extra_flags=SANITIZE_FLAGS)
    proc = subprocess.run([str(exe), "20000", "7", "500"], capture_output=True, text=True,
                          env=ENV, timeout=120, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]
    counts = dict(line.split() for line in proc.stdout.splitlines())
    counts = {k: int(v) for k, v in counts.items()}
    assert counts["steps"] == 20000 and counts["violations"] == 0 and counts["errors"] == 0
    assert counts["qp"] + counts["shifted_plan"] + counts["hold"] == 20000
    # the random inputs reached the fallback paths, not only clean solves
    assert counts["hold"] > 0 and counts.get("status_8", 0) > 0  # invalid_input (no set-point)
    assert np.isfinite(list(counts.values())).all()
