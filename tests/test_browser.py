"""The dashboard in a real headless Chromium (Debian's package, driven by Playwright).

In CI (CI=true) a missing chromium fails these tests instead of skipping them.
"""

import os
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
            viewport={"width": 1100, "height": 800},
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
    return page.locator(f'[id="{control.main._impl.uuid}"]')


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
        message="the number box to follow in the browser",
    )


def test_export_yaml_downloads_the_config(browser_page):
    dash, page = browser_page
    with page.expect_download() as download_info:
        page.get_by_role("button", name="Export YAML").click()
    download = download_info.value
    text = Path(download.path()).read_text()
    assert download.suggested_filename == "tracktune.yaml"
    assert parse_yaml(text) == dash.config
    assert "results:" in text


def test_uploading_a_tuned_yaml_moves_the_sliders(browser_page, tmp_path):
    dash, page = browser_page
    tuned = tmp_path / "tuned.yaml"
    tuned.write_text("cost:\n  Q: {x: 42}\n  R: {omega: 0.5}\nilqr: {ddp: true}\n")
    published = dash.published
    with page.expect_file_chooser() as chooser:
        page.get_by_role("button", name="Load YAML").click()
    chooser.value.set_files(str(tuned))
    wait_until(lambda: dash.config["cost.Q.x"] == 42.0, message="the upload to apply")
    wait_until(lambda: dash.published > published and dash.worker.idle(), message="the re-solve")
    assert dash.solution.scenario.config["cost.R.omega"] == 0.5 and dash.solution.ilqr.info["ddp"]
    assert dash.config["cost.Q.y"] == 10.0, "a loaded file replaces the whole config"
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
    with page.expect_file_chooser() as chooser:
        page.get_by_role("button", name="Load YAML").click()
    chooser.value.set_files(str(broken))
    page.get_by_text("Not applied").wait_for(timeout=30_000)
    text = page.inner_text("body")
    assert "cost.R.v" in text and "[0.0001, 1000]" in text and "did you mean 'cost.Q.x'" in text
    assert dash.config == config and dash.solution is solution


def test_screenshot_of_the_dashboard(browser_page):
    dash, page = browser_page
    close_toasts = "() => document.querySelectorAll('.mantine-Notification-closeButton').forEach(b => b.click())"
    page.evaluate(close_toasts)  # e.g. viser's software-WebGL notice; they animate, so click from JS
    wait_until(
        lambda: page.evaluate(close_toasts) is None and page.locator(".mantine-Notification-root").count() == 0,
        timeout=15,
        message="the notifications to close",
    )
    page.evaluate("() => document.querySelectorAll('*').forEach(e => { if (e.scrollTop > 0) e.scrollTop = 0; })")
    page.get_by_text("RMS position error").first.wait_for()
    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / "dashboard.png"
    page.screenshot(path=str(path))
    assert path.stat().st_size > 20_000
