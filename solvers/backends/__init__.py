"""The backends behind one interface (`base.Backend`), their registry, and the explicit choice.

A solve asks for a backend by a `BackendChoice` passed down with its options (never by a module
global): a registered name, or "auto", which takes the first backend of `BackendChoice.auto`
whose knot threshold the horizon reaches and which can serve the request (installed, limits),
else "numpy". An explicit name that cannot serve the request is an error naming `ilqr.backend`
(`strict`), or, with `strict=False`, falls back by the auto rule and says so
(`Backend.fallback`, reported in the result's stats).

Adding a backend (say JAX) is one module with a class that has the `Backend` methods and one
`register` line below; "auto" uses it once it is named in `BackendChoice.auto`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..problem import TrackingProblem
from .base import Backend, Expansion, LineSearch, forward_pass, linear_step, plain_loop
from .numba import NumbaBackend
from .parallel import ParallelBackend
from .sequential import NumpyBackend

_REGISTRY: dict[str, type] = {}
AUTO = "auto"
FALLBACK = "numpy"  # serves every request: where "auto" ends


def register(cls: type) -> type:
    """Make the backend class `cls` (with the `Backend` methods and a `name`) choosable by its name."""
    if not cls.name or cls.name == AUTO:
        raise ValueError(f"a backend needs a name other than {AUTO!r}, got {cls.name!r}")
    _REGISTRY[cls.name] = cls
    return cls


register(NumpyBackend)
register(ParallelBackend)
register(NumbaBackend)


def registered() -> tuple[str, ...]:
    """The names of the registered backends."""
    return tuple(_REGISTRY)


def backend_class(name: str) -> type:
    """The registered backend called `name`; `ValueError` naming `ilqr.backend` otherwise."""
    if name not in _REGISTRY:
        raise ValueError(f"ilqr.backend: unknown backend {name!r}; allowed: {', '.join((AUTO, *_REGISTRY))}")
    return _REGISTRY[name]


@dataclass(frozen=True)
class BackendChoice:
    """Which backend a solve (and its rollouts and closed loops) runs on.

    `name`: a registered backend or "auto". `auto`: `(name, min_knots)` in order of preference:
    "auto" takes the first that the horizon reaches (N >= min_knots) and that can serve the
    request, else "numpy" (the defaults: numba from 200 knots, where it pays for loading its
    kernels, ~0.5 s once per process; the parallel passes from 50). `strict`: an explicit
    `name` that cannot serve a request raises `ValueError` naming `ilqr.backend`; with False it
    falls back by the auto rule and the fallback is recorded.
    """

    name: str = AUTO
    auto: tuple[tuple[str, int], ...] = (("numba", 200), ("parallel", 50))
    strict: bool = True

    def __post_init__(self):
        if self.name != AUTO:
            backend_class(self.name)
        for name, knots in self.auto:
            backend_class(name)
            if not (isinstance(knots, int) and knots >= 0):
                raise ValueError(f"ilqr.backend: the auto threshold of {name!r} must be an integer >= 0, got {knots!r}")

    @classmethod
    def preloaded(cls) -> BackendChoice:
        """"auto" with numba at every horizon (where installed): for a process that loaded the
        kernels up front (`fast.preload`, the dashboard)."""
        return cls(auto=(("numba", 0), ("parallel", 50)))

    def without(self, name: str) -> BackendChoice:
        """This choice with `name` left out of the auto rule (e.g. "numba": what the core install picks)."""
        return BackendChoice(self.name, tuple(entry for entry in self.auto if entry[0] != name), self.strict)

    def auto_name(self, problem: TrackingProblem, limits: np.ndarray | None = None) -> str:
        """The backend "auto" picks for `problem` (N knots) with `limits`."""
        for name, knots in self.auto:
            if problem.N >= knots and _REGISTRY[name].refusal(problem, limits) is None:
                return name
        return FALLBACK

    def select(self, problem: TrackingProblem, limits: np.ndarray | None = None) -> Backend:
        """A fresh backend for one solve of `problem` within `limits: (m,)` (or None); its
        `fallback` says why it is not the one named (None when it is)."""
        fallback = None
        name = self.name
        if name == AUTO:
            name = self.auto_name(problem, limits)
        else:
            refusal = _REGISTRY[name].refusal(problem, limits)
            if refusal is not None:
                if self.strict:
                    raise ValueError(f"ilqr.backend: {name!r} {refusal}")
                fallback = f"{name!r} {refusal}"
                name = self.auto_name(problem, limits)
        backend = _REGISTRY[name](limits)
        backend.fallback = fallback
        return backend


__all__ = [
    "AUTO",
    "Backend",
    "BackendChoice",
    "Expansion",
    "LineSearch",
    "NumbaBackend",
    "NumpyBackend",
    "ParallelBackend",
    "backend_class",
    "forward_pass",
    "linear_step",
    "plain_loop",
    "register",
    "registered",
]
