"""From a config to a solved comparison: waypoints -> reference -> problem -> LQR and iLQR.

This is the one place where paths and solvers meet; the CLI and the dashboard both call it.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

import paths
from solvers import (
    POSE,
    BackendChoice,
    ControllerResult,
    ILQROptions,
    LQRUndefinedError,
    Status,
    TrackingProblem,
    get_model,
    ilqr,
    per_waypoint_lqr,
    rollout,
    tvlqr,
    wrap_angle,
)
from solvers.ilqr import Callback
from solvers.montecarlo import RecedingHorizon
from solvers.mpc import mpc
from solvers.plants import Plant, PlantSpec
from solvers.sim import evaluate_controller

from .config import Config, ConfigError
from .params import FILE_SHAPE, MAX_INLINE_POINTS

FAST_AS_GIVEN = 10.0  # m/s: a file driven one point per dt faster than this is said (a full-scale track, likely)


@dataclass(frozen=True)
class Scenario:
    """What is being tracked: the waypoints `(N, 2)`, their kinematics and the problem; a closed
    track's `laps`; with half-widths in the path file, the track `edges` (left, right; `(N, 2)`
    m each) and `half_widths` `(N, 2)` m (right, left) at the waypoints."""

    config: Config
    waypoints: np.ndarray
    kinematics: paths.PathKinematics
    problem: TrackingProblem
    closed: bool = False
    laps: int = 1
    half_widths: np.ndarray | None = None

    @property
    def edges(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The left and right track edges `(N, 2)` m at the waypoints, or None."""
        if self.half_widths is None:
            return None
        return paths.track_edges(self.kinematics.positions, self.kinematics.headings, self.half_widths)

    def track_metrics(self, states: np.ndarray) -> dict[str, float]:
        """With track bounds: `max_track_fraction` (largest distance from the centre line over the
        half-width on that side; 1 = on the edge) and `knots_outside_track` of the closed-loop
        `states: (N, n)`; empty without bounds."""
        if self.half_widths is None:
            return {}
        fraction, outside = paths.track_excursion(states[:, :2], self.kinematics.positions, self.half_widths)
        return {"max_track_fraction": fraction, "knots_outside_track": float(outside)}

    def cautions(self) -> tuple[str, ...]:
        """What the numbers of this scenario do not say by themselves, one sentence each (shown beside
        them by the CLI, the JSON and the dashboard): a path file that another shape leaves unused, or
        one driven as given faster than `FAST_AS_GIVEN` (a full-scale track on a small robot); on a
        noisy plant a closed loop is one draw of the noise; with the plant's limits on, a reference that
        asks for more than they allow cannot be followed there by any controller."""
        notes = []
        if self.config["path.shape"] != FILE_SHAPE and self.config["path.file"] is not None:
            notes.append(
                f"path.file ({self.config['path.file']}) is not used: path.shape is {self.config['path.shape']!r} "
                f"(set path.shape={FILE_SHAPE} to track the file)"
            )
        as_given = self.config["path.shape"] == FILE_SHAPE and self.config["path.speed"] == 0.0
        if as_given and self.config["path.waypoints"] is None and self.kinematics.mean_speed > FAST_AS_GIVEN:
            notes.append(
                f"the file's points are driven one per dt ({self.config['dt']:g} s): a nominal speed of "
                f"{self.kinematics.mean_speed:.3g} m/s; set path.speed (m/s) for your robot, or path.scale for a "
                "full-scale track"
            )
        spec = plant_spec(self.config)
        if spec.noisy:
            notes.append(
                f"one closed loop per controller on the noisy plant (seed {spec.seed}): one draw of the noise; "
                "`tracktune compare` (the dashboard's Monte Carlo) gives means over many seeds"
            )
        ur = self.problem.ur  # what the robot can run (limits times mismatch) against what the reference asks
        axes = (("v", "m/s"), ("omega", "rad/s"))
        for i, ((name, unit), reach) in enumerate(zip(axes, spec.reach, strict=True)):
            over = np.abs(ur[:, i]) > reach
            if over.any():
                limit, scale = f"plant.limits.{name}_max = {spec.limits[i]:g}", spec.mismatch[i]
                if scale != 1.0:
                    limit += f" × plant.mismatch.{name}_scale = {scale:g}: {reach:.4g} {unit}"
                notes.append(
                    f"the reference asks for |{name}| up to {np.abs(ur[:, i]).max():.4g} {unit}, above what the robot "
                    f"can run ({limit}), on {int(over.sum())} of {len(ur)} knots: no controller can follow it there "
                    "(lower the path's speed or raise the limit)"
                )
        return tuple(notes)

    def describe(self) -> str:
        k = self.kinematics
        stops = f", stops at knots {k.stops}" if k.stops else ""
        closed = f", closed{f' ({self.laps} laps)' if self.laps > 1 else ''}" if self.closed else ""
        return (
            f"{len(self.waypoints)} waypoints, {k.length:.2f} m in {k.duration:.1f} s: nominal speed "
            f"{k.mean_speed:.3f} m/s (range {k.speeds.min():.3f}..{k.speeds.max():.3f}){closed}{stops}"
        )


def config_track(config: Config, base_dir: Path | None = None) -> paths.Track:
    """The path file's (or inline `path.points`') track, times `path.scale`; `ConfigError`
    naming `path.file` / `path.points` when it cannot be used."""
    key = "path.points" if config["path.points"] is not None else "path.file"
    try:
        if config["path.points"] is not None:
            track = paths.Track.from_rows(config["path.points"])
        else:
            file = Path(config["path.file"])
            if base_dir is not None and not file.is_absolute():
                file = base_dir / file
            track = paths.load_track(file)
    except paths.PathError as exc:
        raise ConfigError([(key, str(exc))]) from None
    if config["path.scale"] == 1.0:
        return track
    track = track.scaled(config["path.scale"])
    try:
        paths.check_waypoints(track.points)
    except paths.PathError as exc:
        raise ConfigError([("path.scale", f"{track.source} scaled: {exc}")]) from None
    return track


def _timing(config: Config) -> paths.Timing:
    return paths.Timing(
        dt=config["dt"],
        count=config["path.waypoints"],
        speed=config["path.speed"] or None,
        profile=config["path.speed_profile"],
        max_lateral_accel=config["path.max_lateral_accel"],
        max_accel=config["path.max_accel"],
        speed_scale=config["path.speed_scale"],
    )


def config_path(config: Config, base_dir: Path | None = None) -> paths.DrivenPath:
    """The config's path driven one waypoint per dt: a shape (resampled by `path.waypoints`, or
    at `path.speed`) or the path file / inline points; `ConfigError` naming the `path.*` key.
    Paths that do not read a file are remembered by their settings (the dashboard checks a
    change's path, then builds it)."""
    if config["path.shape"] == FILE_SHAPE and config["path.points"] is None:
        return _config_path(config, base_dir)  # the file may change on disk
    settings = tuple((k, v) for k, v in config.items() if k.startswith("path.") or k == "dt")
    return _remembered_path(settings)


@functools.lru_cache(maxsize=8)
def _remembered_path(settings: tuple) -> paths.DrivenPath:
    return _config_path(Config(dict(settings)))


def _closed_setting(config: Config) -> bool | None:
    """`path.closed` as a flag: True (closed), False (open), None for `auto` (the path's ends decide)."""
    return {"auto": None, "closed": True, "open": False}[config["path.closed"]]


def _config_path(config: Config, base_dir: Path | None = None) -> paths.DrivenPath:
    shape, timing = config["path.shape"], _timing(config)
    closed = _closed_setting(config)
    try:
        if shape == FILE_SHAPE:
            track = config_track(config, base_dir)
        elif config["path.spacing"] == "parameter" or (not timing.by_speed and config["path.laps"] == 1):
            if config["path.spacing"] == "parameter" and (timing.by_speed or config["path.laps"] > 1):
                raise paths.PathError("path.spacing: 'parameter' places path.waypoints by count; use arc_length")
            points = paths.waypoints(shape, timing.count, config["path.spacing"], **config.section(f"path.{shape}"))
            points = paths.check_waypoints(points)
            return paths.DrivenPath(points, None, None, paths.is_closed(points) if closed is None else closed, 1)
        else:
            track = paths.shape_track(shape, **config.section(f"path.{shape}"))
        smoothing = config["path.smoothing"] if shape == FILE_SHAPE else 0.0  # shapes are exact curves
        return paths.drive(track, timing, closed, config["path.laps"], smoothing)
    except paths.PathError as exc:
        key, _, message = str(exc).partition(": ")
        if not key.startswith("path."):  # a message about the points themselves
            source = "path.file" if config["path.points"] is None else "path.points"
            key, message = ("path.waypoints" if shape != FILE_SHAPE else source), str(exc)
        raise ConfigError([(key, message)]) from None


def config_waypoints(config: Config, base_dir: Path | None = None) -> np.ndarray:
    """The config's waypoints `(N, 2)` in m, one per dt (see `config_path`)."""
    return config_path(config, base_dir).waypoints


def with_uploaded_path(config: Config, name: str, data: bytes) -> Config:
    """`config` driving the path file `name` (YAML by its extension, else delimited text: see
    `paths.files`) whose bytes are `data`: its points (with the speed and half-width columns
    when it has them) are kept inline in `path.points`, so the config is self-contained; an open
    path is driven once (`path.laps` 1: more laps were the previous, closed path's). `ConfigError`
    naming `path.points` when the file is unusable."""
    source = Path(name).name or "upload"
    try:
        track = paths.parse_track(paths.decode(data, source), paths.file_format(source), source)
    except paths.PathError as exc:
        raise ConfigError([("path.points", str(exc))]) from None
    if len(track.points) > MAX_INLINE_POINTS:
        raise ConfigError([("path.points", f"{source}: {len(track.points)} points; at most {MAX_INLINE_POINTS}")])
    updates = {"path.shape": FILE_SHAPE, "path.file": source, "path.points": track.rows(), "path.waypoints": None}
    closed = _closed_setting(config)
    closed = paths.is_closed(track.points) if closed is None else closed
    if config["path.laps"] > 1 and not closed:  # the previous path's laps: an open path is driven once
        updates["path.laps"] = 1
    return config.replace(updates)


def build_scenario(config: Config, base_dir: Path | None = None, waypoints: np.ndarray | None = None) -> Scenario:
    """The tracking problem of a config (the waypoints `(N, 2)` may be given, e.g. from an upload)."""
    driven = config_path(config, base_dir) if waypoints is None else paths.DrivenPath(waypoints, None, None, False, 1)
    kin = paths.kinematics(driven.waypoints, config["dt"])
    model = get_model(config["model"])
    r, ur = model.lift_reference(kin.positions, kin.headings, kin.speeds, kin.turn_rates)
    x0 = r[0].copy()
    # the heading offset wrapped to [-pi, pi): offsets that differ by 2 pi are one pose and one problem
    x0[POSE] += [config["initial_offset.dx"], config["initial_offset.dy"], wrap_angle(config["initial_offset.dtheta"])]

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
    return Scenario(config, kin.positions, kin, problem, driven.closed, driven.laps, driven.half_widths)


NOISE_FREE = (
    "the plant is noise-free, so every Monte Carlo run would be the same: set a noise level "
    "(plant.process_noise.*, plant.actuator_noise.* or plant.sensor_noise.*)"
)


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


def ilqr_options(config: Config, backends: BackendChoice = BackendChoice()) -> ILQROptions:
    """iLQR's options, solving on `backends`; with the plant's limits on, iLQR plans within them
    (box-QP backward pass)."""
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
        backend=backends,
    )


def all_iterations(result: ControllerResult) -> int:
    """A controller's iterations as the tables show them: for iLQR every run's (both starts, the
    transient window's too: the work in its solve time)."""
    return int(result.iterations if result.stats.ilqr is None else result.stats.ilqr.all_iterations)


def rerun_on_plant(scenario: Scenario, result: ControllerResult, seed_offset: int = 0) -> ControllerResult:
    """The same controller (its law, status and stats) closed on a fresh plant of the scenario: a new result."""
    plant = make_plant(scenario, seed_offset)
    return evaluate_controller(scenario.problem, result.name, result.law, plant, result.status, result.stats)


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
    setup_time_s: float = 0.0  # loading (or, the first time on a machine, compiling) the numba kernels
    backends: BackendChoice = BackendChoice()  # what the solves ran on (MPC on a new plant runs on it too)
    preview: bool = False  # a dashboard preview (`preview`): iLQR warm-started, not the config's answer

    def __post_init__(self) -> None:
        # the track-bound metrics of each closed loop, where the path file has half-widths
        def with_track(result: ControllerResult | None) -> ControllerResult | None:
            if result is None or self.scenario.half_widths is None:
                return result
            return replace(result, metrics={**result.metrics, **self.scenario.track_metrics(result.states)})

        self.lqr, self.ilqr, self.mpc = with_track(self.lqr), with_track(self.ilqr), with_track(self.mpc)

    def controllers(self) -> dict[str, ControllerResult | None]:
        """The controllers that ran, in `app.controllers.CONTROLLERS` order (lqr may be None)."""
        return {"lqr": self.lqr, "ilqr": self.ilqr, **({"mpc": self.mpc} if self.mpc else {})}

    def ran_away(self) -> dict[str, str]:
        """The controllers whose closed loop ran away from the path (`ControllerResult.closed_loop`), with why."""
        runs = self.controllers().items()
        return {name: r.closed_loop_reason for name, r in runs if r is not None and r.closed_loop != Status.OK}

    def results(self) -> dict:
        """Per-controller summary for the YAML `results` section and the tables."""
        out = {}
        for name, result in self.controllers().items():
            if result is None:
                out[name] = {"status": "error", "error": self.lqr_error}
                continue
            out[name] = {
                "status": str(result.status),
                "cost": float(result.cost),
                **{k: float(v) for k, v in result.metrics.items()},
                "iterations": all_iterations(result),
                "solve_time_s": float(result.solve_time_s),
            }
            if result.reason:
                out[name]["reason"] = result.reason
            if result.closed_loop != Status.OK:  # ran away from the path: its numbers are a runaway's
                out[name] |= {"closed_loop": str(result.closed_loop), "closed_loop_reason": result.closed_loop_reason}
            if result.stats.mpc is not None:
                out[name]["windows_at_max_iterations"] = result.stats.mpc.windows_at_max_iterations
        return out


def closed_loop_laws(solution: Solution) -> dict[str, ControllerResult | RecedingHorizon]:
    """What each controller that ran does on a new plant (Monte Carlo, tuning): LQR and iLQR
    their plan and gains; MPC re-plans on that plant (its zero-gain plan only replays one run)."""
    laws: dict[str, ControllerResult | RecedingHorizon] = {
        key: result for key, result in solution.controllers().items() if result is not None and key != "mpc"
    }
    if solution.mpc is not None:
        laws["mpc"] = mpc_law(solution)
    return laws


def mpc_law(solution: Solution) -> RecedingHorizon:
    """MPC as it runs on a plant: the config's horizon and iLQR options, warm-started from the
    iLQR plan (whether or not the solve itself ran MPC)."""
    config = solution.scenario.config
    return RecedingHorizon(config["mpc.horizon"], ilqr_options(config, solution.backends), solution.ilqr.plan_controls)


@dataclass(frozen=True)
class LQRSolve:
    """The config's LQR on the model (`result`, None where undefined: `error` says why) and its
    solve time (`seconds`: s): computed once per change and shared by a preview and the solve."""

    result: ControllerResult | None
    error: str | None
    seconds: float


def solve_lqr(scenario: Scenario, backends: BackendChoice = BackendChoice()) -> LQRSolve:
    """The config's LQR (`lqr.mode`) closed on the model by `backends`, timed."""
    config, problem = scenario.config, scenario.problem
    start = time.perf_counter()
    try:
        lqr_solver = per_waypoint_lqr if config["lqr.mode"] == "per_waypoint" else tvlqr
        return LQRSolve(lqr_solver(problem, backend=backends), None, time.perf_counter() - start)
    except LQRUndefinedError as exc:
        return LQRSolve(None, f"cost.Q: {exc}", time.perf_counter() - start)


def solve(
    scenario: Scenario,
    callback: Callback | None = None,
    mpc_progress: Callable[[int, int], object] | None = None,
    backends: BackendChoice = BackendChoice(),
    lqr: LQRSolve | None = None,
) -> Solution:
    """Solve LQR (the config's mode; `lqr` when already solved) and iLQR on `backends`; iLQR starts
    from the config's `ilqr.init` and from nothing else, so the solution is a function of the
    scenario alone: the dashboard, whatever its slider history, shows what `tracktune solve` prints
    for that config. `mpc_progress(k, N-1)` is MPC's per-window callback (returning `Signal.STOP`
    cancels it: its status is then "stopped")."""
    return _solve(scenario, None, callback, mpc_progress, backends, lqr)


def preview(
    scenario: Scenario,
    plan_controls: np.ndarray,
    callback: Callback | None = None,
    backends: BackendChoice = BackendChoice(),
    lqr: LQRSolve | None = None,
) -> Solution:
    """A quick look for the dashboard while `solve` runs, NOT the config's answer (`Solution.preview`
    is True): iLQR warm-started from `plan_controls: (N-1, m)` (the plan on screen before the
    change; LQR's controls where its closed loop costs less), no MPC. Its J depends on the plan it
    started from; `solve`'s replaces it."""
    if plan_controls.shape != scenario.problem.ur.shape:
        raise ValueError(f"plan_controls: expected shape {scenario.problem.ur.shape}, got {plan_controls.shape}")
    return _solve(scenario, plan_controls, callback, None, backends, lqr)


def _solve(
    scenario: Scenario,
    warm_start: np.ndarray | None,
    callback: Callback | None,
    mpc_progress: Callable[[int, int], object] | None,
    backends: BackendChoice,
    lqr_solve: LQRSolve | None,
) -> Solution:
    """`solve` (`warm_start` None) or `preview` (from `warm_start`: no MPC)."""
    config, problem = scenario.config, scenario.problem
    options = ilqr_options(config, backends)
    limits = None if options.control_limits is None else np.asarray(options.control_limits)
    # kernels load before the clock starts: solve times are the solvers' own
    setup_s = options.backend.select(problem, limits).setup(problem.model)
    lqr_solve = solve_lqr(scenario, backends) if lqr_solve is None else lqr_solve
    lqr, lqr_error, lqr_time = lqr_solve.result, lqr_solve.error, lqr_solve.seconds
    start = time.perf_counter() - lqr_time  # the LQR's time counts in the solve's, shared or not
    # the plans come from the model; each controller's closed loop then runs on its own plant
    # (same seed: both see the same noise)
    on_plant = not plant_spec(config).exact
    if warm_start is None:
        result = ilqr(problem, options=options, callback=callback, lqr=lqr)
    else:
        note = "warm start (preview)"
        # never start worse than the LQR closed loop: iLQR's cost then stays <= LQR's
        if lqr is not None and lqr.cost < problem.cost(rollout(problem, warm_start, backend=backends), warm_start):
            warm_start, note = lqr.controls, "lqr (preview: better than the warm start)"
        result = ilqr(problem, U_init=warm_start, options=options, callback=callback, lqr=lqr)
        facts = result.stats.ilqr  # the one start is named as what it was, so `init` names a start
        facts = replace(facts, init=note, starts=tuple(replace(run, start=note) for run in facts.starts))
        result = replace(result, stats=replace(result.stats, ilqr=facts))
    if on_plant:
        result = rerun_on_plant(scenario, result)
        lqr = rerun_on_plant(scenario, lqr) if lqr is not None else None
    ilqr_done = time.perf_counter()
    closed_mpc = None
    if config["mpc.enabled"] and warm_start is None:
        closed_mpc = mpc(
            problem,
            config["mpc.horizon"],
            options,
            make_plant(scenario),
            U_init=result.plan_controls,
            progress=mpc_progress,
        )
    total = time.perf_counter() - start
    timings = {"lqr_s": lqr_time, "ilqr_s": ilqr_done - start - lqr_time, "mpc_s": total - (ilqr_done - start)}
    return Solution(
        scenario, lqr, result, lqr_error, closed_mpc, total, timings, setup_s, backends, preview=warm_start is not None
    )
