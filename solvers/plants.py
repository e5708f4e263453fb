"""Plants that close the loop: the planning model itself, or the continuous robot, with what
makes a real robot differ from its model.

One control period k of a closed loop, in order:

1. the controller sees `y_k = x_k + sensor noise` on the pose (x, y, theta); the other states
   are seen as they are; the metrics always measure the true state `x_k`;
2. it commands `u_k` (the feedback law on `y_k`, as it is: the exported law is the same, and
   the drive saturates below, after the delay, the lag and the actuator noise);
3. the command reaches the actuators `delay_steps` periods late: `c_k = u_{k-d}` (until the
   first command has come through, the robot runs `u_0`);
4. first-order actuator lag of time constant `actuator_lag` tau (s), sampled once per period:
   `l_k = l_{k-1} + (1 - exp(-dt / tau)) (c_k - l_{k-1})`, starting at `l_0 = c_0` (tau = 0:
   no lag);
5. actuator noise is added, then saturation to the limits, then the model mismatch (scale of
   v from a wheel-radius error, of omega from a track-width error): the result `a_k` is what
   the robot ran in the period ("applied", the controls every report shows; `u_k` is the
   command);
6. the state moves with `a_k` held for `dt` (the model's step, or for `continuous` the pose
   by RK4 of the continuous unicycle in `substeps`), then process noise is added to the pose.

Noise is drawn from three independent streams per seed (process, actuator, sensor; children
of `SeedSequence(seed)`), one draw per period each whether that noise is on or not: a
realization depends on the seed only, so every controller run with a seed meets the same
noise, and turning one noise on leaves the others' draws unchanged.

`continuous` integrates x' = v cos(theta), y' = v sin(theta), theta' = omega with RK4, driven
by the speeds the model moves the pose with (`Model.speed_states`: the applied control for
unicycle3, the delayed state v, omega for diffdrive7); the model's other states update as in
the model.

Everything here is batched over leading axes: `Plant` runs one seed step by step (MPC and the
reference loop use it), `solvers.closedloops` runs many seeds at once through the same steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .models import POSE, Model

PLANT_KINDS = ("model", "continuous")
NOISE_STREAMS = ("process", "actuator", "sensor")  # the order of the children of SeedSequence(seed)


@dataclass(frozen=True)
class PlantSpec:
    """`process_noise`: std of the pose noise per step (m, m, rad); `actuator_noise`: std on the
    applied (v, omega) (m/s, rad/s); `sensor_noise`: std of the noise on the pose the
    controller sees (m, m, rad); `delay_steps`: command delay in control periods;
    `actuator_lag`: time constant of the first-order lag of the applied (v, omega) (s);
    `mismatch`: scale factors on (v, omega); `limits`: |v| <= limits[0] m/s,
    |omega| <= limits[1] rad/s (inf: none)."""

    kind: str = "model"
    substeps: int = 10
    process_noise: tuple[float, float, float] = (0.0, 0.0, 0.0)
    actuator_noise: tuple[float, float] = (0.0, 0.0)
    mismatch: tuple[float, float] = (1.0, 1.0)
    limits: tuple[float, float] = (np.inf, np.inf)
    seed: int = 0
    sensor_noise: tuple[float, float, float] = (0.0, 0.0, 0.0)
    delay_steps: int = 0
    actuator_lag: float = 0.0

    @property
    def noisy(self) -> bool:
        return any(self.process_noise) or any(self.actuator_noise) or any(self.sensor_noise)

    @property
    def exact(self) -> bool:
        """True when the plant is the planning model itself: noise-free, unlimited, undelayed."""
        return (
            self.kind == "model"
            and not self.noisy
            and self.mismatch == (1.0, 1.0)
            and all(np.isinf(self.limits))
            and self.delay_steps == 0
            and self.actuator_lag == 0.0
        )

    @property
    def reach(self) -> tuple[float, float]:
        """The largest |v| (m/s) and |omega| (rad/s) the robot runs: the limits times the mismatch scales
        (the drive saturates what it is sent, the wheels then run that scaled); inf without limits."""
        return tuple(float(limit * abs(scale)) for limit, scale in zip(self.limits, self.mismatch, strict=True))

    def lag_gain(self, dt: float) -> float:
        """`1 - exp(-dt / tau)`: the fraction of the gap to the command the lag closes per period."""
        return 1.0 if self.actuator_lag == 0.0 else float(-np.expm1(-dt / self.actuator_lag))


def noise_generators(seed: int) -> dict[str, np.random.Generator]:
    """The three independent noise streams of a seed, by name (`NOISE_STREAMS`)."""
    children = np.random.SeedSequence(seed).spawn(len(NOISE_STREAMS))
    return {name: np.random.default_rng(child) for name, child in zip(NOISE_STREAMS, children, strict=True)}


@dataclass(frozen=True)
class NoiseDraws:
    """Noise of `S` seeds over `T` periods, scaled by the stds: `process: (S, T, 3)`,
    `actuator: (S, T, 2)`, `sensor: (S, T, 3)`."""

    process: np.ndarray
    actuator: np.ndarray
    sensor: np.ndarray


def draw_noise(spec: PlantSpec, periods: int, seeds: list[int] | range) -> NoiseDraws:
    """Every seed's noise for `periods` control periods, the same values `Plant` draws one
    period at a time."""
    draws: dict[str, list[np.ndarray]] = {name: [] for name in NOISE_STREAMS}
    stds = {"process": spec.process_noise, "actuator": spec.actuator_noise, "sensor": spec.sensor_noise}
    for seed in seeds:
        for name, rng in noise_generators(seed).items():
            draws[name].append(rng.standard_normal((periods, len(stds[name]))) * np.asarray(stds[name], dtype=float))
    return NoiseDraws(**{name: np.array(values).reshape(len(seeds), periods, -1) for name, values in draws.items()})


def speed_source(model: Model) -> tuple[bool, tuple[int, int]]:
    """Where the (v, omega) that move the model's pose in a step are (`Model.speed_states`):
    `(True, their state indices)`, or `(False, (0, 1))`: the applied control (v, omega)."""
    return (False, (0, 1)) if model.speed_states is None else (True, model.speed_states)


def pose_speeds(model: Model, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (v, omega) (m/s, rad/s) the model moves its pose with during this step from `x: (..., n)`
    with the applied `u: (..., m)`."""
    from_state, (v, omega) = speed_source(model)
    source = x if from_state else u
    return source[..., v], source[..., omega]


def rk4_unicycle(pose: np.ndarray, v, omega, dt: float, substeps: int) -> np.ndarray:
    """The continuous unicycle's pose `(..., 3)` after `dt` (s) at constant (v, omega) `(...)`, by RK4."""
    v, omega = np.asarray(v, dtype=float), np.asarray(omega, dtype=float)

    def rate(p):
        return np.stack([v * np.cos(p[..., 2]), v * np.sin(p[..., 2]), np.broadcast_to(omega, p.shape[:-1])], axis=-1)

    h = dt / substeps
    p = np.array(pose, dtype=float)
    for _ in range(substeps):
        k1 = rate(p)
        k2 = rate(p + 0.5 * h * k1)
        k3 = rate(p + 0.5 * h * k2)
        k4 = rate(p + h * k3)
        p = p + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return p


def feedback(plan_control: np.ndarray, gain: np.ndarray, error: np.ndarray) -> np.ndarray:
    """`plan_control + gain @ error` batched over `error: (..., n)`, `gain: (m, n)`, written
    elementwise so that every seed of a batch gets the bits of its own one-seed run."""
    return plan_control + (gain * error[..., None, :]).sum(axis=-1)


def saturate_and_scale(spec: PlantSpec, u: np.ndarray) -> np.ndarray:
    """Saturation to the limits, then the mismatch scales. `u: (..., 2)`."""
    return np.clip(u, -np.asarray(spec.limits, dtype=float), np.asarray(spec.limits, dtype=float)) * np.asarray(
        spec.mismatch, dtype=float
    )


def move(model: Model, dt: float, spec: PlantSpec, x: np.ndarray, a: np.ndarray, process: np.ndarray) -> np.ndarray:
    """The next true state `(..., n)` from `x` with the applied `a` held for `dt`, plus the
    process noise `(..., 3)` on the pose."""
    nxt = model.step(x, a, dt)
    if spec.kind == "continuous":
        v, omega = pose_speeds(model, x, a)
        nxt[..., POSE] = rk4_unicycle(x[..., POSE], v, omega, dt, spec.substeps)
    nxt[..., POSE] += process
    return nxt


class Plant:
    """One seed's plant, stepped period by period (its noise streams, delay line and lag
    state advance): `observe(x)` is what the controller sees, `plant(x, u)` the next true
    state for the command `u`; `history` lists the applied controls `(m,)` so far."""

    def __init__(self, model: Model, dt: float, spec: PlantSpec = PlantSpec()):
        if spec.kind not in PLANT_KINDS:
            raise ValueError(f"plant.kind: unknown plant {spec.kind!r}; allowed: {', '.join(PLANT_KINDS)}")
        self.model, self.dt, self.spec = model, dt, spec
        self._rngs = noise_generators(spec.seed)
        self._commands: list[np.ndarray] = []
        self._lag: np.ndarray | None = None
        self.history: list[np.ndarray] = []

    def _draw(self, name: str, std: tuple[float, ...]) -> np.ndarray:
        return self._rngs[name].standard_normal(len(std)) * np.asarray(std, dtype=float)

    def observe(self, x: np.ndarray) -> np.ndarray:
        """The state `(n,)` as the controller sees it (sensor noise on the pose)."""
        seen = np.array(x, dtype=float)
        seen[POSE] += self._draw("sensor", self.spec.sensor_noise)
        return seen

    def actuate(self, u: np.ndarray) -> np.ndarray:
        """What the robot runs this period for the command `u: (m,)`: delay, lag, noise,
        saturation, mismatch (recorded in `history`)."""
        self._commands.append(np.array(u, dtype=float))
        arrived = self._commands[max(0, len(self._commands) - 1 - self.spec.delay_steps)]
        alpha = self.spec.lag_gain(self.dt)
        self._lag = arrived if self._lag is None or alpha == 1.0 else self._lag + alpha * (arrived - self._lag)
        applied = saturate_and_scale(self.spec, self._lag + self._draw("actuator", self.spec.actuator_noise))
        self.history.append(applied)
        return applied

    def __call__(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        applied = self.actuate(np.asarray(u, dtype=float))
        process = self._draw("process", self.spec.process_noise)
        return move(self.model, self.dt, self.spec, np.asarray(x, dtype=float), applied, process)
