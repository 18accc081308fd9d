"""The condensed QP's data for the C variants that hand it to a vendored solver (OSQP, DAQP)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mpc_casadi.codegen.cformat import finite_array
from mpc_casadi.core.errors import CodegenError
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.linear.formulation import CondensedFormulation, SparseFormulation


def condensed_formulation(controller: Any) -> CondensedFormulation:
    """The condensed formulation of a controller (the QP the Hildreth variant solves)."""
    form = controller.formulation
    return form.condensed if isinstance(form, SparseFormulation) else form


@dataclass
class CondensedQP:
    """The condensed QP of a controller, checked for the shape the generated step expects."""

    formulation: CondensedFormulation
    template: Any  # the QPProblem template
    stacked: Any  # its stacked rows (mpc_casadi.qp.solvers._common.Stacked)
    G: np.ndarray


def condensed_qp(spec: Any) -> CondensedQP:
    """The controller's condensed QP; a CodegenError unless it has only general inequality rows."""
    from mpc_casadi.qp.solvers._common import stack

    cond = condensed_formulation(spec.controller)
    template = cond.template()
    st = stack(template)
    nz, nm = template.n, st.m_ineq
    if st.m_eq or st.n_box or nz != spec.dims["ndu"] or nm != spec.dims["nm"]:
        raise CodegenError("unexpected condensed problem (equalities, box rows or slacks)")
    return CondensedQP(cond, template, st, template.G if nm else np.zeros((0, nz)))


def add_qp_data(spec: Any, qp: CondensedQP, status_map: dict[int, SolverStatus],
                flag_offset: int = 0) -> tuple[Any, int]:
    """Add the QP data, the native-status table and the verification tolerances to ``spec``.

    ``status_map`` maps the library's native flags (shifted by ``flag_offset`` to index the C
    table from 0) to :class:`SolverStatus`. Returns the controller's ``VerifySettings`` and the
    table's size; a CodegenError unless the verification rule is ``"full"`` (the one in C).
    """
    verify = spec.controller.backend.verify
    if verify.rule != "full":
        raise CodegenError(
            "the generated step implements VerifySettings(rule='full') only, got "
            f"rule={verify.rule!r}"
        )
    statuses = list(SolverStatus)
    top = max(status_map) + flag_offset + 1
    smap = np.full(top, statuses.index(SolverStatus.UNKNOWN), dtype=int)
    for flag, status in status_map.items():
        smap[flag + flag_offset] = statuses.index(status)
    spec.arrays += [
        ("Fq", finite_array("Fq", qp.formulation.Fq)),
        ("Rq", finite_array("Rq", qp.formulation.Rq)),
        ("G", finite_array("G", qp.G)),
        ("P", finite_array("P", qp.template.P)),
    ]
    spec.int_arrays.append(("status_map", smap, "int"))
    spec.scalars += [
        ("eps_rel", float(verify.eps_rel)),
        ("eps_gap_rel", float(verify.eps_gap_rel)),
        ("eps_abs", float(verify.eps_abs)),
    ]
    return verify, top
