"""The settings panel, built from the parameter table: one control per setting, in tabs and
folders ordered by what a tuner reaches for first (weights, then solver, then path and plant).

Exact typed input. viser 1.1 sends every keystroke of a number or text box and has no commit
event, so a page script (installed through an `add_html` element, `COMMIT_JS`) stops the
keystrokes of the panel's boxes from reaching viser and instead sends the box's text once,
on Enter or when the box loses focus, through a hidden text handle (the commit channel). The
server parses that text exactly as typed (`1e-8`, `0.05`), validates it, and either applies it
or shows why not under the control, leaving the typed text in the box until the user leaves
it (then the box shows the last good value again). Sliders still send while dragged and
re-solve live. Without the script (e.g. values assigned from Python) `Control.commit` is the
same path. The same script keeps arrow keys on a focused slider from moving the camera.
Sliders outside the config (`CheckedSlider`: the Auto-tune budget, the playback speed) commit
and refuse the same way once registered with `Panel.add_checked`.
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Any

import viser

from .config import Config, coerce
from .metrics import reasons_markdown
from .params import PARAMS, Param

LOG_STEP = 0.01  # log10 units per log-slider step

# tab -> folders in it, in order; a folder of the parameter table not listed lands in "More"
TABS: dict[str, tuple[str, ...]] = {
    "Tune": ("Q: state error weights (each step)", "Qf: terminal state weights", "R: control weights", "iLQR", "LQR"),
    "Path": ("Path", "Start offset", "Timing", "Model"),
    "Plant": (
        "Plant", "Process noise", "Actuator noise", "Sensor noise", "Mismatch", "Control limits", "MPC", "Monte Carlo"
    ),
}
_COST_FOLDERS = {"Q": TABS["Tune"][0], "Qf": TABS["Tune"][1], "R": TABS["Tune"][2]}


def refusal_html(why: str) -> str:
    """The red line under a control that did not take a value: "⚠ not applied: `why`"."""
    return f"<span style='color:#c92a2a'>⚠ not applied: {why}</span>"


@dataclass(frozen=True)
class Display:
    label: str
    folder: str


# labels that say what a setting is (the table's own label is the key's last part with its unit)
_LABELS = {
    "dt": "time step dt [s]",
    "model": "planning model",
    "path.shape": "path shape",
    "path.waypoints": "waypoints N",
    "path.spacing": "waypoint spacing",
    "path.file": "path file name",
    "path.speed": "nominal speed [m/s] (0: from N)",
    "path.speed_profile": "speed profile",
    "path.max_lateral_accel": "max lateral accel. [m/s²]",
    "path.max_accel": "max accel. [m/s²]",
    "path.speed_scale": "file speed × (profile 'file')",
    "path.scale": "coordinate scale ×",
    "path.closed": "closed track",
    "path.laps": "laps (closed track)",
    "path.smoothing": "smoothing tolerance [m]",
    "plant.delay_steps": "command delay [periods]",
    "plant.actuator_lag": "actuator lag τ [s]",
    "initial_offset.dx": "start offset x [m]",
    "initial_offset.dy": "start offset y [m]",
    "initial_offset.dtheta": "start heading offset [rad]",
    "lqr.mode": "LQR gains",
    "ilqr.tolerance": "rel. cost tolerance",
    "ilqr.gradient_tolerance": "gradient tolerance",
    "ilqr.max_iterations": "max iterations",
    "ilqr.ddp": "DDP (2nd-order terms)",
    "ilqr.init": "initial guess",
    "plant.kind": "plant",
    "plant.substeps": "RK4 substeps / period",
    "plant.mismatch.v_scale": "v scale (wheel radius)",
    "plant.mismatch.omega_scale": "omega scale (track width)",
    "plant.limits.enabled": "saturate controls",
    "plant.limits.v_max": "|v| limit [m/s]",
    "plant.limits.omega_max": "|omega| limit [rad/s]",
    "plant.seed": "noise seed",
    "mpc.enabled": "run MPC",
    "mpc.horizon": "MPC horizon [steps]",
    "montecarlo.enabled": "run Monte Carlo",
    "montecarlo.runs": "Monte Carlo runs",
}


def display(p: Param) -> Display:
    """Label and folder of a setting."""
    parts = p.key.split(".")
    if parts[0] == "cost":
        return Display(p.label, _COST_FOLDERS[parts[1]])
    if parts[0] == "initial_offset":
        return Display(_LABELS.get(p.key, p.label), "Start offset")
    if parts[:2] == ["plant", "process_noise"]:
        return Display(f"σ {parts[2]} [{p.unit} per step]" if p.unit else f"σ {parts[2]}", "Process noise")
    if parts[:2] == ["plant", "actuator_noise"]:
        return Display(f"σ {parts[2]} [{p.unit}]" if p.unit else f"σ {parts[2]}", "Actuator noise")
    if parts[:2] == ["plant", "sensor_noise"]:
        return Display(f"σ {parts[2]} [{p.unit}]" if p.unit else f"σ {parts[2]}", "Sensor noise")
    if parts[:2] == ["plant", "mismatch"]:
        return Display(_LABELS.get(p.key, p.label), "Mismatch")
    if parts[:2] == ["plant", "limits"]:
        return Display(_LABELS.get(p.key, p.label), "Control limits")
    if parts[0] == "path" and len(parts) == 3:  # a shape's parameter: "bell incline [deg]"
        name = parts[2].removesuffix("_deg").replace("_", " ")
        return Display(f"{parts[1].replace('_', ' ')} {name}" + (f" [{p.unit}]" if p.unit else ""), "Path")
    return Display(_LABELS.get(p.key, p.label), p.group)


def format_value(p: Param, value: Any) -> str:
    """How a box shows a value: as typed would read it back (`1e-08`, `0.05`, `200`)."""
    if value is None:
        return ""
    if p.kind == "int":
        return str(int(value))
    if p.kind == "float":
        return f"{value:.6g}"
    if p.kind == "bool":
        return "true" if value else "false"  # as in the YAML
    return str(value)


def parse_text(p: Param, text: str) -> Any:
    """The typed text as the config's raw value: numbers as float (the config checks the type
    and range), an empty box as null."""
    text = text.strip()
    if p.kind in ("float", "int"):
        if not text:
            return None
        try:
            return float(text.replace("−", "-"))
        except ValueError:
            return text  # the config says why it is not a number
    return text or None


def log_bounds(p: Param) -> tuple[float, float]:
    """Log slider range in log10 units; a zero minimum maps to 7 decades below the maximum."""
    hi = math.log10(p.max)
    return (math.log10(p.min) if p.min > 0 else hi - 7.0), hi


class Control:
    """The handles of one setting: `main` (the typed / chosen value), for a log-scale setting
    also `log_slider` (drag, live), and `message` (why a typed value was refused)."""

    def __init__(self, gui: viser.GuiApi, p: Param, value: Any, on_value: Callable[[str, Any, str], None]):
        self.param = p
        self.display = display(p)
        self._on_value = on_value
        self._quiet = threading.local()
        hint = f"{p.help}. Allowed: {p.range_text()}. Default: {format_value(p, p.default) or 'null'}"
        label = self.display.label
        self.log_slider = None
        self.typed = p.kind in ("float", "int", "text")  # its box commits through the page script
        if p.kind == "bool":
            self.main = gui.add_checkbox(label, bool(value), hint=hint)
        elif p.kind == "choice":
            self.main = gui.add_dropdown(label, p.choices, initial_value=value, hint=hint)
        elif p.kind == "text" or p.log or p.box:
            self.main = gui.add_text(label, format_value(p, value), hint=hint)
            if p.log:
                lo, hi = log_bounds(p)
                marks = tuple((float(e), f"{10.0**e:g}") for e in range(math.ceil(lo), math.floor(hi) + 1, 2))
                self.log_slider = gui.add_slider(
                    "", lo, hi, LOG_STEP, self._to_log(value), marks=marks, hint=f"drag: {label} on a log scale"
                )
                self.log_slider.on_update(lambda event: self._slid(event))
        elif p.kind == "int":
            shown = int(value if value is not None else p.min)
            self.main = gui.add_slider(label, int(p.min), int(p.max), 1, shown, hint=hint)
        else:
            self.main = gui.add_slider(label, p.min, p.max, p.step, float(value), hint=hint)
        self.message = gui.add_markdown("", visible=False)
        self.main.on_update(lambda event: self._changed(event))
        self.label = label

    @property
    def uuid(self) -> str:
        return self.main._impl.uuid

    # ---- from the browser ----------------------------------------------------------------------

    def _changed(self, event) -> None:
        if getattr(self._quiet, "on", False):
            return
        value = self.main.value
        if self.param.kind in ("text", "float", "int") and isinstance(value, str):
            value = parse_text(self.param, value)
            self._on_value(self.param.key, value, "typed")
        else:
            self._on_value(self.param.key, value, "live")  # a slider dragged, a box chosen

    def _slid(self, event) -> None:
        if getattr(self._quiet, "on", False):
            return
        self._on_value(self.param.key, float(f"{10 ** self.log_slider.value:.4g}"), "live")

    def commit(self, text: str, how: str = "enter") -> None:
        """Apply typed `text`; `how` is "enter", "blur" (leaving the box with new text) or "leave"
        (leaving it after Enter committed the text: nothing is applied again)."""
        self._on_value(self.param.key, parse_text(self.param, text), how)

    def effect_text(self) -> str:
        """The text of the value in effect, as the box shows it (the page's typed text is not sent
        to the server: `main` holds what the server last showed)."""
        value = self.main.value
        return value if isinstance(value, str) else format_value(self.param, value)

    # ---- to the browser ------------------------------------------------------------------------

    def _to_log(self, value: float) -> float:
        lo, hi = log_bounds(self.param)
        return float(min(max(math.log10(value) if value > 0 else lo, lo), hi))

    def show(self, value: Any, default: Any, refused: str | None, keep_text: bool = False) -> None:
        """Display `value` (unless `keep_text`: the box keeps what was typed), the modified marker
        (vs `default`) and a refusal message."""
        self._quiet.on = True
        try:
            p = self.param
            if p.kind == "text" or p.log or p.box:
                shown: Any = format_value(p, value)
            elif p.kind == "int":
                shown = int(value if value is not None else p.min)
            elif p.kind == "float":
                shown = float(value)
            else:
                shown = value
            if self.main.value != shown and not keep_text:
                self.main.value = shown
            if self.log_slider is not None:
                log_value = self._to_log(value)
                if abs(self.log_slider.value - log_value) > 0.5 * LOG_STEP:  # leave a dragged slider be
                    self.log_slider.value = log_value
            label = self.label + (" ●" if value != default else "")
            if self.main.label != label:
                self.main.label = label
            text = refusal_html(f"{refused}; kept {format_value(p, value)}") if refused else ""
            if self.message.content != text:
                self.message.content = text
            self.message.visible = bool(refused)
        finally:
            self._quiet.on = False

    @property
    def visible(self) -> bool:
        return self.main.visible

    @visible.setter
    def visible(self, flag: bool) -> None:
        for handle in (self.main, self.log_slider):
            if handle is not None and handle.visible != flag:
                handle.visible = flag
        if not flag:
            self.message.visible = False


class CheckedSlider:
    """A slider outside the config (the Auto-tune budget, the playback speed) that refuses a value
    out of `param`'s range the way a setting does: the reason under it, naming the field and its
    range, and the last good value kept (viser's box alone clamps silently on blur, or takes a value
    past its slider's end). Its box commits through the panel's page script once registered with
    `Panel.add_checked`; `value` is the last good value. Its label is `param.key`, its tooltip
    `param.help` and the range."""

    def __init__(self, gui: viser.GuiApi, param: Param, on_change: Callable[[Any], None] | None = None):
        self.param, self.label = param, param.key
        self._lock = threading.RLock()
        self._quiet = threading.local()
        self._good = coerce(param, param.default)
        self._on_change = on_change  # called with each good value taken (outside the lock)
        self.on_refused: Callable[[], None] | None = None  # called after it shows a refusal (set by the dashboard)
        self.on_corrected: Callable[[], None] | None = None  # called when a good value takes a refusal away (likewise)
        self.refusal = ""  # why the last refused value was refused
        self.revert: Callable[[str], None] | None = None  # show a text in the box (set by the panel)
        self.main = gui.add_slider(self.label, param.min, param.max, param.step, self._good, hint=self._hint())
        self.message = gui.add_markdown("", visible=False)
        self.main.on_update(lambda _: self._changed())

    def _hint(self) -> str:
        allowed = f"Allowed: {self.param.range_text()}"
        return f"{self.param.help}. {allowed}" if self.param.help else allowed

    @property
    def max(self) -> float:
        return self.param.max

    def set_range(self, high: float, step: float) -> None:
        """A new upper bound and step (the playback time: the run's duration and dt); a value beyond it
        goes back to the lower bound (the start of the new run)."""
        with self._lock:
            if (high, step) != (self.param.max, self.param.step):  # every solve asks; the GUI hears of changes only
                self.param = replace(self.param, max=high, step=step)
                self.main.max, self.main.step, self.main.hint = high, step, self._hint()
            moved = self._good > high
            if moved:
                self._keep(self.param.min)
        if moved:
            self._changed_to(self.param.min)

    def advance(self, by: float) -> bool:
        """Move the value `by` up, to the upper bound at most (a playback step: read and written under
        the lock, so a `set_range` between cannot make it refuse); whether it is at the bound."""
        with self._lock:
            value = min(self._good + by, self.param.max)
            self._keep(value)
        self._changed_to(value)
        return value >= self.param.max

    def clear_refusal(self) -> None:
        """Take the refusal mark away (a later refusal elsewhere is the one marked)."""
        with self._lock:
            if self.message.visible:
                self.message.visible = False

    @property
    def uuid(self) -> str:
        return self.main._impl.uuid

    @property
    def value(self) -> Any:
        return self._good

    @value.setter
    def value(self, value: Any) -> None:
        self._take(value, "live")

    def _changed(self) -> None:
        if not getattr(self._quiet, "on", False):
            self._take(self.main.value, "live")

    def commit(self, text: str, how: str = "enter") -> None:
        """Typed `text` (see `Control.commit`)."""
        if how == "leave":
            if self.message.visible and self.revert is not None:
                self.revert(format_value(self.param, self._good))
            return
        self._take(parse_text(self.param, text), how)

    def effect_text(self) -> str:
        """The text of the value in effect (the last good one)."""
        return format_value(self.param, self._good)

    def _take(self, raw: Any, how: str) -> None:
        with self._lock:
            try:
                value = coerce(self.param, raw)
            except ValueError as exc:
                self.refusal = str(exc)
                self.message.content = refusal_html(reasons_markdown({self.label: self.refusal}))
                self.message.visible = True
                if how == "live":  # a slider or a value from Python: back to the last good value at once
                    self._show(self._good)
                elif how == "blur" and self.revert is not None:
                    self.revert(format_value(self.param, self._good))
                refused = True
            else:
                refused, corrected = False, self.message.visible
                if corrected:
                    self.message.visible = False  # first: whoever sees the new value sees no refusal
                self._keep(value)
        # the callbacks outside the lock: they may take the caller's locks
        if refused:
            if self.on_refused is not None:
                self.on_refused()
            return
        if corrected and self.on_corrected is not None:
            self.on_corrected()
        self._changed_to(value)

    def _keep(self, value: Any) -> None:
        """Take `value` as the last good one and show it (under the lock)."""
        self._good = value
        self._show(value)

    def _changed_to(self, value: Any) -> None:
        """Tell `on_change` (outside the lock: it may take the caller's locks)."""
        if self._on_change is not None:
            self._on_change(value)

    def _show(self, value: Any) -> None:
        self._quiet.on = True
        try:
            if self.main.value != value:
                self.main.value = value
        finally:
            self._quiet.on = False


# While a box has the focus no tooltip shows: a tooltip opens over the row above the hovered
# control, which is where the box being edited is when the pointer rests below it.
PAGE_CSS = "body:has(#root input:focus) .mantine-Tooltip-tooltip { display: none !important; }"

COMMIT_JS = r"""
(function () {
  var PAGE_CSS = %(page_css)s;
  var IDS = %(ids)s, CHANNEL = %(channel)s, SLIDERS = %(sliders)s, CROWDED = %(crowded)s;
  // a log slider: no number box beside it (the box above is the weight) and no value label while
  // dragged (it would show the exponent, 3.01, while the box reads 1023)
  var css = SLIDERS.map(function (id) {
    return '[id="' + id + '"] ~ div, [id="' + id + '"] .mantine-Slider-label { display: none !important; }';
  })
    .concat(CROWDED.map(function (id) { return '[id="' + id + '"] { margin-bottom: 0.9rem; }'; }))
    .concat([PAGE_CSS]).join('\n');
  var style = document.getElementById('tt-style') || document.head.appendChild(document.createElement('style'));
  style.id = 'tt-style'; style.textContent = css;
  if (window.__ttCommit) { window.__ttCommit.ids = new Set(IDS); window.__ttCommit.channel = CHANNEL; return; }
  var st = window.__ttCommit = { ids: new Set(IDS), channel: CHANNEL, n: 0, orig: new WeakMap(), sent: new WeakMap() };
  function uuidOf(el) {
    for (var e = el, i = 0; e && i < 12; e = e.parentElement, i++) {
      var l = e.querySelector && e.querySelector('label[for]');
      if (l) return l.htmlFor;
    }
    return null;
  }
  function box(ev) {
    var t = ev.target;
    if (!t || t.tagName !== 'INPUT' || t.type === 'checkbox' || t.readOnly) return null;
    var id = uuidOf(t);
    return id && st.ids.has(id) ? { input: t, id: id } : null;
  }
  function send(b, how) {
    var m = window.__viserMutable;
    if (!m || !m.sendMessage) return;
    st.n += 1;
    m.sendMessage({ type: 'GuiUpdateMessage', uuid: st.channel,
      updates: { value: JSON.stringify({ id: b.id, text: b.input.value, how: how, n: st.n, at: Date.now() }) } });
  }
  function setText(input, text) {
    Object.getOwnPropertyDescriptor(HTMLInputElement.prototype, 'value').set.call(input, text);
  }
  function inputOf(id) {
    var l = document.querySelector('label[for="' + id + '"]');
    for (var e = l; e; e = e.parentElement) {
      var input = e.querySelector('input:not([type=checkbox]):not([type=hidden])');
      if (input) return input;
    }
    return null;
  }
  // the server shows `text` in a box where it has not the focus
  st.revert = function (id, text) {
    var input = inputOf(id);
    if (input && document.activeElement !== input) setText(input, text);
  };
  // the server's answer to Enter: `text` is the value in effect, what Escape puts back from now on
  st.settle = function (id, text) {
    var input = inputOf(id);
    if (input) st.orig.set(input, text);
  };
  ['input', 'change'].forEach(function (type) {
    window.addEventListener(type, function (ev) { if (box(ev)) ev.stopImmediatePropagation(); }, true);
  });
  window.addEventListener('focusin', function (ev) {
    var b = box(ev);
    if (b) st.orig.set(b.input, b.input.value);
  }, true);
  window.addEventListener('keydown', function (ev) {
    var b = box(ev);
    if (!b) return;
    if (ev.key === 'Enter') { send(b, 'enter'); st.sent.set(b.input, b.input.value); }
    else if (ev.key === 'Escape' && st.orig.has(b.input)) { setText(b.input, st.orig.get(b.input)); }
    else if (ev.key === 'ArrowUp' || ev.key === 'ArrowDown') { ev.stopImmediatePropagation(); }
  }, true);
  window.addEventListener('focusout', function (ev) {
    var b = box(ev);
    if (!b) return;
    // leaving a box whose text was committed by Enter commits nothing again (it would race a click,
    // e.g. Undo): 'leave' only lets a refused box show the last good value
    if (b.input.value === st.sent.get(b.input)) send(b, 'leave');
    else if (b.input.value !== st.orig.get(b.input)) send(b, 'blur');
    st.sent.delete(b.input);
  }, true);
  var root = document.getElementById('root');
  ['keydown', 'keyup'].forEach(function (type) {
    root.addEventListener(type, function (ev) {
      if (ev.target && ev.target.closest && ev.target.closest('[role=slider]')) ev.stopPropagation();
    });
  });
})();
"""


def script_html(js: str) -> str:
    """An element that runs `js` when rendered (viser's `add_html` sets innerHTML, which runs an
    image's onerror handler but not a <script>)."""
    return f'<img src="data:," alt="" style="display:none" onerror="{_attr(js)}">'


def _attr(js: str) -> str:
    return js.replace("&", "&amp;").replace('"', "&quot;").replace("<", "&lt;").replace(">", "&gt;")


NOTHING_MODIFIED = "*Every setting is at its default.*"


def modified_title(count: int) -> str:
    """The title of the "Modified settings" folder for `count` modified settings."""
    return f"Modified settings ({count or 'none'})"


class Panel:
    """All controls, in tabs and folders, plus the commit channel."""

    def __init__(self, gui: viser.GuiApi, config: Config, on_value: Callable[[str, Any, str], None]):
        self.gui = gui
        self.controls: dict[str, Control] = {}
        self.folders: dict[str, Any] = {}
        by_folder: dict[str, list[Param]] = {}
        for p in PARAMS.values():
            if p.kind != "points":  # inline points come from an upload
                by_folder.setdefault(display(p).folder, []).append(p)
        # always shown (collapsed), its count in the title: the tabs below never move when a setting changes
        with gui.add_folder(modified_title(0), expand_by_default=False) as self.modified:
            self.modified_list = gui.add_markdown(NOTHING_MODIFIED)
            self.modified_pick = gui.add_dropdown("setting", ("-",), initial_value="-", visible=False)
            self.modified_reset = gui.add_button(
                "Reset it to its default", icon=viser.Icon.ARROW_BACK_UP, visible=False
            )
        listed = {f for folders in TABS.values() for f in folders}
        extra = tuple(f for f in by_folder if f not in listed)
        self.tabs = gui.add_tab_group()
        self.tab_handles: dict[str, Any] = {}  # tab -> the tab handle, to add buttons (upload path)
        for tab_name, folders in {**TABS, **({"More": extra} if extra else {})}.items():
            tab = self.tabs.add_tab(tab_name)
            self.tab_handles[tab_name] = tab
            with tab:
                for folder in folders:
                    if folder not in by_folder:
                        continue
                    with gui.add_folder(folder) as handle:
                        self.folders[folder] = handle
                        for p in by_folder[folder]:
                            self.controls[p.key] = Control(gui, p, config[p.key], on_value)
        self.channel = gui.add_text("commit channel", "", visible=False)
        # viser's pool runs callbacks concurrently and reads `.value` late, so two quick commits
        # could be read as one: each commit is read on viser's event loop, in arrival order, and
        # applied in that order on one thread of ours.
        self._commits = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tracktune-commits")

        async def read_commit(event) -> None:
            self._commits.submit(self._on_commit, event.target.value)

        self.channel.on_update(read_commit)
        # the boxes the page script commits: the settings' and the checked sliders' (`add_checked`)
        self._by_uuid: dict[str, Control | CheckedSlider] = {c.uuid: c for c in self.controls.values() if c.typed}
        self.script = gui.add_html(self._script())
        self.reverts = gui.add_html("")  # server -> page: show the last good value in a left box
        self.settles = gui.add_html("")  # server -> page: the value in effect after Enter (for Escape)
        self._script_n = 0

    def _script(self) -> str:
        ids = json.dumps(sorted(self._by_uuid))
        sliders = json.dumps(sorted(c.log_slider._impl.uuid for c in self.controls.values() if c.log_slider))
        crowded = json.dumps(sorted(c.log_slider._impl.uuid for c in self.crowded()))
        js = COMMIT_JS % {
            "ids": ids, "channel": json.dumps(self.channel._impl.uuid), "sliders": sliders, "crowded": crowded,
            "page_css": json.dumps(PAGE_CSS),
        }
        return script_html(js)

    def add_checked(self, *sliders: CheckedSlider) -> None:
        """Commit the boxes of `sliders` (built anywhere on this GUI) through the page script too."""
        for slider in sliders:
            self._by_uuid[slider.uuid] = slider
            slider.revert = lambda text, uuid=slider.uuid: self._revert_box(uuid, text)
        self.script.content = self._script()

    def crowded(self) -> list[Control]:
        """The settings whose log slider is followed, in its folder, by a slider row (`max iterations`
        after `gradient tolerance`): a slider row's track sits high in its row, against the tick labels
        that hang under the log slider, so those log sliders get room below them."""
        out, previous = [], None
        for control in self.controls.values():
            folder = control.display.folder
            if previous is not None and previous.display.folder == folder and previous.log_slider is not None:
                if control.log_slider is None and control.param.kind in ("int", "float"):
                    out.append(previous)
            previous = control
        return out

    def show_modified(self, config: Config) -> None:
        """List the settings that differ from their defaults (each can be reset from here)."""
        keys = [key for key in self.controls if config[key] != PARAMS[key].default]
        if self.modified.label != modified_title(len(keys)):
            self.modified.label = modified_title(len(keys))
        for handle in (self.modified_pick, self.modified_reset):
            if handle.visible != bool(keys):
                handle.visible = bool(keys)
        lines = [
            f"- {self.controls[k].display.folder} › {self.controls[k].label}: {format_value(PARAMS[k], config[k])} "
            f"(default {format_value(PARAMS[k], PARAMS[k].default)})"
            for k in keys
        ]
        text = "\n".join(lines) or NOTHING_MODIFIED
        if self.modified_list.content != text:
            self.modified_list.content = text
        options = tuple(keys) or ("-",)
        if tuple(self.modified_pick.options) != options:
            self.modified_pick.options = options
            if self.modified_pick.value not in options:
                self.modified_pick.value = options[0]

    def _on_commit(self, payload: str) -> None:
        try:
            message = json.loads(payload)
            control = self._by_uuid[message["id"]]
            text = str(message["text"])
        except (ValueError, KeyError, TypeError):
            return
        how = message.get("how")
        how = how if how in ("blur", "leave") else "enter"
        control.commit(text, how)
        if how == "enter":  # the box keeps the focus: what Escape puts back is the value in effect now
            self._run_in_page(self.settles, f"settle({json.dumps(message['id'])}, {json.dumps(control.effect_text())})")

    def close(self) -> None:
        self._commits.shutdown(wait=True)

    def revert(self, key: str, text: str) -> None:
        """Show `text` in the box of `key` in every page where it does not have the focus."""
        self._revert_box(self.controls[key].uuid, text)

    def _revert_box(self, uuid: str, text: str) -> None:
        self._run_in_page(self.reverts, f"revert({json.dumps(uuid)}, {json.dumps(text)})")

    def _run_in_page(self, element: viser.GuiHtmlHandle, call: str) -> None:
        """Call `window.__ttCommit.<call>` in every page, through `element` (one per kind of call, so that
        a revert and a settle sent together do not replace each other)."""
        self._script_n += 1
        script = script_html(f"window.__ttCommit && window.__ttCommit.{call}")
        element.content = script.replace("<img ", f'<img data-n="{self._script_n}" ', 1)
