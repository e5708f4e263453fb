"""Where iLQR starts, and when one start is not enough.

The tracking cost has several local optima once the initial offset is large (a robot facing
backwards may turn round to the left or to the right), and which one the iterations reach
depends on the start and on the first steps. `ilqr.init` picks the starts (`initial_guesses`);
`solve_from_starts` optimizes from each and keeps the lowest final cost.

The careful start (under `init: best`). The iterations start with no Levenberg-Marquardt term
(`mu_init = 0`): the first step is the full Newton (Riccati) step of the quadratic model at the
start. Where the line search has to cut that step, the start lies outside the region where its
quadratic model holds, and the short piece of a long Newton step can lead into a worse basin
than the steepest-descent-like steps L-BFGS-B takes from the same start (unicycle3, offset
(-5, 5, 3.0): 665.26 against L-BFGS-B's 622.58). Then, and where the starts ended at different
costs (several optima in reach) or none converged, `best` also runs from the nominal controls
with `mu` started at `CAREFUL_MU` times R's largest eigenvalue (`careful_mu`): `Quu + mu I`
makes the first steps short and close to the gradient's direction, and `mu` falls by the usual
schedule (halving, then faster) after each accepted step, so the iterations end with the same
Newton steps. Where the nominal start takes its full first step and the starts agree (small
offsets: the default case), nothing more runs.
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
CAREFUL_MU = 10.0  # the careful start's initial Levenberg-Marquardt term, in units of R's largest eigenvalue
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
    undefined, when not given) or `"best"`: both (one where they coincide, or where the LQR
    closed loop diverged), lower cost first. Closed loops and rollouts run on `backend`.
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
    if lqr.status == Status.DIVERGED or np.array_equal(from_lqr[1], nominal) or not np.all(np.isfinite(from_lqr[1])):
        return [("nominal", nominal)]  # a diverged closed loop is round-off: no start for one answer per config
    if lqr.cost <= problem.cost(rollout(problem, nominal, backend=backend), nominal):
        return [from_lqr, ("nominal", nominal)]
    return [("nominal", nominal), from_lqr]


def careful_mu(problem: TrackingProblem) -> float:
    """The careful start's `mu_init`: `CAREFUL_MU` times R's largest eigenvalue (cost per control^2,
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
    `outcomes` (every start in the order run), `careful` (why the careful start ran; None: it
    did not) and `stopped` (the last run was cancelled: no further start ran)."""

    kept: Any
    kept_start: str
    outcomes: tuple[StartOutcome, ...]
    careful: str | None
    stopped: bool


Optimize = Callable[[str, np.ndarray, Any, Callable | None], Run]
"""`optimize(name, U: (N-1, m), options, callback) -> run`: one optimization from `U`."""


def careful_reason(outcomes: list[StartOutcome]) -> str | None:
    """Why the outcomes call for the careful start (None: they do not): the nominal start's first
    step was cut by the line search, the starts ended apart, or none converged."""
    nominal = next((o for o in outcomes if o.start == "nominal"), None)
    costs = [o.cost for o in outcomes]
    if nominal is not None and nominal.first_step < 1.0:
        return f"the nominal start's first step was cut to {nominal.first_step:g}"
    if max(costs) - min(costs) > SAME * abs(min(costs)):
        return "the starts ended in different optima"
    if not any(o.status.converged for o in outcomes):
        return "no start converged"
    return None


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
    careful: bool = False,
) -> Starts:
    """Optimize from each of `starts` (`(name, U: (N-1, m))`) with `options` (ilqr's `ILQROptions`)
    and keep the lowest final cost (`keep`); with `careful` (`init: best`) add the careful start
    where `careful_reason` says so (module doc). A cancelled run (`Status.STOPPED`) ends the loop."""
    runs: list[tuple[str, Run]] = []
    outcomes: list[StartOutcome] = []

    def run(name: str, U: np.ndarray, opts: Any) -> bool:
        steps: list[float] = []

        def record(info):
            if not steps:
                steps.append(info.step_size)
            return None if callback is None else callback(info)

        begin = time.perf_counter()
        result = optimize(name, U, opts, record)
        seconds = time.perf_counter() - begin
        runs.append((name, result))
        first = steps[0] if steps else 1.0  # converged before a step: nothing was cut
        outcomes.append(StartOutcome(name, float(result.cost), result.status, result.iterations, first, seconds))
        return result.status != Status.STOPPED

    going = True
    for name, U in starts:
        going = run(name, U, options)
        if not going:
            break
    reason = careful_reason(outcomes) if going and careful else None
    if reason is not None:
        nominal = dict(starts).get("nominal", np.array(problem.ur))
        going = run(CAREFUL, nominal, replace(options, mu_init=max(options.mu_init, careful_mu(problem))))
    kept_start, kept = keep(runs)
    return Starts(kept, kept_start, tuple(outcomes), reason, not going)
