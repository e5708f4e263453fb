"""From a config to a solved comparison: waypoints -> reference -> problem -> LQR and iLQR.

This is the one place where paths and solvers meet; the CLI and the dashboard both call it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import paths
from solvers import (
    POSE,
    ControllerResult,
    ILQROptions,
    LQRUndefinedError,
    TrackingProblem,
    get_model,
    ilqr,
    per_waypoint_lqr,
    rollout,
    tvlqr,
)
from solvers.ilqr import Callback
from solvers.mpc import mpc
from solvers.plants import Plant, PlantSpec
from solvers.problem import evaluate_controller

from .config import Config, ConfigError
from .params import FILE_SHAPE


@dataclass(frozen=True)
class Scenario:
    """What is being tracked: the waypoints `(N, 2)`, their kinematics and the problem."""

    config: Config
    waypoints: np.ndarray
    kinematics: paths.PathKinematics
    problem: TrackingProblem

    def describe(self) -> str:
        k = self.kinematics
        stops = f", stops at knots {k.stops}" if k.stops else ""
        return (
            f"{len(self.waypoints)} waypoints, {k.length:.2f} m in {k.duration:.1f} s: "
            f"nominal speed {k.mean_speed:.3f} m/s (max {k.speeds.max():.3f}){stops}"
        )


def config_waypoints(config: Config, base_dir: Path | None = None) -> np.ndarray:
    """The config's waypoints `(N, 2)`: a resampled shape, or the path file."""
    shape, count = config["path.shape"], config["path.waypoints"]
    try:
        if shape == FILE_SHAPE:
            file = Path(config["path.file"])
            if base_dir is not None and not file.is_absolute():
                file = base_dir / file
            points = paths.load_waypoints(file)
            return points if count is None else paths.resample(points, count)
        return paths.waypoints(shape, count, config["path.spacing"], **config.section(f"path.{shape}"))
    except paths.PathError as exc:
        raise ConfigError([("path.file" if shape == FILE_SHAPE else "path", str(exc))]) from None


def build_scenario(config: Config, base_dir: Path | None = None, waypoints: np.ndarray | None = None) -> Scenario:
    """The tracking problem of a config (the waypoints may be given, e.g. from an upload)."""
    points = config_waypoints(config, base_dir) if waypoints is None else waypoints
    kin = paths.kinematics(points, config["dt"])
    model = get_model(config["model"])
    r, ur = model.lift_reference(kin.positions, kin.headings, kin.speeds, kin.turn_rates)
    x0 = r[0].copy()
    x0[POSE] += [config["initial_offset.dx"], config["initial_offset.dy"], config["initial_offset.dtheta"]]

    def weights(matrix: str, names: tuple[str, ...]) -> np.ndarray:
        return np.diag([config[f"cost.{matrix}.{name}"] for name in names])

    problem = TrackingProblem(
        model,
        config["dt"],
        r,
        ur,
        Q=weights("Q", model.state_names),
        R=weights("R", model.control_names),
        Qf=weights("Qf", model.state_names),
        x0=x0,
    )
    return Scenario(config, points, kin, problem)


def plant_spec(config: Config, seed_offset: int = 0) -> PlantSpec:
    """The config's plant; Monte Carlo run i uses `seed_offset=i`."""
    limits = (config["plant.limits.v_max"], config["plant.limits.omega_max"])
    return PlantSpec(
        kind=config["plant.kind"],
        substeps=config["plant.substeps"],
        process_noise=tuple(config.section("plant.process_noise").values()),
        actuator_noise=tuple(config.section("plant.actuator_noise").values()),
        mismatch=(config["plant.mismatch.v_scale"], config["plant.mismatch.omega_scale"]),
        limits=limits if config["plant.limits.enabled"] else (np.inf, np.inf),
        seed=config["plant.seed"] + seed_offset,
        sensor_noise=tuple(config.section("plant.sensor_noise").values()),
        delay_steps=config["plant.delay_steps"],
        actuator_lag=config["plant.actuator_lag"],
    )


def make_plant(scenario: Scenario, seed_offset: int = 0) -> Plant | None:
    """A fresh plant for one closed loop (None: the model itself, the exact fast path)."""
    spec = plant_spec(scenario.config, seed_offset)
    return None if spec.exact else Plant(scenario.problem.model, scenario.problem.dt, spec)


def ilqr_options(config: Config) -> ILQROptions:
    """iLQR's options; with the plant's limits on, iLQR plans within them (box-QP backward pass)."""
    limits = (
        (config["plant.limits.v_max"], config["plant.limits.omega_max"]) if config["plant.limits.enabled"] else None
    )
    return ILQROptions(
        tolerance=config["ilqr.tolerance"],
        gradient_tolerance=config["ilqr.gradient_tolerance"],
        max_iterations=config["ilqr.max_iterations"],
        ddp=config["ilqr.ddp"],
        init=config["ilqr.init"],
        control_limits=limits,
    )


def rerun_on_plant(scenario: Scenario, result: ControllerResult, seed_offset: int = 0) -> ControllerResult:
    """The same controller (plan and gains) closed on a fresh plant of the scenario."""
    closed = evaluate_controller(
        scenario.problem,
        result.name,
        result.plan_states,
        result.plan_controls,
        result.gains,
        make_plant(scenario, seed_offset),
    )
    for name in ("status", "iterations", "cost_history", "solve_time_s", "info"):
        setattr(closed, name, getattr(result, name))
    return closed


@dataclass
class Solution:
    """Both controllers on one scenario. `lqr` is None (and `lqr_error` says why) where the
    per-waypoint DARE is undefined everywhere."""

    scenario: Scenario
    lqr: ControllerResult | None
    ilqr: ControllerResult
    lqr_error: str | None = None
    mpc: ControllerResult | None = None  # when mpc.enabled
    solve_time_s: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)

    def results(self) -> dict:
        """Per-controller summary for the YAML `results` section and the tables."""
        out = {}
        controllers = [("lqr", self.lqr), ("ilqr", self.ilqr)] + ([("mpc", self.mpc)] if self.mpc else [])
        for name, result in controllers:
            if result is None:
                out[name] = {"status": "error", "error": self.lqr_error}
                continue
            out[name] = {
                "status": result.status,
                "cost": float(result.cost),
                **{k: float(v) for k, v in result.metrics.items()},
                "iterations": int(result.iterations),
                "solve_time_s": float(result.solve_time_s),
            }
        return out


def solve(scenario: Scenario, warm_start: np.ndarray | None = None, callback: Callback | None = None) -> Solution:
    """Solve LQR (the config's mode) and iLQR; iLQR warm-starts from `warm_start` `(N-1, m)`
    when it fits the problem (else from the config's `ilqr.init`)."""
    config, problem = scenario.config, scenario.problem
    start = time.perf_counter()
    lqr, lqr_error = None, None
    try:
        lqr = per_waypoint_lqr(problem) if config["lqr.mode"] == "per_waypoint" else tvlqr(problem)
    except LQRUndefinedError as exc:
        lqr_error = f"cost.Q: {exc}"
    lqr_time = time.perf_counter() - start
    # the plans come from the model; each controller's closed loop then runs on its own plant
    # (same seed: both see the same noise)
    on_plant = not plant_spec(config).exact
    init_note = None
    if warm_start is not None and warm_start.shape == problem.ur.shape:
        # never start worse than the LQR closed loop: iLQR's cost then stays <= LQR's
        if lqr is not None and lqr.cost < problem.cost(rollout(problem, warm_start), warm_start):
            warm_start, init_note = lqr.controls, "lqr (better than the warm start)"
    else:
        warm_start = None
    result = ilqr(problem, U_init=warm_start, options=ilqr_options(config), callback=callback, lqr=lqr)
    if warm_start is not None:
        result.info["init"] = init_note or "warm start"
    if on_plant:
        result = rerun_on_plant(scenario, result)
        lqr = rerun_on_plant(scenario, lqr) if lqr is not None else None
    ilqr_done = time.perf_counter()
    closed_mpc = None
    if config["mpc.enabled"]:
        closed_mpc = mpc(
            problem, config["mpc.horizon"], ilqr_options(config), make_plant(scenario), U_init=result.plan_controls
        )
    total = time.perf_counter() - start
    timings = {"lqr_s": lqr_time, "ilqr_s": ilqr_done - start - lqr_time, "mpc_s": total - (ilqr_done - start)}
    return Solution(scenario, lqr, result, lqr_error, closed_mpc, total, timings)
