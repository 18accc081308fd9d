"""Generate the NMPC real-time-iteration step (RTI, condensed, DAQP) as C99 with static memory."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from mpc_casadi.core.errors import CodegenError

#: The CasADi functions emitted into ``nmpc_funcs.c`` (one C file, static work arrays).
FUNCTIONS = ("nmpc_ekf_predict", "nmpc_ekf_correct", "nmpc_propagate", "nmpc_simulate",
             "nmpc_condensed_qp", "nmpc_output", "nmpc_model_defined")
#: Real types of the step (``nmpc_real`` in ``nmpc_config.h``; CasADi's ``casadi_real`` and
#: DAQP's ``c_float`` follow it: float defines ``DAQP_SINGLE_PRECISION``).
PRECISIONS = ("double", "float")
#: Fixed C sources of the step (``csrc/``).
STEP_SOURCES = ("nmpc_step.c", "nmpc_step.h")
#: DAQP exit flags with an answer (``qpsolvers`` returns x only for these).
DAQP_FLAGS_WITH_ANSWER = (1, 2)

SCOPE = (
    "an NMPCController with solver 'rti', formulation 'condensed', the default EKF, an EKF "
    "(DisturbanceEKF) or StateFeedback, no soft output constraints, no state bounds, no model "
    "parameters, no general costs/constraints/scaling/scenarios/Hessian settings, one shooting "
    "interval per control period, on_stuck_sensor='flag' (not counted), "
    "the QP backend 'daqp' or 'qpsolvers:daqp' (solved in C by the vendored DAQP)"
)


def _refuse(what: str) -> None:
    raise CodegenError(f"{what} is not supported in generated C yet (scope: {SCOPE})")


def check_nmpc_scope(ctrl: Any) -> None:
    """Raise a :class:`~mpc_casadi.CodegenError` for a feature outside the generated C scope."""
    from mpc_casadi.estimation.ekf import DisturbanceEKF, StateFeedback
    from mpc_casadi.nmpc.controller import NMPCController

    if not isinstance(ctrl, NMPCController):
        raise CodegenError(f"compile_nmpc needs an NMPCController, got {type(ctrl).__name__}")
    s = ctrl.settings
    if s.solver != "rti":
        _refuse(f"solver {s.solver!r}")
    if ctrl.formulation != "condensed":
        _refuse(f"formulation {ctrl.formulation!r}")
    if ctrl.general is not None:
        _refuse("a general OCP (costs, nonlinear constraints, scaling, scenarios, Hessian)")
    ocp = ctrl.ocp
    if ocp.soft is not None or ocp.n_slack:
        _refuse("soft output constraints")
    if ocp.state_bounds is not None:
        _refuse("state bounds")
    if ocp.n_p:
        _refuse("a model with parameters")
    if s.steps_per_interval != 1:
        _refuse(f"steps_per_interval={s.steps_per_interval}")
    est = ctrl.estimator
    if not isinstance(est, (DisturbanceEKF, StateFeedback)):
        _refuse(f"the estimator {type(est).__name__}")
    if ctrl._stuck.after and ctrl._skip_stuck:
        _refuse("on_stuck_sensor='skip'")
    if ctrl.backend_name not in ("daqp", "qpsolvers:daqp"):
        _refuse(f"the QP backend {ctrl.backend_name!r} (generated C solves with DAQP)")
    if ctrl.backend_name == "qpsolvers:daqp" and ctrl.backend_settings is not None:
        _refuse("backend_settings of 'qpsolvers:daqp'")
    acc = set(ctrl.fallback.accept)
    if len(acc & {"solved", "solved_inaccurate"}) == 1:
        _refuse("an acceptance rule with only one of 'solved' and 'solved_inaccurate' (the C "
                "step does not run the toolkit's downgrade check)")
    if ocp.G_in.shape[0] == 0:
        _refuse("an OCP without input constraint rows")


def _ekf_functions(est: Any) -> tuple[ca.Function, ca.Function, ca.Function]:
    """The EKF's time and measurement updates and its predicted output h(z) (CasADi)."""
    from mpc_casadi.estimation.ekf import StateFeedback

    nz = est.dynamics.nz
    nu = est.dynamics.nu
    z, u = ca.MX.sym("z", nz), ca.MX.sym("u", nu)
    P = ca.MX.sym("P", nz, nz)
    if isinstance(est, StateFeedback):
        zf = est._step(z, u, ca.DM(est._p))
        pred = ca.Function("nmpc_ekf_predict", [z, P, u], [zf, P, ca.MX.zeros(0), ca.MX.zeros(0)])
        y = ca.MX.sym("y", nz)
        corr = ca.Function("nmpc_ekf_correct", [z, P, y], [y, P, ca.MX.zeros(0), ca.MX.zeros(0)])
        return pred, corr, ca.Function("nmpc_output", [z], [z])
    ny = est.dynamics.ny
    zf, A, _ = est._step(z, u)
    Pf = ca.mtimes(ca.mtimes(A, P), A.T) + ca.DM(est.Q)
    Pf = 0.5 * (Pf + Pf.T)
    yf, Cf = est._out(zf)
    pred = ca.Function("nmpc_ekf_predict", [z, P, u], [zf, Pf, yf, ca.vec(Cf)])
    y = ca.MX.sym("y", ny)
    yh, C = est._out(z)
    PCt = ca.mtimes(P, C.T)
    S = ca.mtimes(C, PCt) + ca.DM(est.R)
    K = ca.solve(S, PCt.T, "qr").T
    zc = z + ca.mtimes(K, y - yh)
    IKC = ca.DM.eye(nz) - ca.mtimes(K, C)
    Pc = ca.mtimes(ca.mtimes(IKC, P), IKC.T) + ca.mtimes(ca.mtimes(K, ca.DM(est.R)), K.T)
    Pc = 0.5 * (Pc + Pc.T)
    yc, Cc = est._out(zc)
    corr = ca.Function("nmpc_ekf_correct", [z, P, y], [zc, Pc, yc, ca.vec(Cc)])
    return pred, corr, ca.Function("nmpc_output", [z], [est._out(z)[0]])


def _domain_function(est: Any) -> tuple[ca.Function, bool]:
    """``(z, u) -> [f(x, u_e); h(z); vec ∂h/∂z]`` and whether the C EKF uses it (the hold rule).

    The C counterpart of :meth:`DisturbanceEKF._model_defined`: all finite when a continuous
    model's right-hand side (at the input the model sees: ``u + d`` for an input disturbance)
    and the output with its Jacobian are defined at the estimate. A discrete model or state
    feedback has no such rule (an empty output, not used).
    """
    from mpc_casadi.estimation.ekf import StateFeedback

    dyn = est.dynamics
    z, u = ca.MX.sym("z", dyn.nz), ca.MX.sym("u", dyn.nu)
    if isinstance(est, StateFeedback) or dyn.discrete:
        return ca.Function("nmpc_model_defined", [z, u], [ca.MX.zeros(0)]), False
    x = z[: dyn.nx]
    ue = u + z[dyn.nx:] if dyn.kind == "input" else u
    xdot = dyn.model.f(x, ue)
    yh, C = est._out(z)
    return ca.Function("nmpc_model_defined", [z, u], [ca.vertcat(xdot, yh, ca.vec(C))]), True


def _c_array(name: str, values: Any, ctype: str = "nmpc_real") -> str:
    v = np.asarray(values, dtype=float).reshape(-1)
    if ctype == "int":
        body = ", ".join(str(int(x)) for x in v) or "0"
    else:
        body = ", ".join(repr(float(x)) if np.isfinite(x) else
                         ("1e30" if x > 0 else "-1e30") for x in v) or "0.0"
    return f"static const {ctype} {name}[{max(1, v.size)}] = {{{body}}};\n"


@dataclass(frozen=True)
class NMPCBundle:
    """The generated sources of one NMPC step: folder, C files and dimensions."""

    folder: Path
    sources: tuple[Path, ...]
    dims: dict[str, int]
    precision: str = "double"
    #: Preprocessor flags every source of the bundle is compiled with (DAQP's precision).
    cflags: tuple[str, ...] = ()


def generate_nmpc(ctrl: Any, folder: str | Path, expand: bool = False,
                  precision: str = "double") -> NMPCBundle:
    """Write the C99 sources of ``ctrl``'s RTI step into ``folder``.

    ``nmpc_funcs.c`` (CasADi's code generator: the EKF updates, one shooting interval, the
    rollout and the condensed QP of :func:`~mpc_casadi.nmpc.condensing.condensed_qp_function`),
    ``nmpc_config.h`` (dimensions, weights, limits, the constant constraint matrix) and the
    fixed step ``nmpc_step.c`` (estimator, preparation, DAQP on static workspaces, acceptance,
    fallback ladder, clamping, the innovation gate with re-acquisition). ``precision``
    (:data:`PRECISIONS`): the real type ``nmpc_real`` of the whole step — CasADi's functions
    (``casadi_real``), DAQP (``c_float``, ``-DDAQP_SINGLE_PRECISION`` in
    :attr:`NMPCBundle.cflags`) and the step's own arithmetic; the C API ``nmpc_init`` /
    ``nmpc_step`` / ``nmpc_state`` takes doubles in either case (``nmpc_step_real`` takes
    ``nmpc_real``). Raises a CodegenError outside :data:`SCOPE`.
    """
    from mpc_casadi.codegen import nmpc_condense
    from mpc_casadi.estimation.ekf import StateFeedback
    from mpc_casadi.nmpc.condensing import condensed_qp_function

    check_nmpc_scope(ctrl)
    if precision not in PRECISIONS:
        raise CodegenError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    ocp, est = ctrl.ocp, ctrl.estimator
    N, Nc, nz, nu, ny = ocp.N, ocp.Nc, ocp.nz, ocp.nu, ocp.ny
    pred, corr, hout = _ekf_functions(est)
    zs, us = ca.MX.sym("z", nz), ca.MX.sym("u", nu)
    prop = ca.Function("nmpc_propagate", [zs, us],
                       [ocp.step_fn(zs, us, ca.DM(ocp.P_nominal[0]))])
    Us = ca.MX.sym("U", nu, Nc)
    Uint = ca.horzcat(*[Us[:, int(j)] for j in ocp.cidx])
    sim = ca.Function("nmpc_simulate", [zs, Us],
                      [ocp.simulate_fn(zs, Uint, ca.DM(ocp.P_nominal[:N].T))])
    # -- hook (branch ccondense): the condensing in fixed C (nmpc_condense.c) where the size
    # rule of codegen.nmpc_condense.chosen_impl picks it; else the CasADi graph as before
    ccond = nmpc_condense.c_condensing(ocp)
    if ccond:
        qp_fun = nmpc_condense.stage_function(ocp)
    else:
        qp_fun = condensed_qp_function(ocp, nmpc_condense.chosen_impl(ocp))
    if expand and not ccond:  # one SX graph: the interval functions inlined (no calls)
        qp_fun = qp_fun.expand()
    defined, hold = _domain_function(est)
    funs = [pred, corr, prop, sim, qp_fun, hout, defined]
    gen = ca.CodeGenerator("nmpc_funcs.c", {"with_header": True, "with_mem": False,
                                            "casadi_real": precision, "casadi_int": "int"})
    for f in funs:
        gen.add(f)
    gen.generate(str(out) + "/")
    nU = ocp.n_du
    m = int(ocp.G_in.shape[0])
    packed = (sum(nmpc_condense.packed_sizes(ocp).values()) if ccond  # hook (ccondense)
              else int(qp_fun.size1_out(0)))
    sizes = {"H": nU * nU, "Q0": nU, "QZ": nz * nU, "QR": ny * nU,
             "W": N * (nU + nz + 1) * nz, "H0": m}
    if sum(sizes.values()) != packed:
        raise CodegenError("the condensed QP function's packed output has an unexpected size")
    work = {k: 0 for k in ("arg", "res", "iw", "w")}
    for f in funs:
        work["arg"] = max(work["arg"], f.sz_arg())
        work["res"] = max(work["res"], f.sz_res())
        work["iw"] = max(work["iw"], f.sz_iw())
        work["w"] = max(work["w"], f.sz_w())
    c = ctrl.constraints
    is_ekf = not isinstance(est, StateFeedback)
    yr = getattr(est, "_y_range", None)
    nmeas = est.measurement_size
    dims = {"N": N, "NC": Nc, "NZ": nz, "NU": nu, "NY": ny, "NMEAS": nmeas, "NQP": nU, "NM": m,
            "NPACKED": packed, "EKF": int(is_ekf), "EKF_HOLD": int(hold),
            "NDEFINED": int(defined.numel_out(0)), "YRANGE": int(is_ekf and yr is not None),
            "SZ_ARG": work["arg"], "SZ_RES": work["res"], "SZ_IW": work["iw"],
            "SZ_W": work["w"]}
    gate = ctrl._gate
    dims["GATE"] = int(gate.limit is not None)
    dims["REACQUIRE"] = int(gate.reacquire_after)
    # InnovationGate.initial: without a gate the estimator starts initialised (init_samples moot)
    dims["INIT_SAMPLES"] = int(gate.init_samples) if gate.limit is not None else 1
    dims["FLOAT"] = int(precision == "float")
    lines = ["/* Generated by mpc_casadi.codegen.nmpc_generator: the NMPC step's data. */\n",
             "#ifndef NMPC_CONFIG_H\n#define NMPC_CONFIG_H\n",
             f"typedef {precision} nmpc_real; /* the step's real type (casadi_real, c_float) */\n"]
    lines += [f"#define NMPC_{k} {v}\n" for k, v in dims.items()]
    # hook (ccondense): the fixed-C condensing's prototype, the DAQP warm start's row map
    lines.append(nmpc_condense.config_lines(ocp, ccond, nmpc_condense.warm_start(ocp)))
    offs = np.cumsum([0, *sizes.values()])
    for (k, _), o in zip(sizes.items(), offs[:-1], strict=True):
        lines.append(f"#define NMPC_OFF_{k} {int(o)}\n")
    fb = ctrl.fallback
    lines.append(f"#define NMPC_ACCEPT {int('solved' in fb.accept)}\n")
    lines.append(f"#define NMPC_MAX_PRIMAL {float(fb.max_primal_residual)!r}\n")
    if ctrl.backend_name == "daqp":  # DaqpBackend's settings; qpsolvers: DAQP's defaults
        from mpc_casadi.qp.solvers.daqp_ import DaqpSettings

        ds = ctrl.backend_settings or DaqpSettings()
        if not isinstance(ds, DaqpSettings):
            raise CodegenError(f"backend_settings must be DaqpSettings, got {type(ds).__name__}")
        lines.append("#define NMPC_DAQP_SET 1\n")
        for k, v in ds.native().items():
            lines.append(f"#define NMPC_DAQP_{k.upper()} {v!r}\n")
    else:
        lines.append("#define NMPC_DAQP_SET 0\n")
    if gate.limit is not None:  # InnovationGate.limit: one value per measured output
        lines.append(_c_array("nmpc_gate", np.broadcast_to(gate.limit, (nmeas,))))
    G = np.asarray(ocp._G_in_cond, dtype=float)  # row-major, as qpsolvers hands it to DAQP
    lines.append(_c_array("nmpc_G", G))
    for name in ("u_min", "u_max", "du_min", "du_max"):  # double: the clamp is in double
        lines.append(_c_array(f"nmpc_{name}", getattr(c, name), "double"))
    if is_ekf:
        lines.append(_c_array("nmpc_P0", est.P0.T))
        lines.append(_c_array("nmpc_Q", est.Q.T))
        lo, hi = yr if yr is not None else (np.zeros(ny), np.zeros(ny))
        lines.append(_c_array("nmpc_y_lo", lo))
        lines.append(_c_array("nmpc_y_hi", hi))
    lines.append("#endif\n")
    (out / "nmpc_config.h").write_text("".join(lines))
    root = resources.files("mpc_casadi.codegen").joinpath("csrc")
    for name in (*STEP_SOURCES, "nmpc_bench.c"):
        with resources.as_file(root.joinpath(name)) as src:
            shutil.copy(src, out / name)
    droot = resources.files("mpc_casadi.codegen").joinpath("daqp_csrc")
    (out / "daqp").mkdir(exist_ok=True)
    from mpc_casadi.codegen.daqp_variant import vendor_files

    for name in vendor_files():
        with resources.as_file(droot.joinpath(name)) as src:
            shutil.copy(src, out / "daqp" / name)
    daqp_c = tuple(sorted((out / "daqp").glob("*.c")))
    sources = (out / "nmpc_funcs.c", out / "nmpc_step.c", *daqp_c)
    if ccond:  # hook (ccondense): nmpc_condense.c and its data header
        sources += nmpc_condense.write_sources(ocp, qp_fun, out, precision)
    cflags = ("-DDAQP_SINGLE_PRECISION",) if precision == "float" else ()
    return NMPCBundle(out, sources, dims, precision, cflags)


__all__ = ["FUNCTIONS", "PRECISIONS", "SCOPE", "NMPCBundle", "check_nmpc_scope", "generate_nmpc"]
