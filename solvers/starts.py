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
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np

from .backends import Backend, BackendChoice
from .lqr import LQRUndefinedError, per_waypoint_lqr, tvlqr
from .problem import Status, TrackingProblem
from .results import ControllerResult, StartOutcome
from .sim import DEFAULT_CHOICE, rollout

INITS = ("best", "nominal", "lqr")
CAREFUL_MU = 10.0  # the careful nominal start's initial Levenberg-Marquardt term, in units of R's largest eigenvalue
SAME = 1e-6  # final costs within this (relative) of each other are one optimum; farther apart, different optima
CAREFUL = "nominal (careful)"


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
    if lqr is None:
        try:
            lqr = per_waypoint_lqr(problem, backend=backend)
        except LQRUndefinedError:
            lqr = tvlqr(problem, backend=backend)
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

    cost: float
    status: Status
    iterations: int


@dataclass(frozen=True)
class Starts:
    """The runs from every start: `kept` (the run of lowest final cost, ilqr's record),
    `outcomes` (every start in the order run) and `stopped` (the last run was cancelled: no
    further start ran)."""

    kept: Any
    kept_start: str
    outcomes: tuple[StartOutcome, ...]
    stopped: bool


Optimize = Callable[[str, np.ndarray, Any, Callable | None], Run]
"""`optimize(name, U: (N-1, m), options, callback) -> run`: one optimization from `U`."""


def keep(runs: list[tuple[str, Run]]) -> tuple[str, Run]:
    """The run to report: of those within `SAME` of the lowest final cost (one optimum, reached
    from several starts), the first converged one in the order run (else the first): so the
    round-off of a backend never decides which start's status and iterations are reported."""
    lowest = min(run.cost for _, run in runs)
    tied = [(name, run) for name, run in runs if run.cost <= lowest + SAME * abs(lowest)]
    return next(((name, run) for name, run in tied if run.status.converged), tied[0])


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
    going = True
    for name, U in starts:
        steps: list[float] = []

        def record(info, steps=steps):
            if not steps:
                steps.append(info.step_size)
            return None if callback is None else callback(info)

        opts = replace(options, mu_init=max(options.mu_init, careful_mu(problem))) if name == CAREFUL else options
        begin = time.perf_counter()
        result = optimize(name, U, opts, record)
        seconds = time.perf_counter() - begin
        runs.append((name, result))
        first = steps[0] if steps else 1.0  # converged before a step: nothing was cut
        outcomes.append(StartOutcome(name, float(result.cost), result.status, result.iterations, first, seconds))
        going = result.status != Status.STOPPED
        if not going:
            break
    kept_start, kept = keep(runs)
    return Starts(kept, kept_start, tuple(outcomes), not going)
