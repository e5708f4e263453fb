"""The tracking problem that feeds every solver: its data, its cost and the cost's derivatives.

    J = sum_{k=0}^{N-2} [ 1/2 (x_k - r_k)' Q (x_k - r_k) + 1/2 (u_k - ur_k)' R (u_k - ur_k) ]
        + 1/2 (x_{N-1} - r_{N-1})' Qf (x_{N-1} - r_{N-1})

Knots `x_0..x_{N-1}`, controls `u_0..u_{N-2}`. Angles are plain differences: references are
unwrapped and so are rolled-out states.

A leaf of the solvers: rollouts and closed loops live in `solvers.sim`, the recursions in
`solvers.backends`, the results in `solvers.results`.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Protocol, runtime_checkable

import numpy as np

from .models import Model


@runtime_checkable
class Plant(Protocol):
    """What a closed loop on a plant uses (the type of every `plant=` argument), one control
    period at a time: `observe(x: (n,)) -> (n,)` the state as the controller sees it,
    `plant(x: (n,), u: (m,)) -> (n,)` the next true state for the command `u`, and `history`
    the applied controls `(m,)` so far (what the robot ran, one per call). The project's is
    `plants.Plant(model, dt, PlantSpec(...))`; `check_plant` refuses anything else by name."""

    history: list[np.ndarray]

    def observe(self, x: np.ndarray) -> np.ndarray: ...

    def __call__(self, x: np.ndarray, u: np.ndarray) -> np.ndarray: ...


def check_plant(plant: object) -> Plant:
    """`plant` itself where it has what `Plant` lists; `TypeError` naming `plant` otherwise (a bare
    step function has no `observe` nor `history`)."""
    if not isinstance(plant, Plant):
        missing = [name for name in ("observe", "history", "__call__") if not hasattr(plant, name)]
        raise TypeError(
            f"plant: expected a solvers.Plant (observe(x), plant(x, u) and the applied history), such as "
            f"plants.Plant(model, dt, PlantSpec(...)); got {type(plant).__name__} without {', '.join(missing)}"
        )
    return plant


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


def _quadratic_sum(a: np.ndarray, W: np.ndarray, b: np.ndarray) -> np.ndarray | float:
    """`sum_k a_k' W b_k` of `a, b: (..., K, d)`, `W: (d, d)`, over the last two axes (one
    matrix product and one reduction: a few times faster than the equivalent `einsum`)."""
    return np.sum((a @ W) * b, axis=(-2, -1))


@dataclass(frozen=True)
class CostTerms:
    """J's terms at a trajectory: the errors `dX = X - r: (N, n)`, `dU = U - ur: (N-1, m)` and the
    gradients of the stage costs `lx = Q dx_k: (N-1, n)`, `lu = R du_k: (N-1, m)` and of the
    terminal cost `lf = Qf dx_{N-1}: (n,)`. Every pass builds its LQ data from these."""

    dX: np.ndarray
    dU: np.ndarray
    lx: np.ndarray
    lu: np.ndarray
    lf: np.ndarray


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
        return 0.5 * (_quadratic_sum(dX[..., :-1, :], self.Q, dX[..., :-1, :]) + _quadratic_sum(dU, self.R, dU)
                      + _quadratic_sum(dX[..., -1:, :], self.Qf, dX[..., -1:, :]))  # fmt: skip

    def cost_change(self, X: np.ndarray, U: np.ndarray, X_new: np.ndarray, U_new: np.ndarray) -> np.ndarray | float:
        """`J(X_new, U_new) - J(X, U)`, accurate even when the change is far below J's
        round-off (summed term by term as `(a - b)' W (a + b - 2 ref)`). `X_new: (..., N, n)`."""
        dX, sX = X_new - X, X_new + X - 2.0 * self.r
        dU, sU = U_new - U, U_new + U - 2.0 * self.ur
        return 0.5 * (_quadratic_sum(dX[..., :-1, :], self.Q, sX[..., :-1, :]) + _quadratic_sum(dU, self.R, sU)
                      + _quadratic_sum(dX[..., -1:, :], self.Qf, sX[..., -1:, :]))  # fmt: skip

    def cost_terms(self, X: np.ndarray, U: np.ndarray) -> CostTerms:
        """The errors and first derivatives of J's terms at `X: (N, n)`, `U: (N-1, m)`."""
        dX, dU = X - self.r, U - self.ur
        return CostTerms(dX, dU, dX[:-1] @ self.Q, dU @ self.R, self.Qf @ dX[-1])  # Q, R, Qf symmetric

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


def linearize(problem: TrackingProblem, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`A: (N-1, n, n)`, `B: (N-1, n, m)` of the model at `X[:-1]: (N-1, n)`, `U: (N-1, m)`."""
    return problem.model.jacobians(X[: U.shape[0]], U, problem.dt)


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


ESCAPE_CONTROL_FACTOR = 1000.0  # a control this many times the reference's largest (at least 1 unit) ran away


def closed_loop_escape(problem: TrackingProblem, X: np.ndarray, U: np.ndarray) -> str | None:
    """Why the closed loop `X: (N, n)`, `U: (N-1, m)` (true states, applied controls) ran away
    from the path, or None where it did not: a value that is not finite, the robot farther from
    its reference point than the path is large (the diagonal of the reference positions'
    bounding box, m) plus the initial position error, or a control beyond
    `ESCAPE_CONTROL_FACTOR` times the reference's largest of that control (at least 1 m/s or
    rad/s). Its J and errors are then those of a runaway, not of tracking."""
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(U))):
        return "the closed loop is not finite"
    error = np.hypot(X[:, 0] - problem.r[:, 0], X[:, 1] - problem.r[:, 1])
    positions = problem.r[:, :2]
    bound = float(np.hypot(*np.ptp(positions, axis=0)) + error[0])
    if error.max() > bound:
        return (
            f"the robot ran {error.max():.3g} m from the path, farther than the path is large plus the "
            f"initial offset ({bound:.3g} m)"
        )
    limit = ESCAPE_CONTROL_FACTOR * np.maximum(np.abs(problem.ur).max(axis=0), 1.0)
    over = np.abs(U).max(axis=0) > limit
    if over.any():
        i = int(np.argmax(over))
        name = problem.model.control_names[i]
        peak = np.abs(U[:, i]).max()
        return f"control {name} reached {peak:.3g}, over {limit[i]:.3g} ({ESCAPE_CONTROL_FACTOR:g}x the reference's)"
    return None


def run_measures(problem: TrackingProblem, X: np.ndarray, U: np.ndarray) -> dict[str, float]:
    """One closed loop's row of a Monte Carlo table: J, `tracking_metrics` and `ran_away` (1.0
    where `closed_loop_escape` finds that it ran away from the path, else 0.0: its mean over the
    runs is the share that did)."""
    ran_away = closed_loop_escape(problem, X, U) is not None
    return {"cost": float(problem.cost(X, U)), **tracking_metrics(problem, X, U), "ran_away": float(ran_away)}


class Status(str, Enum):
    """How a controller's solve ended; a `str`, so JSON and YAML hold the plain value.

    iLQR (which test stopped it): `converged_gradient` (`max |dJ/dU|`, projected on the box with
    limits, below `gradient_tolerance`), `converged_cost_change` (the relative cost change of
    a step below `tolerance`, or no step could measure a change above round-off, with the
    gradient within `GRADIENT_SLACK` times `gradient_tolerance`), `stalled` (that cost test
    fired but the gradient is still far above: not an optimum), `max_iterations`, `stopped`
    (by the caller), `failed` (no descent direction up to `mu_max`).
    LQR: `ok`, or `diverged` where its closed loop is not finite or `lqr.closed_loop_sensitivity`
    (the amplification of a change of x0) passes `lqr.DIVERGED_SENSITIVITY`.
    MPC: the worst of its windows' statuses (`worst_status`), `stats.reason` naming a window at it.
    A closed loop as run (`ControllerResult.closed_loop`): `ok`, or `diverged` where
    `problem.closed_loop_escape` finds that it ran away from the path.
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
