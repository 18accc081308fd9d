"""``mpc-casadi codegen`` of an NMPC controller: the bundle built with gcc and run, refusals."""

from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest

from mpc_casadi.cli import main

needs_gcc = pytest.mark.skipif(
    shutil.which("gcc") is None or shutil.which("make") is None, reason="gcc/make not installed"
)
#: The example's build flags in the tests: -O0 compiles fastest; no FMA contraction at any level.
FAST_CFLAGS = "-std=c99 -O0 -ffp-contract=off"

FACTORY = '''
import numpy as np

from mpc_casadi.delphin2.nmpc_study import NMPC_FIG2, delphin2_nmpc
from mpc_casadi.shell.fallback import FallbackSettings


def sqp():
    from dataclasses import replace

    return delphin2_nmpc(replace(NMPC_FIG2, solver="sqp"),
                         fallback=FallbackSettings(max_innovation=np.inf))
'''


def _python_first_steps(steps: int) -> np.ndarray:
    """The Python RTI of the ``--nmpc`` preset at the example's constant measurement and r."""
    from mpc_casadi.delphin2.nmpc_study import NMPC_FIG2, delphin2_nmpc

    ctrl = delphin2_nmpc(NMPC_FIG2)  # the preset with its derived innovation gate
    y0 = ctrl.estimator.predicted_output()
    return np.array([ctrl.make_step(y0, np.array([1.0, 0.0])) for _ in range(steps)])


def _example_inputs(text: str) -> np.ndarray:
    rows = [line.split() for line in text.splitlines() if line.startswith("step ")]
    assert rows and all(r[3] == "0" and r[5] == "1" and r[9] == "1" for r in rows), text
    return np.array([[float(v) for v in r[r.index("u") + 1:]] for r in rows])


@needs_gcc
def test_nmpc_bundle_generated_built_and_run(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CFLAGS", FAST_CFLAGS)  # read by the bundle's Makefile (CFLAGS ?=)
    out = tmp_path / "bundle"
    assert main(["codegen", "--nmpc", "--out", str(out), "--build"]) == 0
    text = capsys.readouterr().out
    assert "NMPC RTI, daqp, double" in text and "N=50, NC=8, NZ=8, NU=2, NY=2" in text
    for name in ("nmpc_step.c", "nmpc_funcs.c", "nmpc_config.h", "nmpc_init.h", "Makefile",
                 "CMakeLists.txt", "README.md", "nmpc_example.c", "daqp/LICENSE"):
        assert (out / name).is_file(), name
    assert "nmpc_step(y, y_ok, r, solve, u, info)" in (out / "README.md").read_text()
    u_c = _example_inputs(text)
    assert u_c.shape == (10, 2)
    # the C step in the bundle is the Python RTI: the same inputs to rounding
    assert np.max(np.abs(u_c - _python_first_steps(10))) <= 1e-9
    assert np.all((u_c >= 0.7) & (u_c <= 10.0))
    assert np.all(np.abs(np.diff(np.vstack([[0.7, 0.7], u_c]), axis=0)) <= 2.0 + 1e-12)


@needs_gcc
def test_nmpc_float_bundle_generated_built_and_run(tmp_path, monkeypatch, capsys):
    """--precision float: the bundle's Makefile adds DAQP's single-precision flag to any CFLAGS;
    the float step follows the double Python RTI (tolerance of tests/test_codegen_nmpc.py)."""
    monkeypatch.setenv("CFLAGS", FAST_CFLAGS)
    out = tmp_path / "bundle"
    assert main(["codegen", "--nmpc", "--out", str(out), "--build", "--precision", "float"]) == 0
    text = capsys.readouterr().out
    assert "NMPC RTI, daqp, float" in text
    assert "typedef float nmpc_real;" in (out / "nmpc_config.h").read_text()
    assert "DEFINES = -DDAQP_SINGLE_PRECISION" in (out / "Makefile").read_text()
    assert "DAQP_SINGLE_PRECISION" in (out / "CMakeLists.txt").read_text()
    assert "float precision" in (out / "README.md").read_text()
    u_c = _example_inputs(text)
    assert u_c.shape == (10, 2)
    diff = np.max(np.abs(u_c - _python_first_steps(10)))
    assert 0.0 < diff <= 1e-4  # float rounding is visible, and small
    assert np.all((u_c >= 0.7) & (u_c <= 10.0))  # the hard limits in double
    assert np.all(np.abs(np.diff(np.vstack([[0.7, 0.7], u_c]), axis=0)) <= 2.0)


@pytest.mark.slow
@needs_gcc
@pytest.mark.skipif(shutil.which("cmake") is None, reason="cmake not installed")
@pytest.mark.parametrize("precision", ["double", "float"])
def test_nmpc_bundle_builds_with_cmake(tmp_path, precision):
    out = tmp_path / "bundle"
    assert main(["codegen", "--nmpc", "--out", str(out), "--precision", precision]) == 0
    build = tmp_path / "build"
    for cmd in (["cmake", "-S", str(out), "-B", str(build)],
                ["cmake", "--build", str(build)]):
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900, check=False)
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    run = subprocess.run([str(build / "nmpc_example"), "3", "1.0", "0.0"], capture_output=True,
                         text=True, timeout=60, check=False)
    assert run.returncode == 0
    tol = 1e-9 if precision == "double" else 1e-4  # float: tests/test_codegen_nmpc.py
    assert np.max(np.abs(_example_inputs(run.stdout) - _python_first_steps(3))) <= tol


@pytest.mark.parametrize("extra, message", [
    (["--variant", "osqp"], "--variant osqp"),
    (["--with-model"], "--with-model"),
    (["--prefix", "auv"], "--prefix"),
    (["--osqp-rho", "0.2"], "--osqp-* options"),
])
def test_nmpc_options_it_lacks_are_one_line_usage_errors(tmp_path, capsys, extra, message):
    out = tmp_path / "b"
    assert main(["codegen", "--nmpc", "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not available for an NMPC controller" in err
    assert message in err and not out.exists()


def test_expand_needs_an_nmpc(tmp_path, capsys):
    assert main(["codegen", "--expand", "--out", str(tmp_path / "b")]) == 2
    assert "--expand is for an NMPC controller" in capsys.readouterr().err


@pytest.mark.parametrize("factory, message", [
    ("sqp", "solver 'sqp'"),
])
def test_nmpc_outside_the_c_scope_is_a_one_line_error(tmp_path, monkeypatch, capsys, factory,
                                                      message):
    pkg = tmp_path / "nmpcpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "make.py").write_text(FACTORY)
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "b"
    assert main(["codegen", "--controller", f"nmpcpkg.make:{factory}", "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert err.startswith("mpc-casadi codegen: error: CodegenError: ") and message in err
    assert "not supported in generated C yet" in err and not out.exists()
