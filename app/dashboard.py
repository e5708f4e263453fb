"""The tracktune dashboard: a viser server whose controls are built from the parameter table.

Every accepted change re-solves LQR and iLQR on one background worker (latest change wins,
stale iLQR solves are stopped through the iteration callback); the last good solution stays on
screen until a newer one is ready. Invalid input is reported in the status line, names the
field and its range, and the controls snap back to the last valid config.

    python -m app.dashboard            # or: tracktune serve --port 8080
"""

from __future__ import annotations

import logging
import math
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import viser

from solvers import fast
from solvers.montecarlo import monte_carlo, summarize

from .access import AccessError, FileAccess, read_path_file
from .config import Config, ConfigError, dump_yaml, load_yaml, parse_yaml, save_yaml
from .params import FILE_SHAPE, GROUPS, PARAMS, Param
from .plots import Plots
from .results import legend_html, monte_carlo_markdown, results_markdown
from .scene import TrackScene
from .session import Solution, build_scenario, config_waypoints, plant_spec, solve
from .worker import LatestWinsWorker

log = logging.getLogger(__name__)
PLAYBACK_HZ = 15.0
MARK_INTERVAL_S = 0.25  # how often playback re-sends the plots' "now" marker
LOG_STEP = 0.01  # log10 units per log-slider step
MC_PATHS = 20  # Monte Carlo paths drawn per controller
SCIENTIFIC_BELOW = 1e-5  # log parameters whose range reaches below this get a text box (1e-09)


def _log_bounds(p: Param) -> tuple[float, float]:
    """Slider range in log10 units; a zero minimum maps to 7 decades below the maximum."""
    hi = math.log10(p.max)
    return (math.log10(p.min) if p.min > 0 else hi - 7.0), hi


class Control:
    """The GUI handles of one parameter (a log slider comes with a number box, or a text box
    in scientific notation for tolerances)."""

    def __init__(self, gui: viser.GuiApi, p: Param, value: Any, on_change):
        self.param = p
        hint = f"{p.help}. Allowed: {p.range_text()}"
        self.handles: list = []
        if p.kind == "bool":
            self.main = gui.add_checkbox(p.label, bool(value), hint=hint)
        elif p.kind == "choice":
            self.main = gui.add_dropdown(p.label, p.choices, initial_value=value, hint=hint)
        elif p.kind == "text":
            self.main = gui.add_text(p.label, value or "", hint=hint)
        elif p.log:
            lo, hi = _log_bounds(p)
            self.log_slider = gui.add_slider(f"{p.label} log₁₀", lo, hi, LOG_STEP, self._to_log(value), hint=hint)
            if self._scientific:  # a number box rounds to fixed decimals: show 1e-09 as text
                self.main = gui.add_text(p.label, f"{value:.4g}", hint=hint)
            else:
                self.main = gui.add_number(p.label, float(value), step=10 ** (math.floor(lo) - 1), hint=hint)
            self.log_slider.on_update(lambda _: on_change(p.key, lambda: float(f"{10**self.log_slider.value:.4g}")))
            self.handles.append(self.log_slider)
        elif p.kind == "int":
            self.main = gui.add_slider(
                p.label, int(p.min), int(p.max), 1, int(value if value is not None else p.min), hint=hint
            )
        else:
            self.main = gui.add_slider(p.label, p.min, p.max, p.step, float(value), hint=hint)
        self.handles.insert(0, self.main)
        self.main.on_update(lambda _: on_change(p.key, lambda: self._from_gui(self.main.value)))

    @property
    def _scientific(self) -> bool:
        return self.param.log and self.param.min > 0 and self.param.min < SCIENTIFIC_BELOW

    def _to_log(self, value: float) -> float:
        lo, hi = _log_bounds(self.param)
        return float(np.clip(math.log10(value) if value > 0 else lo, lo, hi))

    def _from_gui(self, value: Any) -> Any:
        if self.param.kind == "text":
            return value.strip() or None
        return value  # a scientific text box gives a string: the config parses and checks it

    def show(self, value: Any) -> None:
        """Display `value` (the caller suppresses the echo callbacks)."""
        if self.param.kind == "text":
            shown = value or ""
        elif self.param.kind == "int" and value is None:
            shown = int(self.param.min)
        elif self._scientific:
            shown = f"{value:.4g}"
        else:
            shown = value
        if self.main.value != shown:
            self.main.value = shown
        if self.param.log:
            log_value = self._to_log(value)
            if abs(self.log_slider.value - log_value) > 0.5 * LOG_STEP:  # leave a dragged slider where it is
                self.log_slider.value = log_value

    @property
    def visible(self) -> bool:
        return self.main.visible

    @visible.setter
    def visible(self, flag: bool) -> None:
        for handle in self.handles:
            handle.visible = flag


@dataclass
class SolveRequest:
    config: Config
    changed_at: float  # time.perf_counter() when the change arrived (for latency)


class Dashboard:
    """Build the GUI and scene on `server` and keep them in step with the config."""

    def __init__(
        self,
        server: viser.ViserServer,
        config: Config | None = None,
        base_dir: Path | None = None,
        access: FileAccess | None = None,
    ):
        self.server = server
        self.base_dir = base_dir
        self.access = access or FileAccess.local(base_dir or Path.cwd())
        self.config = config or Config()
        self.solution: Solution | None = None  # the last good solution, on screen
        self.solution_shown: Solution | None = None  # what the views last drew (frame the path when it moves)
        self.error: str | None = None  # the message of the last rejected input or failed solve
        self._error_at = 0.0  # time.perf_counter() of that message
        self.latencies: list[float] = []  # change -> scene updated, s
        self.published = 0
        self._lock = threading.RLock()
        self._quiet = threading.local()  # set while the dashboard itself writes to the controls
        self._last_mark = 0.0
        self._closed = threading.Event()

        server.gui.configure_theme(show_share_button=False, control_width="large")
        self.scene = TrackScene(server)
        gui = server.gui
        self.status = gui.add_markdown("Starting…")
        self.progress = gui.add_progress_bar(0.0, animated=True, visible=False)
        gui.add_html(legend_html())
        with gui.add_folder("Results"):
            self.results = gui.add_markdown("")
        with gui.add_folder("Playback"):
            self.play = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.time = gui.add_slider("time [s]", 0.0, 1.0, 0.01, 0.0)
            self.speed = gui.add_slider("speed ×", 0.1, 5.0, 0.1, 1.0)
            self.show_iterates = gui.add_checkbox("show iLQR iterates", False)
        self.controls: dict[str, Control] = {}
        self.derived: list = []
        for group in GROUPS:
            with gui.add_folder(group):
                for p in PARAMS.values():
                    if p.group == group and p.kind != "points":  # inline points come from an upload
                        self.controls[p.key] = Control(gui, p, self.config[p.key], self._on_change)
                        if p.key in ("path.waypoints", "dt"):
                            self.derived.append(gui.add_markdown(""))
                if group == "Monte Carlo":
                    self.mc_progress = gui.add_progress_bar(0.0, visible=False)
                    self.mc_cancel = gui.add_button("Cancel Monte Carlo", icon=viser.Icon.X, visible=False)
                    self.mc_results = gui.add_markdown("")
        with gui.add_folder("File"):
            self.export = gui.add_button("Export YAML", icon=viser.Icon.DOWNLOAD)
            self.save_path = gui.add_text("save to (server path)", "tracktune.yaml")
            self.save = gui.add_button("Save", icon=viser.Icon.DEVICE_FLOPPY)
            self.upload = gui.add_upload_button("Load YAML", icon=viser.Icon.UPLOAD, mime_type="*/*")
            self.reset = gui.add_button("Reset to defaults", icon=viser.Icon.REFRESH)
        with gui.add_folder("Plots"):
            self.plots = Plots(gui)

        self.mc_cancel.on_click(lambda _: self._mc_stop.set())
        self._mc_stop = threading.Event()
        self._mc_thread: threading.Thread | None = None
        self.mc_summary: dict | None = None  # the last finished Monte Carlo, for tests
        self.play.on_click(lambda _: self._toggle_play())
        self.time.on_update(lambda _: self._on_time())
        self.show_iterates.on_update(lambda _: self.scene.set_iterates_visible(self.show_iterates.value))
        self.export.on_click(self._on_export)
        self.save.on_click(lambda _: self._on_save())
        self.upload.on_upload(self._on_upload)
        self.reset.on_click(lambda _: self._apply_config(Config(), "reset to defaults"))
        server.on_client_connect(self.scene.frame_path)

        self._playing = False
        self._apply_visibility()
        self.worker: LatestWinsWorker[SolveRequest] = LatestWinsWorker(self._solve_job)
        self._player = threading.Thread(target=self._playback_loop, name="tracktune-playback", daemon=True)
        self._player.start()
        self.worker.submit(SolveRequest(self.config, time.perf_counter()))

    # ---- input -------------------------------------------------------------------------------

    def _on_change(self, key: str, read_value: Callable[[], Any]) -> None:
        """A control moved: validate, then re-solve; on error report and snap back.

        viser runs callbacks concurrently in a thread pool, so the handle is read under the
        lock: whichever callback runs last applies the newest value.
        """
        if getattr(self._quiet, "on", False):
            return
        with self._lock:
            value = read_value()
            try:
                # a new path file replaces the points read from the old one
                candidate = self.config.replace({key: value, **({"path.points": None} if key == "path.file" else {})})
            except ConfigError as exc:
                self._report_error(exc)
                self._show_config(self.config, [key])
                return
            if candidate == self.config:
                self._show_config(candidate, [key])  # e.g. the log slider's rounding
                return
            try:
                candidate = self._check_path(candidate)
            except ConfigError as exc:
                self._report_error(exc)
                self._show_config(self.config, [key])
                return
            self.config = candidate
            self._show_config(candidate, [key])
            self._apply_visibility()
            self.worker.submit(SolveRequest(candidate, time.perf_counter()))

    def _check_path(self, config: Config) -> Config:
        """`config` with a browser-given path file read (from the data folder only) into
        `path.points`; `ConfigError` for a path that cannot be used (a bad file, too many
        waypoints for path.speed, laps of an open path), before it is applied."""
        config = self.access.inline_path(config)
        config_waypoints(config)
        return config

    def _apply_config(self, config: Config, what: str) -> None:
        """Replace the whole config (load, reset) and re-solve; a config whose path file cannot
        be used is refused and nothing changes."""
        with self._lock:
            try:
                config = self._check_path(config)
            except ConfigError as exc:
                self._report_error(exc)
                return
            self.config = config
            self._show_config(config, list(PARAMS))
            self._apply_visibility()
            self.status.content = f"**{what}**; solving…"
            self.worker.submit(SolveRequest(config, time.perf_counter()))

    def _show_config(self, config: Config, keys: list[str]) -> None:
        self._quiet.on = True
        try:
            for key in keys:
                if key in self.controls:
                    self.controls[key].show(config[key])
        finally:
            self._quiet.on = False

    def _apply_visibility(self) -> None:
        """Show only the current shape's parameters and the current model's weights."""
        from solvers import get_model

        shape, model = self.config["path.shape"], get_model(self.config["model"])
        for key, control in self.controls.items():
            parts = key.split(".")
            if parts[0] == "path" and len(parts) == 3:
                control.visible = parts[1] == shape
            elif key == "path.file":
                control.visible = shape == FILE_SHAPE
            elif parts[0] == "cost":
                names = model.control_names if parts[1] == "R" else model.state_names
                control.visible = parts[2] in names

    def _report_error(self, exc: Exception) -> None:
        if isinstance(exc, ConfigError):
            message = "; ".join(f"`{key}`: {msg}" for key, msg in exc.errors)
        else:
            message = str(exc)
        self.error, self._error_at = message, time.perf_counter()
        kept = " Kept the last good result." if self.solution is not None else ""
        self.status.content = f"**⚠ Not applied.** {message}.{kept}"

    # ---- solving -----------------------------------------------------------------------------

    def _solve_job(self, request: SolveRequest, generation: int) -> None:
        stale = lambda: self.worker.is_stale(generation)  # noqa: E731
        try:
            scenario = build_scenario(request.config, self.base_dir)
        except ConfigError as exc:
            if not stale():
                self._report_error(exc)
            return
        previous = self.solution
        warm = None
        if previous is not None and previous.scenario.problem.model is scenario.problem.model:
            warm = previous.ilqr.plan_controls
        iterates: list[np.ndarray] = []
        max_iterations = request.config["ilqr.max_iterations"]
        self.progress.visible = True
        self.progress.value = 0.0
        last_progress = [0.0]

        def callback(info):
            if stale():
                return "stop"
            if info.step_size > 0:
                iterates.append(np.array(info.X[:, :3]))
            now = time.perf_counter()
            if now - last_progress[0] > 0.1:
                last_progress[0] = now
                self.progress.value = min(100.0, 100.0 * info.iteration / max_iterations)
                self.status.content = f"Solving… iLQR iteration {info.iteration}, J = {info.cost:.6g}"
            return None

        try:
            solution = solve(scenario, warm_start=warm, callback=callback)
        except Exception as exc:  # a solver bug must not take the dashboard down
            log.exception("solve failed")
            if not stale():
                self._report_error(RuntimeError(f"solver error: {exc}"))
            return
        finally:
            if not stale():
                self.progress.visible = False
        if stale() or solution.ilqr.status == "stopped":
            return
        finite = all(
            np.all(np.isfinite(r.states)) and np.all(np.isfinite(r.controls))
            for r in (solution.lqr, solution.ilqr)
            if r is not None
        )
        if solution.ilqr.status == "failed" or not finite:
            reason = solution.ilqr.info.get("reason", "") if finite else "non-finite rollout"
            self._report_error(RuntimeError(f"iLQR failed ({reason})"))
            return
        self._publish(solution, iterates, request.changed_at)

    def _publish(self, solution: Solution, iterates: list[np.ndarray], changed_at: float) -> None:
        problem = solution.scenario.problem
        with self._lock:
            self.solution = solution
            previous = self.solution_shown
            self.solution_shown = solution
            self.scene.show(solution, None, iterates, edges=solution.scenario.edges)
            if previous is None or not np.array_equal(previous.scenario.problem.r[:, :2], problem.r[:, :2]):
                self.scene.frame_path()
            duration = (problem.N - 1) * problem.dt
            with self.server.atomic():
                self.time.max = round(duration, 6)
                self.time.step = problem.dt
                if self.time.value > duration:
                    self._quiet.on = True
                    self.time.value = 0.0
                    self._quiet.on = False
            k = self.scene.set_time(self.time.value)
            self.plots.show(solution, None, k)
            self.results.content = results_markdown(solution, None)
            self._start_monte_carlo(solution)
            for md in self.derived:
                md.content = f"*{solution.scenario.describe()}*"
            self.latencies.append(time.perf_counter() - changed_at)
            self.published += 1
            # an input refused after this solve was requested stays visible
            refused = f"  \n⚠ Not applied: {self.error}" if self.error and self._error_at > changed_at else ""
            if not refused:
                self.error = None
            s = solution
            self.status.content = (
                f"**Solved** in {1e3 * s.solve_time_s:.0f} ms (LQR {1e3 * s.timings['lqr_s']:.0f} ms, "
                f"iLQR {1e3 * s.timings['ilqr_s']:.0f} ms, {s.ilqr.iterations} iterations, "
                f"start: {s.ilqr.info['init']})" + (f"  \n⚠ LQR: {s.lqr_error}" if s.lqr_error else "") + refused
            )

    # ---- Monte Carlo ---------------------------------------------------------------------------

    def _start_monte_carlo(self, solution: Solution) -> None:
        """Cancel a running Monte Carlo and, if enabled, start one for `solution` in the background."""
        self._mc_stop.set()
        if self._mc_thread is not None:
            self._mc_thread.join()
        if not solution.scenario.config["montecarlo.enabled"]:
            self.scene.show_bundles(None)
            self.mc_results.content = ""
            return
        self._mc_stop = threading.Event()
        self._mc_thread = threading.Thread(
            target=self._monte_carlo, args=(solution, self._mc_stop), daemon=True, name="tracktune-montecarlo"
        )
        self._mc_thread.start()

    def _monte_carlo(self, solution: Solution, stop: threading.Event) -> None:
        config = solution.scenario.config
        controllers = {n: r for n, r in (("lqr", solution.lqr), ("ilqr", solution.ilqr)) if r is not None}
        runs = config["montecarlo.runs"]

        def progress(done: int, total: int):
            self.mc_progress.value = 100.0 * done / total
            return "stop" if stop.is_set() or self._closed.is_set() else None

        self.mc_progress.visible = self.mc_cancel.visible = True
        try:
            values = monte_carlo(
                solution.scenario.problem,
                controllers,
                plant_spec(config),
                runs,
                jobs=1,
                progress=progress,
                keep_paths=MC_PATHS,
            )
        except Exception:  # never take the dashboard down
            log.exception("Monte Carlo failed")
            values = None
        finally:
            self.mc_progress.visible = self.mc_cancel.visible = False
        if values is None or stop.is_set():
            self.mc_results.content = "*Monte Carlo cancelled*" if values is not None else "⚠ Monte Carlo failed"
            return
        self.mc_summary = {name: summarize(v) for name, v in values.items()}
        self.scene.show_bundles({name: v["xy"] for name, v in values.items()})
        done = len(next(iter(values.values()))["cost"])
        seeds = (config["plant.seed"], config["plant.seed"] + done - 1)
        self.mc_results.content = monte_carlo_markdown(self.mc_summary, done, seeds)

    # ---- playback ----------------------------------------------------------------------------

    def _toggle_play(self) -> None:
        self._playing = not self._playing
        self.play.label = "Pause" if self._playing else "Play"
        self.play.icon = viser.Icon.PLAYER_PAUSE if self._playing else viser.Icon.PLAYER_PLAY
        if self._playing and self.time.value >= self.time.max:
            self.time.value = 0.0

    def _on_time(self) -> None:
        with self._lock:
            k = self.scene.set_time(self.time.value)
            now = time.perf_counter()
            if not self._playing or now - self._last_mark > MARK_INTERVAL_S:
                self._last_mark = now
                self.plots.mark(k)

    def _playback_loop(self) -> None:
        period = 1.0 / PLAYBACK_HZ
        while not self._closed.wait(period):
            if not self._playing:
                continue
            t = self.time.value + period * self.speed.value
            if t >= self.time.max:
                t = self.time.max
                self._toggle_play()
            self.time.value = t

    # ---- files -------------------------------------------------------------------------------

    def export_text(self) -> str:
        """The YAML export: the current config, with results when they belong to it."""
        with self._lock:
            solution = self.solution
            results = solution.results() if solution is not None and solution.scenario.config == self.config else None
            return dump_yaml(self.config, results)

    def _on_export(self, event: viser.GuiEvent) -> None:
        payload = self.export_text().encode()
        target = event.client if event.client is not None else self.server
        target.send_file_download("tracktune.yaml", payload, save_immediately=True)

    def _on_save(self) -> None:
        try:
            path = self.access.save_target(self.save_path.value or "tracktune.yaml")
        except AccessError as exc:
            self._report_error(RuntimeError(f"not saved: {exc}"))
            return
        try:
            with self._lock:
                solution = self.solution
                results = solution.results() if solution and solution.scenario.config == self.config else None
                backup = save_yaml(path, self.config, results)
        except OSError as exc:
            self._report_error(RuntimeError(f"save to {path} failed: {exc.strerror or exc}; nothing was written"))
            return
        self.status.content = f"**Saved** {path}" + (f" (previous version kept as {backup.name})" if backup else "")

    def _on_upload(self, event: viser.GuiEvent) -> None:
        file = self.upload.value
        try:
            config = parse_yaml(file.content, source=file.name or "upload")
        except ConfigError as exc:
            self._report_error(exc)
            return
        self._apply_config(config, f"loaded {file.name}")

    # ---- lifetime ----------------------------------------------------------------------------

    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Block until no solve is queued or running (tests, benchmarks)."""
        return self.worker.wait_idle(timeout)

    def close(self) -> None:
        self._closed.set()
        self._mc_stop.set()
        self.worker.close()
        self._player.join(2.0)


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
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if fast.AVAILABLE:  # a long-running server: compile the kernels once, then every horizon uses them
        threading.Thread(target=fast.preload, name="tracktune-kernels", daemon=True).start()
    server = viser.ViserServer(host=host, port=port, verbose=False)
    dashboard = Dashboard(server, config, base_dir, access)
    shown_host = f"[{host}]" if ":" in host else host
    print(f"tracktune dashboard: http://{shown_host}:{server.get_port()}  (Ctrl-C to stop)", flush=True)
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
