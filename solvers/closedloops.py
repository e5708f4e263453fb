"""Many closed loops of one controller on a plant at once: one per seed, batched over a leading
seed axis.

The same periods as `plants.Plant` driven by `sim.plant_loop` (see `solvers.plants` for
the order: sensor, law, delay, lag, actuator noise, saturation, mismatch, step, process
noise), with every seed's noise drawn up front (`plants.draw_noise`, the values `Plant` draws
one period at a time). Two ways to run them, chosen by the caller's `BackendChoice` (the one its
solves ran on): the numba loops where it selects the numba backend, else the numpy loops:

- `numpy`: a loop over the N-1 periods, each one numpy call per stage over all S seeds; every
  seed's row gets exactly the bits of its own one-seed loop (tests/test_plants.py);
- `numba` (the `fast` extra, `closedloops_kernel.py`): one compiled loop over seeds and periods
  through the model's scalar `step_into`; equal to the numpy backend to round-off (1e-12; `sin`/`cos` may differ
  in the last bit).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .backends import BackendChoice
from .models import POSE
from .plants import PLANT_KINDS, PlantSpec, draw_noise, feedback, move, saturate_and_scale, speed_source
from .problem import TrackingProblem, run_measures


@dataclass(frozen=True)
class ClosedLoops:
    """`S` closed loops: true `states: (S, N, n)`, applied `controls: (S, N-1, m)` (what the
    robot ran) and `commands: (S, N-1, m)`, for `seeds` (S,); `backend` the loops that ran them
    ("numpy" or "numba")."""

    seeds: tuple[int, ...]
    states: np.ndarray
    controls: np.ndarray
    commands: np.ndarray
    backend: str

    def measures(self, problem: TrackingProblem) -> dict[str, np.ndarray]:
        """`{"cost": (S,), metric: (S,) ...}`: `run_measures` of each loop (true states, applied controls)."""
        rows = [run_measures(problem, X, U) for X, U in zip(self.states, self.controls, strict=True)]
        return {key: np.array([row[key] for row in rows]) for key in rows[0]}


def closed_loops(
    problem: TrackingProblem,
    plan_states: np.ndarray,
    plan_controls: np.ndarray,
    gains: np.ndarray,
    spec: PlantSpec,
    seeds: list[int] | range,
    backend: BackendChoice = BackendChoice(),
) -> ClosedLoops:
    """The law `u_k = plan_controls[k] + gains[k] @ (y_k - plan_states[k])` closed on `spec`'s
    plant once per seed (the spec's own `seed` is ignored), from the problem's x0.

    `plan_states: (N, n)`, `plan_controls: (N-1, m)`, `gains: (N-1, m, n)`; `backend` the
    caller's choice: the numba loops where it selects "numba" for the problem (by the problem's
    N, never by the batch, so that a run's result does not depend on how its seeds were split;
    loading the kernel from numba's disk cache costs ~0.5 s once per process, compiling it the
    first time ~10 s), else the numpy loops. The result's `backend` says which ran.
    """
    if spec.kind not in PLANT_KINDS:
        raise ValueError(f"plant.kind: unknown plant {spec.kind!r}; allowed: {', '.join(PLANT_KINDS)}")
    seeds = [int(s) for s in seeds]
    T = plan_states.shape[0] - 1
    noise = draw_noise(spec, T, seeds)
    name = "numba" if backend.select(problem).name == "numba" else "numpy"
    run = _numba_loops if name == "numba" else _numpy_loops
    X, applied, commands = run(problem, plan_states, plan_controls, gains, spec, noise)
    return ClosedLoops(tuple(seeds), X, applied, commands, name)


def _numpy_loops(problem, plan_states, plan_controls, gains, spec, noise):
    S, (N, n), m = noise.process.shape[0], plan_states.shape, plan_controls.shape[1]
    X, applied, commands = np.empty((S, N, n)), np.empty((S, N - 1, m)), np.empty((S, N - 1, m))
    X[:, 0] = problem.x0
    lag, alpha = None, spec.lag_gain(problem.dt)
    for k in range(N - 1):
        seen = X[:, k].copy()
        seen[:, POSE] += noise.sensor[:, k]
        commands[:, k] = feedback(plan_controls[k], gains[k], seen - plan_states[k])
        arrived = commands[:, max(0, k - spec.delay_steps)]
        lag = arrived if lag is None or alpha == 1.0 else lag + alpha * (arrived - lag)
        applied[:, k] = saturate_and_scale(spec, lag + noise.actuator[:, k])
        X[:, k + 1] = move(problem.model, problem.dt, spec, X[:, k], applied[:, k], noise.process[:, k])
    return X, applied, commands


def _numba_loops(problem, plan_states, plan_controls, gains, spec, noise):
    S, (N, n), m = noise.process.shape[0], plan_states.shape, plan_controls.shape[1]
    X, applied, commands = np.empty((S, N, n)), np.empty((S, N - 1, m)), np.empty((S, N - 1, m))
    from .closedloops_kernel import MODEL_INDEX, loops

    speed_from_state, (speed_v, speed_omega) = speed_source(problem.model)
    loops(
        MODEL_INDEX[problem.model.name],
        np.asarray(problem.x0, dtype=float),
        np.ascontiguousarray(plan_states, dtype=float),
        np.ascontiguousarray(plan_controls, dtype=float),
        np.ascontiguousarray(gains, dtype=float),
        noise.sensor,
        noise.actuator,
        noise.process,
        float(problem.dt),
        int(spec.delay_steps),
        spec.lag_gain(problem.dt),
        np.asarray(spec.limits, dtype=float),
        np.asarray(spec.mismatch, dtype=float),
        spec.kind == "continuous",
        int(spec.substeps),
        speed_from_state,
        speed_v,
        speed_omega,
        X,
        applied,
        commands,
    )
    return X, applied, commands
