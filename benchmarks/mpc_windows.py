"""MPC's windows: building every knot's window as a fresh, validated `TrackingProblem` (what MPC
did before: shapes, symmetry and eigenvalues of Q, R, Qf checked again at every knot) against
`TrackingProblem.window` (slices of the already validated problem), and a whole MPC closed loop.

Times are medians of --repeat runs; "x baseline" is the ratio to the first row of each case in
the same run.

    python benchmarks/mpc_windows.py [--repeat 5] [--sizes 100 500] [--horizon 20]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.append(str(Path(__file__).resolve().parent))

from compare_solvers import timed, tracking_problem  # noqa: E402

from solvers import ILQROptions, TrackingProblem  # noqa: E402
from solvers.mpc import mpc  # noqa: E402


def validated_windows(problem: TrackingProblem, horizon: int) -> None:
    for k in range(problem.N - 1):
        end = min(k + horizon, problem.N - 1)
        terminal = problem.Qf if end == problem.N - 1 else problem.Q
        r, ur = problem.r[k : end + 1], problem.ur[k:end]
        TrackingProblem(problem.model, problem.dt, r, ur, problem.Q, problem.R, terminal, problem.r[k])


def cheap_windows(problem: TrackingProblem, horizon: int) -> None:
    for k in range(problem.N - 1):
        problem.window(k, min(k + horizon, problem.N - 1), problem.r[k])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 500])
    parser.add_argument("--horizon", type=int, default=20)
    args = parser.parse_args()
    print("| case | method | time ms | x baseline |")
    print("|---|---|---:|---:|")
    for model_name in ("unicycle3", "diffdrive7"):
        for N in args.sizes:
            problem = tracking_problem(model_name, N)
            case = f"{N - 1} MPC windows, {model_name} N={N}, H={args.horizon}"
            base = timed(lambda p=problem: validated_windows(p, args.horizon), args.repeat)[0]
            cheap = timed(lambda p=problem: cheap_windows(p, args.horizon), args.repeat)[0]
            print(f"| {case} | validated TrackingProblem per knot (before) | {1e3 * base:.2f} | 1.00 |")
            print(f"| {case} | TrackingProblem.window | {1e3 * cheap:.2f} | {cheap / base:.2f} |")
            options = ILQROptions(max_iterations=30, init="nominal")
            whole = timed(lambda p=problem, o=options: mpc(p, args.horizon, options=o), max(1, args.repeat // 2))[0]
            share = base / (whole - cheap + base)
            print(f"| MPC closed loop, {model_name} N={N}, H={args.horizon} | mpc() | {1e3 * whole:.2f} | |")
            print(f"| | validated windows' share of MPC's time before | | {share:.3f} |", flush=True)


if __name__ == "__main__":
    main()
