"""The "osqp" variant: the condensed QP solved by OSQP's own embedded C code generation."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import scipy.sparse as sp

from mpc_casadi.codegen.condensed_export import add_qp_data, condensed_qp
from mpc_casadi.core.errors import CodegenError, ValidationError

OSQP_DIR = "osqp"
"""Sub-directory of the bundle that holds OSQP's generated sources."""


def embedded_settings(settings: Any = None) -> Any:
    """OSQP settings usable by embedded code (``parameters="vectors"``).

    Polishing is not part of OSQP's embedded code and adaptive ρ needs a refactorisation that
    embedded mode 1 (``parameters="vectors"``) cannot do, so both are switched off; the fixed ρ
    is the settings' ``rho`` field (OSQP's default 0.1), or ``osqp_rho`` of
    :func:`~mpc_casadi.codegen.generate`, which overrides it. The variant solves the condensed
    QP (ΔU only, the one the Hildreth variant solves): on the Delphin2 presets ρ = 0.1 converges
    in 25–100 iterations per step at eps 1e-6, where the sparse formulation (states as
    variables, Np = 100) ran into the 20000-iteration cap on every step. Returns an
    :class:`~mpc_casadi.qp.solvers.osqp_.OSQPSettings`.

    Without settings the tolerances are eps_abs = eps_rel = 1e-9 (the rest OSQP's defaults):
    without polishing, ADMM stopped at 1e-6 fails the toolkit's gap/complementarity check on
    many steps (measured, tank closed loop, 300 steps: 59 SOLVED_INACCURATE on ONBOARD, 277 on
    PAPER_FIG2), at 1e-9 none does, for at most 50 / 125 iterations (1e-6: 50 / 75).
    """
    from mpc_casadi.qp.solvers.osqp_ import OSQPSettings

    if settings is None:
        settings = OSQPSettings(eps_abs=1e-9, eps_rel=1e-9)
    if not isinstance(settings, OSQPSettings):
        raise ValidationError(
            f"osqp_settings must be OSQPSettings, got {type(settings).__name__}"
        )
    if settings.time_limit > 0:
        raise CodegenError("OSQP embedded code has no time limit; use time_limit=0")
    return dataclasses.replace(settings, polishing=False, adaptive_rho=False, verbose=False)


def export_osqp(spec: Any, out: Path) -> tuple[dict[str, int], list[Path], list[Path]]:
    """Export stage of the OSQP variant: data arrays and OSQP's generated solver.

    Returns
    -------
    tuple
        Extra dimensions, the vendor (OSQP) C sources, and the include directories.

    """
    import osqp

    c = spec.controller
    settings = embedded_settings(
        spec.osqp if spec.osqp is not None
        else (c.backend.settings if c.backend_name == "osqp" else None)
    )
    rho = spec.config.pop("_osqp_rho", None)
    if rho is not None:
        settings = dataclasses.replace(settings, rho=float(rho))
    qp = condensed_qp(spec)
    template, st = qp.template, qp.stacked
    # OSQP's embedded solver, set up exactly like OSQPBackend._setup
    solver = osqp.OSQP(algebra="builtin")
    solver.setup(
        P=sp.triu(sp.csc_matrix(template.P), format="csc"), q=template.q,
        A=sp.csc_matrix(st.C), l=st.lo, u=st.up, **settings.native(),
    )
    odir = out / OSQP_DIR
    solver.codegen(
        str(odir), parameters="vectors", extension_name=None, force_rewrite=True,
        use_float=spec.precision == "float", prefix=f"{spec.prefix}_osqp_",
    )
    for junk in ("emosqp.c", "Makefile"):
        (odir / junk).unlink(missing_ok=True)
    vendor = sorted((odir / "src").glob("*.c")) + sorted(odir.glob("*workspace.c"))
    includes = [out, odir, odir / "inc" / "public", odir / "inc" / "private"]
    from mpc_casadi.qp.solvers.osqp_ import STATUS_MAP

    verify, top = add_qp_data(spec, qp, STATUS_MAP)
    spec.config.update(
        CHECK_DUAL=int(bool(verify.check_dual)), WARM_START=int(bool(settings.warm_start)),
        STATUS_MAP_SIZE=top, OSQP_SOLVER=f"{spec.prefix}_osqp_solver",
        OSQP_WORKSPACE_HEADER=f'"{spec.prefix}_osqp_workspace.h"',
    )
    spec.settings.update(
        {f"osqp_{k}": v for k, v in dataclasses.asdict(settings).items()},
        eps_rel=float(verify.eps_rel), eps_gap_rel=float(verify.eps_gap_rel),
        eps_abs=float(verify.eps_abs), check_dual=bool(verify.check_dual),
    )
    spec.osqp = settings
    spec.settings["osqp_rho"] = float(settings.rho)
    nz, nm = template.n, st.m_ineq
    extra = {"nz": nz, "ncon": nm, "ncon_alloc": max(nm, 1), "ntmp": max(nz, nm, 1)}
    return extra, vendor, includes
