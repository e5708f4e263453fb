"""Discrete forward-Euler robot models: dynamics, Jacobians and second derivatives.

A model holds no per-trajectory data; every function is batched over leading axes, so the
same code serves one state `(n,)`, a horizon `(N, n)` or a batch of candidate rollouts
`(L, n)`. Both models keep the pose `[x, y, theta]` in the first three state entries.

Units: positions in m, heading in rad, v in m/s, omega in rad/s, `dt` in s.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import numpy as np

POSE = slice(0, 3)  # x, y, theta: the first three entries of every model's state


class Model(ABC):
    """A discrete model `x+ = f(x, u; dt)` with `n` states and `m` controls."""

    name: str
    state_names: tuple[str, ...]
    control_names: tuple[str, ...]

    @property
    @abstractmethod
    def speed_states(self) -> tuple[int, int] | None:
        """Which speeds move the pose during a step: the indices of the state entries (v m/s,
        omega rad/s) of the step's starting state, or None where the controls (v m/s, omega rad/s)
        themselves move it. Each model sets it (a model without it cannot be made), so that the
        continuous plant and the compiled closed loops drive every model's pose by its own rule."""

    @property
    def n(self) -> int:
        return len(self.state_names)

    @property
    def m(self) -> int:
        return len(self.control_names)

    def pose_delay(self) -> int:
        """Steps before a control first moves the pose: the least `j` with
        `d pose_{k+j} / d u_k != 0` at a generic state (1 for `unicycle3`, whose controls are the
        speeds; 2 for `diffdrive7`, whose controls reach the pose through its speed states).
        A receding horizon shorter than this cannot see what its first control does."""
        x, u, dt = np.linspace(0.3, 0.9, self.n), np.linspace(0.2, 0.4, self.m), 0.1
        A, B = self.jacobians(x[None], u[None], dt)
        reach = B[0]
        for j in range(1, self.n + 1):
            if np.abs(reach[POSE]).max() > 0.0:
                return j
            reach = A[0] @ reach
        raise ValueError(f"model {self.name}: the controls never reach the pose")

    @abstractmethod
    def step(self, X: np.ndarray, U: np.ndarray, dt: float) -> np.ndarray:
        """Next states. `X: (..., n)`, `U: (..., m)` -> `(..., n)`."""

    @staticmethod
    @abstractmethod
    def step_into(x: np.ndarray, u: np.ndarray, dt: float, out: np.ndarray) -> None:
        """`step` for one state `(n,)` written with scalar operations, so that numba can compile
        it for the optional fast backend (`solvers.fast`); writes the next state into `out`."""

    @abstractmethod
    def jacobians(self, X: np.ndarray, U: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """`A = df/dx: (N, n, n)`, `B = df/du: (N, n, m)` at `X: (N, n)`, `U: (N, m)`."""

    @abstractmethod
    def hessians(self, X: np.ndarray, U: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Second derivatives, output index first: `fxx: (N, n, n, n)`, `fxu: (N, n, n, m)`,
        `fuu: (N, n, m, m)`, with `fxx[k, i] = d^2 f_i / dx^2` at knot k."""

    def hessian_terms(
        self, X: np.ndarray, U: np.ndarray, dt: float, lam: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """DDP's second-order terms `sum_i lam[k, i] f_i''`: `(N, n, n)` (d^2/dx^2), `(N, m, n)`
        (d^2/du dx) and `(N, m, m)` (d^2/du^2) at `X: (N, n)`, `U: (N, m)`, weighted by the costates
        `lam: (N, n)` of the next knots. This contracts `hessians`; the models override it with
        the few nonzero entries written out (no `(N, n, n, n)` array)."""
        fxx, fxu, fuu = self.hessians(X, U, dt)
        return (
            np.einsum("ki,kijl->kjl", lam, fxx),
            np.einsum("ki,kijl->klj", lam, fxu),
            np.einsum("ki,kijl->kjl", lam, fuu),
        )

    @abstractmethod
    def lift_reference(
        self, positions: np.ndarray, headings: np.ndarray, speeds: np.ndarray, turn_rates: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Reference states `r: (N, n)` and controls `ur: (N-1, m)` from the path kinematics.

        `positions: (N, 2)` m, `headings: (N,)` rad (unwrapped), `speeds: (N-1,)` m/s and
        `turn_rates: (N-1,)` rad/s by forward differences (`speeds[k]` carries the robot from
        point k to k+1). The result is dynamically consistent: rolling the model out from
        `r[0]` with `ur` reproduces `r`.
        """


class Unicycle3(Model):
    """Kinematic unicycle, state `[x, y, theta]`, control `[v, omega]`."""

    name = "unicycle3"
    state_names = ("x", "y", "theta")
    control_names = ("v", "omega")
    speed_states = None  # the controls are the speeds

    def step(self, X, U, dt):
        theta, v, omega = X[..., 2], U[..., 0], U[..., 1]
        return np.stack(
            [X[..., 0] + v * np.cos(theta) * dt, X[..., 1] + v * np.sin(theta) * dt, theta + omega * dt],
            axis=-1,
        )

    @staticmethod
    def step_into(x, u, dt, out):
        c, s = math.cos(x[2]), math.sin(x[2])
        out[0] = x[0] + u[0] * c * dt
        out[1] = x[1] + u[0] * s * dt
        out[2] = x[2] + u[1] * dt

    def jacobians(self, X, U, dt):
        N = X.shape[0]
        cos, sin, v = np.cos(X[:, 2]), np.sin(X[:, 2]), U[:, 0]
        A = np.zeros((N, 3, 3))
        A[:, 0, 0] = A[:, 1, 1] = A[:, 2, 2] = 1.0
        A[:, 0, 2] = -v * sin * dt
        A[:, 1, 2] = v * cos * dt
        B = np.zeros((N, 3, 2))
        B[:, 0, 0] = cos * dt
        B[:, 1, 0] = sin * dt
        B[:, 2, 1] = dt
        return A, B

    def hessians(self, X, U, dt):
        N = X.shape[0]
        cos, sin, v = np.cos(X[:, 2]), np.sin(X[:, 2]), U[:, 0]
        fxx = np.zeros((N, 3, 3, 3))
        fxx[:, 0, 2, 2] = -v * cos * dt
        fxx[:, 1, 2, 2] = -v * sin * dt
        fxu = np.zeros((N, 3, 3, 2))
        fxu[:, 0, 2, 0] = -sin * dt
        fxu[:, 1, 2, 0] = cos * dt
        return fxx, fxu, np.zeros((N, 3, 2, 2))

    def hessian_terms(self, X, U, dt, lam):
        N = X.shape[0]
        cos, sin, v = np.cos(X[:, 2]), np.sin(X[:, 2]), U[:, 0]
        hxx, hux = np.zeros((N, 3, 3)), np.zeros((N, 2, 3))
        hxx[:, 2, 2] = -(lam[:, 0] * v * cos + lam[:, 1] * v * sin) * dt
        hux[:, 0, 2] = (lam[:, 1] * cos - lam[:, 0] * sin) * dt
        return hxx, hux, np.zeros((N, 2, 2))

    def lift_reference(self, positions, headings, speeds, turn_rates):
        r = np.column_stack([positions, headings])
        ur = np.column_stack([speeds, turn_rates])
        return r, ur


class DiffDrive7(Model):
    """The paper's augmented differential drive, state `[x, y, theta, v, omega, dv, domega]`.

    The pose moves with the *state* `v, omega` (one step of input delay); the control
    `u = [u0, u1]` becomes the next `v, omega`, and `dv, domega` are the changes it makes.
    """

    name = "diffdrive7"
    state_names = ("x", "y", "theta", "v", "omega", "dv", "domega")
    control_names = ("v", "omega")
    speed_states = (3, 4)  # the state's v, omega: a control reaches the pose one step later

    def step(self, X, U, dt):
        theta, v, omega = X[..., 2], X[..., 3], X[..., 4]
        u0, u1 = U[..., 0], U[..., 1]
        return np.stack(
            [
                X[..., 0] + v * np.cos(theta) * dt,
                X[..., 1] + v * np.sin(theta) * dt,
                theta + omega * dt,
                u0,
                u1,
                u0 - v,
                u1 - omega,
            ],
            axis=-1,
        )

    @staticmethod
    def step_into(x, u, dt, out):
        c, s = math.cos(x[2]), math.sin(x[2])
        out[0] = x[0] + x[3] * c * dt
        out[1] = x[1] + x[3] * s * dt
        out[2] = x[2] + x[4] * dt
        out[3] = u[0]
        out[4] = u[1]
        out[5] = u[0] - x[3]
        out[6] = u[1] - x[4]

    def jacobians(self, X, U, dt):
        N = X.shape[0]
        cos, sin, v = np.cos(X[:, 2]), np.sin(X[:, 2]), X[:, 3]
        A = np.zeros((N, 7, 7))
        A[:, 0, 0] = A[:, 1, 1] = A[:, 2, 2] = 1.0
        A[:, 0, 2] = -v * sin * dt
        A[:, 0, 3] = cos * dt
        A[:, 1, 2] = v * cos * dt
        A[:, 1, 3] = sin * dt
        A[:, 2, 4] = dt
        A[:, 5, 3] = A[:, 6, 4] = -1.0
        B = np.zeros((N, 7, 2))
        B[:, 3, 0] = B[:, 5, 0] = 1.0
        B[:, 4, 1] = B[:, 6, 1] = 1.0
        return A, B

    def hessians(self, X, U, dt):
        N = X.shape[0]
        cos, sin, v = np.cos(X[:, 2]), np.sin(X[:, 2]), X[:, 3]
        fxx = np.zeros((N, 7, 7, 7))
        fxx[:, 0, 2, 2] = -v * cos * dt
        fxx[:, 0, 2, 3] = fxx[:, 0, 3, 2] = -sin * dt
        fxx[:, 1, 2, 2] = -v * sin * dt
        fxx[:, 1, 2, 3] = fxx[:, 1, 3, 2] = cos * dt
        return fxx, np.zeros((N, 7, 7, 2)), np.zeros((N, 7, 2, 2))

    def hessian_terms(self, X, U, dt, lam):
        N = X.shape[0]
        cos, sin, v = np.cos(X[:, 2]), np.sin(X[:, 2]), X[:, 3]
        hxx = np.zeros((N, 7, 7))
        hxx[:, 2, 2] = -(lam[:, 0] * v * cos + lam[:, 1] * v * sin) * dt
        hxx[:, 2, 3] = hxx[:, 3, 2] = (lam[:, 1] * cos - lam[:, 0] * sin) * dt
        return hxx, np.zeros((N, 2, 7)), np.zeros((N, 2, 2))

    def lift_reference(self, positions, headings, speeds, turn_rates):
        v = np.append(speeds, speeds[-1])  # v_{N-1} = s_{N-2}
        omega = np.append(turn_rates, turn_rates[-1])
        dv = np.diff(v, prepend=v[0])  # dv_0 = 0, dv_k = v_k - v_{k-1}
        domega = np.diff(omega, prepend=omega[0])
        r = np.column_stack([positions, headings, v, omega, dv, domega])
        ur = np.column_stack([v[1:], omega[1:]])
        return r, ur


MODELS: dict[str, Model] = {model.name: model for model in (Unicycle3(), DiffDrive7())}


def get_model(name: str) -> Model:
    """The model called `name` (one of `MODELS`)."""
    try:
        return MODELS[name]
    except KeyError:
        raise ValueError(f"model: unknown model {name!r}; allowed: {', '.join(MODELS)}") from None
