"""The generated C step's condensing in fixed C: a CasADi stage function and a blocked recursion."""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Iterator
from importlib import resources
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import scipy.sparse as sp

from mpc_casadi.core.errors import ValidationError

#: The CasADi function the fixed C calls once per interval (emitted into ``nmpc_funcs.c``).
STAGE = "nmpc_cond_stage"
#: The fixed C source (``csrc/``) and the generated data header it includes.
SOURCE, DATA_HEADER = "nmpc_condense.c", "nmpc_condense_data.h"
#: The condensing constructions of the generated C step (:func:`c_condensing` chooses).
IMPLS = ("c", "interval", "mx")

#: The fixed-C condensing is used for ``Nc·nu > C_MIN_MOVES`` moves; at and below it the
#: interval graph (straight-line SX code that also drops structural ones). Measured, the
#: function alone in a C loop (Delphin2, N = 50, gcc -O3, load 2.8–3.0,
#: ``experiments/nmpc_codegen/condensing_bench.py``): Nc·nu = 16, fixed C 75–79 µs against the
#: interval graph's 59 µs; Nc·nu = 32, 96 (one run 157) against 113–126 µs. README section
#: "Fast C condensing (branch ccondense)".
C_MIN_MOVES = 16

#: Whether the generated C step starts DAQP from the last solve's working set shifted by one
#: move (``NMPC_DAQP_WARM``): ``"auto"`` where the fixed-C condensing is chosen
#: (``Nc·nu >`` :data:`C_MIN_MOVES`), True or False everywhere. The QP's solution is the same
#: (closed loops agree with the Python RTI to 1e-9), DAQP's iteration counts are not those of
#: the (cold) Python backend, so small sizes, whose records are compared iteration for
#: iteration, stay cold. Measured (Delphin2, N = 50, 300 steps): Nc = 50, mean DAQP
#: iterations 22.4 → 2.6 (first 60 steps 51.7 → 5.8); Nc = 8, 3.7 → 1.6. README section
#: "Fast C condensing (branch ccondense)".
DAQP_WARM_START: bool | str = "auto"

_FORCED: list[tuple[str | None, bool | None]] = []


@contextlib.contextmanager
def forced(impl: str | None = None, warm_start: bool | None = None) -> Iterator[None]:
    """Override the condensing (``impl``, :data:`IMPLS`) and the warm start within the block.

    None keeps the rule's choice; for measurements and tests.

    Not thread-safe (a module-level override).
    """
    if impl is not None and impl not in IMPLS:
        raise ValidationError(f"impl must be one of {IMPLS}, got {impl!r}")
    _FORCED.append((impl, warm_start))
    try:
        yield
    finally:
        _FORCED.pop()


def warm_start(ocp: Any) -> bool:
    """Whether ``ocp``'s generated C step warm-starts DAQP (:data:`DAQP_WARM_START`)."""
    ws = _FORCED[-1][1] if _FORCED else None
    if ws is not None:
        return bool(ws)
    if DAQP_WARM_START == "auto":
        return c_condensing(ocp)
    return bool(DAQP_WARM_START)


def _sx_ok(ocp: Any) -> bool:
    from mpc_casadi.nmpc.condensing import _on_sx

    return _on_sx(ocp.step_jac) and _on_sx(ocp.dyn.output_jac_p)


def chosen_impl(ocp: Any) -> str:
    """The condensing of ``ocp``'s generated C step: ``"c"``, ``"interval"`` or ``"mx"``.

    ``"c"`` (this module) for ``Nc·nu >`` :data:`C_MIN_MOVES` when the interval Jacobians
    evaluate on SX symbols; otherwise :func:`~mpc_casadi.nmpc.condensing.condensing_graph`'s
    choice. :func:`forced` overrides.
    """
    from mpc_casadi.nmpc.condensing import condensing_graph

    impl = _FORCED[-1][0] if _FORCED else None
    if impl is None:
        impl = "c" if ocp.n_du > C_MIN_MOVES and _sx_ok(ocp) else condensing_graph(ocp)
    if impl == "c" and not _sx_ok(ocp):
        raise ValidationError("the C condensing needs interval Jacobians that evaluate on SX")
    return impl


def c_condensing(ocp: Any) -> bool:
    """Whether the generated C step of ``ocp`` condenses in fixed C (:func:`chosen_impl`)."""
    return chosen_impl(ocp) == "c"


def stage_function(ocp: Any) -> ca.Function:
    """``nmpc_cond_stage(z, z_next, u) -> (a, A, B, y, C)``: one interval's linearisation.

    ``a = f(z, u) - z_next``, ``A, B`` the interval Jacobians and ``y, C`` the output and its
    Jacobian at ``z_next``, on SX symbols so that the outputs keep only structural nonzeros.
    """
    nz, nu = ocp.nz, ocp.nu
    z, zn, u = ca.SX.sym("z", nz), ca.SX.sym("z_next", nz), ca.SX.sym("u", nu)
    zf, A, B = ocp.step_jac(z, u, ca.SX(0, 1))
    y, C = ocp.dyn.output_jac_p(zn, ca.SX(0, 1))
    outs = [ca.densify(zf - zn), ca.sparsify(A), ca.sparsify(B), ca.densify(y), ca.sparsify(C)]
    return ca.Function(STAGE, [z, zn, u], outs, ["z", "z_next", "u"], ["a", "A", "B", "y", "C"])


def packed_sizes(ocp: Any) -> dict[str, int]:
    """The blocks of the packed QP column (the layout of ``condensed_qp_function``)."""
    N, nz, ny, nU = ocp.N, ocp.nz, ocp.ny, ocp.n_du
    return {"H": nU * nU, "Q0": nU, "QZ": nz * nU, "QR": ny * nU, "W": N * (nU + nz + 1) * nz,
            "H0": int(ocp.G_in.shape[0])}


def _arr(name: str, values: Any, ctype: str) -> str:
    v = np.asarray(values).reshape(-1)
    if ctype == "int":
        body = ", ".join(str(int(x)) for x in v) or "0"
    else:
        body = ", ".join(repr(float(x)) for x in v) or "0.0"
    return f"static const {ctype} {name}[{max(1, v.size)}] = {{{body}}};\n"


def _csr(name: str, M: np.ndarray) -> str:
    S = sp.csr_matrix(np.asarray(M, dtype=float))
    S.eliminate_zeros()
    return (_arr(f"nmpc_cs_{name}_rp", S.indptr, "int") + _arr(f"nmpc_cs_{name}_ci", S.indices,
            "int") + _arr(f"nmpc_cs_{name}_v", S.data, "nmpc_cs_real"))


def _csc(name: str, sparsity: ca.Sparsity) -> str:
    return (_arr(f"nmpc_cs_{name}_colind", sparsity.colind(), "int")
            + _arr(f"nmpc_cs_{name}_row", sparsity.row(), "int"))


def data_header(ocp: Any, stage: ca.Function, precision: str) -> str:
    """``nmpc_condense_data.h``: dimensions, weights, sparsity patterns, constant input terms."""
    N, Nc, nz, nu, ny, nx = ocp.N, ocp.Nc, ocp.nz, ocp.nu, ocp.ny, ocp.nx
    nU = ocp.n_du
    if np.any(np.diff(ocp.cidx) < 0):
        raise ValidationError("the C condensing needs non-decreasing move indices")
    sizes = packed_sizes(ocp)
    offs = np.cumsum([0, *sizes.values()])
    D, Rbar, Wubar = np.asarray(ocp.D), np.asarray(ocp.Rbar), np.asarray(ocp.Wubar)
    Ku = D.T @ (Rbar[:, None] * D) + np.diag(Wubar)  # gu = Ku u + Kp u_prev + k0
    E0 = np.zeros((nU, nu))
    E0[:nu, :] = np.eye(nu)
    Kp = -D.T @ (Rbar[:, None] * E0)
    k0 = -Wubar * np.tile(ocp.u_ref, Nc)
    Hu = sp.coo_matrix(np.asarray(ocp.Hu, dtype=float))
    m = int(ocp.G_in.shape[0])
    dims = {"N": N, "NC": Nc, "NZ": nz, "NU": nu, "NY": ny, "NX": nx, "NQP": nU, "NM": m,
            "NPACKED": int(offs[-1]), "WEIGH": int(np.any(ocp.Wx > 0)),
            "NNZ_A": stage.sparsity_out(1).nnz(), "NNZ_B": stage.sparsity_out(2).nnz(),
            "NNZ_C": stage.sparsity_out(4).nnz(), "NNZ_HU": int(Hu.nnz),
            "SZ_ARG": stage.sz_arg(), "SZ_RES": stage.sz_res(), "SZ_IW": stage.sz_iw(),
            "SZ_W": stage.sz_w()}
    lines = ["/* Generated by mpc_casadi.codegen.nmpc_condense: the C condensing's data. */\n",
             "#ifndef NMPC_CONDENSE_DATA_H\n#define NMPC_CONDENSE_DATA_H\n",
             f"typedef {precision} nmpc_cs_real;\n"]
    lines += [f"#define NMPC_CS_{k} {v}\n" for k, v in dims.items()]
    lines += [f"#define NMPC_CS_OFF_{k} {int(o)}\n" for k, o in zip(sizes, offs[:-1],
                                                                     strict=True)]
    lines.append(_arr("nmpc_cs_cidx", ocp.cidx, "int"))
    lines.append(_arr("nmpc_cs_Qw", np.asarray(ocp.Qw).reshape(-1), "nmpc_cs_real"))
    lines.append(_arr("nmpc_cs_Wx", ocp.Wx, "nmpc_cs_real"))
    lines.append(_arr("nmpc_cs_xref", ocp.x_ref, "nmpc_cs_real"))
    lines.append(_arr("nmpc_cs_k0", k0, "nmpc_cs_real"))
    lines.append(_arr("nmpc_cs_h0", ocp.h0_in, "nmpc_cs_real"))
    lines += [_csc("A", stage.sparsity_out(1)), _csc("B", stage.sparsity_out(2)),
              _csc("C", stage.sparsity_out(4))]
    lines += [_arr("nmpc_cs_Hu_ri", Hu.row, "int"), _arr("nmpc_cs_Hu_ci", Hu.col, "int"),
              _arr("nmpc_cs_Hu_v", Hu.data, "nmpc_cs_real")]
    lines += [_csr("Ku", Ku), _csr("Kp", Kp), _csr("Gp", ocp.Gam_in), _csr("G", ocp.G_in)]
    lines.append("#endif\n")
    return "".join(lines)


def shifted_rows(ocp: Any) -> np.ndarray:
    """For each input row, the row whose state it takes after a shift by one move (-1: none).

    Row ``i'`` takes row ``i``'s when ``i``'s coefficients moved one move earlier are ``i'``'s
    and both have the same constant bound: the bound and rate rows of move ``j + 1`` become
    those of move ``j``; the rows of the last move have no source.
    """
    G, h0 = np.asarray(ocp.G_in, dtype=float), np.asarray(ocp.h0_in, dtype=float)
    nu = ocp.nu
    src = np.full(G.shape[0], -1, dtype=int)
    for i in range(G.shape[0]):
        g = np.concatenate([G[i, nu:], np.zeros(nu)])
        if not np.any(g):
            continue
        hit = np.nonzero(np.all(G == g, axis=1) & (h0 == h0[i]) & (src < 0))[0]
        if hit.size:
            src[hit[0]] = i
    return src


def config_lines(ocp: Any, c_condensing: bool, warm: bool) -> str:
    """The lines ``nmpc_config.h`` carries for this module.

    The fixed-C condensing's declaration (CasADi's calling convention) and the warm start's
    row map.
    """
    out = ""
    if c_condensing:
        out += ("#define NMPC_C_CONDENSING 1 /* nmpc_condense.c: the condensed QP in fixed C */\n"
                "int nmpc_condensed_qp(const nmpc_real** arg, nmpc_real** res, int* iw, "
                "nmpc_real* w, int mem);\n")
    if warm:
        out += "#define NMPC_DAQP_WARM 1 /* DAQP from the shifted working set */\n"
        out += _arr("nmpc_ws_src", shifted_rows(ocp), "int")
    return out


def write_sources(ocp: Any, stage: ca.Function, folder: Path, precision: str) -> tuple[Path, ...]:
    """Write ``nmpc_condense_data.h`` and copy ``nmpc_condense.c`` into ``folder``."""
    folder = Path(folder)
    (folder / DATA_HEADER).write_text(data_header(ocp, stage, precision))
    root = resources.files("mpc_casadi.codegen").joinpath("csrc")
    with resources.as_file(root.joinpath(SOURCE)) as src:
        shutil.copy(src, folder / SOURCE)
    return (folder / SOURCE,)


__all__ = [
    "C_MIN_MOVES",
    "DAQP_WARM_START",
    "IMPLS",
    "STAGE",
    "c_condensing",
    "chosen_impl",
    "config_lines",
    "data_header",
    "forced",
    "packed_sizes",
    "shifted_rows",
    "stage_function",
    "warm_start",
    "write_sources",
]
