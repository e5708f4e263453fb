"""Optional compiled kernels (numba, `pip install -e '.[fast]'`) for iLQR's sequential recursions.

The same mathematics as `riccati.backward_pass` and `backends.forward_pass` with explicit loops,
driven by `backends.NumbaBackend`; the tests check it agrees with the numpy backend to 1e-10.
Models provide their scalar dynamics as `Model.step_into`. numba is imported only when a kernel is first needed.

Every kernel is compiled for one explicit signature (`_signatures`: read-only inputs of any
layout, fresh C-ordered outputs), eagerly, when it is first asked for: numba then keeps one
cache entry per kernel and a fresh process loads them all from its cache (`solvers/__pycache__`,
or `NUMBA_CACHE_DIR`) instead of compiling. The time that takes is `setup_time_s`, apart from
any solve.
"""

from __future__ import annotations

import functools
import importlib.util
import time
from collections.abc import Callable
from types import FunctionType, SimpleNamespace
from typing import TYPE_CHECKING

import numpy as np

from .boxqp import box_corner

if TYPE_CHECKING:
    from .models import Model



@functools.cache
def installed() -> bool:
    """Whether numba is installed (a fact of this environment, not a choice: backends are chosen
    by `solvers.backends.BackendChoice`)."""
    return importlib.util.find_spec("numba") is not None


AVAILABLE = installed()  # the same fact, for `if fast.AVAILABLE:` in tests and benchmarks

_kernels: SimpleNamespace | None = None  # caches of what is compiled (or loaded) in this process
_steps: dict = {}
_rollouts: dict = {}
_setup_s = 0.0  # seconds this process spent loading (or compiling) kernels: `setup_time_s`


def _signatures() -> SimpleNamespace:
    """The kernels' argument types, one signature each: inputs float64 arrays of any layout,
    read-only or not (callers pass views, e.g. a broadcast start), outputs writable C arrays."""
    from numba import types

    f8, flag = types.float64, types.boolean

    def In(ndim):  # noqa: N802  (a type)
        return types.Array(f8, ndim, "A", readonly=True)

    def Out(ndim):  # noqa: N802
        return types.Array(f8, ndim, "C")

    return SimpleNamespace(
        # A, B, dX, dU, Q, R, Qf, mu, hxx, hux, huu, ddp, U, limits -> k_ff, K_fb, gradient
        backward=(In(3), In(3), In(2), In(2), In(2), In(2), In(2), f8, In(3), In(3), In(3), flag, In(2), In(1))
        + (Out(2), Out(3), Out(2)),
        # A, lx, lf -> lam
        costates=(In(3), In(2), In(1), Out(2)),
        # X, U, X_new, U_new, r, ur, Q, R, Qf
        cost_change=(In(2),) * 9,
        # x0, X, U, k_ff, K_fb, alpha, dt, limits -> X_new, U_new
        rollout=(In(1), In(2), In(2), In(2), In(3), f8, f8, In(1), Out(2), Out(2)),
        # A, B, k_ff, K_fb -> step_X, step_U
        linear_step=(In(3), In(3), In(2), In(3), Out(2), Out(2)),
        # A, G, Q (per knot), max_iterations, tolerance -> S, converged
        dare=(In(3), In(3), In(3), types.int64, f8, Out(3), types.Array(flag, 1, "C")),
    )


def _timed_setup(build: Callable):
    """`build()`, its time added to `setup_time_s`."""
    global _setup_s
    start = time.perf_counter()
    try:
        return build()
    finally:
        _setup_s += time.perf_counter() - start


def setup_time_s() -> float:
    """Seconds this process has spent loading the kernels from numba's cache (or compiling
    them, the first time on this machine), on top of any solve time: what to report as
    `setup_time_s` next to `solve_time_s`."""
    return _setup_s


def kernels() -> SimpleNamespace:
    """`backward`, `costates`, `cost_change`, `linear_step` and `dare`, compiled (or loaded from numba's
    cache) on first use (the rollouts, one per model: `compiled_rollout`)."""
    global _kernels
    if _kernels is None:
        _kernels = _timed_setup(_build_kernels)
    return _kernels


def _build_kernels() -> SimpleNamespace:
    import numba

    global _box_corner, _clamp_step, _matmul, _invert
    jit, sig = numba.njit(cache=True), _signatures()
    _box_corner = jit(box_corner)  # called from `_clamp_step`, which `_backward` calls: compiled first
    _clamp_step = jit(_clamp_step_py)
    _matmul, _invert = jit(_matmul_py), jit(_invert_py)  # called from `_dare`
    return SimpleNamespace(
        backward=numba.njit(sig.backward, cache=True)(_backward),
        costates=numba.njit(sig.costates, cache=True)(_costates),
        cost_change=numba.njit(sig.cost_change, cache=True)(_cost_change),
        linear_step=numba.njit(sig.linear_step, cache=True)(_linear_step),
        dare=numba.njit(sig.dare, cache=True)(_dare),
    )


def load(model: Model) -> float:
    """Load (or compile) every kernel `model` needs; returns the seconds it took (0 once loaded)."""
    before = _setup_s
    kernels()
    compiled_rollout(model)
    return _setup_s - before


def preload() -> None:
    """Load (or compile) every kernel for every model, for long-running processes (the
    dashboard, which then solves every horizon on them: `BackendChoice.preloaded()`); the
    first compile on a machine takes seconds."""
    from .models import MODELS

    for model in MODELS.values():
        load(model)


def compiled_step(model: Model) -> Callable:
    """The model's `step_into`, compiled."""
    if model.name not in _steps:
        import numba

        _steps[model.name] = numba.njit(cache=True)(model.step_into)
    return _steps[model.name]


def compiled_rollout(model: Model) -> Callable:
    """The closed-loop rollout of `model`, compiled: `(x0, X, U, k_ff, K_fb, alpha, dt, limits,
    X_new, U_new) -> ok` (see `_rollout_with`)."""
    if model.name not in _rollouts:
        _rollouts[model.name] = _timed_setup(lambda: _build_rollout(model))
    return _rollouts[model.name]


def _build_rollout(model: Model) -> Callable:
    import numba
    from numba.extending import register_jitable

    # numba keys a closure's cache on its pickled contents. A compiled step would pickle with a
    # per-process id (a miss, and one more cache entry, in every process); the plain function
    # pickles by name; this copy of it, which no module holds, pickles by its code: the same in
    # every process, and an edit of `step_into` recompiles. It is inlined where called.
    code = model.step_into.__code__
    step = register_jitable(FunctionType(code, model.step_into.__globals__, f"{model.name}_step_into"))
    return numba.njit(_signatures().rollout, cache=True)(_rollout_with(step))


def _costates(A, lx, lf, lam):
    """Fill `lam (N, n)` with the costates `lam_t = lx_t + A_t' lam_{t+1}`, `lam_{N-1} = lf` from
    `A (N-1, n, n)`, `lx (N-1, n)`, `lf (n,)`: `scan.costates` one knot at a time (what `_backward`
    computes on its way, needed before it for DDP's terms)."""
    T, n = lx.shape
    for i in range(n):
        lam[T, i] = lf[i]
    for t in range(T - 1, -1, -1):
        for i in range(n):
            s = lx[t, i]
            for l in range(n):
                s += A[t, l, i] * lam[t + 1, l]
            lam[t, i] = s


def _backward(A, B, dX, dU, Q, R, Qf, mu, hxx, hux, huu, ddp, U, limits, k_ff, K_fb, gradient):
    """Fill `k_ff (N-1, m)`, `K_fb (N-1, m, n)`, `gradient (N-1, m)`; return (ok, dV1, dV2).

    `hxx (N-1, n, n)`, `hux (N-1, m, n)`, `huu (N-1, m, m)` (DDP's costate-weighted second
    derivatives, `Model.hessian_terms`) are added to the Hessians when `ddp`. Finite `limits (m,)`
    bound the controls `U (N-1, m)` + step (two controls): `k` solves the 2x2 box QP as
    `riccati._box_qp_2` does, and the clamped controls get no feedback."""
    T, n, m = B.shape
    nz = n + m
    Vx = np.ascontiguousarray(Qf) @ np.ascontiguousarray(dX[T])  # inputs may be any layout: BLAS wants C
    Vxx = Qf.copy()
    lam = Vx.copy()
    lam_new = np.empty(n)
    H = np.empty((nz, nz))
    g = np.empty(nz)
    VxxAB = np.empty((n, nz))
    Quu = np.empty((m, m))
    Quu_inv = np.empty((m, m))
    Quuk = np.empty(m)  # Quu k
    QuuK = np.empty((m, n))  # Quu K + Qux
    dV1 = 0.0
    dV2 = 0.0
    Z = np.empty((n, nz))  # [A_t B_t]
    lz = np.empty(nz)  # [Q dx_t; R du_t]
    for t in range(T - 1, -1, -1):
        for i in range(n):
            for j in range(n):
                Z[i, j] = A[t, i, j]
            for j in range(m):
                Z[i, n + j] = B[t, i, j]
        for i in range(n):
            s = 0.0
            for l in range(n):
                s += Q[i, l] * dX[t, l]
            lz[i] = s
        for i in range(m):
            s = 0.0
            for l in range(m):
                s += R[i, l] * dU[t, l]
            lz[n + i] = s
        # VxxAB = Vxx Z and H = Z' Vxx Z: the Jacobians' exact zeros skipped (most of diffdrive7's), the
        # terms summed in the same order, so the sums are the same to the bit
        VxxAB[:, :] = 0.0
        for l in range(n):
            for j in range(nz):
                z = Z[l, j]
                if z != 0.0:
                    for i in range(n):
                        VxxAB[i, j] += Vxx[i, l] * z
        # H = blockdiag(Q, R) + Z' Vxx Z (+ lam . f_zz);  g = lz + Z' Vx;  gradient = lu + B' lam
        for i in range(nz):
            s_g = 0.0
            s_l = 0.0
            for l in range(n):
                s_g += Z[l, i] * Vx[l]
                s_l += Z[l, i] * lam[l]
            g[i] = lz[i] + s_g
            if i >= n:
                gradient[t, i - n] = lz[i] + s_l
            for j in range(i, nz):
                H[i, j] = 0.0
            for l in range(n):
                z = Z[l, i]
                if z != 0.0:
                    for j in range(i, nz):
                        H[i, j] += z * VxxAB[l, j]
            for j in range(i, nz):
                if i < n and j < n:
                    H[i, j] += Q[i, j]
                elif i >= n and j >= n:
                    H[i, j] += R[i - n, j - n]
        if ddp:  # weighted by the costate lam_{t+1} (Pantoja's Newton step, as riccati.backward_pass)
            for i in range(n):
                for j in range(i, n):
                    H[i, j] += hxx[t, i, j]
                for a in range(m):
                    H[i, n + a] += hux[t, a, i]
            for a in range(m):
                for b in range(a, m):
                    H[n + a, n + b] += huu[t, a, b]
        for i in range(nz):
            for j in range(i + 1, nz):
                H[j, i] = H[i, j]
        for i in range(n):  # lam = lx + A' lam (the gradient above used the old lam)
            s = lz[i]
            for l in range(n):
                s += A[t, l, i] * lam[l]
            lam_new[i] = s
        lam[:] = lam_new
        for i in range(m):  # the subproblem's mu |du|^2 / 2: in the gains and in the value update alike
            H[n + i, n + i] += mu
        for i in range(m):
            for j in range(m):
                Quu[i, j] = H[n + i, n + j]
        if m == 2:
            det = Quu[0, 0] * Quu[1, 1] - Quu[0, 1] * Quu[1, 0]
            if Quu[0, 0] <= 0.0 or det <= 0.0:
                return False, 0.0, 0.0
            Quu_inv[0, 0] = Quu[1, 1] / det
            Quu_inv[1, 1] = Quu[0, 0] / det
            Quu_inv[0, 1] = -Quu[0, 1] / det
            Quu_inv[1, 0] = -Quu[1, 0] / det
        else:
            if np.linalg.eigvalsh(Quu).min() <= 0.0:
                return False, 0.0, 0.0
            Quu_inv[:, :] = np.linalg.inv(Quu)
        for i in range(m):
            s = 0.0
            for j in range(m):
                s += Quu_inv[i, j] * g[n + j]
            k_ff[t, i] = -s
            for c in range(n):
                s = 0.0
                for j in range(m):
                    s += Quu_inv[i, j] * H[n + j, c]
                K_fb[t, i, c] = -s
        if m == 2 and (np.isfinite(limits[0]) or np.isfinite(limits[1])):
            _clamp_step(Quu, g[n:], H[n:, :n], -limits - U[t], limits - U[t], k_ff[t], K_fb[t])
        # Vx = Qx + K' Quu k + K' Qu + Qux' k;  Vxx = Qxx + K' Quu K + K' Qux + Qux' K
        for a in range(m):  # Quu k + Qu and Quu K + Qux, once per step
            qk = 0.0
            for b in range(m):
                qk += H[n + a, n + b] * k_ff[t, b]
            Quuk[a] = qk
            for j in range(n):
                qK = 0.0
                for b in range(m):
                    qK += H[n + a, n + b] * K_fb[t, b, j]
                QuuK[a, j] = qK + H[n + a, j]
        for i in range(n):
            s = g[i]
            for a in range(m):
                s += K_fb[t, a, i] * (Quuk[a] + g[n + a]) + H[n + a, i] * k_ff[t, a]
            Vx[i] = s
        for i in range(n):
            for j in range(i, n):
                s = H[i, j]
                for a in range(m):
                    s += K_fb[t, a, i] * QuuK[a, j] + H[n + a, i] * K_fb[t, a, j]
                Vxx[i, j] = s
                Vxx[j, i] = s
        for a in range(m):
            dV1 += k_ff[t, a] * g[n + a]
            dV2 += 0.5 * k_ff[t, a] * Quuk[a]
    return True, dV1, dV2


def _clamp_step_py(Quu, Qu, Qux, lower, upper, k, K):
    """The box-QP step of two controls, in place: `k` the minimizer of `1/2 k'Quu k + Qu'k` on
    `lower <= k <= upper` (as `riccati._box_qp_2`), `K` zero in the rows of clamped controls."""
    if lower[0] <= k[0] <= upper[0] and lower[1] <= k[1] <= upper[1]:
        return  # the unconstrained step is feasible
    i, bound, xj = _box_corner(Quu, Qu, lower, upper)
    j = 1 - i
    k[i], k[j] = bound, xj
    for c in range(K.shape[1]):
        K[i, c] = 0.0
        K[j, c] = -Qux[j, c] / Quu[j, j] if lower[j] < xj < upper[j] else 0.0


_box_corner = box_corner  # both replaced by their compiled forms in `kernels`
_clamp_step = _clamp_step_py


def _rollout_with(step):
    """The closed-loop rollout kernel of one model, its `step` built in (a step passed as an
    argument would be re-typed on every call, ~10 us, and could not be cached)."""

    def rollout(x0, X, U, k_ff, K_fb, alpha, dt, limits, X_new, U_new):
        """Closed-loop rollout `u = clip(U + alpha k + K (x - X), -limits, limits)`; False if it
        left the finite numbers."""
        T, m = U.shape
        n = x0.shape[0]
        x = x0.copy()
        u = np.empty(m)
        nxt = np.empty(n)
        for t in range(T):
            for i in range(n):
                X_new[t, i] = x[i]
            for a in range(m):
                s = U[t, a] + alpha * k_ff[t, a]
                for j in range(n):
                    s += K_fb[t, a, j] * (x[j] - X[t, j])
                u[a] = min(max(s, -limits[a]), limits[a])
                U_new[t, a] = u[a]
            step(x, u, dt, nxt)
            for i in range(n):
                if not np.isfinite(nxt[i]):
                    return False
                x[i] = nxt[i]
        for i in range(n):
            X_new[T, i] = x[i]
        return True

    return rollout


def _linear_step(A, B, k_ff, K_fb, step_X, step_U):
    """Fill `step_X (N, n)`, `step_U (N-1, m)` with the linearized closed loop of the full step,
    `dx_{t+1} = A_t dx_t + B_t du_t`, `du_t = k_t + K_t dx_t`, `dx_0 = 0` (as `backends.linear_step`)."""
    T, n, m = B.shape
    for i in range(n):
        step_X[0, i] = 0.0
    for t in range(T):
        for a in range(m):
            s = k_ff[t, a]
            for j in range(n):
                s += K_fb[t, a, j] * step_X[t, j]
            step_U[t, a] = s
        for i in range(n):
            s = 0.0
            for j in range(n):
                s += A[t, i, j] * step_X[t, j]
            for a in range(m):
                s += B[t, i, a] * step_U[t, a]
            step_X[t + 1, i] = s


def _cost_change(X, U, X_new, U_new, r, ur, Q, R, Qf):
    """J(X_new, U_new) - J(X, U), term by term as (a - b)' W (a + b - 2 ref)."""
    T, m = U.shape
    n = X.shape[1]
    total = 0.0
    for t in range(T + 1):
        W = Qf if t == T else Q
        for i in range(n):
            d = X_new[t, i] - X[t, i]
            if d == 0.0:
                continue
            s = 0.0
            for j in range(n):
                s += W[i, j] * (X_new[t, j] + X[t, j] - 2.0 * r[t, j])
            total += d * s
        if t < T:
            for a in range(m):
                d = U_new[t, a] - U[t, a]
                s = 0.0
                for b in range(m):
                    s += R[a, b] * (U_new[t, b] + U[t, b] - 2.0 * ur[t, b])
                total += d * s
    return 0.5 * total


def _dare(A, G, Q, max_iterations, tolerance, S, converged):
    """Fill `S (N, n, n)` and `converged (N,)`: the structured doubling algorithm of `dare.dare_batch`
    one knot at a time (`A (N, n, n)`, `G = B R^-1 B' (N, n, n)`, `Q (N, n, n)`), in plain loops (BLAS calls on 3x3
    matrices cost more than the arithmetic). A knot stops at its first step below `tolerance`
    (relative); `S` is zero where it did not within `max_iterations` (the caller checks the residual)."""
    N, n, _ = A.shape
    work = np.empty((9, n, n))
    Ak, Gk, H, H_next, W, W_inv, W_inv_A, T1, T2 = work[0], work[1], work[2], work[3], work[4], work[5], work[6], \
        work[7], work[8]
    for k in range(N):
        for i in range(n):
            for j in range(n):
                Ak[i, j], Gk[i, j], H[i, j] = A[k, i, j], G[k, i, j], Q[k, i, j]
        converged[k] = False
        for _ in range(max_iterations):
            for i in range(n):  # W = I + G H
                for j in range(n):
                    s = 1.0 if i == j else 0.0
                    for l in range(n):
                        s += Gk[i, l] * H[l, j]
                    W[i, j] = s
            _invert(W, W_inv)
            _matmul(W_inv, Ak, W_inv_A)
            _matmul(H, W_inv_A, T1)  # H_next = H + Ak' H W^-1 Ak
            _matmul(Ak, T1, H_next, True)
            H_next += H
            _matmul(Ak, W_inv, T1)  # G = G + Ak W^-1 G Ak'
            _matmul(T1, Gk, T2)
            _matmul(T2, Ak, T1, False, True)
            Gk += T1
            _matmul(Ak, W_inv_A, T1)  # Ak = Ak W^-1 Ak
            Ak[:, :] = T1
            change, scale = 0.0, 0.0
            for i in range(n):
                for j in range(n):
                    change = max(change, abs(H_next[i, j] - H[i, j]))
                    scale = max(scale, abs(H_next[i, j]))
            H[:, :] = H_next
            if change <= tolerance * scale:
                converged[k] = True
                break
        for i in range(n):
            for j in range(n):
                S[k, i, j] = H[i, j] if converged[k] else 0.0


def _matmul_py(A, B, out, transpose_a=False, transpose_b=False):
    """`out = A B` (`A'` and `B'` where asked) for small square matrices, in loops."""
    n = A.shape[0]
    for i in range(n):
        for j in range(n):
            s = 0.0
            for l in range(n):
                s += (A[l, i] if transpose_a else A[i, l]) * (B[j, l] if transpose_b else B[l, j])
            out[i, j] = s


def _invert_py(M, out):
    """`out = M^-1` by Gauss-Jordan elimination with partial pivoting (NaN where `M` is singular)."""
    n = M.shape[0]
    a = M.copy()
    for i in range(n):
        for j in range(n):
            out[i, j] = 1.0 if i == j else 0.0
    for c in range(n):
        p = c
        for r in range(c + 1, n):
            if abs(a[r, c]) > abs(a[p, c]):
                p = r
        if a[p, c] == 0.0:
            out[:, :] = np.nan
            return
        if p != c:
            for j in range(n):
                a[c, j], a[p, j] = a[p, j], a[c, j]
                out[c, j], out[p, j] = out[p, j], out[c, j]
        d = 1.0 / a[c, c]
        for j in range(n):
            a[c, j] *= d
            out[c, j] *= d
        for r in range(n):
            if r != c and a[r, c] != 0.0:
                f = a[r, c]
                for j in range(n):
                    a[r, j] -= f * a[c, j]
                    out[r, j] -= f * out[c, j]


_matmul, _invert = _matmul_py, _invert_py  # replaced by their compiled forms in `kernels`


def dare_batch(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`dare.dare_batch` compiled: the stabilizing DARE solutions `S: (N, n, n)` of every knot
    `(A[k]: (n, n), B[k]: (n, m), Q, R)` and the mask `(N,)` of those taken (`dare.settled`, the
    same steps and rule as numpy's)."""
    from .dare import DOUBLING_STEPS, DOUBLING_TOLERANCE, settled

    N, n, _ = A.shape
    G = B @ np.linalg.solve(R, B.transpose(0, 2, 1))  # B R^-1 B'
    S, stopped = np.empty((N, n, n)), np.empty(N, dtype=bool)
    with np.errstate(all="ignore"):
        kernels().dare(A, G, np.broadcast_to(Q, (N, n, n)), DOUBLING_STEPS, DOUBLING_TOLERANCE, S, stopped)
    return settled(A, B, Q, R, S, stopped)
