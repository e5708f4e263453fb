"""The dashboard's state, without a GUI: the config, the shown solution, the pinned baseline,
undo/redo and the status line. One lock guards it all; every method takes it.

Inputs are *proposed* (`propose`, `replace`); a proposal is accepted (a new revision, to be
solved) or refused (the errors name the keys; nothing changes). The solver publishes a
solution with `accept_solution`, which keeps it only while it belongs to the newest revision,
and a preview (iLQR warm-started, not the config's answer) with `accept_preview`: `shown` is
the preview until a solution of the config replaces it. A preview is never pinned nor exported.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from .config import Config, ConfigError
from .controllers import BY_KEY
from .metrics import plain_markdown, plural, reasons_markdown
from .session import Solution, all_iterations

MAX_HISTORY = 100  # undo steps kept
COALESCE_S = 1.0  # live changes of one setting less than this apart (s) are one undo step (a drag)


class Verdict(Enum):
    ACCEPTED = "accepted"
    UNCHANGED = "unchanged"
    REFUSED = "refused"


@dataclass(frozen=True)
class Outcome:
    """What became of a proposal: `errors` maps keys to messages when refused."""

    verdict: Verdict
    config: Config
    revision: int
    errors: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Snapshot:
    """One undo step: the config and the baseline as they were."""

    config: Config
    baseline: Solution | None


@dataclass(frozen=True)
class Drag:
    """The live changes of one setting being coalesced into one undo step."""

    key: str
    last_at: float  # s, clock time of its last change
    depth: int  # the undo stack's length after its step (another step in between ends the drag)


def error_map(exc: Exception) -> dict[str, str]:
    """`{key: message}` of a `ConfigError` (other errors under the key "")."""
    if isinstance(exc, ConfigError):
        return {key: msg for key, msg in exc.errors}
    return {"": str(exc)}


class DashboardState:
    """Config, solution, baseline, history and status of one dashboard.

    `check(config)` returns the config to accept (e.g. with a path file read into `path.points`)
    or raises `ConfigError` for a config that validates but cannot be used (e.g. an unreadable
    path file); it runs on every proposal before acceptance.
    """

    def __init__(
        self,
        config: Config,
        check: Callable[[Config], Config] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        """`clock()` (s) times the live changes that coalesce into one undo step."""
        self.lock = threading.RLock()
        self._check = check or (lambda config: config)
        self._clock = clock
        self._drag: Drag | None = None  # None: the next change is a new undo step
        self.config = config
        self.revision = 0
        self.solution: Solution | None = None  # the last solution of a config (what exports and pins use)
        self.solution_revision = -1
        self.preview: Solution | None = None  # a preview newer than `solution` (shown until replaced), else None
        self.baseline: Solution | None = None
        self.undo_stack: list[Snapshot] = []
        self.redo_stack: list[Snapshot] = []
        self.refused: dict[str, str] = {}  # key -> why its last typed value was refused (markdown)
        self.notice = ""  # the last user-facing event (saved, loaded, refused, undone), kept until the next one
        self.progress = ""  # what the solver is doing now ("" when idle)

    # ---- inputs ------------------------------------------------------------------------------

    def propose(self, changes: dict[str, Any], what: str = "", live: bool = False) -> Outcome:
        """Apply `changes` ({key: value}) if valid; otherwise refuse them and change nothing.

        `live` marks a slider or choice sent while it moves: consecutive live changes of one
        setting, each less than `COALESCE_S` after the previous one, are one undo step (the value
        before the first, the value after the last). Any other step ends the drag.
        An accepted change clears every refusal (they refer to the config it replaced)."""
        with self.lock:
            try:
                if "path.file" in changes:  # a new path file replaces the points read from the old one
                    changes = {**changes, "path.points": None}
                candidate = self.config.replace(changes)
                if candidate != self.config:
                    candidate = self._check(candidate)
            except ConfigError as exc:
                return self._refuse(exc, changes)
            corrected = [self.refused.pop(key, None) for key in changes] != [None] * len(changes)
            now, one = self._clock(), next(iter(changes)) if len(changes) == 1 else None
            drag = self._drag
            dragging = (
                live and one is not None and drag is not None and drag.key == one
                and now - drag.last_at < COALESCE_S and drag.depth == len(self.undo_stack)
            )
            if candidate == self.config:
                if dragging:
                    self._drag = Drag(one, now, len(self.undo_stack))
                if corrected:  # a good value after a refused one: the refusal no longer applies
                    self.notice = ""
                return Outcome(Verdict.UNCHANGED, self.config, self.revision)
            self.refused.clear()
            outcome = self._accept(candidate, what, record=not dragging)
            top = self.undo_stack[-1] if dragging and self.undo_stack else None
            if top is not None and top.config == self.config and top.baseline is self.baseline:
                self.undo_stack.pop()  # dragged back to where it started: no step (the next change makes one)
            elif live and one is not None:
                self._drag = Drag(one, now, len(self.undo_stack))
            return outcome

    def replace(self, config: Config, what: str) -> Outcome:
        """Replace the whole config (load, reset, undo target), if usable."""
        with self.lock:
            try:
                config = self._check(config)
            except ConfigError as exc:
                return self._refuse(exc, {})
            self.refused.clear()
            if config == self.config:
                self.notice = f"{what} (no change)"
                return Outcome(Verdict.UNCHANGED, config, self.revision)
            return self._accept(config, what)

    def refuse_config(self, exc: ConfigError) -> Outcome:
        """Refuse a whole config that could not be read (a broken upload): say why, change nothing."""
        with self.lock:
            return self._refuse(exc, {})

    def refuse_outside(self, label: str, why: str) -> None:
        """A control outside the config (the playback speed, the tuning budget) refused a value: the
        status says so and the settings' refusals are no longer the latest (none stays marked)."""
        with self.lock:
            self._refuse(ConfigError([(label, why)]), {})

    def correct_outside(self, label: str) -> None:
        """That control took a good value: where the status still says its refusal, it says nothing."""
        with self.lock:
            if self.notice.startswith(f"⚠ Not applied. {reasons_markdown({label: ''})}"):
                self.notice = ""

    def _refuse(self, exc: Exception, changes: dict[str, Any]) -> Outcome:
        errors = error_map(exc)
        self.refused.clear()  # only the latest refusal is marked: older ones do not pile up under their boxes
        for key in changes:  # a refused input is marked at its control (a refused file: in the status only)
            # its own error, or what it clashes with (path.shape 'file' without a path names path.file)
            own = errors.get(key)
            self.refused[key] = plain_markdown(own) if own else reasons_markdown(errors)
        kept = " Kept the last good result." if self.solution is not None else ""
        message = reasons_markdown(errors)
        self.notice = f"⚠ Not applied. {message}.{kept}"
        return Outcome(Verdict.REFUSED, self.config, self.revision, errors)

    def _accept(self, config: Config, what: str, record: bool = True) -> Outcome:
        self._drag = None
        if record:
            self.undo_stack.append(Snapshot(self.config, self.baseline))
            del self.undo_stack[:-MAX_HISTORY]
            self.redo_stack.clear()
        self.config = config
        self.revision += 1
        self.notice = what
        return Outcome(Verdict.ACCEPTED, config, self.revision)

    # ---- history -----------------------------------------------------------------------------

    def undo(self) -> Outcome | None:
        """Go back one change (config or pin); None when there is nothing to undo."""
        return self._travel(self.undo_stack, self.redo_stack, "undone")

    def redo(self) -> Outcome | None:
        return self._travel(self.redo_stack, self.undo_stack, "redone")

    def _travel(self, source: list[Snapshot], target: list[Snapshot], what: str) -> Outcome | None:
        with self.lock:
            if not source:
                return None
            snapshot = source.pop()
            self._drag = None
            target.append(Snapshot(self.config, self.baseline))
            self.baseline = snapshot.baseline
            self.refused.clear()
            if snapshot.config == self.config:
                self.notice = what
                return Outcome(Verdict.UNCHANGED, self.config, self.revision)
            return self._accept(snapshot.config, what, record=False)

    def can(self) -> tuple[bool, bool, bool]:
        """Whether Undo, Redo and Unpin would do something (their buttons are disabled otherwise)."""
        with self.lock:
            return bool(self.undo_stack), bool(self.redo_stack), self.baseline is not None

    # ---- baseline ----------------------------------------------------------------------------

    def pin(self) -> bool:
        """Pin the shown solution as the baseline (an undo step); False when there is none or
        it is a preview (its J is not the config's)."""
        with self.lock:
            if self.solution is None:
                return False
            if self.preview is not None:
                self.notice = "not pinned: the result shown is a preview; pin once the solve of the config is shown"
                return False
            self.undo_stack.append(Snapshot(self.config, self.baseline))
            self.redo_stack.clear()
            self._drag = None
            self.baseline = self.solution
            self.notice = "pinned this result as the baseline"
            return True

    def unpin(self) -> None:
        with self.lock:
            if self.baseline is not None:
                self.undo_stack.append(Snapshot(self.config, self.baseline))
                self.redo_stack.clear()
                self._drag = None
                self.baseline = None
                self.notice = "baseline removed"

    # ---- solutions ---------------------------------------------------------------------------

    def is_current(self, revision: int) -> bool:
        with self.lock:
            return revision == self.revision

    def accept_solution(self, solution: Solution, revision: int) -> bool:
        """Show `solution` if it is of the newest revision (a stale one is dropped)."""
        with self.lock:
            if revision != self.revision:
                return False
            self.solution, self.solution_revision = solution, revision
            self.preview = None
            self.progress = ""
            return True

    def accept_preview(self, solution: Solution, revision: int) -> bool:
        """Show the preview `solution` if it is of the newest revision and that revision's own
        solution has not arrived yet."""
        with self.lock:
            if revision != self.revision or self.solution_revision == revision:
                return False
            self.preview = solution
            return True

    @property
    def shown(self) -> Solution | None:
        """What the views draw: the preview when there is one, else the last solution."""
        with self.lock:
            return self.preview if self.preview is not None else self.solution

    def fail(self, revision: int, message: str) -> bool:
        """The solve of `revision` failed: say so, keep the last good solution (a preview shown
        is dropped: True, the views must be drawn again)."""
        with self.lock:
            if revision != self.revision:
                return False
            kept = " Kept the last good result." if self.solution is not None else ""
            self.notice = f"⚠ {message}.{kept}"
            self.progress = ""
            dropped, self.preview = self.preview is not None, None
            return dropped

    def set_progress(self, revision: int, text: str) -> None:
        with self.lock:
            if revision == self.revision:
                self.progress = text

    def note(self, text: str) -> None:
        with self.lock:
            self.notice = text

    def shown_results(self) -> dict | None:
        """The shown solution's results when they belong to the current config (for exports)."""
        with self.lock:
            s = self.solution
            return s.results() if s is not None and s.scenario.config == self.config else None

    def status_markdown(self) -> str:
        """The status line: solving / solved (with times as in the results table) and the last notice."""
        with self.lock:
            s, lines = self.solution, []
            if self.preview is not None:
                lines.append(
                    "**Preview** (iLQR warm-started from the plan shown before: not the config's J), "
                    f"{'solving the config…' if not self.progress else self.progress}"
                )
            elif self.progress:
                lines.append(f"**Solving…** {self.progress}")
            elif s is not None and self.solution_revision == self.revision:
                lines.append(solved_line(s))
            else:
                lines.append("**Solving…**" + (" (the last result stays until the new one is ready)" if s else ""))
            if self.notice:
                lines.append(self.notice)
            return "  \n".join(lines)


def solved_line(s: Solution) -> str:
    """"Solved in … ms (per controller …)": the same solve times as the results table."""
    parts = [f"{BY_KEY[name].label} {1e3 * r.solve_time_s:.1f} ms" for name, r in s.controllers().items() if r]
    lqr = f"  \n⚠ LQR: {s.lqr_error}" if s.lqr_error else ""
    away = [BY_KEY[name].label for name in s.ran_away()]
    if away:
        lqr += f"  \n⚠ the closed loop of {', '.join(away)} ran away from the path (see Results)"
    runs = s.ilqr.stats.ilqr
    several = runs is not None and len(runs.starts) > 1
    its = plural(all_iterations(s.ilqr), "iLQR iteration") + (" (all runs)" if several else "")
    return f"**Solved** in {1e3 * s.solve_time_s:.1f} ms ({', '.join(parts)}, {its}){lqr}"
