"""Many closed-loop runs of fixed controllers on a noisy plant, spread over processes.

Run i uses the plant's seed + i for every controller (common random numbers: all controllers
meet the same noise), so the results are identical however the runs are split over workers.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np

from .plants import Plant, PlantSpec
from .problem import ControllerResult, TrackingProblem, closed_loop, tracking_metrics

Plan = tuple[np.ndarray, np.ndarray, np.ndarray]  # plan_states (N, n), plan_controls (N-1, m), gains


def _runs(problem: TrackingProblem, plans: dict[str, Plan], spec: PlantSpec, seeds: range, keep: int) -> list[dict]:
    out = []
    for seed in seeds:
        row = {}
        for name, (states, controls, gains) in plans.items():
            X, U = closed_loop(
                problem, states, controls, gains, Plant(problem.model, problem.dt, replace(spec, seed=seed))
            )
            row[name] = {"cost": float(problem.cost(X, U)), **tracking_metrics(problem, X, U)}
            if seed - spec.seed < keep:
                row[name]["xy"] = X[:, :2]
        out.append(row)
    return out


def monte_carlo(
    problem: TrackingProblem,
    controllers: dict[str, ControllerResult],
    spec: PlantSpec,
    runs: int,
    jobs: int | None = None,
    progress: Callable[[int, int], object] | None = None,
    keep_paths: int = 0,
) -> dict[str, dict[str, np.ndarray]]:
    """`{controller: {metric: (runs,) values}}` of `runs` closed loops on `spec`'s plant, and
    the xy paths `(keep_paths, N, 2)` of the first `keep_paths` runs under `"xy"`.

    `jobs` worker processes (default: the machine's cores; 1 runs here); `progress(done,
    runs)` is called as batches finish; returning "stop" cancels what has not started (the
    result then holds the runs done so far).
    """
    plans = {name: (r.plan_states, r.plan_controls, r.gains) for name, r in controllers.items()}
    jobs = max(1, min(jobs or os.cpu_count() or 1, runs))
    batch = max(1, min(25, runs // (4 * jobs) or 1))
    chunks = [range(spec.seed + i, spec.seed + min(i + batch, runs)) for i in range(0, runs, batch)]
    rows: list[dict] = []
    if jobs == 1:
        for chunk in chunks:
            rows += _runs(problem, plans, spec, chunk, keep_paths)
            if progress is not None and progress(len(rows), runs) == "stop":
                break
    else:
        with ProcessPoolExecutor(jobs) as pool:
            futures = [pool.submit(_runs, problem, plans, spec, chunk, keep_paths) for chunk in chunks]
            for future in futures:  # in order: the same result as a serial run
                rows += future.result()
                if progress is not None and progress(len(rows), runs) == "stop":
                    for f in futures:
                        f.cancel()
                    break
    metrics = [key for key in rows[0][next(iter(plans))] if key != "xy"]
    out = {name: {key: np.array([row[name][key] for row in rows]) for key in metrics} for name in plans}
    for name in plans:
        out[name]["xy"] = np.array([row[name]["xy"] for row in rows if "xy" in row[name]])
    return out


def summarize(values: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """mean / p95 / worst (max) of each metric."""
    return {
        key: {"mean": float(v.mean()), "p95": float(np.percentile(v, 95)), "worst": float(v.max())}
        for key, v in values.items()
        if key != "xy"
    }
