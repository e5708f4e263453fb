"""A published track at 5,000 to 20,000 waypoints: `tracktune solve` (the whole command, as a
user waits for it) with numba and as the core install, and iLQR against CasADi + IPOPT.

The track (default: the F1TENTH Silverstone centre line in ../shared/tracks, 458 m) is driven
at the constant speed that gives each waypoint count at dt 0.1 s. The CLI rows run
`tracktune solve --quiet --json` in a fresh process (imports, numba's cached kernels, both
controllers, the report); "x baseline" is the ratio to the first row of the table (numba at the
smallest count), measured in the same run. The IPOPT rows solve the identical problem from the
nominal controls (tracktune: max |dJ/dU| <= 1e-6; IPOPT: tol 1e-8), medians of --repeat runs.

    python benchmarks/tracks.py [--sizes 5000 10000 20000] [--ipopt 10000] [--track FILE]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.append(str(Path(__file__).resolve().parent))  # compare_solvers.py

from whole_process import HIDE_NUMBA, TRACKTUNE_SCRIPT  # noqa: E402  (benchmarks/whole_process.py)

from app.config import Config  # noqa: E402
from app.session import build_scenario, config_path  # noqa: E402

TRACK = ROOT.parent / "shared" / "tracks" / "f1tenth_Silverstone_centerline.csv"
DT = 0.1


def track_config(track: Path, count: int) -> dict:
    """Settings driving `track` at the speed that gives about `count` waypoints at dt 0.1 s."""
    base = {"path.shape": "file", "path.file": str(track), "path.speed": 1.0, "dt": DT}
    driven = config_path(Config(base | {"path.speed": 0.0, "path.waypoints": None}))  # the file's polyline
    length = float(np.hypot(*np.diff(driven.waypoints, axis=0).T).sum())
    return base | {"path.speed": length / ((count - 1) * DT)}


def cli_row(settings: dict, numba: bool) -> tuple[float, dict]:
    """Wall time of `tracktune solve` and its JSON document."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out.json"
        sets = [a for key, value in settings.items() for a in ("--set", f"{key}={value}")]
        script = TRACKTUNE_SCRIPT.format(hide="" if numba else HIDE_NUMBA)  # core install: numba hidden
        command = [sys.executable, "-c", script, "solve", *sets, "--quiet", "--json", str(out)]
        start = time.perf_counter()
        proc = subprocess.run(command, capture_output=True, text=True, cwd=ROOT)
        seconds = time.perf_counter() - start
        if proc.returncode != 0:
            sys.exit(f"tracktune solve failed ({proc.returncode}): {proc.stderr[-2000:]}")
        return seconds, json.loads(out.read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[5000, 10000, 20000])
    parser.add_argument("--ipopt", type=int, nargs="*", default=[10000], help="waypoint counts for IPOPT (none: skip)")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--track", type=Path, default=TRACK)
    args = parser.parse_args()
    if not args.track.is_file():
        sys.exit(f"{args.track}: no such track file (pass --track)")
    print(f"track {args.track.name}, dt {DT} s, diffdrive7, default weights and offset\n")
    print("| waypoints | command | LQR J | iLQR ms | iLQR its (all runs) | iLQR J | wall s | x baseline |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|")
    baseline = None
    for count in args.sizes:
        settings = track_config(args.track, count)
        for numba in (True, False):
            seconds, doc = cli_row(settings, numba)
            baseline = baseline or seconds
            lqr, il = doc["controllers"]["lqr"], doc["controllers"]["ilqr"]
            N = len(doc["reference"]["states"])
            iterations = il["all_iterations"]  # every run's: both starts, the window's too
            label = "tracktune solve (numba)" if numba else "tracktune solve (core install)"
            print(
                f"| {N} | {label} | {lqr['cost']:.10g} | "
                f"{1e3 * il['solve_time_s']:.0f} | {iterations} | {il['cost']:.10g} | {seconds:.2f} | "
                f"{seconds / baseline:.2f} |",
                flush=True,
            )
    if not args.ipopt:
        return
    try:
        import casadi  # noqa: F401
    except ImportError:
        sys.exit("casadi is needed for the IPOPT rows: pip install -e '.[bench]'")
    from compare_solvers import ipopt_solver, optimum, timed, timed_ilqr

    print("\n| case | method | iterations | time ms | x IPOPT | J |")
    print("|---|---|---:|---:|---:|---:|")
    for count in args.ipopt:
        problem = build_scenario(Config(track_config(args.track, count))).problem
        case = f"{args.track.stem} N={problem.N}"
        seconds, (J, iterations) = timed(ipopt_solver(problem), args.repeat)
        print(f"| {case} | CasADi+IPOPT | {iterations} | {1e3 * seconds:.0f} | 1.00 | {J:.10g} |", flush=True)
        for backend in ("numba", "parallel"):
            t, result = timed_ilqr(problem, args.repeat, ddp=True, backend=backend)
            print(
                f"| {case} | tracktune DDP ({backend}) | {result.iterations} | {1e3 * t:.0f} | {t / seconds:.2f} | "
                f"{result.cost:.10g} ({optimum(result.cost, J)}) |",
                flush=True,
            )


if __name__ == "__main__":
    main()
