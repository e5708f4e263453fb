"""LQR controllers on the linearized reference: per-waypoint (the paper's) and TVLQR."""

from __future__ import annotations

import time

import numpy as np

from .backends import Backend, BackendChoice
from .dare import Batch, dare_reduced, lqr_gains
from .problem import Plant, ProblemError, Status, TrackingProblem, check_plant, linearize
from .results import AffineLaw, ControllerResult, LQRStats, SolverStats, measured_result
from .riccati import backward_pass
from .scan import log_growth
from .sim import DEFAULT_CHOICE, closed_loop, plant_loop, resolve

STABLE_RADIUS = 1.0 - 1e-9  # a closed loop at or above this spectral radius is not stabilizing
DIVERGED_SENSITIVITY = 1.0 / np.sqrt(np.finfo(float).eps)  # ~6.7e7: beyond it half the digits are round-off


class LQRUndefinedError(ProblemError):
    """The per-waypoint DARE has a stabilizing solution at no knot at all."""


def dare_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Infinite-horizon discrete LQR gain `K: (m, n)` (`u = -K x`) from scipy's DARE.

    Raises `np.linalg.LinAlgError` when there is no stabilizing solution, including the case
    where scipy returns a finite solution whose closed loop `A - B K` is not stable.
    """
    return _scipy_dare(A, B, Q, R)[1]


def _scipy_dare(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """scipy's DARE solution `S: (n, n)` of one knot and its gain `K: (m, n)`, checked stabilizing
    (`dare_gain`'s errors)."""
    try:
        import scipy.linalg  # here: the batched doubling needs no scipy, and it costs 0.3 s at start-up

        S = scipy.linalg.solve_discrete_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise np.linalg.LinAlgError(f"DARE has no solution ({exc})") from None
    if not np.all(np.isfinite(S)):
        raise np.linalg.LinAlgError("DARE solution is not finite")
    K = lqr_gains(A[None], B[None], R, S[None])[0]
    radius = _radius(A[None], B[None], K[None])[0]
    if not radius < STABLE_RADIUS:
        raise np.linalg.LinAlgError(f"closed loop not stable (spectral radius {radius:.6f})")
    return S, K


def _radius(A: np.ndarray, B: np.ndarray, K: np.ndarray) -> np.ndarray:
    """The spectral radius `(N,)` of every knot's closed loop `A - B K`."""
    with np.errstate(all="ignore"):
        return np.abs(np.linalg.eigvals(A - B @ K)).max(axis=-1)


def _stabilizing(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, S: np.ndarray, converged: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The gains `K: (N, m, n)` of a batch's DARE solutions `S: (N, n, n)` and the mask `(N,)` of the knots
    whose solution is taken: `converged`, finite gains and, where Q is only semidefinite (the doubling
    also converges where Q does not see a mode, to a solution that does not stabilize it), a stable closed
    loop `A - B K` (spectral radius below `STABLE_RADIUS`)."""
    K = lqr_gains(A, B, R, S)
    taken = converged & np.isfinite(K).all(axis=(1, 2))
    if np.linalg.eigvalsh(Q).min() <= 0.0:
        taken &= _radius(A, B, K) < STABLE_RADIUS
    return K, taken


def dare_value(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, dare: Batch = dare_reduced
) -> np.ndarray | None:
    """The stabilizing DARE solution `S: (n, n)` of one knot `(A: (n, n), B: (n, m), Q, R)` (the
    infinite-horizon cost-to-go `x'Sx / 2` of the linear loop), by `dare` (`dare_reduced`, or a
    backend's `Backend.dare`, taken where it stabilizes the loop: `_stabilizing`) and else scipy's;
    None where there is none."""
    S, converged = dare(A[None], B[None], Q, R)
    if _stabilizing(A[None], B[None], Q, R, S, converged)[1][0]:
        return S[0]
    try:
        S = _scipy_dare(A, B, Q, R)[0]
    except np.linalg.LinAlgError:  # no stabilizing solution
        return None
    return 0.5 * (S + S.T)


def per_waypoint_gains(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, dare: Batch = dare_reduced
) -> tuple[np.ndarray, dict[int, str]]:
    """`K: (N, m, n)` with `K[k]` the DARE gain of `(A[k], B[k], Q, R)` (as `dare_gain`), and the
    knots where that is undefined with the reason.

    All knots are solved together by `dare` (`dare_reduced`, or a backend's `Backend.dare`); those
    it cannot settle, or (when Q is only semidefinite, so a mode may be unseen) whose closed loop
    `A - B K` is not stable, go to scipy through `dare_gain`. Fallback at an undefined knot:
    the gain of the nearest earlier defined knot (the robot keeps the gain it had), or of the
    first defined knot before any. Raises `LQRUndefinedError` when no knot is defined.
    """
    N, n, m = B.shape
    S, converged = dare(A, B, Q, R)
    K, settled = _stabilizing(A, B, Q, R, S, converged)
    undefined: dict[int, str] = {}
    for k in np.flatnonzero(~settled):
        try:
            K[k] = dare_gain(A[k], B[k], Q, R)
        except np.linalg.LinAlgError as exc:
            undefined[int(k)] = str(exc)
    if len(undefined) == N:
        raise LQRUndefinedError(
            "Q",
            f"per-waypoint LQR is undefined at every knot ({undefined[0]}): the DARE needs every "
            "state mode to be stabilizable and seen by Q; a zero weight on x or y, or a reference "
            "that never moves, makes it undefined. Use TVLQR or raise the x/y weights.",
        )
    defined = np.array(sorted(set(range(N)) - set(undefined)))
    for k in undefined:
        earlier = defined[defined < k]
        K[k] = K[earlier[-1] if earlier.size else defined[0]]
    return K, undefined


def closed_loop_sensitivity(
    problem: TrackingProblem, states: np.ndarray, controls: np.ndarray, gains: np.ndarray
) -> float:
    """`max_k max |d x_k / d x_0|` of the closed loop `states: (N, n)`, `controls: (N-1, m)` of the
    law with `gains: (N-1, m, n)`: the product of `A_j + B_j G_j` along the trajectory
    (`scan.log_growth`, renormalized as it grows: a finite-time Lyapunov measure), at least 1.
    A perturbation of x0 (or round-off) is amplified by up to this factor; inf where the
    product stops being finite (before it is zero)."""
    A, B = linearize(problem, states, controls)
    logs = log_growth(A + B @ gains)
    unusable = ~np.isfinite(logs)
    if unusable.any():
        first = int(np.argmax(unusable))
        if logs[first] != -np.inf:  # not finite: diverged
            return np.inf
        logs = logs[:first]  # zero from here on: nothing is amplified any more
    return float(np.exp(min(max(0.0, logs.max(initial=0.0)), 700.0)))


def _lqr_result(
    problem: TrackingProblem,
    name: str,
    law: AffineLaw,
    plant: Plant | None,
    backend: Backend | BackendChoice,
    solve_time_s: float,
    mode: str,
    undefined: dict[int, str] | None = None,
) -> ControllerResult:
    """The measured closed loop of an LQR law, status `diverged` where the closed loop is not
    finite or amplifies round-off in x0 past `DIVERGED_SENSITIVITY` (its trajectory and cost
    are then digits of round-off, not a result), else `ok`."""
    if plant is None:
        X, U = closed_loop(problem, law.plan_states, law.plan_controls, law.gains, backend=backend)
        commands = None
    else:
        X, U, commands = plant_loop(problem, law.plan_states, law.plan_controls, law.gains, plant)
    cost = float(problem.cost(X, U))
    finite = np.all(np.isfinite(X)) and np.isfinite(cost)
    sensitivity = closed_loop_sensitivity(problem, X, U, law.gains) if finite else np.inf
    status, reason = Status.OK, ""
    if not sensitivity < DIVERGED_SENSITIVITY:
        status = Status.DIVERGED
        reason = (
            f"closed loop diverged: a change of x0 is amplified {sensitivity:.1e}x "
            f"(limit {DIVERGED_SENSITIVITY:.1e}); its trajectory and cost are round-off"
        )
    undefined = undefined or {}
    lqr = LQRStats(
        mode, sensitivity, tuple(sorted(undefined)), dict(undefined),
        "hold_previous_gain" if undefined else None,
    )  # fmt: skip
    stats = SolverStats(solve_time_s=solve_time_s, reason=reason, lqr=lqr)
    return measured_result(problem, name, law, X, U, commands, status, stats)


def per_waypoint_lqr(
    problem: TrackingProblem, plant: Plant | None = None, backend: Backend | BackendChoice = DEFAULT_CHOICE
) -> ControllerResult:
    """The paper's controller: at each knot the DARE gain of the model linearized at
    `(r_k, ur_k)`, law `u_k = ur_k - K_k (x_k - r_k)`, closed on `plant` (default: the model,
    by `backend`).

    `stats.lqr.undefined_knots` lists the knots where the DARE had no stabilizing solution and
    the held gain was used instead (`undefined_reasons` says why). `status` is `diverged` where
    the closed loop ran away (`closed_loop_sensitivity`), else `ok`.
    """
    if plant is not None:
        check_plant(plant)  # before the solve, not after it
    start = time.perf_counter()
    A, B = linearize(problem, problem.r, problem.ur)
    K, undefined = per_waypoint_gains(A, B, problem.Q, problem.R, resolve(backend, problem).dare)
    elapsed = time.perf_counter() - start
    law = AffineLaw(problem.r, problem.ur, -K)
    return _lqr_result(problem, "lqr", law, plant, backend, elapsed, "per_waypoint", undefined)


def tvlqr_gains(problem: TrackingProblem) -> np.ndarray:
    """Finite-horizon time-varying LQR gains `G: (N-1, m, n)` along the reference, in the law
    `u_k = ur_k + G_k (x_k - r_k)` (so `G = -K` of the textbook `u = -K x`)."""
    A, B = linearize(problem, problem.r, problem.ur)
    bp = backward_pass(problem, problem.r, problem.ur, A, B)
    if bp is None:  # cannot happen: R is positive definite and Vxx stays semidefinite
        raise np.linalg.LinAlgError("TVLQR: R + B'PB is not positive definite")
    return bp.K


def tvlqr(
    problem: TrackingProblem, plant: Plant | None = None, backend: Backend | BackendChoice = DEFAULT_CHOICE
) -> ControllerResult:
    """Finite-horizon LQR on the linearized reference (the Riccati recursion backwards with
    the problem's Q, R and Qf), law `u_k = ur_k + G_k (x_k - r_k)`."""
    if plant is not None:
        check_plant(plant)
    start = time.perf_counter()
    G = tvlqr_gains(problem)
    elapsed = time.perf_counter() - start
    return _lqr_result(problem, "tvlqr", AffineLaw(problem.r, problem.ur, G), plant, backend, elapsed, "tvlqr")
