"""The numba kernel of `solvers.closedloops` (the `fast` extra; imported only when it is used).

A plain module-level kernel that calls the models' `step_into` compiled here, so that numba's
on-disk cache holds it across processes (a kernel built around a step passed in would be
compiled again in every process). The kernel's `model` argument is the model's place in
`models.MODELS` (`MODEL_INDEX`); `_step` has one branch per model, and a model without one
stops the import (not a silent step of another model). Which speeds move the pose comes in as
arguments, from the model (`plants.speed_source`).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .models import MODELS

MODEL_INDEX = {name: i for i, name in enumerate(MODELS)}  # the kernel's `model` argument
_STEPS = tuple(numba.njit(cache=True)(model.step_into) for model in MODELS.values())
if len(_STEPS) != 2:
    raise ImportError(f"closedloops_kernel: `_step` has a branch for 2 models, models.MODELS has {len(_STEPS)}")
_step_0, _step_1 = _STEPS


@numba.njit(cache=True)
def _step(model, x, u, dt, out):
    if model == 0:
        _step_0(x, u, dt, out)
    elif model == 1:
        _step_1(x, u, dt, out)
    else:
        raise ValueError("closedloops_kernel: no step for this model index")


@numba.njit(cache=True)
def loops(
    model, x0, plan_X, plan_U, K, sensor, actuator, process, dt, delay, alpha, limits, scale, continuous, substeps,
    speed_from_state, speed_v, speed_omega, X, applied, commands,
):  # fmt: skip
    S, N, n = X.shape
    m = plan_U.shape[1]
    seen = np.empty(n)
    lag = np.empty(m)
    nxt = np.empty(n)
    h = dt / substeps
    for s in range(S):
        X[s, 0] = x0
        for k in range(N - 1):
            for i in range(n):
                seen[i] = X[s, k, i]
            for i in range(3):
                seen[i] += sensor[s, k, i]
            for j in range(m):
                acc = 0.0
                for i in range(n):
                    acc += K[k, j, i] * (seen[i] - plan_X[k, i])
                commands[s, k, j] = plan_U[k, j] + acc
            arrived = max(0, k - delay)
            for j in range(m):
                c = commands[s, arrived, j]
                lag[j] = c if k == 0 or alpha == 1.0 else lag[j] + alpha * (c - lag[j])
                a = min(max(lag[j] + actuator[s, k, j], -limits[j]), limits[j])
                applied[s, k, j] = a * scale[j]
            _step(model, X[s, k], applied[s, k], dt, nxt)
            if continuous:
                v = X[s, k, speed_v] if speed_from_state else applied[s, k, speed_v]
                w = X[s, k, speed_omega] if speed_from_state else applied[s, k, speed_omega]
                px, py, pt = X[s, k, 0], X[s, k, 1], X[s, k, 2]
                for _ in range(substeps):
                    k1x, k1y = v * math.cos(pt), v * math.sin(pt)
                    t2 = pt + 0.5 * h * w
                    k2x, k2y = v * math.cos(t2), v * math.sin(t2)
                    k3x, k3y = k2x, k2y
                    t4 = pt + h * w
                    k4x, k4y = v * math.cos(t4), v * math.sin(t4)
                    px = px + (h / 6.0) * (k1x + 2 * k2x + 2 * k3x + k4x)
                    py = py + (h / 6.0) * (k1y + 2 * k2y + 2 * k3y + k4y)
                    pt = pt + (h / 6.0) * (w + 2 * w + 2 * w + w)
                nxt[0], nxt[1], nxt[2] = px, py, pt
            for i in range(3):
                nxt[i] += process[s, k, i]
            for i in range(n):
                X[s, k + 1, i] = nxt[i]
