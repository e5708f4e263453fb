"""How metrics are shown, in the CLI's table and the dashboard alike: label and unit, number
format, whether lower is better, and the "better" rule (lowest by more than `BETTER_THRESHOLD`
of every other value). No GUI imports: the CLI loads it without viser."""

from __future__ import annotations

import math
import re
from collections.abc import Collection
from dataclasses import dataclass

from .controllers import BY_KEY

BETTER_THRESHOLD = 0.01  # "better" only when the lowest value beats every other by more than this (relative)


@dataclass(frozen=True)
class Metric:
    """How a metric is shown: `label` with its `unit` (may be empty), format specs of the value
    (`".4f"`) and of differences (default: the value's), whether lower is better (None: not
    compared), and the factor from the stored value to the shown unit (s -> ms: 1e3)."""

    label: str
    unit: str
    spec: str
    lower_is_better: bool | None = True
    delta_spec: str | None = None
    scale: float = 1.0

    @property
    def title(self) -> str:
        return f"{self.label} [{self.unit}]" if self.unit else self.label


METRICS: dict[str, Metric] = {
    "cost": Metric("cost J", "", ".6g", delta_spec=".4g"),
    "cost_state": Metric("J: state error", "", ".4f"),
    "cost_control": Metric("J: control", "", ".4f"),
    "cost_terminal": Metric("J: terminal", "", ".4f"),
    "rms_position_error": Metric("RMS position error", "m", ".4f"),
    "max_position_error": Metric("max position error", "m", ".4f"),
    "final_position_error": Metric("final position error", "m", ".4f"),
    "rms_position_error_after_start": Metric("RMS position error after start", "m", ".4f"),
    "max_position_error_after_start": Metric("max position error after start", "m", ".4f"),
    "rms_heading_error": Metric("RMS heading error", "rad", ".4f"),
    "control_effort": Metric("control effort Σu²·dt", "m²/s, rad²/s", ".3f"),
    "max_track_fraction": Metric("max lateral error / half-width", "", ".3f"),  # with track bounds only
    "knots_outside_track": Metric("knots outside the track", "", "d"),
    "ran_away": Metric("ran away from the path (share of runs)", "", ".3f"),  # Monte Carlo (<= 1000 runs): exact
    "iterations": Metric("iterations (all runs)", "", "d", None),  # iLQR: every start's, the window's too
    "solve_time_s": Metric("solve time", "ms", ".1f", None, scale=1e3),
}
_WORDS = {"rms": "RMS", "k0": "knot 0", "ilqr": "iLQR", "lqr": "LQR", "mpc": "MPC", "p95": "p95"}
NOT_SHOWN = ("status", "error", "reason", "closed_loop", "closed_loop_reason")  # words, shown beside the table
LARGE = 1e7  # values this large are shown in 4 significant digits (a runaway's effort: no 30-digit fixed point)


_MARKDOWN_SPECIAL = re.compile(r"([\\`*_<>&~]|\](?=\())")  # what markdown or HTML would read in plain text


def plain_markdown(text: str) -> str:
    """`text` (a message, a file name) shown as it is in a markdown element: backslashes, backticks, `*`,
    `_`, `&`, `~`, `<`, `>` and a `]` before `(` (a link) escaped (`noise.*, ...` is not italics, a file
    named `<img ...>` or `_v2_` is text, `[a](b)` no link); a range's brackets stay as they are."""
    return _MARKDOWN_SPECIAL.sub(r"\\\1", text)


def reasons_markdown(errors: dict[str, str]) -> str:
    """Refusal reasons as markdown: each key (a setting, an argument, a file's name) as code, its reason
    as plain text (`plain_markdown`), separated by `;`."""
    return "; ".join(f"`{key.replace('`', chr(39))}`: {plain_markdown(why)}" for key, why in errors.items())


def plural(count: int, word: str) -> str:
    """`1 iteration`, `2 iterations`."""
    return f"{count} {word}{'' if count == 1 else 's'}"


def metric(key: str) -> Metric:
    """The display of results key `key`; unknown keys get a label from their words
    (`max_position_error_after_k0` -> "max position error after knot 0 [m]")."""
    if key in METRICS:
        return METRICS[key]
    label = " ".join(_WORDS.get(w, w) for w in key.split("_") if w)
    unit = "m" if "position" in key else "rad" if "heading" in key else ""
    lower = True if re.search(r"error|cost|effort", key) else None
    return Metric(label, unit, ".4f" if unit else ".4g", lower)


def fmt(m: Metric, value: float, spec: str | None = None) -> str:
    """`value` as `m` shows it (in its unit; `spec` instead of `m.spec` where given)."""
    spec = spec or m.spec
    if spec.endswith("d"):
        return format(int(value), spec)
    shown = value * m.scale
    return format(shown, ".4g") if spec.endswith("f") and abs(shown) >= LARGE else format(shown, spec)


def every_run_ran_away(summary: dict[str, dict[str, dict[str, float]]]) -> set[str]:
    """The controllers of a Monte Carlo `summary` (`solvers.montecarlo.summarize` per controller)
    whose every run ran away from the path (the mean of `ran_away` is 1): never "better"."""
    return {name for name, stats in summary.items() if stats.get("ran_away", {}).get("mean", 0.0) == 1.0}


def better(
    m: Metric, values: dict[str, float], threshold: float = BETTER_THRESHOLD, ran_away: Collection[str] = ()
) -> str:
    """The labels of the controllers with the lowest value (those within `threshold` (relative) of
    it or printing equal to it tie), when they beat every other value by more than `threshold` and
    do not print equal to it; "≈" when no controller does; "" when the metric is not compared.
    A controller in `ran_away` (its closed loop diverged) is never better: the others are compared
    among themselves, and only where no runaway's value prints lower than their best (the column never
    contradicts the values); where all ran away, none is. NaN values are not compared."""
    if m.lower_is_better is None or len(values) < 2:
        return ""
    kept = {key: value for key, value in values.items() if key not in ran_away}
    if not kept or any(math.isnan(value) for value in kept.values()):  # none, or one without a value: no verdict
        return ""
    if len(kept) < len(values):  # compared among themselves, where no runaway prints lower than their best
        best_kept = min(kept.values())
        away = [value for key, value in values.items() if key in ran_away and not math.isnan(value)]
        if any(value < best_kept and fmt(m, value) != fmt(m, best_kept) for value in away):
            return ""
        if len(kept) == 1:
            return ", ".join(BY_KEY[key].label for key in kept)
    values = kept
    lowest = min(values.values())

    def close(value: float) -> bool:
        gap = (value - lowest) / max(abs(value), abs(lowest), 1e-300)
        return gap <= threshold or fmt(m, value) == fmt(m, lowest)

    best = [key for key, value in values.items() if close(value)]
    if len(best) == len(values):
        return "≈"
    return ", ".join(BY_KEY[key].label for key in best)


