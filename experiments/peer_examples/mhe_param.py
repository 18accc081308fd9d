"""acados' MHE-with-parameter example (pendulum on a cart, unknown rod length) with the toolkit.

A transcription of ``examples/acados_python/getting_started/mhe/minimal_example_mhe_with_param.py``
(acados, BSD-2), written anew: the same cart-pole (M = 1 kg, m = 0.1 kg, l = 0.8 m), the same
swing-up trajectory (an OCP from the hanging position, N = 20 steps of 0.05 s, |F| ≤ 80 N,
weights diag(1e3, 1e3, 1e-2, 1e-2) on x and 1e-2 on F), full-state measurements, the rod length
l estimated from a wrong prior (1.0 m) with acados' weights: arrival diag(0.1, 0.01, 0.01, 0.01,
10), process noise 10·diag(0.1, 0.01, 0.01, 0.01), measurements 2·diag(0.1, 0.01, 0.01, 0.01).
The toolkit's covariances are their inverses; acados' noise w is a rate added to ẋ and held over
the step, so its discrete covariance here is DT²·W⁻¹. acados solves the whole 21-node window
once; here the moving horizon estimator runs over the samples as they arrive (window 20, growing
from one sample), so its last solve is acados' problem (with a measurement at the last node too,
which acados' terminal stage lacks). The EKF runs on the same model with l appended as a
noise-free state; the toolkit's RTI variant (one Gauss–Newton QP per sample) runs as well.

``objective``: RMS error of the filtered estimates x̂(k|k) of the four states over the run (lower
is better); ``l_error``: |l̂ − l| at the end; ``batch_rms``: RMS error of the last window (acados'
smoothed trajectory). The example has no bounds (``max_violation`` 0 by construction).
``acados_mhe_param`` is the example as published (noise-free measurements);
``acados_mhe_param_noisy`` uses the noise level the example sets and then overrides (σ = 0.1 on
every state, seeded).
"""
# ruff: noqa: E402  (the thread limits below must be set before numpy is imported)

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import time

import casadi as ca
import numpy as np

from mpc_casadi.core.dynamics import DiscreteModel
from mpc_casadi.core.model import Model
from mpc_casadi.estimation.ekf import DisturbanceEKF
from mpc_casadi.estimation.mhe import MovingHorizonEstimator
from mpc_casadi.estimation.mhe_settings import MHESettings

DT = 0.05
N = 20
F_MAX = 80.0
L_TRUE = 0.8
L_PRIOR = 1.0
CART_MASS, BALL_MASS, GRAVITY = 1.0, 0.1, 9.81
ARRIVAL_WEIGHT = np.array([0.1, 0.01, 0.01, 0.01, 10.0])
NOISE_WEIGHT = 10.0 * np.array([0.1, 0.01, 0.01, 0.01])
MEASUREMENT_WEIGHT = 2.0 * np.array([0.1, 0.01, 0.01, 0.01])


def cart_pole(length: ca.SX | float) -> tuple[ca.SX, ca.SX, ca.SX]:
    """States (position, angle, velocity, angular rate), force input, ẋ for a rod ``length``."""
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("F", 1)
    th, v, om = x[1], x[2], x[3]
    c, s = ca.cos(th), ca.sin(th)
    den = CART_MASS + BALL_MASS - BALL_MASS * c * c
    acc = (-BALL_MASS * length * s * om * om + BALL_MASS * GRAVITY * c * s + u[0]) / den
    alpha = (-BALL_MASS * length * c * s * om * om + u[0] * c
             + (CART_MASS + BALL_MASS) * GRAVITY * s) / (length * den)
    return x, u, ca.vertcat(v, om, acc, alpha)


def parametric_model() -> Model:
    """The cart-pole with the rod length as a model parameter (nominal: the wrong prior)."""
    length = ca.SX.sym("l", 1)
    x, u, rhs = cart_pole(length[0])
    return Model(x, u, rhs, x, name="cart_pole", p=length, p_nominal=[L_PRIOR],
                 state_names=("x", "theta", "v", "omega"), input_names=("F",),
                 parameter_names=("l",))


def augmented_model() -> Model:
    """The cart-pole with l appended as a fifth state (l̇ = 0), for the EKF."""
    z = ca.SX.sym("z", 5)
    x, u, rhs = cart_pole(z[4])
    rhs = ca.substitute(rhs, x, z[:4])
    return Model(z, u, ca.vertcat(rhs, 0.0), z[:4], name="cart_pole_l")


def swing_up() -> tuple[np.ndarray, np.ndarray]:
    """The example's data: the OCP's swing-up, states (N+1, 4) and forces (N, 1), l = 0.8."""
    x, u, rhs = cart_pole(L_TRUE)
    plant = DiscreteModel.from_model(Model(x, u, rhs, x), DT)
    opti = ca.Opti()
    X = opti.variable(4, N + 1)
    U = opti.variable(1, N)
    opti.subject_to(X[:, 0] == np.array([0.0, np.pi, 0.0, 0.0]))
    Wx = ca.DM(np.diag([1e3, 1e3, 1e-2, 1e-2]))
    cost = 0
    for k in range(N):
        opti.subject_to(X[:, k + 1] == plant.F(X[:, k], U[:, k]))
        cost += ca.bilin(Wx, X[:, k], X[:, k]) + 1e-2 * U[0, k] ** 2
    cost += ca.bilin(Wx, X[:, N], X[:, N])
    opti.subject_to(opti.bounded(-F_MAX, U, F_MAX))
    opti.minimize(0.5 * cost)
    opti.set_initial(X, np.tile([[0.0], [np.pi], [0.0], [0.0]], (1, N + 1)))
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
    sol = opti.solve()
    return np.asarray(sol.value(X)).T, np.asarray(sol.value(U)).reshape(N, 1)


def _estimators() -> dict[str, object]:
    cov_meas = 1.0 / MEASUREMENT_WEIGHT
    cov_noise = DT**2 / NOISE_WEIGHT  # acados' w is a rate held over the step: Δz ≈ DT·w
    cov_arrival = 1.0 / ARRIVAL_WEIGHT
    x0 = np.array([0.0, np.pi, 0.0, 0.0])
    ests: dict[str, object] = {}
    for solver in ("ipopt", "sqp", "rti"):
        ests[f"toolkit-mhe-{solver}"] = MovingHorizonEstimator(
            parametric_model(), DT, "none", Q=cov_noise, R=cov_meas, P0=cov_arrival[:4], x0=x0,
            settings=MHESettings(window=N, solver=solver, max_iter=100),
            estimate_parameters=True, p0=[L_PRIOR], parameter_covariance=cov_arrival[4:],
        )
    ests["toolkit-ekf"] = DisturbanceEKF(
        augmented_model(), DT, "none", Q=np.r_[cov_noise, 0.0], R=cov_meas, P0=cov_arrival,
        x0=np.r_[x0, L_PRIOR],
    )
    return ests


def _run_once(name: str, est, Y: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, float, list]:
    est.reset()
    Z, times = [], []
    for k in range(Y.shape[0]):
        t0 = time.process_time()
        if name == "toolkit-ekf":
            if k:
                est.predict(U[k - 1])
            z = est.correct(Y[k])
            l_hat = float(z[4])
        else:
            z = est.make_step(Y[k], U[k - 1] if k else None)
            l_hat = float(est.p_hat[0])
        times.append(time.process_time() - t0)
        Z.append(z[:4])
    return np.array(Z), l_hat, times


def run(quick: bool = True) -> list[dict]:
    """Rows ``{"example", "contender", "objective", "max_violation", "step_ms_median", …}``."""
    X, U = swing_up()
    repeats = 3 if quick else 15
    rows = []
    for example, sigma in (("acados_mhe_param", 0.0), ("acados_mhe_param_noisy", 0.1)):
        rng = np.random.default_rng(0)
        Y = X + sigma * rng.standard_normal(X.shape)
        ests = _estimators()
        for name, est in ests.items():  # untimed warm-up: builds the solvers of every window
            _run_once(name, est, Y, U)
        times: dict[str, list[float]] = {k: [] for k in ests}
        result: dict[str, tuple[np.ndarray, float]] = {}
        for _ in range(repeats):  # interleaved repetitions, medians of CPU time
            for name, est in ests.items():
                Z, l_hat, t = _run_once(name, est, Y, U)
                times[name] += t
                result[name] = (Z, l_hat)
        for name, (Z, l_hat) in result.items():
            row = {
                "example": example,
                "contender": name,
                "objective": float(np.sqrt(np.mean((Z - X) ** 2))),
                "max_violation": 0.0,
                "step_ms_median": 1e3 * float(np.median(times[name])),
                "l_error": abs(l_hat - L_TRUE),
                "noise_std": sigma,
            }
            if name != "toolkit-ekf":
                est = ests[name]
                win = est.window_estimates
                row["batch_rms"] = float(np.sqrt(np.mean((win[:, :4] - X) ** 2)))
                row["solutions"] = est.counters["solution"]
            rows.append(row)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer timing repetitions")
    parser.add_argument("--json", action="store_true", help="JSON lines (default: a table)")
    args = parser.parse_args()
    rows = run(args.quick)
    for row in rows:
        if args.json:
            print(json.dumps(row))
        else:
            print(f"{row['example']:24s} {row['contender']:18s} rms={row['objective']:.3e} "
                  f"|l̂-l|={row['l_error']:.3e} step={row['step_ms_median']:.3f} ms")


if __name__ == "__main__":
    main()
