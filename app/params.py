"""The one parameter table: every tunable setting with its type, default, range, unit and help.

It drives validation, YAML load/save, the CLI's `--set` and the dashboard's controls. Keys are
dotted paths into the YAML document (`cost.Q.x` is `cost: {Q: {x: ...}}`). Weights are
declared from the models' state and control names and path parameters from `paths.SHAPES`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from paths import CLOSED_MODES, MAX_WAYPOINTS, SHAPES, SPACINGS, SPEED_PROFILES
from solvers import MODELS
from solvers.ilqr import INITS
from solvers.plants import PLANT_KINDS

FILE_SHAPE = "file"  # path.shape value that reads path.file instead of a built-in shape
LQR_MODES = ("per_waypoint", "tvlqr")
MAX_INLINE_POINTS = 20_000  # path.points rows


@dataclass(frozen=True)
class Param:
    """One setting. `kind` is float, int, bool, choice, text or points (a list of `[x, y]`
    pairs, `min`..`max` of them); `log` asks for a log-scale slider; `box` for a number box
    without a slider (a range too wide to drag, e.g. a seed); `nullable` admits null;
    `group` is the dashboard folder."""

    key: str
    kind: str
    default: Any
    group: str
    help: str
    min: float | None = None
    max: float | None = None
    step: float | None = None
    log: bool = False
    unit: str = ""
    choices: tuple[str, ...] = ()
    nullable: bool = False
    box: bool = False

    @property
    def label(self) -> str:
        """Short label: the last part of the key, with its unit."""
        name = self.key.rsplit(".", 1)[-1]
        return f"{name} [{self.unit}]" if self.unit else name

    def range_text(self) -> str:
        if self.kind == "choice":
            return "one of " + ", ".join(self.choices)
        if self.kind == "bool":
            return "true or false (also yes/no, on/off, 1/0)"
        if self.kind == "text":
            return "a file path" + (" or null" if self.nullable else "")
        if self.kind == "points":
            return f"a list of {self.min:g} to {self.max:g} rows [x, y] (2 to 5 numbers, all of one length)" + (
                " or null" if self.nullable else ""
            )
        if self.kind == "int":
            bounds = f"[{self.min:d}, {self.max:d}]"
        else:
            bounds = f"[{bound_text(self.min)}, {bound_text(self.max)}]"
        return bounds + (" or null" if self.nullable else "")


def bound_text(x: float) -> str:
    """`x` in the fewest significant digits (6 at least) that read back as `x` itself: 1234567, 1e+06,
    0.05, pi as 3.141592653589793. A range shows its bounds so (not a rounding of them: a rounded
    3.141592 left 3.1415926 accepted beyond the range it stated), a refusal the number it read."""
    for digits in range(6, 18):
        text = f"{x:.{digits}g}"
        if float(text) == x:
            return text
    return repr(float(x))


def _state_names() -> list[str]:
    names: list[str] = []
    for model in MODELS.values():
        names += [s for s in model.state_names if s not in names]
    return names


def _control_names() -> list[str]:
    names: list[str] = []
    for model in MODELS.values():
        names += [c for c in model.control_names if c not in names]
    return names


# Weights of the paper's setting (the shared reference problems); states a model lacks are unused.
_Q = {"x": 10.0, "y": 10.0, "theta": 1.0, "v": 0.5, "omega": 0.5, "dv": 0.1, "domega": 0.1}
_QF = {"x": 100.0, "y": 100.0, "theta": 10.0, "v": 0.5, "omega": 0.5, "dv": 0.1, "domega": 0.1}
_R = {"v": 0.1, "omega": 0.1}
_WEIGHT_UNIT = {"x": "1/m²", "y": "1/m²", "theta": "1/rad²", "v": "s²/m²", "omega": "s²/rad²"}
_WEIGHT_UNIT.update(dv="s²/m²", domega="s²/rad²")  # dv, domega: the change of v, omega per step


_POSE_AXES = (("x", "m"), ("y", "m"), ("theta", "rad"))
_SPEED_AXES = (("v", "m/s"), ("omega", "rad/s"))


def _axis_noise(prefix: str, help_text: str, high: float, axes: tuple[tuple[str, str], ...]) -> list[Param]:
    """One noise std per axis, `prefix.<axis>` in [0, high], help `help_text.format(axis)`."""
    return [
        Param(f"{prefix}.{name}", "float", 0.0, "Plant", help_text.format(name), 0.0, high, 0.001, unit=unit)
        for name, unit in axes
    ]


def _build_table() -> list[Param]:
    table = [
        Param(
            "model",
            "choice",
            "diffdrive7",
            "Model",
            "planning model (diffdrive7: the paper's 7-state)",
            choices=tuple(MODELS),
        ),
        Param("dt", "float", 0.1, "Timing", "time step: one waypoint per dt", 0.01, 1.0, 0.01, unit="s"),
        Param("path.shape", "choice", "bell", "Path", "reference path shape", choices=(*SHAPES, FILE_SHAPE)),
        Param(
            "path.waypoints",
            "int",
            100,
            "Path",
            "number of waypoints N (null: a file as given; unused when path.speed or path.speed_profile sets it)",
            3,
            MAX_WAYPOINTS,
            1,
            nullable=True,
        ),
        Param(
            "path.spacing",
            "choice",
            "arc_length",
            "Path",
            "waypoints evenly in arc length, or in the shape's own parameter (the paper's bell)",
            choices=SPACINGS,
        ),
        Param(
            "path.speed",
            "float",
            0.0,
            "Path",
            "nominal speed: the waypoint count follows from the length and dt (0: N from path.waypoints); "
            "the cap of the curvature profile",
            0.0,
            50.0,
            0.01,
            unit="m/s",
        ),
        Param(
            "path.speed_profile",
            "choice",
            "constant",
            "Path",
            "constant: path.speed; curvature: min(path.speed, sqrt(max_lateral_accel/|kappa|)) with |dv/dt| <= "
            "max_accel; file: the file's speed column times speed_scale",
            choices=SPEED_PROFILES,
        ),
        Param(
            "path.max_lateral_accel",
            "float",
            1.0,
            "Path",
            "curvature profile: v^2 |kappa| limit",
            0.01,
            20.0,
            0.01,
            unit="m/s²",
        ),
        Param(
            "path.max_accel", "float", 0.5, "Path", "curvature profile: |dv/dt| limit", 0.01, 20.0, 0.01, unit="m/s²"
        ),
        Param("path.speed_scale", "float", 1.0, "Path", "factor on the file's speed column", 0.001, 10.0, 0.001),
        Param(
            "path.scale", "float", 1.0, "Path", "factor on a file's coordinates and half-widths", 1e-4, 1e4, log=True
        ),
        Param(
            "path.closed",
            "choice",
            "auto",
            "Path",
            "closed track: the end joins the start (auto: when the ends are within 2 point spacings)",
            choices=CLOSED_MODES,
        ),
        Param("path.laps", "int", 1, "Path", "laps of a closed track", 1, 100, 1),
        Param(
            "path.smoothing",
            "float",
            0.0,
            "Path",
            "fit a cubic spline to a path file within this RMS distance of its points (0: the points as given)",
            0.0,
            10.0,
            0.001,
            unit="m",
        ),
        Param(
            "path.file",
            "text",
            None,
            "Path",
            "track file for shape 'file': delimited text (comma, semicolon, tab, space; # comments, a header), "
            "a YAML list of [x, y] or a ROS nav_msgs/Path",
            nullable=True,
        ),
        Param(
            "path.points",
            "points",
            None,
            "Path",
            "the path's points themselves, [x, y] (an uploaded file is kept here; rows [x, y, v], [x, y, w_right, "
            "w_left] or [x, y, v, w_right, w_left] keep its speed and half-widths); when set, shape 'file' uses "
            "them and path.file only names where they came from",
            2,
            MAX_INLINE_POINTS,
            unit="m",
            nullable=True,
        ),
    ]
    for shape_name, shape in SHAPES.items():
        for name, p in shape.parameters.items():
            table.append(
                Param(
                    f"path.{shape_name}.{name}",
                    "float",
                    p.default,
                    "Path",
                    p.help,
                    p.min,
                    p.max,
                    (p.max - p.min) / 200,
                    unit=p.unit,
                )
            )
    table += [
        Param(
            "initial_offset.dx",
            "float",
            0.3,
            "Path",
            "initial x offset from the first reference pose",
            -5.0,
            5.0,
            0.01,
            unit="m",
        ),
        Param("initial_offset.dy", "float", -0.3, "Path", "initial y offset", -5.0, 5.0, 0.01, unit="m"),
        Param(
            "initial_offset.dtheta",
            "float",
            0.3,
            "Path",
            "initial heading offset",
            -float(np.pi),
            float(np.pi),
            0.01,
            unit="rad",
        ),
    ]
    for matrix, defaults, help_text in (("Q", _Q, "state weight"), ("Qf", _QF, "terminal state weight")):
        for name in _state_names():
            table.append(
                Param(
                    f"cost.{matrix}.{name}",
                    "float",
                    defaults[name],
                    "Cost",
                    f"{help_text} on {name}",
                    0.0,
                    1e4,
                    log=True,
                    unit=_WEIGHT_UNIT.get(name, ""),
                )
            )
    for name in _control_names():
        table.append(
            Param(
                f"cost.R.{name}",
                "float",
                _R[name],
                "Cost",
                f"control weight on {name} (must be > 0)",
                1e-4,
                1e3,
                log=True,
                unit=_WEIGHT_UNIT.get(name, ""),
            )
        )
    table += [
        Param(
            "lqr.mode",
            "choice",
            "per_waypoint",
            "LQR",
            "per_waypoint: DARE gain at each reference point (the paper); tvlqr: finite-horizon Riccati",
            choices=LQR_MODES,
        ),
        Param(
            "ilqr.tolerance",
            "float",
            1e-6,
            "iLQR",
            "stop when the relative cost change is below this (once max |dJ/du| < 100 x gradient_tolerance)",
            1e-15,
            1e-1,
            log=True,
        ),
        Param(
            "ilqr.gradient_tolerance",
            "float",
            1e-6,
            "iLQR",
            "stop when max |dJ/du| is below this",
            1e-15,
            1e-1,
            log=True,
        ),
        Param("ilqr.max_iterations", "int", 200, "iLQR", "iteration limit of each run (each start, on the transient "
              "window and on the whole horizon)", 1, 2000, 1),  # fmt: skip
        Param("ilqr.ddp", "bool", True, "iLQR", "add the second-order dynamics terms (DDP; off: Gauss-Newton iLQR)"),
        Param(
            "ilqr.init",
            "choice",
            "best",
            "iLQR",
            "initial guess: best of LQR and the careful nominal start, the nominal controls, or the LQR closed loop",
            choices=INITS,
        ),
    ]
    table += [
        Param(
            "plant.kind",
            "choice",
            "model",
            "Plant",
            "what the closed loop runs on: the planning model, or the continuous robot (RK4, zero-order hold)",
            choices=PLANT_KINDS,
        ),
        Param("plant.substeps", "int", 10, "Plant", "RK4 steps per control period (continuous plant)", 1, 200, 1),
        *_axis_noise("plant.process_noise", "std of the {} noise added each step", 1.0, _POSE_AXES),
        *_axis_noise("plant.actuator_noise", "std of the noise on the applied {}", 2.0, _SPEED_AXES),
        *_axis_noise(
            "plant.sensor_noise",
            "std of the noise on the {} the controller sees (the metrics use the true state)",
            1.0,
            _POSE_AXES,
        ),  # fmt: skip
        Param(
            "plant.delay_steps",
            "int",
            0,
            "Plant",
            "command delay: each command is applied this many control periods late",
            0,
            50,
            1,
        ),
        Param(
            "plant.actuator_lag",
            "float",
            0.0,
            "Plant",
            "time constant of the first-order lag of the applied v and omega (0: none)",
            0.0,
            5.0,
            0.01,
            unit="s",
        ),
        Param(
            "plant.mismatch.v_scale",
            "float",
            1.0,
            "Plant",
            "true/assumed wheel radius: scales the applied v",
            0.5,
            1.5,
            0.01,
        ),
        Param(
            "plant.mismatch.omega_scale",
            "float",
            1.0,
            "Plant",
            "assumed/true track width: scales the applied omega",
            0.5,
            1.5,
            0.01,
        ),
        Param("plant.limits.enabled", "bool", False, "Plant", "saturate the applied controls"),
        Param("plant.limits.v_max", "float", 2.0, "Plant", "|v| limit", 0.05, 20.0, 0.05, unit="m/s"),
        Param("plant.limits.omega_max", "float", 2.0, "Plant", "|omega| limit", 0.05, 20.0, 0.05, unit="rad/s"),
        Param(
            "plant.seed", "int", 0, "Plant", "seed of the noise (Monte Carlo run i uses seed + i)", 0, 2**31 - 1, 1,
            box=True,
        ),
        Param(
            "mpc.enabled", "bool", False, "MPC", "also run receding-horizon iLQR, re-solved every period on the plant"
        ),
        Param("mpc.horizon", "int", 30, "MPC", "MPC window length in steps", 1, 2000, 1),
        Param(
            "montecarlo.enabled",
            "bool",
            False,
            "Monte Carlo",
            "after each solve, close the loop on the noisy plant many times (dashboard)",
        ),
        Param("montecarlo.runs", "int", 50, "Monte Carlo", "number of runs (seeds plant.seed + i)", 2, 1000, 1),
    ]
    return table


PARAMS: dict[str, Param] = {p.key: p for p in _build_table()}
DEFAULTS: dict[str, Any] = {key: p.default for key, p in PARAMS.items()}
GROUPS: tuple[str, ...] = ("Path", "Timing", "Cost", "iLQR", "LQR", "Model", "Plant", "MPC", "Monte Carlo")
