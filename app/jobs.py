"""The dashboard's background jobs: the solve (LQR, iLQR, MPC) and the Monte Carlo, each on its
own latest-wins worker. A newer request cancels the running one: iLQR through its iteration
callback, MPC through its per-window callback, Monte Carlo through its progress callback.
Monte Carlo starts only once the inputs have been still for `MC_QUIET_S`.

Every solution reported to `on_solution` is the config's own (`session.solve`: from the config's
`ilqr.init`, whatever was shown before). Where that solve is slow (the last one took more than
`preview_after_s`) and MPC is off, a preview comes first (`session.preview`: iLQR warm-started
from the plan on screen, reported to `on_preview`, labelled as such); the config's solve then
replaces it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from solvers import BackendChoice, Signal
from solvers.montecarlo import monte_carlo, summarize

from .config import Config, ConfigError
from .session import Solution, build_scenario, closed_loop_laws, plant_spec, preview, solve, solve_lqr
from .worker import LatestWinsWorker

log = logging.getLogger(__name__)
MC_PATHS = 20  # Monte Carlo paths drawn per controller
MC_QUIET_S = 0.8  # inputs still this long before a Monte Carlo starts
PROGRESS_S = 0.1  # at most this often a progress report
PREVIEW_AFTER_S = 0.1  # a preview first when the last solve of the config took longer than this (s)


@dataclass(frozen=True)
class SolveRequest:
    config: Config
    revision: int
    changed_at: float  # time.perf_counter() when the change arrived (for latency)
    shown: Solution | None = None  # the solution on screen when the change arrived: a preview starts from its plan


@dataclass(frozen=True)
class MonteCarloResult:
    revision: int
    summary: dict | None  # per controller: `summarize` of its runs; None when cancelled or failed
    paths: dict[str, np.ndarray] | None  # per controller (runs, N, 2)
    runs: int
    seeds: tuple[int, int]
    note: str = ""  # why there is no result


def monte_carlo_refusal(config: Config) -> str | None:
    """Why a Monte Carlo would be meaningless for `config` (None when it is not)."""
    if not plant_spec(config).noisy:
        return (
            "Monte Carlo not run: the plant is noise-free, so every run would be the same. "
            "Set a process, actuator or sensor noise level (Plant tab: Process noise, Actuator noise, Sensor noise)."
        )
    return None


class Jobs:
    """`solve(request)` and `monte_carlo(solution, revision)`; results go to the callbacks:
    `on_solution(solution, iterates, request)` (the config's answer), `on_preview(solution, iterates,
    request)` (a preview, see the module's docstring), `on_failure(request, message)`,
    `on_progress(revision, text, fraction)`, `on_monte_carlo(result)`, `on_mc_progress(fraction)`.
    `is_current(revision)` says whether a revision is still the newest input. `warmup()` runs
    once on the solver thread before the first solve (the server's kernel preload: every solve,
    the first edit's included, then runs on the compiled kernels instead of competing with
    their compilation for the GIL); every solve runs on `backends` (the server's:
    `BackendChoice.preloaded()`). `preview_after_s`: None never previews."""

    def __init__(
        self,
        base_dir: Path | None,
        is_current: Callable[[int], bool],
        on_solution: Callable,
        on_failure: Callable,
        on_progress: Callable,
        on_monte_carlo: Callable,
        on_mc_progress: Callable,
        warmup: Callable[[], None] | None = None,
        backends: BackendChoice = BackendChoice(),
        on_preview: Callable | None = None,
        preview_after_s: float | None = PREVIEW_AFTER_S,
    ):
        self.base_dir = base_dir
        self._on_preview, self.preview_after_s = on_preview, preview_after_s
        self._last_solve_s: float | None = None  # the last solve of a config (not a preview), s
        self._warmup = warmup
        self.backends = backends
        self._is_current = is_current
        self._on_solution, self._on_failure, self._on_progress = on_solution, on_failure, on_progress
        self._on_monte_carlo, self._on_mc_progress = on_monte_carlo, on_mc_progress
        self.last_input = time.perf_counter()
        self._closed = threading.Event()
        self.solver: LatestWinsWorker[SolveRequest] = LatestWinsWorker(self._solve, name="tracktune-solver")
        self.mc: LatestWinsWorker[tuple[Solution, int] | None] = LatestWinsWorker(
            self._monte_carlo, name="tracktune-montecarlo"
        )

    # ---- requests ----------------------------------------------------------------------------

    def solve(self, request: SolveRequest) -> None:
        """Solve `request`, cancelling the running solve and Monte Carlo."""
        self.last_input = time.perf_counter()
        self.cancel_monte_carlo()
        self.solver.submit(request)

    def monte_carlo(self, solution: Solution, revision: int) -> None:
        self.mc.submit((solution, revision))

    def cancel_monte_carlo(self) -> None:
        self.mc.submit(None)

    def wait_idle(self, timeout: float) -> bool:
        return self.solver.wait_idle(timeout)

    def close(self) -> None:
        """Stop both workers; returns when their threads have ended."""
        self._closed.set()
        self.mc.close()
        self.solver.close()

    # ---- the solve ---------------------------------------------------------------------------

    def _solve(self, request: SolveRequest, generation: int) -> None:
        def stale() -> bool:
            return self.solver.is_stale(generation) or not self._is_current(request.revision)

        if self._warmup is not None:
            self._on_progress(request.revision, "loading the compiled solver kernels (once per start)…", 0.0)
            self._warmup()
            self._warmup = None

        try:
            scenario = build_scenario(request.config, self.base_dir)
        except ConfigError as exc:
            if not stale():
                self._on_failure(request, "; ".join(f"`{k}`: {m}" for k, m in exc.errors))
            return
        runs: list[list[np.ndarray]] = []  # each run's accepted iterates, in the order run (a run restarts at 1)
        N = scenario.problem.N
        max_iterations = request.config["ilqr.max_iterations"]
        last = [0.0]

        def report(text: str, fraction: float) -> None:
            now = time.perf_counter()
            if now - last[0] > PROGRESS_S:
                last[0] = now
                self._on_progress(request.revision, text, fraction)

        def callback(info):
            if stale():
                return Signal.STOP
            if info.iteration == 1 or not runs:
                runs.append([])
            if info.step_size > 0:
                runs[-1].append(np.array(info.X[:, :3]))
            knots = info.X.shape[0]
            where = "" if knots == N else f" on the transient window (knots 0-{knots - 1}; its J)"
            report(f"iLQR run {len(runs)}, iteration {info.iteration}{where}, J = {info.cost:.6g}",
                   info.iteration / max_iterations)  # fmt: skip
            return None

        def mpc_progress(k: int, total: int):
            if stale():
                return Signal.STOP
            report(f"MPC window {k + 1} of {total}", k / total)
            return None

        plan = self._preview_start(request, scenario)
        lqr = None  # with a preview: the LQR solved once, for it and for the solve
        if plan is not None:
            try:
                lqr = solve_lqr(scenario, self.backends)
                quick = preview(scenario, plan, callback=callback, backends=self.backends, lqr=lqr)
            except Exception:  # the full solve below still runs (and reports its error)
                log.exception("preview failed")
            else:
                if stale():
                    return
                if self._unusable(quick) is None:
                    self._on_preview(quick, kept_iterates(runs, quick), request)
            runs.clear()
        try:
            # from the config alone (never from the plan on screen): the answer does not depend on the
            # slider history and is the one `tracktune solve` gives
            solution = solve(scenario, callback=callback, mpc_progress=mpc_progress, backends=self.backends, lqr=lqr)
        except Exception as exc:  # a solver bug must not take the dashboard down
            log.exception("solve failed")
            if not stale():
                self._on_failure(request, f"solver error: {exc}")
            return
        stopped = solution.ilqr.status == "stopped" or (solution.mpc is not None and solution.mpc.status == "stopped")
        if stale() or stopped:
            return
        self._last_solve_s = solution.solve_time_s
        reason = self._unusable(solution)
        if reason is not None:
            self._on_failure(request, reason)
            return
        self._on_solution(solution, kept_iterates(runs, solution), request)

    def _preview_start(self, request: SolveRequest, scenario) -> np.ndarray | None:
        """The plan a preview starts from (the shown iLQR plan), or None: no preview (off, no
        previous solve slower than `preview_after_s`, MPC on, or the shown plan does not fit)."""
        shown = request.shown
        if self._on_preview is None or self.preview_after_s is None or shown is None:
            return None
        if self._last_solve_s is None or self._last_solve_s <= self.preview_after_s or request.config["mpc.enabled"]:
            return None
        plan = shown.ilqr.plan_controls
        fits = shown.scenario.problem.model is scenario.problem.model and plan.shape == scenario.problem.ur.shape
        return plan if fits else None

    @staticmethod
    def _unusable(solution: Solution) -> str | None:
        """Why `solution` cannot be shown (iLQR failed, a non-finite closed loop), or None."""
        finite = all(
            np.all(np.isfinite(r.states)) and np.all(np.isfinite(r.controls))
            for r in solution.controllers().values()
            if r is not None
        )
        if solution.ilqr.status == "failed" or not finite:
            return f"iLQR failed ({solution.ilqr.reason if finite else 'non-finite rollout'})"
        return None

    # ---- Monte Carlo -------------------------------------------------------------------------

    def _monte_carlo(self, job: tuple[Solution, int] | None, generation: int) -> None:
        if job is None:
            return  # a cancel
        solution, revision = job
        config = solution.scenario.config

        def stop() -> bool:
            return self.mc.is_stale(generation) or self._closed.is_set() or not self._is_current(revision)

        while time.perf_counter() - self.last_input < MC_QUIET_S:  # wait for the inputs to be still
            if stop():
                return
            self._closed.wait(0.05)
        runs, seed = config["montecarlo.runs"], config["plant.seed"]
        controllers = closed_loop_laws(solution)  # MPC re-plans on every run's plant

        def progress(done: int, total: int):
            self._on_mc_progress(done / total)
            return Signal.STOP if stop() else None

        self._on_mc_progress(0.0)
        try:
            values = monte_carlo(
                solution.scenario.problem, controllers, plant_spec(config), runs, jobs=1, progress=progress,
                keep_paths=MC_PATHS, backend=solution.backends,
            )
        except Exception:  # never take the dashboard down
            log.exception("Monte Carlo failed")
            self._on_monte_carlo(MonteCarloResult(revision, None, None, runs, (seed, seed), "⚠ Monte Carlo failed"))
            return
        if stop():
            self._on_monte_carlo(MonteCarloResult(revision, None, None, runs, (seed, seed), "*Monte Carlo cancelled*"))
            return
        done = len(next(iter(values.values()))["cost"])
        summary = {name: summarize(v) for name, v in values.items()}
        paths = {name: v["xy"] for name, v in values.items()}
        self._on_monte_carlo(MonteCarloResult(revision, summary, paths, done, (seed, seed + done - 1)))


def kept_iterates(runs: list[list[np.ndarray]], solution: Solution) -> list[np.ndarray]:
    """Of every run's accepted iterates (`runs`, each `(knots, 3)`, one list per run that iterated, in
    the order run), those of the start the solution kept: its run on the transient window and on the
    whole horizon (`ILQRStats.starts` lists the runs in the same order)."""
    facts = solution.ilqr.stats.ilqr
    if facts is None:
        return [X for run in runs for X in run]
    iterated = [s for s in facts.starts if s.iterations > 0]  # the runs that called back, one list each
    return [X for s, run in zip(iterated, runs, strict=False) if s.start == facts.init for X in run]
