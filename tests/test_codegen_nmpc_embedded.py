"""The generated NMPC step on the emulated Cortex-M4 (QEMU mps2-an386) against host and Python."""

from __future__ import annotations

import os

import numpy as np
import pytest

from mpc_casadi.codegen import arm_size, arm_toolchain_available
from mpc_casadi.codegen.nmpc_embedded import (
    INSNS_PER_TICK,
    build_nmpc_cortex_m4,
    run_nmpc_bench,
    run_nmpc_qemu,
    write_nmpc_trace,
    write_nmpc_trace_file,
)
from mpc_casadi.codegen.nmpc_generator import generate_nmpc
from mpc_casadi.codegen.nmpc_runtime import build_nmpc
from mpc_casadi.delphin2 import delphin2_model
from mpc_casadi.delphin2.presets import ONBOARD_LIMITS, tank_simulator
from mpc_casadi.nmpc import NMPCController, NMPCSettings

pytestmark = pytest.mark.embedded

R = np.array([1.0, 0.0])
STEPS = 30
MIB = 1 << 20
#: |u_M4 - u_Python| bounds. double: the replay of a double step (measured 1.8e-15);
#: float: measured 1.0e-6 N on this trace (see test_codegen_nmpc.FLOAT_TOL's reasoning).
TOL = {"double": 1e-9, "float": 1e-4}


@pytest.fixture(scope="module", autouse=True)
def toolchain():
    if not arm_toolchain_available():
        if os.environ.get("CI"):
            pytest.fail("CI is set but arm-none-eabi-gcc / qemu-system-arm are missing")
        pytest.skip("ARM cross toolchain or qemu-system-arm not installed")


def _nmpc() -> NMPCController:
    s = NMPCSettings(Np=50, dt=0.1, Nc=8, output_weight=[20.0, 50.0], solver="rti")
    return NMPCController(delphin2_model(), s, ONBOARD_LIMITS, backend="daqp",
                          x0=[0, 0, 0, 0, 0.7, 0.7], u0=[0.7, 0.7])  # the derived gate


@pytest.fixture(scope="module")
def python_trace():
    """A Python RTI closed loop with a NaN sample and two outliers (gate rejects)."""
    py, sim = _nmpc(), tank_simulator()
    y, ys, us = sim.measure(), [], []
    for k in range(STEPS):
        if k == 8:
            y = np.full(2, np.nan)
        if k in (15, 16):
            y = np.array([4.0, 0.0])
        ys.append(np.array(y))
        u = py.make_step(y, R)
        us.append(u)
        y = sim.make_step(u)
    assert py.counters.invalid_measurement == 3
    return np.array(ys), np.array(us)


def _replay(tmp_path, precision: str, python_trace, opt: str, host: bool):
    ys, us = python_trace
    ctrl = _nmpc()
    bundle = generate_nmpc(ctrl, tmp_path / "b", precision=precision)
    rs = np.tile(R, (len(ys), 1))
    elf, objs = build_nmpc_cortex_m4(bundle, write_nmpc_trace(bundle, ctrl, ys, rs),
                                     tmp_path / "prog.elf", opt=opt)
    run = run_nmpc_qemu(elf, 2, timeout=600)
    u_host = None
    if host:  # the same bundle built for the host, replayed by nmpc_bench.c
        exe = build_nmpc(bundle, tmp_path / "bench", shared=False, opt=opt,
                         extra_sources=(bundle.folder / "nmpc_bench.c",))
        u_host, _ = run_nmpc_bench(
            exe, write_nmpc_trace_file(tmp_path / "t.txt", ctrl, ys, rs), len(ys))
    return run, u_host, us, arm_size(elf), objs


def _check(precision: str, run, u_host, us, size, objs) -> None:
    assert run.u.shape == (STEPS, 2) and run.real_bytes == (4 if precision == "float" else 8)
    assert np.max(np.abs(run.u - us)) <= TOL[precision]
    if u_host is not None:  # the same C on x86-64: measured equal or within 4e-15 (double)
        assert np.max(np.abs(run.u - u_host)) <= (1e-12 if precision == "double" else 1e-6)
    assert np.all(run.source == 0) and np.all(run.gate[[15, 16]] == 1)
    assert np.all(run.gate[np.r_[0:15, 17:STEPS]] == 0)
    ins = run.instructions
    assert np.all(ins > 10 * INSNS_PER_TICK)  # the counter ran
    # the emulated board: 4 MiB code, 4 MiB RAM; the step's static memory and stack
    assert size["text"] + size["data"] < 4 * MIB and size["data"] + size["bss"] < 4 * MIB
    assert 0 < run.stack_bytes < 16 * 1024
    assert 0 < objs["text"] < size["text"]
    print(f"\n{precision}: ELF {size}, step objects {objs}, stack {run.stack_bytes} B, "
          f"instructions/step median {np.median(ins):.0f} max {ins.max()}, "
          f"max |u_M4 - u_py| {np.max(np.abs(run.u - us)):.2e}")


def test_float_step_on_cortex_m4(tmp_path, python_trace):
    run, u_host, us, size, objs = _replay(tmp_path, "float", python_trace, "-O1", host=False)
    _check("float", run, u_host, us, size, objs)
    # float fits a typical M4 part (1 MiB flash, 192 KiB RAM) with this trace
    assert size["text"] + size["data"] < MIB
    assert size["data"] + size["bss"] + run.stack_bytes < 192 * 1024


@pytest.mark.slow
@pytest.mark.parametrize("precision", ["double", "float"])
def test_cortex_m4_matches_host_build(tmp_path, python_trace, precision):
    run, u_host, us, size, objs = _replay(tmp_path, precision, python_trace, "-O2", host=True)
    _check(precision, run, u_host, us, size, objs)
