"""The controllers the app compares: the one list that every table, plot and scene iterates."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ControllerView:
    """How a controller is named and drawn: `key` as in `Solution.controllers()`, `color` RGB 0-255."""

    key: str
    label: str
    color: tuple[int, int, int]


CONTROLLERS: tuple[ControllerView, ...] = (
    ControllerView("lqr", "LQR", (31, 119, 180)),
    ControllerView("ilqr", "iLQR", (230, 110, 20)),
    ControllerView("mpc", "MPC", (44, 160, 44)),
)
BY_KEY: dict[str, ControllerView] = {c.key: c for c in CONTROLLERS}
REFERENCE_COLOR = (110, 110, 110)
