"""Reference path shapes, arc-length resampling and path kinematics.

A shape is a plane curve `p(t)`, `t` in [0, 1], with named parameters that have defaults and
ranges. `waypoints()` samples it to N points, evenly in arc length (default) or evenly in `t`
(the paper's bell is evenly spaced in its abscissa). Units: m and degrees as named.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


class PathError(ValueError):
    """A path that cannot be tracked: too few points, non-finite values, no length, bad file."""


@dataclass(frozen=True)
class ShapeParameter:
    default: float
    min: float
    max: float
    unit: str
    help: str


@dataclass(frozen=True)
class Shape:
    curve: Callable[..., np.ndarray]  # curve(t: (M,), **params) -> (M, 2)
    parameters: dict[str, ShapeParameter]
    help: str
    corners: tuple[float, ...] = ()  # values of t where the curve has a corner: always sampled


def _rotate(points: np.ndarray, angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return points @ np.array([[c, s], [-s, c]])


def inclined_bell(t, length, height, width, incline_deg):
    s = t * length
    y = height * np.exp(-((s - length / 2) ** 2) / (2 * width**2))
    return _rotate(np.column_stack([s, y]), np.radians(incline_deg))


def circle(t, radius):
    a = 2 * np.pi * t
    return np.column_stack([radius * np.sin(a), radius * (1 - np.cos(a))])


def figure_eight(t, size):
    a = 2 * np.pi * t  # lemniscate of Gerono through the origin
    return np.column_stack([size * np.sin(a), 0.5 * size * np.sin(2 * a)])


def sine_wave(t, length, amplitude, periods):
    return np.column_stack([t * length, amplitude * np.sin(2 * np.pi * periods * t)])


def s_curve(t, length, offset):
    return np.column_stack([t * length, offset * (1 - np.cos(np.pi * t)) / 2])


def square(t, side):
    corners = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]], dtype=float) * side
    edge = np.linspace(0, 1, len(corners))
    return np.column_stack([np.interp(t, edge, corners[:, 0]), np.interp(t, edge, corners[:, 1])])


def straight_line(t, length, angle_deg):
    a = np.radians(angle_deg)
    return np.column_stack([t * length * np.cos(a), t * length * np.sin(a)])


_LENGTH = ShapeParameter(10.0, 1.0, 100.0, "m", "length along the main axis")
SHAPES: dict[str, Shape] = {
    "bell": Shape(
        inclined_bell,
        {
            "length": _LENGTH,
            "height": ShapeParameter(3.0, 0.0, 20.0, "m", "height of the bell"),
            "width": ShapeParameter(1.5, 0.1, 20.0, "m", "standard deviation of the bell"),
            "incline_deg": ShapeParameter(20.0, -90.0, 90.0, "deg", "rotation of the whole curve"),
        },
        "the paper's inclined bell: a Gaussian bump, rotated",
    ),
    "circle": Shape(circle, {"radius": ShapeParameter(3.0, 0.2, 50.0, "m", "radius")}, "one full circle"),
    "figure_eight": Shape(figure_eight, {"size": ShapeParameter(4.0, 0.2, 50.0, "m", "half width")}, "a lemniscate"),
    "sine": Shape(
        sine_wave,
        {
            "length": _LENGTH,
            "amplitude": ShapeParameter(1.0, 0.0, 20.0, "m", "amplitude"),
            "periods": ShapeParameter(2.0, 0.1, 20.0, "", "number of periods"),
        },
        "a sine wave",
    ),
    "s_curve": Shape(
        s_curve,
        {"length": _LENGTH, "offset": ShapeParameter(3.0, 0.0, 50.0, "m", "lateral offset")},
        "a smooth lane change",
    ),
    "square": Shape(
        square, {"side": ShapeParameter(4.0, 0.2, 50.0, "m", "side")}, "a square with sharp corners", (0.25, 0.5, 0.75)
    ),
    "line": Shape(
        straight_line,
        {"length": _LENGTH, "angle_deg": ShapeParameter(0.0, -180.0, 180.0, "deg", "direction")},
        "a straight line",
    ),
}
SPACINGS = ("arc_length", "parameter")
MAX_COORDINATE = 1e7  # m: a UTM northing reaches 1e7; farther is a unit or file error (1e200's square overflows J)
MAX_WAYPOINTS = 20_000  # knots of one reference (the horizon of every solver)
MIN_LENGTH = 1e-3  # m: a shorter path is all one point for a robot
DUPLICATE_TOLERANCE = 1e-6  # a segment shorter than this times the median segment is a repeated point


def resample(points: np.ndarray, count: int) -> np.ndarray:
    """`count` points `(count, 2)` evenly spaced in arc length along the polyline `points`."""
    points = check_waypoints(points)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
    targets = np.linspace(0.0, s[-1], count)
    return np.column_stack([np.interp(targets, s, points[:, 0]), np.interp(targets, s, points[:, 1])])


def waypoints(shape: str, count: int, spacing: str = "arc_length", **parameters: float) -> np.ndarray:
    """`count` waypoints `(count, 2)` of a named shape with its parameters (defaults for any
    not given)."""
    if shape not in SHAPES:
        raise PathError(f"path.shape: unknown shape {shape!r}; allowed: {', '.join(SHAPES)}")
    if spacing not in SPACINGS:
        raise PathError(f"path.spacing: unknown spacing {spacing!r}; allowed: {', '.join(SPACINGS)}")
    if count < 3:
        raise PathError(f"path.waypoints: a path needs at least 3 points, got {count}")
    if spacing == "parameter":
        return sample(shape, np.linspace(0.0, 1.0, count), **parameters)
    return resample(sample(shape, max(4000, 20 * count), **parameters), count)


def sample(shape: str, t: np.ndarray | int, **parameters: float) -> np.ndarray:
    """The shape's points `(M, 2)` at parameters `t: (M,)` in [0, 1], or at `t` evenly spaced
    values and its corners when `t` is a count (defaults for the parameters not given)."""
    spec = SHAPES[shape]
    values = {name: p.default for name, p in spec.parameters.items()} | parameters
    if isinstance(t, int):
        t = np.union1d(np.linspace(0.0, 1.0, t), spec.corners)
    return check_waypoints(spec.curve(t, **values))


def check_waypoints(points, label: Callable[[int], str] = "waypoint {}".format) -> np.ndarray:
    """The points as a float array `(N, 2)`, or a `PathError` saying what is wrong; `label(i)`
    names point i in the message (a file reader names its line)."""
    try:
        arr = np.asarray(points, dtype=float)
    except (TypeError, ValueError) as exc:
        raise PathError(f"waypoints are not numbers ({exc})") from None
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise PathError(f"waypoints must be (N, 2) x, y pairs, got shape {arr.shape}")
    if arr.shape[0] < 3:
        raise PathError(f"a path needs at least 3 points, got {arr.shape[0]}")
    bad = np.flatnonzero(~np.isfinite(arr).all(axis=1))
    if bad.size:
        raise PathError(f"{label(bad[0])}: x and y must be finite")
    far = np.flatnonzero((np.abs(arr) > MAX_COORDINATE).any(axis=1))
    if far.size:
        raise PathError(f"{label(far[0])}: a coordinate is beyond ±{MAX_COORDINATE:g} m")
    length = float(np.hypot(*np.diff(arr, axis=0).T).sum())
    if not length >= MIN_LENGTH:
        raise PathError(
            f"the path has no length: all {len(arr)} points lie within {length:.3g} m (at least {MIN_LENGTH:g} m)"
        )
    return arr


def merge_duplicates(points: np.ndarray) -> np.ndarray:
    """`points: (N, 2)` with every segment shorter than `DUPLICATE_TOLERANCE` times the median
    moving segment collapsed onto its start: a repeated point (a stop), not a sideways jump."""
    points = np.array(points, dtype=float)
    lengths = np.hypot(*np.diff(points, axis=0).T)
    moving = lengths[lengths > 0.0]
    if moving.size == 0:
        return points
    short = np.flatnonzero(lengths < DUPLICATE_TOLERANCE * np.median(moving))
    for i in short:  # few; in order, so a run of near-duplicates collapses onto its first point
        points[i + 1] = points[i]
    return points


@dataclass(frozen=True)
class PathKinematics:
    """Path kinematics at one waypoint per `dt`, by forward differences.

    `positions: (N, 2)` m; `headings: (N,)` rad, unwrapped, from the segment directions (the
    last one repeated; a zero-length segment keeps the previous heading); `speeds: (N-1,)` m/s
    and `turn_rates: (N-1,)` rad/s carry the robot from knot k to k+1; `stops`: the knots
    where the speed is zero (repeated waypoints).
    """

    positions: np.ndarray
    headings: np.ndarray
    speeds: np.ndarray
    turn_rates: np.ndarray
    dt: float

    @property
    def stops(self) -> list[int]:
        return np.flatnonzero(self.speeds == 0.0).tolist()

    @property
    def duration(self) -> float:
        """s"""
        return (len(self.positions) - 1) * self.dt

    @property
    def length(self) -> float:
        """m"""
        return float(self.speeds.sum() * self.dt)

    @property
    def mean_speed(self) -> float:
        """m/s"""
        return self.length / self.duration


def kinematics(points: np.ndarray, dt: float) -> PathKinematics:
    """Headings, speeds and turn rates of `points: (N, 2)` traversed one waypoint per `dt` (s);
    near-duplicate points (see `merge_duplicates`) are repeated points."""
    points = merge_duplicates(check_waypoints(points))
    segments = np.diff(points, axis=0)
    lengths = np.hypot(segments[:, 0], segments[:, 1])
    moving = lengths > 0.0
    angles = np.arctan2(segments[:, 1], segments[:, 0])
    # a zero-length segment keeps the previous heading (the first moving one before any)
    last_moving = np.maximum.accumulate(np.where(moving, np.arange(len(lengths)), -1))
    last_moving[last_moving < 0] = np.argmax(moving)
    headings = np.unwrap(angles[last_moving])
    headings = np.append(headings, headings[-1])
    return PathKinematics(points, headings, lengths / dt, np.diff(headings) / dt, dt)
