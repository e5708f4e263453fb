"""uPlot charts of a solution: errors, controls and the iLQR convergence, against time in s.

Each chart has a "now" series, NaN except at the playback knot, that marks the current time.
Long horizons are decimated to at most `MAX_POINTS` samples per series.
"""

from __future__ import annotations

import numpy as np
import viser

from solvers import ControllerResult, wrap_angle

from .scene import COLORS, hex_color

MAX_POINTS = 600
_HEX = {name: hex_color(rgb) for name, rgb in COLORS.items()}


def _series(label: str, color: str, dash: bool = False) -> dict:
    s = {"label": label, "stroke": color, "width": 2}
    if dash:
        s["dash"] = [6, 4]
    return s


_NOW = {"label": "now", "stroke": "#222222", "width": 0, "points": {"show": True, "size": 8, "fill": "#222222"}}
_TIME = {"label": "t [s]"}
_SCALES = {"x": {"time": False}}


def _lines(with_reference: bool) -> tuple[dict, ...]:
    reference = (_series("reference", _HEX["reference"], dash=True),) if with_reference else ()
    return (*reference, _series("LQR", _HEX["lqr"]), _series("iLQR", _HEX["ilqr"]), _NOW)


# chart key -> (title, the series after the time axis)
CHARTS = {
    "position_error": ("Position error [m]", _lines(False)),
    "heading_error": ("Heading error [rad]", _lines(False)),
    "v": ("v [m/s]", _lines(True)),
    "omega": ("omega [rad/s]", _lines(True)),
}


def chart_series(
    reference: np.ndarray,
    reference_controls: np.ndarray,
    lqr: ControllerResult | None,
    ilqr: ControllerResult,
    dt: float,
) -> dict[str, list[np.ndarray]]:
    """The y arrays `(N,)` of every chart (without the time axis and the "now" marker).

    Controls `(N-1,)` are padded with NaN at the last knot; a missing LQR is all NaN.
    """
    N = len(reference)

    def position_error(X):
        return np.hypot(X[:, 0] - reference[:, 0], X[:, 1] - reference[:, 1])

    def heading_error(X):
        return wrap_angle(X[:, 2] - reference[:, 2])

    def control(U, i):
        return np.append(U[:, i], np.nan)

    nan = np.full(N, np.nan)
    lqr_states = lqr.states if lqr is not None else None
    return {
        "position_error": [position_error(lqr_states) if lqr else nan, position_error(ilqr.states)],
        "heading_error": [heading_error(lqr_states) if lqr else nan, heading_error(ilqr.states)],
        "v": [control(reference_controls, 0), control(lqr.controls, 0) if lqr else nan, control(ilqr.controls, 0)],
        "omega": [control(reference_controls, 1), control(lqr.controls, 1) if lqr else nan, control(ilqr.controls, 1)],
    }


class Plots:
    """The charts in the GUI; `show()` a solution, `mark(k)` the playback knot."""

    def __init__(self, gui: viser.GuiApi):
        empty = (np.zeros(2), np.zeros(2))
        self.charts = {}
        for key, (title, series) in CHARTS.items():
            self.charts[key] = gui.add_uplot(
                (np.zeros(2),) * (len(series) + 1), (_TIME, *series), title=title, scales=_SCALES, aspect=1.6
            )
        self.cost = gui.add_uplot(
            empty,
            ({"label": "iteration"}, _series("iLQR cost J", _HEX["ilqr"])),
            title="iLQR cost per iteration",
            scales={"x": {"time": False}, "y": {"distr": 3}},
            aspect=1.6,
        )
        self._time = np.zeros(2)
        self._ys: dict[str, list[np.ndarray]] = {}
        self._stride = 1

    def show(self, series: dict[str, list[np.ndarray]], dt: float, cost_history: list[float], k: int) -> None:
        N = len(next(iter(series.values()))[0])
        self._stride = int(np.ceil(N / MAX_POINTS))
        self._time = (np.arange(N) * dt)[:: self._stride]
        self._ys = {key: [y[:: self._stride] for y in ys] for key, ys in series.items()}
        history = np.asarray(cost_history, dtype=float)
        self.cost.data = (np.arange(len(history), dtype=float), history)
        self.mark(k)

    def mark(self, k: int) -> None:
        """Mark knot `k` (the playback time) on every time chart."""
        if not self._ys:
            return
        i = min(k // self._stride, len(self._time) - 1)
        for key, ys in self._ys.items():
            now = np.full(len(self._time), np.nan)
            now[i] = ys[-1][i] if np.isfinite(ys[-1][i]) else ys[-2][i]
            self.charts[key].data = (self._time, *ys, now)

    def data(self, key: str) -> tuple[np.ndarray, ...]:
        """Current data of a chart (time axis first)."""
        return tuple(self.charts[key].data) if key in self.charts else tuple(self.cost.data)
