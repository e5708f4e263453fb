"""Tuning quality per evaluation and tuning throughput (`tracktune tune`, `app.tune.run_tuning`).

Quality: two scenarios (a noisy, delayed, lagged, limited plant with sensor noise, on the
bell and on a figure eight); objective the mean RMS position error (true state) of iLQR over
K = 10 seeds, all nine Q and R weights free. For each sampler (CMA-ES, TPE, GP, random
search) and search seed, the best training trial after 10, 20, 40, 80 trials is measured on
the K held-out seeds (plant.seed + K ..); the reference is a long CMA-ES run (--long trials,
400 by default) measured the same way. "x ref" is the held-out value over the reference's.

Throughput: trials per second of one CMA-ES run in this process, on 2 local processes and on
a local Dask cluster (a scheduler and two workers started here on 127.0.0.1, stopped after).

    pip install -e '.[fast,tune,distributed,bench]' && python benchmarks/tune_quality.py \
        [--long 400] [--seeds 2] [--budgets 10 20 40 80] [--plot docs/tuning.png]
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from closed_loops import PLANT  # noqa: E402

from app.config import Config  # noqa: E402
from app.tune import TuneResult, TuneSpec, evaluate, run_tuning  # noqa: E402

SCENARIOS = {
    "bell": Config(PLANT),
    "figure_eight": Config({**PLANT, "path.shape": "figure_eight"}),
}
SAMPLERS = ("cmaes", "tpe", "gp", "random")
METRIC = "rms_position_error"


def heldout_of(config: Config, result: TuneResult, n: int, cache: dict) -> tuple[float, float]:
    """(training, held-out) objective of the best trial among the first `n`."""
    done = [t for t in result.trials[:n] if t.feasible]
    best = min(done, key=lambda t: t.values[0])
    key = tuple(sorted(best.params.items()))
    if key not in cache:
        values = dict(config) | best.params
        cache[key] = evaluate(values, None, result.spec.controller, result.heldout_seeds, result.spec.stat)[METRIC]
    return best.values[0], cache[key]


def quality(args) -> list[tuple]:
    curves = []
    for name, config in SCENARIOS.items():
        cache: dict = {}
        spec = TuneSpec(objectives=(METRIC,), runs=10, batch=4)
        start = time.perf_counter()
        long = run_tuning(config, replace(spec, trials=args.long, sampler="cmaes", seed=1000))
        ref_train, ref = heldout_of(config, long, args.long, cache)
        start_held = long.heldout["start"][METRIC]
        print(
            f"\n### {name}: start held-out {start_held:.5f}; reference CMA-ES {args.long} trials: "
            f"train {ref_train:.5f}, held-out {ref:.5f} ({time.perf_counter() - start:.0f} s)",
            flush=True,
        )
        print("\n| sampler | " + " | ".join(f"{n} trials" for n in args.budgets) + " |")
        print("|---|" + "---:|" * len(args.budgets))
        for sampler in SAMPLERS:
            per_seed = []
            for seed in range(args.seeds):
                result = run_tuning(config, replace(spec, trials=max(args.budgets), sampler=sampler, seed=seed))
                per_seed.append([heldout_of(config, result, n, cache)[1] for n in args.budgets])
                curves.append((name, sampler, seed, [t.values[0] if t.feasible else np.nan for t in result.trials]))
            mean = np.mean(per_seed, axis=0)
            cells = [f"{v:.5f} ({v / ref:.3f})" for v in mean]
            print(f"| {sampler} | " + " | ".join(cells) + " |", flush=True)
        curves.append((name, "reference", 0, [t.values[0] if t.feasible else np.nan for t in long.trials]))
    return curves


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def throughput(trials: int) -> None:
    from app.executors import open_pool

    config, spec = SCENARIOS["bell"], TuneSpec(objectives=(METRIC,), runs=10, trials=trials, batch=4, sampler="cmaes")
    print("\n| where | trials | s | trials/s | x one process |\n|---|---:|---:|---:|---:|")
    base = None

    def row(where: str, executor) -> None:
        nonlocal base
        start = time.perf_counter()
        run_tuning(config, spec, executor=executor)
        t = time.perf_counter() - start
        base = base or t
        print(f"| {where} | {trials} | {t:.1f} | {trials / t:.2f} | {base / t:.2f} |", flush=True)

    def warm(executor) -> None:  # the workers import the solvers and load the numba kernels first
        run_tuning(config, replace(spec, trials=2, batch=2), executor=executor)

    row("this process", None)
    with ProcessPoolExecutor(2) as pool:
        warm(pool)
        row("2 local processes", pool)
    port = free_port()
    dask = str(Path(sys.executable).with_name("dask"))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    procs = [
        subprocess.Popen(
            [dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    ]
    procs += [subprocess.Popen([dask, "worker", f"tcp://127.0.0.1:{port}", "--host", "127.0.0.1", "--nthreads", "1",
                                "--no-dashboard", "--no-nanny"], env=env, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL) for _ in range(2)]  # fmt: skip
    try:
        from distributed import Client

        with Client(f"tcp://127.0.0.1:{port}", timeout=60) as client:
            client.wait_for_workers(2, timeout=120)
        with open_pool(scheduler=f"tcp://127.0.0.1:{port}") as pool:
            warm(pool.executor)
            row("local Dask cluster, 2 workers", pool.executor)
    finally:
        for p in procs[::-1]:
            p.terminate()
            p.wait(timeout=30)


def plot(curves: list[tuple], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = sorted({c[0] for c in curves})
    fig, axes = plt.subplots(1, len(names), figsize=(6 * len(names), 4), squeeze=False)
    colours = {"cmaes": "tab:blue", "tpe": "tab:orange", "gp": "tab:green", "random": "tab:grey", "reference": "k"}
    for ax, name in zip(axes[0], names, strict=True):
        for scenario, sampler, seed, values in curves:
            if scenario != name:
                continue
            best = np.fmin.accumulate(np.array(values, dtype=float))
            label = ("CMA-ES 400 (reference)" if sampler == "reference" else sampler) if seed == 0 else None
            ax.plot(np.arange(1, len(best) + 1), best, color=colours[sampler], label=label, alpha=0.85)
        ax.set_xscale("log")
        ax.set_xlabel("trials")
        ax.set_ylabel("best so far: mean RMS position error [m]")
        ax.set_title(f"tracktune tune: {name}, noisy delayed limited plant")
        ax.grid(True, alpha=0.3)
        ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    print(f"\nplot: {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--long", type=int, default=400, help="trials of the reference CMA-ES run")
    parser.add_argument("--seeds", type=int, default=2, help="search seeds per sampler")
    parser.add_argument("--budgets", type=int, nargs="+", default=[10, 20, 40, 80])
    parser.add_argument("--throughput-trials", type=int, default=24)
    parser.add_argument("--plot", type=Path, default=None, help="write the objective-vs-trials plot here (PNG)")
    parser.add_argument("--skip-quality", action="store_true")
    args = parser.parse_args()
    print(f"objective: mean {METRIC} of iLQR over K = 10 seeds; held-out seeds 10..19; cells: held-out value (x ref)")
    curves = [] if args.skip_quality else quality(args)
    if args.plot and curves:
        plot(curves, args.plot)
    throughput(args.throughput_trials)


if __name__ == "__main__":
    main()
