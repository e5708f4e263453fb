"""How good is iLQR's optimum? J of iLQR against scipy's L-BFGS-B and CasADi+IPOPT (issue 12).

Per case (a config: shape, initial offset, waypoint density, model), the same problem solved by

- tracktune iLQR (DDP, the config's settings) from each start alone (`init: nominal`,
  `init: lqr`) and with `init: best` (the LQR start and the careful nominal start, on the
  transient window where the horizon is long, `solvers.starts`; "first step" is the plain nominal
  start's first step size: below 1 its Newton step was cut);
- scipy's L-BFGS-B on the controls with the adjoint gradient, from the nominal and from the LQR
  controls (`tests/test_trust.py::lbfgs`, the tests' independent reference; skipped above
  `--lbfgs-max-knots`, where it takes minutes);
- CasADi+IPOPT from the nominal controls (`benchmarks/compare_solvers.py::ipopt_solver`:
  multiple shooting, exact Hessian, tol 1e-8).

"best / L-BFGS-B" is iLQR best's J over the lower L-BFGS-B J, "best / IPOPT" over IPOPT's
(above 1: iLQR ended in a worse optimum). Times are one run each on a shared machine (s), with
"of which careful" the careful start's runs' share and "x IPOPT" the ratio of iLQR best's time to
IPOPT's in the same run; the numba kernels are compiled before the first case.

    pip install -e '.[fast,bench]' && python benchmarks/optimality.py
        [--groups shapes offsets dense dense_offsets track]
        [--track ../shared/tracks/f1tenth_Silverstone_centerline.csv] [--lbfgs-max-knots 2000]

The rule's cost: `--baseline DIR` (another checkout, e.g. `git archive main | tar -x -C DIR`) times
`ilqr()` on the default config and on the large offset in fresh processes of this checkout and
of DIR, interleaved (`--rounds` of `--solves`; medians per process, then the median of rounds):

    python benchmarks/optimality.py --baseline /tmp/main [--rounds 4] [--solves 40]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.append(str(Path(__file__).resolve().parent))  # compare_solvers.py
sys.path.append(str(ROOT / "tests"))  # test_trust.py: the L-BFGS-B reference

from compare_solvers import ipopt_solver  # noqa: E402
from test_trust import lbfgs  # noqa: E402

from app.config import Config  # noqa: E402
from app.session import build_scenario, ilqr_options  # noqa: E402
from paths.shapes import SHAPES  # noqa: E402
from solvers import fast, ilqr  # noqa: E402
from solvers.starts import CAREFUL, initial_guesses  # noqa: E402

LARGE = {"initial_offset.dx": -5.0, "initial_offset.dy": 5.0, "initial_offset.dtheta": 3.0}
TRACK = ROOT.parent / "shared" / "tracks" / "f1tenth_Silverstone_centerline.csv"


def cases(groups: list[str], track: Path) -> list[tuple[str, dict]]:
    """`(label, config settings)` of every case in `groups`."""
    out: list[tuple[str, dict]] = []
    if "shapes" in groups:  # the default setting on every shape
        out += [(f"{shape}, default", {"path.shape": shape}) for shape in SHAPES]
    if "offsets" in groups:  # a robot facing backwards, 5 m off, both models
        for model in ("unicycle3", "diffdrive7"):
            for shape in SHAPES:
                out.append((f"{shape}, {model}, offset (-5, 5, 3)", {"path.shape": shape, "model": model, **LARGE}))
    if "dense" in groups:  # thousands of waypoints at a small dt
        for shape in ("bell", "figure_eight", "sine", "s_curve", "square"):
            for N, dt in ((2000, 0.05), (5000, 0.02)):
                out.append((f"{shape}, N={N}, dt {dt}", {"path.shape": shape, "path.waypoints": N, "dt": dt}))
    if "dense_offsets" in groups:  # thousands of waypoints, a robot facing backwards
        for model in ("unicycle3", "diffdrive7"):
            for shape in ("bell", "figure_eight", "square"):
                for N, dt in ((2000, 0.05), (5000, 0.02)):
                    settings = {"path.shape": shape, "path.waypoints": N, "dt": dt, "model": model, **LARGE}
                    out.append((f"{shape}, {model}, N={N}, dt {dt}, offset (-5, 5, 3)", settings))
    if "track" in groups and track.exists():
        base = {"path.shape": "file", "path.file": str(track), "path.speed": 1.0, "path.smoothing": 0.01}
        out.append((f"{track.stem}, 1 m/s, dt 0.1", {**base, "path.speed_profile": "curvature"}))
        out.append((f"{track.stem}, 1 m/s, dt 0.05", {**base, "path.speed_profile": "curvature", "dt": 0.05}))
    return out


def timed(run):
    begin = time.perf_counter()
    out = run()
    return out, time.perf_counter() - begin


def measure(settings: dict, lbfgs_max_knots: int) -> dict:
    sc = build_scenario(Config().replace(settings))
    problem, options = sc.problem, ilqr_options(sc.config)
    row: dict = {"N": problem.N, "model": problem.model.name}
    for init in ("nominal", "lqr"):
        result = ilqr(problem, options=replace(options, init=init))
        row[init] = result.cost
        if init == "nominal":
            row["first_step"] = result.stats.ilqr.starts[0].first_step
    best, row["t_best"] = timed(lambda: ilqr(problem, options=options))
    facts = best.stats.ilqr
    row["best"], row["kept"] = best.cost, facts.init
    row["status"] = best.status.value
    row["t_careful"] = sum(s.seconds for s in facts.starts if s.start == CAREFUL)
    row["lbfgs"] = {}
    if problem.N <= lbfgs_max_knots:
        for start, U in initial_guesses(problem, "best"):  # the LQR start where it is one, the nominal controls
            name = "nominal" if start == CAREFUL else start
            row["lbfgs"][name], row[f"t_lbfgs_{name}"] = timed(lambda U=U: lbfgs(problem, U))
    (row["ipopt"], _), row["t_ipopt"] = timed(ipopt_solver(problem))
    return row


TIMING = """
import statistics, sys, time
sys.path.insert(0, sys.argv[1])
from app.config import Config
from app.session import build_scenario, ilqr_options
from solvers import fast, ilqr
if fast.AVAILABLE:
    fast.preload()
for settings in ({}, {"model": "unicycle3", **LARGE}):
    sc = build_scenario(Config().replace(settings))
    options = ilqr_options(sc.config)
    ilqr(sc.problem, options=options)
    times = []
    for _ in range(int(sys.argv[2])):
        begin = time.perf_counter()
        result = ilqr(sc.problem, options=options)
        times.append(time.perf_counter() - begin)
    if hasattr(result, "stats"):  # this checkout
        names = [s.start for s in result.stats.ilqr.starts]
    else:  # a baseline from before the typed stats
        names = list(result.info["starts"])
    print(statistics.median(times), result.cost, " + ".join(names))
"""


def overhead(baseline: Path, rounds: int, solves: int) -> None:
    """The default case and the large offset, this checkout against `baseline` (see the module doc)."""
    labels = ("default (diffdrive7, bell, N=100)", "unicycle3, offset (-5, 5, 3)")
    runs: dict[Path, list[list[str]]] = {ROOT: [], baseline: []}
    for _ in range(rounds):
        for root in runs:
            script = f"LARGE = {LARGE!r}\n" + TIMING
            out = subprocess.run([sys.executable, "-c", script, str(root), str(solves)], capture_output=True, text=True)
            runs[root].append([line.split(maxsplit=2) for line in out.stdout.splitlines()] or sys.exit(out.stderr))
    print("| case | checkout | median ms | x baseline | J | starts |\n|---|---|---:|---:|---:|---|")
    for i, label in enumerate(labels):
        base = statistics.median(float(r[i][0]) for r in runs[baseline])
        for root, rows in runs.items():
            ms = statistics.median(float(r[i][0]) for r in rows)
            J, starts = rows[-1][i][1], rows[-1][i][2]
            print(f"| {label} | {root} | {1e3 * ms:.2f} | {ms / base:.2f} | {float(J):.6f} | {starts} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--groups", nargs="+", default=["shapes", "offsets", "dense", "dense_offsets", "track"])
    parser.add_argument("--track", type=Path, default=TRACK)
    parser.add_argument("--lbfgs-max-knots", type=int, default=2000)
    parser.add_argument("--baseline", type=Path, help="time the rule against this checkout instead")
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--solves", type=int, default=40)
    args = parser.parse_args()
    if args.baseline is not None:
        overhead(args.baseline.resolve(), args.rounds, args.solves)
        return
    try:
        import casadi  # noqa: F401
    except ImportError:
        sys.exit("casadi is needed: pip install -e '.[bench]'")
    if fast.AVAILABLE:
        fast.preload()
    print(
        "| case | N | iLQR nominal | iLQR lqr | iLQR best (kept) | first step | L-BFGS-B nominal | L-BFGS-B lqr "
        "| IPOPT | best / L-BFGS-B | best / IPOPT | iLQR best s | of which careful s | IPOPT s | x IPOPT |"
    )
    print("|---|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    worst_lbfgs = worst_ipopt = 0.0
    for label, settings in cases(args.groups, args.track):
        r = measure(settings, args.lbfgs_max_knots)
        lb = r["lbfgs"]
        ratio_lbfgs = r["best"] / min(lb.values()) if lb else np.nan
        ratio_ipopt = r["best"] / r["ipopt"]
        worst_lbfgs, worst_ipopt = np.nanmax([worst_lbfgs, ratio_lbfgs]), max(worst_ipopt, ratio_ipopt)
        cells = [
            label,
            str(r["N"]),
            f"{r['nominal']:.6g}",
            f"{r['lqr']:.6g}",
            f"{r['best']:.6g} ({r['kept']})",
            f"{r['first_step']:g}",
            f"{lb['nominal']:.6g}" if "nominal" in lb else "-",
            f"{lb['lqr']:.6g}" if "lqr" in lb else "-",
            f"{r['ipopt']:.6g}",
            f"{ratio_lbfgs:.4f}" if lb else "-",
            f"{ratio_ipopt:.4f}",
            f"{r['t_best']:.2f}",
            f"{r['t_careful']:.2f}",
            f"{r['t_ipopt']:.2f}",
            f"{r['t_best'] / r['t_ipopt']:.2f}",
        ]
        print("| " + " | ".join(cells) + " |", flush=True)
    print(f"\nworst best / L-BFGS-B: {worst_lbfgs:.4f}; worst best / IPOPT: {worst_ipopt:.4f}")


if __name__ == "__main__":
    main()
