"""The plain nominal start against the careful one (issue 12): does starting iLQR with a
Levenberg-Marquardt term ever end in a worse optimum, and what does it cost?

For every case, iLQR (the case's options) from the nominal controls twice: plain (`mu_init`
0: the full Newton step first) and careful (`mu_init = solvers.starts.careful_mu`, what
`init: best` runs). Cases: the benchmark tracking problems (bell, 100-2,000 waypoints,
`compare_solvers.tracking_problem`), the 7 shapes at the default setting with both models,
and the 32 large offsets of tests/test_trust.py's grid. Times are single runs (ms) on a shared
machine; the totals are the comparison.

    python benchmarks/careful_start.py
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.append(str(Path(__file__).resolve().parent))  # compare_solvers.py
sys.path.append(str(ROOT / "tests"))  # test_trust.py: the offset grid

from compare_solvers import tracking_problem  # noqa: E402
from test_trust import GRID, offset_scenario  # noqa: E402

from app.config import Config  # noqa: E402
from app.session import build_scenario, ilqr_options  # noqa: E402
from paths.shapes import SHAPES  # noqa: E402
from solvers import ILQROptions, ilqr  # noqa: E402
from solvers.starts import careful_mu  # noqa: E402

SAME = 1e-6  # relative: one optimum


def cases():
    tight = ILQROptions(tolerance=0.0, gradient_tolerance=1e-6, max_iterations=3000, ddp=True)
    for model in ("unicycle3", "diffdrive7"):
        for N in (100, 500, 1000, 2000):
            yield f"bell {model} N={N} (benchmark tracking)", tracking_problem(model, N), tight
    for shape in SHAPES:
        for model in ("unicycle3", "diffdrive7"):
            sc = build_scenario(Config().replace({"path.shape": shape, "model": model}))
            yield f"{shape} {model} (default)", sc.problem, ilqr_options(sc.config)
    for model, dt, offset in GRID:
        sc = offset_scenario(model, dt, offset)
        yield f"{model} dt {dt} offset {offset}", sc.problem, ilqr_options(sc.config)


def timed(problem, options):
    begin = time.perf_counter()
    result = ilqr(problem, options=options)
    return result, time.perf_counter() - begin


def main() -> None:
    print("| case | plain J | iterations | ms | careful J | iterations | ms | careful vs plain |")
    print("|---|---:|---:|---:|---:|---:|---:|---|")
    worse = better = 0
    total_plain = total_careful = 0.0
    count = 0
    for label, problem, options in cases():
        nominal = replace(options, init="nominal")
        plain, t_plain = timed(problem, nominal)
        careful, t_careful = timed(problem, replace(nominal, mu_init=careful_mu(problem)))
        total_plain, total_careful, count = total_plain + t_plain, total_careful + t_careful, count + 1
        verdict = ""
        if careful.cost > plain.cost * (1 + SAME):
            verdict, worse = "worse", worse + 1
        elif careful.cost < plain.cost * (1 - SAME):
            verdict, better = f"better ({careful.cost / plain.cost - 1:+.1%})", better + 1
        print(
            f"| {label} | {plain.cost:.6g} | {plain.iterations} | {1e3 * t_plain:.1f} | {careful.cost:.6g} | "
            f"{careful.iterations} | {1e3 * t_careful:.1f} | {verdict} |",
            flush=True,
        )
    print(
        f"\n{count} cases: careful better in {better}, worse in {worse}; "
        f"total {total_plain:.2f} s plain, {total_careful:.2f} s careful"
    )


if __name__ == "__main__":
    main()
