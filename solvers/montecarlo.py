"""Many closed-loop runs of fixed controllers on a noisy plant, spread over an executor.

Run i uses the plant's seed + i for every controller (common random numbers: all controllers
meet the same noise). The runs go out in blocks of seeds (one task per block: each task of a
process pool or a Dask cluster costs ~1 ms); inside a block the fixed-gain controllers run as
one computation over the seeds (`solvers.closedloops`), where every seed's loop has the bits of
its own one-seed run, so the result is identical however the runs are split and wherever they
run.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import dataclass, replace

import numpy as np

from .backends import BackendChoice
from .closedloops import closed_loops
from .ilqr import ILQROptions
from .mpc import mpc
from .plants import Plant, PlantSpec
from .problem import TrackingProblem, run_measures
from .results import ControllerResult, Signal

MAX_BLOCK = 50  # seeds per task at most


@dataclass(frozen=True)
class RecedingHorizon:
    """A controller re-planned on the plant every period (MPC): `horizon` steps, iLQR `options`,
    the first window seeded with `U_init: (N-1, m)`."""

    horizon: int
    options: ILQROptions
    U_init: np.ndarray


Controller = ControllerResult | RecedingHorizon
"""A fixed plan with gains (LQR, iLQR: its plan, plan controls and gains are used) or MPC."""


def _fixed(result: ControllerResult) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return result.plan_states, result.plan_controls, result.gains


def run_block(
    problem: TrackingProblem,
    controllers: dict[str, Controller],
    spec: PlantSpec,
    seeds: range,
    keep: int = 0,
    backend: BackendChoice = BackendChoice(),
) -> dict[str, dict[str, np.ndarray]]:
    """`{controller: {"cost": (S,), metric: (S,), "xy": (kept, N, 2)}}` of one block of seeds;
    "xy" holds the paths of the seeds below `spec.seed + keep`. The fixed controllers' loops run
    as `backend` selects (`closedloops.closed_loops`), MPC on its options' backend. A task of
    `monte_carlo`."""
    out = {}
    kept = [i for i, seed in enumerate(seeds) if seed - spec.seed < keep]
    for name, controller in controllers.items():
        if isinstance(controller, RecedingHorizon):
            runs = [
                mpc(problem, controller.horizon, controller.options, Plant(problem.model, problem.dt,
                    replace(spec, seed=seed)), U_init=controller.U_init)
                for seed in seeds
            ]  # fmt: skip
            rows = [run_measures(problem, r.states, r.controls) for r in runs]
            values = {key: np.array([row[key] for row in rows]) for key in rows[0]}
            states = np.array([r.states for r in runs])
        else:
            loops = closed_loops(problem, *_fixed(controller), spec, seeds, backend)
            values, states = loops.measures(problem), loops.states
        values["xy"] = states[kept, :, :2]
        out[name] = values
    return out


def seed_blocks(first: int, runs: int, workers: int) -> list[range]:
    """`runs` seeds from `first` in blocks of at most `MAX_BLOCK`, about four per worker."""
    size = max(1, min(MAX_BLOCK, math.ceil(runs / (4 * max(1, workers)))))
    return [range(first + i, first + min(i + size, runs)) for i in range(0, runs, size)]


def monte_carlo(
    problem: TrackingProblem,
    controllers: dict[str, Controller],
    spec: PlantSpec,
    runs: int,
    jobs: int | None = None,
    progress: Callable[[int, int], object] | None = None,
    keep_paths: int = 0,
    executor: Executor | None = None,
    workers: int | None = None,
    backend: BackendChoice = BackendChoice(),
) -> dict[str, dict[str, np.ndarray]]:
    """`{controller: {metric: (runs,) values}}` of `runs` closed loops on `spec`'s plant (the
    applied controls and the true states), and the xy paths `(keep_paths, N, 2)` of the first
    `keep_paths` runs under `"xy"`.

    The blocks run on `executor` when given (`workers`: how many it has, for the block size),
    else on `jobs` worker processes (default: the machine's cores; 1 runs here). `backend`: the
    caller's choice (the one its solves ran on), for the fixed controllers' loops (`run_block`).
    `progress(done, runs)` is called as blocks finish; returning `Signal.STOP` cancels what has not
    started (the result then holds the runs done so far).
    """
    if executor is None:
        jobs = max(1, min(jobs or os.cpu_count() or 1, runs))
        if jobs > 1:
            with ProcessPoolExecutor(jobs) as pool:
                return monte_carlo(problem, controllers, spec, runs, None, progress, keep_paths, pool, jobs, backend)
    blocks = seed_blocks(spec.seed, runs, workers or jobs or 1)
    parts: list[dict] = []
    done = 0

    def finished(part: dict) -> bool:
        nonlocal done
        parts.append(part)
        done += len(next(iter(part.values()))["cost"])
        return progress is not None and progress(done, runs) is Signal.STOP

    if executor is None:
        for block in blocks:
            if finished(run_block(problem, controllers, spec, block, keep_paths, backend)):
                break
    else:
        futures = [
            executor.submit(run_block, problem, controllers, spec, block, keep_paths, backend) for block in blocks
        ]
        for future in futures:  # in order: the same result as a serial run
            if finished(future.result()):
                for f in futures:
                    f.cancel()
                break
    return {
        name: {key: np.concatenate([p[name][key] for p in parts]) for key in parts[0][name]} for name in controllers
    }


def summarize(values: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """mean / p95 / worst (max) of each metric."""
    return {
        key: {"mean": float(v.mean()), "p95": float(np.percentile(v, 95)), "worst": float(v.max())}
        for key, v in values.items()
        if key != "xy"
    }
