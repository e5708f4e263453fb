"""The views (scene, plots, tables) in a real headless Chromium at 1440x900, measured on pixels.

Screenshots land in tests/artifacts/views_*.png. In CI (CI=true) a missing chromium fails these
tests instead of skipping them.
"""

import io
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from app.controllers import CONTROLLERS
from app.scene import BASELINE_COLOR, BUNDLE_LIGHTEN, lighten

from conftest import wait_until
from test_browser import ARTIFACTS, CHROMIUM, CHROMIUM_ARGS

WIDTH, HEIGHT = 1440, 900
LEFT, RIGHT = 388, 464  # px of the window under the docked panels at 1440x900 (the canvas is between)
FREE = WIDTH - LEFT - RIGHT  # the 3D view between the docked panels, px
VIEW = slice(LEFT, WIDTH - RIGHT)
# pixel floors below: a line of ~500 px drawn in the 580 px free view between the two docked panels

# every uPlot chart in the page: its scales' bounds and data finite; the elapsed series' count of 1s
CHARTS_JS = """() => {
  const charts = Object.values(window.__viserTestpoints?.uplots || {}).map(t => t.chart);
  return charts.map(c => ({
    title: c.root.querySelector('.u-title')?.innerText || '',
    scales: Object.fromEntries(Object.entries(c.scales).map(([k, s]) => [k, [s.min, s.max]])),
    finite: c.data.every(a => Array.from(a).every(Number.isFinite)),
    labels: c.series.map(s => s.label),
    elapsed: c.series.findIndex(s => s.label === 'elapsed') > 0
      ? Array.from(c.data[c.series.findIndex(s => s.label === 'elapsed')]).reduce((a, b) => a + b, 0) : null,
    points: c.data[0].length,
  }));
}"""
CLOSE_TOASTS = "() => document.querySelectorAll('.mantine-Notification-closeButton').forEach(b => b.click())"


def _launch(pw, profile):
    return pw.chromium.launch_persistent_context(
        profile,
        executable_path=CHROMIUM,
        headless=True,
        args=CHROMIUM_ARGS,
        viewport={"width": WIDTH, "height": HEIGHT},
    )


def _open(context, server):
    page = context.new_page()
    page.goto(f"http://127.0.0.1:{server.get_port()}")
    page.wait_for_function("() => !document.body.innerText.includes('Connecting')", timeout=60_000)
    return page


@pytest.fixture(scope="module")
def views_page():
    """A dashboard and one Chromium page on it at 1440x900 (the context opens more tabs)."""
    if not os.path.exists(CHROMIUM):  # CI must have it
        (pytest.fail if os.environ.get("CI") else pytest.skip)("Debian's chromium is not installed")
    import viser
    from playwright.sync_api import sync_playwright

    from app.dashboard import Dashboard

    dash = Dashboard(viser.ViserServer(host="127.0.0.1", port=0, verbose=False))
    server = dash.server
    assert dash.wait_idle(60)
    with sync_playwright() as pw, tempfile.TemporaryDirectory() as profile:
        context = _launch(pw, profile)
        page = _open(context, server)
        wait_until(lambda: len(server.get_clients()) == 1, message="the browser to connect")
        wait_until(
            lambda: page.evaluate(CLOSE_TOASTS) is None and page.locator(".mantine-Notification-root").count() == 0,
            timeout=20,
            message="the notifications to close",
        )
        yield dash, page, context
        context.close()
    dash.close()
    server.stop()


def screenshot(page, name: str | None = None) -> np.ndarray:
    """The page once two consecutive screenshots agree (the scene has rendered), `(H, W, 3)` uint8."""
    from PIL import Image

    previous = None
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        png = page.screenshot()
        if png == previous:
            break
        previous = png
        time.sleep(0.3)
    if name:
        ARTIFACTS.mkdir(exist_ok=True)
        (ARTIFACTS / f"{name}.png").write_bytes(png)
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def hue(rgb) -> float:
    """Hue (deg) of an RGB colour (0-255)."""
    import colorsys

    return 360.0 * colorsys.rgb_to_hsv(*(c / 255 for c in rgb))[0]


def color_pixels(image: np.ndarray, rgb, min_saturation: float = 0.5, tolerance: float = 12.0) -> np.ndarray:
    """Mask of the 3D view's pixels (left of the panel) of `rgb`'s hue (within `tolerance` deg;
    the renderer's colour conversion shifts RGB values, not hues) and at least `min_saturation`."""
    view = image[:, VIEW].astype(float) / 255
    top, bottom = view.max(axis=-1), view.min(axis=-1)
    saturation = np.where(top > 0, (top - bottom) / np.maximum(top, 1e-9), 0)
    r, g, b = view[..., 0], view[..., 1], view[..., 2]
    span = np.maximum(top - bottom, 1e-9)
    h = np.where(top == r, (g - b) / span % 6, np.where(top == g, (b - r) / span + 2, (r - g) / span + 4)) * 60
    gap = np.abs((h - hue(rgb) + 180) % 360 - 180)
    return (gap <= tolerance) & (saturation >= min_saturation) & (top > 0.3)


def bbox(mask: np.ndarray) -> tuple[int, int]:
    """Width and height (px) of the mask's bounding box (0, 0 when empty)."""
    ys, xs = np.nonzero(mask)
    return (int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)) if len(xs) else (0, 0)


def charts_ok(page, expected_elapsed: int | None = None) -> list[dict] | None:
    """The charts when every one has finite scales and data (and, for the time charts, the
    playback edge at `expected_elapsed` knots shaded); None otherwise."""
    charts = page.evaluate(CHARTS_JS)
    if len(charts) < 6:
        return None
    for c in charts:
        bounds = [v for pair in c["scales"].values() for v in pair]
        if not c["finite"] or not all(isinstance(v, (int, float)) and np.isfinite(v) for v in bounds):
            return None
        if expected_elapsed is not None and c["elapsed"] is not None and c["elapsed"] != expected_elapsed:
            return None
    return charts


def _assert_framed(image: np.ndarray) -> None:
    """The path spans most of the canvas between the panels and runs under neither."""
    path = np.zeros(image.shape[:2], bool)[:, VIEW]
    for c in CONTROLLERS:
        path |= color_pixels(image, c.color)
    w, h = bbox(path)
    print(f"path bounding box {w} x {h} px of the free view {FREE} x {HEIGHT}")
    assert w > 0.6 * FREE and (w * h) / (FREE * HEIGHT) > 0.3
    assert not path[80:, :3].any() and not path[80:, -3:].any(), "the path runs under a panel"  # below the tabs


def framed_screenshot(page, name: str, timeout: float = 30.0) -> np.ndarray:
    """A screenshot once the camera has framed the path (`_assert_framed` holds), or the last one after
    `timeout` s: the framing reaches a page after its first frames, later on a busy machine."""
    deadline = time.monotonic() + timeout
    while True:
        image = screenshot(page, name)
        try:
            _assert_framed(image)
            return image
        except AssertionError:
            if time.monotonic() > deadline:
                return image
            time.sleep(0.5)


def test_default_view_shows_every_controller_and_frames_the_path(views_page):
    dash, page, _ = views_page
    image = framed_screenshot(page, "views_default")
    solution = dash.solution
    gap = np.hypot(*(solution.lqr.states[:, :2] - solution.ilqr.states[:, :2]).T)
    assert np.median(gap) < 0.02  # LQR and iLQR coincide on the default exact plant
    counts = {c.key: int(color_pixels(image, c.color).sum()) for c in CONTROLLERS if c.key in solution.controllers()}
    print("pixels per controller colour (default):", counts)
    assert all(n >= 800 for n in counts.values()), counts
    _assert_framed(image)
    # the Frame path button frames with the canvas the browser reports (after the panels docked)
    page.get_by_role("button", name="Frame path").click()
    time.sleep(1.0)
    _assert_framed(screenshot(page, "views_framed"))


def test_robots_are_large_at_the_default_zoom(views_page):
    dash, page, _ = views_page
    dash.time.value = dash.time.max / 2
    with_robots = screenshot(page, "views_mid")
    for robot in dash.scene.robots.values():
        robot.visible = False
    try:
        without = screenshot(page)
    finally:
        for key in dash.solution.controllers():
            dash.scene.robots[key].visible = True
    changed = np.any(np.abs(with_robots.astype(int) - without.astype(int)) > 30, axis=-1)[:, VIEW]
    w, h = bbox(changed)
    print(f"robots at mid time: {w} x {h} px")
    assert max(w, h) >= 45


def test_pinned_baseline_is_a_dashed_band_under_the_rollouts(views_page):
    dash, page, _ = views_page
    pinned = dash.solution
    dash.time.value = 0.0
    dash.scene.show(pinned, pinned, [])  # pinned = current: the band shows around the coinciding lines
    same = screenshot(page)
    dash.controls["cost.Q.y"].main.value = 1.0  # a worse tuning: the current lines leave the pin
    assert dash.wait_idle(60)
    dash.scene.show(dash.solution, pinned, [])
    image = screenshot(page, "views_pinned")
    counts = {name: int(color_pixels(im, BASELINE_COLOR).sum()) for name, im in (("same", same), ("changed", image))}
    print("pinned band pixels:", counts)
    assert min(counts.values()) >= 800
    for c in CONTROLLERS:
        if c.key in dash.solution.controllers():
            assert color_pixels(image, c.color).sum() >= 800, c.key
    dash.controls["cost.Q.y"].main.value = 10.0
    assert dash.wait_idle(60)


def test_charts_stay_finite_through_playback_resolve_and_a_late_tab(views_page):
    dash, page, context = views_page
    page.get_by_role("tab", name="Plots", exact=True).click()  # the charts' tab beside Results
    k = dash.scene.set_time(dash.time.max / 2)
    dash.time.value = k * dash.solution.scenario.problem.dt
    charts = wait_until(lambda: charts_ok(page, k + 1), timeout=30, message="finite charts at mid playback")
    assert any("MPC" not in c["labels"] for c in charts)
    published = dash.published
    dash.controls["mpc.enabled"].main.value = True  # a re-solve that also adds the MPC series
    wait_until(lambda: dash.published > published and dash.worker.idle(), timeout=120, message="the re-solve")
    k = dash.scene.set_time(dash.time.value)

    def with_mpc(p):
        charts = charts_ok(p, k + 1)
        return charts if charts and sum("MPC" in c["labels"] for c in charts) == 4 else None

    wait_until(lambda: with_mpc(page), timeout=30, message="finite charts with MPC after the re-solve")
    image = screenshot(page, "views_mpc")  # three coinciding closed loops: each colour still shows
    counts = {c.key: int(color_pixels(image, c.color).sum()) for c in CONTROLLERS}
    print("pixels per controller colour (MPC on):", counts)
    assert all(n >= 500 for n in counts.values()), counts
    late = _open(context, dash.server)  # a tab opened after the re-solve
    try:
        late.get_by_role("tab", name="Plots", exact=True).click()
        wait_until(lambda: with_mpc(late), timeout=60, message="finite charts in a late tab")
    finally:
        late.close()
    dash.controls["mpc.enabled"].main.value = False
    assert dash.wait_idle(120)


def test_monte_carlo_bundles_are_visible(views_page):
    dash, page, _ = views_page
    for key, value in (("plant.kind", "continuous"), ("plant.process_noise.x", 0.02), ("plant.process_noise.y", 0.02)):
        dash.controls[key].main.value = value
        assert dash.wait_idle(120)
    dash.controls["montecarlo.runs"].main.value = 20
    assert dash.wait_idle(120)
    dash.mc_summary = None
    dash.controls["montecarlo.enabled"].main.value = True
    wait_until(lambda: dash.mc_summary is not None and dash.scene.bundles["lqr"].visible, timeout=180, message="MC")
    dash.time.value = 0.0
    image = screenshot(page, "views_montecarlo")
    counts = {
        key: int(color_pixels(image, lighten(c.color, BUNDLE_LIGHTEN), min_saturation=0.3).sum())
        for c in CONTROLLERS
        if (key := c.key) in dash.mc_summary
    }
    print("Monte Carlo bundle pixels:", counts)
    assert all(n >= 800 for n in counts.values()), counts
    dash.controls["montecarlo.enabled"].main.value = False
    assert dash.wait_idle(60)


def _loop_csv(path, length: float = 4000.0, n: int = 865) -> None:
    """A closed ellipse of `length` m (semi-axes 800 x 450 m scaled to it) with 6 m half-widths,
    `n` waypoints, in the TUM column layout."""
    a, b = 800.0, 450.0
    perimeter = np.pi * (3 * (a + b) - np.sqrt((3 * a + b) * (a + 3 * b)))  # Ramanujan
    a, b = a * length / perimeter, b * length / perimeter
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    rows = np.column_stack([a * np.cos(t), b * np.sin(t), np.full(n, 6.0), np.full(n, 6.0)])
    path.write_text("# x_m,y_m,w_tr_right_m,w_tr_left_m\n" + "\n".join(",".join(f"{v:.4f}" for v in r) for r in rows))


def _apply(dash, config) -> None:
    published = dash.published
    dash._apply_config(config, "test")
    wait_until(lambda: dash.published > published and dash.worker.idle(), timeout=300, message="the solve")


def _lines_only(page, dash, name: str, framed: bool = False) -> np.ndarray:
    """A screenshot with the robots hidden (their discs share the lines' colours); with `framed`, once
    the camera has framed the path (`framed_screenshot`)."""
    for robot in dash.scene.robots.values():
        robot.visible = False
    try:
        return (framed_screenshot if framed else screenshot)(page, name)
    finally:
        for key in dash.solution.controllers():
            dash.scene.robots[key].visible = True


def _assert_every_colour(image: np.ndarray, dash, floor: int, what: str) -> None:
    """Every solved controller's colour shows at least `floor` px."""
    counts = {
        c.key: int(color_pixels(image, c.color).sum()) for c in CONTROLLERS if c.key in dash.solution.controllers()
    }
    print(f"pixels per controller colour ({what}):", counts)
    assert len(counts) >= 2 and all(n >= floor for n in counts.values()), counts


@pytest.mark.parametrize("source", ["loop_4km", "spielberg"])
def test_a_km_size_track_is_framed_and_every_line_shows(views_page, tmp_path, source):
    from app.session import with_uploaded_path

    dash, page, _ = views_page
    if source == "spielberg":
        file = Path("/work/shared/tracks/tum_Spielberg_track.csv")
        if not file.exists():
            pytest.skip("the published tracks are absent")
    else:
        file = tmp_path / "loop_4km.csv"
        _loop_csv(file)
    before = dash.config
    _apply(dash, with_uploaded_path(dash.config, file.name, file.read_bytes()))
    try:
        assert dash.solution.scenario.edges is not None
        dash.time.value = 0.0
        image = _lines_only(page, dash, f"views_{source}", framed=True)
        _assert_every_colour(image, dash, 1500, source)
        _assert_framed(image)
        page.get_by_role("tab", name="Results", exact=True).click()  # the Playback folder's tab
        page.get_by_role("button", name="Frame path").click()
        time.sleep(1.0)
        _assert_framed(screenshot(page, f"views_{source}_framed"))
    finally:
        _apply(dash, before)


def test_a_dense_figure_eight_shows_every_line(views_page):
    dash, page, _ = views_page
    before = dash.config
    _apply(dash, dash.config.replace({"path.shape": "figure_eight", "path.waypoints": 5000}))
    try:
        dash.time.value = 0.0
        image = _lines_only(page, dash, "views_figure_eight_5000", framed=True)
        _assert_every_colour(image, dash, 1500, "figure eight, 5000 waypoints")
        _assert_framed(image)
    finally:
        _apply(dash, before)


def test_zoomed_in_on_a_km_size_track_the_lines_stay_between_its_edges(views_page, tmp_path):
    from app.session import with_uploaded_path

    dash, page, _ = views_page
    file = tmp_path / "loop_4km.csv"
    _loop_csv(file)
    before = dash.config
    _apply(dash, with_uploaded_path(dash.config, file.name, file.read_bytes()))
    try:
        dash.time.value = 0.0
        framed = dash.scene._distance
        left_end = dash.solution.scenario.problem.r[:, 0].min()  # the track runs along y there (up the screen)
        client = next(iter(dash.server.get_clients().values()))
        look_at = np.array([*dash.scene.to_scene([left_end, 0.0]), 0.0])
        sent = [0.0]

        def zoomed() -> bool:  # the zoom sent again every 5 s: the page may still be framing the new path (busy)
            if dash.scene._distance < framed / 5:
                return True
            if time.monotonic() - sent[0] > 5.0:
                with client.atomic():
                    position = look_at + 120.0 * np.array([0.0, -np.cos(np.deg2rad(58)), np.sin(np.deg2rad(58))])
                    client.camera.position, client.camera.look_at = position, look_at
                sent[0] = time.monotonic()
            return False

        wait_until(zoomed, timeout=60, message="the heights to follow the zoom")
        image = _lines_only(page, dash, "views_loop_4km_zoomed")
        lines = np.zeros(image.shape[:2], bool)[:, VIEW]
        for c in CONTROLLERS:
            lines |= color_pixels(image, c.color)
        view = image[:, VIEW].astype(int)
        edges = (view.max(axis=-1) < 100) & (view.max(axis=-1) - view.min(axis=-1) < 20)  # the dark edge lines
        rows = [r for r in range(80, HEIGHT) if lines[r].any()]  # below the tabs
        between = [
            r
            for r in rows
            if edges[r].any()
            and edges[r].nonzero()[0].min() < lines[r].nonzero()[0].min()
            and lines[r].nonzero()[0].max() < edges[r].nonzero()[0].max()
        ]
        print(f"zoomed in: {len(rows)} rows with lines, {len(between)} of them between the track edges")
        assert len(rows) > 300 and len(between) > 0.8 * len(rows)
    finally:
        _apply(dash, before)


def test_a_track_in_utm_coordinates_looks_as_it_does_at_the_origin(views_page, tmp_path):
    """Trial: a track given in UTM coordinates (northing 5.3e6 m) was drawn in the browser's float32,
    whose steps there are 0.5 m: the bell's lines were a staircase and the robots jumped. The scene is
    now drawn about the path's centre: the same track at the origin and at (691000, 5334000) m gives
    the same picture, while the solve and the numbers shown stay in the file's coordinates."""
    from app.session import with_uploaded_path

    dash, page, _ = views_page
    before = dash.config
    bell = dash.solution.scenario.waypoints
    images, solutions = [], []
    try:
        for name, offset in (("views_bell_at_origin", (0.0, 0.0)), ("views_bell_at_utm", (691000.0, 5334000.0))):
            file = tmp_path / f"{name}.csv"
            file.write_text("x,y\n" + "\n".join(f"{x:.6f},{y:.6f}" for x, y in bell + offset))
            _apply(dash, with_uploaded_path(dash.config, file.name, file.read_bytes()))
            dash.time.value = 0.0
            wait_until(lambda: dash.worker.idle() and not dash.solution.preview, message="the config's solve")
            images.append(_lines_only(page, dash, name).astype(int))
            solutions.append(dash.solution)
        far = solutions[1].ilqr.states[:, :2]
        np.testing.assert_allclose(far, solutions[0].ilqr.states[:, :2] + (691000.0, 5334000.0), atol=1e-6)
        assert np.abs(dash.scene.rollouts["ilqr"].points[..., :2]).max() < 20.0, "drawn about the path's centre"
        changed = (np.abs(images[0] - images[1]).max(axis=-1) > 60)[:, VIEW]
        print(f"pixels that differ between the two views: {changed.sum()} of {changed.size}")
        assert changed.sum() < 0.002 * changed.size
    finally:
        _apply(dash, before)


def test_every_line_is_drawn_whole_where_the_lines_coincide(views_page):
    """Trial: the grey reference looked dashed where it lies over the orange iLQR line: the waypoint
    dots, wider than the 2 px line, were drawn over it and cut it into beads. Now they lie under the
    rollouts: with the robots hidden, showing them changes almost no pixel along the iLQR line, and
    showing the LQR line takes no pixel from the reference either. The LQR line's round caps still tick
    the orange line itself where it recedes from the camera (printed, not asserted): lifting each
    rollout by the half-width of the one below removes them but hides the pinned band and the upper
    half of the nested borders (parallax)."""
    from app.controllers import BY_KEY, REFERENCE_COLOR

    dash, page, _ = views_page
    scene = dash.scene

    def shot(name: str | None = None) -> np.ndarray:
        return screenshot(page, name)[:, VIEW].astype(int)

    def changed(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.abs(a - b).max(axis=2) > 24

    def show(*names: str) -> None:
        for name in ("waypoints", "reference", "lqr", "ilqr"):
            handle = getattr(scene, name) if name in ("waypoints", "reference") else scene.rollouts[name]
            handle.visible = name in names

    for robot in scene.robots.values():
        robot.visible = False
    try:
        show("waypoints", "reference", "lqr", "ilqr")
        every = shot("views_lines_whole")
        show("reference", "lqr", "ilqr")
        no_dots = shot()
        show("reference", "ilqr")
        no_lqr = shot()
        show("lqr", "ilqr")
        rollouts = shot()
        show("ilqr")
        ilqr_alone = shot()
    finally:
        show("waypoints", "reference", *dash.solution.controllers())
        dash._render_views()
        for key in dash.solution.controllers():
            scene.robots[key].visible = True
    orange = np.abs(ilqr_alone - np.array(BY_KEY["ilqr"].color)).max(axis=2) < 40
    along = np.zeros_like(orange)  # within 4 px (vertically) of the orange line
    for shift in range(-4, 5):
        along |= np.roll(orange, shift, axis=0)
    def grey(image: np.ndarray) -> np.ndarray:
        return (np.abs(image - np.array(REFERENCE_COLOR)).max(axis=2) < 18) & along

    line, line_without_lqr = grey(no_dots), grey(no_lqr)
    by_dots = changed(every, no_dots) & along
    by_lqr = changed(rollouts, ilqr_alone) & orange
    print(
        f"reference px along the iLQR line {line.sum()} ({line_without_lqr.sum()} without the LQR line), changed "
        f"by the dots {by_dots.sum()}; orange px {orange.sum()}, changed by the LQR line {by_lqr.sum()}"
    )
    assert line.sum() >= 300, "the reference line shows over the iLQR line"
    # before: 337 of 594; now 14-79 (depending on the zoom), where the closed loops leave the reference
    assert by_dots.sum() <= 0.2 * line.sum()
    assert line.sum() >= 0.97 * line_without_lqr.sum(), "the LQR line's caps come through the reference"


def test_the_drawing_stack_is_ordered_and_stays_within_a_few_px_of_the_ground():
    from app.scene import DEPTH_MARGIN, LEVELS, PITCH, depth_per_px, line_px

    order = ["edges", "iterates", "baseline", "waypoints", *(c.key for c in CONTROLLERS), "reference"]
    assert all(LEVELS[a] < LEVELS[b] for a, b in zip(order[:-1], order[1:], strict=True)), LEVELS
    for i in range(1, len(CONTROLLERS)):  # each narrower line is raised by its half-width difference
        step = LEVELS[CONTROLLERS[i].key] - LEVELS[CONTROLLERS[i - 1].key]
        assert step == pytest.approx((line_px(i - 1) - line_px(i)) / 2)
    fov = np.deg2rad(75.0)
    for distance in (10.0, 3000.0):
        top = DEPTH_MARGIN * max(LEVELS.values()) * depth_per_px(distance, fov)
        # the top of the stack seen from `distance`: its shift on a 900 px canvas, px
        shift = top * np.cos(PITCH) / distance * (HEIGHT / 2) / np.tan(fov / 2)
        assert 0 < shift < 6, (distance, shift)
