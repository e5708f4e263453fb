"""Parallel-in-time forms of iLQR's sequential recursions, in plain numpy.

A recursion over `T` steps costs `T` rounds of small numpy calls when written as a loop, and
at a few microseconds per call that dominates a solve. Here the horizon is cut into blocks of
about `0.6 sqrt(T)` steps (`_block_length`), and each recursion runs (1) inside every block at
once, from a placeholder start, (2) across the block boundaries (the blocks' maps composed by
doubling, `log2` of the number of blocks rounds), and (3) inside every block again (or in one
batched product) from the true boundary values: about `1.2 sqrt(T) + log2(T)` rounds instead of
`T` (43 at T = 1000), each vectorized over the blocks. The results are the sequential
recursions' to round-off.

- `affine_scan`: `y_{k+1} = M_k y_k + c_k` (state rollouts, costates);
- `riccati_scan`: the backward Riccati pass of an LQ subproblem, composed block by block as
  maps of the cost-to-go (Sarkka & Garcia-Fernandez 2023, "Temporal parallelization of
  dynamic programming and linear quadratic control");
- `closed_loop_scan`: the nonlinear closed-loop rollout as Newton's method on the whole
  trajectory, each iteration one `affine_scan` (Lim et al. 2024, "Parallelizing non-linear
  sequential models over the sequence length");
- `faithful_rollout`: the line search's rollout, `closed_loop_scan` from the linear prediction,
  given up as soon as a state it has got right leaves the step's trust region, and continued by
  the plain loop in scalar arithmetic (`closed_loop_steps`) where Newton diverges.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from operator import mul, sub

import numpy as np

from .models import Model


def _block_length(T: int) -> int:
    """Steps per block: about `0.6 sqrt(T)` (phases 1 and 3 cost more per step than phase 2
    per block; measured best between 0.5 and 0.7 sqrt(T))."""
    return math.isqrt(T // 3) + 1


def affine_scan(M: np.ndarray, c: np.ndarray, y0: np.ndarray) -> np.ndarray:
    """All states of `y_{k+1} = M_k y_k + c_k` from `y0`.

    `M: (T, n, n)`, `c: (T, n)`, `y0: (n,)` -> `y: (T+1, n)` with `y[0] = y0`.
    """
    T, n = c.shape
    L = _block_length(T)
    blocks = -(-T // L)
    # the maps `[[M_k, c_k], [0, 1]]` on `[y; 1]` as `(blocks, L)` (step j of every block: `[:, j]`), identities past T
    maps = np.zeros((blocks * L, n + 1, n + 1))
    maps[:T, :n, :n], maps[:T, :n, n], maps[:, n, n] = M, c, 1.0
    if blocks * L > T:
        maps[T:, :n, :n] = np.eye(n)
    maps = maps.reshape(blocks, L, n + 1, n + 1)
    # (1) inside every block: the composed maps from the block start to each of its states
    composed = np.empty_like(maps)
    composed[:, 0] = maps[:, 0]
    for j in range(1, L):
        np.matmul(maps[:, j], composed[:, j - 1], out=composed[:, j])
    # (2) the state at every block start, [y; 1]: the blocks' maps composed by doubling
    # (after the round of d, `through[b]` is the map from the start of block b-2d+1 to the end of b)
    through = composed[:, -1].copy()
    d = 1
    while d < blocks:
        through[d:] = through[d:] @ through[:-d]
        d *= 2
    starts = np.empty((blocks, n + 1, 1))
    starts[0, :n, 0], starts[0, n, 0] = y0, 1.0
    starts[1:] = through[:-1] @ starts[0]
    # (3) every state at once
    out = np.empty((T + 1, n))
    out[0] = y0
    out[1:] = (composed[..., :n, :] @ starts[:, None]).reshape(-1, n)[:T]
    return out


def log_growth(M: np.ndarray) -> np.ndarray:
    """`log max|M_k ... M_1 M_0|` (max-norm of the product) for every `k`: how much the linear
    recursion `y_{k+1} = M_k y_k` has amplified `y_0` by step `k+1`.

    `M: (T, n, n)` -> `(T,)`: -inf where the product is zero, nan or inf from the first step where
    it is not finite. Blocked as `affine_scan` ((1) the products inside every block, (2) along the
    block starts, (3) every product at once), each product renormalized by its largest entry as it
    grows (its logarithm kept apart), so that no product over- or underflows.
    """
    T, n = M.shape[:2]
    L = _block_length(T)
    blocks = -(-T // L)
    maps = np.empty((blocks * L, n, n))
    maps[:T], maps[T:] = M, np.eye(n)
    maps = maps.reshape(blocks, L, n, n)  # step j of every block: [:, j]
    with np.errstate(all="ignore"):
        # (1) inside every block: the products from the block start, renormalized, and their log scales
        inside, inside_log = np.empty_like(maps), np.empty((blocks, L))
        product, log = np.broadcast_to(np.eye(n), (blocks, n, n)), np.zeros(blocks)
        for j in range(L):
            product = maps[:, j] @ product
            product, log = _renormalized(product, log)
            inside[:, j], inside_log[:, j] = product, log
        # (2) the product up to every block start, one block at a time (about sqrt(T) rounds)
        before, before_log = np.empty((blocks, n, n)), np.zeros(blocks)
        before[0] = np.eye(n)
        for b in range(1, blocks):
            before[b], before_log[b] = _renormalized(
                inside[b - 1, -1] @ before[b - 1], before_log[b - 1] + inside_log[b - 1, -1]
            )
        # (3) every product at once
        full = inside @ before[:, None]
        logs = np.log(np.abs(full).max(axis=(2, 3))) + inside_log + before_log[:, None]
    return logs.reshape(-1)[:T]


def _renormalized(P: np.ndarray, log: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`P: (..., n, n)` divided by its largest entry `s` (where `0 < s < inf`), and `log + log s`
    (-inf where `P` is zero, nan or inf where it is not finite)."""
    scale = np.abs(P).max(axis=(-2, -1))
    usable = (scale > 0.0) & np.isfinite(scale)
    divided = P / np.where(usable, scale, 1.0)[..., None, None]
    return divided, log + np.log(scale)


def costates(A: np.ndarray, lx: np.ndarray, terminal: np.ndarray) -> np.ndarray:
    """The adjoint recursion `lam_k = lx_k + A_k' lam_{k+1}`, `lam_T = terminal`.

    `A: (T, n, n)`, `lx: (T, n)`, `terminal: (n,)` -> `lam: (T+1, n)`.
    """
    reversed_lam = affine_scan(np.swapaxes(A[::-1], 1, 2), lx[::-1], terminal)
    return reversed_lam[::-1]


_ADJUGATE_SIGNS = np.array([[1.0, -1.0], [-1.0, 1.0]])


def _inverse_2x2(S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched inverse of 2x2 matrices `(..., 2, 2)` in closed form, and their determinants
    (call under `np.errstate`: singular matrices give inf/nan)."""
    det = S[..., 0, 0] * S[..., 1, 1] - S[..., 0, 1] * S[..., 1, 0]
    return S[..., ::-1, ::-1] * (_ADJUGATE_SIGNS / det[..., None, None]), det


def _inverse(S: np.ndarray) -> np.ndarray:
    """Batched inverse `(..., m, m)` (2x2 in closed form)."""
    return _inverse_2x2(S)[0] if S.shape[-1] == 2 else np.linalg.inv(S)


def _inverse_spd(S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched `S^{-1}` of symmetric matrices `(..., m, m)` and the mask of the positive definite
    ones (call under `np.errstate`)."""
    if S.shape[-1] == 2:
        inverse, det = _inverse_2x2(S)
        return inverse, (S[..., 0, 0] > 0.0) & (det > 0.0)
    ok = np.all(np.linalg.eigvalsh(S) > 0.0, axis=-1)
    safe = np.where(ok[..., None, None], S, np.eye(S.shape[-1]))
    return np.linalg.inv(safe), ok


@dataclass
class LQSolution:
    """Gains of the LQ subproblem's optimal policy `du_k = k_k + K_k dx_k`; `k: (T, m)`, `K: (T, m, n)`."""

    k: np.ndarray
    K: np.ndarray


def riccati_scan(
    A: np.ndarray,
    B: np.ndarray,
    lxx: np.ndarray,
    lux: np.ndarray,
    luu: np.ndarray,
    lx: np.ndarray,
    lu: np.ndarray,
    Pf: np.ndarray,
    pf: np.ndarray,
) -> LQSolution | None:
    """The optimal policy of the LQ problem

        min sum_k [1/2 dx'lxx dx + du'lux dx + 1/2 du'luu du + lx'dx + lu'du] + 1/2 dx_T'Pf dx_T + pf'dx_T
        s.t. dx_{k+1} = A_k dx_k + B_k du_k,

    equal to the sequential Riccati recursion's, or None where a `Quu` is not positive definite.

    `A: (T, n, n)`, `B: (T, n, m)`, `lxx: (T, n, n)`, `lux: (T, m, n)`, `luu: (T, m, m)`
    (positive definite), `lx: (T, n)`, `lu: (T, m)`, `Pf: (n, n)`, `pf: (n,)`.

    Linear terms ride along as an extra state fixed at 1 (`[dx; 1]`), so every map is one
    matrix: the cost-to-go `1/2 [dx;1]' P [dx;1]`, the policy `du = [K, k] [dx;1]`. In the
    variables `du = w - luu^{-1} lux [dx;1]` a step is `(F, C, J)`: the dynamics without
    control, `B luu^{-1} B'`, and the remaining state cost; a run of steps composes in closed
    form (Sarkka & Garcia-Fernandez 2023, Lemma 8, with the drift and linear terms in the
    extra state). A run `i` followed by a run `j`, each `(A, C, J)` on `[dx; 1]`, composes to

        A = A_j (I + C_i J_j)^-1 A_i
        C = A_j (I + C_i J_j)^-1 C_i A_j' + C_j
        J = A_i' (I + J_j C_i)^-1 J_j A_i + J_i

    (`A`: the run's dynamics without control, `C`: its `B luu^-1 B'`, `J`: the state cost seen
    from its start); the terminal cost is the run `(0, 0, [Pf, pf; pf', 0])`. Composing one step
    onto a run inverts only an `m x m` matrix (Woodbury); two runs, one `(n+1) x (n+1)`. The arrays
    are the horizon in time order cut into `(blocks, L, ...)` (step `j` of every block: `[:, j]`),
    and a step of (1) or (3) is a few products with the stacked dynamics `G = [B, A]` (in (1)
    `[B, F]`) and stage Hessian `H` over `[du; dx; 1]`.
    """
    T, n, m = B.shape
    L = _block_length(T)
    blocks = -(-T // L)
    na, s = n + 1, m + n + 1
    # [dx; 1]+ = G [du; dx; 1]; the stage cost 1/2 [du; dx; 1]' H [du; dx; 1]; padding: steps that change nothing
    G, H = np.zeros((L * blocks, na, s)), np.zeros((L * blocks, s, s))
    G[:T, :n, :m], G[:T, :n, m:-1], G[:, n, -1] = B, A, 1.0
    H[:T, :m, :m], H[:T, :m, m:-1], H[:T, :m, -1], H[:T, m:-1, m:-1], H[:T, m:-1, -1] = luu, lux, lu, lxx, lx
    if L * blocks > T:
        G[T:, :n, m:-1], H[T:, :m, :m] = np.eye(n), np.eye(m)
    H[:, m:, :m] = np.swapaxes(H[:, :m, m:], -1, -2)
    H[:, -1, m:-1] = H[:, m:-1, -1]
    G, H = G.reshape(blocks, L, na, s), H.reshape(blocks, L, s, s)  # step j of every block: [:, j]
    luu, lux_a = H[..., :m, :m], H[..., :m, m:]
    with np.errstate(all="ignore"):
        luu_inv, ok = _inverse_spd(luu)
        if not ok.all():
            return None
        gain = luu_inv @ lux_a  # du = w - gain [dx; 1]
        BF = G.copy()  # [B, F]: the control and the dynamics without control, F = [A, 0; 0, 1] - B gain
        BF[..., m:] -= G[..., :m] @ gain
        BFt = np.swapaxes(BF, -1, -2)
        J = H[..., m:, m:] - np.swapaxes(lux_a, -1, -2) @ gain
        # (1) every block's composed map, from its last step back to its first, all blocks at once: step j
        # (F, C = B luu^{-1} B', J) onto the run (EA, EC, EJ) after it, with S = luu + B'EJ B (Woodbury)
        B_last = BF[:, -1, :, :m]
        EA, EC, EJ = BF[:, -1, :, m:], B_last @ luu_inv[:, -1] @ BFt[:, -1, :m], J[:, -1]
        for j in range(L - 2, -1, -1):
            W = BFt[:, j] @ EJ @ BF[:, j]  # [[B'EJ B, B'EJ F], [F'EJ B, F'EJ F]]
            S_inv = _inverse(W[:, :m, :m] + luu[:, j])
            V = S_inv @ W[:, :m, m:]
            EAG = EA @ BF[:, j]  # [EA B, EA F]
            EAB = EAG[..., :m]
            EC = EAB @ S_inv @ EAB.mT + EC
            EA = EAG[..., m:] - EAB @ V
            EJ = W[:, m:, m:] - W[:, m:, :m] @ V + J[:, j]
        # (2) the cost-to-go at every block end: the maps of all later blocks composed (in the same
        # closed form as in (1)) onto the terminal cost, for every block at once by doubling:
        # after the round of d, element i is the composition of the maps i+1 .. i+2d (or to the end),
        # and the terminal cost is the last map (no dynamics left: A = C = 0, J = [Pf, pf; pf', 0])
        SA, SC, SJ = np.empty((3, blocks, na, na))
        SA[:-1], SC[:-1], SJ[:-1] = EA[1:], EC[1:], EJ[1:]
        SA[-1], SC[-1], SJ[-1] = 0.0, 0.0, 0.0
        SJ[-1, :n, :n], SJ[-1, :n, n], SJ[-1, n, :n] = Pf, pf, pf
        eye_a = np.eye(na)
        d = 1
        while d < blocks:  # compose i (earlier) with i + d (later)
            A_i, C_i, J_i, A_j, C_j, J_j = SA[:-d], SC[:-d], SJ[:-d], SA[d:], SC[d:], SJ[d:]
            try:
                M_inv = np.linalg.inv(eye_a + C_i @ J_j)  # (I + C_i J_j)^{-1}; its transpose is (I + J_j C_i)^{-1}
            except np.linalg.LinAlgError:  # singular only where the problem is not convex
                return None
            SJ[:-d] = A_i.mT @ M_inv.mT @ J_j @ A_i + J_i
            if 2 * d < blocks:  # the last round needs no maps
                AM = A_j @ M_inv
                SC[:-d] = AM @ C_i @ A_j.mT + C_j
                SA[:-d] = AM @ A_i
            d *= 2
        if not np.all(np.isfinite(SJ)):
            return None
        # (3) the ordinary recursion inside every block from its true end value, all blocks at once
        # (`Q` over [du; dx; 1]: [[Quu, Qux], [Qxu, Qxx]]; gains [K, k] = -Quu^{-1} Qux)
        gains = np.empty((blocks, L, m, na))
        P = SJ
        for j in range(L - 1, -1, -1):
            Q = np.swapaxes(G[:, j], -1, -2) @ P @ G[:, j]
            Q += H[:, j]
            Qux = Q[:, :m, m:]
            Quu_inv, ok = _inverse_spd(Q[:, :m, :m])
            if not ok.all():
                return None
            gains[:, j] = K = -Quu_inv @ Qux
            P = Q[:, m:, m:] + Qux.mT @ K
            P += P.mT
            P *= 0.5
    gains = gains.reshape(blocks * L, m, na)[:T]
    return LQSolution(k=gains[:, :, n], K=gains[:, :, :n])


class _Newton(Enum):
    """How `_newton` ended."""

    CONVERGED = "converged"
    DIVERGED = "diverged"
    UNFAITHFUL = "unfaithful"  # a state known exact left the prediction by more than the bound


def _newton(
    model: Model,
    dt: float,
    X: np.ndarray,
    plan_states: np.ndarray,
    base: np.ndarray,
    gains: np.ndarray,
    max_iterations: int,
    tolerance: float,
    predicted: np.ndarray | None = None,
    bound: float = np.inf,
) -> tuple[_Newton, np.ndarray, np.ndarray, int]:
    """Newton's iterations of `closed_loop_scan` from `X: (N, n)` (its first state the start), for the
    law `u_k = base[k] + gains[k] (x_k - plan_states[k])`. Returns how they ended, the last states
    and controls, and `p`: states `X[:p+1]` and controls `U[:p]` are the rollout's own (every defect
    before them within the tolerance). With a finite `bound`, `UNFAITHFUL` as soon as one of those
    states leaves `predicted: (N, n)` by more than `bound`."""
    threshold = tolerance * (1.0 + np.abs(X).max())
    plan, zeros = plan_states[:-1], np.zeros(X.shape[1])
    largest, growing = np.inf, 0
    with np.errstate(all="ignore"):
        for _ in range(max_iterations + 1):
            U = (gains @ (X[:-1] - plan)[:, :, None])[:, :, 0]
            U += base
            defects = model.step(X[:-1], U, dt)
            defects -= X[1:]
            worst = np.abs(defects).max(axis=1)
            previous, largest = largest, float(worst.max())
            if largest <= threshold:  # every defect within the tolerance (not so where one is NaN)
                return _Newton.CONVERGED, X, U, len(U)
            exact = int(np.argmax(~(worst <= threshold)))  # the first inexact step
            if bound < np.inf and np.abs(X[: exact + 1] - predicted[: exact + 1]).max() > bound:
                return _Newton.UNFAITHFUL, X, U, exact
            growing = growing + 1 if largest > previous else 0
            if not math.isfinite(largest) or growing == 2:  # Newton diverging
                return _Newton.DIVERGED, X, U, exact
            A, B = model.jacobians(X[:-1], U, dt)
            M = B @ gains
            M += A
            X = X + affine_scan(M, defects, zeros)
    return _Newton.DIVERGED, X, U, exact


def closed_loop_scan(
    model: Model,
    dt: float,
    x0: np.ndarray,
    plan_states: np.ndarray,
    plan_controls: np.ndarray,
    gains: np.ndarray,
    feedforward: np.ndarray | None = None,
    guess: np.ndarray | None = None,
    max_iterations: int = 20,
    tolerance: float = 1e-13,
) -> tuple[np.ndarray, np.ndarray] | None:
    """The model's rollout under `u_k = plan_controls[k] + feedforward[k] + gains[k] (x_k - plan_states[k])`
    from `x0`, by Newton's method on the whole trajectory; None if it has not converged.

    `plan_states: (N, n)`, `plan_controls: (N-1, m)`, `gains: (N-1, m, n)`, `feedforward:
    (N-1, m)` (default zero). Start: `guess: (N, n)` (default the plan); each iteration
    linearizes the closed loop `g_k(x) = f(x, u_k(x))` along the current trajectory and solves
    the linear recursion for the correction with `affine_scan`; it stops when every step's
    defect `|x_{k+1} - g_k(x_k)|` is below `tolerance` times the state scale (round-off; the
    convergence is quadratic). Open loop (zero gains) these models are triangular (heading
    from the turn rates, then positions from the heading), so Newton is exact after 2-3
    iterations from any start; closed loops converge from a nearby start (an LQR closed loop
    from the reference: 6 iterations) and can diverge from a far one (then None, as soon as the
    defects have grown twice in a row).
    Returns the states `(N, n)` and the applied controls `(N-1, m)`.
    """
    X = np.array(plan_states if guess is None else guess, dtype=float)
    X[0] = x0
    base = plan_controls if feedforward is None else plan_controls + feedforward
    ended, X, U, _ = _newton(model, dt, X, plan_states, base, gains, max_iterations, tolerance)
    return (X, U) if ended is _Newton.CONVERGED else None


def faithful_rollout(
    model: Model,
    dt: float,
    x0: np.ndarray,
    plan_states: np.ndarray,
    plan_controls: np.ndarray,
    gains: np.ndarray,
    feedforward: np.ndarray,
    predicted: np.ndarray,
    bound: float,
    max_iterations: int = 8,
    tolerance: float = 1e-13,
) -> tuple[tuple[np.ndarray, np.ndarray] | None, bool]:
    """A line search's closed-loop rollout: `closed_loop_scan` started from the linear prediction
    `predicted: (N, n)`, or None as soon as a state known to be the rollout's own leaves
    `predicted` by more than `bound` (max norm; the caller rejects such a step whatever the rest).
    Where Newton diverges, the plain loop (`closed_loop_steps`) takes over from the last state
    Newton got right. Returns the rollout (states `(N, n)`, applied controls `(N-1, m)`) or None,
    and whether the plain loop ran. Shapes as `closed_loop_scan`."""
    X = np.array(predicted, dtype=float)
    X[0] = x0
    ended, X, U, p = _newton(
        model, dt, X, plan_states, plan_controls + feedforward, gains, max_iterations, tolerance, predicted, bound
    )
    if ended is _Newton.CONVERGED:
        return (X, U), False
    if ended is _Newton.UNFAITHFUL:
        return None, False
    rest = closed_loop_steps(
        model, dt, X[p], plan_states[p:], plan_controls[p:], gains[p:], feedforward[p:], predicted[p:], bound
    )
    if rest is None:
        return None, True
    return (np.concatenate([X[:p], rest[0]]), np.concatenate([U[:p], rest[1]])), True


_CHECKED_STEPS = 100  # `closed_loop_steps` gives up within this many steps of leaving the bound


def closed_loop_steps(
    model: Model,
    dt: float,
    x0: np.ndarray,
    plan_states: np.ndarray,
    plan_controls: np.ndarray,
    gains: np.ndarray,
    feedforward: np.ndarray,
    predicted: np.ndarray,
    bound: float,
) -> tuple[np.ndarray, np.ndarray] | None:
    """`closed_loop_scan`'s rollout one step at a time (where Newton does not converge, and on short
    horizons, where it is the faster way), in scalar arithmetic (`model.step_into`, no numpy call per
    step); None where a state leaves `predicted: (N, n)` by more than `bound` (max norm) or is not
    finite: the caller rejects such a rollout whatever its rest.

    `plan_states: (N, n)`, `plan_controls: (N-1, m)`, `gains: (N-1, m, n)`, `feedforward: (N-1, m)`.
    Returns the states `(N, n)` and the applied controls `(N-1, m)`.
    """
    n = plan_states.shape[1]
    base = (plan_controls + feedforward).tolist()
    plan, rows = plan_states[:-1].tolist(), gains.tolist()
    step = model.step_into
    x = [float(v) for v in x0]
    states, controls = [x], []
    append_state, append_control, zeros = states.append, controls.append, [0.0] * n
    checked, start, T = [np.array([x])], 0, len(base)
    with np.errstate(all="ignore"):
        while start < T:  # a chunk of steps, then its states against `predicted` (a numpy call a step would cost more)
            end = min(start + _CHECKED_STEPS, T)
            try:
                for plan_k, base_k, rows_k in zip(plan[start:end], base[start:end], rows[start:end], strict=True):
                    error = list(map(sub, x, plan_k))
                    u = [b + sum(map(mul, row, error)) for b, row in zip(base_k, rows_k, strict=True)]
                    next_x = zeros.copy()
                    step(x, u, dt, next_x)
                    append_state(next_x)
                    append_control(u)
                    x = next_x
            except (ValueError, OverflowError):  # math.cos(inf): the rollout has left every bound
                return None
            checked.append(np.array(states[start + 1 :]))
            if not np.abs(checked[-1] - predicted[start + 1 : end + 1]).max() <= bound:  # also NaN
                return None
            start = end
    return np.concatenate(checked), np.array(controls)
