"""Automatic tuning: search the free settings (by default every Q and R weight of the model)
for the closed-loop behaviour asked for, on the configured plant, and say how the result holds
on noise it never saw.

A trial is one solve plus `runs` (K) closed loops on the plant, seeds `plant.seed` .. +K-1,
batched over the seeds (`solvers.closedloops`; MPC re-plans per seed); its objective is a
statistic (mean, p95 or worst over the K runs) of a metric of the JSON `metrics` (or `cost`),
all measured on the true states and the applied controls. A constraint `METRIC<=VALUE` bounds
the same statistic of another metric: a trial that breaks one is told to the sampler as its
objective plus `PENALTY` times the relative violations, and never chosen as the best. Two
objectives give a Pareto front (TPE, GP or random search; the coordinate search and CMA-ES
are single-objective).

The search is Optuna's ask/tell (the optional extra `tune`), warm-started from the config's
values (trial 0 is the starting point) and seeded: by default a coordinate search with a
quadratic model (`CoordinateSearch`, which chooses the points, Optuna recording them), else
CMA-ES (centred on the start), TPE, the GP sampler (Optuna needs torch for it) or random search.
Trials go out in batches of `batch` to a `concurrent.futures` executor (a process pool or a
Dask cluster, `app.executors`) and are told back in order, so a run is the same wherever it is
evaluated. The best trial and the starting point are then measured again on K held-out seeds
(`plant.seed` + K .. +2K-1).

`check_tuning` refuses, before any trial, what the search cannot do or what would mean nothing:
a sampler's package missing, a noise-free plant, MPC without `mpc.enabled`.

`run_tuning` is the engine (the CLI's `tracktune tune` and a dashboard panel call it);
`tuned_config`, `tuned_yaml` and `result_json` write its results.
"""

from __future__ import annotations

import importlib.util
import math
import threading
import time
import warnings
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from solvers.montecarlo import run_block
from solvers.problem import tracking_metrics

from .config import Config, ConfigError, dump_yaml
from .params import PARAMS

STATS = ("mean", "p95", "worst")
CONTROLLERS = ("ilqr", "lqr", "mpc")
SAMPLERS = ("coordinate", "cmaes", "tpe", "gp", "random")
# what a sampler needs beyond optuna (module, how to install it): checked before any trial, since Optuna
# imports it only when the sampler first samples (GP: after its 10 random start-up trials)
SAMPLER_NEEDS = {
    "cmaes": ("cmaes", "pip install -e '.[tune]' (package cmaes)"),
    "gp": ("torch", "pip install torch (Optuna's GP sampler needs it; the tune extra does not install it)"),
}
# K closed loops per trial, in the CLI and the Auto-tune tab: the K = 10 of the measured table (README
# "Tuning"); fewer seeds fit the weights to those seeds' noise, and the held-out K check is as small
DEFAULT_RUNS = 10
# trials per tuning, in the CLI and the tab: two model steps of the default search on the 9 weights of the default
# config (an iteration is 2 x 9 + 2 = 20 trials, README "Tuning"); the tab defaulted to 24, a step and 4 polls
DEFAULT_TRIALS = 40
PENALTY = 1e3
LOG_FLOOR = 1e-4  # lower bound of a log-scale search where the table allows 0
# CMA-ES, measured best of the variants tried here (benchmarks/tune_quality.py, README "Tuning"): separable
# covariance, a small population, steps of 0.05 of the (log) box: the good weights lie in a narrow valley
CMA_SIGMA0, CMA_POPSIZE = 0.05, 4
# coordinate search: first steps of half a decade on a log-scale setting, 1/16 of the range on a linear one
COORD_DECADES, COORD_FRACTION = 0.5, 1 / 16
SCHEMA = "tracktune.tune/1"


@dataclass(frozen=True)
class Constraint:
    """`stat(metric) <= bound` over the K runs."""

    metric: str
    bound: float

    def __str__(self) -> str:
        return f"{self.metric}<={self.bound:g}"


@dataclass(frozen=True)
class FreeParam:
    """One searched setting: `key` in [low, high], on a log scale when `log`; int when `integer`."""

    key: str
    low: float
    high: float
    log: bool
    integer: bool


def default_sampler(objectives: int) -> str:
    """The search for one objective (the coordinate search, measured best here) or a front (TPE)."""
    return "coordinate" if objectives == 1 else "tpe"


@dataclass(frozen=True)
class TuneSpec:
    """What to tune for. `free` empty: every Q and R weight of the config's model."""

    free: tuple[str, ...] = ()
    objectives: tuple[str, ...] = ("rms_position_error",)
    stat: str = "mean"
    controller: str = "ilqr"
    constraints: tuple[Constraint, ...] = ()
    runs: int = DEFAULT_RUNS
    trials: int = DEFAULT_TRIALS
    sampler: str = default_sampler(1)
    seed: int = 0
    batch: int = 4


@dataclass
class Trial:
    """One evaluated point: its `params`, the statistic of every metric over the K training
    seeds (`stats`), the objective `values` (one per objective) and whether it met the
    constraints; `error` says why a trial failed (then it has no values)."""

    number: int
    params: dict[str, float]
    stats: dict[str, float] = field(default_factory=dict)
    values: list[float] = field(default_factory=list)
    feasible: bool = False
    error: str | None = None

    def objective_stats(self, spec: TuneSpec) -> dict[str, float]:
        """`{objective: statistic}` on the training seeds."""
        return {name: self.stats[name] for name in spec.objectives}


@dataclass
class TuneResult:
    """Every trial; `best`: the feasible trial with the lowest objective (single objective) or
    the Pareto front (two); `heldout`: the statistics on the held-out seeds of `"tuned"` (the
    best trial, or each front trial by number) and `"start"`; `cancelled` when stopped early."""

    spec: TuneSpec
    config: Config
    free: list[FreeParam]
    trials: list[Trial]
    best: list[Trial]
    heldout: dict[str, dict[str, float]]
    train_seeds: range
    heldout_seeds: range
    sampler: str
    cancelled: bool = False
    elapsed_s: float = 0.0


def metric_names(config: Config, base_dir: Path | None = None) -> tuple[str, ...]:
    """What can be an objective or a constraint: `cost` and every closed-loop metric."""
    from .session import build_scenario

    problem = build_scenario(config, base_dir).problem
    return ("cost", *tracking_metrics(problem, problem.r, problem.ur))


def parse_constraint(text: str, metrics: tuple[str, ...]) -> Constraint:
    """`"max_position_error<=0.5"` -> `Constraint`; `ConfigError` naming `--constraint`."""
    metric, sep, bound = text.partition("<=")
    metric = metric.strip()
    try:
        value = float(bound)
    except ValueError:
        value = math.nan
    if not sep or not math.isfinite(value):
        raise ConfigError([("--constraint", f"expected METRIC<=VALUE, got {text!r}")])
    if metric not in metrics:
        raise ConfigError([("--constraint", f"unknown metric {metric!r}; allowed: {', '.join(metrics)}")])
    return Constraint(metric, value)


def free_parameters(config: Config, free: tuple[str, ...]) -> list[FreeParam]:
    """The searched settings with their bounds from the parameter table (default: the model's
    Q and R weights, log scale from `LOG_FLOOR` where the table allows 0)."""
    from solvers import get_model

    if not free:
        model = get_model(config["model"])
        free = tuple(f"cost.Q.{s}" for s in model.state_names) + tuple(f"cost.R.{c}" for c in model.control_names)
    out = []
    for key in free:
        p = PARAMS.get(key)
        if p is None or p.kind not in ("float", "int"):
            numeric = ", ".join(k for k, q in PARAMS.items() if q.kind in ("float", "int") and k.startswith("cost."))
            why = "unknown setting" if p is None else f"not numeric ({p.kind})"
            raise ConfigError(
                [("--free", f"{key!r}: {why}; any numeric setting of `tracktune config --list`, e.g. {numeric}")]
            )
        low = p.min if not p.log or p.min > 0 else LOG_FLOOR
        out.append(FreeParam(key, float(low), float(p.max), p.log, p.kind == "int"))
    if len({f.key for f in out}) != len(out):
        raise ConfigError([("--free", "a setting is named twice")])
    return out


def check_spec(spec: TuneSpec, metrics: tuple[str, ...]) -> None:
    """`ConfigError` naming the CLI argument of anything out of range."""
    errors = []
    for name in spec.objectives:
        if name not in metrics:
            errors.append(("--objective", f"unknown metric {name!r}; allowed: {', '.join(metrics)}"))
    if not 1 <= len(spec.objectives) <= 2:
        errors.append(("--objective", f"give one objective, or two for a Pareto front (got {len(spec.objectives)})"))
    if spec.stat not in STATS:
        errors.append(("--stat", f"{spec.stat!r} is not one of {', '.join(STATS)}"))
    if spec.controller not in CONTROLLERS:
        errors.append(("--controller", f"{spec.controller!r} is not one of {', '.join(CONTROLLERS)}"))
    if spec.sampler not in SAMPLERS:
        errors.append(("--sampler", f"{spec.sampler!r} is not one of {', '.join(SAMPLERS)}"))
    if len(spec.objectives) == 2 and spec.sampler in ("cmaes", "coordinate"):
        errors.append(("--sampler", f"{spec.sampler} is single-objective; use tpe, gp or random for a Pareto front"))
    if not 1 <= spec.trials <= 100_000:
        errors.append(("--trials", f"{spec.trials} is out of range; allowed: [1, 100000]"))
    runs = PARAMS["montecarlo.runs"]
    if not runs.min <= spec.runs <= runs.max:
        errors.append(("--runs", f"{spec.runs} is out of range; allowed: [{runs.min:g}, {runs.max:g}]"))
    if not 1 <= spec.batch <= 1000:
        errors.append(("--batch", f"{spec.batch} is out of range; allowed: [1, 1000]"))
    if not 0 <= spec.seed <= 2**32 - 1:
        errors.append(("--seed", f"{spec.seed} is out of range; allowed: [0, 4294967295]"))
    for c in spec.constraints:
        if c.metric not in metrics:
            errors.append(("--constraint", f"unknown metric {c.metric!r}; allowed: {', '.join(metrics)}"))
    if errors:
        raise ConfigError(errors)


def sampler_missing(sampler: str) -> str | None:
    """What `sampler` needs that this install lacks, with how to install it, or None."""
    need = SAMPLER_NEEDS.get(sampler)
    if need is None:
        return None
    try:
        found = importlib.util.find_spec(need[0]) is not None
    except (ImportError, ValueError):  # a half-imported or blocked module
        found = False
    return None if found else f"{sampler} needs the package {need[0]}: {need[1]}"


def check_tuning(config: Config, spec: TuneSpec, base_dir: Path | None = None) -> list[FreeParam]:
    """Everything that would stop the tuning or make it meaningless, checked before any trial:
    the `tune` extra (`ConfigError` naming `tune`), `check_spec`, the free settings, the sampler's
    packages (`SAMPLER_NEEDS`), a noise-free plant (refused as `compare` and the Monte Carlo refuse
    it, `plant_spec(config).noisy`: every seed would give the same run) and `--controller mpc`
    without `mpc.enabled` (refused as `export` refuses it). One `ConfigError` with every reason,
    each naming the CLI argument, or `plant`; else the free settings (`free_parameters`)."""
    from .export import MPC_DISABLED
    from .session import NOISE_FREE, plant_spec

    missing = tuning_missing()
    if missing is not None:
        raise ConfigError([("tune", missing)])
    errors = []
    try:
        check_spec(spec, metric_names(config, base_dir))
    except ConfigError as exc:
        errors += exc.errors
    free: list[FreeParam] = []
    try:
        free = free_parameters(config, spec.free)
    except ConfigError as exc:
        errors += exc.errors
    why = sampler_missing(spec.sampler)
    if why is not None:
        errors.append(("--sampler", why))
    if spec.controller == "mpc" and not config["mpc.enabled"]:
        errors.append(("--controller", f"mpc: {MPC_DISABLED}"))
    if not plant_spec(config).noisy:
        errors.append(("plant", f"nothing to tune over seeds: {NOISE_FREE}"))
    if errors:
        raise ConfigError(errors)
    return free


def evaluate(
    values: dict[str, Any], base_dir: Path | None, controller: str, seeds: range, stat: str
) -> dict[str, float]:
    """The task of one trial: solve the config `values` (flat), close the loop of `controller`
    on the plant for every seed, and return the statistic `stat` of every metric. Raises
    `RuntimeError` with the reason where the controller cannot be computed."""
    from .session import build_scenario, mpc_law, plant_spec, solve

    config = Config({**values, "mpc.enabled": False})
    solution = solve(build_scenario(config, base_dir))
    if controller == "lqr" and solution.lqr is None:
        raise RuntimeError(solution.lqr_error or "LQR undefined")
    if solution.ilqr.status == "failed" and controller != "lqr":
        raise RuntimeError(f"iLQR failed: {solution.ilqr.reason}")
    # MPC is not part of the solve here (mpc.enabled is off): its law alone
    law = mpc_law(solution) if controller == "mpc" else getattr(solution, controller)
    spec = replace(plant_spec(config), seed=seeds.start)
    problem = solution.scenario.problem
    measured = run_block(problem, {controller: law}, spec, seeds, backend=solution.backends)[controller]
    out = {}
    for key, v in measured.items():
        if key == "xy":
            continue
        if not np.all(np.isfinite(v)):
            raise RuntimeError(f"{key} is not finite on some seed (the closed loop diverged)")
        out[key] = float({"mean": np.mean, "p95": lambda a: np.percentile(a, 95), "worst": np.max}[stat](v))
    return out


def _judge(spec: TuneSpec, stats: dict[str, float]) -> tuple[list[float], list[float], bool]:
    """(objective values, values told to the sampler, feasible)."""
    values = [stats[name] for name in spec.objectives]
    violation = sum(max(0.0, (stats[c.metric] - c.bound) / max(abs(c.bound), 1e-12)) for c in spec.constraints)
    told = [v + PENALTY * violation for v in values] if violation > 0 else values
    return values, told, violation == 0.0


def _sampler(spec: TuneSpec, free: list[FreeParam], start: dict[str, float]):
    import optuna

    if spec.sampler == "cmaes":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # x0 / sigma0 are flagged as deprecated, and are what a warm start needs
            return optuna.samplers.CmaEsSampler(
                x0=start,
                sigma0=CMA_SIGMA0,
                popsize=CMA_POPSIZE,
                use_separable_cma=True,
                seed=spec.seed,
                warn_independent_sampling=False,
            )
    if spec.sampler == "coordinate":  # every point is enqueued by `CoordinateSearch`: this sampler draws none
        return optuna.samplers.RandomSampler(seed=spec.seed)
    if spec.sampler == "tpe":
        return optuna.samplers.TPESampler(seed=spec.seed, multivariate=True)
    if spec.sampler == "gp":
        return optuna.samplers.GPSampler(seed=spec.seed)
    return optuna.samplers.RandomSampler(seed=spec.seed)


class CoordinateSearch:
    """Coordinate search with a quadratic model, for the default single-objective search.

    An iteration polls the centre +- h along each free setting (log10 of it on a log scale), fits
    the parabola through each setting's three values (a central difference for the slope, one for
    the curvature) and then tries half and all of the step to the minimum of every parabola at
    once, each setting moved at most 2h (downhill 2h where the curvature is not positive; half
    first: the weights interact, so the sum of their own minima can overshoot). The best point seen
    becomes the centre; an iteration that found nothing better halves h. It suits this objective:
    with the same seeds every trial the objective is deterministic (finite differences mean
    something), and the weights act mostly one at a time (their valleys are near the axes).
    It is a finite-difference Newton step with a diagonal Hessian in a box trust region
    (Conn, Scheinberg and Vicente 2009, "Introduction to derivative-free optimization", ch. 9-10).

    Ask/tell in batches: `propose(n)` gives up to `n` new points (params; the model steps come
    after all of their polls were told), `tell(points, values)` takes the value told for each
    (`inf` for a failed trial); tell the start first. `seed` orders the polls; the search is
    otherwise deterministic. 2 * (number of free settings) + 2 trials an iteration."""

    def __init__(self, free: list[FreeParam], start: dict[str, float], seed: int):
        self.free = free
        self.center = {f.key: self._coord(f, start[f.key]) for f in free}
        self.value, self.started = math.inf, False
        self.scale = 1.0  # h = scale * each setting's first step
        self.order = [int(i) for i in np.random.default_rng(seed).permutation(len(free))]
        self.seen: dict[tuple, float] = {}  # point -> value told, this iteration
        self.polls: list[dict[str, float]] = []  # still to propose, this iteration
        self.stepped = False  # the model steps of this iteration were proposed

    @staticmethod
    def _coord(f: FreeParam, value: float) -> float:
        return math.log10(value) if f.log else float(value)

    @staticmethod
    def _value(f: FreeParam, coord: float) -> float:
        value = min(max(10.0**coord if f.log else coord, f.low), f.high)
        return int(round(value)) if f.integer else value

    def _h(self, f: FreeParam) -> float:
        size = COORD_DECADES if f.log else COORD_FRACTION * (f.high - f.low)
        return max(size * self.scale, 1.0) if f.integer else size * self.scale

    def _point(self, moves: dict[str, float]) -> dict[str, float]:
        return {f.key: self._value(f, self.center[f.key] + moves.get(f.key, 0.0)) for f in self.free}

    @staticmethod
    def _key(point: dict[str, float]) -> tuple:
        return tuple(sorted(point.items()))

    def _begin(self) -> None:
        """A new iteration around the centre: its polls, the centre's value known."""
        centre = self._point({})
        self.seen = {self._key(centre): self.value}
        self.polls, self.stepped = [], False
        for i in self.order:
            f = self.free[i]
            for sign in (1, -1):
                point = self._point({f.key: sign * self._h(f)})
                if self._key(point) not in self.seen and point not in self.polls:
                    self.polls.append(point)

    def _model_steps(self) -> list[dict[str, float]]:
        """Half, then all of the step to the minimum of each setting's parabola through its polls
        (at most 2h each): the weights interact, so the sum of their own minima can overshoot."""
        centre, moves = self._point({}), {}
        for f in self.free:
            h, f0 = self._h(f), self.value
            sides = []
            for sign in (1, -1):
                point = self._point({f.key: sign * h})
                d = self._coord(f, point[f.key]) - self.center[f.key]
                value = self.seen.get(self._key(point), math.inf)
                if point != centre and math.isfinite(value):
                    sides.append((d, value))
            if len(sides) == 2:
                (b, fb), (a, fa) = sides  # b > 0 > a
                slope_b, slope_a = (fb - f0) / b, (f0 - fa) / -a
                curvature = 2 * (slope_b - slope_a) / (b - a)
                slope = (slope_b * -a + slope_a * b) / (b - a)
                move = -slope / curvature if curvature > 0 else -math.copysign(2 * h, slope)
            elif len(sides) == 1:
                move = 2 * sides[0][0] if sides[0][1] < f0 else 0.0
            else:
                move = 0.0
            moves[f.key] = min(max(move, -2 * h), 2 * h)
        half, full = self._point({k: m / 2 for k, m in moves.items()}), self._point(moves)
        return [half] if half == full else [half, full]

    def propose(self, n: int) -> list[dict[str, float]]:
        """The next points, up to `n`: this iteration's polls, then its two model steps."""
        for _ in range(60):  # each pass either proposes or halves h (model steps onto points already seen)
            if not self.polls and self.stepped:
                self._begin()
            if self.polls:
                points, self.polls = self.polls[:n], self.polls[n:]
                return points
            self.stepped = True
            self.polls = [p for p in self._model_steps() if self._key(p) not in self.seen]
            if not self.polls:
                self._end()
        return [self._point({})]  # h has shrunk to nothing: the centre again

    def _end(self) -> None:
        best = min(self.seen.items(), key=lambda kv: kv[1])
        if best[1] < self.value:
            self.value, self.center = best[1], {f.key: self._coord(f, dict(best[0])[f.key]) for f in self.free}
        else:
            self.scale /= 2
        self.polls, self.stepped = [], True

    def tell(self, points: list[dict[str, float]], values: list[float]) -> None:
        """The values told for `points` (lower is better); the start first."""
        if not self.started:  # the start
            self.value, self.started = values[0], True
            self._begin()
            return
        for point, value in zip(points, values, strict=True):
            self.seen[self._key(point)] = value
        if self.stepped and not self.polls:
            self._end()


def _distributions(free: list[FreeParam]) -> dict:
    import optuna

    return {
        f.key: optuna.distributions.IntDistribution(int(f.low), int(f.high), log=f.log)
        if f.integer
        else optuna.distributions.FloatDistribution(f.low, f.high, log=f.log)
        for f in free
    }


Progress = Callable[[int, int, "Trial | None", "list[Trial]"], object]
"""`progress(done, trials, best_so_far, trials_so_far)`, called after every told trial."""


NEEDS_EXTRA = "needs the optional extra: pip install -e '.[tune]' (package optuna)"


def tuning_missing() -> str | None:
    """Why tuning cannot run in this install (the `tune` extra is missing), or None."""
    return None if importlib.util.find_spec("optuna") is not None else NEEDS_EXTRA


def run_tuning(
    config: Config,
    spec: TuneSpec,
    executor: Executor | None = None,
    progress: Progress | None = None,
    cancel: threading.Event | None = None,
    base_dir: Path | None = None,
) -> TuneResult:
    """Tune `config` for `spec`: `spec.trials` trials in batches of `spec.batch` on `executor`
    (None: in this thread), then the held-out check. `cancel.set()` stops after the running
    batch; the result keeps the best so far. Bad input, a sampler's package missing, a
    noise-free plant or MPC without `mpc.enabled`: `ConfigError` naming the argument;
    the `tune` extra missing: `ConfigError` naming `tune` (`check_tuning`, before any trial)."""
    started = time.perf_counter()
    free = check_tuning(config, spec, base_dir)
    import optuna

    cancel = cancel or threading.Event()
    K, first = spec.runs, config["plant.seed"]
    train, heldout = range(first, first + K), range(first + K, first + 2 * K)
    start = {f.key: min(max(config[f.key], f.low), f.high) for f in free}
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(directions=["minimize"] * len(spec.objectives), sampler=_sampler(spec, free, start))
    study.enqueue_trial(start)
    coord_search = CoordinateSearch(free, start, spec.seed) if spec.sampler == "coordinate" else None
    distributions = _distributions(free)
    trials: list[Trial] = []

    def submit(values: dict[str, Any], seeds: range):
        args = (values, base_dir, spec.controller, seeds, spec.stat)
        if executor is None:
            return _Done(evaluate, args)
        return executor.submit(evaluate, *args)

    while len(trials) < spec.trials and not cancel.is_set():
        size = 1 if not trials else min(spec.batch, spec.trials - len(trials))  # the start alone: it fixes the space
        points = [start]
        if coord_search is not None and trials:  # the coordinate search chooses the points; Optuna records them
            points = coord_search.propose(size)
            for point in points:
                study.enqueue_trial(point)
            size = len(points)
        asked = [study.ask(distributions) for _ in range(size)]
        told_values = []
        pending = [submit(dict(config) | t.params, train) for t in asked]
        for asked_trial, future in zip(asked, pending, strict=True):
            trial = Trial(asked_trial.number, dict(asked_trial.params))
            try:
                trial.stats = future.result()
            except Exception as exc:  # a failed solve or a diverged loop: the trial fails, the search goes on
                trial.error = str(exc) or type(exc).__name__
            if trial.error is None:
                trial.values, told, trial.feasible = _judge(spec, trial.stats)
                study.tell(asked_trial, told)
            else:
                told = [math.inf]
                study.tell(asked_trial, state=optuna.trial.TrialState.FAIL)
            told_values.append(told[0])
            trials.append(trial)
            if progress is not None:
                progress(len(trials), spec.trials, _best(trials, spec), trials)
        if coord_search is not None:
            coord_search.tell(points, told_values)
    best = _best_set(trials, spec)
    held: dict[str, dict[str, float]] = {}
    checks = {"start": start, **{f"trial {t.number}": t.params for t in best}}
    futures = {name: submit(dict(config) | params, heldout) for name, params in checks.items()}
    for name, future in futures.items():
        try:
            held[name] = future.result()
        except Exception as exc:
            held[name] = {"error": str(exc)}
    if len(best) == 1:
        held["tuned"] = held.pop(f"trial {best[0].number}")
    return TuneResult(
        spec,
        config,
        free,
        trials,
        best,
        held,
        train,
        heldout,
        spec.sampler,
        cancelled=cancel.is_set() and len(trials) < spec.trials,
        elapsed_s=time.perf_counter() - started,
    )


class _Done:
    """A computed-here stand-in for a future (no executor): `result()` returns or raises."""

    def __init__(self, fn: Callable, args: tuple):
        try:
            self._value, self._error = fn(*args), None
        except Exception as exc:
            self._value, self._error = None, exc

    def result(self) -> Any:
        if self._error is not None:
            raise self._error
        return self._value


def _best(trials: list[Trial], spec: TuneSpec) -> Trial | None:
    feasible = [t for t in trials if t.feasible]
    return min(feasible, key=lambda t: t.values[0]) if feasible and len(spec.objectives) == 1 else None


def _best_set(trials: list[Trial], spec: TuneSpec) -> list[Trial]:
    """The best feasible trial, or the Pareto front of the feasible trials (two objectives)."""
    feasible = [t for t in trials if t.feasible]
    if len(spec.objectives) == 1:
        return [min(feasible, key=lambda t: t.values[0])] if feasible else []
    front = [
        t
        for t in feasible
        if not any(
            all(a <= b for a, b in zip(o.values, t.values, strict=True)) and o.values != t.values for o in feasible
        )
    ]
    return sorted(front, key=lambda t: t.values)


def tuned_config(result: TuneResult, trial: Trial | None = None) -> Config:
    """The config with a trial's values (default: the best; the config itself if none)."""
    trial = trial or (result.best[0] if result.best else None)
    return result.config if trial is None else result.config.replace(trial.params)


def provenance(result: TuneResult, trial: Trial | None = None) -> dict[str, Any]:
    """What the tuning was: objective, constraints, seeds, trials, values train and held-out of
    `trial` (default: the best; the dashboard may apply another trial of a Pareto front)."""
    spec, best = result.spec, trial or (result.best[0] if result.best else None)
    held = "tuned" if best is None else heldout_name(result, best)
    start_trial = next((t for t in result.trials if t.number == 0), None)
    return {
        "tool": "tracktune tune",
        "objective": list(spec.objectives),
        "stat": spec.stat,
        "controller": spec.controller,
        "constraints": [str(c) for c in spec.constraints],
        "free": [f.key for f in result.free],
        "sampler": result.sampler,
        "search_seed": spec.seed,
        "trials": len(result.trials),
        "trials_asked": spec.trials,
        "cancelled": result.cancelled,
        "train_seeds": [result.train_seeds.start, result.train_seeds.stop - 1],
        "heldout_seeds": [result.heldout_seeds.start, result.heldout_seeds.stop - 1],
        "best_trial": None if best is None else best.number,
        "value": {
            "train": None if best is None else dict(zip(spec.objectives, best.values, strict=True)),
            "heldout": _objective_values(result, held),
            "start_train": None if start_trial is None or start_trial.error else start_trial.objective_stats(spec),
            "start_heldout": _objective_values(result, "start"),
        },
    }


def heldout_name(result: TuneResult, trial: Trial) -> str:
    """The key of `trial`'s held-out values in `result.heldout`: "tuned" for the one best trial."""
    return "tuned" if result.best == [trial] else f"trial {trial.number}"


def _objective_values(result: TuneResult, name: str) -> dict[str, float] | None:
    stats = result.heldout.get(name)
    if not stats or "error" in stats:
        return None
    return {o: stats[o] for o in result.spec.objectives}


def tuned_yaml(result: TuneResult) -> str:
    """TUNED.yaml: the full config with the tuned values and a `provenance` section (ignored on load)."""
    return dump_yaml(tuned_config(result), provenance=provenance(result))


def result_json(result: TuneResult) -> dict[str, Any]:
    """The `tracktune.tune/1` document: the provenance, every trial, the front, held-out values."""
    return {
        "schema": SCHEMA,
        "provenance": provenance(result),
        "free": [{"key": f.key, "low": f.low, "high": f.high, "log": f.log} for f in result.free],
        "trials": [
            {
                "number": t.number,
                "params": t.params,
                "values": t.values,
                "feasible": t.feasible,
                "stats": t.stats,
                "error": t.error,
            }
            for t in result.trials
        ],
        "best": [t.number for t in result.best],
        "heldout": result.heldout,
        "elapsed_s": result.elapsed_s,
    }
