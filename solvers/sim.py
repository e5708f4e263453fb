"""Rollouts and closed loops of the model, and closed loops on a plant: every one through a
backend (`solvers.backends`), chosen by an explicit `BackendChoice` or given as the solve's own.

A `backend` argument is a `Backend` instance (the one a solve runs on) or a `BackendChoice`
(default: "auto", `BackendChoice()`).
"""

from __future__ import annotations

import numpy as np

from .backends import Backend, BackendChoice, Expansion
from .plants import feedback
from .problem import Plant, Status, TrackingProblem, check_plant
from .results import AffineLaw, ControllerResult, SolverStats, measured_result

DEFAULT_CHOICE = BackendChoice()  # "auto" with the default thresholds


def resolve(backend: Backend | BackendChoice, problem: TrackingProblem) -> Backend:
    """The backend instance of `backend` for `problem` (without control limits)."""
    return backend.select(problem) if isinstance(backend, BackendChoice) else backend


def rollout(
    problem: TrackingProblem,
    U: np.ndarray,
    x0: np.ndarray | None = None,
    backend: Backend | BackendChoice = DEFAULT_CHOICE,
) -> np.ndarray:
    """Open-loop states `(N, n)` of the model driven by `U: (N-1, m)` from `x0` (default the
    problem's): the closed loop with zero gains."""
    T, n, m = U.shape[0], problem.model.n, problem.model.m
    start = problem.x0 if x0 is None else np.asarray(x0, dtype=float)
    guess = np.broadcast_to(start, (T + 1, n))  # a constant start converges on these models (tests)
    return resolve(backend, problem).closed_loop(problem, start, guess, U, np.zeros((T, m, n)))[0]


def cost_gradient(
    problem: TrackingProblem, U: np.ndarray, backend: Backend | BackendChoice = DEFAULT_CHOICE
) -> np.ndarray:
    """dJ/dU `(N-1, m)` of the single-shooting cost `J(rollout(x0, U), U)`, by an adjoint pass."""
    return Expansion.at(problem, rollout(problem, U, backend=backend), U).adjoint[1]


def plant_loop(
    problem: TrackingProblem, plan_states: np.ndarray, plan_controls: np.ndarray, gains: np.ndarray, plant: Plant
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The closed loop on a stateful `plants.Plant`, one period at a time from the problem's x0:
    the law acts on what the plant lets the controller see (`plant.observe`). Returns the true
    states `(N, n)`, the applied controls `(N-1, m)` (what the robot ran) and the commands `(N-1, m)`;
    `TypeError` naming `plant` where it is not a `problem.Plant`."""
    check_plant(plant)
    N = plan_states.shape[0]
    X, commands = np.empty((N, problem.model.n)), np.empty(plan_controls.shape)
    X[0] = problem.x0
    start = len(plant.history)
    for k in range(N - 1):
        commands[k] = feedback(plan_controls[k], gains[k], plant.observe(X[k]) - plan_states[k])
        X[k + 1] = plant(X[k], commands[k])
    return X, np.array(plant.history[start:]).reshape(commands.shape), commands


def closed_loop(
    problem: TrackingProblem,
    plan_states: np.ndarray,
    plan_controls: np.ndarray,
    gains: np.ndarray,
    plant: Plant | None = None,
    backend: Backend | BackendChoice = DEFAULT_CHOICE,
) -> tuple[np.ndarray, np.ndarray]:
    """Run `u_k = plan_controls[k] + gains[k] @ (x_k - plan_states[k])` from the problem's x0.

    `plan_states: (N, n)`, `plan_controls: (N-1, m)`, `gains: (N-1, m, n)`; `plant` (a
    `plants.Plant`) defaults to the model itself, closed by `backend`. Returns the true states
    `(N, n)` and the applied controls `(N-1, m)` (on a plant: what the robot ran, see `plant_loop`).
    """
    if plant is None:
        return resolve(backend, problem).closed_loop(problem, problem.x0, plan_states, plan_controls, gains)
    return plant_loop(problem, plan_states, plan_controls, gains, plant)[:2]


def evaluate_controller(
    problem: TrackingProblem,
    name: str,
    law: AffineLaw,
    plant: Plant | None = None,
    status: Status = Status.OK,
    stats: SolverStats = SolverStats(),
    backend: Backend | BackendChoice = DEFAULT_CHOICE,
) -> ControllerResult:
    """Close the loop of `law` on the plant (default: the model, by `backend`) and measure it:
    cost and metrics of the true states and the applied controls; on a plant the commands are
    kept in `commands`."""
    if plant is None:
        X, U = closed_loop(problem, law.plan_states, law.plan_controls, law.gains, backend=backend)
        return measured_result(problem, name, law, X, U, None, status, stats)
    X, applied, commands = plant_loop(problem, law.plan_states, law.plan_controls, law.gains, plant)
    return measured_result(problem, name, law, X, applied, commands, status, stats)
