"""The tracktune dashboard: composes the state (`app.state`), the settings panel (`app.panel`),
the jobs (`app.jobs`) and the views (scene, plots, tables) on a viser server.

Every accepted change re-solves on a background worker (latest change wins; a newer change
stops a running iLQR, MPC or Monte Carlo); the last good solution stays on screen until a newer
one is ready, and all views are rendered from it in one `server.atomic()`. Invalid input is
refused at its control and in the status line, naming the field and its range.

Layout: the settings in the main panel (docked left, in tabs: Tune, Path, Plant, File); a
panel docked right with the status, legend, history buttons and the results (always visible),
the Monte Carlo table and the plots.

    python -m app.dashboard            # or: tracktune serve --port 8080
"""

from __future__ import annotations

import asyncio
import logging
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import viser
import websockets

from solvers import BackendChoice, fast

from .access import (
    ORIGIN_REFUSED_CLOSE_CODE,
    SAVE_OFF_REMOTE,
    AccessError,
    FileAccess,
    is_loopback,
    read_path_file,
    websocket_allowed,
)
from .config import Config, ConfigError, dump_yaml, load_yaml, parse_yaml, save_yaml
from .controllers import BY_KEY, CONTROLLERS
from .export import FORMATS, render_policy
from .jobs import PREVIEW_AFTER_S, Jobs, MonteCarloResult, SolveRequest, monte_carlo_refusal
from .metrics import plain_markdown
from .panel import CheckedSlider, Panel, format_value
from .params import DEFAULTS, FILE_SHAPE, PARAMS, Param
from .plots import Plots
from .results import legend_html, monte_carlo_markdown, results_markdown, table_style_html, trajectories_csv
from .scene import TrackScene
from .session import Solution, config_waypoints, with_uploaded_path
from .state import DashboardState, Outcome, Verdict
from .tune_panel import TunePanel

log = logging.getLogger(__name__)
PLAYBACK_HZ = 15.0
MARK_INTERVAL_S = 0.25  # how often playback re-sends the plots' "now" marker
RESULTS_WIDTH = 460  # px, the right panel
HISTORY = ("Undo", "Redo", "Pin baseline", "Unpin")
PLAYBACK_SPEED = Param("speed ×", "float", 1.0, "Playback", "seconds of the run per second", 0.1, 5.0, 0.1)
# the playback time's upper bound and step follow the run shown (`CheckedSlider.set_range`: its duration and dt)
PLAYBACK_TIME = Param("time [s]", "float", 0.0, "Playback", "the time of the run shown", 0.0, 1.0, 0.01)


@dataclass(frozen=True)
class Tuned:
    """Applied tuned weights (`key -> value`) and what the tuning was (`app.tune.provenance`)."""

    weights: dict[str, Any]
    provenance: dict[str, Any]


@dataclass
class Playback:
    """Whether the playback runs; changed only under its lock."""

    playing: bool = False


class Dashboard:
    """Build the GUI and scene on `server` and keep them in step with the state."""

    def __init__(
        self,
        server: viser.ViserServer,
        config: Config | None = None,
        base_dir: Path | None = None,
        warmup: Callable[[], None] | None = None,
        access: FileAccess | None = None,
        backends: BackendChoice = BackendChoice(),
        preview_after_s: float | None = PREVIEW_AFTER_S,
    ):
        """`warmup()` runs on the solver thread before the first solve (see `serve`); `access`
        is what the browser may do with this machine's files (default: save and read path files
        in `base_dir`, else the working directory); every solve runs on `backends`; a change
        whose last solve took longer than `preview_after_s` shows a labelled preview first (None:
        never; see `app.jobs`)."""
        refuse_foreign_websockets(server)  # before anything of the dashboard is on the server
        self.server = server
        self.base_dir = base_dir
        self.access = access or FileAccess.local(base_dir or Path.cwd())
        self.state = DashboardState(config or Config(), self._check_path)
        self.latencies: list[float] = []  # change -> views updated with the config's solution, s
        self.preview_latencies: list[float] = []  # change -> views updated with a preview, s
        self.published = 0  # solutions of a config drawn (previews not counted)
        self.mc_summary: dict | None = None  # the last finished Monte Carlo (tests)
        # one render at a time; reentrant: moving the time slider inside a render runs its callback
        # (`_on_time`) in the same thread
        self._view_lock = threading.RLock()
        self._play_lock = threading.Lock()
        self._playback = Playback()
        self._last_mark = 0.0
        self._iterates: list[np.ndarray] = []
        self._framed: np.ndarray | None = None  # the reference path the cameras were last framed on
        self._closed = threading.Event()
        self._tuned: Tuned | None = None  # the last applied tuning (exported while its weights are on screen)
        gui = server.gui
        gui.configure_theme(show_share_button=False, control_width="large")
        self.scene = TrackScene(server)

        # the answer: status, legend, history, results; always visible on the right
        self.results_panel = gui.add_panel()
        with self.results_panel.add_tab("Results", viser.Icon.TABLE):
            self.status = gui.add_markdown("Starting…")
            self.progress = gui.add_progress_bar(0.0, animated=True, visible=False)
            gui.add_html(table_style_html())
            self.legend = gui.add_html(legend_html(("lqr", "ilqr"), pinned=False, monte_carlo=False))
            # buttons, not a button group: a group's buttons cannot be disabled
            self.history = {name: gui.add_button(name, disabled=name != "Pin baseline") for name in HISTORY}
            self.results = gui.add_markdown("")
            self.derived = gui.add_markdown("")
            with gui.add_folder("Monte Carlo"):
                self.mc_progress = gui.add_progress_bar(0.0, visible=False)
                self.mc_cancel = gui.add_button("Cancel Monte Carlo", icon=viser.Icon.X, visible=False)
                self.mc_results = gui.add_markdown("")
            with gui.add_folder("Playback"):
                self.play = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
                self.time = CheckedSlider(gui, PLAYBACK_TIME, on_change=lambda _: self._on_time())
                self.speed = CheckedSlider(gui, PLAYBACK_SPEED)
                self.show_iterates = gui.add_checkbox("show iLQR iterates", False)
                self.frame = gui.add_button("Frame path", icon=viser.Icon.FOCUS_CENTERED)
        with self.results_panel.add_tab("Plots", viser.Icon.CHART_LINE):
            self.play_plots = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)  # play and watch the charts
            self.plots = Plots(gui)
        self.results_panel.dock_right()
        self.results_panel.set_width(RESULTS_WIDTH)
        server.gui.main_panel.dock_left()

        # the settings
        self.panel = Panel(gui, self.state.config, self._on_value)
        self.controls = self.panel.controls
        with self.panel.tab_handles["Path"]:
            self.upload_path = gui.add_upload_button(
                "Upload path (CSV x,y / YAML)", icon=viser.Icon.ROUTE, mime_type="*/*"
            )
        with self.panel.tabs.add_tab("Auto-tune"):
            self.tune = TunePanel(gui, lambda: self.state.config, self._apply_config)
        self.checked = (self.time, self.speed, self.tune.runs, self.tune.trials)
        self.panel.add_checked(*self.checked)  # typed like the settings
        for slider in self.checked:
            slider.on_refused = lambda slider=slider: self._checked_refused(slider)
            slider.on_corrected = lambda slider=slider: self._checked_corrected(slider)
        with self.panel.tabs.add_tab("File"):
            self.export = gui.add_button("Export YAML", icon=viser.Icon.DOWNLOAD)
            self.upload = gui.add_upload_button("Load YAML", icon=viser.Icon.UPLOAD, mime_type="*/*")
            self.csv = gui.add_button("Download trajectories CSV", icon=viser.Icon.FILE_SPREADSHEET)
            with gui.add_folder("Export controller (gain schedule)"):
                self.policy_controller = gui.add_dropdown(
                    "controller", tuple(c.label for c in CONTROLLERS), initial_value=BY_KEY["ilqr"].label
                )
                self.policy_format = gui.add_dropdown(
                    "format", tuple(FORMATS), initial_value="json", hint="json, csv, npz or a C99 header (c)"
                )
                self.export_policy = gui.add_button("Export controller", icon=viser.Icon.DOWNLOAD)
            where = self.access.save_dir
            self.save_path = gui.add_text(
                "save as (file name)",
                "tracktune.yaml",
                hint=f"a .yaml file name, saved in {where}" if where else f"Save on the server is {SAVE_OFF_REMOTE}",
                disabled=where is None,
            )
            self.save = gui.add_button("Save on the server", icon=viser.Icon.DEVICE_FLOPPY, disabled=where is None)
            # a greyed-out button shows no tooltip: say why beside it
            self.save_off = None if where else gui.add_markdown(f"Save on the server: {SAVE_OFF_REMOTE}; use Export")
            self.reset = gui.add_button("Reset to defaults…", icon=viser.Icon.REFRESH)
        for label, hotkey in (("Undo", "Z"), ("Redo", "Y")):
            command = gui.add_command(f"{label} last change", hotkey=hotkey, modifier="cmd/ctrl+shift")
            command.on_trigger(lambda _, label=label: self._on_history(label))

        self.jobs = Jobs(
            base_dir,
            self.state.is_current,
            self._on_solution,
            self._on_failure,
            self._on_progress,
            self._on_monte_carlo,
            self._on_mc_progress,
            warmup,
            backends,
            on_preview=self._on_preview,
            preview_after_s=preview_after_s,
        )
        self.mc_cancel.on_click(lambda _: self.jobs.cancel_monte_carlo())
        for name, button in self.history.items():
            button.on_click(lambda _, name=name: self._on_history(name))
        self.play.on_click(lambda _: self.set_playing(None))
        self.play_plots.on_click(lambda _: self.set_playing(None))
        self.show_iterates.on_update(lambda _: self.scene.set_iterates_visible(self.show_iterates.value))
        self.frame.on_click(lambda _: self.scene.frame_path())
        self.export.on_click(self._on_export)
        self.csv.on_click(self._on_csv)
        self.export_policy.on_click(self._on_export_policy)
        self.save.on_click(lambda _: self._on_save())
        self.upload.on_upload(self._on_upload)
        self.upload_path.on_upload(self._on_upload_path)
        self.reset.on_click(self._on_reset)
        self.panel.modified_reset.on_click(lambda _: self._reset_one(self.panel.modified_pick.value))
        server.on_client_connect(self.scene.frame_path)

        self._render_inputs(list(self.controls))
        self._player = threading.Thread(target=self._playback_loop, name="tracktune-playback", daemon=True)
        self._player.start()
        self.jobs.solve(SolveRequest(self.state.config, self.state.revision, time.perf_counter()))

    # ---- convenience for tests and benchmarks ----------------------------------------------------

    @property
    def config(self) -> Config:
        return self.state.config

    @property
    def solution(self) -> Solution | None:
        return self.state.solution

    @property
    def worker(self):
        return self.jobs.solver

    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Block until no solve is queued or running (tests, benchmarks)."""
        return self.jobs.wait_idle(timeout)

    # ---- input -------------------------------------------------------------------------------

    def _check_path(self, config: Config) -> Config:
        """`config` with a browser-given path file read (from the data folder only) into
        `path.points`; `ConfigError` for a path that cannot be used (a bad file, too many
        waypoints for path.speed, laps of an open path), before it is applied."""
        config = self.access.inline_path(config)
        config_waypoints(config)
        return config

    def _on_value(self, key: str, value: Any, how: str) -> None:
        """A control's value arrived: "live" (slider, checkbox, dropdown), "enter" or "blur" (typed), or
        "leave" (a box left after Enter).

        A refused typed value stays in its box with the reason under it until the user leaves
        the box (then the box shows the last good value again, the reason stays until another
        change is applied); a refused slider or choice goes back to the last good value at once.
        Live values of one setting in quick succession (a drag) are one undo step.
        """
        with self.state.lock:
            if how == "leave":  # Enter already committed this text: only a refused box shows the last good value
                if key in self.state.refused:
                    self.panel.revert(key, format_value(PARAMS[key], self.state.config[key]))
                return
            outcome = self.state.propose({key: value}, "", live=how == "live")
            if outcome.verdict is Verdict.REFUSED and key == "path.shape" and value == FILE_SHAPE:
                self.state.note(f"{self.state.notice} Use **Upload path** (Path tab) to bring one from your machine.")
            if outcome.verdict is Verdict.REFUSED and how == "blur":
                self.panel.revert(key, format_value(PARAMS[key], self.state.config[key]))
            refused_typing = outcome.verdict is Verdict.REFUSED and how in ("enter", "typed")
            self._after(outcome, [key], keep_text={key} if refused_typing else set())

    def _after(self, outcome: Outcome, keys: list[str], keep_text: set[str] = frozenset()) -> None:
        """Show an outcome; an accepted one is solved. The boxes of `keep_text` keep what was typed."""
        if outcome.verdict is Verdict.ACCEPTED:
            self.jobs.solve(SolveRequest(outcome.config, outcome.revision, time.perf_counter(), self.state.shown))
            self.tune.settings_changed()
            keys = list(self.controls)
        self._render_inputs(keys, keep_text)
        self._render_status()

    def _reset_one(self, key: str) -> None:
        """Reset one setting to its default (the "Modified settings" list)."""
        if key in PARAMS:
            with self.state.lock:
                self._after(self.state.propose({key: DEFAULTS[key]}, f"reset `{key}` to its default"), [key])

    def _apply_config(self, config: Config, what: str, provenance: dict | None = None) -> None:
        """Apply a whole config (a load, a reset, tuned weights with their `provenance`), undoably."""
        with self.state.lock:
            outcome = self.state.replace(config, f"**{what}**")
            if outcome.verdict is not Verdict.REFUSED:  # unchanged too: the best may be the weights on screen
                weights = {k: config[k] for k in provenance["free"]} if provenance is not None else {}
                self._tuned = Tuned(weights, provenance) if provenance is not None else None
            self._after(outcome, list(self.controls))

    def tuned_provenance(self) -> dict | None:
        """The applied tuning's provenance while the weights on screen are its weights, else None."""
        with self.state.lock:
            tuned, config = self._tuned, self.state.config
        if tuned is None or any(config[k] != v for k, v in tuned.weights.items()):
            return None
        return tuned.provenance

    def _on_history(self, action: str) -> None:
        with self.state.lock:
            if action == "Undo":
                outcome = self.state.undo()
            elif action == "Redo":
                outcome = self.state.redo()
            elif action == "Pin baseline":
                self.state.pin()
                outcome = None
            else:
                self.state.unpin()
                outcome = None
            if outcome is not None:
                self._after(outcome, list(self.controls))
        self._render_views()

    def _checked_refused(self, slider: CheckedSlider) -> None:
        """A slider outside the config refused a value: its refusal is the latest, so it is the one
        marked (the settings' and the other such sliders' marks go) and the one the status says."""
        for other in self.checked:
            if other is not slider:
                other.clear_refusal()
        with self.state.lock:
            self.state.refuse_outside(slider.label, slider.refusal)
            self._render_inputs([])  # the boxes whose refusal is no longer the latest show none
        self._render_status()

    def _checked_corrected(self, slider: CheckedSlider) -> None:
        """A good value after a refused one: the status no longer says that refusal."""
        with self.state.lock:
            self.state.correct_outside(slider.label)
        self._render_status()

    def _render_inputs(self, keys: list[str], keep_text: set[str] = frozenset()) -> None:
        """Show the config in the controls, which apply, which are modified and which refused
        (a refused box in `keep_text` keeps the typed text)."""
        from solvers import get_model

        with self.state.lock:
            config, refused = self.state.config, dict(self.state.refused)
            shape, model = config["path.shape"], get_model(config["model"])
            if refused:  # only the latest refusal is marked: a setting's, not an older one outside the config
                for slider in self.checked:
                    slider.clear_refusal()
            self.panel.show_modified(config)
            # a box whose refusal is no longer the latest shows none (only the latest refusal is marked)
            stale = [k for k, c in self.controls.items() if c.message.visible and k not in refused and k not in keys]
            for key in [*keys, *stale]:
                control = self.controls.get(key)
                if control is None:
                    continue
                control.show(config[key], DEFAULTS[key], refused.get(key), keep_text=key in keep_text)
            for key, control in self.controls.items():
                parts = key.split(".")
                if parts[0] == "path" and len(parts) == 3:
                    control.visible = parts[1] == shape
                elif key == "path.file":
                    control.visible = shape == FILE_SHAPE
                elif parts[0] == "cost":
                    names = model.control_names if parts[1] == "R" else model.state_names
                    control.visible = parts[2] in names
                if control.visible and key in refused:
                    control.message.visible = True
            if self.state.solution is not None:  # a count that follows from the path, not the config
                self._show_waypoint_count(self.state.solution, keep_text="path.waypoints" in keep_text)

    def _render_status(self) -> None:
        """Write the status line; computed and written under the state lock, so a slow writer
        can never put back an older text over a newer one."""
        with self.state.lock:
            text = self.state.status_markdown()
            if self.status.content != text:
                self.status.content = text
            for name, can in zip(("Undo", "Redo", "Unpin"), self.state.can(), strict=True):
                if self.history[name].disabled == can:
                    self.history[name].disabled = not can

    # ---- results -----------------------------------------------------------------------------

    def _on_progress(self, revision: int, text: str, fraction: float) -> None:
        self.state.set_progress(revision, text)
        self.progress.visible = True
        self.progress.value = min(100.0, 100.0 * fraction)
        self._render_status()

    def _on_failure(self, request: SolveRequest, message: str) -> None:
        dropped_preview = self.state.fail(request.revision, message)
        self.progress.visible = False
        if dropped_preview:
            self._render_views()
        self._render_status()

    def _draw(self, accepted: bool, iterates: list[np.ndarray], request: SolveRequest, latencies: list) -> bool:
        """Draw what the state `accepted` (with its iLQR `iterates`), timed into `latencies`."""
        if accepted:
            self._iterates = iterates
            self._render_views()
            latencies.append(time.perf_counter() - request.changed_at)
        return accepted

    def _on_preview(self, solution: Solution, iterates: list[np.ndarray], request: SolveRequest) -> None:
        """Draw a preview (labelled in the status and the table) until the config's solution comes."""
        self._draw(self.state.accept_preview(solution, request.revision), iterates, request, self.preview_latencies)

    def _on_solution(self, solution: Solution, iterates: list[np.ndarray], request: SolveRequest) -> None:
        if not self._draw(self.state.accept_solution(solution, request.revision), iterates, request, self.latencies):
            return
        self.published += 1
        config = solution.scenario.config
        if config["montecarlo.enabled"]:
            refusal = monte_carlo_refusal(config)
            if refusal:
                self.mc_results.content = refusal
                self.scene.show_bundles(None)
                self._render_legend()
            else:
                self.jobs.monte_carlo(solution, request.revision)
        else:
            self.mc_results.content = ""
            self.scene.show_bundles(None)
            self._render_legend()

    def _render_legend(self) -> None:
        """The legend of what the scene shows: the controllers drawn, the pin, the Monte Carlo paths."""
        with self._view_lock:
            controllers, pinned, monte_carlo = self.scene.shown
            html = legend_html(controllers, pinned=pinned, monte_carlo=monte_carlo)
            if self.legend.content != html:
                self.legend.content = html

    def _render_views(self) -> None:
        """Scene, plots, results, status and time slider from the shown solution and baseline."""
        with self.state.lock:
            solution, baseline = self.state.shown, self.state.baseline
        if solution is None:
            return
        problem = solution.scenario.problem
        other_path = baseline is not None and not np.array_equal(baseline.scenario.problem.r, problem.r)
        if other_path:  # a pin of another reference is not a baseline: nothing to compare knot by knot
            baseline = None
        duration = round((problem.N - 1) * problem.dt, 6)
        moved = self._framed is None or not np.array_equal(self._framed, problem.r[:, :2])
        self._framed = problem.r[:, :2]
        with self._view_lock, self.server.atomic():
            self.scene.show(solution, baseline, self._iterates, edges=solution.scenario.edges)
            self._render_legend()
            self.time.set_range(duration, problem.dt)  # a time beyond the new run goes back to 0
            k = self.scene.set_time(self.time.value)
            self.plots.show(solution, baseline, k)
            pin_note = "\n\n*The pinned baseline tracks another reference (path, dt or N): not compared.*"
            self.results.content = results_markdown(solution, baseline) + (pin_note if other_path else "")
            cautions = "".join(f"\n\n⚠ {note}" for note in solution.scenario.cautions())
            self.derived.content = f"*{solution.scenario.describe()}*{cautions}"
            self._show_waypoint_count(solution)
            self.progress.visible = solution.preview  # the config's solve still runs
            self._render_status()
        if moved:  # a new path: frame it in every browser
            self.scene.frame_path()

    def _show_waypoint_count(self, solution: Solution, keep_text: bool = False) -> None:
        """Where `path.waypoints` is not in effect (a file used as given, or `path.speed` set: the
        count follows from the speed), its box shows the count the path has; with a speed it is
        disabled (speed 0 gives it back)."""
        control = self.controls.get("path.waypoints")
        if control is None:
            return
        config = solution.scenario.config
        from_speed = config["path.speed"] > 0
        control.main.disabled = from_speed
        with self.state.lock:
            if (from_speed or config["path.waypoints"] is None) and config == self.state.config:
                refused = self.state.refused.get("path.waypoints")
                control.show(solution.scenario.problem.N, DEFAULTS["path.waypoints"], refused, keep_text=keep_text)

    def _on_mc_progress(self, fraction: float) -> None:
        self.mc_progress.visible = self.mc_cancel.visible = fraction < 1.0
        self.mc_progress.value = 100.0 * fraction

    def _on_monte_carlo(self, result: MonteCarloResult) -> None:
        self.mc_progress.visible = self.mc_cancel.visible = False
        if not self.state.is_current(result.revision):
            return
        if result.summary is None:
            self.mc_results.content = result.note
            return
        self.mc_summary = result.summary
        with self._view_lock, self.server.atomic():
            self.scene.show_bundles(result.paths)
            self._render_legend()
            self.mc_results.content = monte_carlo_markdown(result.summary, result.runs, result.seeds)

    # ---- playback ----------------------------------------------------------------------------

    def set_playing(self, flag: bool | None) -> None:
        """Play (True), pause (False) or toggle (None); the one place the play state changes."""
        with self._play_lock:
            playing = not self._playback.playing if flag is None else flag
            self._playback.playing = playing
            for button in (self.play, self.play_plots):
                button.label = "Pause" if playing else "Play"
                button.icon = viser.Icon.PLAYER_PAUSE if playing else viser.Icon.PLAYER_PLAY
            if playing and self.time.value >= self.time.max:
                self.time.value = 0.0

    @property
    def playing(self) -> bool:
        return self._playback.playing

    def _on_time(self) -> None:
        with self._view_lock:
            k = self.scene.set_time(self.time.value)
            now = time.perf_counter()
            if not self._playback.playing or now - self._last_mark > MARK_INTERVAL_S:
                self._last_mark = now
                self.plots.mark(k)

    def _playback_loop(self) -> None:
        period = 1.0 / PLAYBACK_HZ
        while not self._closed.wait(period):
            with self._play_lock:
                if not self._playback.playing:
                    continue
            if self.time.advance(period * self.speed.value):  # at the end of the run
                self.set_playing(False)

    # ---- files -------------------------------------------------------------------------------

    def export_text(self) -> str:
        """The YAML export: the current config, with results when they belong to it."""
        with self.state.lock:
            return dump_yaml(self.state.config, self.state.shown_results(), self.tuned_provenance())

    def _send(self, event: viser.GuiEvent, name: str, payload: bytes) -> None:
        target = event.client if event.client is not None else self.server
        target.send_file_download(name, payload, save_immediately=True)

    def _on_export(self, event: viser.GuiEvent) -> None:
        self._send(event, "tracktune.yaml", self.export_text().encode())

    def _on_export_policy(self, event: viser.GuiEvent) -> None:
        """Download the shown solution's controller (plan, gains, limits) as `tracktune export` writes it."""
        key = next(c.key for c in CONTROLLERS if c.label == self.policy_controller.value)
        with self.state.lock:
            solution = self.state.solution
        if solution is None:
            return
        try:
            name, payload = render_policy(solution, key, self.policy_format.value)
        except ConfigError as exc:
            self.state.note("⚠ Not exported: " + "; ".join(message for _, message in exc.errors))
        else:
            self._send(event, name, payload)
            self.state.note(f"**Exported** the {BY_KEY[key].label} controller as {name}")
        self._render_status()

    def _on_csv(self, event: viser.GuiEvent) -> None:
        with self.state.lock:
            solution, baseline = self.state.solution, self.state.baseline
        if solution is not None:
            self._send(event, "tracktune-trajectories.csv", trajectories_csv(solution, baseline))

    def _on_save(self) -> None:
        try:
            path = self.access.save_target(self.save_path.value or "tracktune.yaml")
        except AccessError as exc:
            self.state.note(f"⚠ Not saved: {exc}")
            self._render_status()
            return
        try:
            with self.state.lock:
                backup = save_yaml(path, self.state.config, self.state.shown_results(), self.tuned_provenance())
        except OSError as exc:
            self.state.note(f"⚠ Not saved: writing {path} failed ({exc.strerror or exc}); nothing was written")
        else:
            self.state.note(f"**Saved** {path}" + (f" (previous version kept as {backup.name})" if backup else ""))
        self._render_status()

    def _load(self, read: Callable[[], Config], what: Callable[[Config], str]) -> None:
        """Apply the config `read()` returns (an upload), said by `what(config)`; a bad file is refused,
        nothing changes."""
        try:
            config = read()
        except ConfigError as exc:
            with self.state.lock:
                self._after(self.state.refuse_config(exc), list(self.controls))
            return
        self._apply_config(config, what(config))

    def _on_upload(self, event: viser.GuiEvent) -> None:
        file = self.upload.value
        shown = plain_markdown(file.name or "upload")  # a file name is text, whatever its characters
        self._load(lambda: parse_yaml(file.content, source=file.name or "upload"), lambda _: f"loaded {shown}")

    def _on_upload_path(self, event: viser.GuiEvent) -> None:
        file = self.upload_path.value
        name, laps = file.name or "upload.csv", self.state.config["path.laps"]

        def what(config: Config) -> str:
            once = f" (an open path: `path.laps` {laps} → 1)" if config["path.laps"] != laps else ""
            return f"path from {plain_markdown(name)}{once}"

        self._load(lambda: with_uploaded_path(self.state.config, name, file.content), what)

    def _on_reset(self, event: viser.GuiEvent) -> None:
        """Ask first (a modal in the browser that pressed it); from Python, reset at once."""
        if event.client is None:
            self._apply_config(Config(), "reset to defaults")
            return
        with event.client.gui.add_modal("Reset every setting to its default?") as modal:
            event.client.gui.add_markdown("Undo brings the current settings back.")
            yes = event.client.gui.add_button("Reset", color="red")
            no = event.client.gui.add_button("Cancel")
        yes.on_click(lambda _: (modal.close(), self._apply_config(Config(), "reset to defaults")))
        no.on_click(lambda _: modal.close())

    # ---- lifetime ----------------------------------------------------------------------------

    def close(self) -> None:
        """Stop playback and both jobs (a running Monte Carlo included); returns when they ended."""
        self._closed.set()
        self.tune.close()
        self.panel.close()
        self.jobs.close()
        self._player.join(2.0)


def refuse_foreign_websockets(server: viser.ViserServer) -> None:
    """Close, before anything is sent to it, every WebSocket of `server` that `websocket_allowed`
    refuses (a page of another site; a non-loopback Host while `server` listens on loopback).

    viser 1.1 has no public handshake hook. Its infra server keeps the websockets connection in
    `_live_connections[client_id]` before it runs its client-connect callbacks, and starts sending
    (and handling what the client sent) only after them; so the check is a connect callback that
    closes the connection with 1008 (policy violation) and drops whatever it had sent meanwhile.
    Connections made before this call (the server runs from its construction) are closed too."""
    infra = server._websock_server
    loopback_only = is_loopback(server.get_host())

    def refusal(connection: Any) -> str | None:
        headers = connection.request.headers
        origin = ", ".join(headers.get_all("Origin")) or None  # several Origin headers: refused
        return websocket_allowed(origin, ", ".join(headers.get_all("Host")) or None, loopback_only)

    async def refuse(connection: Any, reason: str) -> None:
        print(f"tracktune: refused a WebSocket connection: {reason}", file=sys.stderr, flush=True)
        await connection.close(ORIGIN_REFUSED_CLOSE_CODE, "origin not allowed")

    async def check(client: Any) -> None:
        connection = infra._live_connections.get(client.client_id)
        reason = None if connection is None else refusal(connection)
        if reason is None:
            return
        await refuse(connection, reason)
        try:  # messages it sent before the close are still queued: drop them, unread
            while True:
                await connection.recv()
        except websockets.exceptions.ConnectionClosed:
            pass

    infra.on_client_connect(check)
    for connection in tuple(infra._live_connections.values()):
        reason = refusal(connection)
        if reason is not None:
            asyncio.run_coroutine_threadsafe(refuse(connection, reason), infra._background_event_loop)


def browser_url(host: str, port: int) -> str:
    """The URL a person opens for a server bound to `host`: for an all-addresses bind (0.0.0.0,
    ::), which no browser can open, this machine's name, and a note that any of its addresses works."""
    if host not in ("0.0.0.0", "::", ""):
        return f"http://{f'[{host}]' if ':' in host else host}:{port}"
    return f"http://{socket.gethostname()}:{port} (listening on every address of this machine: any of them works)"


def serve(
    config_path: str | None = None, host: str = "127.0.0.1", port: int = 8080, access: FileAccess | None = None
) -> int:
    """Run the dashboard until Ctrl-C / SIGTERM. Binds to 127.0.0.1 unless another host is given;
    `access` limits what the browser may do with this machine's files (default: save and read
    path files in the config's folder, else the working directory)."""
    config = load_yaml(config_path) if config_path else Config()
    base_dir = Path(config_path).resolve().parent if config_path else Path.cwd()
    access = access or FileAccess.local(base_dir)
    if config["path.shape"] == FILE_SHAPE and config["path.file"] is not None:
        # the user's own --config may name any file: read it once, now, and keep its points inline
        file = Path(config["path.file"])
        config = read_path_file(config, file if file.is_absolute() else base_dir / file)
    config_waypoints(config)  # a path that cannot be used: refuse before serving
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    # The first edit after a load took 1.6-2.9 s: the kernels were compiled on a thread of their
    # own while the first solves ran (on the parallel backend) and the browser's first edit
    # landed in the middle of the compilation, competing with it for the GIL. Now the solver
    # thread loads them before its first solve; the page opens at once and says so.
    # With the kernels loaded, every horizon solves on them (the short ones too).
    warmup, backends = (fast.preload, BackendChoice.preloaded()) if fast.installed() else (None, BackendChoice())
    server = viser.ViserServer(host=host, port=port, verbose=False)
    dashboard = Dashboard(server, config, base_dir, warmup, access, backends)
    print(f"tracktune dashboard: {browser_url(host, server.get_port())}  (Ctrl-C to stop)", flush=True)
    if not access.can_save:
        print(
            f"warning: listening on {host}: the dashboard has no authentication; anyone who can reach "
            f"this address can change every setting and upload configs. Save and server file paths are off.",
            flush=True,
        )
    stop.wait()
    print("tracktune: shutting down", flush=True)
    dashboard.close()
    server.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(serve())
