"""CasADi conic-plugin backends (``ca.conic``): qpoases, qrqp, osqp, proxqp, highs, daqp, ..."""

from __future__ import annotations

import contextlib
import io
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import casadi as ca
import numpy as np

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.qp.backend import QPBackend
from mpc_casadi.qp.problem import QPSolution
from mpc_casadi.qp.solvers._common import box_vectors, check_bool, map_status

_S = SolverStatus

#: Plugins probed by :func:`working_plugins`, with options that silence their output.
PLUGIN_QUIET_OPTIONS: dict[str, dict[str, Any]] = {
    "qpoases": {"printLevel": "none"},
    "qrqp": {"print_iter": False, "print_header": False, "print_info": False},
    # no polishing (OSQP prints "Polishing not needed" whatever verbose says): ADMM to 1e-9 instead
    "osqp": {
        "osqp": {
            "verbose": False,
            "eps_abs": 1e-9,
            "eps_rel": 1e-9,
            "polishing": False,
            "max_iter": 20000,
        }
    },
    "proxqp": {"proxqp": {"eps_abs": 1e-12, "eps_rel": 0.0}},
    "highs": {"highs": {"output_flag": False, "qp_regularization_value": 1e-11, "time_limit": 5.0}},
    "daqp": {},
}
# Accuracy options (not verbosity): proxqp's eps_abs 1e-12 and highs with 1e-11 instead of its 1e-7
# QP regularisation (and a 5 s time limit: HiGHS stalled > 60 s on a cond-1e8 QP), else their
# answers fail the toolkit's gap/complementarity check (measured on
# tests/conftest.random_qp and LIPMWALK0: gap 3e-4 and 2e-5).
# Not probed: "ipqp" (in CasADi 3.8.2 it fails on QPs with equality constraints, "LDL
# factorization has zeros in D", and floods stderr) and "superscs" (a conic solver that reports
# no return_status and whose multipliers do not satisfy the QP's dual residual).

#: Native ``stats()["return_status"]`` of each plugin and its toolkit status. A status missing
#: here maps through CasADi's ``success`` flag (SOLVED if true, else UNKNOWN).
STATUS_MAPS: dict[str, dict[Any, SolverStatus]] = {
    "qpoases": {
        "Successful return.": _S.SOLVED,
        "Maximum number of working set recalculations performed.": _S.MAX_ITER,
        "Initial QP could not be solved due to infeasibility!": _S.PRIMAL_INFEASIBLE,
        "QP is infeasible.": _S.PRIMAL_INFEASIBLE,
        "Initial QP could not be solved due to unboundedness!": _S.DUAL_INFEASIBLE,
        "QP is unbounded.": _S.DUAL_INFEASIBLE,
        "Abnormal termination due to TQ factorisation.": _S.NUMERICAL_ERROR,
    },
    "qrqp": {
        "success": _S.SOLVED,
        "Maximum number of iterations reached": _S.MAX_ITER,
        "Failed to calculate search direction": _S.NUMERICAL_ERROR,
    },
    "osqp": {
        "solved": _S.SOLVED,
        "solved inaccurate": _S.SOLVED_INACCURATE,
        "maximum iterations reached": _S.MAX_ITER,
        "primal infeasible": _S.PRIMAL_INFEASIBLE,
        "primal infeasible inaccurate": _S.PRIMAL_INFEASIBLE,
        "dual infeasible": _S.DUAL_INFEASIBLE,
        "dual infeasible inaccurate": _S.DUAL_INFEASIBLE,
        "run time limit reached": _S.TIME_LIMIT,
        "problem non convex": _S.NONCONVEX,
        "interrupted": _S.UNKNOWN,
        "unsolved": _S.UNKNOWN,
    },
    "proxqp": {
        "PROXQP_SOLVED": _S.SOLVED,
        "PROXQP_MAX_ITER_REACHED": _S.MAX_ITER,
        "PROXQP_PRIMAL_INFEASIBLE": _S.PRIMAL_INFEASIBLE,
        "PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE": _S.PRIMAL_INFEASIBLE,
        "PROXQP_DUAL_INFEASIBLE": _S.DUAL_INFEASIBLE,
        "PROXQP_NOT_RUN": _S.UNKNOWN,
    },
    "highs": {
        "Optimal": _S.SOLVED,
        "Infeasible": _S.PRIMAL_INFEASIBLE,
        "Unbounded": _S.DUAL_INFEASIBLE,
        "Primal infeasible or unbounded": _S.PRIMAL_INFEASIBLE,
        "Iteration limit reached": _S.MAX_ITER,
        "Time limit reached": _S.TIME_LIMIT,
        "Solve error": _S.NUMERICAL_ERROR,
        "Not Set": _S.UNKNOWN,
    },
    # DAQP exit flags: 1 optimal, 2 soft optimal, -1 infeasible, -2 cycling, -3 unbounded,
    # -4 iteration limit, -5 nonconvex, -6 initial working set overdetermined, 0 not run.
    "daqp": {
        1: _S.SOLVED,
        2: _S.SOLVED_INACCURATE,
        -1: _S.PRIMAL_INFEASIBLE,
        -2: _S.NUMERICAL_ERROR,
        -3: _S.DUAL_INFEASIBLE,
        -4: _S.MAX_ITER,
        -5: _S.NONCONVEX,
        -6: _S.NUMERICAL_ERROR,
        0: _S.UNKNOWN,
    },
}


def quiet_conic(name: str, plugin: str, sparsity: dict[str, Any], opts: dict[str, Any]) -> Any:
    """``ca.conic(name, plugin, sparsity, opts)`` without qpOASES' licence notice.

    qpOASES prints the notice from its constructor, before CasADi passes ``printLevel`` on, and
    CasADi routes it to Python's ``sys.stdout``: that one construction message is dropped here.
    """
    if plugin != "qpoases":
        return ca.conic(name, plugin, sparsity, opts)
    with contextlib.redirect_stdout(io.StringIO()):
        return ca.conic(name, plugin, sparsity, opts)


def working_plugins() -> list[str]:
    """Return the plugins of :data:`PLUGIN_QUIET_OPTIONS` that load and solve a tiny QP here."""
    H = ca.DM([[2.0, 0.0], [0.0, 2.0]])
    A = ca.DM([[1.0, 1.0]])
    ok = []
    for plugin, opts in PLUGIN_QUIET_OPTIONS.items():
        if not ca.has_conic(plugin):
            continue
        try:
            solver = quiet_conic("probe", plugin, {"h": H.sparsity(), "a": A.sparsity()}, opts)
            res = solver(h=H, g=ca.DM([1.0, 1.0]), a=A, lba=1.0, uba=2.0, lbx=-10.0, ubx=10.0)
        except RuntimeError:
            continue
        x = np.array(res["x"]).ravel()
        if solver.stats().get("success") and np.allclose(x, 0.5, atol=1e-3):
            ok.append(plugin)
    return ok


@dataclass(frozen=True)
class CasadiConicSettings:
    """Settings of a ``casadi:<plugin>`` backend.

    Attributes
    ----------
    options
        Options passed to ``ca.conic`` on top of the plugin's quiet defaults
        (:data:`PLUGIN_QUIET_OPTIONS`); CasADi rejects unknown names at setup.
    warm_start
        Pass the previous x, lam_x and lam_a as initial guesses (only some plugins use them).
        ``None`` (default): the plugin's measured default, :data:`WARM_START_DEFAULT`.

    """

    options: Mapping[str, Any] = field(default_factory=dict)
    warm_start: bool | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.options, Mapping):
            raise ValidationError(f"options must be a mapping, got {self.options!r}")
        if self.warm_start is not None:
            check_bool(self.warm_start, "warm_start")


#: Plugins that must not be warm started by default. Measured on the Delphin2 constrained-dive
#: replay (200 consecutive QPs): qrqp warm started from the previous x/lam ends 79 of them at its
#: 1000-iteration cap (88 ms per solve); cold, it solves all 200 (6 ms per solve).
WARM_START_DEFAULT: dict[str, bool] = {"qrqp": False}

#: Plugins with a native wall-clock limit, and how to set it (seconds → conic options). CasADi
#: 3.8.2's osqp interface rejects OSQP's ``time_limit`` ("Not recognised") and its daqp one
#: ``time_limit`` ("Unknown option"); qrqp and proxqp have iteration caps only (qrqp 40 s and
#: proxqp 24 s measured on Maros–Meszaros problems): those are bounded by the process guard.
#: qpOASES is not listed: through CasADi 3.8.2 its ``CPUtime`` did not bound a solve (QSHARE1B:
#: 2.4–4.1 s with CPUtime 0.5 or 0.1, 500 working-set changes, "Successful return"), so it is
#: bounded by the process guard too.
TIME_LIMIT_OPTIONS: dict[str, Any] = {
    "highs": lambda t: {"highs": {"time_limit": t}},
}


def _merge(base: dict[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    """Merge conic options one level deep (plugin sub-dictionaries are merged, not replaced)."""
    out = dict(base)
    for k, v in extra.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = {**out[k], **v}
        else:
            out[k] = v
    return out


class CasadiConicBackend(QPBackend):
    """``ca.conic`` with H = P, a = [G; A], lba = [−inf; b], uba = [h; b], lbx/ubx = lb/ub.

    The conic Function is built once for the sparsity of P and [G; A]; each solve calls it with
    the current numbers. CasADi's multipliers are positive at an active upper bound, so
    z = lam_a[G rows], y = lam_a[A rows], z_box = lam_x (qpsolvers' convention).
    """

    plugin: ClassVar[str] = ""
    settings_type: ClassVar[type] = CasadiConicSettings
    # qpOASES keeps its hot-start active set inside the Function: after one QP with absurd data
    # it fails every later one ("Unable to perform homotopy") until the Function is rebuilt.
    rebuild_on_reset: ClassVar[bool] = True
    time_limit_rebuilds: ClassVar[bool] = True  # the limit is an option of the conic Function

    @classmethod
    def worker_spec(cls) -> tuple[str, str, Any]:
        """Rebuilt in a worker by :func:`make_casadi_backend` (the class is made at run time)."""
        return __name__, "make_casadi_backend", cls.plugin

    def _apply_time_limit(self, seconds: float) -> None:
        """Rebuild the conic Function with the plugin's native time limit (if it has one)."""
        if self.plugin in TIME_LIMIT_OPTIONS:
            self._setup()

    def _setup(self) -> None:
        p = self.problem
        n = p.n
        blocks = [M for M in (p.G, p.A) if M is not None]
        self._a = np.vstack(blocks) if blocks else np.zeros((0, n))
        opts = {**PLUGIN_QUIET_OPTIONS.get(self.plugin, {}), "error_on_fail": False}
        if self.native_time_limit is not None and self.plugin in TIME_LIMIT_OPTIONS:
            opts = _merge(opts, TIME_LIMIT_OPTIONS[self.plugin](self.native_time_limit))
        opts = _merge(opts, self.settings.options)
        self._solver = quiet_conic(
            "qp", self.plugin,
            {"h": ca.DM(p.P).sparsity(), "a": ca.DM(self._a).sparsity()},
            opts,
        )

    def _update(self, changed: dict[str, np.ndarray]) -> None:
        del changed  # the vectors are passed at every call

    def _solve(self) -> QPSolution:
        p = self.problem
        lb, ub = box_vectors(p)
        lba = [np.full(p.m_ineq, -np.inf)] if p.G is not None else []
        uba = [p.h] if p.G is not None else []
        if p.A is not None:
            lba.append(p.b)
            uba.append(p.b)
        args: dict[str, Any] = {
            "h": p.P, "g": p.q, "a": self._a, "lbx": lb, "ubx": ub,
            "lba": np.concatenate(lba) if lba else np.zeros(0),
            "uba": np.concatenate(uba) if uba else np.zeros(0),
        }
        warm = self.settings.warm_start
        if warm is None:
            warm = WARM_START_DEFAULT.get(self.plugin, True)
        if warm and self._warm is not None:
            args.update(self._warm)
        res = self._solver(**args)
        stats = self._solver.stats()
        native = stats.get("return_status")
        table = STATUS_MAPS.get(self.plugin, {})
        fallback = _S.SOLVED if stats.get("success") else _S.UNKNOWN
        status = map_status(table, native, fallback)
        x = np.array(res["x"], dtype=float).ravel()
        lam_a = np.array(res["lam_a"], dtype=float).ravel()
        lam_x = np.array(res["lam_x"], dtype=float).ravel()
        if status.has_iterate and np.all(np.isfinite(x)):
            self._warm = {"x0": x, "lam_x0": lam_x, "lam_a0": lam_a}
        else:
            x = np.full(p.n, np.nan)
        k = p.m_ineq
        info: dict[str, Any] = {}
        if stats.get("t_wall_solver"):
            info["native_solve_time"] = float(stats["t_wall_solver"])
        iters = stats.get("iter_count", 0)
        return QPSolution(
            x=x,
            z=lam_a[:k] if p.G is not None else None,
            y=lam_a[k:] if p.A is not None else None,
            z_box=lam_x if p.lb is not None or p.ub is not None else None,
            status=status, backend=self.name, native_status=str(native),
            iterations=max(int(iters), 0), info=info,
        )


def make_casadi_backend(plugin: str) -> type[CasadiConicBackend]:
    """Create the backend class registered as ``casadi:<plugin>``."""
    return type(
        f"Casadi_{plugin}_Backend",
        (CasadiConicBackend,),
        {
            "name": f"casadi:{plugin}",
            "plugin": plugin,
            "bound_kind": "time" if plugin in TIME_LIMIT_OPTIONS else "process",
            "install_hint": "pip install casadi (a build that ships the plugin)",
            "__doc__": f"CasADi conic plugin ``{plugin}`` (see :class:`CasadiConicBackend`).",
            "__module__": __name__,
        },
    )
