"""Does `init: best`'s transient window choose the better optimum? Against both starts on the whole horizon.

For each case (model x shape x waypoint count x initial offset, the default config otherwise), iLQR
with `init: best` (the two starts on the transient window where there is one, `solvers.starts`)
against each start alone on the whole horizon: the LQR start (`init: lqr`) and the careful
nominal start (`init: nominal` with `mu_init = careful_mu`). "best / lower" is best's J over the
lower of the two (1.0000: the window chose the better optimum); "window" the window's knots ("-":
none, both starts ran on the whole horizon). A case whose LQR closed loop diverged has no LQR start
in `best` by design (its "lqr" column is then a round-off-dependent run, not an optimum of the
config).

    pip install -e '.[fast]' && python benchmarks/transient_window.py [--sizes 300 1000]
"""

from __future__ import annotations

import argparse
import itertools
import sys
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.config import Config  # noqa: E402
from app.session import build_scenario, ilqr_options  # noqa: E402
from solvers import Status, fast, ilqr  # noqa: E402
from solvers.starts import careful_mu  # noqa: E402

OFFSETS = [(0.3, -0.3, 0.3), (1.0, 1.0, 1.0), (-1.0, 0.5, -1.5), (2.0, -2.0, 2.5), (-5.0, 5.0, 3.0), (0.0, 0.0, 3.0)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[300, 1000])
    parser.add_argument("--shapes", nargs="+", default=["bell", "figure_eight", "square", "sine"])
    args = parser.parse_args()
    if fast.AVAILABLE:
        fast.preload()
    print("| case | window | best J | lqr J | careful J | best / lower | LQR closed loop |")
    print("|---|---:|---:|---:|---:|---:|---|")
    counts = {"cases": 0, "window": 0, "above": 0}
    for model, shape, N, (dx, dy, dtheta) in itertools.product(("unicycle3", "diffdrive7"), args.shapes, args.sizes,
                                                                OFFSETS):  # fmt: skip
        config = Config().replace({"model": model, "path.shape": shape, "path.waypoints": N, "initial_offset.dx": dx,
                                   "initial_offset.dy": dy, "initial_offset.dtheta": dtheta})  # fmt: skip
        problem, options = build_scenario(config).problem, ilqr_options(config)
        best = ilqr(problem, options=options)
        from_lqr = ilqr(problem, options=replace(options, init="lqr"))
        careful = ilqr(problem, options=replace(options, init="nominal", mu_init=careful_mu(problem)))
        window = best.stats.ilqr.window_run()
        diverged = all(s.start != "lqr" for s in best.stats.ilqr.starts)  # best's rule: no start from a runaway
        lower = careful.cost if diverged else min(from_lqr.cost, careful.cost)
        ratio = best.cost / lower
        counts["cases"] += 1
        counts["window"] += window is not None
        counts["above"] += ratio > 1 + 1e-6
        print(
            f"| {model}, {shape}, N={problem.N}, offset ({dx:g}, {dy:g}, {dtheta:g}) | "
            f"{window.knots if window else '-'} | {best.cost:.6g} | {from_lqr.cost:.6g} | "
            f"{careful.cost:.6g} | {ratio:.4f} | {'diverged: no LQR start' if diverged else 'ok'} |",
            flush=True,
        )
        assert best.status != Status.FAILED, best.reason
    print(
        f"\n{counts['cases']} cases, the transient window in {counts['window']}; best above the lower of its starts "
        f"on the whole horizon in {counts['above']}"
    )


if __name__ == "__main__":
    main()
