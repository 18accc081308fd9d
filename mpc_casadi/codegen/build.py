"""Compile generated bundles: host shared library, host executables, Cortex-M4 ELF for QEMU."""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mpc_casadi.codegen.cformat import c_array
from mpc_casadi.codegen.generator import CodegenResult, copy_fixed
from mpc_casadi.core.errors import CodegenError

STRICT_FLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2")
"""Flags of the library's own sources (the project's C standard)."""
VENDOR_FLAGS = ("-std=c99", "-O2", "-w")
"""Flags of third-party generated sources (OSQP's embedded code, CasADi's model functions)."""
SANITIZE_FLAGS = ("-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-g",
                  "-fno-omit-frame-pointer")
CORTEX_M4_FLAGS = ("-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16")
ARM_CC = "arm-none-eabi-gcc"
QEMU = "qemu-system-arm"


def _run(cmd: Sequence[str], cwd: Path | None = None, timeout: float = 300) -> str:
    try:
        proc = subprocess.run(
            list(cmd), cwd=cwd, capture_output=True, text=True, timeout=timeout, check=False
        )
    except FileNotFoundError as exc:
        raise CodegenError(f"compiler/tool not found: {cmd[0]}") from exc
    except subprocess.TimeoutExpired as exc:
        raise CodegenError(f"timed out after {timeout} s: {' '.join(cmd)}") from exc
    if proc.returncode != 0:
        raise CodegenError(
            f"command failed ({proc.returncode}): {' '.join(cmd)}\n{proc.stdout}\n{proc.stderr}"
        )
    return proc.stdout


def _includes(result: CodegenResult) -> list[str]:
    return [f"-I{d}" for d in result.include_dirs]


def compile_objects(
    result: CodegenResult,
    obj_dir: str | Path,
    *,
    cc: str = "gcc",
    extra_flags: Sequence[str] = (),
    strict_flags: Sequence[str] = STRICT_FLAGS,
    vendor_flags: Sequence[str] = VENDOR_FLAGS,
) -> list[Path]:
    """Compile every library source of a bundle into objects (own code with ``strict_flags``).

    Returns
    -------
    list of Path
        The object files.

    """
    obj_dir = Path(obj_dir)
    obj_dir.mkdir(parents=True, exist_ok=True)
    objs = []
    for src, flags in [(s, strict_flags) for s in result.sources] + [
        (s, vendor_flags) for s in result.vendor_sources
    ]:
        rel = src.relative_to(result.out_dir).as_posix().replace("/", "__")
        obj = obj_dir / (rel[:-2] + ".o")
        _run([cc, *flags, *extra_flags, *_includes(result), "-c", str(src), "-o", str(obj)])
        objs.append(obj)
    return objs


def build_shared(
    result: CodegenResult,
    out: str | Path | None = None,
    *,
    cc: str = "gcc",
    extra_flags: Sequence[str] = (),
) -> Path:
    """Compile the bundle into a host shared library (``-fPIC``) for :class:`CompiledController`.

    Parameters
    ----------
    result
        What :func:`generate` returned.
    out
        Path of the ``.so`` (default ``<out_dir>/build/lib<prefix>.so``).
    cc
        Host C compiler.
    extra_flags
        Added to every compile (e.g. ``("-O3",)``).

    """
    build = result.out_dir / "build"
    objs = compile_objects(result, build / "obj_so", cc=cc, extra_flags=("-fPIC", *extra_flags))
    so = Path(out) if out is not None else build / f"lib{result.prefix}.so"
    _run([cc, "-shared", "-o", str(so), *map(str, objs), "-lm"])
    return so


def build_executable(
    result: CodegenResult,
    harness: str,
    out: str | Path,
    *,
    cc: str = "gcc",
    extra_flags: Sequence[str] = (),
    extra_sources: Sequence[Path] = (),
) -> Path:
    """Compile the library plus one harness main (``harness_trace.c``, ``harness_fuzz.c``, ...).

    ``extra_flags`` go to every compile and the link (e.g. :data:`SANITIZE_FLAGS`).
    """
    harness_src = copy_fixed([harness], result.out_dir)[0]
    copy_fixed(["fuzz_rng.h"], result.out_dir)  # the fuzz drivers' random values (shared)
    tag = Path(out).stem
    objs = compile_objects(result, result.out_dir / "build" / f"obj_{tag}", cc=cc,
                           extra_flags=extra_flags)
    srcs = [harness_src, *extra_sources]
    _run([cc, *STRICT_FLAGS, *extra_flags, *_includes(result), *map(str, srcs), *map(str, objs),
          "-lm", "-o", str(out)])
    return Path(out)


# ------------------------------------------------------------------------------------------------
# traces and the embedded target
# ------------------------------------------------------------------------------------------------
def write_trace_file(path: str | Path, y: np.ndarray, r: np.ndarray) -> Path:
    """Write a text trace: first line ``steps ny``, then one line ``y... r...`` per step."""
    y = np.atleast_2d(np.asarray(y, dtype=float))
    r = np.atleast_2d(np.asarray(r, dtype=float))
    if y.shape != r.shape:
        raise CodegenError(f"y and r traces must have the same shape, got {y.shape} / {r.shape}")
    lines = [f"{y.shape[0]} {y.shape[1]}"]
    for yk, rk in zip(y, r, strict=True):
        lines.append(" ".join(repr(float(v)) for v in (*yk, *rk)))
    Path(path).write_text("\n".join(lines) + "\n")
    return Path(path)


def write_trace_source(result: CodegenResult, y: np.ndarray, r: np.ndarray) -> Path:
    """Embed a closed-loop trace (measurements and set-points) as generated C data.

    Writes ``<prefix>_trace.c`` with ``<prefix>_trace_steps`` and row-major arrays
    ``<prefix>_trace_y``/``<prefix>_trace_r`` in the bundle's precision (used by
    ``harness_embedded.c``).
    """
    y = np.atleast_2d(np.asarray(y, dtype=float))
    r = np.atleast_2d(np.asarray(r, dtype=float))
    p = result.prefix
    real = f"{p}_real"
    text = "\n\n".join(
        [
            f"/* {p}_trace.c: a recorded closed-loop trace (generated; do not edit). */",
            f'#include <math.h>\n#include "{p}.h"',
            f"const int {p}_trace_steps = {y.shape[0]};",
            c_array(f"{p}_trace_y_data", y, result.precision, real),
            c_array(f"{p}_trace_r_data", r, result.precision, real),
            f"const {real}* const {p}_trace_y = {p}_trace_y_data;",
            f"const {real}* const {p}_trace_r = {p}_trace_r_data;",
        ]
    )
    path = result.out_dir / f"{p}_trace.c"
    path.write_text(text + "\n")
    return path


def arm_toolchain_available() -> bool:
    """Return True when ``arm-none-eabi-gcc`` and ``qemu-system-arm`` are on PATH."""
    return shutil.which(ARM_CC) is not None and shutil.which(QEMU) is not None


def build_cortex_m4(
    result: CodegenResult, trace: Path, out: str | Path, *, opt: str = "-O2"
) -> Path:
    """Cross-compile the bundle, a trace and the semihosting harness into an ELF for mps2-an386.

    Uses the startup code (vector table, reset handler enabling the FPU) and linker script
    (code at 0x0, RAM at 0x20000000) from the package's ``csrc`` and ``--specs=rdimon.specs``.
    """
    startup, ld = copy_fixed(["arm_startup.c", "arm_mps2_an386.ld"], result.out_dir)
    flags = (*CORTEX_M4_FLAGS, opt, "-ffunction-sections", "-fdata-sections")
    strict = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic")
    objs = compile_objects(
        result, result.out_dir / "build" / f"obj_arm_{Path(out).stem}", cc=ARM_CC,
        extra_flags=flags, strict_flags=strict, vendor_flags=("-std=c99", "-w"),
    )
    harness = copy_fixed(["harness_embedded.c"], result.out_dir)[0]
    _run([
        ARM_CC, *strict, *flags, *_includes(result), str(harness), str(trace), str(startup),
        *map(str, objs), "-nostartfiles", f"-T{ld}", "--specs=rdimon.specs",
        "-Wl,--gc-sections", "-lm", "-o", str(out),
    ])
    return Path(out)


def arm_size(elf: str | Path) -> dict[str, int]:
    """Return ``{"text", "data", "bss"}`` bytes from ``arm-none-eabi-size``."""
    text = _run(["arm-none-eabi-size", str(elf)])
    vals = text.strip().splitlines()[-1].split()
    return {"text": int(vals[0]), "data": int(vals[1]), "bss": int(vals[2])}


def arm_size_objects(objs: Sequence[Path]) -> dict[str, int]:
    """Sum of ``.text/.data/.bss`` over object files (the library alone, without libc/harness)."""
    text = _run(["arm-none-eabi-size", *map(str, objs)])
    tot = {"text": 0, "data": 0, "bss": 0}
    for ln in text.strip().splitlines()[1:]:
        vals = ln.split()
        tot["text"] += int(vals[0])
        tot["data"] += int(vals[1])
        tot["bss"] += int(vals[2])
    return tot


def run_qemu(elf: str | Path, timeout: float = 120) -> str:
    """Run an ELF on ``qemu-system-arm -M mps2-an386`` with semihosting; return its stdout."""
    return _run(
        [QEMU, "-M", "mps2-an386", "-nographic", "-semihosting", "-kernel", str(elf)],
        timeout=timeout,
    )


def parse_trace_output(text: str, nu: int) -> dict[str, np.ndarray]:
    """Parse harness output lines ``U k rc status iterations source u...``."""
    rows = [ln.split() for ln in text.splitlines() if ln.startswith("U ")]
    if not rows:
        raise CodegenError(f"no 'U' lines in the program output:\n{text[:2000]}")
    arr = np.array([[float(v) for v in r[1:]] for r in rows])
    return {
        "k": arr[:, 0].astype(int), "rc": arr[:, 1].astype(int),
        "status": arr[:, 2].astype(int), "iterations": arr[:, 3].astype(int),
        "source": arr[:, 4].astype(int), "u": arr[:, 5 : 5 + nu],
    }


def nm_undefined(objs: Sequence[Path], nm: str = "nm") -> set[str]:
    """Undefined symbols referenced by the object files (``nm -u``)."""
    out = _run([nm, "-u", *map(str, objs)])
    return {ln.split()[-1] for ln in out.splitlines() if ln.strip() and not ln.endswith(":")}


def nm_defined(objs: Sequence[Path], nm: str = "nm") -> set[str]:
    """Global symbols defined by the object files."""
    out = _run([nm, "-g", "--defined-only", *map(str, objs)])
    return {ln.split()[-1] for ln in out.splitlines() if len(ln.split()) == 3}


def env_ci() -> bool:
    """Return True when running under CI (env ``CI`` set and non-empty)."""
    return bool(os.environ.get("CI"))
