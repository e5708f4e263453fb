"""uPlot charts of a solution against time (s): position and heading error, v and omega (with
what the robot can run at the plant's limits when they are on: the limits times the mismatch scales), the
cost by term, and iLQR's cost after each accepted step.

Every series is finite (uPlot's scales turn NaN on a NaN): the applied controls `(N-1,)` are
held over the last knot, a pinned baseline is interpolated onto the solution's time grid (held
at its ends), and the playback time is the edge of an "elapsed" shading on a fixed 0-1 scale of
its own instead of a NaN-padded marker. Series are decimated to `MAX_PLOT_POINTS` samples (the
endpoints kept); the handles are updated in place, and only the charts whose data changed are sent.
"""

from __future__ import annotations

import numpy as np
import viser

from solvers import ControllerResult, wrap_angle

from .controllers import BY_KEY
from .metrics import plural
from .results import cost_terms
from .scene import COLORS, draw_indices, hex_color, lighten
from .session import Solution, plant_spec

MAX_PLOT_POINTS = 1000  # per series: every playback mark re-sends a chart's arrays
LIMIT_COLOR = "#d62728"
_SCALES = {"x": {"time": False}, "elapsed": {"range": [0.0, 1.0]}}
_ELAPSED = {
    "label": "elapsed",
    "scale": "elapsed",
    "stroke": "rgba(0,0,0,0)",
    "width": 0,
    "fill": "rgba(60,60,60,0.10)",
    "points": {"show": False},
}
_TERMS = (("state", "state error", None), ("control", "control", [6, 3]), ("terminal", "terminal", [2, 3]))


def _series(label: str, color: str, width: float = 2.0, dash: list[int] | None = None) -> dict:
    s: dict = {"label": label, "stroke": color, "width": width, "points": {"show": False}}
    if dash:
        s["dash"] = dash
    return s


def _axes(y_label: str, x_label: str = "t [s]") -> tuple[dict, dict]:
    return ({"label": x_label}, {"label": y_label, "size": 60})


# chart key -> (title, y axis label); every one is against t [s]
TIME_CHARTS = {
    "position_error": ("Position error", "distance to the reference [m]"),
    "heading_error": ("Heading error", "heading error [rad]"),
    "v": ("Applied v", "v [m/s]"),
    "omega": ("Applied omega", "omega [rad/s]"),
    "cost_terms": ("Cost J by term, cumulative", "cumulative J [-]"),
}


def _held(U: np.ndarray) -> np.ndarray:
    """Controls `(N-1, m)` -> `(N, m)`, the last one held over the last knot."""
    return np.vstack([U, U[-1:]])


def controller_curves(problem, result: ControllerResult) -> dict[str, np.ndarray]:
    """The `(N,)` curves of one closed loop: position error (m), heading error (rad, wrapped),
    applied v and omega (held over the last knot), and the cumulative cost of each term."""
    X, U = result.states, _held(result.controls)
    r = problem.r
    curves = {
        "position_error": np.hypot(X[:, 0] - r[:, 0], X[:, 1] - r[:, 1]),
        "heading_error": wrap_angle(X[:, 2] - r[:, 2]),
        "v": U[:, 0],
        "omega": U[:, 1],
    }
    for term, values in cost_terms(problem, result.states, result.controls).items():
        curves[f"cost_{term}"] = np.cumsum(values)
    return curves


def _on_grid(t: np.ndarray, t_source: np.ndarray, y: np.ndarray) -> np.ndarray:
    """`y` sampled at `t_source` (s) interpolated at `t` (held constant beyond its ends)."""
    return np.interp(t, t_source, y)


def chart_data(solution: Solution, baseline: Solution | None) -> dict[str, tuple[list[dict], list[np.ndarray]]]:
    """Per time chart the series configs and the `(N,)` y arrays (before decimation, without
    the time axis and the elapsed shading): the reference (v, omega), each controller, the
    baseline's controllers (dashed, pale) and what the robot can run at the limits (v, omega, when on)."""
    problem = solution.scenario.problem
    N, dt = problem.N, problem.dt
    t = np.arange(N) * dt
    out: dict[str, tuple[list[dict], list[np.ndarray]]] = {key: ([], []) for key in TIME_CHARTS}

    def add(chart: str, config: dict, y: np.ndarray) -> None:
        out[chart][0].append(config)
        out[chart][1].append(np.asarray(y, dtype=float))

    ur = _held(problem.ur)
    add("v", _series("reference", hex_color(COLORS["reference"]), 1.5, [6, 4]), ur[:, 0])
    add("omega", _series("reference", hex_color(COLORS["reference"]), 1.5, [6, 4]), ur[:, 1])
    for key, result in solution.controllers().items():
        if result is None:
            continue
        view, curves = BY_KEY[key], controller_curves(problem, result)
        color = hex_color(view.color)
        for chart in ("position_error", "heading_error", "v", "omega"):
            add(chart, _series(view.label, color), curves[chart])
        for term, name, dash in _TERMS:
            add("cost_terms", _series(f"{view.label} {name}", color, 2.0, dash), curves[f"cost_{term}"])
    if baseline is not None:
        bp = baseline.scenario.problem
        tb = np.arange(bp.N) * bp.dt
        for key, result in baseline.controllers().items():
            if result is None:
                continue
            view, curves = BY_KEY[key], controller_curves(bp, result)
            color = hex_color(lighten(view.color, 0.4))
            for chart in ("position_error", "heading_error", "v", "omega"):
                add(chart, _series(f"{view.label} pinned", color, 1.5, [3, 3]), _on_grid(t, tb, curves[chart]))
    spec = plant_spec(solution.scenario.config)
    if np.isfinite(spec.limits).all():  # what the robot can run: the limits times the mismatch scales
        for chart, unit, reach, scale in zip(("v", "omega"), ("m/s", "rad/s"), spec.reach, spec.mismatch, strict=True):
            text = f"limit {reach:.4g} {unit}" + ("" if scale == 1.0 else f" (× {chart}_scale {scale:g})")
            add(chart, _series(f"+{text}", LIMIT_COLOR, 1.0, [2, 2]), np.full(N, reach))
            add(chart, _series(f"-{text}", LIMIT_COLOR, 1.0, [2, 2]), np.full(N, -reach))
    return out


CHART_PADDING = (14, 24, 0, 0)  # [top, right, bottom, left] px: room for the top tick label (viser's default top is 0)
ITERATION_TICKS = [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000]  # the cost chart's x tick steps


def kept_path_history(ilqr: ControllerResult) -> tuple[tuple[float, ...], str]:
    """iLQR's cost after each accepted step on the way to the plan (the start's first; an iteration whose
    step was rejected leaves J as it was and is not drawn), and its legend:
    the kept start's run, and with `init: best` on a long horizon first that start's run on the
    transient window (its J: the window's knots plus the DARE cost-to-go at its end, which stands
    for the rest), then the whole horizon's iterations (from the window's plan continued: its start
    is the window's end, up to that estimate, so it is not drawn twice)."""
    facts = ilqr.stats.ilqr
    if facts is None:
        return tuple(ilqr.cost_history), "iLQR cost J"
    others = sum(s.iterations for s in facts.starts if s.start != facts.init)
    besides = f"; the other start ran {others}" if others else ""
    window = facts.window_run()
    if window is None:
        return tuple(ilqr.cost_history), f"iLQR cost J ({facts.init} start{besides})"
    whole = facts.starts[-1]
    label = (
        f"iLQR J, {facts.init} start: {plural(window.iterations, 'iteration')} on knots 0-{window.knots - 1}, "
        f"then {whole.iterations} on all {whole.knots}{besides}"
    )
    return window.cost_history + tuple(ilqr.cost_history[1:]), label


def elapsed(t: np.ndarray, k_time: float) -> np.ndarray:
    """1 where `t <= k_time`, else 0: the shading whose edge marks the playback time."""
    return (t <= k_time + 1e-9).astype(float)


class Plots:
    """The charts, built in the caller's GUI container; `show()` a solution, `mark(k)` the
    playback knot. Use `data(key)` to read a chart's current arrays (time axis first)."""

    def __init__(self, gui: viser.GuiApi):
        placeholder = (np.array([0.0, 1.0]), np.zeros(2), np.zeros(2))
        self.charts: dict[str, viser.GuiUplotHandle] = {}
        for key, (title, y_label) in TIME_CHARTS.items():
            self.charts[key] = gui.add_uplot(
                placeholder,
                ({"label": "t [s]"}, _series("-", "#999999"), _ELAPSED),
                title=title,
                scales=_SCALES,
                axes=_axes(y_label),
                aspect=1.5,
                padding=CHART_PADDING,
            )
        self.cost = gui.add_uplot(
            placeholder[:2],
            ({"label": "accepted step"}, _series("iLQR cost J", hex_color(COLORS["ilqr"]))),
            title="iLQR cost J per accepted step",
            scales={"x": {"time": False}, "y": {"distr": 3}},
            # whole iterations on x (uPlot's `incrs`: the tick steps it may take); room for "100,000" on y
            axes=({"label": "accepted step", "incrs": ITERATION_TICKS}, {"label": "J [-]", "size": 72}),
            aspect=1.5,
            padding=CHART_PADDING,
        )
        # the server's (or client's) atomic(): a chart's new series and data arrive together
        self._atomic = gui._owner.atomic  # viser 1.1: the GuiApi's owner
        self._t = np.array([0.0, 1.0])  # the decimated time axis, s
        self._dt = 1.0
        self._ys: dict[str, list[np.ndarray]] = {}  # decimated y arrays per time chart

    def show(self, solution: Solution, baseline: Solution | None, k: int) -> None:
        """Draw `solution` (and the pinned `baseline`, overlaid) with the playback at knot `k`."""
        problem = solution.scenario.problem
        keep = draw_indices(problem.N, MAX_PLOT_POINTS)
        self._t, self._dt = keep * problem.dt, problem.dt
        data = chart_data(solution, baseline)
        steps, label = kept_path_history(solution.ilqr)
        history = np.asarray(steps, dtype=float)
        if len(history) < 2:
            history = np.full(2, history[0] if len(history) else solution.ilqr.cost)
        log = bool(np.all(history > 0)) and history.max() > 10 * history.min()  # log scale over a decade
        now = elapsed(self._t, k * problem.dt)
        with self._atomic():
            self._ys = {}
            for key, (configs, ys) in data.items():
                chart = self.charts[key]
                series = ({"label": "t [s]"}, *configs, _ELAPSED)
                if tuple(chart.series) != series:
                    chart.series = series
                self._ys[key] = [y[keep] for y in ys]
                chart.data = (self._t, *self._ys[key], now)
            scales = {"x": {"time": False}, "y": {"distr": 3 if log else 1}}
            if self.cost.scales != scales:
                self.cost.scales = scales
            series = ({"label": "accepted step"}, _series(label, hex_color(COLORS["ilqr"])))
            if tuple(self.cost.series) != series:
                self.cost.series = series
            self.cost.data = (np.arange(len(history), dtype=float), history)

    def mark(self, k: int) -> None:
        """Move the playback edge to knot `k` on every time chart (sends only charts that changed)."""
        if not self._ys:
            return
        now = elapsed(self._t, k * self._dt)
        with self._atomic():
            for key, ys in self._ys.items():
                chart = self.charts[key]
                if not np.array_equal(chart.data[-1], now):
                    chart.data = (self._t, *ys, now)

    def data(self, key: str) -> tuple[np.ndarray, ...]:
        """Current data of a chart (time axis first; `"cost"` is iLQR's cost after each accepted step)."""
        return tuple(self.charts[key].data) if key in self.charts else tuple(self.cost.data)

    def labels(self, key: str) -> list[str]:
        """The series labels of a chart (after the x axis)."""
        chart = self.charts.get(key, self.cost)
        return [s["label"] for s in chart.series[1:]]
