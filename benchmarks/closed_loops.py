"""Closed loops per second on a noisy, delayed, lagged, limited plant: one seed at a time
(`plants.Plant` stepped by `sim.plant_loop`, today's loop) against the loops batched
over the seeds (`solvers.closedloops`, numpy and numba).

Every batched row is checked to equal the one-at-a-time loops (bit for bit for numpy, 1e-12
for numba) before it is timed. Medians of --repeat runs after a warm-up (numba compiled).
"x loop" is the speed-up over the one-at-a-time loop of the same case in the same run.

    python benchmarks/closed_loops.py [--repeat 5] [--kind model|continuous]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.config import Config  # noqa: E402
from app.session import build_scenario, plant_spec, solve  # noqa: E402
from solvers import BackendChoice, fast  # noqa: E402
from solvers.closedloops import closed_loops  # noqa: E402
from solvers.plants import Plant  # noqa: E402
from solvers.sim import plant_loop  # noqa: E402

PLANT = {  # a noisy, delayed, lagged, limited robot (benchmarks/tune_quality.py tunes for it too)
    "plant.process_noise.x": 0.01,
    "plant.process_noise.y": 0.01,
    "plant.actuator_noise.v": 0.05,
    "plant.actuator_noise.omega": 0.05,
    "plant.sensor_noise.x": 0.03,
    "plant.sensor_noise.y": 0.03,
    "plant.sensor_noise.theta": 0.02,
    "plant.delay_steps": 2,
    "plant.actuator_lag": 0.1,
    "plant.limits.enabled": True,
    "plant.limits.v_max": 1.5,
    "plant.limits.omega_max": 1.5,
}


def median_time(fn, repeat: int) -> float:
    fn()
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def bench_case(problem, spec, plan, N: int, K: int, repeat: int) -> None:
    """Time one (N, K) case: the loop, then each batched backend, checked against the loop first."""
    seeds = range(K)

    def one_at_a_time():
        return [plant_loop(problem, *plan, Plant(problem.model, problem.dt, replace(spec, seed=s))) for s in seeds]

    reference = one_at_a_time()
    rows = [("one seed at a time (loop)", one_at_a_time)]
    for backend in ("numpy", "numba") if fast.AVAILABLE else ("numpy",):
        batch = closed_loops(problem, *plan, spec, seeds, BackendChoice(backend))
        atol = 0.0 if backend == "numpy" else 1e-12
        for i, (X, U, _) in enumerate(reference):
            np.testing.assert_allclose(batch.states[i], X, rtol=0, atol=atol)
            np.testing.assert_allclose(batch.controls[i], U, rtol=0, atol=atol)
        run = partial(closed_loops, problem, *plan, spec, seeds, BackendChoice(backend))
        rows.append((f"batched over seeds ({backend})", run))
    base = None
    for name, fn in rows:
        t = median_time(fn, repeat if K * N <= 10_000 or "loop" not in name else max(1, repeat // 2))
        base = base or t
        print(f"| {N} | {K} | {name} | {1e3 * t:.2f} | {K / t:.0f} | {base / t:.1f} |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--kind", default="model", choices=("model", "continuous"))
    args = parser.parse_args()
    print(f"plant: {args.kind}, {PLANT}; numba: {fast.AVAILABLE}")
    print("| N | K | method | time ms | closed loops/s | x loop |")
    print("|---:|---:|---|---:|---:|---:|")
    for N in (100, 1000):
        config = Config({**PLANT, "plant.kind": args.kind, "path.waypoints": N, "path.shape": "circle"})
        solution = solve(build_scenario(config))
        r = solution.ilqr
        for K in (1, 10, 100):
            bench_case(solution.scenario.problem, plant_spec(config), (r.plan_states, r.plan_controls, r.gains), N, K,
                       args.repeat)  # fmt: skip


if __name__ == "__main__":
    main()
