"""The 3D scene: reference path, closed-loop rollouts, pinned baseline, iLQR iterates,
Monte Carlo bundles, track edges and one robot per controller.

All nodes are created once; a new solution only reassigns their `.points` / `.position` /
`.wxyz` / `.scale` inside `server.atomic()` (viser sends a property only when it changed).
z is up; the path lies in the ground plane. The scene's coordinates are the world's less `TrackScene.origin`
(the reference path's centre, in whole m): the browser draws in float32, whose steps at a UTM northing of
5e6 m are 0.5 m; relative to the path they are micrometres (the numbers shown and solved stay the world's).

Coinciding rollouts stay distinguishable by nesting: the controllers of `CONTROLLERS` are
drawn from the widest (first, lowest) to the narrowest (last, highest), so each one shows as a
coloured border around the next; the pinned baseline is a wider dashed purple band below them
all, and each robot stands on a disc of its colour whose radius shrinks in the same order
(concentric rings where robots overlap). The reference, the narrowest line, lies over the
rollouts, drawn whole (its waypoint dots lie under the rollouts: over them they read as dashes),
and the Monte Carlo bundles are thin lines above it, so the spread shows over the nominal
closed loop. The heights of this stack follow the camera distance (`DEPTH_MARGIN`), and
so do the clipping planes (`NEAR`, `FAR`): the nesting holds on a 4 km track as on a 10 m one.
What is drawn is decimated to `MAX_DRAWN` points per line (the endpoints kept); what is solved is not.
"""

from __future__ import annotations

import threading

import numpy as np
import viser

from .controllers import CONTROLLERS, REFERENCE_COLOR
from .session import Solution

COLORS = {"reference": REFERENCE_COLOR, **{c.key: c.color for c in CONTROLLERS}}
BASELINE_COLOR = (150, 90, 200)  # the pinned baseline's dashed band
EDGE_COLOR = (60, 60, 60)
ITERATE_COLOR = (240, 180, 120)
LINE_PX = (12.0, 7.5, 4.0)  # screen px per controller, in CONTROLLERS order (nested: each one's border shows)
REFERENCE_PX = 2.0  # the reference, drawn over the rollouts (the narrowest line, so their borders show around it)
BASELINE_PX = 17.0
BUNDLE_PX = 2.0
BUNDLE_LIGHTEN = 0.35  # Monte Carlo lines: the controller's colour this far towards white
MAX_DRAWN = 4000  # points per drawn line (and per plot series)
MAX_ITERATES = 12
ROBOT_LENGTH = 0.32  # m, the robot body at scale 1
ROBOT_FRACTION = 1 / 16  # the robot's drawn length as a fraction of the path's extent (at least scale 1)
DASHES = 80  # dashes along the baseline's extent
# the 3D canvas lies between the two docked panels (at 1440x900: 588 x 900 px); until a browser
# reports its own canvas, framing assumes that one
DEFAULT_ASPECT = 588 / 900
FILL = 0.8  # share of the free view (width or height) the framed path's bounding box spans
PITCH = np.deg2rad(58.0)  # camera elevation when framing the path
# Drawing heights. Lines drawn `px` wide on screen are flat ribbons facing the camera whose round
# ends carry their endpoint's depth, so a wider line's ends reach half the width difference past the
# narrower line's and cover it unless the narrower one lies nearer by the depth that many px span
# along the ground. Each line of the nested stack is therefore raised over the one below by
# `DEPTH_MARGIN` x (half the width difference, px) x (depth per screen px), which is proportional to
# the camera distance: at any scale and density the nesting holds, the whole stack stays within a
# few px of the ground, and `restack` rebuilds it when the camera distance changes by `RESTACK`.
DEPTH_MARGIN = 1.2
CANVAS_PX = 900  # canvas height (px) the depth per px is computed for
RESTACK = 1.5  # camera distance ratio (either way) that rebuilds the heights
NEAR, FAR = 1 / 100, 50.0  # clipping planes as multiples of the camera distance


def hex_color(rgb: tuple[int, int, int]) -> str:
    """`(31, 119, 180)` -> `"#1f77b4"`."""
    return "#{:02x}{:02x}{:02x}".format(*rgb)


def lighten(rgb: tuple[int, int, int], amount: float) -> tuple[int, int, int]:
    """`rgb` moved `amount` (0-1) of the way towards white."""
    return tuple(int(round(c + (255 - c) * amount)) for c in rgb)


def line_px(index: int) -> float:
    """Drawn width (screen px) of the controller at `index` in `CONTROLLERS`."""
    return LINE_PX[min(index, len(LINE_PX) - 1)]


def stack_levels() -> dict[str, float]:
    """Height of each drawn layer in px of half-width difference (see `DEPTH_MARGIN`), bottom to top:
    track edges, iLQR iterates, the pinned band, the reference's waypoints, the rollouts (wide to
    narrow), the reference line and the Monte Carlo bundles."""
    levels = {"edges": 0.25, "iterates": 0.5, "baseline": 1.0}
    z, width = levels["baseline"], BASELINE_PX
    for i, c in enumerate(CONTROLLERS):
        z += (width - line_px(i)) / 2
        levels[c.key], width = z, line_px(i)
    levels["reference"] = z + (width - REFERENCE_PX) / 2
    # the waypoint dots under the rollouts: wider than the 2 px reference line, over it (or just under
    # it) they cut it into beads that read as a dashed line over the iLQR one; under the rollouts they
    # show where the closed loops leave the reference, and the reference line is drawn whole
    levels["waypoints"] = (levels["baseline"] + levels[CONTROLLERS[0].key]) / 2
    for j, c in enumerate(CONTROLLERS):
        levels[f"bundle.{c.key}"] = levels["reference"] + 1.0 + 0.5 * j
    return levels


LEVELS = stack_levels()


def depth_per_px(distance: float, fov: float) -> float:
    """Depth change (m) over one screen px along the ground, seen `distance` (m) away at `PITCH` with
    vertical field of view `fov` (rad) on a `CANVAS_PX` high canvas."""
    return distance * 2 * np.tan(fov / 2) / CANVAS_PX / np.tan(PITCH)


def draw_indices(n: int, cap: int = MAX_DRAWN) -> np.ndarray:
    """Indices of at most `cap` (>= 2) of `n` samples, evenly spread, the first and last included."""
    if n <= cap:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, cap).round().astype(int))


def polyline_segments(xy: np.ndarray, z: float, cap: int = MAX_DRAWN) -> np.ndarray:
    """Line segments `(K-1, 2, 3)` joining at most `cap` of the points `xy: (N, 2)` (m) at height `z` (m)."""
    xy = xy[draw_indices(len(xy), cap)]
    p = np.column_stack([xy, np.full(len(xy), z)]).astype(np.float32)
    return np.stack([p[:-1], p[1:]], axis=1)


def dashed_segments(xy: np.ndarray, z: float, dash: float, cap: int = MAX_DRAWN) -> np.ndarray:
    """Every other `dash` m (arc length) of `polyline_segments(xy, z, cap)`; never empty."""
    segments = polyline_segments(xy, z, cap)
    middle = 0.5 * (segments[:, 0, :2] + segments[:, 1, :2])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(middle, axis=0), axis=1))])
    kept = segments[(np.floor(s / max(dash, 1e-9)) % 2) == 0]
    return kept if len(kept) else segments


def clip_planes(position: np.ndarray, look_at: np.ndarray) -> tuple[float, float]:
    """Near and far clipping distances (m) for a camera at `position` looking at `look_at` (m, (3,))."""
    distance = float(np.linalg.norm(np.asarray(position) - np.asarray(look_at)))
    return NEAR * distance, FAR * distance


def yaw_quaternion(theta: float) -> np.ndarray:
    """wxyz of a rotation by `theta` (rad) about z."""
    return np.array([np.cos(theta / 2), 0.0, 0.0, np.sin(theta / 2)])


class Robot:
    """A differential-drive robot (body, two wheels, caster, heading marker) on a disc of its colour
    under `name`; the disc shrinks with `index` so robots at one spot show as concentric rings.
    viser scales a frame's own axes only, so `scale` scales each part and its offset."""

    def __init__(self, scene: viser.SceneApi, name: str, color: tuple[int, int, int], index: int):
        self.root = scene.add_frame(name, show_axes=False)
        dark = tuple(int(c * 0.45) for c in color)
        wheel_axis = (np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0)  # cylinder axis z -> robot y
        disc = (0.0, 0.0, 0.005 + 0.004 * index)
        self.parts = [
            (scene.add_cylinder(f"{name}/disc", 0.36 - 0.07 * index, 0.01, color, position=disc), disc),
            (scene.add_box(f"{name}/body", color, (0.32, 0.24, 0.10), position=(0.0, 0.0, 0.09)), (0.0, 0.0, 0.09)),
        ]
        for side, y in (("left", 0.15), ("right", -0.15)):
            wheel = scene.add_cylinder(
                f"{name}/wheel_{side}", 0.065, 0.04, dark, position=(0.04, y, 0.065), wxyz=wheel_axis
            )
            self.parts.append((wheel, (0.04, y, 0.065)))
        self.parts.append(
            (scene.add_icosphere(f"{name}/caster", 0.03, dark, position=(-0.12, 0.0, 0.03)), (-0.12, 0.0, 0.03))
        )
        heading = scene.add_box(f"{name}/heading", (250, 250, 250), (0.14, 0.035, 0.02), position=(0.12, 0.0, 0.15))
        self.parts.append((heading, (0.12, 0.0, 0.15)))

    def scale(self, factor: float) -> None:
        for handle, offset in self.parts:
            handle.scale = factor
            handle.position = tuple(factor * c for c in offset)


class TrackScene:
    """Scene nodes of the dashboard. `show(solution, baseline, iterates)` draws a solution,
    `set_time(t)` moves the robots, `show_bundles` draws Monte Carlo paths, `frame_path` points
    the cameras at the path."""

    def __init__(self, server: viser.ViserServer):
        self.server = server
        scene = server.scene
        scene.set_up_direction("+z")
        scene.configure_environment_map(None)  # the default HDRI stalls software WebGL
        scene.configure_default_lights(enabled=True, cast_shadow=False)
        empty = np.zeros((1, 2, 3), np.float32)

        def line(name: str, color, px: float) -> viser.LineSegmentsHandle:
            return scene.add_line_segments(name, empty, color, thickness=px, thickness_units="screen", visible=False)

        self.grid = scene.add_grid("/grid", 20.0, 20.0, cell_size=0.5, section_size=1.0, shadow_opacity=0.0)
        self.edges = (line("/track/left", EDGE_COLOR, 2.0), line("/track/right", EDGE_COLOR, 2.0))
        self.reference = line("/reference/path", COLORS["reference"], REFERENCE_PX)
        self.reference.visible = True
        self.waypoints = scene.add_point_cloud(
            "/reference/waypoints",
            np.zeros((1, 3), np.float32),
            COLORS["reference"],
            point_size=0.035,
            point_shape="circle",
            precision="float32",
        )
        self.baseline = line("/baseline/path", BASELINE_COLOR, BASELINE_PX)
        self.rollouts = {c.key: line(f"/{c.key}/rollout", c.color, line_px(i)) for i, c in enumerate(CONTROLLERS)}
        self.bundles = {
            c.key: line(f"/{c.key}/bundle", lighten(c.color, BUNDLE_LIGHTEN), BUNDLE_PX) for c in CONTROLLERS
        }
        self.iterates = line("/ilqr/iterates", ITERATE_COLOR, 1.0)
        self._iterates_wanted, self._has_iterates = False, False
        self._robots = {c.key: Robot(scene, f"/robots/{c.key}", c.color, i) for i, c in enumerate(CONTROLLERS)}
        self.robots = {key: robot.root for key, robot in self._robots.items()}  # the frames that move
        for robot in self.robots.values():
            robot.visible = False
        self.reference_pose = scene.add_frame("/robots/reference", axes_length=0.3, axes_radius=0.012)
        self._states: dict[str, np.ndarray] = {}
        self._reference: np.ndarray | None = None
        self._bounds: tuple[np.ndarray, np.ndarray] | None = None  # (lo, hi) xy of what is framed, scene m
        self.origin = np.zeros(2)  # world xy (m) of the scene's (0, 0): the reference path's centre
        self._distance: float | None = None  # camera distance (m) the heights are built for
        self._lock = threading.RLock()  # show / show_bundles / restack from the worker and camera threads
        self._drawn: tuple = ()  # the arguments of the last `show`
        self._bundle_paths: dict[str, np.ndarray] | None = None
        self.dt = 0.1

    def to_scene(self, xy: np.ndarray) -> np.ndarray:
        """World `xy: (..., 2)` (m) in the scene's coordinates (less `origin`), float64."""
        return np.asarray(xy, dtype=float)[..., :2] - self.origin

    def level_z(self, layer: str) -> float:
        """z (m) of `layer` (a key of `LEVELS`) for the current camera distance."""
        distance = 1.0 if self._distance is None else self._distance
        return DEPTH_MARGIN * LEVELS[layer] * depth_per_px(distance, self.server.initial_camera.fov)

    def height(self, index: int) -> float:
        """z (m) of the rollout of the controller at `index` in `CONTROLLERS`: later (narrower) ones on top."""
        return self.level_z(CONTROLLERS[index].key)

    def show(
        self,
        solution: Solution,
        baseline: Solution | None,
        iterates: list[np.ndarray],
        edges: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        """Draw `solution` (reference and every controller's closed loop), the pinned `baseline`'s
        closed loops as a dashed band (None hides it), the iLQR `iterates` (`(N, >=2)` state arrays;
        shown when `set_iterates_visible(True)`) and the track `edges` (left, right `(M, 2)` m)."""
        with self._lock:
            self._show(solution, baseline, iterates, edges)

    def _show(self, solution, baseline, iterates, edges) -> None:
        self._drawn = (solution, baseline, iterates, edges)
        problem = solution.scenario.problem
        reference = problem.r
        self._reference, self.dt = reference, problem.dt
        shown = [reference[:, :2], *(np.asarray(e, dtype=float) for e in edges or ())]
        lows, highs = [p.min(axis=0) for p in shown], [p.max(axis=0) for p in shown]
        lo, hi = np.min(lows, axis=0), np.max(highs, axis=0)
        # the reference's centre (not the edges': the dashboard frames the cameras again when the reference moves)
        centre = np.round((lows[0] + highs[0]) / 2)
        same = self._bounds is not None and np.array_equal(centre, self.origin)
        if not (same and np.allclose(self._bounds, (lo - centre, hi - centre))):
            # a new path: drawn about its centre, heights for its framing distance (until the camera reports)
            self.origin = centre
            self._bounds = (lo - centre, hi - centre)
            pose = self.camera_pose(DEFAULT_ASPECT, self.server.initial_camera.fov)
            self._distance = float(np.linalg.norm(pose[0] - pose[1]))
        lo, hi = self._bounds
        extent = float(max(hi - lo))
        xy = self.to_scene(reference)
        results = solution.controllers()
        with self.server.atomic():
            self.reference.points = polyline_segments(xy, self.level_z("reference"))
            self.waypoints.points = np.column_stack([xy, np.full(len(xy), self.level_z("waypoints"))])[
                draw_indices(len(xy))
            ].astype(np.float32)
            for handle, edge in zip(self.edges, edges or (None, None), strict=True):
                handle.visible = edge is not None
                if edge is not None:
                    handle.points = polyline_segments(self.to_scene(edge), self.level_z("edges"))
            self._states = {}
            for i, c in enumerate(CONTROLLERS):
                result = results.get(c.key)
                self.rollouts[c.key].visible = self.robots[c.key].visible = result is not None
                if result is not None:
                    self._states[c.key] = result.states
                    self.rollouts[c.key].points = polyline_segments(self.to_scene(result.states), self.height(i))
            ghosts = [] if baseline is None else [r for r in baseline.controllers().values() if r is not None]
            self.baseline.visible = bool(ghosts)
            if ghosts:
                dash = extent / DASHES
                cap = MAX_DRAWN // len(ghosts)
                self.baseline.points = np.concatenate(
                    [dashed_segments(self.to_scene(r.states), self.level_z("baseline"), dash, cap) for r in ghosts]
                )
            if iterates:
                chosen = iterates[:: max(1, len(iterates) // MAX_ITERATES)][:MAX_ITERATES]
                cap = max(100, MAX_DRAWN // len(chosen))
                self.iterates.points = np.concatenate(
                    [polyline_segments(self.to_scene(X), self.level_z("iterates"), cap) for X in chosen]
                )
            self._has_iterates = bool(iterates)
            self.iterates.visible = self._iterates_wanted and self._has_iterates
            scale = max(1.0, extent * ROBOT_FRACTION / ROBOT_LENGTH)
            for robot in self._robots.values():
                robot.scale(scale)
            self.reference_pose.scale = scale
            size = float(np.ceil(extent + 4.0))
            self.grid.position = (float((lo[0] + hi[0]) / 2), float((lo[1] + hi[1]) / 2), 0.0)
            self.grid.width = self.grid.height = size

    def set_iterates_visible(self, visible: bool) -> None:
        """Show or hide the iLQR iterates (kept across `show`)."""
        self._iterates_wanted = visible
        self.iterates.visible = visible and self._has_iterates

    @property
    def shown(self) -> tuple[tuple[str, ...], bool, bool]:
        """What is drawn (the legend's entries): the controllers (keys) with a closed loop, whether a
        pinned baseline is, whether Monte Carlo paths are."""
        with self._lock:
            if not self._drawn:
                return (), False, self._bundle_paths is not None
            solution, baseline = self._drawn[:2]
            keys = tuple(key for key, result in solution.controllers().items() if result is not None)
            return keys, baseline is not None, self._bundle_paths is not None

    def show_bundles(self, paths: dict[str, np.ndarray] | None) -> None:
        """Draw each controller's Monte Carlo xy paths `(runs, N, 2)` (m) by key; None hides them."""
        with self._lock, self.server.atomic():
            self._bundle_paths = paths
            for key, handle in self.bundles.items():
                xy = None if paths is None else paths.get(key)
                handle.visible = xy is not None and len(xy) > 0
                if handle.visible:
                    cap = max(100, MAX_DRAWN // len(xy))
                    z = self.level_z(f"bundle.{key}")  # above the rollouts and the reference
                    handle.points = np.concatenate([polyline_segments(self.to_scene(p), z, cap) for p in xy])

    def restack(self, camera: viser.CameraHandle) -> None:
        """Follow `camera` (a browser's, after it moved): its clipping planes widened to its distance, the
        drawing heights when that distance changed by more than `RESTACK` (the stack is shared: the
        browser that zoomed last sets it)."""
        near, far = clip_planes(camera.position, camera.look_at)
        distance = near / NEAR
        if not np.isfinite(distance) or distance <= 0:
            return
        # only ever widened here (a report can be older than the last framing); `frame_path` sets them
        if near < camera.near / 2:
            camera.near = near
        if far > camera.far:
            camera.far = far
        with self._lock:
            if not self._drawn or self._distance is None or 1 / RESTACK < distance / self._distance < RESTACK:
                return
            self._distance = distance
            self._show(*self._drawn)
        self.show_bundles(self._bundle_paths)

    def set_time(self, t: float) -> int:
        """Move the robots and the reference marker to time `t` (s); returns the knot index."""
        if self._reference is None:
            return 0
        k = int(np.clip(round(t / self.dt), 0, len(self._reference) - 1))
        with self.server.atomic():
            for key, states in self._states.items():
                i = min(k, len(states) - 1)
                self.robots[key].position = (*map(float, self.to_scene(states[i])), 0.0)
                self.robots[key].wxyz = yaw_quaternion(float(states[i, 2]))
            self.reference_pose.position = (*map(float, self.to_scene(self._reference[k])), 0.0)
            self.reference_pose.wxyz = yaw_quaternion(float(self._reference[k, 2]))
        return k

    def camera_pose(self, aspect: float, fov: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Camera position and look-at point (scene m: world less `origin`) framing the path (and edges) for a canvas of
        `aspect` (width / height) with vertical field of view `fov` (rad), pitched `PITCH` down
        from the south: the closest distance at which the path's bounding box spans at most `FILL`
        of the canvas, centred in it; None before `show`."""
        if self._bounds is None:
            return None
        lo, hi = self._bounds
        corners = np.array([[x, y, 0.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
        center = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0])
        forward = np.array([0.0, np.cos(PITCH), -np.sin(PITCH)])
        right, up = np.array([1.0, 0.0, 0.0]), np.array([0.0, np.sin(PITCH), np.cos(PITCH)])
        tan_v = np.tan(fov / 2)
        tan_h = tan_v * aspect

        def project(distance: float, look_at: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            v = corners - (look_at - distance * forward)
            depth = v @ forward
            return v @ right / (depth * tan_h), v @ up / (depth * tan_v), depth

        extent = max(float(max(hi - lo)), 0.5)
        for distance in np.geomspace(0.3 * extent, 30 * extent, 300):
            look_at = center.copy()
            for _ in range(4):  # centre the box in the free view (the shifts barely change the depths)
                x, y, depth = project(distance, look_at)
                look_at[0] += (x.min() + x.max()) / 2 * depth.mean() * tan_h
                look_at[1] += (y.min() + y.max()) / 2 * depth.mean() * tan_v / np.sin(PITCH)
            x, y, _ = project(distance, look_at)
            if x.max() - x.min() <= 2 * FILL and y.max() - y.min() <= 2 * FILL:
                break
        return look_at - distance * forward, look_at

    def frame_path(self, client: viser.ClientHandle | None = None) -> None:
        """Point `client`'s camera (None: every connected client's, and the initial camera of
        clients still to come) at the path from above and in front. A client given here has just
        connected: its first reported canvas is the whole window, before the panels dock, so it
        is framed for the docked canvas (`DEFAULT_ASPECT`); later framings use what it reports.
        The clipping planes follow the framing distance (`NEAR`, `FAR`), so a km-size track is
        neither cut off by the far plane nor a blur of depth-fighting lines; dollying in stops
        short of the near plane."""
        clients = list(self.server.get_clients().values()) if client is None else [client]
        if client is not None:  # just connected: follow its camera from now on
            client.camera.on_update(self.restack)
        if client is None:
            pose = self.camera_pose(DEFAULT_ASPECT, self.server.initial_camera.fov)
            if pose is not None:
                initial = self.server.initial_camera
                initial.position, initial.look_at = pose
                initial.up = (0.0, 0.0, 1.0)
                initial.near, initial.far = clip_planes(*pose)
        for c in clients:
            camera = c.camera
            try:
                aspect, fov = (DEFAULT_ASPECT if client is not None else camera.aspect), camera.fov
            except (AssertionError, ZeroDivisionError):  # the browser has not reported its camera yet
                aspect, fov = DEFAULT_ASPECT, self.server.initial_camera.fov
            pose = self.camera_pose(aspect, fov)
            if pose is None:
                return
            near, far = clip_planes(*pose)
            with c.atomic():
                camera.near, camera.far = near, far
                camera.min_orbit_distance = 2 * near
                camera.up_direction = (0.0, 0.0, 1.0)
                camera.position, camera.look_at = pose
