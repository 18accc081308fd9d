"""The QP backend registry: guarded imports fill it, names resolve to backend classes."""

from __future__ import annotations

from functools import lru_cache
from typing import Any

from mpc_casadi.core.errors import BackendNotAvailableError
from mpc_casadi.qp.backend import QPBackend
from mpc_casadi.qp.problem import QPProblem, QPSolution
from mpc_casadi.qp.solvers.hildreth import HildrethBackend, HildrethSettings

DEFAULT_BACKEND = "hildreth"

#: Install hints of every backend name the toolkit knows, available here or not.
KNOWN_BACKENDS: dict[str, str] = {
    "hildreth": HildrethBackend.install_hint,
    "osqp": "pip install osqp",
    "proxqp": "pip install proxsuite",
    "daqp": "pip install daqp",
    "qpsolvers:<solver>": "pip install qpsolvers <solver> (e.g. daqp, quadprog, piqp, clarabel)",
    "casadi:<plugin>": "pip install casadi (plugins: qpoases, qrqp, osqp, proxqp, highs, daqp)",
    "hpipm": "pip install casadi (its hpipm plugin; stage-structured QPs only)",
}


@lru_cache(maxsize=1)
def _core_registry() -> dict[str, type[QPBackend]]:
    reg: dict[str, type[QPBackend]] = {"hildreth": HildrethBackend}
    try:
        from mpc_casadi.qp.solvers.osqp_ import OSQPBackend

        reg["osqp"] = OSQPBackend
    except ImportError:
        pass
    try:
        from mpc_casadi.qp.solvers.daqp_ import DaqpBackend

        reg["daqp"] = DaqpBackend
    except ImportError:
        pass
    try:
        from mpc_casadi.qp.solvers.proxqp_ import ProxQPBackend

        reg["proxqp"] = ProxQPBackend
    except ImportError:
        pass
    try:
        import qpsolvers

        from mpc_casadi.qp.solvers.qpsolvers_ import make_qpsolvers_backend

        for solver in sorted(qpsolvers.available_solvers):
            reg[f"qpsolvers:{solver}"] = make_qpsolvers_backend(solver)
    except ImportError:
        pass
    return reg


@lru_cache(maxsize=1)
def _casadi_registry() -> dict[str, type[QPBackend]]:
    """CasADi conic plugins, probed on first need (the probe solves a tiny QP per plugin)."""
    try:
        from mpc_casadi.qp.solvers.casadi_ import make_casadi_backend, working_plugins
    except ImportError:
        return {}
    plugins = working_plugins()
    return {f"casadi:{plugin}": make_casadi_backend(plugin) for plugin in plugins}


@lru_cache(maxsize=1)
def _structured_registry() -> dict[str, type[QPBackend]]:
    """Backends that need a :class:`~mpc_casadi.qp.staged.StagedQP` (not in the general list)."""
    from mpc_casadi.qp.solvers.hpipm_ import HpipmBackend, hpipm_available

    return {"hpipm": HpipmBackend} if hpipm_available() else {}


def structured_backends() -> list[str]:
    """Names of the stage-structure-exploiting backends usable here (e.g. ``"hpipm"``).

    They solve :class:`~mpc_casadi.qp.staged.StagedQP` problems only, so they are not part of
    :func:`available_backends` (whose backends solve any QP).
    """
    return list(_structured_registry())


def _registry() -> dict[str, type[QPBackend]]:
    return {**_core_registry(), **_casadi_registry()}


def available_backends() -> list[str]:
    """Return the names of the backends usable in this installation, default first."""
    return list(_registry())


def backend_info(name: str | None = None) -> dict[str, dict[str, Any]]:
    """Properties of each available backend (or of ``name`` only), keyed by registry name.

    Keys of each entry: ``bound`` — how :meth:`QPBackend.set_time_limit` bounds a solve
    ("time": the library's own wall-clock limit; "process": the library has none, so with a
    limit set each solve runs in a worker process that is killed at the limit), ``bound_detail``
    — that guard in words, ``rebuild_on_reset`` — whether :meth:`QPBackend.reset_warm_start`
    builds a new workspace, and ``install_hint``.
    """
    names = available_backends() if name is None else [name]
    out = {}
    for n in names:
        cls = get_backend(n)
        out[n] = {
            "bound": cls.bound_kind,
            "bound_detail": BOUND_DETAILS[cls.bound_kind],
            "rebuild_on_reset": cls.rebuild_on_reset,
            "install_hint": cls.install_hint,
        }
    return out


#: What each ``bound`` of :func:`backend_info` guarantees.
BOUND_DETAILS: dict[str, str] = {
    "time": (
        "the library's own wall-clock limit, set a margin below s (max(5 ms, 10 %), raised by "
        "any measured overrun) so that the toolkit's check fits in s; checked between the "
        "library's iterations (one iteration, or a rebuild of the workspace, can overrun it); "
        "an unverified answer after the limit is TIME_LIMIT"
    ),
    "process": (
        "no limit in the library: with set_time_limit(s) every solve runs in a worker process "
        "(about 0.1-0.5 ms of overhead) that is killed before s (a margin of at least 20 ms, "
        "from the measured kill latency); the solve then returns TIME_LIMIT and a worker "
        "forked from a pre-imported zygote is set up on the guard's first data"
    ),
}


def get_backend(name: str) -> type[QPBackend]:
    """Return the backend class registered as ``name``.

    Raises
    ------
    BackendNotAvailableError
        If ``name`` is unknown or its package is not installed; the message lists the
        available names and how to install the missing one.

    """
    core = _core_registry()
    if name in core:
        return core[name]
    structured = _structured_registry()
    if name in structured:
        return structured[name]
    reg = _registry()
    if name in reg:
        return reg[name]
    family = name.split(":", 1)[0] + ":<" if ":" in name else name
    hint = next((h for k, h in KNOWN_BACKENDS.items() if k.startswith(family)), None)
    hint_text = f"; to install it: {hint}" if hint else ""
    raise BackendNotAvailableError(
        f"QP backend {name!r} is not available{hint_text}. Available here: {list(reg)}. "
        f"Known backends and install hints: {KNOWN_BACKENDS}"
    )


def make_backend(name: str, problem: QPProblem, settings: Any | None = None) -> QPBackend:
    """Build the backend ``name`` for ``problem`` (setup happens here, once)."""
    return get_backend(name)(problem, settings)


def solve_qp(
    problem: QPProblem, backend: str = DEFAULT_BACKEND, settings: Any | None = None
) -> QPSolution:
    """Solve one QP with a fresh backend and return the verified solution."""
    return make_backend(backend, problem, settings).solve()


__all__ = [
    "BOUND_DETAILS",
    "DEFAULT_BACKEND",
    "KNOWN_BACKENDS",
    "HildrethBackend",
    "HildrethSettings",
    "available_backends",
    "backend_info",
    "get_backend",
    "make_backend",
    "solve_qp",
    "structured_backends",
]
