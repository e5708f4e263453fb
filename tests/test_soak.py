"""Soak: two real browser clients move sliders at random for 60 s while a third keeps reloading.

Afterwards the server is alive, the shown solution belongs to the server's config, every client
shows the server's values, nothing was logged as an error and the server's memory grew by less
than 50 MB. It checks consistency and errors, never a rate (the machine may be busy). Runs in CI; locally opt in with
TRACKTUNE_SOAK=1 (TRACKTUNE_SOAK_SECONDS shortens it).
"""

import gc
import logging
import os
import random
import tempfile
import time

import pytest

from conftest import wait_until
from test_browser import CHROMIUM, CHROMIUM_ARGS, number_box

SECONDS = float(os.environ.get("TRACKTUNE_SOAK_SECONDS", "60"))
KEYS = ["cost.Q.x", "cost.Q.y", "cost.Q.theta", "cost.R.v", "cost.R.omega", "cost.Qf.x", "cost.Qf.theta"]

pytestmark = pytest.mark.skipif(
    not (os.environ.get("CI") or os.environ.get("TRACKTUNE_SOAK")), reason="opt-in locally: TRACKTUNE_SOAK=1"
)


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def test_two_clients_move_sliders_while_a_third_reloads(caplog, capfd):
    if not os.path.exists(CHROMIUM):
        pytest.fail("Debian's chromium is not installed (apt-get install -y chromium)")
    import viser
    from playwright.sync_api import sync_playwright

    from app.dashboard import Dashboard

    caplog.set_level(logging.WARNING)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    dash = Dashboard(server)
    assert dash.wait_idle(60)
    url = f"http://127.0.0.1:{server.get_port()}"
    rng = random.Random(1234)
    moves = reloads = 0
    with sync_playwright() as pw, tempfile.TemporaryDirectory() as profile:
        context = pw.chromium.launch_persistent_context(
            profile, executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS, viewport={"width": 640, "height": 400}
        )
        pages = [context.new_page() for _ in range(3)]
        for page in pages:
            page.goto(url)
            page.wait_for_function("() => !document.body.innerText.includes('Connecting')", timeout=60_000)
        wait_until(lambda: len(server.get_clients()) == 3, message="three clients")
        gc.collect()
        memory_before = rss_mb()
        deadline = time.monotonic() + SECONDS
        next_reload = time.monotonic() + 4.0
        while time.monotonic() < deadline:
            page = pages[rng.randrange(2)]
            control = dash.controls[rng.choice(KEYS)]
            thumb = page.locator(f'[id="{control.log_slider._impl.uuid}"] [role="slider"]')
            thumb.focus(timeout=10_000)
            key = rng.choice(["ArrowRight", "ArrowLeft"])
            for _ in range(rng.randint(1, 6)):
                page.keyboard.press(key)
            moves += 1
            if time.monotonic() > next_reload:
                pages[2].reload()
                reloads += 1
                next_reload = time.monotonic() + 4.0
        pages[2].reload()
        for page in pages:
            page.wait_for_function("() => !document.body.innerText.includes('Connecting')", timeout=60_000)
        # settle: the last slider messages arrive, the worker finishes, every client catches up
        wait_until(
            lambda: dash.worker.idle() and dash.solution.scenario.config == dash.config,
            timeout=120,
            message="the last change to be solved",
        )
        wait_until(lambda: len(server.get_clients()) == 3, message="all three clients connected to a live server")

        def clients_agree() -> bool:
            for page in pages:
                for key in KEYS:
                    if float(number_box(page, dash.controls[key]).input_value()) != pytest.approx(
                        dash.config[key], rel=1e-3
                    ):
                        return False
            return True

        wait_until(clients_agree, timeout=60, interval=0.5, message="every client to show the server's values")
        context.close()
    gc.collect()
    growth = rss_mb() - memory_before
    dash.close()
    server.stop()
    print(f"soak: {moves} slider moves, {reloads} reloads, {dash.worker.started} solves, RSS growth {growth:.1f} MB")
    assert moves > 0 and reloads > 0
    assert dash.solution.scenario.config == dash.config
    assert growth < 50.0, f"server memory grew by {growth:.1f} MB"
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR], [r.getMessage() for r in caplog.records]
    assert "Traceback" not in capfd.readouterr().err
