"""Optional C compilation of CasADi functions (code generation + the system C compiler)."""

from __future__ import annotations

import hashlib
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import casadi as ca

_CACHE: dict[str, ca.Function] = {}


def compile_function(fun: ca.Function, name: str, directory: Path | None = None) -> ca.Function:
    """Generate C for ``fun``, compile it to a shared library and load it as ``ca.external``.

    Raises
    ------
    RuntimeError
        When no C compiler is found or compilation fails.

    """
    cc = shutil.which("gcc") or shutil.which("cc") or shutil.which("clang")
    if cc is None:
        raise RuntimeError("no C compiler (gcc, cc, clang) found on PATH")
    directory = Path(directory or tempfile.mkdtemp(prefix="mpc_casadi_nmpc_"))
    directory.mkdir(parents=True, exist_ok=True)
    gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    gen.add(fun)
    gen.generate(str(directory) + "/")
    src_path = directory / f"{name}.c"
    digest = hashlib.sha1(src_path.read_bytes()).hexdigest()[:12]
    if digest in _CACHE:
        return _CACHE[digest]
    lib = directory / f"{name}_{digest}.so"
    proc = subprocess.run(
        [cc, "-O2", "-fPIC", "-shared", str(src_path), "-o", str(lib), "-lm"],
        capture_output=True, text=True, check=False,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"compiling {name} failed: {proc.stderr[-2000:]}")
    ext = ca.external(fun.name(), str(lib))
    _CACHE[digest] = ext
    return ext


def maybe_compile(fun: ca.Function, name: str, enabled: bool) -> ca.Function:
    """``compile_function`` when ``enabled``; the pure CasADi function if that fails (warned)."""
    if not enabled:
        return fun
    try:
        return compile_function(fun, name)
    except Exception as exc:  # the pure CasADi function computes the same numbers
        warnings.warn(
            f"NMPC: compiling {name} failed ({exc}); using the CasADi virtual machine",
            RuntimeWarning, stacklevel=2,
        )
        return fun
