"""The tracking problem that feeds every solver, its cost, and the closed-loop rollout.

    J = sum_{k=0}^{N-2} [ 1/2 (x_k - r_k)' Q (x_k - r_k) + 1/2 (u_k - ur_k)' R (u_k - ur_k) ]
        + 1/2 (x_{N-1} - r_{N-1})' Qf (x_{N-1} - r_{N-1})

Knots `x_0..x_{N-1}`, controls `u_0..u_{N-2}`. Angles are plain differences: references are
unwrapped and so are rolled-out states.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from . import fast
from .models import Model
from .plants import feedback
from .scan import closed_loop_scan, costates

Plant = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""A plant maps the state `(n,)` and the command `(m,)` to the next state `(n,)`; the closed
loops take a `plants.Plant`, which also has `observe(x)` and the applied `history`."""


class ProblemError(ValueError):
    """Invalid input to a solver; `field` names the offending argument."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field


def _array(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ProblemError(name, f"not a numeric array ({exc})") from None
    if arr.shape != shape:
        raise ProblemError(name, f"expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ProblemError(name, "contains NaN or infinite values")
    return arr


def _weight(name: str, value, size: int, positive_definite: bool) -> np.ndarray:
    W = _array(name, value, (size, size))
    if not np.allclose(W, W.T, rtol=0.0, atol=1e-12 * max(1.0, np.abs(W).max())):
        raise ProblemError(name, "must be symmetric")
    lowest = np.linalg.eigvalsh(W).min()
    if positive_definite and lowest <= 0.0:
        raise ProblemError(name, f"must be positive definite (smallest eigenvalue {lowest:.3g})")
    if lowest < -1e-12 * max(1.0, np.abs(W).max()):
        raise ProblemError(name, f"must be positive semidefinite (smallest eigenvalue {lowest:.3g})")
    return W


@dataclass(frozen=True)
class TrackingProblem:
    """Model, time step and the tracking cost: everything a solver needs.

    `dt`: s; `r: (N, n)` reference states; `ur: (N-1, m)` reference controls;
    `Q, Qf: (n, n)` positive semidefinite; `R: (m, m)` positive definite; `x0: (n,)`.
    Construction validates shapes and values and raises `ProblemError` naming the argument.
    """

    model: Model
    dt: float
    r: np.ndarray
    ur: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    Qf: np.ndarray
    x0: np.ndarray

    def __post_init__(self):
        n, m = self.model.n, self.model.m
        dt = float(self.dt)
        if not (np.isfinite(dt) and dt > 0.0):
            raise ProblemError("dt", f"must be a positive finite time step in s, got {self.dt!r}")
        try:
            N = len(self.r)
        except TypeError:
            N = 0
        if N < 2:
            raise ProblemError("r", f"expected shape (N, {n}) with N >= 2, got {np.shape(self.r)}")
        fields = {
            "dt": dt,
            "r": _array("r", self.r, (N, n)),
            "ur": _array("ur", self.ur, (N - 1, m)),
            "Q": _weight("Q", self.Q, n, positive_definite=False),
            "R": _weight("R", self.R, m, positive_definite=True),
            "Qf": _weight("Qf", self.Qf, n, positive_definite=False),
            "x0": _array("x0", self.x0, (n,)),
        }
        for name, value in fields.items():
            if isinstance(value, np.ndarray):
                value.flags.writeable = False
            object.__setattr__(self, name, value)

    @property
    def N(self) -> int:
        """Number of knots."""
        return self.r.shape[0]

    def step(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """The model's next states at this problem's `dt`. `X: (..., n)`, `U: (..., m)`."""
        return self.model.step(X, U, self.dt)

    def cost(self, X: np.ndarray, U: np.ndarray) -> np.ndarray | float:
        """J of `X: (..., N, n)`, `U: (..., N-1, m)`; batched over leading axes."""
        dX, dU = X - self.r, U - self.ur
        stage = np.einsum("...ki,ij,...kj->...", dX[..., :-1, :], self.Q, dX[..., :-1, :])
        stage = stage + np.einsum("...ki,ij,...kj->...", dU, self.R, dU)
        terminal = np.einsum("...i,ij,...j->...", dX[..., -1, :], self.Qf, dX[..., -1, :])
        return 0.5 * (stage + terminal)

    def cost_change(self, X: np.ndarray, U: np.ndarray, X_new: np.ndarray, U_new: np.ndarray) -> np.ndarray | float:
        """`J(X_new, U_new) - J(X, U)`, accurate even when the change is far below J's
        round-off (summed term by term as `(a - b)' W (a + b - 2 ref)`). `X_new: (..., N, n)`."""
        dX, sX = X_new - X, X_new + X - 2.0 * self.r
        dU, sU = U_new - U, U_new + U - 2.0 * self.ur
        stage = np.einsum("...ki,ij,...kj->...", dX[..., :-1, :], self.Q, sX[..., :-1, :])
        stage = stage + np.einsum("...ki,ij,...kj->...", dU, self.R, sU)
        terminal = np.einsum("...i,ij,...j->...", dX[..., -1, :], self.Qf, sX[..., -1, :])
        return 0.5 * (stage + terminal)

    def with_x0(self, x0: np.ndarray) -> TrackingProblem:
        """The same problem from another initial state."""
        return TrackingProblem(self.model, self.dt, self.r, self.ur, self.Q, self.R, self.Qf, x0)

    def window(self, start: int, end: int, x0: np.ndarray) -> TrackingProblem:
        """The knots `start..end` of this problem from `x0: (n,)` (MPC's window), without validating
        again: the weights are this problem's own (already checked), the terminal weight is `Qf`
        where the window reaches the last knot and `Q` elsewhere. `0 <= start < end <= N-1`."""
        if not 0 <= start < end <= self.N - 1:
            raise ProblemError("window", f"expected 0 <= start < end <= {self.N - 1}, got {start}, {end}")
        x = np.array(x0, dtype=float)
        if x.shape != self.x0.shape or not np.all(np.isfinite(x)):
            raise ProblemError("x0", f"expected finite values of shape {self.x0.shape}, got {x.shape}")
        x.flags.writeable = False
        window = object.__new__(TrackingProblem)  # the slices are read-only views of validated arrays
        values = {
            "model": self.model,
            "dt": self.dt,
            "r": self.r[start : end + 1],
            "ur": self.ur[start:end],
            "Q": self.Q,
            "R": self.R,
            "Qf": self.Qf if end == self.N - 1 else self.Q,
            "x0": x,
        }
        for name, value in values.items():
            object.__setattr__(window, name, value)
        return window


PARALLEL_MIN_KNOTS = 50  # without numba, horizons from here on use the parallel-in-time passes (`solvers.scan`)


def parallel_wanted(knots: int) -> bool:
    """Whether rollouts of `knots` use `solvers.scan` (when the compiled kernels are not used)."""
    return knots >= PARALLEL_MIN_KNOTS and not fast.wanted(knots)


def _model_closed_loop(
    problem: TrackingProblem, x0: np.ndarray, plan_states: np.ndarray, plan_controls: np.ndarray, gains: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """`closed_loop` on the model itself from `x0`: the compiled kernel where numba is wanted,
    else Newton on the trajectory (`scan.closed_loop_scan`, started from `plan_states`) from
    `PARALLEL_MIN_KNOTS` on, else (or where Newton diverges) the plain loop."""
    N, m = plan_states.shape[0], problem.model.m
    if fast.wanted(N):
        X, U = np.empty((N, problem.model.n)), np.empty((N - 1, m))
        no_feedforward, no_limits = np.zeros_like(plan_controls), np.full(m, np.inf)
        kernel = fast.compiled_rollout(problem.model)
        kernel(x0, plan_states, plan_controls, no_feedforward, gains, 0.0, problem.dt, no_limits, X, U)
        return X, U
    if parallel_wanted(N):
        rolled = closed_loop_scan(problem.model, problem.dt, x0, plan_states, plan_controls, gains)
        if rolled is not None:
            return rolled
    return _loop(problem.step, x0, plan_states, plan_controls, gains)


def _loop(step: Plant, x0, plan_states, plan_controls, gains) -> tuple[np.ndarray, np.ndarray]:
    """The closed loop one step at a time through `step(x, u) -> x+`."""
    N = plan_states.shape[0]
    X, U = np.empty((N, len(x0))), np.empty(plan_controls.shape)
    X[0] = x0
    for k in range(N - 1):
        U[k] = plan_controls[k] + gains[k] @ (X[k] - plan_states[k])
        X[k + 1] = step(X[k], U[k])
    return X, U


def rollout(problem: TrackingProblem, U: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
    """Open-loop states `(N, n)` of the model driven by `U: (N-1, m)` from `x0` (default the
    problem's): the closed loop with zero gains."""
    T, n, m = U.shape[0], problem.model.n, problem.model.m
    start = problem.x0 if x0 is None else np.asarray(x0, dtype=float)
    guess = np.broadcast_to(start, (T + 1, n))  # a constant start converges on these models (tests)
    return _model_closed_loop(problem, start, guess, U, np.zeros((T, m, n)))[0]


def adjoint_gradient(
    problem: TrackingProblem, X: np.ndarray, U: np.ndarray, A: np.ndarray, B: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The costates `lam: (N, n)` of the rollout `X` of `U` (Jacobians `A`, `B` along it) and
    `dJ/dU = R du_k + B_k' lam_{k+1}`: `(N-1, m)`."""
    dX, dU = X - problem.r, U - problem.ur
    lam = costates(A, dX[:-1] @ problem.Q, problem.Qf @ dX[-1])
    return lam, dU @ problem.R + np.einsum("kji,kj->ki", B, lam[1:])


def cost_gradient(problem: TrackingProblem, U: np.ndarray) -> np.ndarray:
    """dJ/dU `(N-1, m)` of the single-shooting cost `J(rollout(x0, U), U)`, by an adjoint pass."""
    X = rollout(problem, U)
    A, B = problem.model.jacobians(X[:-1], U, problem.dt)
    return adjoint_gradient(problem, X, U, A, B)[1]


def plant_loop(
    problem: TrackingProblem, plan_states: np.ndarray, plan_controls: np.ndarray, gains: np.ndarray, plant: Plant
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The closed loop on a stateful `plants.Plant`, one period at a time from the problem's x0:
    the law acts on what the plant lets the controller see (`plant.observe`). Returns the true
    states `(N, n)`, the applied controls `(N-1, m)` (what the robot ran) and the commands `(N-1, m)`."""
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
) -> tuple[np.ndarray, np.ndarray]:
    """Run `u_k = plan_controls[k] + gains[k] @ (x_k - plan_states[k])` from the problem's x0.

    `plan_states: (N, n)`, `plan_controls: (N-1, m)`, `gains: (N-1, m, n)`; `plant` (a
    `plants.Plant`) defaults to the model itself. Returns the true states `(N, n)` and the
    applied controls `(N-1, m)` (on a plant: what the robot ran, see `plant_loop`).
    """
    if plant is None:
        return _model_closed_loop(problem, problem.x0, plan_states, plan_controls, gains)
    return plant_loop(problem, plan_states, plan_controls, gains, plant)[:2]


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def tracking_metrics(problem: TrackingProblem, X: np.ndarray, U: np.ndarray) -> dict[str, float]:
    """Tracking quality of `X: (N, n)`, `U: (N-1, m)` against the reference.

    Position errors in m (distance to the reference point at each knot), heading error in rad
    (wrapped), `control_effort = dt * sum_k |u_k|^2`. The `*_after_start` errors leave out the
    knots no control can change (the initial offset at knot 0, and with `diffdrive7` knot 1 too:
    knots `< model.pose_delay()`), so they tell controllers apart where the others include the
    same initial error for everyone.
    """
    position_error = np.hypot(X[:, 0] - problem.r[:, 0], X[:, 1] - problem.r[:, 1])
    heading_error = wrap_angle(X[:, 2] - problem.r[:, 2])
    reachable = position_error[min(problem.model.pose_delay(), len(position_error) - 1) :]
    return {
        "rms_position_error": float(np.sqrt(np.mean(position_error**2))),
        "max_position_error": float(position_error.max()),
        "rms_position_error_after_start": float(np.sqrt(np.mean(reachable**2))),
        "max_position_error_after_start": float(reachable.max()),
        "final_position_error": float(position_error[-1]),
        "rms_heading_error": float(np.sqrt(np.mean(heading_error**2))),
        "control_effort": float(problem.dt * np.sum(U**2)),
    }


class Status(str, Enum):
    """How a controller's solve ended; a `str`, so JSON and YAML hold the plain value.

    iLQR (which test stopped it): `converged_gradient` (`max |dJ/dU|`, projected on the box with
    limits, below `gradient_tolerance`), `converged_cost_change` (the relative cost change of
    a step below `tolerance`, or no step could measure a change above round-off, with the
    gradient within `GRADIENT_SLACK` times `gradient_tolerance`), `stalled` (that cost test
    fired but the gradient is still far above: not an optimum), `max_iterations`, `stopped`
    (by the caller), `failed` (no descent direction up to `mu_max`).
    LQR: `ok`, or `diverged` (the closed loop ran away: `closed_loop_diverged`).
    MPC: the worst of its windows' statuses (`worst_status`).
    """

    CONVERGED_GRADIENT = "converged_gradient"
    CONVERGED_COST_CHANGE = "converged_cost_change"
    STALLED = "stalled"
    MAX_ITERATIONS = "max_iterations"
    STOPPED = "stopped"
    FAILED = "failed"
    DIVERGED = "diverged"
    OK = "ok"

    def __str__(self) -> str:
        return self.value

    @property
    def converged(self) -> bool:
        """Whether the plan is an optimum to the configured tolerances."""
        return self in (Status.CONVERGED_GRADIENT, Status.CONVERGED_COST_CHANGE)


GRADIENT_SLACK = 100.0  # a cost-change stop counts as converged up to this many gradient tolerances

# best first: MPC reports its worst window by this order
STATUS_ORDER = (
    Status.OK,
    Status.CONVERGED_GRADIENT,
    Status.CONVERGED_COST_CHANGE,
    Status.STALLED,
    Status.MAX_ITERATIONS,
    Status.STOPPED,
    Status.DIVERGED,
    Status.FAILED,
)


def worst_status(statuses: list[Status]) -> Status:
    """The worst of `statuses` in `STATUS_ORDER`."""
    return max(statuses, key=STATUS_ORDER.index)


@dataclass
class ControllerResult:
    """What every controller returns.

    The plan (`plan_states: (N, n)`, `plan_controls: (N-1, m)`) and gains `(N-1, m, n)` define
    the law `u_k = plan_controls[k] + gains[k] @ (x_k - plan_states[k])`; `states: (N, n)` and
    `controls: (N-1, m)` are its closed-loop rollout on the plant (the true states and the
    applied controls: what the robot ran), `cost` its J.
    `status` is a `Status` (`ok` or `diverged` for the LQR controllers, which test stopped
    iLQR, MPC's worst window); `info` holds solver-specific facts (e.g. LQR fallback knots).
    """

    name: str
    plan_states: np.ndarray
    plan_controls: np.ndarray
    gains: np.ndarray
    states: np.ndarray
    controls: np.ndarray
    cost: float
    metrics: dict[str, float]
    status: Status = Status.OK
    iterations: int = 0
    cost_history: list[float] = field(default_factory=list)
    solve_time_s: float = 0.0
    info: dict = field(default_factory=dict)
    commands: np.ndarray | None = None  # on a plant: what the controller commanded `(N-1, m)` (controls: applied)


def measured_result(
    problem: TrackingProblem,
    name: str,
    plan: tuple[np.ndarray, np.ndarray, np.ndarray],
    states: np.ndarray,
    controls: np.ndarray,
    commands: np.ndarray | None = None,
    **extra,
) -> ControllerResult:
    """A `ControllerResult` of a closed loop: `plan` is (plan_states, plan_controls, gains);
    cost and metrics are measured on the true `states` and the applied `controls`."""
    return ControllerResult(
        name=name,
        plan_states=plan[0],
        plan_controls=plan[1],
        gains=plan[2],
        states=states,
        controls=controls,
        cost=float(problem.cost(states, controls)),
        metrics=tracking_metrics(problem, states, controls),
        commands=commands,
        **extra,
    )


def evaluate_controller(
    problem: TrackingProblem,
    name: str,
    plan_states: np.ndarray,
    plan_controls: np.ndarray,
    gains: np.ndarray,
    plant: Plant | None = None,
    **extra,
) -> ControllerResult:
    """Close the loop of a plan and its gains on the plant (default: the model) and measure
    it: cost and metrics of the true states and the applied controls; on a plant the
    commands are kept in `commands`."""
    plan = (plan_states, plan_controls, gains)
    if plant is None:
        X, U = closed_loop(problem, *plan)
        return measured_result(problem, name, plan, X, U, **extra)
    X, applied, commands = plant_loop(problem, *plan, plant)
    return measured_result(problem, name, plan, X, applied, commands, **extra)
