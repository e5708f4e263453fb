"""The dashboard in a real headless Chromium (Debian's package, driven by Playwright).

In CI (CI=true) a missing chromium fails these tests instead of skipping them.
"""

import os
import re
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

from app.config import parse_yaml

from conftest import wait_until

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARTIFACTS = Path(__file__).parent / "artifacts"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


@pytest.fixture(scope="module")
def browser_page():
    if not os.path.exists(CHROMIUM):
        message = "Debian's chromium is not installed (apt-get install -y chromium)"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    import viser
    from playwright.sync_api import sync_playwright

    from app.dashboard import Dashboard

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    dash = Dashboard(server)
    assert dash.wait_idle(60)
    with sync_playwright() as pw, tempfile.TemporaryDirectory() as profile:
        context = pw.chromium.launch_persistent_context(
            profile,
            executable_path=CHROMIUM,
            headless=True,
            args=CHROMIUM_ARGS,
            viewport={"width": 1440, "height": 900},
            accept_downloads=True,
        )
        page = context.new_page()
        page.goto(f"http://127.0.0.1:{server.get_port()}")
        page.wait_for_function("() => !document.body.innerText.includes('Connecting')", timeout=60_000)
        wait_until(lambda: len(server.get_clients()) == 1, message="the browser to connect")
        yield dash, page
        context.close()
    dash.close()
    server.stop()


def number_box(page, control):
    """The box a setting is typed into (a text box, or the number box beside a slider)."""
    row = page.locator(f'label[for="{control.uuid}"]').locator("xpath=ancestor::div[.//input[not(@type='hidden')]][1]")
    return row.locator("input:not([type=hidden])").first


def open_tab(page, control):
    from app.panel import TABS

    tab = next((name for name, folders in TABS.items() if control.display.folder in folders), "More")
    page.get_by_role("tab", name=tab, exact=True).click()


def type_into(page, control, text, how="type"):
    open_tab(page, control)
    box = number_box(page, control)
    enter(page, box, text, how)
    return box


def enter(page, box, text: str, how: str = "type") -> None:
    """Type (90 ms between keys, as a person does) or fill `text` into `box` and press Enter."""
    box.click()
    if how == "fill":
        box.fill(text)
    else:
        page.keyboard.press("Control+A")
        page.keyboard.type(text, delay=90)
    page.keyboard.press("Enter")


def close_toasts(page):
    script = "() => document.querySelectorAll('.mantine-Notification-closeButton').forEach(b => b.click())"
    page.evaluate(script)
    wait_until(
        lambda: page.evaluate(script) is None and page.locator(".mantine-Notification-root").count() == 0,
        timeout=15,
        message="the notifications to close",
    )


def test_history_buttons_follow_the_history_and_a_drag_is_one_undo_step(browser_page):
    """Trial: Undo, Redo, Unpin looked active at the first load; one drag became ~20 undo steps."""
    dash, page = browser_page
    undo, redo, unpin = (page.get_by_role("button", name=n, exact=True) for n in ("Undo", "Redo", "Unpin"))
    if not dash.state.undo_stack and not dash.state.redo_stack:  # the first load (the module's first test)
        wait_until(lambda: undo.is_disabled() and redo.is_disabled() and unpin.is_disabled(), message="disabled")
    start, revision, steps = dash.config, dash.state.revision, len(dash.state.undo_stack)
    page.get_by_role("tab", name="Tune", exact=True).click()
    thumb = page.locator(f'[id="{dash.controls["cost.R.omega"].log_slider._impl.uuid}"] [role="slider"]')
    thumb.focus()
    for _ in range(5):  # one drag: five moves, each sent on its own (the page sends one per ~50 ms)
        page.keyboard.down("ArrowRight")
        page.wait_for_timeout(150)
        page.keyboard.up("ArrowRight")
    wait_until(lambda: dash.config["cost.R.omega"] == pytest.approx(10**-0.95, rel=1e-3), message="the drag")
    assert dash.state.revision - revision >= 3, "the drag arrived as several changes"
    assert len(dash.state.undo_stack) == steps + 1
    wait_until(lambda: undo.is_enabled() and redo.is_disabled(), message="Undo enabled after the drag")
    undo.click()
    wait_until(lambda: dash.config == start, message="one Undo to before the drag")
    wait_until(lambda: redo.is_enabled(), message="Redo enabled after the undo")
    assert unpin.is_disabled() == (dash.state.baseline is None)
    assert dash.wait_idle(60)


def test_moving_a_q_slider_in_the_browser_resolves_and_redraws(browser_page):
    dash, page = browser_page
    published, before = dash.published, dash.scene.rollouts["lqr"].points.copy()
    control = dash.controls["cost.Q.y"]
    thumb = page.locator(f'[id="{control.log_slider._impl.uuid}"] [role="slider"]')
    thumb.focus()
    for _ in range(30):
        page.keyboard.press("ArrowRight")
    q_y = float(f"{10**1.3:.4g}")  # 30 steps of 0.01 decades from 10
    wait_until(lambda: dash.config["cost.Q.y"] == q_y, message="the final slider value on the server")
    wait_until(
        lambda: dash.solution.scenario.config["cost.Q.y"] == q_y and dash.worker.idle(),
        message="the re-solve with the final value",
    )
    assert dash.published > published
    assert dash.solution.scenario.problem.Q[1, 1] == q_y
    assert not np.allclose(before, dash.scene.rollouts["lqr"].points), "the LQR line moved"
    wait_until(
        lambda: float(number_box(page, control).input_value()) == pytest.approx(q_y),
        message="the weight's box (the weight itself, not its exponent) to follow in the browser",
    )


def test_export_yaml_downloads_the_config(browser_page):
    dash, page = browser_page
    page.get_by_role("tab", name="File", exact=True).click()
    with page.expect_download() as download_info:
        page.get_by_role("button", name="Export YAML").click()
    download = download_info.value
    text = Path(download.path()).read_text()
    assert download.suggested_filename == "tracktune.yaml"
    assert parse_yaml(text) == dash.config
    assert "results:" in text


def test_uploading_a_tuned_yaml_moves_the_sliders(browser_page, tmp_path):
    dash, page = browser_page
    tuned = tmp_path / "tuned *v2* <img src=x>.yaml"  # a name that markdown would read: shown as it is
    tuned.write_text("cost:\n  Q: {x: 42}\n  R: {omega: 0.5}\nilqr: {ddp: true}\n")
    published = dash.published
    upload(page, "File", "Load YAML", tuned)
    wait_until(lambda: dash.config["cost.Q.x"] == 42.0, message="the upload to apply")
    page.get_by_text("loaded tuned *v2* <img src=x>.yaml").first.wait_for(timeout=30_000)
    wait_until(lambda: dash.published > published and dash.worker.idle(), message="the re-solve")
    assert dash.solution.scenario.config["cost.R.omega"] == 0.5 and dash.solution.ilqr.stats.ilqr.ddp
    assert dash.config["cost.Q.y"] == 10.0, "a loaded file replaces the whole config"
    page.get_by_role("tab", name="Tune", exact=True).click()
    wait_until(
        lambda: number_box(page, dash.controls["cost.Q.x"]).input_value() == "42", message="the Q.x box to show 42"
    )
    wait_until(
        lambda: number_box(page, dash.controls["cost.R.omega"]).input_value() == "0.5",
        message="the R.omega box to show 0.5",
    )


def test_uploading_a_broken_yaml_shows_the_error_and_changes_nothing(browser_page, tmp_path):
    dash, page = browser_page
    config, solution = dash.config, dash.solution
    broken = tmp_path / "broken.yaml"
    broken.write_text("cost:\n  R: {v: -3}\n  Q: {xx: 1}\n")
    upload(page, "File", "Load YAML", broken)
    page.get_by_text(re.compile(r"Not applied\.")).first.wait_for(timeout=30_000)
    text = page.inner_text("body")
    assert "cost.R.v" in text and "[0.0001, 1000]" in text and "did you mean 'cost.Q.x'" in text
    assert dash.config == config and dash.solution is solution


def test_screenshot_of_the_dashboard(browser_page):
    dash, page = browser_page
    close_toasts(page)  # e.g. viser's software-WebGL notice; they animate, so click from JS
    page.get_by_role("tab", name="Tune", exact=True).click()
    page.evaluate("() => document.querySelectorAll('*').forEach(e => { if (e.scrollTop > 0) e.scrollTop = 0; })")
    page.get_by_text("RMS position error").first.wait_for()
    ARTIFACTS.mkdir(exist_ok=True)
    for width, height in ((1440, 900), (1920, 1080)):
        page.set_viewport_size({"width": width, "height": height})
        page.wait_for_timeout(1500)  # a redraw at the new size (software WebGL)
        path = ARTIFACTS / f"dashboard-{width}x{height}.png"
        page.screenshot(path=str(path))
        assert path.stat().st_size > 20_000
    page.set_viewport_size({"width": 1440, "height": 900})


TYPED = [  # key, text, how it is entered
    ("cost.Q.x", "200", "type"),
    ("cost.Qf.theta", "33.5", "fill"),
    ("cost.R.v", "0.05", "type"),  # minimum 1e-4: its prefix 0 is out of range
    ("cost.R.omega", "0.25", "fill"),
    ("ilqr.tolerance", "1e-8", "type"),
    ("ilqr.gradient_tolerance", "2.5e-7", "fill"),
    ("dt", "0.05", "type"),
    ("ilqr.max_iterations", "150", "type"),
    ("plant.seed", "7", "fill"),
]


def upload(page, tab: str, button: str, file) -> None:
    page.get_by_role("tab", name=tab, exact=True).click()
    with page.expect_file_chooser() as chooser:
        page.get_by_role("button", name=button).click()
    chooser.value.set_files(str(file))


def export(page) -> str:
    page.get_by_role("tab", name="File", exact=True).click()
    with page.expect_download() as download_info:
        page.get_by_role("button", name="Export YAML").click()
    return Path(download_info.value.path()).read_text()


def test_typed_values_are_applied_exactly_as_typed(browser_page):
    dash, page = browser_page
    for key, text, how in TYPED:
        revision = dash.state.revision
        type_into(page, dash.controls[key], text, how)
        wait_until(lambda: dash.config[key] == float(text), message=f"{key} = {text} on the server")
        page.wait_for_timeout(300)
        assert dash.state.revision == revision + 1, f"{key}: applied once, not once per keystroke"
        assert float(dash.controls[key].main.value) == float(text), "the server's control (other browsers) shows it"
    assert dash.wait_idle(60)
    config = parse_yaml(export(page))
    for key, text, _ in TYPED:
        assert config[key] == float(text), key
    assert dash.solution.scenario.config == dash.config
    dash._apply_config(parse_yaml("{}"), "reset")
    assert dash.wait_idle(60)


def test_no_two_visible_controls_in_a_folder_share_a_label(browser_page):
    dash, page = browser_page
    for tab in ("Tune", "Path", "Plant", "File"):
        page.get_by_role("tab", name=tab, exact=True).click()
        page.wait_for_timeout(300)
        duplicates = page.evaluate(
            """() => {
              const seen = new Map(), dup = [];
              for (const l of document.querySelectorAll('label[for]')) {
                if (!l.offsetParent || !l.innerText.trim()) continue;
                const folder = l.closest('.mantine-Paper-root') || document.body;
                const labels = seen.get(folder) || new Set();
                if (labels.has(l.innerText.trim())) dup.push(l.innerText.trim());
                labels.add(l.innerText.trim());
                seen.set(folder, labels);
              }
              return dup;
            }"""
        )
        assert duplicates == [], (tab, duplicates)


def test_an_invalid_value_deep_in_the_panel_is_explained_in_view(browser_page):
    dash, page = browser_page
    control = dash.controls["cost.R.omega"]  # the last row of the Tune tab
    before = dash.config
    box = type_into(page, control, "0.00001")
    wait_until(lambda: control.message.visible, message="the refusal at the control")
    message = page.get_by_text("not applied:").first
    message.wait_for()
    box_bounds, bounds = box.bounding_box(), message.bounding_box()
    status = page.get_by_text(re.compile(r"Not applied\.")).first.bounding_box()
    for b in (box_bounds, status):  # the status sits in the results panel, always in view
        assert 0 <= b["y"] and b["y"] + b["height"] <= 900 and 0 <= b["x"] and b["x"] + b["width"] <= 1440, b
    assert 0 < bounds["y"] - box_bounds["y"] < 80, "the reason sits right under the box"
    message.scroll_into_view_if_needed()
    assert box.input_value() == "0.00001", "the box keeps what was typed"
    assert dash.config == before
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "refused-value.png"))
    page.keyboard.press("Tab")  # leave the box: the last good value comes back
    wait_until(lambda: box.input_value() == "0.1", message="the box to show the last good value")


def test_uploading_a_path_csv_moves_the_reference_and_exports_self_contained(browser_page, tmp_path):
    import viser

    from app.dashboard import Dashboard

    dash, page = browser_page
    csv = tmp_path / "my-track.csv"
    csv.write_text("x,y\n0,0\n1,0.5\n2,1.5\n3,1.5\n4,0.5\n5,0\n")
    upload(page, "Path", "Upload path", csv)
    wait_until(lambda: dash.config["path.shape"] == "file", message="the uploaded path")
    assert dash.wait_idle(60)
    waypoints = dash.solution.scenario.waypoints
    np.testing.assert_allclose(waypoints[[0, -1]], [[0, 0], [5, 0]], atol=1e-9)
    np.testing.assert_allclose(dash.scene.waypoints.points[:, :2] + dash.scene.origin, waypoints, atol=1e-5)
    text = export(page)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    fresh = Dashboard(server, parse_yaml(text), base_dir=tmp_path / "elsewhere")
    try:
        assert fresh.wait_idle(60)
        np.testing.assert_array_equal(fresh.solution.scenario.waypoints, waypoints)
    finally:
        fresh.close()
        server.stop()
    dash._apply_config(parse_yaml("{}"), "reset")
    assert dash.wait_idle(60)


def test_pin_change_shows_the_delta_and_undo_restores(browser_page):
    dash, page = browser_page
    page.get_by_role("button", name="Pin baseline").click()
    wait_until(lambda: dash.state.baseline is not None, message="the pin")
    type_into(page, dash.controls["cost.Q.x"], "80")
    wait_until(lambda: dash.solution.scenario.config["cost.Q.x"] == 80.0 and dash.worker.idle(), message="re-solve")
    page.get_by_text("iLQR vs pin").first.wait_for()
    now = dash.solution.ilqr.metrics["rms_position_error"]
    pinned = dash.state.baseline.ilqr.metrics["rms_position_error"]
    assert now != pinned
    page.get_by_text(f"{100 * (now - pinned) / pinned:+.1f}%").first.wait_for()  # the error's relative change
    # other weights: J is not compared against the pin, and the table says so
    page.get_by_text("the J rows are not compared").first.wait_for()
    page.get_by_role("button", name="Undo").click()  # leaving the box after Enter must not commit 80 again
    wait_until(lambda: dash.config["cost.Q.x"] == 10.0, message="undo")
    assert dash.wait_idle(60) and dash.jobs.wait_idle(5)
    page.wait_for_timeout(1000)  # a late re-commit of the box's text would land here
    assert dash.config["cost.Q.x"] == 10.0, "the blur after Enter re-applied the typed value over the undo"
    wait_until(lambda: number_box(page, dash.controls["cost.Q.x"]).input_value() == "10", message="the box to follow")


def test_arrow_keys_on_a_slider_do_not_move_the_camera(browser_page):
    dash, page = browser_page
    client = next(iter(dash.server.get_clients().values()))
    page.get_by_role("tab", name="Tune", exact=True).click()
    control = dash.controls["cost.Q.theta"]
    position = np.array(client.camera.position)
    thumb = page.locator(f'[id="{control.log_slider._impl.uuid}"] [role="slider"]')
    thumb.focus()
    for _ in range(5):
        page.keyboard.down("ArrowLeft")
        page.wait_for_timeout(150)
        page.keyboard.up("ArrowLeft")
    wait_until(lambda: dash.config["cost.Q.theta"] < 1.0, message="the slider to move")
    page.wait_for_timeout(500)
    np.testing.assert_allclose(client.camera.position, position, atol=1e-9)
    dash._apply_config(parse_yaml("{}"), "reset")
    assert dash.wait_idle(60)


def test_reset_asks_first(browser_page):
    dash, page = browser_page
    type_into(page, dash.controls["cost.Q.y"], "12")
    wait_until(lambda: dash.config["cost.Q.y"] == 12.0, message="the change")
    page.get_by_role("tab", name="File", exact=True).click()
    page.get_by_role("button", name="Reset to defaults…").click()
    page.get_by_text("Reset every setting to its default?").wait_for()
    page.get_by_role("button", name="Cancel", exact=True).click()
    page.get_by_text("Reset every setting to its default?").wait_for(state="detached")
    assert dash.config["cost.Q.y"] == 12.0
    page.get_by_role("button", name="Reset to defaults…").click()
    page.get_by_role("button", name="Reset", exact=True).click()
    wait_until(lambda: dash.config == parse_yaml("{}"), message="the reset")
    assert dash.wait_idle(60)


def test_a_refused_slider_box_keeps_the_text_then_shows_the_last_good_value(browser_page):
    dash, page = browser_page
    control = dash.controls["montecarlo.runs"]  # a slider with its number box, at the bottom of the Plant tab
    box = type_into(page, control, "5000")
    wait_until(lambda: control.message.visible, message="the refusal at the control")
    assert "[2, 1000]" in control.message.content and dash.config["montecarlo.runs"] == 50
    assert box.input_value() == "5000"
    page.keyboard.press("Tab")
    wait_until(lambda: box.input_value() == "50", message="the box to show the last good value")


def test_two_commits_back_to_back_are_both_applied(browser_page):
    """Two boxes committed within a millisecond (e.g. Enter, then a click into the next box)."""
    dash, page = browser_page
    q_y, q_theta = dash.controls["cost.Q.y"], dash.controls["cost.Q.theta"]
    page.evaluate(
        """([channel, a, b]) => {
          const send = (id, text) => window.__viserMutable.sendMessage({type: 'GuiUpdateMessage', uuid: channel,
            updates: {value: JSON.stringify({id, text, how: 'enter', n: Math.random()})}});
          send(a, '13'); send(b, '2.5');
        }""",
        [dash.panel.channel._impl.uuid, q_y.uuid, q_theta.uuid],
    )
    wait_until(lambda: dash.config["cost.Q.y"] == 13.0 and dash.config["cost.Q.theta"] == 2.5, message="both commits")
    dash._apply_config(parse_yaml("{}"), "reset")
    assert dash.wait_idle(60)


def test_typing_survives_updates_from_elsewhere(browser_page):
    """While a box is being typed into, another client's change re-renders the panel: the box
    keeps the partial text and the final commit is what was typed."""
    dash, page = browser_page
    q_x = dash.controls["cost.Q.x"]
    page.get_by_role("tab", name="Tune", exact=True).click()
    box = number_box(page, q_x)
    box.click()
    page.keyboard.press("Control+A")
    page.keyboard.type("12", delay=90)
    dash.controls["cost.Q.y"].commit("15")  # e.g. another browser
    assert dash.wait_idle(60)
    wait_until(lambda: number_box(page, dash.controls["cost.Q.y"]).input_value() == "15", message="the other change")
    assert box.input_value() == "12"
    page.keyboard.type("3", delay=90)
    page.keyboard.press("Enter")
    wait_until(lambda: dash.config["cost.Q.x"] == 123.0, message="the typed value")
    dash._apply_config(parse_yaml("{}"), "reset")
    assert dash.wait_idle(60)


def test_export_controller_downloads_the_gain_schedule_that_runs(browser_page, tmp_path):
    """The File tab's "Export controller": a JSON schedule that replays the shown closed loop's first
    control, and a C header that gcc compiles and that computes the same control."""
    from solvers.policy import load_policy

    dash, page = browser_page
    page.get_by_role("tab", name="File", exact=True).click()
    solution = dash.solution
    x0 = solution.ilqr.states[0]
    for fmt in ("json", "c"):
        dash.policy_format.value = fmt  # what choosing it in the dropdown sets
        with page.expect_download() as download_info:
            page.get_by_role("button", name="Export controller").click()
        download = download_info.value
        target = tmp_path / download.suggested_filename
        download.save_as(target)
        if fmt == "json":
            policy = load_policy(target)
            np.testing.assert_allclose(policy.gains, solution.ilqr.gains, rtol=0, atol=1e-12)
            np.testing.assert_allclose(policy.control(0, x0), solution.ilqr.controls[0], atol=1e-9)
            continue
        if shutil.which("gcc") is None:
            pytest.skip("no C compiler")
        assert target.suffix == ".h"
        driver = tmp_path / "main.c"
        values = ", ".join(repr(float(v)) for v in x0)
        driver.write_text(
            f'#include <stdio.h>\n#include "{target.name}"\n'
            f"int main(void) {{ const double x[] = {{{values}}}; double u[TRACKTUNE_NU];\n"
            '  tracktune_control(0, x, u); for (int i = 0; i < TRACKTUNE_NU; i++) printf("%.17g\\n", u[i]);\n'
            "  return 0; }\n"
        )
        import subprocess

        subprocess.run(
            ["gcc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-o", str(tmp_path / "run"), str(driver)],
            check=True,
            cwd=tmp_path,
        )
        out = subprocess.run([str(tmp_path / "run")], capture_output=True, text=True, check=True).stdout
        np.testing.assert_allclose([float(v) for v in out.split()], solution.ilqr.controls[0], atol=1e-9)
    wait_until(lambda: "Exported" in dash.status.content, message="the status to say what was exported")


def test_auto_tune_tab_runs_and_applies_in_the_browser(browser_page):
    pytest.importorskip("optuna")
    dash, page = browser_page
    start = dash.config  # tuning refuses a noise-free plant: a noisy one for this test, then back
    dash._apply_config(start.replace({"plant.process_noise.x": 0.01, "plant.process_noise.y": 0.01}), "noisy plant")
    assert dash.wait_idle(120)
    page.get_by_role("tab", name="Auto-tune", exact=True).click()
    dash.tune.runs.value, dash.tune.trials.value = 2, 4
    before = dash.config
    page.get_by_role("button", name="Run auto-tune").click()
    wait_until(lambda: "Auto-tune done" in dash.tune.status.content, timeout=300, message="the tuning to finish")
    page.get_by_text("Auto-tune done").first.wait_for()
    page.get_by_text("held-out").first.wait_for()
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "auto-tune.png"))
    tuned = dash.tune.result.best[0]
    page.get_by_role("button", name="Apply tuned weights").click()
    wait_until(lambda: all(dash.config[k] == v for k, v in tuned.params.items()), message="the tuned weights")
    if dash.config != before:  # the best trial may be the starting weights (trial 0): then nothing to undo
        page.get_by_role("button", name="Undo").click()
        wait_until(lambda: dash.config == before, message="undo of the applied tuning")
    dash._apply_config(start, "back to the start")
    assert dash.wait_idle(120)


CHARTS_FINITE_JS = """() => Object.values(window.__viserTestpoints?.uplots || {}).map(t => t.chart).map(c =>
  c.data.every(a => Array.from(a).every(Number.isFinite)) &&
  Object.values(c.scales).every(s => Number.isFinite(s.min) && Number.isFinite(s.max)))"""


def test_play_from_the_plots_tab_moves_the_time_and_the_charts_stay_drawn(browser_page):
    dash, page = browser_page
    page.get_by_role("tab", name="Plots", exact=True).click()
    dash.time.value = 0.0
    page.get_by_role("button", name="Play", exact=True).click()
    wait_until(lambda: dash.playing and dash.time.value > 1.0, timeout=60, message="the playback to advance")
    flags = page.evaluate(CHARTS_FINITE_JS)
    assert len(flags) >= 6 and all(flags), flags  # every chart has finite data and scales mid-playback
    page.get_by_role("button", name="Pause", exact=True).click()
    wait_until(lambda: not dash.playing, message="pause")
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "plots-playing.png"))
    page.get_by_role("tab", name="Results", exact=True).click()


def test_save_in_the_browser_stays_in_the_save_folder(browser_page, tmp_path):
    """Issue 17 as a person meets it: a name that leaves the save folder is refused with where
    saving is allowed, nothing is written; a plain name is saved there, the old file kept as .bak."""
    from app.access import FileAccess

    dash, page = browser_page
    save, outside = tmp_path / "save", tmp_path / "outside"
    save.mkdir()
    outside.mkdir()
    dash.access = FileAccess.local(save)
    page.get_by_role("tab", name="Results", exact=True).click()  # the status line's tab
    page.get_by_role("tab", name="File", exact=True).click()
    row = page.locator(f'label[for="{dash.save_path._impl.uuid}"]').locator("xpath=ancestor::div[.//input][1]")
    box = row.locator("input").first
    for name in (str(outside / "x.yaml"), "../x.yaml", "a/b.yaml"):
        box.fill("")
        box.click()
        page.keyboard.type(name, delay=90)
        wait_until(lambda: dash.save_path.value == name, message="the typed name to arrive")
        page.get_by_role("button", name="Save on the server").click()
        wait_until(lambda: "Not saved" in dash.status.content, message="the refusal")
        page.get_by_text("Not saved").first.wait_for()
        assert str(save) in dash.status.content
    assert list(outside.iterdir()) == [] and list(save.iterdir()) == [] and not (tmp_path / "x.yaml").exists()
    box.fill("tuned.yaml")
    wait_until(lambda: dash.save_path.value == "tuned.yaml", message="the name to arrive")
    for _ in range(2):
        page.get_by_role("button", name="Save on the server").click()
        wait_until(lambda: "Saved" in dash.status.content, message="the save")
    wait_until(lambda: (save / "tuned.yaml.bak").is_file(), message="the backup")
    assert parse_yaml((save / "tuned.yaml").read_bytes()) == dash.config


def test_an_uploaded_config_naming_etc_passwd_is_refused_in_the_browser(browser_page, tmp_path):
    dash, page = browser_page
    config, solution = dash.config, dash.solution
    evil = tmp_path / "evil.yaml"
    evil.write_text("path: {shape: file, file: /etc/passwd, waypoints: null}\n")
    page.get_by_role("tab", name="Results", exact=True).click()  # the status line's tab
    upload(page, "File", "Load YAML", evil)
    wait_until(lambda: "only files inside" in dash.status.content, message="the refusal")
    page.get_by_text("only files inside").first.wait_for()
    shown = page.inner_text("body")  # nothing of the file reaches the page
    assert "root:x:" not in shown and "/bin/" not in shown and dash.config == config and dash.solution is solution


# the LQR and iLQR cells of the cost J row of the results table (the first table: the Monte Carlo one has
# cost J rows too), as shown
SHOWN_J_JS = """() => {
  const table = document.querySelector('.tt-table table');
  const row = table && [...table.rows].find(r => r.cells[0].innerText.trim() === 'cost J');
  if (!row) return null;
  const header = [...table.rows[0].cells].map(c => c.innerText.trim());
  return ['LQR', 'iLQR'].map(name => row.cells[header.indexOf(name)].innerText.trim());
}"""


def shown_final_j(page, dash) -> list[str]:
    """The LQR and iLQR J the page shows once the final solve of the current config is on it."""
    from app.metrics import fmt, metric

    wait_until(
        lambda: dash.worker.idle() and dash.solution.scenario.config == dash.config, timeout=60, message="the solve"
    )
    expected = [fmt(metric("cost"), r.cost) for r in (dash.solution.lqr, dash.solution.ilqr)]
    wait_until(lambda: page.evaluate(SHOWN_J_JS) == expected, timeout=30, message=f"the page to show J {expected}")
    return expected


def test_a_setting_moved_away_and_back_shows_the_same_j_as_tracktune_solve(browser_page, tmp_path):
    """Trial: iLQR was warm-started from the plan on screen, so moving a weight away and back showed
    another J (with one iteration allowed: 4.64186 against 4.64187 at first), and another than
    `tracktune solve` for the exported config. Now the shown J is a function of the config alone."""
    import json
    import subprocess

    from app.metrics import fmt, metric

    from conftest import tracktune_command

    dash, page = browser_page
    start = dash.config
    type_into(page, dash.controls["ilqr.max_iterations"], "1")  # where the start shows in J
    wait_until(lambda: dash.config["ilqr.max_iterations"] == 1, message="max iterations = 1")
    first = shown_final_j(page, dash)
    q_x = dash.controls["cost.Q.x"]
    back = format(dash.config["cost.Q.x"], "g")
    for how in ("type", "fill"):  # typed with a 90 ms delay between keys, then filled
        for text in ("12", back):
            type_into(page, q_x, text, how)
            wait_until(lambda: dash.config["cost.Q.x"] == float(text), message=f"Q.x = {text}")
            away = shown_final_j(page, dash)
            assert (away != first) == (text != back), (how, text, away, first)
    thumb = page.locator(f'[id="{q_x.log_slider._impl.uuid}"] [role="slider"]')
    thumb.focus()
    for key in ["ArrowRight"] * 5 + ["ArrowLeft"] * 5:  # the slider itself, away and back
        page.keyboard.press(key)
        page.wait_for_timeout(120)
    wait_until(lambda: dash.config["cost.Q.x"] == float(back), message="Q.x back on the slider")
    assert shown_final_j(page, dash) == first
    config = tmp_path / "exported.yaml"
    config.write_text(export(page))
    out = tmp_path / "solve.json"
    command = tracktune_command("solve", str(config), "--json", str(out), "--quiet")
    proc = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    cli = json.loads(out.read_text())["controllers"]
    assert [fmt(metric("cost"), cli[k]["cost"]) for k in ("lqr", "ilqr")] == first
    assert dash.solution.ilqr.cost == pytest.approx(cli["ilqr"]["cost"], rel=1e-9)
    dash._apply_config(start, "back to the start")
    assert dash.wait_idle(60)
