"""tracktune's DDP against an older checkout of it and CasADi+IPOPT, interleaved in one process.

The machine's speed drifts (a shared 2-core machine: by 2x within minutes), so the three are run
in turns, case by case, `--repeat` rounds of one IPOPT solve, one solve by the other checkout and
one by this one; the table gives each one's median and its ratio to IPOPT's median over the same
rounds. The cases are `compare_solvers.py`'s tracking problems; `--init lqr` starts from the
per-waypoint LQR closed loop (its solve inside the time), `careful` from the nominal controls with
`solvers.starts.careful_mu`, `best` is tracktune's default (both of those starts, on the transient
window where the horizon is long, the lower final cost kept; IPOPT always starts from the nominal
controls). The other checkout's `solvers` package
is imported under another name (its imports are relative), e.g. one made with
`git worktree add /tmp/before main` or `git archive main | tar -x -C /tmp/before`.

    python benchmarks/before_after.py --before /tmp/before [--backend parallel|numba] [--repeat 7]
        [--init nominal|careful|lqr|best]
"""

from __future__ import annotations

import argparse
import importlib
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.append(str(Path(__file__).resolve().parent))

from compare_solvers import ipopt_solver, tracking_problem  # noqa: E402

from solvers import ILQROptions, fast, ilqr  # noqa: E402
from solvers.starts import careful_mu  # noqa: E402


def older_solvers(checkout: Path):
    """The `solvers` package of another checkout, imported as `solvers_before`."""
    link = Path(tempfile.mkdtemp()) / "solvers_before"
    link.symlink_to((checkout / "solvers").resolve(), target_is_directory=True)
    sys.path.insert(0, str(link.parent))
    return importlib.import_module("solvers_before")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", type=Path, required=True, help="the other checkout (its solvers/ is imported)")
    parser.add_argument("--backend", choices=["parallel", "numba"], default="parallel")
    parser.add_argument(
        "--init", choices=["nominal", "careful", "lqr", "best"], default="nominal",
        help="careful: the nominal controls begun with solvers.starts.careful_mu; best: tracktune's default",
    )
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 500, 1000, 2000])
    args = parser.parse_args()
    old = older_solvers(args.before)
    if args.backend == "numba":
        if not fast.AVAILABLE:
            sys.exit("--backend numba needs the fast extra: pip install -e '.[fast]'")
        fast.preload()
        old.fast.preload()
    elif fast.AVAILABLE:
        sys.exit("run the core install's rows in a venv without numba (pip install -e '.[test,bench]')")
    options = {"tolerance": 0.0, "gradient_tolerance": 1e-6, "max_iterations": 3000, "ddp": True}
    options.update(init="nominal" if args.init == "careful" else args.init, backend=args.backend)
    print(f"backend {args.backend}, init {args.init}, medians of {args.repeat} interleaved rounds\n")
    header = (
        "| case | IPOPT ms | before ms | x IPOPT | after ms | x IPOPT | after / before | J IPOPT | J before | J after |"
    )
    print(header)
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for model_name in ("unicycle3", "diffdrive7"):
        for N in args.sizes:
            new_problem = tracking_problem(model_name, N)
            p = new_problem
            old_problem = old.TrackingProblem(old.get_model(model_name), p.dt, p.r, p.ur, p.Q, p.R, p.Qf, p.x0)
            mu = {"mu_init": careful_mu(new_problem)} if args.init == "careful" else {}
            old_options, new_options = old.ILQROptions(**options, **mu), ILQROptions(**options, **mu)
            runs = {
                "ipopt": ipopt_solver(new_problem),
                "before": lambda q=old_problem, o=old_options: old.ilqr(q, options=o),
                "after": lambda q=new_problem, o=new_options: ilqr(q, options=o),
            }
            times: dict[str, list[float]] = {name: [] for name in runs}
            results = {name: run() for name, run in runs.items()}  # warm-up
            for _ in range(args.repeat):
                for name, run in runs.items():
                    start = time.perf_counter()
                    run()
                    times[name].append(time.perf_counter() - start)
            t = {name: statistics.median(ts) for name, ts in times.items()}
            print(
                f"| {model_name} N={N} | {1e3 * t['ipopt']:.1f} | {1e3 * t['before']:.1f} | "
                f"{t['before'] / t['ipopt']:.2f} | {1e3 * t['after']:.1f} | {t['after'] / t['ipopt']:.2f} | "
                f"{t['after'] / t['before']:.2f} | {results['ipopt'][0]:.10g} | {results['before'].cost:.10g} | "
                f"{results['after'].cost:.10g} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
