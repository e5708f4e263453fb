"""What the controllers return: the affine law, typed solver facts, and the measured closed loop.

Results are built once and frozen: a closed loop on another plant is a new result
(`sim.evaluate_controller` with the same law and stats), never a patched one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from .policy import AffinePolicy
from .problem import Status, TrackingProblem, closed_loop_escape, tracking_metrics


class Signal(str, Enum):
    """What an iteration or progress callback returns to end a solve early (None: go on)."""

    STOP = "stop"


def _frozen(array: np.ndarray) -> np.ndarray:
    out = np.array(array, dtype=float)
    out.flags.writeable = False
    return out


@dataclass(frozen=True)
class AffineLaw:
    """The law `u_k = plan_controls[k] + gains[k] @ (x_k - plan_states[k])`: `plan_states: (N, n)`,
    `plan_controls: (N-1, m)`, `gains: (N-1, m, n)`; read-only copies. May hold non-finite
    values (a failed solve); `policy` checks them for the robot."""

    plan_states: np.ndarray
    plan_controls: np.ndarray
    gains: np.ndarray

    def __post_init__(self):
        X, U, K = (_frozen(a) for a in (self.plan_states, self.plan_controls, self.gains))
        if X.ndim != 2 or U.shape != (X.shape[0] - 1, U.shape[-1]) or K.shape != (*U.shape, X.shape[1]):
            raise ValueError(f"law: shapes {X.shape}, {U.shape}, {K.shape} are not (N, n), (N-1, m), (N-1, m, n)")
        for name, value in (("plan_states", X), ("plan_controls", U), ("gains", K)):
            object.__setattr__(self, name, value)

    def policy(
        self,
        dt: float,
        state_names: tuple[str, ...],
        control_names: tuple[str, ...],
        limits: np.ndarray | None = None,
        heading_index: int | None = 2,
        model: str = "",
        controller: str = "",
    ) -> AffinePolicy:
        """The law as the robot runs it (`solvers.policy.AffinePolicy`, `dt`: s); `PolicyError`
        where it is not finite."""
        return AffinePolicy(
            self.plan_states, self.plan_controls, self.gains, dt, state_names, control_names, limits, heading_index,
            model, controller,
        )  # fmt: skip


@dataclass(frozen=True)
class StartOutcome:
    """How the optimization from one start ended: final `cost`, `status`, `iterations`, the size
    of its first step (`first_step`: 1 the full step, 0 rejected; 1 where the run took none), its
    time (`seconds`: s), the knots it optimized (`knots`: the problem's N, or fewer for a run on the transient window
    of `init: best`, whose `cost` is then the window's) and its cost after each accepted step
    (`cost_history`, the start's first)."""

    start: str  # "nominal", "lqr", "nominal (careful)" or "given"
    cost: float
    status: Status
    iterations: int
    first_step: float = 1.0
    seconds: float = 0.0
    knots: int = 0
    cost_history: tuple[float, ...] = ()


@dataclass(frozen=True)
class ILQRStats:
    """iLQR/DDP facts: `init` the start kept; `starts` every run's outcome in the order run (with
    `init: best` on a long horizon: both starts on the transient window, then the whole horizon);
    `gradient_norm` `max |dJ/dU|` at the plan (projected on the box with limits); `mu` the final
    regularization; `backend` the one that ran (`backend_fallback`: why it is not the one asked
    for, with a non-strict choice); `gauss_newton_retries` DDP steps retried as Gauss-Newton's,
    `gauss_newton_steps` accepted steps that were Gauss-Newton's; `sequential_rollouts` line-search
    rollouts the parallel backend did by the plain loop (Newton did not converge)."""

    init: str
    starts: tuple[StartOutcome, ...]
    gradient_norm: float
    mu: float
    ddp: bool
    backend: str
    backend_fallback: str | None = None
    gauss_newton_retries: int = 0
    gauss_newton_steps: int = 0
    sequential_rollouts: int = 0

    @property
    def all_iterations(self) -> int:
        """The iterations of every run (every start, the transient window's included): the work done."""
        return sum(s.iterations for s in self.starts)

    def window_run(self) -> StartOutcome | None:
        """The kept start's run on the transient window (None where there was none): the iterations
        before the whole horizon's."""
        return next((s for s in self.starts if s.start == self.init and s.knots < self.starts[-1].knots), None)


@dataclass(frozen=True)
class LQRStats:
    """LQR facts: `mode` (`per_waypoint` or `tvlqr`); the knots where the per-waypoint DARE had no
    stabilizing solution, with the reason, and what was used there (`fallback`); the closed
    loop's `sensitivity` (`lqr.closed_loop_sensitivity`)."""

    mode: str
    sensitivity: float
    undefined_knots: tuple[int, ...] = ()
    undefined_reasons: dict[int, str] = field(default_factory=dict)  # knot -> reason
    fallback: str | None = None  # "hold_previous_gain" where knots are undefined


@dataclass(frozen=True)
class MPCStats:
    """MPC facts: the `horizon` (steps), per window its iterations and status, and how many
    windows the iteration limit cut."""

    horizon: int
    window_iterations: tuple[int, ...]
    window_statuses: tuple[Status, ...]

    @property
    def windows_at_max_iterations(self) -> int:
        return sum(s == Status.MAX_ITERATIONS for s in self.window_statuses)


@dataclass(frozen=True)
class SolverStats:
    """What every solver reports: `iterations`, the cost after each accepted step
    (`cost_history`), `solve_time_s` and `setup_time_s` (s; loading compiled kernels, apart
    from the solve), `reason` (why it stopped, or why the status is what it is; "" when there is
    nothing to say), and the solver's own facts (one of `ilqr`, `lqr`, `mpc`)."""

    iterations: int = 0
    cost_history: tuple[float, ...] = ()
    solve_time_s: float = 0.0
    setup_time_s: float = 0.0
    reason: str = ""
    ilqr: ILQRStats | None = None
    lqr: LQRStats | None = None
    mpc: MPCStats | None = None


@dataclass(frozen=True)
class ControllerResult:
    """What every controller returns.

    `law` (plan states, plan controls, gains) is the controller; `states: (N, n)` and
    `controls: (N-1, m)` are its closed loop on the plant (the true states and the applied
    controls: what the robot ran), `cost` its J, `metrics` its `tracking_metrics`; on a plant
    `commands: (N-1, m)` is what the controller commanded. `status` (`Status`) says which test
    stopped the solve (`ok` or `diverged` for LQR, MPC's worst window), `stats.reason` why;
    `closed_loop` whether the closed loop as run stayed with the path (`ok`) or ran away
    (`diverged`, `problem.closed_loop_escape`; why in `closed_loop_reason`), whatever the solve's status.
    """

    name: str
    law: AffineLaw
    states: np.ndarray
    controls: np.ndarray
    cost: float
    metrics: dict[str, float]
    status: Status = Status.OK
    stats: SolverStats = SolverStats()
    commands: np.ndarray | None = None
    closed_loop: Status = Status.OK
    closed_loop_reason: str = ""

    @property
    def plan_states(self) -> np.ndarray:
        return self.law.plan_states

    @property
    def plan_controls(self) -> np.ndarray:
        return self.law.plan_controls

    @property
    def gains(self) -> np.ndarray:
        return self.law.gains

    @property
    def iterations(self) -> int:
        return self.stats.iterations

    @property
    def cost_history(self) -> tuple[float, ...]:
        return self.stats.cost_history

    @property
    def solve_time_s(self) -> float:
        return self.stats.solve_time_s

    @property
    def reason(self) -> str:
        return self.stats.reason


def measured_result(
    problem: TrackingProblem,
    name: str,
    law: AffineLaw,
    states: np.ndarray,
    controls: np.ndarray,
    commands: np.ndarray | None = None,
    status: Status = Status.OK,
    stats: SolverStats = SolverStats(),
) -> ControllerResult:
    """The `ControllerResult` of a closed loop of `law`: cost, metrics and the closed loop's verdict
    measured on the true `states: (N, n)` and the applied `controls: (N-1, m)`."""
    escape = closed_loop_escape(problem, states, controls)
    return ControllerResult(
        name, law, states, controls, float(problem.cost(states, controls)), tracking_metrics(problem, states, controls),
        status, stats, commands, Status.OK if escape is None else Status.DIVERGED, escape or "",
    )  # fmt: skip
