"""Cortex-M4 (QEMU mps2-an386) runs of the generated controller against the Python closed loop."""

from __future__ import annotations

import json
import os

import pytest

from mpc_casadi.codegen import (
    arm_size,
    arm_size_objects,
    arm_toolchain_available,
    build_cortex_m4,
    generate,
    parse_trace_output,
    run_qemu,
    write_trace_source,
)
from mpc_casadi.delphin2.c_trace import errors, record
from mpc_casadi.delphin2.presets import ONBOARD, PAPER_FIG2, delphin2_controller

pytestmark = pytest.mark.embedded

PRESETS = {"onboard": ONBOARD, "fig2": PAPER_FIG2}
TOL = {"double": ("abs", 1e-9), "float": ("rel", 1e-4)}


@pytest.fixture(scope="module", autouse=True)
def toolchain():
    if not arm_toolchain_available():
        if os.environ.get("CI"):
            pytest.fail("CI is set but arm-none-eabi-gcc / qemu-system-arm are missing "
                        "(apt: gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm)")
        pytest.skip("ARM cross toolchain or qemu-system-arm not installed")


@pytest.fixture(scope="module")
def traces():
    return {name: record(delphin2_controller(t), 600) for name, t in PRESETS.items()}


@pytest.mark.parametrize("precision", ["float", "double"])
@pytest.mark.parametrize("preset", list(PRESETS))
def test_qemu_cortex_m4_matches_python(tmp_path, traces, preset, precision):
    tr = traces[preset]
    res = generate(delphin2_controller(PRESETS[preset]), tmp_path / "b", precision=precision)
    src = write_trace_source(res, tr.y, tr.r)
    elf = build_cortex_m4(res, src, tmp_path / "prog.elf")
    out = parse_trace_output(run_qemu(elf, timeout=120), 2)
    assert len(out["u"]) == 600 and (out["rc"] == 0).all()
    abs_err, rel_err = errors(out["u"], tr.u)
    kind, tol = TOL[precision]
    assert (abs_err if kind == "abs" else rel_err) <= tol, (abs_err, rel_err)
    lib = arm_size_objects(sorted((res.out_dir / "build").glob("obj_arm_prog/*.o")))
    sizes = {"elf": arm_size(elf), "library": lib, "abs_err": abs_err, "rel_err": rel_err}
    print(f"\n{preset} {precision}: {json.dumps(sizes)}")
    assert 0 < lib["text"] < arm_size(elf)["text"]
