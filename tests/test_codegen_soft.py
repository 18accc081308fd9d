"""Generated C (Hildreth variant) with soft output constraints against the Python controller."""

from __future__ import annotations

import subprocess
from dataclasses import dataclass

import numpy as np
import pytest

from mpc_casadi.codegen import (
    SANITIZE_FLAGS,
    CompiledController,
    build_executable,
    build_shared,
    generate,
    write_trace_file,
)
from mpc_casadi.codegen.build import parse_trace_output
from mpc_casadi.core.constraints import SoftOutputConstraints
from mpc_casadi.core.errors import CodegenError
from mpc_casadi.delphin2.c_trace import Trace, errors, record, replay
from mpc_casadi.delphin2.presets import PAPER_FIG2, delphin2_controller
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.shell.fallback import FallbackSettings

STEPS = 600
SOFT = SoftOutputConstraints([-np.inf, -np.inf], [1.05, np.inf])  # depth ≤ 1.05 m, ρ = 1e4
# ρ = 10: the same limit with a float-friendly penalty (see test_float_default_penalty_xfail)
SOFT_LOW_PENALTY = SoftOutputConstraints([-np.inf, -np.inf], [1.05, np.inf], penalty=10.0)
ENV = {"ASAN_OPTIONS": "detect_leaks=1:abort_on_error=1", "UBSAN_OPTIONS": "print_stacktrace=1"}


def soft_controller(soft: SoftOutputConstraints = SOFT) -> MPCController:
    """The paper's Fig. 2 tuning (30 Hildreth sweeps) with a soft depth ceiling."""
    return delphin2_controller(PAPER_FIG2, output_constraints=soft)


@dataclass(frozen=True)
class SoftCase:
    """A recorded closed loop and, per QP solve, what the soft rows did."""

    trace: Trace
    slack: np.ndarray  # ε of each solve
    output_multiplier: np.ndarray  # largest multiplier of the soft *output* rows (not ε ≥ 0)


def _record(soft: SoftOutputConstraints) -> SoftCase:
    ctrl = soft_controller(soft)
    form = ctrl.formulation
    labels = np.array(form.constraints.labels)
    out_rows = np.array([i for i in form.soft_rows if labels[i].startswith("y")])
    assert out_rows.size == PAPER_FIG2.settings().Np  # one y0 ≤ y_max + ε row per sample
    solve = ctrl.backend.solve
    slack, mult = [], []

    def recording_solve():
        sol = solve()
        slack.append(float(form.slacks(sol.x)[0]))
        mult.append(float(np.max(sol.info["lambda"][out_rows])))
        return sol

    ctrl.backend.solve = recording_solve
    tr = record(ctrl, STEPS)
    return SoftCase(tr, np.array(slack), np.array(mult))


@pytest.fixture(scope="module")
def cases() -> dict[str, SoftCase]:
    return {"default": _record(SOFT), "low_penalty": _record(SOFT_LOW_PENALTY)}


def _compiled(tmp_path, soft, precision):
    res = generate(soft_controller(soft), tmp_path / f"b_{precision}", precision=precision)
    return res, CompiledController(res, build_shared(res))


@pytest.mark.parametrize("name", ["default", "low_penalty"])
def test_traces_have_active_soft_rows(cases, name):
    case = cases[name]
    tr = case.trace
    assert len(tr.u) == STEPS and set(tr.sources) == {"qp"}
    assert len(case.slack) == STEPS  # one QP per step
    # the soft limit binds: the QP pays for a violation (ε > 0) on many steps, and the output
    # rows carry multipliers, so a C step that ignored q0 or Gx x would not reproduce the inputs
    assert np.sum(case.slack > 1e-6) >= 50, np.sum(case.slack > 1e-6)
    assert np.sum(case.output_multiplier > 1e-6) >= 50, np.sum(case.output_multiplier > 1e-6)
    assert max(tr.iterations) == 30


def test_double_matches_python_to_1e9(tmp_path, cases):
    tr = cases["default"].trace
    res, cc = _compiled(tmp_path, SOFT, "double")
    assert (res.dims["ndu"], res.dims["ns"], res.dims["nqp"]) == (16, 1, 17)
    out = replay(cc, tr)
    abs_err, rel_err = errors(out["u"], tr.u)
    print(f"\nsoft double: max abs {abs_err:.3g}, max rel {rel_err:.3g}")
    assert abs_err <= 1e-9, abs_err
    assert out["statuses"] == tr.statuses
    assert out["sources"] == tr.sources
    np.testing.assert_array_equal(out["iterations"], tr.iterations)


def test_float_matches_python_to_1e4_relative_low_penalty(tmp_path, cases):
    tr = cases["low_penalty"].trace
    _, cc = _compiled(tmp_path, SOFT_LOW_PENALTY, "float")
    out = replay(cc, tr)
    abs_err, rel_err = errors(out["u"], tr.u)
    print(f"\nsoft float (penalty 10): max abs {abs_err:.3g}, max rel {rel_err:.3g}")
    assert rel_err <= 1e-4, rel_err


@pytest.mark.xfail(
    strict=True,
    reason="binary32 loses this dual: the multipliers are ~1e4 (the penalty), so rounding of λ and "
    "g = Hλ is ~1e-3, while on the soft rows the ΔU part of H = G P^-1 G^T is only 7e-12 … 2.5e-2 "
    "next to the slack's 1 (quadratic=1); measured max relative error 0.70 over 600 steps",
)
def test_float_default_penalty_xfail(tmp_path, cases):
    tr = cases["default"].trace
    _, cc = _compiled(tmp_path, SOFT, "float")
    out = replay(cc, tr)
    _, rel_err = errors(out["u"], tr.u)
    print(f"\nsoft float (penalty 1e4): max rel {rel_err:.3g}")
    assert rel_err <= 1e-4, rel_err


def test_q0_and_gx_exported_only_with_soft_constraints(tmp_path):
    soft = generate(soft_controller(), tmp_path / "soft", prefix="so")
    hard = generate(delphin2_controller(PAPER_FIG2), tmp_path / "hard", prefix="ha")
    soft_data = (soft.out_dir / "so_data.c").read_text()
    hard_data = (hard.out_dir / "ha_data.c").read_text()
    assert "so_q0[" in soft_data and "so_Gx[" in soft_data
    assert "ha_q0" not in hard_data and "ha_Gx" not in hard_data
    assert "#define MPCG_HAS_Q0 1" in (soft.out_dir / "mpcg_config.h").read_text()
    assert "#define MPCG_HAS_Q0 0" in (hard.out_dir / "mpcg_config.h").read_text()
    assert (hard.dims["ns"], hard.dims["nqp"]) == (0, hard.dims["ndu"])
    with pytest.raises(CodegenError, match="variant 'hildreth' only"):
        generate(soft_controller(), tmp_path / "osqp", variant="osqp")


@pytest.mark.parametrize(
    "fallback",
    [
        {"init_samples": 3, "max_innovation": 0.5},
        {"setpoint_max": [2.5, np.inf]},
        {"setpoint_min": [0.3, -np.inf]},
    ],
    ids=["init_samples", "setpoint_max", "setpoint_min"],
)
def test_fallback_features_round_trip(tmp_path, fallback):
    """init_samples and the set-point safety range are generated and match Python to 1e-9."""
    ctrl = delphin2_controller(PAPER_FIG2, fallback=FallbackSettings(**fallback))
    tr = record(ctrl, 450, scenario="stress")
    if "init_samples" in fallback:  # exercised: the controller holds until 3 samples agree
        assert tr.sources[:2] == ["hold", "hold"] and tr.sources[2] == "qp"
    else:  # exercised: the stress set-points leave the range (3.0 m > 2.5 m, 0.0 m < 0.3 m)
        assert np.nanmax(tr.r[:, 0]) > 2.5 and np.nanmin(tr.r[:, 0]) < 0.3
    res = generate(ctrl, tmp_path / "b")
    cc = CompiledController(res, build_shared(res))
    out = replay(cc, tr)
    abs_err, _ = errors(out["u"], tr.u)
    assert abs_err <= 1e-9, abs_err
    assert out["sources"] == tr.sources


def test_sanitized_trace_replay_matches_python(tmp_path, cases):
    tr = cases["default"].trace
    res = generate(soft_controller(), tmp_path / "b")
    exe = build_executable(
        res, "harness_trace.c", tmp_path / "trace_asan", extra_flags=SANITIZE_FLAGS
    )
    trace = write_trace_file(tmp_path / "trace.txt", tr.y, tr.r)
    proc = subprocess.run(
        [str(exe)],
        stdin=trace.open(),
        capture_output=True,
        text=True,
        env=ENV,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "runtime error" not in proc.stderr and "AddressSanitizer" not in proc.stderr
    out = parse_trace_output(proc.stdout, 2)
    assert len(out["u"]) == STEPS
    abs_err, _ = errors(out["u"], tr.u)
    assert abs_err <= 1e-9, abs_err
