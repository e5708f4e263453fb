"""Model predictive control: receding-horizon iLQR closing the loop on the plant every period.

At each knot k the window `r[k : k+H+1]` is solved from the measured state (terminal weight
Qf where the window reaches the end of the path, Q elsewhere), warm-started from the previous
window's plan shifted by one step; its first control is applied to the plant. Where the
horizon covers the rest of the path and the plant is the model, this reproduces the
full-horizon iLQR plan (principle of optimality).
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from .ilqr import ILQROptions, ilqr
from .problem import ControllerResult, Plant, TrackingProblem, tracking_metrics


def mpc(
    problem: TrackingProblem,
    horizon: int,
    options: ILQROptions = ILQROptions(),
    plant: Plant | None = None,
    U_init: np.ndarray | None = None,
) -> ControllerResult:
    """The MPC closed loop `(N, n)` / `(N-1, m)` with windows of `horizon` steps.

    `U_init: (N-1, m)` seeds the first window (default: the reference controls). The result's
    plan is the closed loop itself with zero gains (MPC's law is the re-solve), `iterations`
    the total over all windows, `info["window_iterations"]` per knot.
    """
    if horizon < 1:
        raise ValueError(f"mpc.horizon: {horizon} is out of range; allowed: 1 or more")
    start = time.perf_counter()
    N, n, m = problem.N, problem.model.n, problem.model.m
    step = plant if plant is not None else problem.step
    see = plant.observe if plant is not None else np.asarray  # the window starts from the measured state
    guess = np.array(problem.ur if U_init is None else U_init, dtype=float)
    X, U = np.empty((N, n)), np.empty((N - 1, m))
    X[0] = problem.x0
    per_window = []
    window_options = replace(options, init="nominal")
    for k in range(N - 1):
        end = min(k + horizon, N - 1)
        window = TrackingProblem(
            problem.model,
            problem.dt,
            problem.r[k : end + 1],
            problem.ur[k:end],
            problem.Q,
            problem.R,
            problem.Qf if end == N - 1 else problem.Q,
            see(X[k]),
        )
        result = ilqr(window, U_init=guess[: end - k], options=window_options)
        per_window.append(result.iterations)
        U[k] = result.plan_controls[0]
        X[k + 1] = step(X[k], U[k])
        shifted = result.plan_controls[1:]
        guess = np.concatenate([shifted, problem.ur[end : min(k + 1 + horizon, N - 1)]])  # extend with the reference
    applied = U if plant is None else np.array(plant.history[-(N - 1) :])  # what the robot ran
    return ControllerResult(
        name="mpc",
        plan_states=X,
        plan_controls=U,
        gains=np.zeros((N - 1, m, n)),
        states=X,
        controls=applied,
        cost=float(problem.cost(X, applied)),
        metrics=tracking_metrics(problem, X, applied),
        status="converged",
        iterations=int(sum(per_window)),
        solve_time_s=time.perf_counter() - start,
        info={"horizon": horizon, "window_iterations": per_window},
        commands=None if plant is None else U,
    )
