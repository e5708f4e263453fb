"""Tuning quality per evaluation and tuning throughput (`tracktune tune`, `app.tune.run_tuning`).

Quality: two scenarios (a noisy, delayed, lagged, limited plant with sensor noise, on the
bell and on a figure eight); objective the mean RMS position error (true state) of iLQR over
K = 10 seeds, all nine Q and R weights free. For each sampler of `app.tune` (the coordinate
search, CMA-ES, TPE, GP where torch is installed, random search) and search seed, the best
training trial after 10, 20, 40, 80 trials is measured on the K held-out seeds (plant.seed +
K ..). The reference is a long CMA-ES run (--long trials, 400 by default) measured the same
way, cached in benchmarks/results/tune_reference.json under a hash of what it depends on
(scenario config, objective, seeds, budget), so a rerun reuses it (--refresh-reference runs it
again). A cell's ratio is to the best known held-out value: the reference's, or any search's
in the table that went lower. Every number is saved to benchmarks/results/tune_quality.json;
--replot prints the table and draws --plot from that file without computing anything.

Throughput: trials per second of one run of the default search in this process, on 2 local
processes and on a local Dask cluster (a scheduler and two workers started here on 127.0.0.1,
stopped after).

    pip install -e '.[fast,tune,distributed,bench]' && python benchmarks/tune_quality.py \
        [--long 400] [--seeds 2] [--budgets 10 20 40 80] [--plot docs/tuning.png] [--skip-throughput]
    python benchmarks/tune_quality.py --replot --plot docs/tuning.png
"""

from __future__ import annotations

import argparse
import hashlib
import json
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
from app.tune import SAMPLERS, TuneResult, TuneSpec, evaluate, run_tuning  # noqa: E402

SCENARIOS = {
    "bell": Config(PLANT),
    "figure_eight": Config({**PLANT, "path.shape": "figure_eight"}),
}
METRIC = "rms_position_error"
RUNS = 10
RESULTS = ROOT / "benchmarks" / "results"
REFERENCE_FILE = RESULTS / "tune_reference.json"
QUALITY_FILE = RESULTS / "tune_quality.json"
# the reference searches every Q and R weight (the default search), whatever the default becomes
REFERENCE_FREE = tuple(f"cost.Q.{s}" for s in ("x", "y", "theta", "v", "omega", "dv", "domega")) + (
    "cost.R.v",
    "cost.R.omega",
)


def reference_key(config: Config, trials: int) -> str:
    """What the reference run depends on: the scenario, the objective, the seeds and the budget."""
    what = {"config": config.nested(), "metric": METRIC, "runs": RUNS, "stat": "mean", "controller": "ilqr",
            "trials": trials, "sampler": "cmaes", "seed": 1000, "free": REFERENCE_FREE}  # fmt: skip
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:16]


def reference(name: str, config: Config, trials: int, refresh: bool) -> dict:
    """The long CMA-ES run of scenario `name`, from `REFERENCE_FILE` when it holds one for the same
    scenario, objective, seeds and budget (the config hash), else run here and saved there."""
    saved = json.loads(REFERENCE_FILE.read_text()) if REFERENCE_FILE.exists() else {}
    key = reference_key(config, trials)
    if not refresh and saved.get(name, {}).get("key") == key:
        return saved[name] | {"cached": True}
    import app.tune as tune

    start = time.perf_counter()
    spec = TuneSpec(free=REFERENCE_FREE, objectives=(METRIC,), runs=RUNS, batch=4, trials=trials, sampler="cmaes",
                    seed=1000)  # fmt: skip
    long = run_tuning(config, spec)
    best = long.best[0]
    entry = {
        "key": key,
        "trials": trials,
        "settings": {"sigma0": tune.CMA_SIGMA0, "popsize": tune.CMA_POPSIZE, "separable": True},
        "params": best.params,
        "train": best.values[0],
        "heldout": long.heldout["tuned"][METRIC],
        "start_heldout": long.heldout["start"][METRIC],
        "curve": [t.values[0] if t.feasible else None for t in long.trials],
        "seconds": time.perf_counter() - start,
    }
    saved[name] = entry
    RESULTS.mkdir(parents=True, exist_ok=True)
    REFERENCE_FILE.write_text(json.dumps(saved, indent=1) + "\n")
    return entry | {"cached": False}


def heldout_of(config: Config, result: TuneResult, n: int, cache: dict) -> float:
    """The held-out objective of the best training trial among the first `n`."""
    done = [t for t in result.trials[:n] if t.feasible]
    best = min(done, key=lambda t: t.values[0])
    key = tuple(sorted(best.params.items()))
    if key not in cache:
        values = dict(config) | best.params
        cache[key] = evaluate(values, None, result.spec.controller, result.heldout_seeds, result.spec.stat)[METRIC]
    return cache[key]


def samplers() -> list[str]:
    """Every sampler of `app.tune`, less GP where torch (which Optuna's GP sampler needs) is missing."""
    try:
        import torch  # noqa: F401
    except ImportError:
        return [s for s in SAMPLERS if s != "gp"]
    return list(SAMPLERS)


def quality(args) -> dict:
    """Every sampler x search seed on both scenarios; the document `QUALITY_FILE` holds."""
    doc: dict = {"metric": METRIC, "runs": RUNS, "budgets": args.budgets, "seeds": args.seeds, "scenarios": {}}
    for name, config in SCENARIOS.items():
        cache: dict = {}
        ref = reference(name, config, args.long, args.refresh_reference)
        cached = ", cached in " + str(REFERENCE_FILE.relative_to(ROOT)) if ref["cached"] else ""
        print(f"{name}: reference ({args.long}-trial CMA-ES): train {ref['train']:.5f}, held-out {ref['heldout']:.5f} "
              f"({ref['seconds']:.0f} s{cached})", flush=True)  # fmt: skip
        spec = TuneSpec(objectives=(METRIC,), runs=RUNS, batch=4, trials=max(args.budgets))
        rows = {}
        for sampler in samplers():
            start = time.perf_counter()
            heldout, curves = [], []
            for seed in range(args.seeds):
                result = run_tuning(config, replace(spec, sampler=sampler, seed=seed))
                heldout.append([heldout_of(config, result, n, cache) for n in args.budgets])
                curves.append([t.values[0] if t.feasible else None for t in result.trials])
            rows[sampler] = {"heldout": heldout, "curves": curves, "seconds": time.perf_counter() - start}
            print(f"  {sampler}: {np.mean(heldout, axis=0).round(5).tolist()} ({rows[sampler]['seconds']:.0f} s)",
                  flush=True)  # fmt: skip
        doc["scenarios"][name] = {"start_heldout": ref["start_heldout"], "reference": ref, "rows": rows}
    RESULTS.mkdir(parents=True, exist_ok=True)
    QUALITY_FILE.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"saved: {QUALITY_FILE.relative_to(ROOT)}")
    return doc


LABELS = {"coordinate": "coordinate search", "cmaes": "CMA-ES", "tpe": "TPE", "gp": "GP", "random": "random"}


def best_known(scenario: dict) -> float:
    """The lowest held-out value known: the reference's, or any search's that beat it."""
    return min([scenario["reference"]["heldout"]] + [v for row in scenario["rows"].values() for run in
                row["heldout"] for v in run])  # fmt: skip


def table(doc: dict) -> str:
    """The markdown table of `doc`: held-out value (mean over search seeds) and ratio to the best known."""
    budgets = doc["budgets"]
    lines = ["| scenario | sampler | " + " | ".join(f"{n} trials" for n in budgets) + " |",
             "|---|---|" + "---:|" * len(budgets)]  # fmt: skip
    for name, sc in doc["scenarios"].items():
        ref, best = sc["reference"]["heldout"], best_known(sc)
        first = (f"{name.replace('_', ' ')} (start {sc['start_heldout']:.5f}, reference {ref:.5f}"
                 + (f", best known {best:.5f}" if best < ref else "") + ")")  # fmt: skip
        for i, (sampler, row) in enumerate(sc["rows"].items()):
            mean = np.mean(row["heldout"], axis=0)
            cells = [f"{v:.5f} ({v / best:.3f})" for v in mean]
            lines.append(f"| {first if i == 0 else ''} | {LABELS[sampler]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def throughput(trials: int) -> None:
    from app.executors import open_pool

    config, spec = SCENARIOS["bell"], TuneSpec(objectives=(METRIC,), runs=RUNS, trials=trials, batch=4)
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


def plot(doc: dict, path: Path) -> None:
    """docs/tuning.png from the saved document: best training objective so far vs trials."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(doc["scenarios"])
    fig, axes = plt.subplots(1, len(names), figsize=(6.4 * len(names), 4.6), squeeze=False, layout="constrained")
    colours = {
        "coordinate": "tab:red",
        "cmaes": "tab:blue",
        "tpe": "tab:orange",
        "gp": "tab:green",
        "random": "tab:grey",
    }
    for ax, name in zip(axes[0], names, strict=True):
        sc = doc["scenarios"][name]
        curves = [(LABELS[s], colours[s], c) for s, row in sc["rows"].items() for c in row["curves"]]
        long = sc["reference"]
        curves.append((f"CMA-ES {long['trials']} (reference)", "k", long["curve"]))
        seen = set()
        for label, colour, values in curves:
            best = np.fmin.accumulate(np.array([np.nan if v is None else v for v in values], dtype=float))
            ax.plot(np.arange(1, len(best) + 1), best, color=colour, alpha=0.85, drawstyle="steps-post",
                    label=None if label in seen else label)  # fmt: skip
            seen.add(label)
        ax.set_xscale("log")
        ax.set_xlabel("trials")
        ax.set_ylabel("best so far (training seeds):\nmean RMS position error [m]")
        ax.set_title(f"{name.replace('_', ' ')}: noisy, delayed, limited plant")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    print(f"plot: {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--long", type=int, default=400, help="trials of the reference CMA-ES run")
    parser.add_argument("--seeds", type=int, default=2, help="search seeds per sampler")
    parser.add_argument("--budgets", type=int, nargs="+", default=[10, 20, 40, 80])
    parser.add_argument("--throughput-trials", type=int, default=24)
    parser.add_argument("--plot", type=Path, default=None, help="write the objective-vs-trials plot here (PNG)")
    parser.add_argument(
        "--replot", action="store_true", help=f"only print the table and draw --plot from {QUALITY_FILE.name}"
    )
    parser.add_argument("--skip-quality", action="store_true")
    parser.add_argument("--skip-throughput", action="store_true")
    parser.add_argument("--reference-only", action="store_true", help="run (or load) the reference runs, then stop")
    parser.add_argument("--refresh-reference", action="store_true", help="rerun the reference even if cached")
    args = parser.parse_args()
    if args.reference_only:
        for name, config in SCENARIOS.items():
            ref = reference(name, config, args.long, args.refresh_reference)
            cached = ", cached" if ref["cached"] else ""
            print(f"{name}: train {ref['train']:.5f} held-out {ref['heldout']:.5f} start held-out "
                  f"{ref['start_heldout']:.5f} ({ref['seconds']:.0f} s{cached})")  # fmt: skip
        return
    print(f"objective: mean {METRIC} of iLQR over K = {RUNS} seeds; held-out seeds {RUNS}..{2 * RUNS - 1}; cells: "
          "held-out value, mean over search seeds (x best known)", flush=True)  # fmt: skip
    doc = None
    if args.replot:
        doc = json.loads(QUALITY_FILE.read_text())
    elif not args.skip_quality:
        doc = quality(args)
    if doc is not None:
        print("\n" + table(doc))
        if args.plot:
            plot(doc, args.plot)
    if not (args.replot or args.skip_throughput):
        throughput(args.throughput_trials)


if __name__ == "__main__":
    main()
