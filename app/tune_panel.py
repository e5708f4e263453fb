"""The dashboard's Auto-tune tab: search the weights with `app.tune.run_tuning` in the background.

Choose the objective (one metric, or two for a Pareto front), its statistic over the K seeds,
the controller, an optional constraint and the budget; Run shows progress and the objective per
trial with the best so far, Cancel keeps the best found; the table gives the training and
held-out values of the starting and the tuned weights; Apply puts the chosen trial's weights on
the sliders as one undoable change. Tuning runs in this process (one worker thread): the
dashboard stays responsive, and `tracktune tune --jobs / --scheduler` is there for big budgets.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable

import numpy as np
import viser

from .config import Config, ConfigError
from .controllers import BY_KEY
from .results import metric
from .tune import STATS, Constraint, TuneResult, TuneSpec, metric_names, run_tuning, tuned_config

log = logging.getLogger(__name__)
NONE = "(none)"
SAMPLER_FOR = {1: "cmaes", 2: "tpe"}  # CMA-ES for one objective (measured best here); TPE for a front


class TunePanel:
    """The Auto-tune controls, built inside the caller's GUI container. `config()` gives the
    dashboard's current config; `apply(config, what)` applies a tuned one (undoable)."""

    def __init__(
        self,
        gui: viser.GuiApi,
        config: Callable[[], Config],
        apply: Callable[[Config, str], None],
    ):
        self._config, self._apply = config, apply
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
        self.runs = gui.add_slider("seeds K", 2, 50, 1, 6)
        self.trials = gui.add_slider("trials", 4, 400, 1, 24)
        self.run = gui.add_button("Run auto-tune", icon=viser.Icon.PLAYER_PLAY)
        self.cancel = gui.add_button("Cancel auto-tune", icon=viser.Icon.X, visible=False)
        self.progress = gui.add_progress_bar(0.0, visible=False)
        self.status = gui.add_markdown("")
        self.chart = gui.add_uplot(  # finite placeholder data: uPlot draws nothing for a NaN scale
            (np.array([0.0, 1.0]), np.zeros(2), np.zeros(2)),
            (
                {"label": "trial"},
                {"label": "objective", "stroke": "#999999", "width": 0, "points": {"show": True, "size": 6}},
                {"label": "best so far", "stroke": "#e6550d", "width": 2, "points": {"show": False}},
            ),
            title="objective per trial",
            scales={"x": {"time": False}},
            axes=({"label": "trial"}, {"label": "objective", "size": 60}),
            aspect=1.4,
        )
        self.table = gui.add_markdown("")
        self.pick = gui.add_dropdown("trial to apply", (NONE,), initial_value=NONE)
        self.preview = gui.add_markdown("")
        self.apply = gui.add_button("Apply tuned weights", icon=viser.Icon.CHECK, disabled=True)
        self.run.on_click(lambda _: self.start())
        self.cancel.on_click(lambda _: self._cancel.set())
        self.pick.on_update(lambda _: self._show_pick())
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
            sampler=SAMPLER_FOR[len(objectives)],
        )

    def start(self) -> None:
        """Start a tuning of the current config in the background (one at a time)."""
        with self._lock:
            if self._thread is not None and self._thread.is_alive():
                return
            config, spec = self._config(), self.spec()
            self._cancel = threading.Event()
            self.result = None
            self.apply.disabled = True
            self.run.disabled, self.cancel.visible, self.progress.visible = True, True, True
            self.progress.value = 0.0
            noisy = "" if _noisy(config) else " The plant is noise-free: every seed gives the same run."
            self.status.content = f"*tuning {len(spec.objectives)} objective(s), {spec.trials} trials…*{noisy}"
            self._thread = threading.Thread(
                target=self._run, args=(config, spec, self._cancel), name="tracktune-tune", daemon=True
            )
            self._thread.start()

    def _run(self, config: Config, spec: TuneSpec, cancel: threading.Event) -> None:
        try:
            result = run_tuning(config, spec, None, self._on_progress, cancel)
        except ConfigError as exc:
            self._finish(None, "⚠ Not run: " + "; ".join(f"`{k}`: {m}" for k, m in exc.errors))
            return
        except ModuleNotFoundError as exc:
            self._finish(None, f"⚠ Not run: auto-tune needs the `tune` extra (`pip install -e '.[tune]'`): {exc}")
            return
        except Exception as exc:  # never take the dashboard down
            log.exception("auto-tune failed")
            self._finish(None, f"⚠ Auto-tune failed: {exc}")
            return
        self._finish(result, None)

    def _on_progress(self, done: int, total: int, best, trials) -> None:
        self.progress.value = 100.0 * done / max(total, 1)
        shown = [t for t in trials if t.values and t.feasible]  # failed or infeasible trials: not plotted
        if shown:
            values = np.array([t.values[0] for t in shown], dtype=float)
            self.chart.data = (np.array([t.number for t in shown], dtype=float), values, np.minimum.accumulate(values))
        note = f", best {best.values[0]:.5g} (trial {best.number})" if best is not None and best.values else ""
        self.status.content = f"*trial {done} of {total}{note}*"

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
            options = tuple(f"trial {t.number}" for t in result.best) or (NONE,)
            self.pick.options = options
            self.pick.value = options[0]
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

    def _picked(self):
        result = self.result
        if result is None or not self.pick.value.startswith("trial "):
            return None
        number = int(self.pick.value.split()[1])
        return next((t for t in result.best if t.number == number), None)

    def _show_pick(self) -> None:
        trial = self._picked()
        if trial is not None:
            self.preview.content = f"<small>trial {trial.number}: " + ", ".join(
                f"{k.rsplit('.', 2)[-2]}.{k.rsplit('.', 1)[-1]} = {v:.4g}" for k, v in trial.params.items()
            ) + "</small>"

    def _apply_pick(self) -> None:
        trial, result = self._picked(), self.result
        if trial is None or result is None:
            return
        self._apply(tuned_config(result, trial), f"auto-tune: applied trial {trial.number}")


def _noisy(config: Config) -> bool:
    from .session import plant_spec

    return plant_spec(config).noisy


def result_markdown(result: TuneResult) -> str:
    """Training and held-out values of the starting and tuned weights, per objective."""
    spec = result.spec
    start = next((t for t in result.trials if t.number == 0 and t.values), None)
    rows = []
    if start is not None:
        rows.append(("start (current weights)", start.objective_stats(spec), result.heldout.get("start", {})))
    for t in result.best:
        held = result.heldout.get("tuned" if len(result.best) == 1 else f"trial {t.number}", {})
        rows.append((f"trial {t.number}", t.objective_stats(spec), held))
    header = ["weights"] + [f"{metric(o).title} {spec.stat}: train / held-out" for o in spec.objectives]
    lines = ["| " + " | ".join(header) + " |", "|---|" + "---:|" * len(spec.objectives)]
    for name, train, held in rows:
        cells = [f"{train.get(o, math.nan):.4g} / {held.get(o, math.nan):.4g}" for o in spec.objectives]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if not result.best:
        lines.append("\nno trial met the constraint")
    return "\n".join(lines)
