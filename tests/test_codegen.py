"""Generated C (Hildreth variant) against the Python controller: round trip, symbols, API, model."""

from __future__ import annotations

import ctypes
import dataclasses
import shutil
import subprocess

import numpy as np
import pytest

from mpc_casadi.codegen import CompiledController, build_shared, compile_objects, generate
from mpc_casadi.codegen.build import nm_defined, nm_undefined
from mpc_casadi.core.errors import CodegenError, ValidationError
from mpc_casadi.delphin2.c_trace import errors, record, replay
from mpc_casadi.delphin2.presets import ONBOARD, PAPER_FIG2, delphin2_controller
from mpc_casadi.qp.solvers.hildreth import HildrethSettings
from mpc_casadi.shell.fallback import FallbackSettings

PRESETS = {"onboard": ONBOARD, "fig2": PAPER_FIG2}


def stress_controller(warm_start: bool):
    """Every move constrained, 30 sweeps that rarely converge, a residual-checked fallback."""
    return delphin2_controller(
        dataclasses.replace(PAPER_FIG2, constrained_moves=None),
        backend_settings=HildrethSettings(max_iter=30, tol=1e-20, warm_start=warm_start),
        fallback=FallbackSettings(max_primal_residual=1e-3, max_innovation=0.5),
    )


@pytest.fixture(scope="module")
def traces():
    out = {name: record(delphin2_controller(t), 600) for name, t in PRESETS.items()}
    for ws in (True, False):
        out[f"stress_ws{int(ws)}"] = record(stress_controller(ws), 600, scenario="stress")
    return out


def _compiled(tmp_path_factory, controller, precision, prefix="mpc"):
    d = tmp_path_factory.mktemp(f"cg_{prefix}_{precision}")
    res = generate(controller, d, prefix=prefix, precision=precision)
    return res, CompiledController(res, build_shared(res))


@pytest.mark.parametrize("preset", list(PRESETS))
def test_double_matches_python_to_1e9(tmp_path_factory, traces, preset):
    tr = traces[preset]
    _, cc = _compiled(tmp_path_factory, delphin2_controller(PRESETS[preset]), "double")
    out = replay(cc, tr)
    abs_err, _ = errors(out["u"], tr.u)
    assert abs_err <= 1e-9, abs_err
    assert out["statuses"] == tr.statuses
    assert out["sources"] == tr.sources
    np.testing.assert_array_equal(out["iterations"], tr.iterations)


@pytest.mark.parametrize("preset", list(PRESETS))
def test_float_matches_python_to_1e4_relative(tmp_path_factory, traces, preset):
    tr = traces[preset]
    _, cc = _compiled(tmp_path_factory, delphin2_controller(PRESETS[preset]), "float")
    out = replay(cc, tr)
    _, rel_err = errors(out["u"], tr.u)
    assert rel_err <= 1e-4, rel_err


@pytest.mark.parametrize("warm_start", [True, False])
def test_stress_trace_same_statuses_sources_iterations(tmp_path_factory, traces, warm_start):
    tr = traces[f"stress_ws{int(warm_start)}"]
    # the trace must exercise the solver's hard paths, or this test proves little
    assert "max_iter" in tr.statuses and max(tr.iterations) == 30
    assert np.any(~np.isfinite(tr.y)) and np.any(~np.isfinite(tr.r))
    assert tr.reacquired >= 1 and tr.invalid_measurements > np.sum(~np.isfinite(tr.y[:, 0]))
    if not warm_start:
        assert "shifted_plan" in tr.sources and "hold" in tr.sources
    _, cc = _compiled(tmp_path_factory, stress_controller(warm_start), "double", prefix="st")
    out = replay(cc, tr)
    abs_err, _ = errors(out["u"], tr.u)
    assert abs_err <= 1e-9, abs_err
    assert out["statuses"] == tr.statuses
    assert out["sources"] == tr.sources
    np.testing.assert_array_equal(out["iterations"], tr.iterations)


def test_objects_have_no_heap_and_only_prefixed_symbols(tmp_path):
    res = generate(delphin2_controller(ONBOARD), tmp_path / "b", prefix="auv")
    objs = compile_objects(res, tmp_path / "obj")
    undefined = nm_undefined(objs)
    assert not undefined & {"malloc", "calloc", "realloc", "free"}, undefined
    defined = nm_defined(objs)
    assert defined and all(s.startswith("auv_") for s in defined), sorted(defined)
    assert "auv_step" in defined and "auv_data" in defined


def test_invalid_input_raise_policy(tmp_path):
    c = delphin2_controller(PAPER_FIG2, fallback=FallbackSettings(on_invalid_input="raise"))
    res = generate(c, tmp_path / "b")
    cc = CompiledController(res, build_shared(res))
    u1 = cc.make_step([0.1, 0.0], [1.0, 0.0])
    with pytest.raises(CodegenError, match="error code -2"):
        cc.make_step([np.nan, 0.0], [1.0, 0.0])
    with pytest.raises(ValidationError):
        c.make_step([np.nan, 0.0], [1.0, 0.0])
    # nothing changed: the next valid step matches Python's second valid step
    c.reset()
    c.make_step([0.1, 0.0], [1.0, 0.0])
    np.testing.assert_allclose(cc.make_step([0.12, 0.01], [1.0, 0.0]),
                               c.make_step([0.12, 0.01], [1.0, 0.0]), rtol=0, atol=1e-9)
    assert u1.shape == (2,)


def test_argument_validation(tmp_path):
    c = delphin2_controller(ONBOARD)
    with pytest.raises(ValidationError, match=r"precision must be one of \['double', 'float'\]"):
        generate(c, tmp_path, precision="half")
    with pytest.raises(
        ValidationError, match=r"variant must be one of \['hildreth', 'osqp', 'daqp'\]"
    ):
        generate(c, tmp_path, variant="qpoases")
    with pytest.raises(CodegenError, match="prefix must match"):
        generate(c, tmp_path, prefix="9bad")
    with pytest.raises(CodegenError, match="reserved"):
        generate(c, tmp_path, prefix="int")
    with pytest.raises(ValidationError, match="MPCController"):
        generate(object(), tmp_path)
    osqp_ctrl = delphin2_controller(dataclasses.replace(ONBOARD, backend="osqp"))
    with pytest.raises(CodegenError, match="backend='hildreth'"):
        generate(osqp_ctrl, tmp_path)


def test_bundle_builds_with_its_makefile(tmp_path):
    res = generate(delphin2_controller(ONBOARD), tmp_path / "b", prefix="ex")
    names = {p.name for p in res.files}
    assert {"ex.h", "ex_dims.h", "ex_data.c", "main.c", "Makefile", "CMakeLists.txt"} <= names
    data_c = (res.out_dir / "ex_data.c").read_text()
    assert data_c.count("static const ex_real ex_") >= 10
    subprocess.run(["make", "-s", "-C", str(res.out_dir)], check=True, capture_output=True)
    out = subprocess.run([str(res.out_dir / "ex_example")], check=True, capture_output=True,
                         text=True).stdout
    assert out.count("step ") == 10 and "status 0" in out
    if shutil.which("cmake"):
        b = tmp_path / "cm"
        subprocess.run(["cmake", "-S", str(res.out_dir), "-B", str(b)], check=True,
                       capture_output=True)
        subprocess.run(["cmake", "--build", str(b)], check=True, capture_output=True)


def test_casadi_model_functions_compiled(tmp_path):
    import casadi as ca

    from mpc_casadi.codegen.model_codegen import rk4_step
    from mpc_casadi.delphin2.model import delphin2_model

    model = delphin2_model(thruster_lag=True)
    c = delphin2_controller(PAPER_FIG2)
    res = generate(c, tmp_path / "b", include_model=model)
    assert res.model_functions == ("mpc_model_f", "mpc_model_g", "mpc_model_step")
    lib = CompiledController(res, build_shared(res))._lib
    x = np.array([0.8, 0.05, 0.1, -0.02, 2.0, 3.0])
    u = np.array([2.5, 3.5])
    dbl = ctypes.POINTER(ctypes.c_double)

    def call(name, inputs, n_out):
        fn = getattr(lib, name)
        fn.restype = ctypes.c_int
        bufs = [np.ascontiguousarray(v, dtype=float) for v in inputs]
        out = np.zeros(n_out)
        arg = (dbl * len(bufs))(*[b.ctypes.data_as(dbl) for b in bufs])
        resp = (dbl * 1)(out.ctypes.data_as(dbl))
        iw = (ctypes.c_int * 64)()
        w = (ctypes.c_double * 4096)()
        assert fn(arg, resp, iw, w, 0) == 0
        return out

    np.testing.assert_allclose(call("mpc_model_f", [x, u], 6),
                               np.array(model.f(x, u)).ravel(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(call("mpc_model_g", [x], 2),
                               np.array(model.g(x)).ravel(), rtol=1e-12, atol=1e-12)
    step = rk4_step(model, c.plant.dt, 10)
    np.testing.assert_allclose(call("mpc_model_step", [x, u], 6),
                               np.array(step(x, u)).ravel(), rtol=1e-12, atol=1e-12)
    assert isinstance(step, ca.Function)
