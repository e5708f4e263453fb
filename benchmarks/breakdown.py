"""Where the time of one default iLQR solve (`init: best`) goes, part by part, beside CasADi+IPOPT.

For each tracking case of `compare_solvers.py` (the bell, both models): the whole `ilqr()` call, the
per-waypoint LQR start (`solvers.starts.lqr_start`, its DARE at every knot and its closed loop), the choice
of the transient window (`transient_window`), the runs on the window and the run on the whole horizon (their
own clocks, `StartOutcome.seconds`, with their iterations and the time per iteration), and the rest (the
window's plan continued, the final TVLQR pass, the closed loop on the model and its metrics). Medians of
`--repeat` rounds, IPOPT's solve timed in each round too (the ratio is to its median in the same run). The
LQR start and the window are timed on their own, as the solve calls them (the solve's clock includes them).
The core install's rows: the same command in a venv without numba.

    python benchmarks/breakdown.py [--backend parallel|numba] [--repeat 7] [--sizes 100 500]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.append(str(Path(__file__).resolve().parent))

from compare_solvers import ipopt_solver, tracking_problem  # noqa: E402

from solvers import ILQROptions, fast, ilqr  # noqa: E402
from solvers.starts import lqr_start, transient_window  # noqa: E402


def measure(problem, options: ILQROptions, repeat: int) -> tuple[dict[str, float], tuple]:
    """Median seconds of each part over `repeat` rounds, and the last solve's start outcomes."""
    backend = options.backend.select(problem)
    ipopt = ipopt_solver(problem)
    ilqr(problem, options=options)  # warm-up
    rows: dict[str, list[float]] = {}
    for _ in range(repeat):
        clock = time.perf_counter()
        lqr = lqr_start(problem, None, backend)
        rows.setdefault("lqr", []).append(time.perf_counter() - clock)
        clock = time.perf_counter()
        transient_window(problem, lqr, backend)
        rows.setdefault("window", []).append(time.perf_counter() - clock)
        clock = time.perf_counter()
        ipopt()
        rows.setdefault("ipopt", []).append(time.perf_counter() - clock)
        clock = time.perf_counter()
        result = ilqr(problem, options=options)
        seconds = time.perf_counter() - clock
        starts = result.stats.ilqr.starts
        windowed = sum(s.seconds for s in starts if s.knots < problem.N)
        whole = sum(s.seconds for s in starts if s.knots == problem.N)
        rows.setdefault("all", []).append(seconds)
        rows.setdefault("window runs", []).append(windowed)
        rows.setdefault("whole run", []).append(whole)
        choice = rows["window"][-1] if len(starts) > 2 else 0.0  # the window was chosen (else: none asked)
        rows.setdefault("rest", []).append(seconds - rows["lqr"][-1] - choice - windowed - whole)
    return {key: statistics.median(values) for key, values in rows.items()}, starts


def runs_text(outcomes: list, seconds: float) -> str:
    """`seconds` of the runs `outcomes` (StartOutcome), their iterations, knots and us per iteration."""
    if not outcomes:
        return "-"
    iterations = sum(s.iterations for s in outcomes)
    knots = "/".join(str(s.knots) for s in outcomes)
    return f"{1e3 * seconds:.1f}: {iterations} on {knots}, {1e6 * seconds / max(iterations, 1):.0f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backend", choices=["parallel", "numba"], default="parallel")
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 500, 1000])
    args = parser.parse_args()
    if args.backend == "numba":
        if not fast.AVAILABLE:
            sys.exit("--backend numba needs the fast extra: pip install -e '.[fast]'")
        fast.preload()
    elif fast.AVAILABLE:
        sys.exit("run the core install's rows in a venv without numba (pip install -e '.[test,bench]')")
    options = ILQROptions(tolerance=0.0, gradient_tolerance=1e-6, max_iterations=3000, ddp=True,
                          backend=args.backend)  # fmt: skip
    print(f"backend {args.backend}, init best, medians of {args.repeat} rounds, ms (x IPOPT: of the same run)\n")
    print("| case | IPOPT | iLQR, all | x IPOPT | LQR start | window choice | window runs: ms: its on knots, us/it "
          "| whole run: the same | rest |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---:|---|---|---:|")
    for model_name in ("unicycle3", "diffdrive7"):
        for N in args.sizes:
            problem = tracking_problem(model_name, N)
            s, starts = measure(problem, options, args.repeat)
            window = [o for o in starts if o.knots < N]
            whole = [o for o in starts if o.knots == N]
            print(
                f"| {model_name} N={N} | {1e3 * s['ipopt']:.1f} | {1e3 * s['all']:.1f} | {s['all'] / s['ipopt']:.2f} "
                f"| {1e3 * s['lqr']:.1f} | {1e3 * s['window']:.2f} | {runs_text(window, s['window runs'])} "
                f"| {runs_text(whole, s['whole run'])} | {1e3 * s['rest']:.1f} |"
            )


if __name__ == "__main__":
    main()
