"""The generated NMPC step on the emulated Cortex-M4 (QEMU mps2-an386): trace, ELF, run, parse."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from mpc_casadi.codegen.build import ARM_CC, CORTEX_M4_FLAGS, QEMU, _run, arm_size_objects
from mpc_casadi.codegen.nmpc_generator import NMPCBundle
from mpc_casadi.core.errors import CodegenError

#: QEMU's instruction counting: ``shift=0`` runs every instruction in 1 ns of virtual time, so
#: the board's SysTick (processor clock :data:`MPS2_SYSCLK_HZ`) advances once per
#: :data:`INSNS_PER_TICK` instructions.
ICOUNT = ("-icount", "shift=0")
MPS2_SYSCLK_HZ = 25_000_000
INSNS_PER_TICK = 1_000_000_000 // MPS2_SYSCLK_HZ
#: Flags of the ELF (the host run time's numerics: no FMA contraction).
M4_FLAGS = (*CORTEX_M4_FLAGS, "-std=c99", "-ffp-contract=off", "-ffunction-sections",
            "-fdata-sections")


def _real_array(name: str, values: Any, precision: str) -> str:
    v = np.asarray(values, dtype=float).reshape(-1)
    sfx = "f" if precision == "float" else ""
    conv = np.float32 if precision == "float" else float
    body = ", ".join(f"{float(conv(x))!r}{sfx}" if np.isfinite(x) else "NAN" for x in v)
    return f"const nmpc_real {name}[{max(1, v.size)}] = {{{body or '0'}}};\n"


def write_nmpc_trace(bundle: NMPCBundle, ctrl: Any, y: Any, r: Any) -> Path:
    """Write ``nmpc_trace.c``: ``ctrl``'s initial state (as after ``reset()``) and a trace.

    ``y`` (steps × measurements; NaN: no measurement that step) and ``r`` (steps × outputs,
    finite), in the bundle's real type. The harness screens only for non-finite samples.
    """
    d = bundle.dims
    y = np.atleast_2d(np.asarray(y, dtype=float))
    r = np.atleast_2d(np.asarray(r, dtype=float))
    if y.shape[1] != d["NMEAS"] or r.shape[1] != d["NY"] or y.shape[0] != r.shape[0]:
        raise CodegenError(f"trace shapes y {y.shape}, r {r.shape} do not fit the step")
    if not (np.isfinite(r).all() and np.all(np.isfinite(y) | np.isnan(y))):
        raise CodegenError("the embedded trace holds infinite samples or non-finite set-points")
    Z, U = ctrl.trajectory
    p = bundle.precision
    text = ["/* nmpc_trace.c: initial state and a measurement trace (generated). */\n",
            '#include <math.h>\n#include "nmpc_config.h"\n',
            f"const int nmpc_trace_steps = {y.shape[0]};\n",
            _real_array("nmpc_trace_z0", ctrl.estimator.z_hat, p),
            _real_array("nmpc_trace_u0", ctrl.u, p),
            _real_array("nmpc_trace_Z0", Z, p),
            _real_array("nmpc_trace_U0", U, p),
            _real_array("nmpc_trace_y", y, p),
            _real_array("nmpc_trace_r", r, p)]
    path = bundle.folder / "nmpc_trace.c"
    path.write_text("".join(text))
    return path


def write_nmpc_trace_file(path: str | Path, ctrl: Any, y: Any, r: Any) -> Path:
    """Write the text trace of the host harness ``nmpc_bench.c`` (same content as above)."""
    y = np.atleast_2d(np.asarray(y, dtype=float))
    r = np.atleast_2d(np.asarray(r, dtype=float))
    Z, U = ctrl.trajectory
    rows = [ctrl.estimator.z_hat, ctrl.u, Z.reshape(-1), U.reshape(-1)]
    text = [" ".join(repr(float(v)) for v in row) for row in rows]
    text.append(str(y.shape[0]))
    text += [" ".join(repr(float(v)) for v in (*yk, *rk)) for yk, rk in zip(y, r, strict=True)]
    Path(path).write_text("\n".join(text) + "\n")
    return Path(path)


def run_nmpc_bench(exe: str | Path, trace: str | Path, steps: int,
                   repeats: int = 1) -> tuple[np.ndarray, dict[str, float]]:
    """Run the host harness on a trace: the inputs of the first pass and its timing lines."""
    out = _run([str(exe), str(trace), str(int(repeats))], timeout=600).split("\n")
    u = np.array([[float(v) for v in line.split()] for line in out[:steps]])
    stats = {k: float(v) for k, v in (ln.split() for ln in out[steps:] if ln.strip())}
    return u, stats


def build_nmpc_cortex_m4(bundle: NMPCBundle, trace: Path, out: str | Path,
                         opt: str = "-O2") -> tuple[Path, dict[str, int]]:
    """Cross-compile the step, the trace and ``nmpc_embedded.c`` into an ELF for mps2-an386.

    Hard float (``-mfloat-abi=hard -mfpu=fpv4-sp-d16``: single precision in hardware, double
    in software), the startup code and linker script of the linear flow, semihosting. Returns
    the ELF and the summed ``text/data/bss`` of the step's own objects (CasADi functions, the
    step, DAQP; before the linker drops unused sections, so an upper bound).
    """
    root = resources.files("mpc_casadi.codegen").joinpath("csrc")
    folder = bundle.folder
    for name in ("nmpc_embedded.c", "arm_startup.c", "arm_mps2_an386.ld"):
        with resources.as_file(root.joinpath(name)) as src:
            shutil.copy(src, folder / name)
    inc = ["-I", str(folder), "-I", str(folder / "daqp")]
    obj_dir = folder / f"obj_m4_{Path(out).stem}"
    obj_dir.mkdir(exist_ok=True)
    objs = []
    for src in bundle.sources:
        obj = obj_dir / (src.stem + ".o")
        _run([ARM_CC, *M4_FLAGS, opt, *bundle.cflags, *inc, "-c", str(src), "-o", str(obj)],
             timeout=900)
        objs.append(obj)
    _run([ARM_CC, *M4_FLAGS, opt, *bundle.cflags, *inc, str(folder / "nmpc_embedded.c"),
          str(trace), str(folder / "arm_startup.c"), *map(str, objs), "-nostartfiles",
          f"-T{folder / 'arm_mps2_an386.ld'}", "--specs=rdimon.specs", "-Wl,--gc-sections",
          "-lm", "-o", str(out)], timeout=600)
    return Path(out), arm_size_objects(objs)


@dataclass(frozen=True)
class M4Run:
    """Parsed output of one replay on QEMU."""

    u: np.ndarray
    source: np.ndarray
    gate: np.ndarray
    exitflag: np.ndarray
    iterations: np.ndarray
    ticks: np.ndarray
    stack_bytes: int
    real_bytes: int

    @property
    def instructions(self) -> np.ndarray:
        """Instructions per step (SysTick ticks × :data:`INSNS_PER_TICK`, ±40)."""
        return self.ticks * INSNS_PER_TICK


def run_nmpc_qemu(elf: str | Path, nu: int, timeout: float = 300) -> M4Run:
    """Run the replay ELF on ``qemu-system-arm -M mps2-an386 -icount shift=0``; parse it."""
    text = _run([QEMU, "-M", "mps2-an386", "-nographic", "-semihosting", *ICOUNT, "-kernel",
                 str(elf)], timeout=timeout)
    rows = [ln.split() for ln in text.splitlines() if ln.startswith("U ")]
    stack = [ln.split() for ln in text.splitlines() if ln.startswith(("STACK ", "BEGIN "))]
    if not rows or len(stack) != 2 or "END" not in text:
        raise CodegenError(f"unexpected output of the NMPC replay:\n{text[:2000]}")
    a = np.array([[float(v) for v in row[1:]] for row in rows])
    return M4Run(u=a[:, 6:6 + nu], source=a[:, 1].astype(int), gate=a[:, 2].astype(int),
                 exitflag=a[:, 3].astype(int), iterations=a[:, 4].astype(int),
                 ticks=a[:, 5].astype(int), stack_bytes=int(stack[1][1]),
                 real_bytes=int(stack[0][2]))


__all__ = ["ICOUNT", "INSNS_PER_TICK", "M4Run", "build_nmpc_cortex_m4", "run_nmpc_bench",
           "run_nmpc_qemu", "write_nmpc_trace", "write_nmpc_trace_file"]
