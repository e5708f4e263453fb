"""Model predictive control: receding-horizon iLQR closing the loop on the plant every period.

At each knot k the window `r[k : k+H+1]` is solved from the measured state (terminal weight
Qf where the window reaches the end of the path, Q elsewhere), warm-started from the previous
window's plan shifted by one step; its first control is applied to the plant. Where the
horizon covers the rest of the path and the plant is the model, this reproduces the
full-horizon iLQR plan (principle of optimality).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from .ilqr import ILQROptions, ilqr
from .problem import Plant, ProblemError, Status, TrackingProblem, check_plant, worst_status
from .results import AffineLaw, ControllerResult, MPCStats, Signal, SolverStats, measured_result


def mpc(
    problem: TrackingProblem,
    horizon: int,
    options: ILQROptions = ILQROptions(),
    plant: Plant | None = None,
    U_init: np.ndarray | None = None,
    progress: Callable[[int, int], object] | None = None,
) -> ControllerResult:
    """The MPC closed loop `(N, n)` / `(N-1, m)` with windows of `horizon` steps.

    `U_init: (N-1, m)` seeds the first window (default: the reference controls). The result's
    plan is the closed loop itself with zero gains (MPC's law is the re-solve), `iterations`
    the total over all windows, `stats.mpc` (`MPCStats`) the iterations and status per window and
    how many windows the iteration limit cut. On a `plant` the result's controls are the applied
    ones (what the robot ran), `commands` the windows' first controls.
    `status` is the worst window's (`worst_status`): `max_iterations` when any window was cut;
    `stats.reason` names the first window at it, with that window's reason, and how many were.
    A horizon shorter than the model's `pose_delay` cannot see the pose: `ProblemError`.
    `progress(k, N-1)` is called before each window; returning `Signal.STOP` ends the loop: the
    result's status is then "stopped" (states after knot k, controls from k on, are NaN).
    """
    delay = problem.model.pose_delay()
    if horizon < delay:
        raise ProblemError(
            "mpc.horizon",
            f"{horizon} cannot see the pose: {problem.model.name}'s controls reach it after {delay} steps; "
            f"allowed: {delay} or more",
        )
    if plant is not None:
        check_plant(plant)
    start = time.perf_counter()
    N, n, m = problem.N, problem.model.n, problem.model.m
    step = plant if plant is not None else problem.step
    see = plant.observe if plant is not None else np.asarray  # the window starts from the measured state
    ran_before = 0 if plant is None else len(plant.history)
    guess = np.array(problem.ur if U_init is None else U_init, dtype=float)
    X, U = np.full((N, n), np.nan), np.full((N - 1, m), np.nan)
    X[0] = problem.x0
    per_window, statuses, reasons = [], [], []
    window_options = replace(options, init="nominal")
    stopped_at = None
    for k in range(N - 1):
        if progress is not None and progress(k, N - 1) is Signal.STOP:
            stopped_at = k
            break
        end = min(k + horizon, N - 1)
        window = problem.window(k, end, see(X[k]))
        result = ilqr(window, U_init=guess[: end - k], options=window_options)
        per_window.append(result.iterations)
        statuses.append(result.status)
        reasons.append(result.reason)
        U[k] = result.plan_controls[0]
        X[k + 1] = step(X[k], U[k])
        shifted = result.plan_controls[1:]
        guess = np.concatenate([shifted, problem.ur[end : min(k + 1 + horizon, N - 1)]])  # extend with the reference
    applied = U.copy()
    if plant is not None:  # what the robot ran, NaN past a stop
        ran = np.array(plant.history[ran_before:], dtype=float).reshape(-1, m)
        applied[: len(ran)] = ran
    stats = SolverStats(
        iterations=int(sum(per_window)),
        solve_time_s=time.perf_counter() - start,
        reason=_reason(statuses, reasons, stopped_at, N - 1),
        mpc=MPCStats(horizon, tuple(per_window), tuple(statuses)),
    )
    status = Status.STOPPED if stopped_at is not None else worst_status(statuses)
    law = AffineLaw(X, U, np.zeros((N - 1, m, n)))
    return measured_result(problem, "mpc", law, X, applied, None if plant is None else U, status, stats)


def _reason(statuses: list[Status], reasons: list[str], stopped_at: int | None, windows: int) -> str:
    """Which test stopped the MPC run: the caller before window `stopped_at`, or the first window at
    the worst status with that window's reason, and how many of the windows run ended there."""
    if stopped_at is not None:
        return f"stopped by the caller before window k={stopped_at} of {windows}"
    worst = worst_status(statuses)
    first = statuses.index(worst)
    why = f": {reasons[first]}" if reasons[first] else ""
    return f"window k={first}{why}; {statuses.count(worst)} of {len(statuses)} windows at {worst}"
