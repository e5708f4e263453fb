"""The numba kernel of `solvers.closedloops` (the `fast` extra; imported only when it is used).

A plain module-level kernel that calls the models' `step_into` compiled here, so that numba's
on-disk cache holds it across processes (a kernel built around a step passed in would be
compiled again in every process).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .models import MODELS

MODEL_INDEX = {"unicycle3": 0, "diffdrive7": 1}
_unicycle3_step = numba.njit(cache=True)(MODELS["unicycle3"].step_into)
_diffdrive7_step = numba.njit(cache=True)(MODELS["diffdrive7"].step_into)


@numba.njit(cache=True)
def _step(model, x, u, dt, out):
    if model == 0:
        _unicycle3_step(x, u, dt, out)
    else:
        _diffdrive7_step(x, u, dt, out)


@numba.njit(cache=True)
def loops(
    model, x0, plan_X, plan_U, K, sensor, actuator, process, dt, delay, alpha, limits, scale, continuous, substeps,
    pose_from_state, X, applied, commands,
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
                v = X[s, k, 3] if pose_from_state else applied[s, k, 0]
                w = X[s, k, 4] if pose_from_state else applied[s, k, 1]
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
