"""The "daqp" code-generation variant: DAQP's vendored C behind the compiled run time."""

from __future__ import annotations

import dataclasses
import re
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mpc_casadi.codegen import SANITIZE_FLAGS, build_executable, generate, write_trace_file
from mpc_casadi.codegen.build import parse_trace_output
from mpc_casadi.codegen.daqp_variant import vendor_files
from mpc_casadi.codegen.runtime import compile_controller
from mpc_casadi.core.errors import CodegenError
from mpc_casadi.delphin2.c_trace import record
from mpc_casadi.delphin2.presets import PAPER_FIG2, delphin2_controller
from mpc_casadi.delphin2.scenarios import AGGRESSIVE
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.qp.solvers.daqp_ import DaqpSettings
from mpc_casadi.shell.fallback import FallbackSettings

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")


def _daqp(tuning, settings=None, **kw):
    return delphin2_controller(replace(tuning, backend="daqp"), backend_settings=settings, **kw)


def _compare(rt, trace, py_log, atol=1e-12):
    rt.reset()
    u = np.array([rt.make_step(y, r) for y, r in zip(trace.y, trace.r, strict=True)])
    np.testing.assert_allclose(u, trace.u, atol=atol, rtol=0)
    assert len(rt.log) == len(py_log)
    for a, b in zip(rt.log, py_log, strict=True):
        assert (a.status, a.source, a.iterations) == (b.status, b.source, b.iterations)
        np.testing.assert_allclose(a.du_solver, b.du_solver, atol=atol, rtol=0)
        np.testing.assert_allclose(a.x_hat, b.x_hat, atol=atol, rtol=0)
        if np.isnan(b.primal_residual):
            assert np.isnan(a.primal_residual)
        else:
            assert a.primal_residual == pytest.approx(b.primal_residual, abs=1e-12)


@pytest.mark.parametrize("case", ["dive_stress", "fig2_step", "cold"])
def test_compiled_daqp_closed_loop_equals_python(case):
    if case == "dive_stress":
        ctrl = _daqp(AGGRESSIVE)
        trace = record(ctrl, 300, "stress")
    elif case == "fig2_step":
        ctrl = _daqp(PAPER_FIG2)
        trace = record(ctrl, 300, "step")
    else:  # no warm start, a tight iteration cap: MAX_ITER steps and the fallback ladder
        ctrl = _daqp(AGGRESSIVE, DaqpSettings(warm_start=False, iter_limit=3),
                     fallback=FallbackSettings())
        trace = record(ctrl, 200, "stress")
    py_log, py_counters = list(ctrl.log), ctrl.counters
    rt = compile_controller(ctrl)
    assert rt.result.variant == "daqp"
    _compare(rt, trace, py_log)
    if case == "cold":
        # the generated step has no cold retry (FallbackSettings.cold_retry, any variant); without
        # a warm start Python's retry is the same solve again, so only its counter differs
        assert py_counters.cold_retries > 0
        assert dataclasses.replace(rt.counters, cold_retries=py_counters.cold_retries) == (
            py_counters
        )
    else:
        assert rt.counters == py_counters
    if case == "dive_stress":
        assert sum(r.iterations > 1 for r in py_log) > 50
        assert py_counters.invalid_measurement > 0 and py_counters.invalid_setpoint > 0
    if case == "cold":
        assert any(r.status.value == "max_iter" for r in py_log)


def test_bundle_vendors_daqp_with_its_licence(tmp_path):
    res = generate(_daqp(PAPER_FIG2), tmp_path / "b", variant="daqp", prefix="dq")
    ddir = tmp_path / "b" / "daqp"
    assert {p.name for p in ddir.iterdir()} == set(vendor_files())
    assert "MIT License" in (ddir / "LICENSE").read_text()
    assert "Daniel Arnström" in (ddir / "NOTICE").read_text()
    assert all(p.parent == ddir for p in res.vendor_sources)
    # static memory: the glue never calls DAQP's allocating setup or malloc
    glue = (tmp_path / "b" / "qp_daqp.c").read_text()
    code = re.sub(r"/\*.*?\*/", "", glue, flags=re.S)
    for call in ("malloc", "calloc", "setup_daqp", "allocate_daqp", "free"):
        assert call + "(" not in code, call
    assert res.settings["daqp_iter_limit"] == 1000


def test_daqp_variant_refuses_what_it_cannot_do(tmp_path):
    with pytest.raises(CodegenError, match="clock"):
        generate(_daqp(PAPER_FIG2, DaqpSettings(time_limit=0.01)), tmp_path / "a",
                 variant="daqp")
    with pytest.raises(CodegenError, match="double"):
        generate(_daqp(PAPER_FIG2), tmp_path / "b", variant="daqp", precision="float")
    ctrl = _daqp(PAPER_FIG2)
    sparse = MPCController(ctrl.plant, replace(ctrl.settings, formulation="sparse"),
                           ctrl.constraints, backend="daqp")
    with pytest.raises(CodegenError, match="condensed"):
        compile_controller(sparse)


@pytest.mark.slow
def test_daqp_step_under_sanitizers(tmp_path: Path):
    """ASan/UBSan over DAQP's C and the glue on the stress trace (≈ 15 s quiet, 40 s loaded)."""
    ctrl = _daqp(AGGRESSIVE)
    tr = record(ctrl, 200, "stress")
    res = generate(ctrl, tmp_path / "b", variant="daqp")
    exe = build_executable(res, "harness_trace.c", tmp_path / "trace_asan",
                           extra_flags=SANITIZE_FLAGS)
    trace = write_trace_file(tmp_path / "trace.txt", tr.y, tr.r)
    env = {"ASAN_OPTIONS": "detect_leaks=1:abort_on_error=1", "UBSAN_OPTIONS":
           "print_stacktrace=1"}
    proc = subprocess.run([str(exe)], stdin=trace.open(), capture_output=True, text=True,
                          env=env, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "runtime error" not in proc.stderr and "AddressSanitizer" not in proc.stderr
    u = parse_trace_output(proc.stdout, ctrl.nu)["u"]
    np.testing.assert_allclose(u, tr.u, atol=1e-12, rtol=0)
