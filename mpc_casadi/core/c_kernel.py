"""Small C kernels built once per machine into a cache folder and loaded with ctypes."""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

#: Compiler flags of every kernel: strict IEEE (no contraction), position-independent.
KERNEL_FLAGS = ("-std=c99", "-O2", "-ffp-contract=off", "-fPIC", "-shared")


def cache_dir() -> Path:
    """Folder of the compiled kernels (``MPC_CASADI_CACHE``, else ``~/.cache/mpc_casadi``)."""
    root = os.environ.get("MPC_CASADI_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "mpc_casadi"
    )
    return Path(root)


def load_kernel(source: str, stem: str, entry_points: tuple[str, ...]) -> ctypes.CDLL | None:
    """Build ``source`` once into the cache (named by its hash) and load it; None when unavailable.

    Parameters
    ----------
    source
        The C source of the kernel.
    stem
        The library's file-name stem (``<stem>_<hash>.so``) and the source file's name.
    entry_points
        Functions of the library, each ``int f(void *)``: their ctypes signatures are set.

    Returns
    -------
    ctypes.CDLL or None
        The library; None when ``MPC_CASADI_PURE_PYTHON`` is set, no C compiler (``$CC``, ``cc``,
        ``gcc``) is found, or the build fails — the callers then use their NumPy code.

    """
    if os.environ.get("MPC_CASADI_PURE_PYTHON"):
        return None
    cc = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if cc is None:
        return None
    digest = hashlib.sha256(source.encode()).hexdigest()[:16]
    target = cache_dir() / f"{stem}_{digest}.so"
    try:
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
                src = Path(tmp) / f"{stem}.c"
                src.write_text(source)
                out = Path(tmp) / target.name
                subprocess.run(
                    [cc, *KERNEL_FLAGS, str(src), "-o", str(out), "-lm"],
                    check=True, capture_output=True, timeout=60,
                )
                os.replace(out, target)
        lib = ctypes.CDLL(str(target))
    except (OSError, subprocess.SubprocessError):
        return None
    for name in entry_points:
        fn = getattr(lib, name)
        fn.argtypes = [ctypes.c_void_p]
        fn.restype = ctypes.c_int
    return lib
