"""Every controller on the shared reference problems (tests/data), against the IPOPT optimum.

For each problem: J reached, J* (CasADi + IPOPT, from the files), relative gap, iterations,
max |dJ/dU| (adjoint) and solve time (median of --repeat runs, after a warm-up) for iLQR and
iLQR+DDP started from the nominal controls (the start J* was computed from), for iLQR from
the default start, and for per-waypoint LQR and TVLQR (J of their closed loop). The iLQR rows
name the backend "auto" picked (`solvers.BackendChoice`).

    python benchmarks/reference_problems.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from solvers import ILQROptions, TrackingProblem, cost_gradient, get_model, ilqr, per_waypoint_lqr, tvlqr  # noqa: E402

TIGHT = {"tolerance": 0.0, "max_iterations": 2000}
VARIANTS = {
    "iLQR (nominal start)": lambda p, lqr: ilqr(
        p, options=ILQROptions(gradient_tolerance=1e-7, init="nominal", **TIGHT)
    ),
    "DDP (nominal start)": lambda p, lqr: ilqr(
        p, options=ILQROptions(gradient_tolerance=1e-9, init="nominal", ddp=True, **TIGHT)
    ),
    "iLQR (default start)": lambda p, lqr: ilqr(p, options=ILQROptions(gradient_tolerance=1e-7, **TIGHT), lqr=lqr),
    "per-waypoint LQR": lambda p, lqr: per_waypoint_lqr(p),
    "TVLQR": lambda p, lqr: tvlqr(p),
}


def load(path: Path) -> tuple[TrackingProblem, dict]:
    d = json.loads(path.read_text())
    arrays = {
        k: np.array(v)
        for k, v in (
            ("r", d["reference"]["states"]),
            ("ur", d["reference"]["controls"]),
            ("Q", d["cost"]["Q"]),
            ("R", d["cost"]["R"]),
            ("Qf", d["cost"]["Qf"]),
            ("x0", d["x0"]),
        )
    }
    return TrackingProblem(get_model(d["model"]["name"]), d["dt"], **arrays), d


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    header = "| problem | method | J | J* | (J-J*)/J* | iterations | max abs dJ/dU | time ms |"
    print(header)
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for path in sorted((ROOT / "tests" / "data").glob("bell_*.json")):
        problem, data = load(path)
        J_star = data["optimum"]["J"]
        lqr = per_waypoint_lqr(problem)
        for name, run in VARIANTS.items():
            run(problem, lqr)  # warm-up
            times, result = [], None
            for _ in range(args.repeat):
                start = time.perf_counter()
                result = run(problem, lqr)
                times.append(time.perf_counter() - start)
            J = result.cost
            is_plan = name.startswith(("iLQR", "DDP"))
            grad = np.abs(cost_gradient(problem, result.plan_controls if is_plan else result.controls)).max()
            iters = str(result.iterations) if is_plan else "-"
            method = f"{name} [{result.stats.ilqr.backend}]" if is_plan else name
            print(
                f"| {path.stem} | {method} | {J:.10f} | {J_star:.10f} | {(J - J_star) / J_star:+.1e} | {iters} | "
                f"{grad:.1e} | {1e3 * statistics.median(times):.1f} |"
            )


if __name__ == "__main__":
    main()
