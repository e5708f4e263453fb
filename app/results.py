"""What the dashboard says about a solution: the results table (values, differences, "better"
beyond a stated threshold, deltas against a pinned baseline), the Monte Carlo table, the
legend, the cost split by term and the trajectories as CSV.

Controllers are iterated from `Solution.controllers()` (in `app.controllers.CONTROLLERS`
order); metric labels come from the one table `METRICS`, with a readable fallback for keys it
does not know.
"""

from __future__ import annotations

import io
from collections.abc import Collection

import numpy as np

from solvers import TrackingProblem

from .controllers import BY_KEY, CONTROLLERS, REFERENCE_COLOR
from .metrics import BETTER_THRESHOLD, METRICS, NOT_SHOWN, Metric, better, every_run_ran_away, fmt, metric
from .scene import BASELINE_COLOR, BUNDLE_LIGHTEN, hex_color, lighten, line_px
from .session import Solution


def cost_terms(problem: TrackingProblem, X: np.ndarray, U: np.ndarray) -> dict[str, np.ndarray]:
    """J split by term and knot, each `(N,)`: `state` = 1/2 dx_k' Q dx_k and `control` =
    1/2 du_k' R du_k for k < N-1 (0 at the last knot), `terminal` = 1/2 dx' Qf dx at the last
    knot (0 before). Their total is `problem.cost(X, U)`. `X: (N, n)`, `U: (N-1, m)`."""
    dX, dU = X - problem.r, U - problem.ur
    N = len(X)
    state, control, terminal = np.zeros(N), np.zeros(N), np.zeros(N)
    state[:-1] = 0.5 * np.einsum("ki,ij,kj->k", dX[:-1], problem.Q, dX[:-1])
    control[:-1] = 0.5 * np.einsum("ki,ij,kj->k", dU, problem.R, dU)
    terminal[-1] = 0.5 * dX[-1] @ problem.Qf @ dX[-1]
    return {"state": state, "control": control, "terminal": terminal}


def _values(solution: Solution) -> dict[str, dict[str, float]]:
    """Per controller that ran: its results (`Solution.results()`) and its cost by term."""
    problem = solution.scenario.problem
    out, results = {}, solution.results()
    for key, result in solution.controllers().items():
        if result is None:
            continue
        terms = {f"cost_{t}": float(v.sum()) for t, v in cost_terms(problem, result.states, result.controls).items()}
        res = results[key]
        numbers = {k: v for k, v in res.items() if k not in NOT_SHOWN and isinstance(v, int | float)}
        out[key] = numbers | terms
    return out


def _order(keys) -> list[str]:
    """Known metrics in `METRICS` order, then the others as given."""
    keys = list(dict.fromkeys(keys))
    return [k for k in METRICS if k in keys] + [k for k in keys if k not in METRICS]


def _delta(m: Metric, value: float, base: float) -> str:
    """`value - base` and its relative size, or "=" when both print equal."""
    if fmt(m, value) == fmt(m, base):
        return "="
    diff = fmt(m, value - base, "+" + (m.delta_spec or m.spec))
    rel = f"{100 * (value - base) / abs(base):+.1f}%" if base != 0 else "n/a"
    return f"{diff}<br>{rel}"


def _table(
    rows: list[tuple[str | tuple[str, ...], Metric, dict[str, float], dict[str, float] | None]],
    controllers: list[str],
    pinned: bool,
    threshold: float,
    first_header: tuple[str, ...] = ("metric",),
    ran_away: Collection[str] = (),
) -> list[str]:
    """Markdown rows: per row its leading cells, each controller's value (and delta against the
    pin), the difference of each later controller from the first, and "better" (never a
    controller in `ran_away`, whose closed loop ran away from the path)."""
    base = controllers[0]
    header = [*first_header]
    for key in controllers:
        header.append(BY_KEY[key].label)
        if pinned:
            header.append(f"{BY_KEY[key].label} vs pin")
    header += [f"{BY_KEY[key].label} − {BY_KEY[base].label}" for key in controllers[1:]]
    header.append("better")
    align = "|" + "---|" * len(first_header) + "---:|" * (len(header) - len(first_header) - 1) + ":---:|"
    lines = [f'<div class="{TABLE_CLASS}">', "", "| " + " | ".join(header) + " |", align]
    for lead, m, values, pins in rows:
        cells = [lead] if isinstance(lead, str) else list(lead)
        for key in controllers:
            cells.append(fmt(m, values[key]) if key in values else "-")
            if pinned:
                ok = pins is not None and key in pins and key in values and m.lower_is_better is not None
                cells.append(_delta(m, values[key], pins[key]) if ok else "")
        compared = m.lower_is_better is not None and base in values
        for key in controllers[1:]:
            cells.append(_delta(m, values[key], values[base]) if compared and key in values else "")
        cells.append(better(m, {k: v for k, v in values.items() if k in controllers}, threshold, ran_away))
        lines.append("| " + " | ".join(cells) + " |")
    return [*lines, "", "</div>"]


TABLE_CLASS = "tt-table"
# the tables' look: numbers in tabular figures, right-aligned and never broken inside, each cell
# padded so that adjacent columns keep apart; the row labels (first column) wrap instead
TABLE_CSS = f"""
.{TABLE_CLASS} table {{ font-size: 0.78rem; font-variant-numeric: tabular-nums; border-collapse: collapse; }}
.{TABLE_CLASS} th, .{TABLE_CLASS} td {{ padding: 2px 5px !important; vertical-align: top; }}
.{TABLE_CLASS} td:first-child, .{TABLE_CLASS} th:first-child {{ padding-left: 0 !important; }}
.{TABLE_CLASS} td:not(:first-child) {{ white-space: nowrap; }}
.{TABLE_CLASS} th {{ white-space: normal; text-align: right !important; line-height: 1.2; }}
.{TABLE_CLASS} th:first-child {{ text-align: left !important; }}
.{TABLE_CLASS} th:last-child {{ text-align: center !important; }}
"""


def table_style_html() -> str:
    """A style element for the page (viser's `add_html`): how every table of this module looks."""
    return f"<style>{TABLE_CSS}</style>"


def _caption(threshold: float) -> str:
    return (
        f"<small>differences: later controller − first (relative to the first); vs pin: current − pinned; "
        f"**better**: lowest by more than {100 * threshold:g}% of every other value "
        f"(ties listed; ≈: all within it)</small>"
    )


PREVIEW_NOTE = (
    "**Preview**: iLQR warm-started from the plan shown before this change, so its J depends on that "
    "history; the solve of the config (what `tracktune solve` gives) replaces it."
)


def results_markdown(solution: Solution, baseline: Solution | None, threshold: float = BETTER_THRESHOLD) -> str:
    """The results table of `solution`: per metric (every key of the controllers' metrics, plus
    J split by term) the value per controller, the difference and relative difference from the
    first controller, "better" beyond `threshold`; with a pinned `baseline`, each controller's
    delta (and %) against it."""
    values = _values(solution)
    pins = _values(baseline) if baseline is not None else None
    controllers = list(values)
    title = []
    if solution.preview:
        title.append(PREVIEW_NOTE)
    if solution.lqr_error:
        title.append(f"⚠ LQR: {solution.lqr_error}")
    if not controllers:
        return "\n\n".join(title)
    keys = _order(k for v in values.values() for k in v)
    # J weighs the errors by the weights it was solved with: a pin solved with other weights is not compared on J
    other_weights = baseline is not None and not _same_weights(solution.scenario.problem, baseline.scenario.problem)
    rows = []
    for key in keys:
        m = metric(key)
        per = {c: values[c][key] for c in controllers if key in values[c]}
        pin = {c: pins[c][key] for c in pins if key in pins[c]} if pins is not None else None
        if other_weights and key.startswith("cost"):
            pin = None
        rows.append((m.title, m, per, pin))
    ran_away = solution.ran_away()
    lines = _table(rows, controllers, pins is not None, threshold, ran_away=ran_away)
    if other_weights:
        lines += ["", "<small>vs pin: the J rows are not compared: the pin was solved with other weights Q, R, Qf "
                  "(each J weighs the errors by its own); the error and effort rows are.</small>"]
    status = " · ".join(
        f"{BY_KEY[k].label}: {r.status}" + (", closed loop diverged" if k in ran_away else "")
        for k, r in solution.controllers().items()
        if r is not None
    )
    lines += ["", f"<small>status: {status}</small>", "", _caption(threshold)]
    for key, reason in ran_away.items():
        label = BY_KEY[key].label
        lines.append(f"\n⚠ {label}'s closed loop ran away: {reason}; its numbers are a runaway's, never better")
    undefined = list(solution.lqr.stats.lqr.undefined_knots) if solution.lqr else None
    if undefined:
        lines.append(f"\nLQR undefined at knots {undefined} (held the previous gain)")
    return "\n".join(title + lines)


def _same_weights(a: TrackingProblem, b: TrackingProblem) -> bool:
    """Whether two problems' costs weigh errors alike (Q, R, Qf equal)."""
    return all(x.shape == y.shape and np.array_equal(x, y) for x, y in ((a.Q, b.Q), (a.R, b.R), (a.Qf, b.Qf)))


def monte_carlo_markdown(
    summary: dict[str, dict],
    runs: int,
    seeds: tuple[int, int],
    baseline_summary: dict | None = None,
    threshold: float = BETTER_THRESHOLD,
) -> str:
    """The Monte Carlo table: `summary[controller][metric]` = {"mean", "p95", "worst"} (as from
    `solvers.montecarlo.summarize`) of `runs` runs with seeds `seeds[0]..seeds[1]`; per metric
    and statistic the value per controller, the difference from the first, "better" beyond
    `threshold`, and with `baseline_summary` each controller's delta against it."""
    controllers = [c.key for c in CONTROLLERS if c.key in summary]
    if not controllers:
        return ""
    keys = _order(k for key in controllers for k in summary[key])
    rows = []
    for key in keys:
        m = metric(key)
        for i, stat in enumerate(("mean", "p95", "worst")):
            per = {c: summary[c][key][stat] for c in controllers if key in summary[c]}
            pin = None
            if baseline_summary is not None:
                pin = {c: baseline_summary[c][key][stat] for c in baseline_summary if key in baseline_summary[c]}
            rows.append(((m.title if i == 0 else "", stat), m, per, pin))
    head = f"**Monte Carlo**: {runs} runs on the noisy plant, seeds {seeds[0]}..{seeds[1]}"
    lines = _table(
        rows, controllers, baseline_summary is not None, threshold, ("metric", "stat"), every_run_ran_away(summary)
    )
    return "\n".join([head, "", *lines, "", _caption(threshold)])


def legend_html(controllers: Collection[str] | None = None, pinned: bool = True, monte_carlo: bool = True) -> str:
    """The scene's legend of what it shows: reference, each controller of `controllers` (keys; None:
    every one) with its nested line width, the pinned baseline and the Monte Carlo bundles."""
    def bar(color: str, px: float, style: str = "solid") -> str:
        return (
            f'<span style="display:inline-block;width:26px;height:0;border-top:{max(2.0, px / 2):.0f}px {style} '
            f'{color};vertical-align:middle;margin:0 4px 0 8px"></span>'
        )

    items = [bar(hex_color(REFERENCE_COLOR), 2) + "reference"]
    items += [bar(hex_color(c.color), line_px(i)) + c.label for i, c in enumerate(CONTROLLERS)
              if controllers is None or c.key in controllers]  # fmt: skip
    if pinned:
        items.append(bar(hex_color(BASELINE_COLOR), 8, "dashed") + "pinned")
    if monte_carlo:
        items.append(bar(hex_color(lighten(CONTROLLERS[0].color, BUNDLE_LIGHTEN)), 2) + "Monte Carlo runs (thin)")
    kept = (f'<span style="white-space:nowrap">{item}</span>' for item in items)  # an item never breaks inside
    return '<div style="font-size:0.85em;line-height:1.9">' + "".join(kept) + "</div>"


def trajectories_csv(solution: Solution, baseline: Solution | None) -> bytes:
    """The trajectories as CSV (UTF-8): `t` (s), the reference states `ref_<state>` and controls
    `ref_u_<control>`, each controller's closed-loop states `<key>_<state>` and applied controls
    `<key>_u_<control>`, and with a `baseline` its time `pinned_t` and `pinned_<key>_...` columns.
    One row per knot; controls (N-1 of them) and a shorter baseline leave their last cells empty."""
    problem = solution.scenario.problem
    def times(p: TrackingProblem) -> np.ndarray:  # k dt to 12 decimals: 0.3, not 0.30000000000000004
        return np.round(np.arange(p.N) * p.dt, 12)

    columns: list[tuple[str, np.ndarray]] = [("t", times(problem))]

    def add(prefix: str, p: TrackingProblem, X: np.ndarray, U: np.ndarray) -> None:
        columns.extend((f"{prefix}{name}", X[:, i]) for i, name in enumerate(p.model.state_names))
        columns.extend((f"{prefix}u_{name}", U[:, i]) for i, name in enumerate(p.model.control_names))

    add("ref_", problem, problem.r, problem.ur)
    for key, result in solution.controllers().items():
        if result is not None:
            add(f"{key}_", problem, result.states, result.controls)
    if baseline is not None:
        bp = baseline.scenario.problem
        columns.append(("pinned_t", times(bp)))
        for key, result in baseline.controllers().items():
            if result is not None:
                add(f"pinned_{key}_", bp, result.states, result.controls)
    rows = max(len(v) for _, v in columns)
    out = io.StringIO()
    out.write(",".join(name for name, _ in columns) + "\n")
    cells = [[repr(float(x)) for x in v] + [""] * (rows - len(v)) for _, v in columns]
    for row in zip(*cells, strict=True):
        out.write(",".join(row) + "\n")
    return out.getvalue().encode()
