"""Every script in examples/ runs on its own, writes where it is told and prints what it shows."""

import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples").glob("*.py"))

# what each example must write into --out, and lines its output must contain
EXPECTED = {
    "linear_mpc_own_model": (["closed_loop.png", "closed_loop.csv"], ["limit violations 0"]),
    "delphin2_onboard": (["onboard_dive.png", "onboard_dive.csv"],
                         ["unconstrained loop: stable True", "thrust limit violations 0"]),
    "nmpc_ekf_two_tanks": (["two_tanks.png", "two_tanks.csv"], ["limit violations 0"]),
    "compare_backends": (["crossval.png", "closed_loop_compare.png", "crossval_backends.csv",
                          "crossval_rows.csv", "closed_loop_compare.csv"],
                         ["CrossvalResult:", "columns:", "fallbk"]),
    "codegen_c_step": (["c_closed_loop.png", "motor/Makefile", "motor/motor.h"],
                       ["compile_controller closed loop:", "limit violations 0"]),
    "parameter_study": (["robustness_maps.png", "summary.csv"], ["9 cases (9 run"]),
}


def test_the_examples_are_the_documented_ones():
    assert {p.stem for p in EXAMPLES} == set(EXPECTED)
    docs = (ROOT / "docs" / "examples.md").read_text()
    readme = (ROOT / "README.md").read_text()
    for p in EXAMPLES:
        assert f"../examples/{p.name}" in docs, p.name  # its source is included on the page
        assert f"examples/{p.name}" in readme, p.name
        text = p.read_text()
        assert text.startswith('"""') and "--out" in text and "results/examples/" in text


@pytest.mark.parametrize("script", EXAMPLES, ids=lambda p: p.stem)
def test_example_runs_alone(script, tmp_path):
    if script.stem == "codegen_c_step" and (shutil.which("gcc") is None
                                            or shutil.which("make") is None):
        pytest.skip("needs gcc and make")
    out = tmp_path / "out"
    env = dict(os.environ, MPLBACKEND="Agg")
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, str(script), "--out", str(out)], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=240)
    wall = time.perf_counter() - start
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    files, lines = EXPECTED[script.stem]
    for name in files:
        assert (out / name).stat().st_size > 0, name
    for line in lines:
        assert line in proc.stdout, line
    assert not (tmp_path / "results").exists()  # nothing written outside --out
    assert wall < 120, f"{script.name} took {wall:.0f} s"
    check = CHECKS.get(script.stem)
    if check:
        check(proc.stdout)


def _linear(text):
    final = float(re.search(r"final angle (\S+) rad \(set-point 0.5\)", text).group(1))
    assert abs(final - 0.5) < 5e-3  # offset-free on the heavier motor


def _nmpc(text):
    offsets = dict(re.findall(r"EKF '(\w+)'\s*: mean offset over the last 60 s (\S+) mm", text))
    assert abs(float(offsets["input"])) < 3.0  # the disturbance state removes the model error
    assert abs(float(offsets["none"])) > 20.0  # without it the error shows as an offset


def _codegen(text):
    double = float(re.search(r"double C vs Python: max \|Δu\| over 150 steps (\S+)", text).group(1))
    assert double < 1e-9
    flt = float(re.search(r"float  C vs Python: max \|Δu\| over 150 steps (\S+)", text).group(1))
    assert flt < 0.05


def _compare(text):
    assert re.search(r"agree with qpsolvers:quadprog on every problem: \d+/\d+", text)
    loop_table = text[text.index("scenario: DC motor"):]
    for name in ("hildreth", "qpsolvers:daqp"):
        row = re.search(rf"^{re.escape(name)}\s+(\d+)/(\d+)\s", loop_table, re.M)
        assert row and row.group(1) == row.group(2), name  # agrees on every replayed QP


def _study(text):
    assert "0 failed" in text
    pct = float(re.search(r"largest overshoot (\S+) %", text).group(1))
    assert 0.0 < pct < 100.0


CHECKS = {"linear_mpc_own_model": _linear, "nmpc_ekf_two_tanks": _nmpc,
          "codegen_c_step": _codegen, "compare_backends": _compare, "parameter_study": _study}
