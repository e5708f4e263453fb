"""The dashboard's Auto-tune tab: search the weights with `app.tune.run_tuning` in the background.

Choose the objective (one metric, or two for a Pareto front), its statistic over the K seeds,
the controller, an optional constraint and the budget; Run shows progress and the objective per
trial with the best so far (two objectives: every trial in the objectives' plane with the
Pareto front; no chart before the first trial), Cancel keeps the best found; without the
`tune` extra Run is disabled and the tab says how to install it; what `app.tune.check_tuning`
refuses (a noise-free plant, MPC with `mpc.enabled` off) Run says at once in the status, running
nothing; the table gives the training and held-out values of the starting and the tuned weights.
Clicking a point of either chart previews that trial (its objectives and weights; the dropdown
picks among the best ones too); Apply puts the previewed trial's weights on the sliders as one
undoable change.

Clicks on a chart: viser 1.1's uPlot charts send no events, so a page script (installed through
an `add_html` element like the settings panel's, `PICK_JS`) finds the uPlot instance viser
registers for the chart, hit-tests the click against the plotted trial points (nearest within
`PICK_RADIUS_PX`) and sends the point's index and values through a hidden text handle; the
server previews the trial only when those values are the ones it plotted at that index.

Tuning runs in this process (one worker thread): the dashboard stays responsive, and
`tracktune tune --jobs / --scheduler` is there for big budgets.
"""

from __future__ import annotations

import json
import logging
import math
import threading
from collections.abc import Callable

import numpy as np
import viser

from .config import Config, ConfigError
from .controllers import BY_KEY
from .metrics import reasons_markdown
from .panel import CheckedSlider, script_html
from .params import Param
from .plots import CHART_PADDING
from .results import metric
from .tune import (
    DEFAULT_RUNS,
    DEFAULT_TRIALS,
    STATS,
    Constraint,
    Trial,
    TuneResult,
    TuneSpec,
    check_tuning,
    default_sampler,
    heldout_name,
    metric_names,
    provenance,
    run_tuning,
    tuned_config,
    tuning_missing,
)

log = logging.getLogger(__name__)
NONE = "(none)"
PICK_RADIUS_PX = 12
# the budget's ranges (the boxes refuse a value outside them, like a setting's)
RUNS = Param("seeds K", "int", DEFAULT_RUNS, "Auto-tune", "closed loops per trial; K more seeds are held out", 2, 50, 1)
TRIALS = Param("trials", "int", DEFAULT_TRIALS, "Auto-tune", "weights tried", 4, 400, 1)
REFUSED = "⚠ Auto-tune not run: "  # how a refusal of the settings begins (`refusal_markdown`)

PICK_JS = """
(function () {
  var CHARTS = %(charts)s, CHANNEL = %(channel)s, RADIUS = %(radius)s;
  if (window.__ttPick) { window.__ttPick.charts = CHARTS; window.__ttPick.channel = CHANNEL; return; }
  var st = window.__ttPick = { charts: CHARTS, channel: CHANNEL, n: 0 };
  window.addEventListener('click', function (ev) {
    var reg = (window.__viserTestpoints || {}).uplots || {};
    st.charts.forEach(function (id) {
      var u = reg[id] && reg[id].chart;
      if (!u || !u.over || !u.over.contains(ev.target)) return;
      var r = u.over.getBoundingClientRect(), px = ev.clientX - r.left, py = ev.clientY - r.top;
      var xs = u.data[0], ys = u.data[1], best = -1, bestD = RADIUS * RADIUS;
      for (var i = 0; i < xs.length; i++) {
        var dx = u.valToPos(xs[i], 'x') - px, dy = u.valToPos(ys[i], u.series[1].scale || 'y') - py;
        if (dx * dx + dy * dy <= bestD) { bestD = dx * dx + dy * dy; best = i; }
      }
      var m = window.__viserMutable;
      if (best < 0 || !m || !m.sendMessage) return;
      st.n += 1;
      m.sendMessage({ type: 'GuiUpdateMessage', uuid: st.channel, updates: { value: JSON.stringify(
        { chart: id, index: best, x: xs[best], y: ys[best], n: st.n }) } });
    });
  }, true);
})();
"""


class TunePanel:
    """The Auto-tune controls, built inside the caller's GUI container. `config()` gives the
    dashboard's current config; `apply(config, what, provenance)` applies a tuned one (undoable)
    with what the tuning was (`app.tune.provenance`). `missing` says why tuning cannot run in this
    install (`tuning_missing`: then Run is disabled and the tab says so up front), or None."""

    def __init__(
        self,
        gui: viser.GuiApi,
        config: Callable[[], Config],
        apply: Callable[[Config, str, dict], None],
    ):
        self._config, self._apply = config, apply
        self.missing = tuning_missing()
        self._lock = threading.Lock()
        self._cancel = threading.Event()
        self._thread: threading.Thread | None = None
        self.result: TuneResult | None = None
        metrics = metric_names(config())
        gui.add_markdown(
            "Search the **Q and R weights** of the current model for the closed loop on the current plant "
            "(set its noise, delay and limits in the Plant tab): K seeds train, K more are held out."
        )
        self.objective = gui.add_dropdown("objective", metrics, initial_value="rms_position_error")
        self.objective2 = gui.add_dropdown(
            "2nd objective", (NONE, *metrics), initial_value=NONE, hint="a second metric gives a Pareto front"
        )
        self.stat = gui.add_dropdown("statistic over seeds", STATS, initial_value="mean")
        self.controller = gui.add_dropdown(
            "controller", tuple(BY_KEY[k].label for k in ("ilqr", "lqr", "mpc")), initial_value="iLQR"
        )
        self.constraint = gui.add_dropdown("constraint on", (NONE, *metrics), initial_value=NONE)
        self.bound = gui.add_number("constraint: at most", 1.0, hint="the constrained metric's statistic <= this")
        self.runs = CheckedSlider(gui, RUNS)
        self.trials = CheckedSlider(gui, TRIALS)
        self.run = gui.add_button("Run auto-tune", icon=viser.Icon.PLAYER_PLAY, disabled=self.missing is not None)
        self.cancel = gui.add_button("Cancel auto-tune", icon=viser.Icon.X, visible=False)
        self.progress = gui.add_progress_bar(0.0, visible=False)
        self.status = gui.add_markdown("" if self.missing is None else f"⚠ Auto-tune {self.missing}")
        # the charts show from the first trial on (before it there is nothing to draw, not a line at 0)
        self.chart = _trials_chart(gui, "objective per trial", ("trial", "objective"), "best so far")
        self.front_chart = _trials_chart(
            gui, "trials and Pareto front", ("1st objective", "2nd objective"), "Pareto front"
        )
        # the trials plotted at each index of each chart's data (what a click on a point means)
        self._plotted: dict[str, tuple[list, tuple[np.ndarray, ...]]] = {}
        self._objectives = 1  # of the running or last tuning
        self.pick_channel = gui.add_text("chart pick channel", "", visible=False)
        charts = json.dumps([self.chart._impl.uuid, self.front_chart._impl.uuid])
        js = PICK_JS % {"charts": charts, "channel": json.dumps(self.pick_channel._impl.uuid), "radius": PICK_RADIUS_PX}
        self.pick_script = gui.add_html(script_html(js))
        self.table = gui.add_markdown("")
        self.pick = gui.add_dropdown("trial to apply", (NONE,), initial_value=NONE)
        self.preview = gui.add_markdown("")
        self.apply = gui.add_button("Apply tuned weights", icon=viser.Icon.CHECK, disabled=True)
        self.run.on_click(lambda _: self.start())
        self.cancel.on_click(lambda _: self._cancel.set())
        self.pick.on_update(lambda _: self._show_pick())
        self.pick_channel.on_update(lambda event: self.on_chart_click(event.target.value))
        self.apply.on_click(lambda _: self._apply_pick())

    # ---- running -----------------------------------------------------------------------------

    def spec(self) -> TuneSpec:
        """The search the controls describe."""
        objectives = (self.objective.value,) + (() if self.objective2.value == NONE else (self.objective2.value,))
        controller = next(k for k in ("ilqr", "lqr", "mpc") if BY_KEY[k].label == self.controller.value)
        constraints = (
            () if self.constraint.value == NONE else (Constraint(self.constraint.value, float(self.bound.value)),)
        )
        return TuneSpec(
            objectives=objectives,
            stat=self.stat.value,
            controller=controller,
            constraints=constraints,
            runs=int(self.runs.value),
            trials=int(self.trials.value),
            sampler=default_sampler(len(objectives)),
        )

    def settings_changed(self) -> None:
        """The settings changed: a refusal of the previous ones ("not run: the plant is noise-free") no
        longer holds and goes; Run checks the new ones."""
        with self._lock:
            if self.status.content.startswith(REFUSED):
                self.status.content = ""

    def start(self) -> None:
        """Start a tuning of the current config in the background (one at a time). What
        `check_tuning` refuses (a noise-free plant, MPC off, a sampler's package missing) is
        said in the status at once and nothing runs; the last results stay."""
        with self._lock:
            if self.missing is not None or (self._thread is not None and self._thread.is_alive()):
                return
            config, spec = self._config(), self.spec()
            try:
                check_tuning(config, spec)
            except ConfigError as exc:
                self.status.content = refusal_markdown(exc)
                return
            self._cancel = threading.Event()
            self.result = None
            self.apply.disabled = True
            self.run.disabled, self.cancel.visible, self.progress.visible = True, True, True
            self.progress.value = 0.0
            self.chart.visible = self.front_chart.visible = False  # until this run's first trial
            if len(spec.objectives) == 2:  # the axes name the two metrics (their keys: the titles do not fit)
                first, second = spec.objectives
                self.front_chart.axes = ({"label": first}, {"label": second, "size": 60})
                self.front_chart.series = ({"label": first}, *self.front_chart.series[1:])
            self._plotted, self._objectives = {}, len(spec.objectives)
            self.preview.content = self.table.content = ""  # the previous run's results are not this run's
            self.pick.options, self.pick.value = (NONE,), NONE
            self.status.content = f"*tuning {len(spec.objectives)} objective(s), {spec.trials} trials…*"
            self._thread = threading.Thread(
                target=self._run, args=(config, spec, self._cancel), name="tracktune-tune", daemon=True
            )
            self._thread.start()

    def _run(self, config: Config, spec: TuneSpec, cancel: threading.Event) -> None:
        try:
            result = run_tuning(config, spec, None, self._on_progress, cancel)
        except ConfigError as exc:
            self._finish(None, refusal_markdown(exc))
            return
        except Exception as exc:  # never take the dashboard down
            log.exception("auto-tune failed")
            self._finish(None, f"⚠ Auto-tune failed: {exc}")
            return
        self._finish(result, None)

    def _on_progress(self, done: int, total: int, best, trials) -> None:
        self.progress.value = 100.0 * done / max(total, 1)
        self._plot(trials, self._objectives)
        note = f", best {best.values[0]:.5g} (trial {best.number})" if best is not None and best.values else ""
        self.status.content = f"*trial {done} of {total}{note}*"

    def _plot(self, trials: list[Trial], objectives: int) -> None:
        """One objective: objective (N,) per trial number with the best so far. Two: every trial
        at (1st, 2nd objective), sorted by the 1st, with the front as the lowest 2nd objective
        reached at a 1st objective up to x. Failed or infeasible trials are not plotted."""
        shown = [t for t in trials if t.values and t.feasible]
        if not shown:
            return
        if objectives == 1:
            chart, values = self.chart, np.array([t.values[0] for t in shown], dtype=float)
            data = (np.array([t.number for t in shown], dtype=float), values, np.minimum.accumulate(values))
        else:
            chart, shown = self.front_chart, sorted(shown, key=lambda t: (t.values[0], t.values[1]))
            second = np.array([t.values[1] for t in shown], dtype=float)
            data = (np.array([t.values[0] for t in shown], dtype=float), second, front_line(second))
        self._plotted[chart._impl.uuid] = (shown, data)
        chart.data = data
        chart.visible = True

    def on_chart_click(self, payload: str) -> None:
        """A click on a chart's point, from the page script: `{"chart": uuid, "index": i, "x": .., "y": ..}`.
        Previews that trial when the run is over and (x, y) is what the chart shows at i."""
        try:
            message = json.loads(payload)
            shown, data = self._plotted[message["chart"]]
            i, x, y = int(message["index"]), float(message["x"]), float(message["y"])
        except (ValueError, KeyError, TypeError):
            return
        if self.result is None or not 0 <= i < len(shown) or (data[0][i], data[1][i]) != (x, y):
            return  # a run in progress, or a click on data the chart no longer shows
        self.select(shown[i].number)

    def select(self, number: int) -> None:
        """Preview trial `number` of the finished run and make it the one Apply applies."""
        result = self.result
        if result is None or not any(t.number == number for t in result.trials if t.feasible):
            return
        option = f"trial {number}"
        if option not in self.pick.options:
            self.pick.options = (*(f"trial {t.number}" for t in result.best), option)
        self.pick.value = option
        self._show_pick()

    def _finish(self, result: TuneResult | None, error: str | None) -> None:
        with self._lock:
            self.result = result
            self.run.disabled, self.cancel.visible, self.progress.visible = False, False, False
            if result is None:
                self.status.content = error or ""
                self.table.content = ""
                return
            done = "cancelled, kept the best so far" if result.cancelled else "done"
            self.status.content = (
                f"**Auto-tune {done}**: {len(result.trials)} trials with {result.sampler}, "
                f"{result.spec.stat} over seeds {result.train_seeds.start}..{result.train_seeds.stop - 1} "
                f"(held out {result.heldout_seeds.start}..{result.heldout_seeds.stop - 1})"
            )
            self.table.content = result_markdown(result)
            self._plot(result.trials, len(result.spec.objectives))
            options = tuple(f"trial {t.number}" for t in result.best) or (NONE,)
            self.pick.options = options
            self.pick.value = options[0]
            self._show_pick()
            self.apply.disabled = not result.best

    def wait(self, timeout: float = 600.0) -> bool:
        """Block until the running tuning ended (tests)."""
        thread = self._thread
        if thread is not None:
            thread.join(timeout)
        return thread is None or not thread.is_alive()

    def close(self) -> None:
        self._cancel.set()
        self.wait(30.0)

    # ---- applying ----------------------------------------------------------------------------

    def _picked(self) -> Trial | None:
        result = self.result
        if result is None or not self.pick.value.startswith("trial "):
            return None
        number = int(self.pick.value.split()[1])
        return next((t for t in result.trials if t.number == number and t.feasible), None)

    def _show_pick(self) -> None:
        trial, result = self._picked(), self.result
        if trial is None or result is None:
            self.preview.content = ""
            return
        self.preview.content = preview_markdown(result, trial)

    def _apply_pick(self) -> None:
        trial, result = self._picked(), self.result
        if trial is None or result is None:
            return
        what = {**provenance(result, trial), "tool": "tracktune dashboard (Auto-tune)"}
        self._apply(tuned_config(result, trial), f"auto-tune: applied trial {trial.number}", what)


def _trials_chart(gui: viser.GuiApi, title: str, axes: tuple[str, str], line: str):
    """A chart of trials as points (series 1, what a click picks) and a line (series 2), hidden
    until it has a trial to show."""
    return gui.add_uplot(  # finite placeholder data: uPlot draws nothing for a NaN scale
        (np.array([0.0, 1.0]), np.zeros(2), np.zeros(2)),
        (
            {"label": axes[0]},
            {"label": "trial", "stroke": "#999999", "width": 0, "points": {"show": True, "size": 6}},
            {"label": line, "stroke": "#e6550d", "width": 2, "points": {"show": False}},
        ),
        title=f"{title} (click a point to preview it)",
        scales={"x": {"time": False}},
        axes=({"label": axes[0]}, {"label": axes[1], "size": 60}),
        aspect=1.4,
        padding=CHART_PADDING,
        legend={"live": False},  # the series' names only: no "x: --" entry (a click previews a trial)
        visible=False,
    )


def front_line(second: np.ndarray) -> np.ndarray:
    """The Pareto front's line over trials sorted by the 1st objective, `second`: (n,) their 2nd
    objective: the lowest 2nd objective reached so far, ending at the front's last point (the
    lowest 2nd objective): NaN after it, which the chart does not draw."""
    line = np.minimum.accumulate(second)
    line[int(np.argmin(second)) + 1 :] = np.nan
    return line


def refusal_markdown(exc: ConfigError) -> str:
    """The status of a tuning refused before it ran: each reason with what it names (the tab's
    control for a CLI argument: `controller`, not `--controller`)."""
    return REFUSED + reasons_markdown({key.removeprefix("--"): why for key, why in exc.errors})


def preview_markdown(result: TuneResult, trial: Trial) -> str:
    """What Apply would apply: the trial's objectives (train, and held-out where measured) and weights."""
    spec = result.spec
    front = len(result.best) > 1 and trial in result.best
    where = "the best" if result.best == [trial] else "on the Pareto front" if front else "not the best"
    held = result.heldout.get(heldout_name(result, trial), {})
    lines = [
        f"**Preview: trial {trial.number}** ({where}; *Apply tuned weights* applies it)",
        "",
        "| objective | train | held-out |",
        "|---|---:|---:|",
    ]
    for o, v in zip(spec.objectives, trial.values, strict=True):
        measured = f"{held[o]:.4g}" if o in held else "not measured"
        lines.append(f"| {metric(o).title} {spec.stat} | {v:.4g} | {measured} |")
    weights = ", ".join(f"{k.rsplit('.', 2)[-2]}.{k.rsplit('.', 1)[-1]} = {v:.4g}" for k, v in trial.params.items())
    return "\n".join(lines) + f"\n\n<small>{weights}</small>"


def result_markdown(result: TuneResult) -> str:
    """Training and held-out values of the starting and tuned weights, per objective."""
    spec = result.spec
    start = next((t for t in result.trials if t.number == 0 and t.values), None)
    rows = []
    if start is not None:
        rows.append(("start (current weights)", start.objective_stats(spec), result.heldout.get("start", {})))
    for t in result.best:
        held = result.heldout.get(heldout_name(result, t), {})
        rows.append((f"trial {t.number}", t.objective_stats(spec), held))
    header = ["weights"] + [f"{metric(o).title} {spec.stat}: train / held-out" for o in spec.objectives]
    lines = ["| " + " | ".join(header) + " |", "|---|" + "---:|" * len(spec.objectives)]
    for name, train, held in rows:
        cells = [f"{train.get(o, math.nan):.4g} / {held.get(o, math.nan):.4g}" for o in spec.objectives]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if not result.best:
        lines.append("\nno trial met the constraint")
    return "\n".join(lines)
