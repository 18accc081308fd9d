"""The "osqp" variant: the sparse formulation solved by OSQP's own embedded C code generation."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from mpc_casadi.errors import CodegenError, ValidationError
from mpc_casadi.formulation import SparseFormulation
from mpc_casadi.status import SolverStatus

OSQP_DIR = "osqp"
"""Sub-directory of the bundle that holds OSQP's generated sources."""


def embedded_settings(settings: Any = None) -> Any:
    """OSQP settings usable by embedded code (``parameters="vectors"``).

    Polishing is not part of OSQP's embedded code and adaptive ρ needs a refactorisation that
    embedded mode 1 (``parameters="vectors"``) cannot do, so both are switched off; choose a
    fixed ρ instead (the settings' ``rho`` field, or ``osqp_rho`` of
    :func:`~mpc_casadi.codegen.generate`, which overrides it). Embedded mode 2
    (``"matrices"``) was tried with adaptive ρ: osqp 1.1.3's generated code then takes a different
    iterate path than the Python solver (20000 vs 6800 iterations on the same Delphin2 QP), so
    it is not used. Returns an :class:`~mpc_casadi.solvers.osqp_.OSQPSettings`.
    """
    from mpc_casadi.solvers.osqp_ import OSQPSettings

    if settings is None:
        settings = OSQPSettings()
    if not isinstance(settings, OSQPSettings):
        raise ValidationError(
            f"osqp_settings must be OSQPSettings, got {type(settings).__name__}"
        )
    if settings.time_limit > 0:
        raise CodegenError("OSQP embedded code has no time limit; use time_limit=0")
    return dataclasses.replace(settings, polishing=False, adaptive_rho=False, verbose=False)


def sparse_formulation(controller: Any) -> SparseFormulation:
    """The sparse formulation of a controller's plant, tuning and limits."""
    form = controller.formulation
    if isinstance(form, SparseFormulation):
        return form
    settings = dataclasses.replace(controller.settings, formulation="sparse")
    return SparseFormulation.build(controller.plant, settings, controller.constraints)


def _csc(prefix: str, M: np.ndarray) -> tuple[sp.csc_matrix, list[tuple[str, np.ndarray]]]:
    S = sp.csc_matrix(M)
    S.sort_indices()
    return S, [(f"{prefix}_p", S.indptr.astype(int)), (f"{prefix}_i", S.indices.astype(int))]


def export_osqp(spec: Any, out: Path) -> tuple[dict[str, int], list[Path], list[Path]]:
    """Export stage of the OSQP variant: data arrays and OSQP's generated solver.

    Returns
    -------
    tuple
        Extra dimensions, the vendor (OSQP) C sources, and the include directories.

    """
    import osqp

    from mpc_casadi.solvers._common import stack

    c = spec.controller
    settings = embedded_settings(
        spec.osqp if spec.osqp is not None
        else (c.backend.settings if c.backend_name == "osqp" else None)
    )
    rho = spec.config.pop("_osqp_rho", None)
    if rho is not None:
        settings = dataclasses.replace(settings, rho=float(rho))
    sf = sparse_formulation(c)
    aug = sf.augmented
    n = aug.nx
    ndu = sf.condensed.n_var
    nm = sf.condensed.constraints.M.shape[0]
    template = sf.template()
    st = stack(template)
    if st.m_ineq != nm or st.n_box:
        raise CodegenError("unexpected stacking of the sparse problem (box rows or wrong G)")
    # the structure the C glue relies on: q = -CtQ r per stage, b = [A x; 0]
    CtQ = -sf.qy_stack[ndu : ndu + n]
    expect_q = np.zeros_like(sf.qy_stack)
    for i in range(spec.dims["np"]):
        expect_q[ndu + i * n : ndu + (i + 1) * n] = -CtQ
    expect_b = np.zeros_like(sf.Bx0)
    expect_b[:n] = aug.A
    if not (np.array_equal(expect_q, sf.qy_stack) and np.array_equal(expect_b, sf.Bx0)):
        raise CodegenError("the sparse formulation's vector maps do not have the expected form")
    nz = template.n
    neq = template.m_eq
    Pfull, p_idx = _csc("P", template.P)
    Aeq, a_idx = _csc("Aeq", template.A)
    G = template.G[:, :ndu] if nm else np.zeros((0, ndu))
    if nm and np.any(template.G[:, ndu:]):
        raise CodegenError("constraint rows touch state variables; not supported")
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
    # status map: OSQP status_val -> index in SolverStatus
    from mpc_casadi.solvers.osqp_ import STATUS_MAP

    statuses = list(SolverStatus)
    top = max(STATUS_MAP) + 1
    smap = np.full(top, statuses.index(SolverStatus.UNKNOWN), dtype=int)
    for k, v in STATUS_MAP.items():
        smap[k] = statuses.index(v)
    verify = c.backend.verify
    spec.arrays += [
        ("negCtQ", -CtQ),
        ("Ab", aug.A.copy()),
        ("G", G),
        ("P_x", Pfull.data),
        ("Aeq_x", Aeq.data),
    ]
    spec.int_arrays += [(nm_, arr, "int") for nm_, arr in p_idx + a_idx]
    spec.int_arrays.append(("status_map", smap, "int"))
    spec.scalars += [("primal_tol", float(verify.primal_tol)), ("dual_tol", float(verify.dual_tol))]
    spec.config.update(
        CHECK_DUAL=int(bool(verify.check_dual)), WARM_START=int(bool(settings.warm_start)),
        STATUS_MAP_SIZE=top, OSQP_SOLVER=f"{spec.prefix}_osqp_solver",
        OSQP_WORKSPACE_HEADER=f'"{spec.prefix}_osqp_workspace.h"',
    )
    spec.settings.update(
        {f"osqp_{k}": v for k, v in dataclasses.asdict(settings).items()},
        primal_tol=float(verify.primal_tol), dual_tol=float(verify.dual_tol),
        check_dual=bool(verify.check_dual),
    )
    spec.osqp = settings
    spec.settings["osqp_rho"] = float(settings.rho)
    extra = {"nz": nz, "neq": neq, "ncon": nm + neq, "ncon_alloc": max(nm + neq, 1),
             "ntmp": max(nz, nm + neq, 1)}
    return extra, vendor, includes
