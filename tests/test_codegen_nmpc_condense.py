"""The generated C step's condensing in fixed C (nmpc_condense.c) and DAQP's warm start."""

from __future__ import annotations

import ctypes
import shutil
import subprocess

import casadi as ca
import numpy as np
import pytest

from mpc_casadi.codegen import compile_nmpc, nmpc_condense
from mpc_casadi.codegen.nmpc_generator import generate_nmpc
from mpc_casadi.core.errors import ValidationError
from mpc_casadi.delphin2 import delphin2_model
from mpc_casadi.delphin2.presets import ONBOARD_LIMITS, tank_simulator
from mpc_casadi.nmpc import NMPCController, NMPCSettings
from mpc_casadi.nmpc.condensing import condensed_qp_function
from mpc_casadi.shell.fallback import FallbackSettings

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not installed")

X0, U0 = [0, 0, 0, 0, 0.7, 0.7], [0.7, 0.7]


def _nmpc(Np: int = 50, Nc: int = 8, **kw) -> NMPCController:
    s = NMPCSettings(Np=Np, dt=0.1, Nc=Nc, output_weight=[20.0, 50.0], solver="rti", **kw)
    # no wall-clock budget: the generated C has none, so a Python solve cut by the machine's
    # load (TIME_LIMIT → shifted plan) would part the two loops for a reason outside the test
    return NMPCController(delphin2_model(), s, ONBOARD_LIMITS, backend="daqp", x0=X0, u0=U0,
                          fallback=FallbackSettings(max_innovation=np.inf, solve_time_periods=0),
                          record=True)


def _condense_lib(ocp, folder):
    """The stage function and nmpc_condense.c alone, as a shared library (double)."""
    stage = nmpc_condense.stage_function(ocp)
    gen = ca.CodeGenerator("nmpc_funcs.c", {"with_header": True, "with_mem": False,
                                            "casadi_real": "double", "casadi_int": "int"})
    gen.add(stage)
    gen.generate(str(folder) + "/")
    srcs = nmpc_condense.write_sources(ocp, stage, folder, "double")
    lib = folder / "libcond.so"
    subprocess.run(["gcc", "-std=c99", "-O2", "-ffp-contract=off", "-shared", "-fPIC", "-I",
                    str(folder), str(folder / "nmpc_funcs.c"), *map(str, srcs), "-o", str(lib),
                    "-lm"], check=True)
    return ctypes.CDLL(str(lib))


def _packed(lib, ocp, Z, U, up):
    out = np.zeros(sum(nmpc_condense.packed_sizes(ocp).values()))
    Zc, Uc, upc = (np.ascontiguousarray(v, dtype=float) for v in (Z, U, up))
    P = ctypes.c_void_p
    arg = (P * 3)(Zc.ctypes.data, Uc.ctypes.data, upc.ctypes.data)
    res = (P * 1)(out.ctypes.data)
    assert lib.nmpc_condensed_qp(arg, res, None, None, 0) == 0
    return out


@pytest.mark.parametrize(("Np", "Nc", "state_weight"), [(50, 8, 0.0), (50, 50, 0.0),
                                                        (12, 5, 3.0)])
def test_c_condensing_gives_the_python_qp(tmp_path, Np, Nc, state_weight):
    """The packed QP equals the CasADi graph's and the reference condensing's to 1e-10."""
    kw = {"state_weight": [state_weight] * 6} if state_weight else {}
    ocp = _nmpc(Np, Nc, **kw).ocp
    rng = np.random.default_rng(3)
    Z = np.array([0.3, 0.1, 0.05, 0.02, 0.7, 0.7, 0.01, 0.02]) + 0.05 * rng.standard_normal(
        (ocp.N + 1, ocp.nz))
    U = 0.7 + 0.3 * rng.standard_normal((ocp.Nc, ocp.nu))
    up = np.array([0.65, 0.75])
    got = _packed(_condense_lib(ocp, tmp_path), ocp, Z, U, up)
    want = np.asarray(condensed_qp_function(ocp, "mx")(Z.T, U.T, up)).ravel()
    sizes = nmpc_condense.packed_sizes(ocp)
    assert got.size == want.size
    o = 0
    for name, n in sizes.items():
        a, b = want[o:o + n], got[o:o + n]
        o += n
        assert np.max(np.abs(a - b)) <= 1e-10 * max(1.0, np.max(np.abs(a))), name
    ref = ocp.condensed(ocp.linearize(Z, U), up)  # the numpy/kernel reference of the RTI
    nU, nz = ocp.n_du, ocp.nz
    H = got[: nU * nU].reshape(nU, nU)
    assert np.array_equal(H, H.T)
    assert np.max(np.abs(H - ref.P)) <= 1e-10 * np.max(np.abs(ref.P))
    q0 = got[nU * nU: nU * nU + nU]
    assert np.max(np.abs(q0 - ref.q0)) <= 1e-10 * max(1.0, np.max(np.abs(ref.q0)))
    Qz = got[nU * nU + nU: nU * nU + nU + nz * nU].reshape(nz, nU).T
    assert np.max(np.abs(Qz - ref.Qz)) <= 1e-10 * max(1.0, np.max(np.abs(ref.Qz)))


def test_shifted_rows_map_move_j_plus_1_to_move_j():
    ocp = _nmpc(20, 5).ocp
    G, h0, nu = ocp.G_in, ocp.h0_in, ocp.nu
    src = nmpc_condense.shifted_rows(ocp)
    per_move = G.shape[0] // ocp.Nc  # amplitude and rate rows, upper and lower, per input
    assert per_move == 4 * nu
    for i, s in enumerate(src):
        j = i // per_move
        if j == ocp.Nc - 1:
            assert s == -1  # the last move's rows have no source
            continue
        assert s // per_move == j + 1 and h0[s] == h0[i]
        assert np.array_equal(np.r_[G[s, nu:], np.zeros(nu)], G[i])


def test_rule_and_override():
    small, large = _nmpc(50, 8).ocp, _nmpc(50, 50).ocp
    assert nmpc_condense.chosen_impl(small) == "interval"  # measured faster at Nc·nu = 16
    assert nmpc_condense.chosen_impl(large) == "c"
    assert not nmpc_condense.warm_start(small) and nmpc_condense.warm_start(large)
    with nmpc_condense.forced("mx", warm_start=True):
        assert nmpc_condense.chosen_impl(large) == "mx" and nmpc_condense.warm_start(small)
    with pytest.raises(ValidationError, match="impl"):
        with nmpc_condense.forced("numpy"):
            pass


def _loop(py, cc, steps):
    sp, sc = tank_simulator(), tank_simulator()
    yp, yc = sp.measure(), sc.measure()
    r = np.array([1.0, 0.0])
    worst, its = 0.0, []
    for _ in range(steps):
        up, uc = py.make_step(yp, r), cc.make_step(yc, r)
        worst = max(worst, float(np.max(np.abs(up - uc))))
        its.append(cc.last_info["iterations"])
        yp, yc = sp.make_step(up), sc.make_step(uc)
    return worst, np.array(its)


def test_closed_loop_with_c_condensing_and_warm_start_agrees_with_python():
    """N = 30, Nc = 30 (60 moves): the C condensing, DAQP warm-started, against the Python RTI.

    The warm start changes DAQP's path, not the QP's solution: the inputs agree to 1e-9 and
    the C step needs fewer DAQP iterations than the Python RTI (cold) over the transient.
    """
    py = _nmpc(30, 30)
    cc = compile_nmpc(_nmpc(30, 30), opt="-O1")  # the rule: C condensing, warm start
    assert "NMPC_DAQP_WARM 1" in (cc.bundle.folder / "nmpc_config.h").read_text()
    worst, its = _loop(py, cc, 40)
    assert worst <= 1e-9
    assert cc.counters.qp == py.counters.qp == 40
    py_its = np.array([rec.iterations for rec in py.log])
    assert its.sum() < 0.5 * py_its.sum()


def test_float_step_with_c_condensing_follows_python():
    py = _nmpc(50, 20)
    with nmpc_condense.forced("c"):
        cc = compile_nmpc(_nmpc(50, 20), opt="-O1", precision="float")
    assert (cc.bundle.folder / "nmpc_condense.c").exists()
    worst, _ = _loop(py, cc, 40)
    detail = [(rec.status.name, rec.source) for rec in py.log if rec.source != "qp"]
    # test_codegen_nmpc.FLOAT_TOL's reasoning; the message names Python's non-QP steps (one
    # full-suite run under load measured 9.3 N here, standalone runs 1.9e-7 N: not explained)
    assert worst <= 1e-4, (worst, detail, cc.counters.qp)


def test_bundle_lists_the_condensing_source(tmp_path):
    with nmpc_condense.forced("c"):
        b = generate_nmpc(_nmpc(20, 20), tmp_path)
    assert tmp_path / "nmpc_condense.c" in b.sources
    assert "nmpc_condensed_qp(const nmpc_real**" in (tmp_path / "nmpc_config.h").read_text()
    assert "nmpc_cond_stage" in (tmp_path / "nmpc_funcs.h").read_text()


@pytest.mark.slow
def test_sanitized_fuzz_with_c_condensing(tmp_path):
    """Garbage y and r under ASan/UBSan: the fixed-C condensing and the warm start."""
    from mpc_casadi.codegen.nmpc_bundle import build_nmpc_harness

    with nmpc_condense.forced("c", warm_start=True):
        exe = build_nmpc_harness(_nmpc(20, 10), tmp_path, "nmpc_fuzz.c", opt="-O1",
                                 extra_flags=("-fsanitize=address,undefined",
                                              "-fno-sanitize-recover=all"))
    env = {"ASAN_OPTIONS": "detect_leaks=1:abort_on_error=1"}
    proc = subprocess.run([str(exe), "1500", "11", "300", "0.1"], capture_output=True,
                          text=True, env=env, timeout=1200, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]
    assert proc.stderr.strip() == ""
    counts = {k: int(v) for k, v in (line.split() for line in proc.stdout.splitlines())}
    assert counts["steps"] == 1500 and counts["violations"] == 0 and counts["bad_info"] == 0
    assert counts["qp"] > 750 and counts["shifted_plan"] + counts["hold"] > 0  # the ladder ran


@pytest.mark.slow
@pytest.mark.embedded
def test_float_c_condensing_on_cortex_m4(tmp_path):
    """The float step with the fixed-C condensing on the emulated M4 against the Python RTI."""
    from mpc_casadi.codegen import arm_size, arm_toolchain_available
    from mpc_casadi.codegen.nmpc_embedded import (
        build_nmpc_cortex_m4,
        run_nmpc_qemu,
        write_nmpc_trace,
    )

    if not arm_toolchain_available():
        pytest.skip("ARM cross toolchain or qemu-system-arm not installed")
    py, sim, r = _nmpc(50, 10), tank_simulator(), np.array([1.0, 0.0])
    y, ys, us = sim.measure(), [], []
    for _ in range(20):
        ys.append(np.array(y))
        us.append(py.make_step(y, r))
        y = sim.make_step(us[-1])
    with nmpc_condense.forced("c"):
        ctrl = _nmpc(50, 10)
        bundle = generate_nmpc(ctrl, tmp_path / "b", precision="float")
    rs = np.tile(r, (len(ys), 1))
    elf, _ = build_nmpc_cortex_m4(bundle, write_nmpc_trace(bundle, ctrl, ys, rs),
                                  tmp_path / "prog.elf", opt="-O1")
    run = run_nmpc_qemu(elf, 2, timeout=600)
    assert run.real_bytes == 4 and np.all(run.source == 0)
    assert np.max(np.abs(run.u - np.array(us))) <= 1e-4
    size = arm_size(elf)
    assert size["data"] + size["bss"] + run.stack_bytes < 192 * 1024  # a typical M4 part
