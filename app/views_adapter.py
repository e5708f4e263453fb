"""Thin adapters from the views API agreed for issue 11 to main's scene / plots / report code.

TEMPORARY: the views helper's `app/scene.py`, `app/plots.py` and `app/results.py` provide these
entry points; at merge the dashboard imports theirs and this module goes away.
"""

from __future__ import annotations

import csv
import io

import numpy as np
import viser

from .controllers import BY_KEY, CONTROLLERS, REFERENCE_COLOR
from .plots import Plots as _Plots
from .plots import chart_series
from .report import comparison_rows, header_row
from .scene import TrackScene as _TrackScene
from .scene import hex_color, polyline_segments
from .session import Solution


class TrackScene(_TrackScene):
    """`show(solution, baseline, iterates)`, `set_time`, `show_bundles`, `frame_path`, `set_iterates_visible`."""

    def __init__(self, server: viser.ViserServer):
        super().__init__(server)
        empty = np.zeros((1, 2, 3), np.float32)
        self.baseline = server.scene.add_line_segments(
            "/baseline/rollout", empty, (150, 150, 150), thickness=2.0, thickness_units="screen", visible=False
        )

    def show(self, solution: Solution, baseline: Solution | None, iterates: list[np.ndarray]) -> None:  # type: ignore[override]
        problem = solution.scenario.problem
        super().show(problem.r, solution.controllers(), iterates, problem.dt)
        self.baseline.visible = baseline is not None
        if baseline is not None:
            self.baseline.points = polyline_segments(baseline.ilqr.states[:, :2], 0.001)

    def frame_path(self, client: viser.ClientHandle | None = None) -> None:
        """Point the cameras at the middle of the path (the panels now sit on both sides)."""
        if self._reference is None:
            return
        xy = self._reference[:, :2]
        center = (xy.min(axis=0) + xy.max(axis=0)) / 2
        extent = float(max(xy.max(axis=0) - xy.min(axis=0)) + 1.0)
        for c in [client] if client is not None else list(self.server.get_clients().values()):
            c.camera.position = (float(center[0]), float(center[1] - 1.1 * extent), 1.1 * extent)
            c.camera.look_at = (float(center[0]), float(center[1]), 0.0)
            c.camera.up_direction = (0.0, 0.0, 1.0)

    def set_iterates_visible(self, flag: bool) -> None:
        self.iterates.visible = flag


class Plots(_Plots):
    """`show(solution, baseline, k)` and `mark(k)`."""

    def show(self, solution: Solution, baseline: Solution | None, k: int) -> None:  # type: ignore[override]
        p = solution.scenario.problem
        series = chart_series(p.r, p.ur, solution.lqr, solution.ilqr, p.dt)
        super().show(series, p.dt, solution.ilqr.cost_history, k)


def legend_html() -> str:
    items = [("reference", REFERENCE_COLOR), *((c.label, c.color) for c in CONTROLLERS)]
    items.append(("pinned baseline", (150, 150, 150)))
    return " ".join(f'<span style="color:{hex_color(rgb)};font-weight:bold">━━</span> {label}' for label, rgb in items)


def results_markdown(solution: Solution, baseline: Solution | None) -> str:
    """The side-by-side table; with a baseline, a Δ column (iLQR now - iLQR pinned, and %)."""
    header = list(header_row(solution))
    rows = [list(r) for r in comparison_rows(solution)]
    if baseline is not None:
        header.insert(-1, "iLQR vs pin")
        now, pinned = solution.results()["ilqr"], baseline.results()["ilqr"]
        from .report import TABLE_ROWS

        for row, (_, key, _, _) in zip(rows, TABLE_ROWS, strict=True):
            a, b = now.get(key), pinned.get(key)
            cell = "-"
            if isinstance(a, float) and isinstance(b, float) and key != "solve_time_s":
                pct = f" {100 * (a - b) / abs(b):+.1f}%" if b else ""
                cell = f"{a - b:+.4g}{pct}"
            row.insert(-1, cell)
    lines = ["| " + " | ".join(header) + " |", "|---|" + "---:|" * (len(header) - 2) + ":---:|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def monte_carlo_markdown(summary: dict, runs: int, seeds: tuple[int, int], baseline_summary=None) -> str:
    names = list(summary)
    lines = [
        f"{runs} runs, seeds {seeds[0]}..{seeds[1]}",
        "",
        "| | " + " | ".join(f"{BY_KEY[n].label} mean / p95 / worst" for n in names) + " |",
        "|---|" + "---:|" * len(names),
    ]
    for key in ("cost", "rms_position_error", "final_position_error", "rms_heading_error"):
        cells = [" / ".join(f"{summary[n][key][s]:.4g}" for s in ("mean", "p95", "worst")) for n in names]
        lines.append(f"| {key} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def trajectories_csv(solution: Solution, baseline: Solution | None) -> bytes:
    """Columns t, reference x/y/theta, then x/y/theta/v/omega per controller (and the baseline's iLQR)."""
    p = solution.scenario.problem
    columns = {"t_s": np.arange(p.N) * p.dt, "ref_x_m": p.r[:, 0], "ref_y_m": p.r[:, 1], "ref_theta_rad": p.r[:, 2]}
    runs = [(k, r) for k, r in solution.controllers().items() if r is not None]
    if baseline is not None:
        runs.append(("pinned_ilqr", baseline.ilqr))
    for name, r in runs:
        if len(r.states) != p.N:
            continue
        columns[f"{name}_x_m"], columns[f"{name}_y_m"] = r.states[:, 0], r.states[:, 1]
        columns[f"{name}_theta_rad"] = r.states[:, 2]
        columns[f"{name}_v_mps"] = np.append(r.controls[:, 0], np.nan)
        columns[f"{name}_omega_radps"] = np.append(r.controls[:, 1], np.nan)
    out = io.StringIO()
    writer = csv.writer(out)
    writer.writerow(columns)
    for row in zip(*columns.values(), strict=True):
        writer.writerow([f"{v:.9g}" for v in row])
    return out.getvalue().encode()
