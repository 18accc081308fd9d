"""Staged C code generator: validate → export data → render templates → (optionally) build."""

from __future__ import annotations

import keyword
import re
import shutil
import string
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg

from mpc_casadi.codegen.cformat import PRECISIONS, c_array, c_int_array, c_real, finite_array
from mpc_casadi.core.errors import CodegenError, ValidationError
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.core.validation import one_of
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.linear.formulation import CondensedFormulation, SparseFormulation
from mpc_casadi.shell.fallback import DEFAULT_PLAUSIBLE_MAGNITUDE, STEP_SOURCES

__all__ = ["PRECISIONS", "VARIANTS", "CodegenResult", "generate"]

VARIANTS = ("hildreth", "osqp", "daqp")
MAX_PARTIAL_OUTPUTS = 6
"""Most outputs for which partial measurements are generated (2**ny observer gains)."""
C_KEYWORDS = frozenset(
    "auto break case char const continue default do double else enum extern float for goto if "
    "inline int long register restrict return short signed sizeof static struct switch typedef "
    "union unsigned void volatile while".split()
)
_PREFIX_RE = re.compile(r"^[a-z][a-z0-9_]{0,30}$")
_CTYPE = {"double": "double", "float": "float"}

#: Fixed sources copied verbatim into a bundle, per variant (own code: compiled with -Werror).
FIXED_SOURCES = {
    "hildreth": (
        "linalg.h",
        "linalg.c",
        "qp_verify.h",
        "qp_verify.c",
        "hildreth.h",
        "hildreth.c",
        "controller.c",
        "qp_hildreth.c",
    ),
    "osqp": (
        "linalg.h", "linalg.c", "qp_verify.h", "qp_verify.c", "controller.c", "qp_osqp.c",
    ),
    "daqp": (
        "linalg.h", "linalg.c", "qp_verify.h", "qp_verify.c", "controller.c", "qp_daqp.c",
    ),
}
#: Test/target harness sources (copied on request by the build helpers).
HARNESS_SOURCES = (
    "harness_trace.c",
    "harness_embedded.c",
    "harness_fuzz.c",
    "harness_bench.c",
    "arm_startup.c",
    "arm_mps2_an386.ld",
)


@dataclass(frozen=True)
class CodegenResult:
    """What :func:`generate` wrote.

    Attributes
    ----------
    out_dir
        The bundle directory.
    prefix, precision, variant
        As requested.
    files
        Every file written (absolute paths).
    sources
        The library's own C sources (compiled with the strict warning flags).
    vendor_sources
        Third-party generated C sources (OSQP, CasADi) compiled without ``-Werror``.
    include_dirs
        Include directories needed to compile the library.
    dims
        Fixed sizes: ``nx`` (augmented state), ``ny``, ``nu``, ``ndu`` (Nc·nu), ``ns`` (slacks of
        soft output constraints), ``nqp`` (QP variables, ``ndu + ns``), ``nm`` (constraint rows:
        input rows, then soft output rows), ``nd`` (measured disturbances), and for OSQP ``nz``
        (variables) and ``nc`` (constraint rows).
    model_functions
        Names of the CasADi-generated model functions (empty without ``include_model``).
    settings
        The solver/fallback settings that were baked into the code.

    """

    out_dir: Path
    prefix: str
    precision: str
    variant: str
    files: tuple[Path, ...]
    sources: tuple[Path, ...]
    vendor_sources: tuple[Path, ...]
    include_dirs: tuple[Path, ...]
    dims: dict[str, int]
    model_functions: tuple[str, ...] = ()
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def header(self) -> Path:
        """The API header ``<prefix>.h``."""
        return self.out_dir / f"{self.prefix}.h"


@dataclass
class _Spec:
    """Everything the render stage needs (the result of validate + export)."""

    controller: MPCController
    prefix: str
    precision: str
    variant: str
    dims: dict[str, int]
    arrays: list[tuple[str, np.ndarray]] = field(default_factory=list)
    int_arrays: list[tuple[str, np.ndarray] | tuple[str, np.ndarray, str]] = field(
        default_factory=list
    )
    scalars: list[tuple[str, float]] = field(default_factory=list)
    config: dict[str, int | str] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)
    osqp: Any = None

    @property
    def real(self) -> str:
        return f"{self.prefix}_real"


# ------------------------------------------------------------------------------------------------
# stage 1: validate
# ------------------------------------------------------------------------------------------------
def validate_prefix(prefix: Any) -> str:
    """Return ``prefix`` if it is a usable C identifier prefix, else raise CodegenError."""
    if not isinstance(prefix, str) or not _PREFIX_RE.match(prefix):
        raise CodegenError(
            f"prefix must match {_PREFIX_RE.pattern} (lower-case C identifier, ≤ 31 chars), "
            f"got {prefix!r}"
        )
    if prefix in C_KEYWORDS or keyword.iskeyword(prefix) or prefix.startswith("mpcg"):
        raise CodegenError(f"prefix {prefix!r} is a C keyword or reserved (mpcg*)")
    return prefix


def _validate(
    controller: Any, prefix: Any, precision: Any, variant: Any, osqp_settings: Any
) -> _Spec:
    if not isinstance(controller, MPCController):
        raise ValidationError(
            f"controller must be an MPCController, got {type(controller).__name__}"
        )
    prefix = validate_prefix(prefix)
    one_of(precision, "precision", PRECISIONS)
    one_of(variant, "variant", VARIANTS)
    form = controller.formulation
    if variant != "hildreth" and getattr(controller, "measured_disturbance", None) is not None:
        raise CodegenError(
            f"measured disturbances (MPCController(measured_disturbance=...)) are not supported "
            f"by variant {variant!r}; use variant='hildreth' with the condensed formulation"
        )
    if getattr(controller.fallback, "partial_measurements", False):
        ny = controller.formulation.augmented.ny
        if ny > MAX_PARTIAL_OUTPUTS:
            raise CodegenError(
                f"multi-rate outputs (FallbackSettings(partial_measurements=True)) are generated "
                f"with one gain per output mask, for at most {MAX_PARTIAL_OUTPUTS} outputs; "
                f"the model has {ny}"
            )
    if form.settings.parameterised and variant != "hildreth":
        raise CodegenError(
            f"move blocking and Laguerre parameterisations are not supported by variant "
            f"{variant!r}; use variant='hildreth' with the condensed formulation"
        )
    if variant != "hildreth" and getattr(form, "G_out", None) is not None:
        raise CodegenError(
            "hard output constraints are supported by variant 'hildreth' only; "
            "use variant='hildreth' with the condensed formulation"
        )
    if variant == "hildreth":
        from mpc_casadi.qp.solvers.hildreth import HildrethBackend

        if not isinstance(form, CondensedFormulation):
            raise CodegenError(
                "variant 'hildreth' needs the condensed formulation "
                f"(MPCSettings.formulation='condensed'), got {form.kind!r}"
            )
        if not isinstance(controller.backend, HildrethBackend):
            raise CodegenError(
                "variant 'hildreth' needs a controller built with backend='hildreth', "
                f"got {controller.backend_name!r}; use variant='osqp' or rebuild the controller"
            )
        p = controller.backend.problem
        if p.A is not None or p.lb is not None or p.ub is not None:
            raise CodegenError("variant 'hildreth' supports G x <= h constraints only")
        if not controller.backend.convex:
            raise CodegenError("the QP is not convex; Hildreth's procedure cannot be generated")
    if variant != "hildreth" and getattr(_condensed_of(form), "soft", None) is not None:
        raise CodegenError(
            "soft output constraints are supported by variant 'hildreth' only "
            f"(the {variant!r} variant exports the QP without slacks)"
        )
    if not isinstance(form, (CondensedFormulation, SparseFormulation)):
        raise CodegenError(f"unsupported formulation {type(form).__name__}")
    obs = controller.observer
    aug = form.augmented
    cond = _condensed(controller)
    ndu = form.settings.Nc * aug.nu
    nth = int(cond.n_du)
    if (cond.T is None and nth != ndu) or cond.n_var != nth + cond.n_slack:
        raise CodegenError("the formulation's decision vector is not [ΔU (or θ); slacks]")
    if cond.T is not None and cond.T.shape != (ndu, nth):
        raise CodegenError(f"the move matrix T must be {ndu}x{nth}")
    dims = {
        "nx": aug.nx,
        "ny": aug.ny,
        "nu": aug.nu,
        "ndu": ndu,
        "nth": nth,
        "ns": int(cond.n_slack),
        "nqp": int(cond.n_var),
        "nm": int(cond.constraints.M.shape[0]),
        "np": form.settings.Np,
        "nc_horizon": form.settings.Nc,
        "nd": 0 if cond.Bd_aug is None else int(cond.Bd_aug.shape[1]),
    }
    if obs.model.nx != aug.nx:
        raise CodegenError("observer and formulation disagree on the augmented state size")
    return _Spec(controller, prefix, precision, variant, dims, osqp=osqp_settings)


def _condensed_of(form: Any) -> Any:
    return form.condensed if isinstance(form, SparseFormulation) else form


def _condensed(controller: MPCController) -> CondensedFormulation:
    form = controller.formulation
    return form if isinstance(form, CondensedFormulation) else form.condensed


# ------------------------------------------------------------------------------------------------
# stage 2: export data
# ------------------------------------------------------------------------------------------------
def _export_common(spec: _Spec) -> None:
    c = spec.controller
    obs = c.observer
    cons = c.constraints
    fb = c.fallback
    if fb.on_stuck_sensor != "flag":
        raise CodegenError(
            "on_stuck_sensor='skip' is not generated in C yet (the C step neither detects nor "
            "skips a stuck sensor); use on_stuck_sensor='flag' for a compiled controller"
        )
    cond = _condensed(c)
    spec.arrays += [
        ("A", finite_array("observer A", obs.model.A)),
        ("B", finite_array("observer B", obs.model.B)),
        ("C", finite_array("observer C", obs.model.C)),
        ("L", finite_array("observer L", obs.L)),
        ("u0", finite_array("u0", c.initial_input)),
        ("u_min", cons.u_min),
        ("u_max", cons.u_max),
        ("du_min", cons.du_min),
        ("du_max", cons.du_max),
        ("gamma0", finite_array("gamma0", cond.constraints.gamma0)),
        ("Gamma", finite_array("Gamma", cond.constraints.Gamma)),
    ]
    scr = c.screening  # the controller's resolved gate and ranges (derived where None)
    gate = np.full(aug_ny(c), np.inf) if scr.gate is None else np.asarray(scr.gate, dtype=float)
    if gate.shape[0] != aug_ny(c):
        raise CodegenError(
            f"max_innovation has {gate.shape[0]} entries, the model has {aug_ny(c)} outputs"
        )
    Gx = cond.constraints.Gx
    if spec.variant != "hildreth" and Gx is not None and np.any(Gx):
        raise CodegenError(
            f"state-dependent constraint rows (Gx) are not supported by variant {spec.variant!r}"
        )
    spec.arrays.append(("max_innovation", gate))
    partial = bool(getattr(fb, "partial_measurements", False))
    if partial:  # AugmentedObserver.gain_for, per mask bit pattern (zero columns: not sampled)
        ny, nx = aug_ny(c), obs.model.nx
        lmask = np.zeros((2**ny, nx, ny))
        for bits in range(1, 2**ny - 1):
            mask = np.array([(bits >> i) & 1 for i in range(ny)], dtype=bool)
            lmask[bits][:, mask] = obs.gain_for(mask)
        spec.arrays.append(("Lmask", finite_array("observer Lmask", lmask.reshape(2**ny * nx, ny))))
    r_min = np.broadcast_to(np.asarray(scr.setpoint_min, dtype=float), (aug_ny(c),))
    r_max = np.broadcast_to(np.asarray(scr.setpoint_max, dtype=float), (aug_ny(c),))
    clip = bool(np.any(np.isfinite(r_min) | np.isfinite(r_max)))
    if clip:
        # infinite ends become the largest finite value of the precision (same comparisons)
        big = float(np.finfo(np.float32 if spec.precision == "float" else np.float64).max)
        spec.arrays.append(("setpoint_min", np.where(np.isfinite(r_min), r_min, -big)))
        spec.arrays.append(("setpoint_max", np.where(np.isfinite(r_max), r_max, big)))
    # the controller's resolved plausibility ranges (MPCController.screening, derived where None)
    # and the disturbance's ±DEFAULT_PLAUSIBLE_MAGNITUDE: a value outside is treated like NaN
    big = float(np.finfo(np.float32 if spec.precision == "float" else np.float64).max)
    for name in ("output_min", "output_max", "setpoint_valid_min", "setpoint_valid_max"):
        lim = np.broadcast_to(np.asarray(getattr(scr, name), dtype=float), (aug_ny(c),))
        spec.arrays.append((name, np.clip(lim, -big, big)))
    spec.scalars.append(("plausible_magnitude", min(DEFAULT_PLAUSIBLE_MAGNITUDE, big)))
    spec.scalars.append(("max_primal_residual", float(fb.max_primal_residual)))
    statuses = list(SolverStatus)
    mask = 0
    for s in fb.accept:
        mask |= 1 << statuses.index(SolverStatus(s))
    spec.config.update(
        ACCEPT_MASK=f"{mask}u",
        ON_INVALID_RAISE=int(fb.on_invalid_input == "raise"),
        FILTER_FORM=int(obs.form == "filter"),
        NH="MPCG_NM",
        GATE_ENABLED=int(not np.all(np.isinf(gate))),
        REACQUIRE_AFTER=int(fb.reacquire_after),
        INIT_SAMPLES=int(fb.init_samples),
        CLIP_SETPOINT=int(clip),
        PARTIAL=int(partial),
    )
    spec.settings.update(
        accept=tuple(fb.accept),
        max_primal_residual=float(fb.max_primal_residual),
        on_invalid_input=fb.on_invalid_input,
        observer_form=obs.form,
        max_innovation=gate.tolist(),
        reacquire_after=int(fb.reacquire_after),
        init_samples=int(fb.init_samples),
        setpoint_range=(r_min.tolist(), r_max.tolist()),
    )


def aug_ny(controller: MPCController) -> int:
    """Number of measured outputs of a controller."""
    return int(controller.formulation.augmented.ny)


def _export_hildreth(spec: _Spec) -> None:
    """Recompute the backend's setup exactly as ``HildrethBackend._setup`` does."""
    c = spec.controller
    backend = c.backend
    s = backend.settings
    p = backend.problem
    cond = _condensed(c)
    if getattr(s, "time_limit", 0.0):
        raise CodegenError(
            f"the generated Hildreth step has no clock: time_limit={s.time_limit!r} is not "
            "supported (use max_iter as the budget, time_limit=0.0)"
        )
    G = np.zeros((0, p.n)) if p.G is None else p.G
    try:
        chol = scipy.linalg.cho_factor(p.P, lower=True)
    except scipy.linalg.LinAlgError as exc:
        raise CodegenError(
            "E is not positive definite; Hildreth needs a strictly convex QP"
        ) from exc
    L = np.tril(chol[0])
    PinvGt = scipy.linalg.cho_solve(chol, G.T)
    H = G @ PinvGt
    row_norm = np.max(np.abs(G), axis=1) if G.size else np.zeros(0)
    scale = float(row_norm.max()) if row_norm.size else 0.0
    zero_row = row_norm <= 1e-14 * max(scale, 1e-300)
    if G.shape[0] and not np.array_equal(G, cond.constraints.M):
        raise CodegenError("the backend's constraint rows differ from the formulation's M")
    if np.any(np.diag(H)[~zero_row] <= 0):
        raise CodegenError("a non-zero constraint row has H_ii <= 0 (numerically singular)")
    verify = backend.verify
    if verify.rule != "full":
        raise CodegenError(
            "the generated step implements VerifySettings(rule='full') only, got "
            f"rule={verify.rule!r}"
        )
    nqp, nm = spec.dims["nqp"], spec.dims["nm"]
    if p.n != nqp or cond.Fq.shape[0] != nqp or cond.Rq.shape[0] != nqp:
        raise CodegenError("the QP size differs from the formulation's decision vector")
    spec.arrays += [
        ("Fq", finite_array("Fq", cond.Fq)),
        ("Rq", finite_array("Rq", cond.Rq)),
        ("G", finite_array("G", G)),
        ("P", finite_array("P", p.P)),
        ("chol", finite_array("chol(P)", L)),
        ("PinvGt", finite_array("P^-1 G^T", PinvGt)),
        ("H", finite_array("H", H)),
        ("H_diag", np.diag(H).copy()),
    ]
    # CondensedFormulation.vectors adds q0 only with soft constraints, and
    # CondensedConstraints.gamma adds Gx x only when Gx exists: export exactly those terms
    has_q0 = cond.soft is not None
    has_gx = cond.constraints.Gx is not None and nm > 0
    if has_q0:
        if cond.q0 is None or cond.q0.shape != (nqp,):
            raise CodegenError(f"q0 must have {nqp} entries")
        spec.arrays.append(("q0", finite_array("q0", cond.q0)))
    if has_gx:
        if cond.constraints.Gx.shape != (nm, spec.dims["nx"]):
            raise CodegenError(f"Gx must be {nm}x{spec.dims['nx']}")
        spec.arrays.append(("Gx", finite_array("Gx", cond.constraints.Gx)))
    spec.int_arrays.append(("zero_row", zero_row.astype(int)))
    spec.scalars += [
        ("tol", float(s.tol)),
        ("feas_tol", float(s.feas_tol)),
        ("infeas_tol", float(s.infeas_tol)),
        ("eps_rel", float(verify.eps_rel)),
        ("eps_gap_rel", float(verify.eps_gap_rel)),
        ("eps_abs", float(verify.eps_abs)),
        ("omega", float(getattr(s, "omega", 1.0))),
        ("finish_tol", float(getattr(s, "finish_tol", 1e-9))),
    ]
    if s.max_iter > 2**31 - 1 or s.infeas_check_every > 2**31 - 1:
        raise CodegenError("max_iter / infeas_check_every exceed the C int range")
    spec.config.update(
        MAX_ITER=int(s.max_iter),
        INFEAS_EVERY=int(s.infeas_check_every),
        WARM_START=int(bool(s.warm_start)),
        FINISH=int(bool(getattr(s, "finish", False))),
        FINISH_AFTER=int(getattr(s, "finish_after", 1)),
        OVERRELAX=int(float(getattr(s, "omega", 1.0)) != 1.0),
        CHECK_DUAL=int(bool(verify.check_dual)),
        HAS_Q0=int(has_q0),
        HAS_GX=int(has_gx),
        HAS_T=int(cond.T is not None),
    )
    if cond.T is not None:  # ΔU = T θ (move blocking, Laguerre): the plan is T times the answer
        spec.arrays.append(("T", finite_array("T", cond.T)))
    has_gd = False
    if cond.Bd_aug is not None:  # measured disturbance: q += Fqd dd, h += Gd dd, x += B_da dd
        nd = spec.dims["nd"]
        if cond.Fqd is None or cond.Fqd.shape != (nqp, nd):
            raise CodegenError(f"Fqd must be {nqp}x{nd}")
        spec.arrays += [
            ("Fqd", finite_array("Fqd", cond.Fqd)),
            ("Bda", finite_array("B_da", cond.Bd_aug)),
        ]
        has_gd = has_gx and cond.Gd is not None
        if has_gd:
            if cond.Gd.shape != (nm, nd):
                raise CodegenError(f"Gd must be {nm}x{nd}")
            spec.arrays.append(("Gd", finite_array("Gd", cond.Gd)))
    spec.config["HAS_GD"] = int(has_gd)
    spec.settings.update(
        max_iter=int(s.max_iter),
        tol=float(s.tol),
        warm_start=bool(s.warm_start),
        feas_tol=float(s.feas_tol),
        infeas_check_every=int(s.infeas_check_every),
        infeas_tol=float(s.infeas_tol),
        eps_rel=float(verify.eps_rel),
        eps_gap_rel=float(verify.eps_gap_rel),
        eps_abs=float(verify.eps_abs),
        check_dual=bool(verify.check_dual),
        soft_output_constraints=has_q0,
    )


# ------------------------------------------------------------------------------------------------
# stage 3: render
# ------------------------------------------------------------------------------------------------
def _template(name: str) -> string.Template:
    text = resources.files("mpc_casadi.codegen").joinpath("templates", name).read_text()
    return string.Template(text)


def _csrc(name: str) -> str:
    return resources.files("mpc_casadi.codegen").joinpath("csrc", name).read_text()


def render_template(name: str, **values: Any) -> str:
    """Substitute ``values`` into the package template ``name`` (every placeholder required)."""
    try:
        return _template(name).substitute(**values)
    except KeyError as exc:
        raise CodegenError(f"template {name} needs a value for {exc}") from exc


def copy_fixed(names: tuple[str, ...] | list[str], out_dir: Path) -> list[Path]:
    """Copy fixed sources from the package's ``csrc`` verbatim into ``out_dir``."""
    written = []
    for name in names:
        dst = Path(out_dir) / name
        dst.write_text(_csrc(name))
        written.append(dst)
    return written


def _defines(prefix_upper: str, items: dict[str, Any]) -> str:
    return "\n".join(f"#define {prefix_upper}_{k} {v}" for k, v in items.items())


def _render(spec: _Spec, out_dir: Path, extra_dims: dict[str, int]) -> list[Path]:
    from mpc_casadi.core.version import __version__

    p, P = spec.prefix, spec.prefix.upper()
    real = spec.real
    d = spec.dims
    common = {"prefix": p, "PREFIX": P, "version": __version__}
    statuses = list(SolverStatus)
    status_defines = "\n".join(
        f"#define {P}_STATUS_{s.name} {i} /* {s.value} */" for i, s in enumerate(statuses)
    )
    source_names = {"qp": "QP", "shifted_plan": "SHIFTED", "hold": "HOLD"}
    source_defines = "\n".join(
        f"#define {P}_SOURCE_{source_names[s]} {i} /* {s} */" for i, s in enumerate(STEP_SOURCES)
    )
    dim_values = {
        "NX": d["nx"],
        "NY": d["ny"],
        "NU": d["nu"],
        "NDU": d["ndu"],
        "NTH": d["nth"],
        "NS": d["ns"],
        "NQP": d["nqp"],
        "NM": d["nm"],
        "NM_ALLOC": max(d["nm"], 1),
        "NTMP": max(d["nm"], d["nqp"], 1),
        "NP": d["np"],
        "NC_HORIZON": d["nc_horizon"],
        "NDIST": d["nd"],
        "NDIST_ALLOC": max(d["nd"], 1),
    }
    dim_values.update({k.upper(): v for k, v in extra_dims.items()})
    files: dict[str, str] = {}
    if spec.variant == "hildreth":
        solver_fields = (
            "\n".join(
                f"    {real} {name}[{P}_{size}];"
                for name, size in (
                    ("q", "NQP"),
                    ("x_unc", "NQP"),
                    ("tmp2", "NQP"),
                    ("K", "NM_ALLOC"),
                    ("lam", "NM_ALLOC"),
                    ("g", "NM_ALLOC"),
                    ("before", "NM_ALLOC"),
                    ("warm", "NM_ALLOC"),
                    ("tmp", "NTMP"),
                )
            )
            + f"\n    int rows[{P}_NM_ALLOC];\n    int n_rows;"
        )
        if spec.config.get("FINISH"):  # HildrethSettings.finish: the finishing step's buffers
            solver_fields += (
                f"\n    {real} fin_L[{P}_NQP * {P}_NQP];\n    {real} fin_v[{P}_NQP];"
                f"\n    int fin_act[{P}_NQP];\n    int fin_cand[{P}_NM_ALLOC];"
            )
    elif spec.variant == "daqp":
        solver_fields = "\n".join(
            f"    {real} {name}[{P}_{size}];"
            for name, size in (("q", "NQP"), ("lam", "NM_ALLOC"), ("tmp", "NTMP"), ("tmp2", "NQP"))
        )
    else:
        solver_fields = "\n".join(
            f"    {real} {name}[{P}_{size}];"
            for name, size in (
                ("qz", "NZ"),
                ("lo", "NCON_ALLOC"),
                ("up", "NCON_ALLOC"),
                ("tmp", "NTMP"),
                ("tmp2", "NDU"),
                ("warm_x", "NZ"),
                ("warm_y", "NCON_ALLOC"),
            )
        )
    files[f"{p}.h"] = render_template(
        "api.h.in",
        **common,
        variant=spec.variant,
        precision=spec.precision,
        status_defines=status_defines,
        source_defines=source_defines,
        solver_fields=solver_fields,
    )
    files[f"{p}_dims.h"] = render_template(
        "dims.h.in",
        **common,
        ctype=_CTYPE[spec.precision],
        PRECISION=spec.precision.upper(),
        dim_defines=_defines(P, dim_values),
    )
    cfg = {k: f"{P}_{k}" for k in dim_values}
    cfg.update({f"ST_{s.name}": f"{P}_STATUS_{s.name}" for s in statuses})
    cfg.update({f"SRC_{v}": f"{P}_SOURCE_{v}" for v in source_names.values()})
    cfg.update(
        OK=f"{P}_OK",
        ERR_NULL=f"{P}_ERR_NULL",
        ERR_INVALID_INPUT=f"{P}_ERR_INVALID_INPUT",
        FLAG_INVALID_MEASUREMENT=f"{P}_FLAG_INVALID_MEASUREMENT",
        FLAG_INVALID_SETPOINT=f"{P}_FLAG_INVALID_SETPOINT",
        FLAG_INVALID_DISTURBANCE=f"{P}_FLAG_INVALID_DISTURBANCE",
        ERR_NO_DISTURBANCE=f"{P}_ERR_NO_DISTURBANCE",
    )
    cfg.setdefault("HAS_T", 0)
    cfg.setdefault("HAS_GD", 0)
    cfg.update(spec.config)
    files["mpcg_config.h"] = render_template(
        "config.h.in", **common, config_defines=_defines("MPCG", cfg)
    )
    fields, inits, arrays = [], [], []
    for name, arr in spec.arrays:
        fields.append(f"    const {real}* {name}; /* {_shape(arr)} */")
        inits.append(f"    {p}_{name},")
        arrays.append(c_array(f"{p}_{name}", arr, spec.precision, real))
    for name, arr, *ctype in spec.int_arrays:
        ct = ctype[0] if ctype else "unsigned char"
        fields.append(f"    const {ct}* {name}; /* {_shape(arr)} */")
        inits.append(f"    {p}_{name},")
        arrays.append(c_int_array(f"{p}_{name}", arr, ct))
    for name, val in spec.scalars:
        fields.append(f"    {real} {name};")
        inits.append(f"    {c_real(val, spec.precision, real)},")
    files[f"{p}_data.h"] = render_template("data.h.in", **common, data_fields="\n".join(fields))
    files[f"{p}_data.c"] = render_template(
        "data.c.in",
        **common,
        source=type(spec.controller).__name__,
        arrays="\n\n".join(arrays),
        initialisers="\n".join(inits),
    )
    files["main.c"] = render_template("main.c.in", **common)
    written = []
    for name, text in files.items():
        path = out_dir / name
        path.write_text(text)
        written.append(path)
    return written


def _shape(arr: np.ndarray) -> str:
    return "x".join(str(s) for s in np.shape(arr)) or "scalar"


def _write_build_files(
    spec: _Spec, out_dir: Path, own: list[Path], vendor: list[Path], includes: list[Path]
) -> list[Path]:
    from mpc_casadi.core.version import __version__

    rel = [s.relative_to(out_dir).as_posix() for s in own]
    vrel = [s.relative_to(out_dir).as_posix() for s in vendor]
    inc = [("." if i == out_dir else i.relative_to(out_dir).as_posix()) for i in includes]
    common = {"prefix": spec.prefix, "PREFIX": spec.prefix.upper(), "version": __version__}
    mk = render_template(
        "Makefile.in",
        **common,
        includes=" ".join(f"-I{i}" for i in inc),
        sources=" ".join(rel),
        vendor_sources=" ".join(vrel),
    )
    cm = render_template(
        "CMakeLists.txt.in",
        **common,
        cmake_sources=" ".join(rel + vrel),
        cmake_includes=" ".join(f"${{CMAKE_CURRENT_SOURCE_DIR}}/{i}" for i in inc),
        cmake_own_sources=" ".join(rel),
    )
    (out_dir / "Makefile").write_text(mk)
    (out_dir / "CMakeLists.txt").write_text(cm)
    return [out_dir / "Makefile", out_dir / "CMakeLists.txt"]


# ------------------------------------------------------------------------------------------------
# public entry point
# ------------------------------------------------------------------------------------------------
def generate(
    controller: MPCController,
    out_dir: str | Path,
    *,
    prefix: str = "mpc",
    precision: str = "double",
    variant: str = "hildreth",
    include_model: Any = None,
    model_substeps: int = 10,
    osqp_settings: Any = None,
    osqp_rho: float | None = None,
    daqp_settings: Any = None,
    overwrite: bool = True,
) -> CodegenResult:
    """Generate a self-contained C99 bundle that runs ``controller.make_step`` on a target.

    Parameters
    ----------
    controller
        The controller to reproduce. ``variant="hildreth"`` needs the condensed formulation and
        the Hildreth backend (the step is then the same operations in the same order; soft output
        constraints are supported: the QP variables are ``[ΔU; ε]``, with the constant ``q0``
        and the state-dependent rows ``Gx`` exported; a measured disturbance exports ``Fqd``,
        ``Gd`` and ``B_da`` and adds ``<prefix>_set_disturbance(ws, d)``, called before the
        step);
        ``variant="osqp"`` accepts any controller without a measured disturbance and solves its
        condensed QP (the one the Hildreth variant solves) with OSQP's own embedded code;
        ``variant="daqp"`` solves the same QP with DAQP's dual active-set C (vendored, static
        workspaces sized here; double precision; the same restrictions as "osqp"). All
        variants generate ``FallbackSettings(partial_measurements=True)`` (one observer gain per
        output mask, at most :data:`MAX_PARTIAL_OUTPUTS` outputs).
    out_dir
        Bundle directory (created).
    prefix
        Prefix of every generated symbol, file and macro (``[a-z][a-z0-9_]*``).
    precision
        ``"double"`` or ``"float"`` (the ``<prefix>_real`` typedef).
    variant
        ``"hildreth"``, ``"osqp"`` or ``"daqp"``.
    include_model
        A :class:`mpc_casadi.Model` whose CasADi functions ``f``, ``g`` and an RK4 step are
        generated into ``<prefix>_model.c/.h`` (for on-board prediction).
    model_substeps
        RK4 substeps of the generated model step over one control period.
    osqp_settings
        :class:`mpc_casadi.qp.solvers.osqp_.OSQPSettings` for ``variant="osqp"`` (default: the
        controller's if it uses OSQP, else the toolkit's defaults). Polishing is not available
        in OSQP's embedded code and is switched off, and so is adaptive ρ (see
        :func:`~mpc_casadi.codegen.osqp_variant.embedded_settings`).
    osqp_rho
        Fixed ADMM step ρ of the OSQP variant, overriding ``osqp_settings.rho`` (None: the
        settings' ``rho``, OSQP's default 0.1 unless set). On the Delphin2 presets ρ = 0.1
        converges in 25–100 ADMM iterations per step (eps 1e-6).
    daqp_settings
        :class:`mpc_casadi.qp.solvers.daqp_.DaqpSettings` for ``variant="daqp"`` (default: the
        controller's if it uses DAQP, else DAQP's defaults; no ``time_limit``).
    overwrite
        Allow writing into an existing non-empty directory.

    Returns
    -------
    CodegenResult
        Paths written and the fixed sizes.

    Raises
    ------
    ValidationError
        For an argument outside its allowed values.
    CodegenError
        When the controller cannot be generated (wrong formulation/backend, non-finite data).

    """
    spec = _validate(controller, prefix, precision, variant, osqp_settings)
    out = Path(out_dir).resolve()
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise CodegenError(f"{out} is not empty and overwrite=False")
    out.mkdir(parents=True, exist_ok=True)
    # stage 2: export
    _export_common(spec)
    extra_dims: dict[str, int] = {}
    vendor: list[Path] = []
    includes = [out]
    if variant == "hildreth":
        _export_hildreth(spec)
    elif variant == "daqp":
        from mpc_casadi.codegen.daqp_variant import export_daqp

        if daqp_settings is not None:
            spec.config["_daqp_settings"] = daqp_settings
        extra_dims, vendor, includes = export_daqp(spec, out)
    else:
        from mpc_casadi.codegen.osqp_variant import export_osqp

        if osqp_rho is not None:
            if not (np.isfinite(osqp_rho) and osqp_rho > 0):
                raise ValidationError(f"osqp_rho must be finite and > 0, got {osqp_rho!r}")
            spec.config["_osqp_rho"] = float(osqp_rho)
        extra_dims, vendor, includes = export_osqp(spec, out)
    # stage 3: render + copy fixed sources
    written = _render(spec, out, extra_dims)
    written += copy_fixed(FIXED_SOURCES[variant], out)
    own = [out / f"{spec.prefix}_data.c"] + [
        out / n for n in FIXED_SOURCES[variant] if n.endswith(".c")
    ]
    model_functions: tuple[str, ...] = ()
    if include_model is not None:
        from mpc_casadi.codegen.model_codegen import generate_model

        mpaths, model_functions = generate_model(
            include_model, out, spec.prefix, spec.precision, controller.plant.dt, model_substeps
        )
        written += mpaths
        vendor += [pth for pth in mpaths if pth.suffix == ".c"]
    written += _write_build_files(spec, out, own, vendor, includes)
    dims = dict(spec.dims)
    dims.update(extra_dims)
    return CodegenResult(
        out_dir=out,
        prefix=spec.prefix,
        precision=spec.precision,
        variant=variant,
        files=tuple(dict.fromkeys(written)),
        sources=tuple(own),
        vendor_sources=tuple(vendor),
        include_dirs=tuple(includes),
        dims=dims,
        model_functions=model_functions,
        settings=dict(spec.settings),
    )


def clean_dir(path: str | Path) -> None:
    """Remove a bundle directory (helper for tests and experiments)."""
    shutil.rmtree(path, ignore_errors=True)
