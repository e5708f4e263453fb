"""The two-control box QP's corner case, in scalar arithmetic: the numpy backward pass
(`solvers.riccati`) calls it, and `solvers.fast` compiles the same function into its kernel.
A leaf module, so that neither of them imports the other."""

from __future__ import annotations

import numpy as np


def box_corner(H: np.ndarray, g: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> tuple[int, float, float]:
    """The minimizer of `1/2 x'Hx + g'x` (two variables, `H` positive definite) on the box when
    the unconstrained one is outside it: some variable `i` sits at a bound, and the other's
    optimum is its 1-D minimizer clipped to its box. Returns `(i, x_i, x_j)`.

    Scalar arithmetic only, so that `solvers.fast` compiles the same function for its kernel."""
    a, b, d = H[0, 0], H[0, 1], H[1, 1]
    best_value, best_i, best_bound, best_xj = np.inf, -1, 0.0, 0.0
    for i in range(2):
        j = 1 - i
        hii, hjj, gi, gj = (a, d, g[0], g[1]) if i == 0 else (d, a, g[1], g[0])
        for bound in (lower[i], upper[i]):
            if not np.isfinite(bound):
                continue
            xj = min(max(-(gj + b * bound) / hjj, lower[j]), upper[j])
            value = 0.5 * (hii * bound * bound + 2 * b * bound * xj + hjj * xj * xj) + gi * bound + gj * xj
            if value < best_value:
                best_value, best_i, best_bound, best_xj = value, i, bound, xj
    return best_i, best_bound, best_xj
