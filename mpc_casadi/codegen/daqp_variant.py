"""The "daqp" variant: the condensed QP solved by DAQP's vendored C with static workspaces."""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any

from mpc_casadi.codegen.condensed_export import add_qp_data, condensed_qp
from mpc_casadi.core.errors import CodegenError, ValidationError
from mpc_casadi.core.status import SolverStatus

DAQP_DIR = "daqp"
"""Sub-directory of the bundle that holds DAQP's C sources (with its LICENSE and NOTICE)."""
DAQP_VERSION = "0.11.0"
"""Version of the vendored sources (``mpc_casadi/codegen/daqp_csrc``)."""
FLAG_OFFSET = 8
"""DAQP's exit flags run from −8 to 5: ``status_map[flag + FLAG_OFFSET]``."""


def daqp_settings(controller: Any, settings: Any = None) -> Any:
    """The :class:`~mpc_casadi.qp.solvers.daqp_.DaqpSettings` the generated step uses.

    ``settings`` if given, else the controller's when it runs the DAQP backend, else DAQP's
    defaults. The generated step has no clock: a ``time_limit`` raises :class:`CodegenError`.
    """
    from mpc_casadi.qp.solvers.daqp_ import DaqpBackend, DaqpSettings

    if settings is None:
        b = controller.backend
        settings = b.settings if isinstance(b, DaqpBackend) else DaqpSettings()
    if not isinstance(settings, DaqpSettings):
        raise ValidationError(f"daqp_settings must be DaqpSettings, got {type(settings).__name__}")
    if settings.time_limit > 0:
        raise CodegenError(
            f"the generated DAQP step has no clock: time_limit={settings.time_limit!r} is not "
            "supported (use iter_limit as the budget, time_limit=0.0)"
        )
    return settings


def vendor_files() -> list[str]:
    """Names of DAQP's vendored files (sources, headers, LICENSE, NOTICE)."""
    root = resources.files("mpc_casadi.codegen").joinpath("daqp_csrc")
    code = sorted(p.name for p in root.iterdir() if p.name.endswith((".c", ".h")))
    return [*code, "LICENSE", "NOTICE"]


def export_daqp(spec: Any, out: Path) -> tuple[dict[str, int], list[Path], list[Path]]:
    """Export stage of the DAQP variant: data arrays, settings and DAQP's C sources.

    Returns
    -------
    tuple
        Extra dimensions, the vendor (DAQP) C sources, and the include directories.

    """
    from mpc_casadi.qp.solvers.daqp_ import STATUS_MAP

    if spec.precision != "double":
        raise CodegenError(
            "variant 'daqp' is generated in double precision only (not supported yet: float)"
        )
    c = spec.controller
    settings = daqp_settings(c, spec.config.pop("_daqp_settings", None))
    qp = condensed_qp(spec)
    if not c.backend.convex:
        raise CodegenError("the QP is not convex; DAQP's step cannot be generated")
    # an infeasibility claim the C step cannot certify (no LP on board) is UNKNOWN there
    native = {f: (SolverStatus.UNKNOWN if f == -1 else st) for f, st in STATUS_MAP.items()}
    verify, top = add_qp_data(spec, qp, native, FLAG_OFFSET)
    spec.scalars += [
        ("daqp_primal_tol", float(settings.primal_tol)),
        ("daqp_dual_tol", float(settings.dual_tol)),
        ("daqp_eps_prox", float(settings.eps_prox)),
    ]
    if int(settings.iter_limit) > 2**31 - 1:
        raise CodegenError("iter_limit exceeds the C int range")
    spec.config.update(
        CHECK_DUAL=int(bool(verify.check_dual)), WARM_START=int(bool(settings.warm_start)),
        STATUS_MAP_SIZE=top, DAQP_FLAG_OFFSET=FLAG_OFFSET,
        DAQP_ITER_LIMIT=int(settings.iter_limit),
    )
    spec.settings.update(
        {f"daqp_{k}": v for k, v in settings.native().items()},
        daqp_warm_start=bool(settings.warm_start), daqp_version=DAQP_VERSION,
        eps_rel=float(verify.eps_rel), eps_gap_rel=float(verify.eps_gap_rel),
        eps_abs=float(verify.eps_abs), check_dual=bool(verify.check_dual),
    )
    ddir = out / DAQP_DIR
    ddir.mkdir(parents=True, exist_ok=True)
    root = resources.files("mpc_casadi.codegen").joinpath("daqp_csrc")
    vendor = []
    for name in vendor_files():
        dst = ddir / name
        dst.write_text(root.joinpath(name).read_text())
        if name.endswith(".c"):
            vendor.append(dst)
    return {"nz": qp.template.n, "ncon": qp.stacked.m_ineq}, vendor, [out, ddir]
