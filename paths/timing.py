"""Driving a path in time: closed tracks and laps, optional spline smoothing, speed profiles,
and the waypoints at one per `dt`.

The reference keeps one waypoint per `dt`: a speed profile `v(s)` (m/s along the arc length
`s`, m) fixes the time `t(s)`, and the waypoints are the points the profile reaches at
`t_k = k T / (N - 1)`, `N = round(T / dt) + 1` (the stretch from `T` to `(N - 1) dt` is at most
half a step). Between the profile's nodes the acceleration is constant (`v^2` linear in `s`),
so `t(s)` and its inverse are exact.

Profiles: "constant" (`v = speed`), "curvature" (`v = min(speed, sqrt(a_lat / |kappa|))`, then a
forward-backward pass so that `|dv/dt| <= max_accel`), "file" (the file's speed column times
`speed_scale`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .files import Track, frozen
from .shapes import DUPLICATE_TOLERANCE, MAX_WAYPOINTS, PathError, merge_duplicates, resample, sample

SPEED_PROFILES = ("constant", "curvature", "file")
CLOSED_MODES = ("auto", "closed", "open")
CLOSE_TOLERANCE = 2.0  # ends within this many median spacings (and 5% of the length) make a closed track
DENSE_SAMPLES = 20_000  # nodes per lap of a shape or a smoothed file driven at a speed


@dataclass(frozen=True)
class Timing:
    """How a path is driven. `count`: N waypoints evenly in arc length (None with no `speed`: a
    file as given); `speed`: m/s, the constant speed or the curvature profile's cap (None: by
    count); `profile` one of `SPEED_PROFILES`; accelerations in m/s^2; `dt` in s."""

    dt: float
    count: int | None = None
    speed: float | None = None
    profile: str = "constant"
    max_lateral_accel: float = 1.0
    max_accel: float = 0.5
    speed_scale: float = 1.0

    @property
    def by_speed(self) -> bool:
        return self.speed is not None or self.profile != "constant"


@dataclass(frozen=True, eq=False)
class DrivenPath:
    """The waypoints `(N, 2)` m, one per dt, the planned speed there `(N,)` m/s (None by count),
    the half-widths there `(N, 2)` m (right, left; None without them), closed and laps."""

    waypoints: np.ndarray
    speeds: np.ndarray | None
    half_widths: np.ndarray | None
    closed: bool
    laps: int

    def __post_init__(self) -> None:  # read-only: a driven path is shared (app.session remembers them)
        for name in ("waypoints", "speeds", "half_widths"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, frozen(getattr(self, name)))


def is_closed(points: np.ndarray) -> bool:
    """Whether the ends of `points: (N, 2)` meet: within `CLOSE_TOLERANCE` median spacings and
    5% of the length."""
    lengths = np.hypot(*np.diff(points, axis=0).T)
    gap = float(np.hypot(*(points[-1] - points[0])))
    moving = lengths[lengths > 0]
    return bool(moving.size >= 3 and gap <= CLOSE_TOLERANCE * np.median(moving) and gap <= 0.05 * lengths.sum())


def arc_length(points: np.ndarray) -> np.ndarray:
    """`(M,)` m from the first point along the polyline `points: (M, 2)`."""
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])


def curvature(points: np.ndarray, closed: bool) -> np.ndarray:
    """Signed curvature `(M,)` 1/m at the vertices of a polyline without repeated points: the
    turn angle there over the mean of the two adjacent segments (0 at the ends of an open one;
    a closed one's last point is its first)."""
    d = np.diff(points, axis=0)
    lengths = np.hypot(*d.T)
    if closed:
        d_in, d_out = np.vstack([d[-1:], d]), np.vstack([d, d[:1]])
        l_in, l_out = np.concatenate([lengths[-1:], lengths]), np.concatenate([lengths, lengths[:1]])
    else:
        d_in, d_out = np.vstack([d[:1], d]), np.vstack([d, d[-1:]])
        l_in, l_out = np.concatenate([lengths[:1], lengths]), np.concatenate([lengths, lengths[-1:]])
    turn = np.arctan2(d_in[:, 0] * d_out[:, 1] - d_in[:, 1] * d_out[:, 0], (d_in * d_out).sum(axis=1))
    kappa = turn / (0.5 * (l_in + l_out))
    if not closed:
        kappa[[0, -1]] = 0.0
    return kappa


def limit_acceleration(s: np.ndarray, v: np.ndarray, max_accel: float, closed: bool) -> np.ndarray:
    """The largest speeds `(M,)` <= `v` reachable with `|dv/dt| <= max_accel` (m/s^2) both ways
    along `s: (M,)` m (in `v^2`: `w_{i+1} <= w_i + 2 a ds_i`; closed: periodic)."""
    if closed:  # three copies: the middle one sees its neighbours
        period = s[-1]
        s3 = np.concatenate([s[:-1] - period, s[:-1], s + period])
        v3 = limit_acceleration(s3, np.concatenate([v[:-1], v[:-1], v]), max_accel, False)
        return v3[len(s) - 1 : 2 * len(s) - 1]
    S = 2.0 * max_accel * s
    w = S + np.minimum.accumulate(v**2 - S)  # forward: accelerate at most max_accel
    w = -S + np.minimum.accumulate((w + S)[::-1])[::-1]  # backward: brake at most max_accel
    return np.sqrt(np.maximum(w, 0.0))


def knot_arc_lengths(s: np.ndarray, v: np.ndarray, dt: float, source: str = "path.speed") -> np.ndarray:
    """The arc lengths `(N,)` m reached at `t_k = k T / (N - 1)` driving the profile `v: (M,)`
    m/s (> 0) at `s: (M,)` m with constant acceleration between nodes; `N = round(T / dt) + 1`."""
    ds = np.diff(s)
    seg_t = 2.0 * ds / (v[:-1] + v[1:])
    T = np.concatenate([[0.0], np.cumsum(seg_t)])
    count = int(round(T[-1] / dt)) + 1
    if count < 3:
        raise PathError(f"{source}: the path takes {T[-1]:.3g} s: fewer than 3 waypoints at dt {dt:g} s; drive slower")
    if count > MAX_WAYPOINTS:
        raise PathError(
            f"{source}: {s[-1]:.1f} m in {T[-1]:.1f} s at dt {dt:g} s needs {count} waypoints; at most "
            f"{MAX_WAYPOINTS}: drive faster or raise dt"
        )
    t = np.linspace(0.0, T[-1], count)
    i = np.clip(np.searchsorted(T, t, side="right") - 1, 0, len(ds) - 1)
    tau = t - T[i]
    accel = (v[i + 1] ** 2 - v[i] ** 2) / (2.0 * ds[i])
    return np.minimum(s[i] + np.minimum(v[i] * tau + 0.5 * accel * tau**2, ds[i]), s[-1])


def _at(s: np.ndarray, values: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """`values: (M,)` or `(M, k)` at the polyline arc lengths `targets` (linear)."""
    if values.ndim == 1:
        return np.interp(targets, s, values)
    return np.column_stack([np.interp(targets, s, col) for col in values.T])


def shape_track(shape: str, samples: int = DENSE_SAMPLES, **parameters: float) -> Track:
    """A shape sampled densely (`samples` points evenly in its parameter, and its corners)."""
    return Track(sample(shape, samples, **parameters), {}, f"path.{shape}")


def _nodes(track: Track, closed: bool, smoothing: float) -> tuple[np.ndarray, np.ndarray]:
    """One lap's polyline nodes `(M, 2)` without repeated points (a closed one ends at its
    start) and their place `u: (M,)` as a fractional index into the track's points."""
    points = merge_duplicates(track.points)
    keep = np.concatenate([[True], np.any(np.diff(points, axis=0) != 0.0, axis=1)])
    index = np.flatnonzero(keep).astype(float)
    points = points[keep]
    if closed:  # end at the start: the last point moves onto it when it is a near-duplicate of it
        spacing = np.median(np.hypot(*np.diff(points, axis=0).T))
        if np.hypot(*(points[-1] - points[0])) > DUPLICATE_TOLERANCE * spacing:
            points, index = np.vstack([points, points[:1]]), np.append(index, len(track.points))
        else:
            points[-1], index[-1] = points[0], len(track.points)
    if smoothing > 0.0:
        if len(points) < 4 + closed:
            raise PathError("path.smoothing: a spline fit needs at least 4 distinct points")
        from scipy.interpolate import splev, splprep  # only here: scipy costs ~0.4 s at start-up

        # the smoothing condition bounds the sum of squared distances: RMS deviation <= smoothing
        try:
            tck, u = splprep(points.T, s=len(points) * smoothing**2, per=int(closed), k=3, quiet=2)
        except (ValueError, TypeError) as exc:
            raise PathError(f"path.smoothing: the spline fit failed ({type(exc).__name__})") from None
        dense_u = np.linspace(0.0, 1.0, max(DENSE_SAMPLES, 10 * len(points)))
        dense = np.column_stack(splev(dense_u, tck))
        before, after = arc_length(points)[-1], arc_length(dense)[-1]
        if not after >= 0.5 * before:
            raise PathError(
                f"path.smoothing: {smoothing:g} m smooths the path away ({after:.3g} m long of {before:.3g} m); "
                "use a smaller tolerance"
            )
        if closed:
            dense[-1] = dense[0]
        return dense, np.interp(dense_u, u, index)
    return points, index


def _column(values: np.ndarray, u: np.ndarray) -> np.ndarray:
    """A track column `(n,)` or `(n, k)` at the fractional indices `u` (index n is index 0)."""
    extended = np.concatenate([values, values[:1]])
    return _at(np.arange(len(extended), dtype=float), extended, u)


def drive(
    track: Track, timing: Timing, closed: bool | None = None, laps: int = 1, smoothing: float = 0.0
) -> DrivenPath:
    """The waypoints of `track` (m) driven as `timing` says: closed (None: `is_closed`), `laps`
    times, smoothed by a spline with RMS deviation `smoothing` m (0: the polyline as given)."""
    closed = is_closed(track.points) if closed is None else closed
    if laps > 1 and not closed:
        raise PathError("path.laps: more than one lap needs a closed path (path.closed)")
    if timing.profile not in SPEED_PROFILES:
        raise PathError(f"path.speed_profile: {timing.profile!r} is not one of {', '.join(SPEED_PROFILES)}")
    as_given = timing.count is None and not timing.by_speed and smoothing == 0.0
    if as_given:
        points, u = track.points, np.arange(len(track.points), dtype=float)
        if closed and np.hypot(*(points[-1] - points[0])) > 0.0:
            points, u = np.vstack([points, points[:1]]), np.append(u, len(points))
    else:
        points, u = _nodes(track, closed, smoothing)
    if laps > 1:
        n = len(track.points)
        points = np.vstack([points] + [points[1:]] * (laps - 1))
        u = np.concatenate([u] + [u[1:] + n * k for k in range(1, laps)])
    s = arc_length(points)
    speeds = None
    if as_given:
        if len(points) > MAX_WAYPOINTS:
            raise PathError(
                f"path.waypoints: the path has {len(points)} points; at most {MAX_WAYPOINTS} are used as given: "
                "set path.waypoints or path.speed"
            )
        waypoints, knots = points, s
    elif not timing.by_speed:
        waypoints = resample(points, timing.count)
        knots = np.linspace(0.0, s[-1], timing.count)
    else:
        v = _profile(track, timing, points, u, s, closed)
        knots = knot_arc_lengths(s, v, timing.dt, "path.speed" if timing.profile != "file" else "path.speed_scale")
        waypoints, speeds = _at(s, points, knots), np.interp(knots, s, v)
    half = track.half_widths
    widths = None if half is None else _column(half, np.interp(knots, s, u) % len(track.points))
    return DrivenPath(waypoints, speeds, widths, closed, laps)


def _profile(
    track: Track, timing: Timing, points: np.ndarray, u: np.ndarray, s: np.ndarray, closed: bool
) -> np.ndarray:
    """The profile's speeds `(M,)` m/s at the nodes."""
    if timing.profile == "file":
        file_speeds = track.speeds
        if file_speeds is None:
            raise PathError(
                "path.speed_profile: 'file' needs a speed column in the file (named v, vx_mps or speed); it has "
                f"{', '.join(track.columns) or 'only x and y'}"
            )
        slow = np.flatnonzero(file_speeds <= 0.0)
        if slow.size:
            raise PathError(f"path.speed_profile: the file's speed at point {slow[0]} is not > 0 m/s")
        return _column(file_speeds, u % len(track.points)) * timing.speed_scale
    if timing.speed is None:
        raise PathError(f"path.speed: required (> 0 m/s) by path.speed_profile {timing.profile!r}")
    v = np.full(len(s), timing.speed)
    if timing.profile == "curvature":
        kappa = np.abs(curvature(points, closed))
        with np.errstate(divide="ignore"):
            v = np.minimum(v, np.sqrt(timing.max_lateral_accel / kappa))
        v = limit_acceleration(s, v, timing.max_accel, closed)
    return v


def track_edges(positions: np.ndarray, headings: np.ndarray, half_widths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The left and right track edges `(N, 2)` each (m) at `positions: (N, 2)` with `headings:
    (N,)` rad and `half_widths: (N, 2)` m (right, left)."""
    normal = np.column_stack([-np.sin(headings), np.cos(headings)])  # to the left
    return positions + half_widths[:, 1:2] * normal, positions - half_widths[:, 0:1] * normal


def track_excursion(xy: np.ndarray, centre: np.ndarray, half_widths: np.ndarray) -> tuple[float, int]:
    """How far positions `xy: (K, 2)` stray from the track whose centre line is `centre: (N, 2)`
    with `half_widths: (N, 2)` (right, left), m: the largest distance to the centre line as a
    fraction of the half-width on that side (1 = on the edge), and the number of positions
    outside (fraction > 1). Distance: to the nearest of the two segments at the nearest centre
    point (a self-crossing track may match the other branch there)."""
    from scipy.spatial import cKDTree  # only here: scipy costs ~0.4 s at start-up

    j = cKDTree(centre).query(xy)[1]
    best_d = np.full(len(xy), np.inf)
    best_frac = np.zeros(len(xy))
    for a in (np.maximum(j - 1, 0), np.minimum(j, len(centre) - 2)):
        b = a + 1
        seg = centre[b] - centre[a]
        seg_len2 = np.maximum((seg**2).sum(axis=1), 1e-300)
        f = np.clip(((xy - centre[a]) * seg).sum(axis=1) / seg_len2, 0.0, 1.0)
        rel = xy - (centre[a] + f[:, None] * seg)
        d = np.hypot(*rel.T)
        left = seg[:, 0] * rel[:, 1] - seg[:, 1] * rel[:, 0] > 0.0
        w = (1 - f[:, None]) * half_widths[a] + f[:, None] * half_widths[b]
        width = np.where(left, w[:, 1], w[:, 0])
        frac = d / np.maximum(width, 1e-12)
        better = d < best_d
        best_d, best_frac = np.where(better, d, best_d), np.where(better, frac, best_frac)
    return float(best_frac.max()), int(np.count_nonzero(best_frac > 1.0))
