"""The controller step law as a CasADi Function, to embed in CasADi graphs and simulations."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np

from mpc_casadi.core.errors import BackendNotAvailableError, ValidationError

if TYPE_CHECKING:
    from mpc_casadi.linear.controller import MPCController

DEFAULT_CONIC = "qrqp"
"""CasADi's own active-set QP solver (always built in)."""

_IN, _OUT = ["x_hat", "r", "u_prev"], ["u", "du"]
_QUIET = {
    "qrqp": {"print_iter": False, "print_header": False, "print_info": False},
    "osqp": {"osqp": {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "polish": True}},
    "qpoases": {"printLevel": "none"},
    "daqp": {},
}


def casadi_step(
    controller: MPCController,
    *,
    constrained: bool = True,
    plugin: str = DEFAULT_CONIC,
    plugin_options: dict[str, Any] | None = None,
    name: str = "mpc_step",
) -> ca.Function:
    """Return the controller's step as ``ca.Function`` ``(x_hat, r, u_prev) -> (u, du)``.

    Parameters
    ----------
    controller
        The :class:`~mpc_casadi.linear.controller.MPCController` whose QP matrices are exported (the
        condensed ones; for a sparse formulation its condensed twin, which has the same
        minimiser).
    constrained
        ``False``: the unconstrained receding-horizon law, the first move of eq. (11),
        ``Δu = E⁻¹(R_q r − F_q x̂)`` — linear, with no clamping (it is the law analysed by
        :func:`mpc_casadi.sim.loop_analysis.unconstrained_loop`). ``True``: the QP
        ``min ½ΔUᵀEΔU + ΔUᵀ(F_q x̂ − R_q r) s.t. MΔU ≤ γ(u_prev, x̂)`` solved by CasADi's
        :func:`casadi.conic` with ``plugin``, then rate- and amplitude-clamped exactly as
        :meth:`InputConstraints.clamp` (the applied input always respects the hard limits).
    plugin
        A CasADi conic plugin, e.g. ``"qrqp"`` (default, built in), ``"osqp"``, ``"qpoases"``,
        ``"daqp"`` (each measured equal to the toolkit's QP answer; ``"hpipm"`` cannot take the
        dense condensed structure).
    plugin_options
        Options for the plugin (default: quiet, tight tolerances for the first-order ones).
    name
        Name of the returned Function.

    Returns
    -------
    casadi.Function
        Inputs ``x_hat`` (augmented estimate, ``n``), ``r`` (set-point, ``ny``), ``u_prev``
        (``nu``); outputs ``u`` (applied input) and ``du = u − u_prev``. Works on numbers and on
        MX symbols (e.g. inside a CasADi closed-loop map).

    Raises
    ------
    BackendNotAvailableError
        If this CasADi build has no ``plugin``.

    Notes
    -----
    The function evaluates the step law only: the observer, the fallback ladder and the input
    validation of :meth:`MPCController.make_step` stay in Python (the estimate is an input).

    """
    from mpc_casadi.linear.formulation import SparseFormulation

    form = controller.formulation
    cond = form.condensed if isinstance(form, SparseFormulation) else form
    na, ny, nu = cond.augmented.nx, controller.ny, controller.nu
    x = ca.MX.sym("x_hat", na)
    r = ca.MX.sym("r", ny)
    u_prev = ca.MX.sym("u_prev", nu)
    q = ca.mtimes(ca.DM(cond.Fq), x) - ca.mtimes(ca.DM(cond.Rq), r) + ca.DM(cond.q0)
    lim = controller.constraints
    if not constrained:
        n = cond.n_du
        gains = np.linalg.solve(cond.hard_E, np.hstack([cond.Fq[:n], cond.Rq[:n]]))[:nu]
        du = -ca.mtimes(ca.DM(gains[:, :na]), x) + ca.mtimes(ca.DM(gains[:, na:]), r)
        return ca.Function(name, [x, r, u_prev], [u_prev + du, du], _IN, _OUT)
    check_plugin(plugin)
    cons = cond.constraints
    m = cons.M.shape[0]
    H = ca.DM(cond.E)
    M = ca.DM(cons.M) if m else ca.DM.zeros(0, cond.n_var)
    opts = dict(_QUIET.get(plugin, {}))
    opts.update(plugin_options or {})
    opts.setdefault("error_on_fail", False)
    solver = ca.conic(f"{name}_qp", plugin, {"h": H.sparsity(), "a": M.sparsity()}, opts)
    if m:
        uba = ca.DM(cons.gamma0) + ca.mtimes(ca.DM(cons.Gamma), u_prev)
        if cons.Gx is not None:
            uba = uba + ca.mtimes(ca.DM(cons.Gx), x)
        lba = ca.DM.ones(m) * -np.inf
        sol = solver(h=H, g=q, a=M, lba=lba, uba=uba)
    else:
        sol = solver(h=H, g=q, a=M)
    du_qp = sol["x"][:nu]
    du_c = ca.fmin(ca.fmax(du_qp, ca.DM(lim.du_min)), ca.DM(lim.du_max))
    u = ca.fmin(ca.fmax(u_prev + du_c, ca.DM(lim.u_min)), ca.DM(lim.u_max))
    return ca.Function(name, [x, r, u_prev], [u, u - u_prev], _IN, _OUT)


def check_plugin(plugin: str) -> str:
    """Return ``plugin`` if CasADi has it as a conic solver, else raise with the known ones."""
    if not isinstance(plugin, str):
        raise ValidationError(f"plugin must be a string, got {plugin!r}")
    if not ca.has_conic(plugin):
        known = [p for p in _QUIET if ca.has_conic(p)]
        raise BackendNotAvailableError(f"no CasADi conic plugin {plugin!r}; available: {known}")
    return plugin
