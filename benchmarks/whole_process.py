"""Whole processes, launch to exit: `tracktune solve` against a CasADi+IPOPT script on the same problem.

What a user waits for when solving once from a shell: the interpreter, the imports, building
the problem and solving it. For each waypoint count N (the default config with
`path.waypoints=N`: the diffdrive7 model on the bell):

- `CasADi+IPOPT`: a fresh Python that imports casadi and `compare_solvers.ipopt_solver` (the
  builder of benchmarks/compare_solvers.py, multiple shooting, exact Hessian, tol 1e-8), loads
  the problem's arrays (written beforehand by this script from the same config), builds the NLP
  and solves it from the nominal controls.
- `tracktune solve --set path.waypoints=N --quiet`, with numba (the `fast` extra) and as in the
  core install (numba hidden from the process: `sys.modules["numba"] = None`, so
  `importlib.util.find_spec("numba")` finds nothing). The numba rows use one numba cache
  folder (`NUMBA_CACHE_DIR`, a temporary one) that the cache section below has filled: the
  state of a machine after its first solve.

The processes are interleaved (IPOPT, numba, core, IPOPT, ...); medians of --repeat; "x IPOPT"
is the ratio to the IPOPT median of the same N in the same run. One extra `--json` process
per row gives the iLQR cost, iterations and in-process `solve_time_s` (not timed).

The numba cache: the number of files in the fresh cache folder after 1 and after 5 fresh
`tracktune solve` processes at the first N, and the first process's wall time (it compiles
every kernel: once per machine and numba version). Start-up: the top entries of
`python -X importtime -c "import app.cli"` (best of 3), and of what `solve` imports on top.
The machine reference (benchmarks/latency.py's batched inverse) is printed before and after:
this is a shared machine whose speed drifts.

    pip install -e '.[fast,bench]' && python benchmarks/whole_process.py [--sizes 500 2000] [--repeat 5]
        [--root DIR]   # measure the tracktune checkout in DIR (e.g. an older commit's `git archive`)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

IPOPT_SCRIPT = """
import json, sys
sys.path.insert(0, sys.argv[2])
import numpy as np
from compare_solvers import ipopt_solver
from solvers import TrackingProblem, get_model

data = np.load(sys.argv[1])
names = ("r", "ur", "Q", "R", "Qf", "x0")
problem = TrackingProblem(get_model(str(data["model"])), float(data["dt"]), *(data[name] for name in names))
J, iterations = ipopt_solver(problem)()
print(json.dumps({"J": J, "iterations": iterations}))
"""

# what the `tracktune` console script runs; `hide` keeps numba out (the core install)
TRACKTUNE_SCRIPT = "import sys{hide}\nfrom app.cli import main\nsys.exit(main())"
HIDE_NUMBA = '; sys.modules["numba"] = None'


def problem_file(N: int, folder: Path) -> Path:
    """The arrays of the problem `tracktune solve --set path.waypoints=N` solves, as .npz."""
    from app.config import Config
    from app.session import build_scenario

    problem = build_scenario(Config({"path.waypoints": N})).problem
    out = folder / f"problem_N{N}.npz"
    arrays = {name: getattr(problem, name) for name in ("r", "ur", "Q", "R", "Qf", "x0")}
    np.savez(out, model=problem.model.name, dt=problem.dt, **arrays)
    return out


class Runner:
    """Launches the processes: tracktune from `root`, numba's cache in `cache`."""

    def __init__(self, root: Path, cache: Path, folder: Path):
        self.root, self.cache, self.folder = root, cache, folder
        self.env = {**os.environ, "PYTHONPATH": str(root), "NUMBA_CACHE_DIR": str(cache)}

    def run(self, argv: list[str]) -> tuple[float, str]:
        """Wall time in s of one process, and its stdout."""
        start = time.perf_counter()
        done = subprocess.run(argv, cwd=self.root, env=self.env, capture_output=True, text=True, timeout=1800)
        seconds = time.perf_counter() - start
        if done.returncode != 0:
            raise RuntimeError(f"{' '.join(argv[:4])}... exited {done.returncode}:\n{done.stderr[-2000:]}")
        return seconds, done.stdout

    def ipopt(self, problem: Path) -> tuple[float, dict]:
        seconds, out = self.run([sys.executable, "-c", IPOPT_SCRIPT, str(problem), str(HERE)])
        return seconds, json.loads(out.strip().splitlines()[-1])

    def tracktune(self, N: int, core: bool, json_out: Path | None = None) -> float:
        script = TRACKTUNE_SCRIPT.format(hide=HIDE_NUMBA if core else "")
        extra = ["--json", str(json_out)] if json_out else []
        return self.run([sys.executable, "-c", script, "solve", "--set", f"path.waypoints={N}", "--quiet", *extra])[0]

    def solve_facts(self, N: int, core: bool) -> dict:
        """iLQR's cost, iterations and in-process solve time from one `--json` run."""
        out = self.folder / f"solve_N{N}_{'core' if core else 'numba'}.json"
        self.tracktune(N, core, out)
        ilqr = json.loads(out.read_text())["controllers"]["ilqr"]
        return {"J": ilqr["cost"], "iterations": ilqr["iterations"], "solve_time_s": ilqr["solve_time_s"]}

    def cache_files(self) -> int:
        return sum(1 for p in self.cache.rglob("*") if p.is_file())


def importtime(root: Path, statement: str, runs: int = 3) -> tuple[float, list[tuple[str, float, float]]]:
    """`python -X importtime -c statement` in `root` (best of `runs` by total): the total in s
    and every module imported, `(name, self s, cumulative s)`."""
    best = None
    for _ in range(runs):
        done = subprocess.run(
            [sys.executable, "-X", "importtime", "-c", statement],
            cwd=root,
            env={**os.environ, "PYTHONPATH": str(root)},
            capture_output=True,
            text=True,
            check=True,
        )
        rows = []
        for line in done.stderr.splitlines():
            if not line.startswith("import time:") or "self [us]" in line:
                continue
            own, cumulative, name = line.removeprefix("import time:").split("|")
            rows.append((name.strip(), int(own) / 1e6, int(cumulative) / 1e6, len(name) - len(name.lstrip())))
        total = sum(cumulative for _, _, cumulative, depth in rows if depth == 1)  # top-level imports
        if best is None or total < best[0]:
            best = (total, rows)
    total, rows = best
    return total, [(name, own, cumulative) for name, own, cumulative, _ in rows]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[500, 2000])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--cache-runs", type=int, default=5, help="fresh processes for the cache count")
    parser.add_argument("--root", type=Path, default=HERE.parent, help="the tracktune checkout to measure")
    parser.add_argument("--top", type=int, default=12, help="modules listed from -X importtime")
    args = parser.parse_args()
    try:
        import casadi  # noqa: F401
        import numba  # noqa: F401
    except ImportError as exc:
        sys.exit(f"{exc.name} is needed: pip install -e '.[fast,bench]'")
    from latency import machine_reference_ms

    root = args.root.resolve()
    reference_before = machine_reference_ms()
    with tempfile.TemporaryDirectory(prefix="tracktune-whole-") as tmp:
        folder = Path(tmp)
        runner = Runner(root, folder / "numba-cache", folder)
        problems = {N: problem_file(N, folder) for N in args.sizes}

        first_N, counts, first_s = args.sizes[0], {}, None
        for i in range(1, args.cache_runs + 1):
            seconds = runner.tracktune(first_N, core=False)
            first_s = first_s if first_s is not None else seconds
            counts[i] = runner.cache_files()

        times: dict[tuple[int, str], list[float]] = {}
        ipopt_facts: dict[int, dict] = {}
        for N in args.sizes:
            for _ in range(args.repeat):
                seconds, ipopt_facts[N] = runner.ipopt(problems[N])
                times.setdefault((N, "ipopt"), []).append(seconds)
                for core in (False, True):
                    times.setdefault((N, "core" if core else "numba"), []).append(runner.tracktune(N, core))
        facts = {(N, kind): runner.solve_facts(N, kind == "core") for N in args.sizes for kind in ("numba", "core")}
        after_timed = runner.cache_files()
    reference_after = machine_reference_ms()

    print(
        f"\nwhole processes, launch to exit (s), median of {args.repeat}; tracktune from {root}\n"
        f"machine reference (batched inverse of 2000 7x7, benchmarks/latency.py): {reference_before:.2f} ms before, "
        f"{reference_after:.2f} ms after (2.2 ms when this machine is quiet)\n"
    )
    print("| N | process | median s | min s | max s | x IPOPT | J | iterations | in-process solve s |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|---:|")
    labels = {
        "ipopt": "CasADi+IPOPT script",
        "numba": "tracktune solve, numba (cache filled)",
        "core": "tracktune solve, core install",
    }
    for N in args.sizes:
        base = statistics.median(times[(N, "ipopt")])
        for kind, label in labels.items():
            t = times[(N, kind)]
            f = ipopt_facts[N] if kind == "ipopt" else facts[(N, kind)]
            solve = f"{f['solve_time_s']:.3f}" if "solve_time_s" in f else "-"
            print(
                f"| {N} | {label} | {statistics.median(t):.2f} | {min(t):.2f} | {max(t):.2f} | "
                f"{statistics.median(t) / base:.2f} | {f['J']:.10g} | {f['iterations']} | {solve} |"
            )
    print(
        f"\nnumba cache ({runner.cache.name}, fresh): {counts[1]} files after 1 process, "
        f"{counts[args.cache_runs]} after {args.cache_runs} "
        f"({', '.join(str(counts[i]) for i in sorted(counts))}), {after_timed} after the timed runs too; "
        f"the first process (compiling every kernel) took {first_s:.2f} s at N={first_N}"
    )
    seen: set[str] = set()
    for statement in ("import app.cli", "import app.cli, app.session, app.report"):
        total, rows = importtime(root, statement)
        new = [row for row in rows if row[0] not in seen]
        seen.update(name for name, _, _ in rows)
        added = " (the modules `import app.cli` did not load)" if len(new) < len(rows) else ""
        print(f"\n`python -X importtime -c {statement!r}`: {total:.3f} s of imports, site too (best of 3){added}\n")
        print("| module | self s | cumulative s |")
        print("|---|---:|---:|")
        for name, own, cumulative in sorted(new, key=lambda row: -row[2])[: args.top]:
            print(f"| {name} | {own:.3f} | {cumulative:.3f} |")


if __name__ == "__main__":
    main()
