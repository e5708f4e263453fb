"""Slider change -> scene update latency of the dashboard, measured on the server.

For each waypoint count: build the dashboard on a local viser server (port 0, no browser),
then move sliders: each in turn up by half (x1.5) and back, `--changes` in all (default: the
x weight only, as in earlier tables); each change waits until the new solution is on the
scene. Latency = time from the change callback to the end of the scene update (server-side
`time.perf_counter` stamps) with the solve of the config (what `tracktune solve` gives); where the
dashboard shows a preview first (iLQR warm-started from the plan on screen, when the last solve
took more than `app.jobs.PREVIEW_AFTER_S`), the "preview" columns give the time to it; "iLQR its" is
every run's iterations (`ILQRStats.all_iterations`: both starts, the transient window's too). Prints
a table; ratios are against the first row.

    python benchmarks/latency.py [--changes 15] [--waypoints 100 500 2000] [--core] [--no-preview]
                                 [--sliders cost.Q.x cost.Q.theta cost.R.v ...] [--set plant.limits.enabled=true]

`--core` runs without the optional numba kernels even when installed (the core install);
`--no-preview` without the previews.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import viser  # noqa: E402

from app.cli import parse_assignments  # noqa: E402
from app.config import Config  # noqa: E402
from app.dashboard import Dashboard  # noqa: E402
from app.jobs import PREVIEW_AFTER_S  # noqa: E402
from app.params import PARAMS  # noqa: E402


def measure(
    waypoints: int,
    changes: int,
    core: bool = False,
    sliders: tuple[str, ...] = ("cost.Q.x",),
    settings: dict | None = None,
    preview_after_s: float | None = PREVIEW_AFTER_S,
) -> dict[str, float]:
    """Latencies (ms) of `changes` slider changes at `waypoints` (from the defaults with `settings`);
    `core`: without the numba kernels (the core install's choice of backends); `preview_after_s`
    as the dashboard's (None: no previews)."""
    from solvers import BackendChoice

    backends = BackendChoice().without("numba") if core else BackendChoice.preloaded()
    with contextlib.redirect_stdout(sys.stderr):  # viser's banner: keep stdout for the table
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        start = time.perf_counter()
        config = Config({**(settings or {}), "path.waypoints": waypoints})
        dash = Dashboard(server, config, backends=backends, preview_after_s=preview_after_s)
        assert dash.wait_idle(600), "first solve did not finish"
        cold = time.perf_counter() - start
        iterations = []
        for i in range(changes):
            published = dash.published
            name = sliders[(i // 2) % len(sliders)]
            up = 1.5 if i % 2 == 0 else 1.0
            dash.controls[name].main.value = PARAMS[name].default * up * (1.0 + 1e-3 * i)  # each value new
            assert dash.wait_idle(600)
            assert dash.published == published + 1, dash.status.content
            iterations.append(dash.solution.ilqr.stats.ilqr.all_iterations)
            print(f"  N={waypoints}: change {i + 1}/{changes}: {1e3 * dash.latencies[-1]:.0f} ms", file=sys.stderr)
        assert dash.published == changes + 1
        latencies = np.array(dash.latencies[1:]) * 1e3
        previews = np.array(dash.preview_latencies) * 1e3
        dash.close()
        return {
            "cold_ms": cold * 1e3,
            "median_ms": float(np.median(latencies)),
            "p95_ms": float(np.percentile(latencies, 95)),
            "iterations": statistics.mean(iterations),
            "previews": len(previews),
            "preview_median_ms": float(np.median(previews)) if len(previews) else float("nan"),
        }
    finally:
        with contextlib.redirect_stdout(sys.stderr):
            server.stop()


def machine_reference_ms() -> float:
    """A fixed numpy workload (best of 20), to tell a slow run from a slow machine: shared
    machines drift by 1.5x and more within an hour."""
    batch = np.eye(7) * 3.0 + np.random.default_rng(0).random((2000, 7, 7))
    times = []
    for _ in range(20):
        start = time.perf_counter()
        np.linalg.inv(batch)
        times.append(time.perf_counter() - start)
    return 1e3 * min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--changes", type=int, default=15)
    parser.add_argument("--waypoints", type=int, nargs="+", default=[100, 500, 2000])
    parser.add_argument("--core", action="store_true", help="numpy only, as with the core install")
    parser.add_argument("--sliders", nargs="+", default=["cost.Q.x"], help="the settings moved, in turn")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="start from these settings")
    parser.add_argument("--no-preview", action="store_true", help="no previews: every change waits for its solve")
    args = parser.parse_args()
    import solvers.fast

    if solvers.fast.AVAILABLE and not args.core:
        solvers.fast.preload()  # as `tracktune serve` does: steady state of a long-running server
    backend = "numba" if solvers.fast.AVAILABLE and not args.core else "numpy (core install: parallel passes)"
    speed_before = machine_reference_ms()
    settings = parse_assignments(args.set)
    preview = None if args.no_preview else PREVIEW_AFTER_S
    rows = [(n, measure(n, args.changes, args.core, tuple(args.sliders), settings, preview)) for n in args.waypoints]
    speed_after = machine_reference_ms()
    base = rows[0][1]["median_ms"]
    print(
        f"\nslider change -> scene updated (server-side), {args.changes} changes of {', '.join(args.sliders)}, "
        f"iLQR backend: {backend}{''.join(f', {item}' for item in args.set)}, "
        f"previews: {'off' if preview is None else f'after solves over {preview:g} s'}\n"
        "machine reference (batched inverse of 2000 7x7 matrices): "
        f"{speed_before:.2f} ms before, {speed_after:.2f} ms after (2.2 ms on this 2-core machine when quiet)"
    )
    ratio = "x N=" + str(rows[0][0])
    print(
        f"{'waypoints':>9}  {'first solve ms':>14}  {'median ms':>9}  {'p95 ms':>8}  {'iLQR its':>8}  {ratio:>8}"
        f"  {'previews':>8}  {'preview median ms':>17}"
    )
    for n, r in rows:
        print(
            f"{n:>9}  {r['cold_ms']:>14.0f}  {r['median_ms']:>9.1f}  {r['p95_ms']:>8.1f}  {r['iterations']:>8.1f}"
            f"  {r['median_ms'] / base:>8.1f}  {r['previews']:>8}  {r['preview_median_ms']:>17.1f}"
        )


if __name__ == "__main__":
    main()
