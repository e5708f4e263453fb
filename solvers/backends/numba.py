"""The sequential recursions as compiled loops (`solvers.fast`, the optional `fast` extra): the
same iterates as `NumpyBackend` to 1e-10, control limits too (two controls)."""

from __future__ import annotations

import numpy as np

from .. import fast
from ..dare import dare_reduced
from ..models import Model
from ..problem import TrackingProblem
from ..riccati import BackwardPass
from .base import BackendBase, Expansion, LineSearch, one_at_a_time


class NumbaBackend(BackendBase):
    """`fast.kernels().backward` (the 2x2 box QP in the kernel), and one compiled rollout per
    step size, backtracking stopping at the first accepted one."""

    name = "numba"

    @classmethod
    def refusal(cls, problem: TrackingProblem, limits: np.ndarray | None) -> str | None:
        if not fast.installed():
            return "needs the optional extra: pip install -e '.[fast]'"
        if limits is not None and len(limits) != 2:
            return f"plans within control limits for two controls only, got {len(limits)}"
        return None

    def __init__(self, limits: np.ndarray | None = None):
        super().__init__(limits)
        self._costates: tuple = (None, None)  # (expansion, its costates): reused while mu is raised
        self._terms: tuple = (None, None)  # (expansion, DDP's second-order terms there): likewise

    def setup(self, model: Model) -> float:
        return fast.load(model)

    def _lam(self, expansion: Expansion) -> np.ndarray:
        """The costates `lam: (N, n)` at the expansion (the compiled recursion), once per expansion."""
        cached, lam = self._costates
        if cached is not expansion:
            A = expansion.A
            lam = np.empty((A.shape[0] + 1, A.shape[1]))
            fast.kernels().costates(A, expansion.terms.lx, expansion.terms.lf, lam)
            self._costates = (expansion, lam)
        return lam

    def gradient(self, expansion: Expansion) -> np.ndarray:
        return expansion.control_gradient(self._lam(expansion))

    def _second_order(self, expansion: Expansion) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """DDP's terms `hxx: (N-1, n, n)`, `hux: (N-1, m, n)`, `huu: (N-1, m, m)` at the expansion
        (`Model.hessian_terms`, weighted by the costates), once per expansion."""
        cached, terms = self._terms
        if cached is not expansion:
            problem = expansion.problem
            terms = problem.model.hessian_terms(expansion.X[:-1], expansion.U, problem.dt, self._lam(expansion)[1:])
            self._terms = (expansion, terms)
        return terms

    def _box(self, m: int) -> np.ndarray:
        """The kernels' control bounds `(m,)`: infinite without limits."""
        return np.full(m, np.inf) if self.limits is None else np.asarray(self.limits, dtype=float)

    def backward(self, expansion: Expansion, mu: float, ddp: bool) -> BackwardPass | None:
        problem, A, B, U, terms = expansion.problem, expansion.A, expansion.B, expansion.U, expansion.terms
        T, m, n = U.shape[0], problem.model.m, problem.model.n
        none = np.zeros((1, 1, 1))
        hxx, hux, huu = self._second_order(expansion) if ddp else (none, none, none)
        k, K, gradient = np.empty((T, m)), np.empty((T, m, n)), np.empty((T, m))
        ok, dV1, dV2 = fast.kernels().backward(
            A, B, terms.dX, terms.dU, problem.Q, problem.R, problem.Qf, float(mu), hxx, hux, huu, ddp, U,
            self._box(m), k, K, gradient,
        )  # fmt: skip
        if not ok:
            return None
        step_X, step_U = np.empty((T + 1, n)), np.empty((T, m))
        fast.kernels().linear_step(A, B, k, K, step_X, step_U)
        return BackwardPass(k, K, (dV1, dV2), gradient, step=(step_X, step_U))

    def line_search(
        self, problem: TrackingProblem, X: np.ndarray, U: np.ndarray, bp: BackwardPass, alphas: np.ndarray,
        armijo: float, best: bool,
    ) -> LineSearch:  # fmt: skip
        rollout_kernel, kernels, box = fast.compiled_rollout(problem.model), fast.kernels(), self._box(U.shape[1])

        def roll(alpha: float, X_out: np.ndarray, U_out: np.ndarray) -> bool:
            return rollout_kernel(problem.x0, X, U, bp.k, bp.K, alpha, problem.dt, box, X_out, U_out)

        def cost_change(X_new: np.ndarray, U_new: np.ndarray) -> float:
            return kernels.cost_change(X, U, X_new, U_new, problem.r, problem.ur, problem.Q, problem.R, problem.Qf)

        return one_at_a_time(X, U, bp, alphas, armijo, best, roll, cost_change)

    def dare(self, A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return dare_reduced(A, B, Q, R, batch=fast.dare_batch)

    def closed_loop(
        self, problem: TrackingProblem, x0: np.ndarray, plan_states: np.ndarray, plan_controls: np.ndarray,
        gains: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        N, n, m = plan_states.shape[0], problem.model.n, problem.model.m
        X, U = np.full((N, n), np.nan), np.full((N - 1, m), np.nan)  # NaN past a non-finite step
        no_feedforward, no_limits = np.zeros_like(plan_controls), np.full(m, np.inf)
        kernel = fast.compiled_rollout(problem.model)
        kernel(x0, plan_states, plan_controls, no_feedforward, gains, 0.0, problem.dt, no_limits, X, U)
        return X, U
