"""Reports of a solution: the side-by-side table and the `tracktune.solve/1` JSON document."""

from __future__ import annotations

from typing import Any

import numpy as np

from solvers import ControllerResult

from .controllers import CONTROLLERS
from .metrics import BETTER_THRESHOLD, better, fmt, metric
from .session import Solution, plant_spec

SCHEMA = "tracktune.solve/1"

# the CLI table's rows, in order (labels, units, formats and the "better" rule: `app.metrics`); then the status
TABLE_KEYS = (
    "rms_position_error",
    "max_position_error",
    "rms_position_error_after_start",
    "max_position_error_after_start",
    "final_position_error",
    "rms_heading_error",
    "control_effort",
    "max_track_fraction",  # with track bounds only
    "knots_outside_track",
    "cost",
    "iterations",
    "solve_time_s",
)


LABELS = {c.key: c.label for c in CONTROLLERS}


def comparison_rows(solution: Solution, threshold: float = BETTER_THRESHOLD) -> list[tuple[str, ...]]:
    """`(label, one cell per controller..., better)` rows, controllers in `solution.results()`
    order; `better` as in the dashboard (`app.metrics.better`): the controller(s) lowest by more
    than `threshold` of every other value, "≈" where none is, blank where not compared."""
    results = solution.results()
    ran_away = solution.ran_away()
    rows = []
    for key in TABLE_KEYS:
        if all(key not in res for res in results.values()):
            continue  # e.g. the track-bound rows of a path without half-widths
        m = metric(key)
        cells = [fmt(m, res[key]) if key in res else "-" for res in results.values()]
        comparable = {name: float(res[key]) for name, res in results.items() if key in res}
        rows.append((m.title, *cells, better(m, comparable, threshold, ran_away)))
    rows.append(("status", *(str(res.get("status", "-")) for res in results.values()), ""))
    if ran_away:
        rows.append(("closed loop", *(res.get("closed_loop", "ok") for res in results.values()), ""))
    return rows


def header_row(solution: Solution) -> tuple[str, ...]:
    names = [
        f"{LABELS[n]} ({solution.scenario.config['lqr.mode']})" if n == "lqr" else LABELS[n] for n in solution.results()
    ]
    return ("", *names, "better")


def format_table(solution: Solution) -> str:
    """The comparison as a plain-text table, with the scenario line above it."""
    rows = [header_row(solution), *comparison_rows(solution)]
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = [solution.scenario.describe(), *solution.scenario.cautions()]
    if solution.lqr_error:
        lines.append(f"LQR: {solution.lqr_error}")
    if solution.setup_time_s > 0:
        lines.append(f"kernels loaded in {1e3 * solution.setup_time_s:.0f} ms (not in the solve times)")
    for i, row in enumerate(rows):
        lines.append(
            "  ".join(
                cell.ljust(w) if j == 0 else cell.rjust(w) for j, (cell, w) in enumerate(zip(row, widths, strict=True))
            )
        )
        if i == 0:
            lines.append("  ".join("-" * w for w in widths))
    lines.append(f"better: lowest by more than {100 * BETTER_THRESHOLD:g}% of every other value (≈: all within it)")
    for name, reason in solution.ran_away().items():
        lines.append(f"{LABELS[name]}: closed loop diverged: {reason}; never better")
    return "\n".join(lines)


def _controller_json(result: ControllerResult, with_iterations: bool) -> dict[str, Any]:
    doc = {
        "states": result.states.tolist(),
        "controls": result.controls.tolist(),
        "plan_states": result.plan_states.tolist(),
        "plan_controls": result.plan_controls.tolist(),
        "gains": result.gains.tolist(),
        "cost": float(result.cost),
        "metrics": {k: float(v) for k, v in result.metrics.items()},
        "status": str(result.status),
        "closed_loop": str(result.closed_loop),
    }
    if result.reason:
        doc["reason"] = result.reason
    if result.closed_loop_reason:
        doc["closed_loop_reason"] = result.closed_loop_reason
    if result.stats.mpc is not None:
        doc["windows_at_max_iterations"] = result.stats.mpc.windows_at_max_iterations
    if result.commands is not None:  # on a plant: what was commanded (`controls` is what was applied)
        doc["commands"] = result.commands.tolist()
    if result.stats.lqr is not None and result.stats.lqr.undefined_knots:
        doc["undefined_knots"] = list(result.stats.lqr.undefined_knots)
    if with_iterations:
        doc |= {
            "iterations": int(result.iterations),
            "cost_history": [float(c) for c in result.cost_history],
            "solve_time_s": float(result.solve_time_s),
        }
    if result.stats.ilqr is not None:  # every run, the transient window's first (`knots` below N)
        doc["init"] = result.stats.ilqr.init  # the start kept
        doc["all_iterations"] = result.stats.ilqr.all_iterations  # the table's "iterations (all runs)"
        doc["starts"] = [
            {"start": s.start, "knots": s.knots, "cost": s.cost, "status": str(s.status), "iterations": s.iterations,
             "cost_history": list(s.cost_history)}
            for s in result.stats.ilqr.starts
        ]  # fmt: skip
    return doc


def plant_json(solution: Solution) -> dict[str, Any]:
    """What the closed loops ran on."""
    spec = plant_spec(solution.scenario.config)
    doc: dict[str, Any] = {"kind": spec.kind, "noise": spec.noisy}
    if not spec.exact:
        doc |= {
            "substeps": spec.substeps,
            "process_noise": list(spec.process_noise),
            "actuator_noise": list(spec.actuator_noise),
            "mismatch": list(spec.mismatch),
            "limits": None if np.isinf(spec.limits[0]) else list(spec.limits),
            "sensor_noise": list(spec.sensor_noise),
            "delay_steps": spec.delay_steps,
            "actuator_lag": spec.actuator_lag,
            "seed": spec.seed,
        }
    return doc


def solution_json(solution: Solution) -> dict[str, Any]:
    """The `tracktune.solve/1` document (see the README)."""
    problem = solution.scenario.problem
    model = problem.model
    controllers: dict[str, Any] = {}
    if solution.lqr is not None:
        controllers["lqr"] = _controller_json(solution.lqr, with_iterations=False)
    else:
        controllers["lqr"] = {"status": "error", "error": solution.lqr_error}
    controllers["ilqr"] = _controller_json(solution.ilqr, with_iterations=True)
    if solution.mpc is not None:
        controllers["mpc"] = _controller_json(solution.mpc, with_iterations=True) | {
            "horizon": solution.mpc.stats.mpc.horizon
        }
    return {
        "schema": SCHEMA,
        "config": solution.scenario.config.nested(),
        "model": {"name": model.name, "state": list(model.state_names), "control": list(model.control_names)},
        "dt": float(problem.dt),
        "setup_time_s": float(solution.setup_time_s),
        "solve_time_s": float(solution.solve_time_s),
        "x0": problem.x0.tolist(),
        "reference": {"states": problem.r.tolist(), "controls": problem.ur.tolist()},
        "cost": {"Q": problem.Q.tolist(), "R": problem.R.tolist(), "Qf": problem.Qf.tolist()},
        "plant": plant_json(solution),
        "cautions": list(solution.scenario.cautions()),
        "controllers": controllers,
    }
