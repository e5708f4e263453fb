"""iLQR and DDP for the tracking problem.

Each iteration: linearize along the current rollout (vectorized over the horizon), one
backward pass for `k, K` (with the adjoint gradient `dJ/dU` on the way), then a line search
over the step sizes that accepts a step whose actual cost reduction is at least `armijo`
times the expected one (the largest such step, or the best of all) and whose rollout stays
near its linear prediction (`FIDELITY`: a trust region that keeps chaotic closed loops out).
DDP's second-order terms are weighted by the costates (Pantoja's exact Newton step); where its
Hessian is indefinite the iteration takes the Gauss-Newton step. The Levenberg-Marquardt term
`mu` on `Quu` becomes bolder (smaller) after an accepted step and more careful (larger) after a
rejected one (Tassa, Erez & Todorov 2012); past `mu_max` the solve has failed.

The recursions, rollouts and closed loops run on one backend (`solvers.backends`, chosen by
`ILQROptions.backend`, a `BackendChoice`): numpy (`NumpyBackend`: all step sizes rolled out
at once), compiled loops with the optional extra (`NumbaBackend`, `solvers.fast`), or every
pass vectorized over the horizon (`ParallelBackend`, `solvers.scan`); they compute the same
iterates (to round-off) and the same answer.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .backends import Backend, BackendChoice, Expansion
from .problem import GRADIENT_SLACK, Plant, Status, TrackingProblem, check_plant
from .results import AffineLaw, ControllerResult, ILQRStats, Signal, SolverStats
from .sim import evaluate_controller, rollout
from .starts import INITS, initial_guesses, solve_best, solve_from_starts  # noqa: F401 (INITS: for app.params)

LINE_SEARCHES = ("backtracking", "best")


@dataclass(frozen=True)
class ILQROptions:
    """Stopping rules, line search and regularization schedule.

    `tolerance`: stop when the relative cost change of an accepted step is below it and
    `max |dJ/dU|` is within `GRADIENT_SLACK` times `gradient_tolerance`.
    `gradient_tolerance`: stop when `max |dJ/dU|` is below it. `ddp`: add the second-order
    dynamics terms (off here: the Gauss-Newton iLQR; the config's `ilqr.ddp`, which the CLI and
    the dashboard solve with, is on by default). `init`: `"best"` (solve from LQR and from the
    nominal controls begun with a Levenberg-Marquardt term, on the transient window where the
    horizon is long, `solvers.starts`; keep the lowest final cost), `"nominal"` (`U = ur`) or
    `"lqr"` (the LQR closed-loop controls);
    a given `U_init` overrides it. `max_iterations` bounds each run (each start, on the window and
    on the whole horizon). The line search
    accepts a step size whose actual reduction is at least `armijo` times the expected one:
    the largest such (`"backtracking"`), or the one that reduces the cost most (`"best"`).
    `backend`: where the recursions, rollouts and closed loops run, a `BackendChoice` (a name is
    taken as `BackendChoice(name)`: "auto" picks numba from 200 knots where installed, the
    parallel-in-time numpy passes from 50, else numpy). `control_limits`
    plans within `|u_i| <= control_limits[i]` (control-limited DDP; numba or numpy backend); the
    gradient test then uses the projected gradient; the feedback gains of the result are the
    unclamped TVLQR gains. `gauss_newton_retry`: where no step size is accepted for DDP's step
    (its second-order model is poor there), the iteration first tries the Gauss-Newton step
    before raising `mu` (where DDP's Hessian is indefinite it takes that step anyway).
    An option out of its range (step sizes not in (0, 1] largest first, `armijo` not in (0, 1), ...)
    is a `ValueError` naming `ilqr.<option>` and what is allowed.
    """

    tolerance: float = 1e-6
    gradient_tolerance: float = 1e-6
    max_iterations: int = 200
    ddp: bool = False
    init: str = "best"
    step_sizes: tuple[float, ...] = tuple(0.5**i for i in range(10))
    armijo: float = 1e-4
    mu_init: float = 0.0
    mu_min: float = 1e-6
    mu_max: float = 1e10
    mu_factor: float = 2.0
    backend: BackendChoice | str = BackendChoice()  # a name: BackendChoice(name)
    line_search: str = "backtracking"  # or "best": of all accepted step sizes, the lowest cost
    control_limits: tuple[float, ...] | None = None  # |u_i| <= limit_i in the plan (box-QP backward pass)
    gauss_newton_retry: bool = True  # with ddp: a step rejected at every size is retried as Gauss-Newton's

    def __post_init__(self):
        if isinstance(self.backend, str):
            object.__setattr__(self, "backend", BackendChoice(self.backend))
        if self.line_search not in LINE_SEARCHES:
            raise ValueError(f"ilqr.line_search: unknown {self.line_search!r}; allowed: {', '.join(LINE_SEARCHES)}")
        sizes = np.asarray(self.step_sizes, dtype=float)
        in_range = sizes.ndim == 1 and sizes.size > 0 and np.all((sizes > 0.0) & (sizes <= 1.0))
        if not (in_range and np.all(np.diff(sizes) < 0.0)):
            raise ValueError(f"ilqr.step_sizes: expected step sizes in (0, 1], largest first, got {self.step_sizes!r}")
        checks = {  # option: (in range, what is allowed)
            "tolerance": (self.tolerance >= 0.0, ">= 0"),
            "gradient_tolerance": (self.gradient_tolerance >= 0.0, ">= 0"),
            "max_iterations": (isinstance(self.max_iterations, int) and self.max_iterations >= 0, "an integer >= 0"),
            "armijo": (0.0 < self.armijo < 1.0, "in (0, 1)"),
            "mu_init": (0.0 <= self.mu_init <= self.mu_max, "in [0, mu_max]"),
            "mu_min": (0.0 < self.mu_min < self.mu_max, "in (0, mu_max)"),
            "mu_factor": (self.mu_factor > 1.0, "> 1"),
        }
        for field, (ok, allowed) in checks.items():
            if not ok:
                raise ValueError(f"ilqr.{field}: expected {allowed}, got {getattr(self, field)!r}")


@dataclass(frozen=True)
class IterationInfo:
    """Passed to the callback after every iteration: the iterate it ended at (the same one after a
    rejected step), with its cost and gradient."""

    iteration: int
    cost: float  # J at (X, U)
    gradient_norm: float  # max |dJ/dU| at (X, U), projected on the box where there are limits
    step_size: float  # 0 when the step was rejected
    mu: float
    X: np.ndarray  # current states (N, n) of the run (with `init: best` first the transient window); do not modify
    U: np.ndarray  # current controls (N-1, m); do not modify


Callback = Callable[[IterationInfo], Signal | None]
"""Returning `Signal.STOP` ends the solve with the best iterate so far; None goes on."""

ROUNDOFF = 10 * np.finfo(float).eps  # relative cost changes below this cannot be measured




def _gradient_norm(gradient: np.ndarray, U: np.ndarray, limits: np.ndarray | None) -> float:
    """`max |dJ/dU|`, projected on the box where there are limits (zero at a KKT point)."""
    if limits is None:
        return float(np.abs(gradient).max())
    return float(np.abs(np.clip(U - gradient, -limits, limits) - U).max())


@dataclass
class _Run:
    """One optimization from one start."""

    start: str
    X: np.ndarray
    U: np.ndarray
    cost: float
    status: Status
    reason: str
    iterations: int
    history: list[float]
    mu: float
    retries: int
    gauss_newton_steps: int
    expansion: Expansion  # the LQ data at (X, U)


def _optimize(
    problem: TrackingProblem,
    start: str,
    U: np.ndarray,
    options: ILQROptions,
    backend: Backend,
    limits: np.ndarray | None,
    callback: Callback | None,
) -> _Run:
    """The iLQR/DDP iterations from `U: (N-1, m)` until a stopping test fires.

    Where DDP's Hessian is not positive definite at the current `mu`, the iteration takes the
    Gauss-Newton step (always defined) instead of raising `mu`: raising it only shortens DDP's
    steps there, and a `mu` that bounces up and down while every tiny step is accepted stalls
    the solve. `mu` rises only when no step size is accepted for either step. The LQ data
    (Jacobians, DDP's Hessians) are built once per iterate (`Expansion`): a rejected step
    raises `mu` and reuses them.
    """
    X = rollout(problem, U, backend=backend)
    J = float(problem.cost(X, U))
    if not np.isfinite(J):
        raise ValueError("U_init: the initial rollout is not finite")
    alphas = np.array(options.step_sizes)
    mu, delta = options.mu_init, 1.0
    history = [J]
    status, reason = Status.MAX_ITERATIONS, f"reached max_iterations={options.max_iterations}"
    iterations = retries = gauss_newton_steps = 0
    best = options.line_search == "best"
    settled = None  # why the cost test last fired, while the gradient was still above GRADIENT_SLACK tolerances
    # the LQ data and the gradient of the iterate: built once per iterate (a rejected step keeps them), the
    # gradient before any pass (a converged iterate needs none)
    expansion = Expansion.at(problem, X, U)
    gradient_norm = _gradient_norm(backend.gradient(expansion), U, limits)
    while True:
        if gradient_norm < options.gradient_tolerance:
            status, reason = Status.CONVERGED_GRADIENT, f"gradient {gradient_norm:.2e} < {options.gradient_tolerance:g}"
            break
        if settled is not None and gradient_norm <= GRADIENT_SLACK * options.gradient_tolerance:
            status, reason = Status.CONVERGED_COST_CHANGE, f"{settled}, gradient {gradient_norm:.2e}"
            break
        if iterations >= options.max_iterations:
            break
        ddp_step = options.ddp
        bp = backend.backward(expansion, mu, ddp_step)
        if bp is None and ddp_step:  # DDP's Hessian is indefinite here: a Gauss-Newton step is always defined
            ddp_step = False
            bp = backend.backward(expansion, mu, False)
        if bp is None:
            status, reason = Status.FAILED, "the Gauss-Newton Quu is not positive definite (Q or R not definite)"
            break
        iterations += 1
        step = backend.line_search(problem, X, U, bp, alphas, options.armijo, best)
        if step.index is None and ddp_step and options.gauss_newton_retry:
            # no step size works for DDP's step (its model is off here): try Gauss-Newton's before raising mu
            bp_gn = backend.backward(expansion, mu, False)
            retries += 1
            if bp_gn is not None:
                step = backend.line_search(problem, X, U, bp_gn, alphas, options.armijo, best)
                bp = bp_gn if step.index is not None else bp
                ddp_step = step.index is None
        step_size = 0.0
        expected_full = -(bp.dV[0] + bp.dV[1])
        if step.index is not None:
            gauss_newton_steps += options.ddp and not ddp_step
            step_size = float(alphas[step.index])
            J_old, J = J, J - step.reduction
            X, U = step.X, step.U
            history.append(J)
            expansion = Expansion.at(problem, X, U)
            gradient_norm = _gradient_norm(backend.gradient(expansion), U, limits)
            delta = min(1.0 / options.mu_factor, delta / options.mu_factor)
            mu = mu * delta if mu * delta >= options.mu_min else 0.0
            relative_change = (J_old - J) / max(abs(J_old), 1e-300)
        elif expected_full <= ROUNDOFF * abs(J):  # no step can measure a change: done, to the precision of J
            close = gradient_norm <= GRADIENT_SLACK * options.gradient_tolerance
            status = Status.CONVERGED_COST_CHANGE if close else Status.STALLED
            reason = f"expected cost change {expected_full:.1e} below round-off, gradient {gradient_norm:.2e}"
            break
        else:
            delta = max(options.mu_factor, delta * options.mu_factor)
            mu = max(options.mu_min, mu * delta)
            relative_change = np.inf
        if callback is not None:
            info = IterationInfo(iterations, J, gradient_norm, step_size, mu, X, U)
            signal = callback(info)
            if signal is Signal.STOP:
                status, reason = Status.STOPPED, "stopped by callback"
                break
            if signal is not None:
                raise TypeError(f"callback: returned {signal!r}; return solvers.Signal.STOP to stop, or None")
        # the cost test stops the solve only once the gradient is within GRADIENT_SLACK tolerances (checked above)
        if relative_change < options.tolerance:
            settled = f"relative cost change {relative_change:.2e} < {options.tolerance:g}"
        if mu > options.mu_max:
            status, reason = Status.FAILED, f"no descent step found up to mu_max={options.mu_max:g}"
            break
    return _Run(start, X, U, J, status, reason, iterations, history, mu, retries, gauss_newton_steps, expansion)


def ilqr(
    problem: TrackingProblem,
    U_init: np.ndarray | None = None,
    options: ILQROptions = ILQROptions(),
    callback: Callback | None = None,
    lqr: ControllerResult | None = None,
    plant: Plant | None = None,
) -> ControllerResult:
    """Optimize the controls from `U_init: (N-1, m)` (or `options.init`; `"best"` runs from the LQR
    closed loop and the careful nominal start, on the transient window first where the horizon is
    long, `solvers.starts`, and keeps the lowest final cost), then close the loop of the optimal
    plan with the TVLQR gains along it on the plant.

    The gains are those of the Gauss-Newton (TVLQR) recursion without the control limits,
    also on controls the plan holds at a bound: the plant saturates what is applied, and a
    perturbation that asks for less than the bound gets the feedback it needs (the box-QP
    pass would give such rows no feedback at all).

    `status` says which test stopped it (`Status`, the reason in `stats.reason`): the relative
    cost change below `tolerance` ends the solve only once the gradient is within
    `GRADIENT_SLACK` times `gradient_tolerance` (else the iterations go on); a solve that
    cannot decrease J any more with a larger gradient is `stalled`. `stats.ilqr` (`ILQRStats`)
    holds the start kept, every start's outcome (cost, status, iterations, first step size,
    seconds, knots), the gradient norm at the plan, `mu`, the backend and the counters. Everything
    (rollouts, the closed loop on the model) runs on the backend `options.backend` selects; an
    explicit backend that cannot serve the request is a `ValueError` naming `ilqr.backend`
    (unless the choice is not strict: then `backend_fallback` says what ran instead).
    """
    if plant is not None:
        check_plant(plant)  # before the solve, not after it
    limits = None if options.control_limits is None else np.asarray(options.control_limits, dtype=float)
    backend = options.backend.select(problem, limits)
    setup_s = backend.setup(problem.model)  # kernels load before the clock starts: `setup_time_s`, apart
    begin = time.perf_counter()

    def optimize(part: TrackingProblem, name: str, U: np.ndarray, opts: ILQROptions, record: Callback | None) -> _Run:
        U = U if limits is None else np.clip(U, -limits, limits)  # start feasible
        return _optimize(part, name, U, opts, backend, limits, record)

    if U_init is not None:
        U = np.array(U_init, dtype=float)
        if U.shape != problem.ur.shape or not np.all(np.isfinite(U)):
            raise ValueError(f"U_init: expected finite values of shape {problem.ur.shape}, got {U.shape}")
        tried = solve_from_starts(problem, [("given", U)], options, optimize, callback)
    elif options.init == "best":
        tried = solve_best(problem, options, optimize, callback, lqr, backend)
    else:
        starts = initial_guesses(problem, options.init, lqr, backend)
        tried = solve_from_starts(problem, starts, options, optimize, callback)
    run = tried.kept
    status, reason = run.status, run.reason
    window = [s for s in tried.outcomes if s.knots < problem.N]  # the runs on the transient window
    cut = [s.start for s in window if s.status == Status.MAX_ITERATIONS]
    if cut:  # the basin was chosen between runs that had not converged
        starts = f"{' and '.join(cut)} start{'s' * (len(cut) > 1)}"
        reason += f"; on the transient window the {starts} reached max_iterations"
    if tried.stopped:
        status, reason = Status.STOPPED, "stopped by callback"
        if window:  # cancelled while the starts ran on the transient window
            done = ", ".join(f"{s.start} start {s.iterations}" for s in window)
            reason += (f" on the transient window (knots 0-{window[0].knots - 1}; iterations: {done}); the plan is"
                       f" the {tried.kept_start} start's last iterate there, continued to the end")  # fmt: skip
    X, U = run.X, run.U
    # Feedback for the final plan: the Gauss-Newton (TVLQR) gains along it, unclamped (see above).
    feedback = backend if limits is None else type(backend)(None)  # the same backend, without the box
    expansion = run.expansion if run.expansion.problem is problem else Expansion.at(problem, X, U)
    final = feedback.backward(expansion, 0.0, False)
    gradient_norm = np.inf
    if final is not None:
        gradient_norm = _gradient_norm(final.gradient, U, limits)
    gains = final.K if final is not None else np.zeros((U.shape[0], U.shape[1], X.shape[1]))
    elapsed = time.perf_counter() - begin
    facts = ILQRStats(
        init=tried.kept_start,
        starts=tried.outcomes,
        gradient_norm=gradient_norm,
        mu=run.mu,
        ddp=options.ddp,
        backend=backend.name,
        backend_fallback=backend.fallback,
        gauss_newton_retries=run.retries,
        gauss_newton_steps=run.gauss_newton_steps,
        sequential_rollouts=backend.sequential_rollouts,
    )
    stats = SolverStats(run.iterations, tuple(run.history), elapsed, setup_s, reason, ilqr=facts)
    return evaluate_controller(problem, "ilqr", AffineLaw(X, U, gains), plant, status, stats, backend=backend)
