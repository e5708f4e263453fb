"""Plants that close the loop: the planning model itself, or the continuous robot.

A plant is a callable `step(x, u) -> x_next` on the model's state `(n,)` with the commanded
control `u: (m,)` held for one period `dt` (zero-order hold). What reaches the robot is the
command with actuator noise, then saturated to the limits, then scaled by the model mismatch
(wheel-radius error on v, track-width error on omega); process noise is added to the pose
after the step. Noise draws come from the plant's own seeded generator, so a run is
reproducible.

`continuous` integrates the continuous unicycle (x' = v cos(theta), y' = v sin(theta),
theta' = omega) with RK4 in `substeps` steps per period, driven by the speeds the model moves
the pose with (the command for unicycle3, the delayed state v, omega for diffdrive7); the
model's other states update as in the model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .models import POSE, Model

PLANT_KINDS = ("model", "continuous")


@dataclass(frozen=True)
class PlantSpec:
    """`process_noise`: std of the pose noise per step (m, m, rad); `actuator_noise`: std on the
    applied (v, omega) (m/s, rad/s); `mismatch`: scale factors on (v, omega); `limits`:
    |v| <= limits[0] m/s, |omega| <= limits[1] rad/s (inf: none)."""

    kind: str = "model"
    substeps: int = 10
    process_noise: tuple[float, float, float] = (0.0, 0.0, 0.0)
    actuator_noise: tuple[float, float] = (0.0, 0.0)
    mismatch: tuple[float, float] = (1.0, 1.0)
    limits: tuple[float, float] = (np.inf, np.inf)
    seed: int = 0

    @property
    def noisy(self) -> bool:
        return any(self.process_noise) or any(self.actuator_noise)

    @property
    def exact(self) -> bool:
        """True when the plant is the planning model itself, noise-free and unlimited."""
        return self.kind == "model" and not self.noisy and self.mismatch == (1.0, 1.0) and all(np.isinf(self.limits))


def pose_speeds(model: Model, x: np.ndarray, u: np.ndarray) -> tuple[float, float]:
    """The (v, omega) the model moves its pose with during this step."""
    return (float(x[3]), float(x[4])) if model.name == "diffdrive7" else (float(u[0]), float(u[1]))


def rk4_unicycle(pose: np.ndarray, v: float, omega: float, dt: float, substeps: int) -> np.ndarray:
    """The continuous unicycle's pose after `dt` (s) at constant (v, omega), by RK4."""

    def rate(p):
        return np.array([v * np.cos(p[2]), v * np.sin(p[2]), omega])

    h = dt / substeps
    p = np.array(pose, dtype=float)
    for _ in range(substeps):
        k1 = rate(p)
        k2 = rate(p + 0.5 * h * k1)
        k3 = rate(p + 0.5 * h * k2)
        k4 = rate(p + h * k3)
        p = p + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return p


class Plant:
    """A stateful plant (its noise generator advances) built from a `PlantSpec`."""

    def __init__(self, model: Model, dt: float, spec: PlantSpec = PlantSpec()):
        if spec.kind not in PLANT_KINDS:
            raise ValueError(f"plant.kind: unknown plant {spec.kind!r}; allowed: {', '.join(PLANT_KINDS)}")
        self.model, self.dt, self.spec = model, dt, spec
        self.rng = np.random.default_rng(spec.seed)
        self._limits = np.array(spec.limits, dtype=float)
        self._scale = np.array(spec.mismatch, dtype=float)

    def applied(self, u: np.ndarray) -> np.ndarray:
        """What reaches the robot for the command `u`: noise, saturation, mismatch."""
        spec = self.spec
        if any(spec.actuator_noise):
            u = u + self.rng.normal(0.0, spec.actuator_noise)
        return np.clip(u, -self._limits, self._limits) * self._scale

    def __call__(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        u = self.applied(np.asarray(u, dtype=float))
        nxt = self.model.step(x, u, self.dt)
        if self.spec.kind == "continuous":
            v, omega = pose_speeds(self.model, x, u)
            nxt[POSE] = rk4_unicycle(x[POSE], v, omega, self.dt, self.spec.substeps)
        if any(self.spec.process_noise):
            nxt[POSE] += self.rng.normal(0.0, self.spec.process_noise)
        return nxt
