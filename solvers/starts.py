"""Where iLQR starts.

The tracking cost has several local optima once the initial offset is large (a robot facing
backwards may turn round to the left or to the right), and which one the iterations reach
depends on the start and on the first steps. `ilqr.init` picks the starts (`initial_guesses`);
`solve_from_starts` optimizes from each and keeps the lowest final cost.

The careful nominal start (`init: best`). Plain iterations start with no Levenberg-Marquardt
term (`mu_init = 0`): the first step is the full Newton (Riccati) step of the quadratic model
at the start, and far from the optimum (a large offset, or a long horizon whose model is poor
at the reference controls) a piece of that long step can lead into a worse basin than the
steepest-descent-like steps L-BFGS-B and IPOPT take (unicycle3, offset (-5, 5, 3.0): 665.26
against L-BFGS-B's 622.58; the bell at 1,000 waypoints, offset (0.3, -0.3, 0.3): 8.4795
against IPOPT's 7.5839, with every step taken in full). `best` therefore starts from the
nominal controls with `mu` at `CAREFUL_MU` times R's largest eigenvalue (`careful_mu`):
`Quu + mu I` makes the first steps short and close to the gradient's direction, and `mu` falls
by the usual schedule after each accepted step, so the iterations end with Newton steps. On 54
cases (the shapes, the bell at 100-2,000 waypoints, 32 large offsets) it never ended above the
plain nominal start, and below it in 4, at about the same total time (`benchmarks/careful_start.py`).

The transient window (`init: best` on a long horizon). The local optima differ only in how the
robot recovers from its initial offset: on the bell at 1,000-2,000 waypoints the two optima of
the LQR and the careful start differ on knots 1-32 and agree to round-off after. So `best`
chooses the basin on the transient alone (`transient_window`): both starts are optimized on the
first knots only, up to `WINDOW_MARGIN` times the knot where the LQR closed loop has left less
than `WINDOW_SHARE` of its state cost, with the DARE cost-to-go of the reference at the window's
end as the terminal weight (the value of the rest of the path to a linear controller). The run of
lower window cost, continued to the end by the LQR closed loop from its last state, is the one
start of the optimization on the whole horizon, which then needs 1-2 iterations (the benchmark
bell, `benchmarks/before_after.py`). Where the window would cover more than half of the horizon,
both starts run on the whole horizon as before.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np

from .backends import Backend, BackendChoice
from .lqr import LQRUndefinedError, dare_value, per_waypoint_lqr, tvlqr
from .problem import ProblemError, Status, TrackingProblem, linearize
from .results import ControllerResult, StartOutcome
from .sim import DEFAULT_CHOICE, resolve, rollout

INITS = ("best", "nominal", "lqr")
CAREFUL_MU = 10.0  # the careful nominal start's initial Levenberg-Marquardt term, in units of R's largest eigenvalue
SAME = 1e-6  # final costs within this (relative) of each other are one optimum; farther apart, different optima
CAREFUL = "nominal (careful)"
WINDOW_SHARE = 1e-2  # the transient ends where the LQR closed loop has left less than this share of its state cost
WINDOW_MARGIN = 2.0  # the window is this many times that transient (the optimal one may be longer than LQR's)
MIN_WINDOW = 20  # knots


def lqr_start(
    problem: TrackingProblem, lqr: ControllerResult | None = None, backend: Backend | BackendChoice = DEFAULT_CHOICE
) -> ControllerResult:
    """The LQR closed loop a start is taken from: `lqr` when given, else the per-waypoint LQR (TVLQR
    where that is undefined) closed on `backend`."""
    if lqr is not None:
        return lqr
    try:
        return per_waypoint_lqr(problem, backend=backend)
    except LQRUndefinedError:
        return tvlqr(problem, backend=backend)


def initial_guesses(
    problem: TrackingProblem,
    init: str,
    lqr: ControllerResult | None = None,
    backend: Backend | BackendChoice = DEFAULT_CHOICE,
) -> list[tuple[str, np.ndarray]]:
    """The starts `(name, controls (N-1, m))` for `init`: `"nominal"` (`U = ur`), `"lqr"` (the
    closed-loop controls of `lqr`, computed with the per-waypoint LQR, or TVLQR where that is
    undefined, when not given) or `"best"`: the LQR start and the careful nominal start
    (`CAREFUL`: `U = ur`, begun with `careful_mu`; alone where the LQR closed loop diverged or
    gives the nominal controls), lower cost first. Closed loops and rollouts run on `backend`.
    """
    if init not in INITS:
        raise ValueError(f"ilqr.init: unknown initial guess {init!r}; allowed: {', '.join(INITS)}")
    nominal = np.array(problem.ur)
    if init == "nominal":
        return [("nominal", nominal)]
    lqr = lqr_start(problem, lqr, backend)
    from_lqr = ("lqr", np.array(lqr.controls))
    if init == "lqr":
        return [from_lqr]
    careful = (CAREFUL, nominal)
    if lqr.status == Status.DIVERGED or np.array_equal(from_lqr[1], nominal) or not np.all(np.isfinite(from_lqr[1])):
        return [careful]  # a diverged closed loop is round-off: no start for one answer per config
    if lqr.cost <= problem.cost(rollout(problem, nominal, backend=backend), nominal):
        return [from_lqr, careful]
    return [careful, from_lqr]


def careful_mu(problem: TrackingProblem) -> float:
    """The careful nominal start's `mu_init`: `CAREFUL_MU` times R's largest eigenvalue (cost per control^2,
    the units of `Quu`), so scaling the whole cost scales it too and the iterates stay the same."""
    return CAREFUL_MU * float(np.linalg.eigvalsh(problem.R).max())


class Run(Protocol):
    """What this module reads of one optimization (ilqr's record of a run)."""

    X: np.ndarray
    U: np.ndarray
    cost: float
    status: Status
    iterations: int
    history: list[float]  # the cost after each accepted step, the start's first


@dataclass(frozen=True)
class Starts:
    """The runs from every start: `kept` (the run of lowest final cost on the whole horizon,
    ilqr's record), `outcomes` (every run in the order run, the window's first) and `stopped`
    (the last run was cancelled: no further run started)."""

    kept: Any
    kept_start: str
    outcomes: tuple[StartOutcome, ...]
    stopped: bool


Optimize = Callable[[TrackingProblem, str, np.ndarray, Any, Callable | None], Run]
"""`optimize(problem, name, U: (N-1, m), options, callback) -> run`: one optimization of `problem` from `U`."""


def keep(runs: list[tuple[str, Run]]) -> tuple[str, Run]:
    """The run to report: of those within `SAME` of the lowest final cost (one optimum, reached
    from several starts), the first converged one in the order run (else the first): so the
    round-off of a backend never decides which start's status and iterations are reported."""
    lowest = min(run.cost for _, run in runs)
    tied = [(name, run) for name, run in runs if run.cost <= lowest + SAME * abs(lowest)]
    return next(((name, run) for name, run in tied if run.status.converged), tied[0])


def run_once(
    problem: TrackingProblem, name: str, U: np.ndarray, options: Any, optimize: Optimize, callback: Callable | None
) -> tuple[Run, StartOutcome]:
    """One optimization of `problem` from `U: (N-1, m)` with `options`, and its outcome."""
    steps: list[float] = []

    def record(info):
        if not steps:
            steps.append(info.step_size)
        return None if callback is None else callback(info)

    begin = time.perf_counter()
    run = optimize(problem, name, U, options, record)
    seconds = time.perf_counter() - begin
    first = steps[0] if steps else 1.0  # converged before a step: nothing was cut
    outcome = StartOutcome(
        name, float(run.cost), run.status, run.iterations, first, seconds, problem.N, tuple(map(float, run.history))
    )
    return run, outcome


def solve_from_starts(
    problem: TrackingProblem,
    starts: list[tuple[str, np.ndarray]],
    options: Any,
    optimize: Optimize,
    callback: Callable | None = None,
) -> Starts:
    """Optimize from each of `starts` (`(name, U: (N-1, m))`) with `options` (ilqr's `ILQROptions`;
    the `CAREFUL` start with `mu_init` at least `careful_mu`) and keep the lowest final cost
    (`keep`). A cancelled run (`Status.STOPPED`) ends the loop."""
    runs: list[tuple[str, Run]] = []
    outcomes: list[StartOutcome] = []
    for name, U in starts:
        opts = replace(options, mu_init=max(options.mu_init, careful_mu(problem))) if name == CAREFUL else options
        run, outcome = run_once(problem, name, U, opts, optimize, callback)
        runs.append((name, run))
        outcomes.append(outcome)
        if run.status == Status.STOPPED:
            break
    kept_start, kept = keep(runs)
    return Starts(kept, kept_start, tuple(outcomes), runs[-1][1].status == Status.STOPPED)


def transient_window(
    problem: TrackingProblem, lqr: ControllerResult, backend: Backend | BackendChoice = DEFAULT_CHOICE
) -> TrackingProblem | None:
    """The first knots of `problem`, where the starts' optima differ (module docstring): up to
    `WINDOW_MARGIN` times the knot where the LQR closed loop `lqr` has left less than `WINDOW_SHARE`
    of its state cost (at least `MIN_WINDOW` knots), with the DARE cost-to-go at the reference's
    last window knot as the terminal weight (solved on `backend`). None where that would cover more
    than half the horizon, or the DARE is undefined there."""
    dX = lqr.states - problem.r
    remaining = np.cumsum(np.einsum("ki,ij,kj->k", dX, problem.Q, dX)[::-1])[::-1]
    settled = remaining < WINDOW_SHARE * remaining[0]
    if not (np.isfinite(remaining[0]) and remaining[0] > 0.0 and settled.any()):
        return None
    end = max(MIN_WINDOW, int(np.ceil(WINDOW_MARGIN * np.argmax(settled))))
    if 2 * end > problem.N - 1:
        return None
    A, B = linearize(problem, problem.r[end : end + 1], problem.ur[end : end + 1])
    terminal = dare_value(A[0], B[0], problem.Q, problem.R, resolve(backend, problem).dare)
    if terminal is None:
        return None
    try:
        return TrackingProblem(problem.model, problem.dt, problem.r[: end + 1], problem.ur[:end], problem.Q,
                               problem.R, terminal, problem.x0)  # fmt: skip
    except ProblemError:  # a terminal weight indefinite by more than round-off: no window
        return None


def continued(
    problem: TrackingProblem, run: Run, lqr: ControllerResult, backend: Backend | BackendChoice
) -> np.ndarray:
    """The controls `(N-1, m)` of `run` (on the transient window, knots `0..end`) followed by those of
    the LQR law of `lqr` closed from the run's last state to the end of `problem`."""
    end = run.X.shape[0] - 1
    law, x = lqr.law, run.X[-1]
    tail = problem.window(end, problem.N - 1, x)
    _, U = resolve(backend, tail).closed_loop(tail, x, law.plan_states[end:], law.plan_controls[end:], law.gains[end:])
    return np.concatenate([run.U, U])


def solve_best(
    problem: TrackingProblem,
    options: Any,
    optimize: Optimize,
    callback: Callable | None = None,
    lqr: ControllerResult | None = None,
    backend: Backend | BackendChoice = DEFAULT_CHOICE,
) -> Starts:
    """`init: best`: the LQR and the careful nominal start (`initial_guesses`), their basin chosen on
    the transient window where there is one (`transient_window`; module docstring), else both run on
    the whole horizon (`solve_from_starts`). `lqr` is the LQR closed loop to start from (computed
    when None)."""
    lqr = lqr_start(problem, lqr, backend)
    starts = initial_guesses(problem, "best", lqr, backend)
    window = transient_window(problem, lqr, backend) if len(starts) > 1 else None
    if window is None:
        return solve_from_starts(problem, starts, options, optimize, callback)
    end = window.N - 1
    first = solve_from_starts(window, [(name, U[:end]) for name, U in starts], options, optimize, callback)
    U = continued(problem, first.kept, lqr, backend)
    if first.stopped:  # cancelled in the window: its best iterate, continued, is the answer (no further run)
        if not np.all(np.isfinite(U)):  # the LQR tail ran away from there: the nominal controls after the window
            U = np.concatenate([first.kept.U, problem.ur[end:]])
        run, outcome = run_once(problem, first.kept_start, U, replace(options, max_iterations=0), optimize, None)
        return Starts(run, first.kept_start, first.outcomes + (outcome,), True)
    if not np.all(np.isfinite(U)):  # the LQR tail ran away from the window's last state: no window
        return solve_from_starts(problem, starts, options, optimize, callback)
    run, outcome = run_once(problem, first.kept_start, U, options, optimize, callback)  # plain: no careful mu
    return Starts(run, first.kept_start, first.outcomes + (outcome,), False)
