"""First edit after a fresh load: slider key press in Chromium -> new results in the page.

Each run starts a fresh `tracktune serve` process (as a user does, kernel preload included),
loads the page in headless Chromium, waits for the first result, then presses ArrowRight on
the slider labelled `--label` and times until the page shows a new "Solved" result; then a
second press on the same slider (a later edit) for comparison. Prints one row per run and the
medians. Needs Debian's chromium and playwright (the `test` extra).

    python benchmarks/first_edit.py --runs 5 --label "start offset x [m]" --tab Path
    (main before issue 11: --label "dx [m]")
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


COST_ROW = "() => (document.body.innerText.match(/cost J[^\\n]*/) || [''])[0]"


def results_text(page) -> str:
    """The results table's cost row: it changes when the new result is on the page."""
    return page.evaluate(COST_ROW)


def one_run(label: str, width: int, height: int, tab: str | None) -> tuple[float, float]:
    from playwright.sync_api import sync_playwright

    server = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--port", "0"], stdout=subprocess.PIPE, text=True
    )
    try:
        url = None
        while url is None:
            line = server.stdout.readline()
            if not line:
                raise RuntimeError("the server exited")
            found = re.search(r"tracktune dashboard: (http://\S+)", line)
            url = found.group(1) if found else None
        with sync_playwright() as pw, tempfile.TemporaryDirectory() as profile:
            context = pw.chromium.launch_persistent_context(
                profile, executable_path="/usr/bin/chromium", headless=True, args=CHROMIUM_ARGS,
                viewport={"width": width, "height": height},
            )
            page = context.new_page()
            page.goto(url)
            page.wait_for_function("() => document.body.innerText.includes('Solved')", timeout=120_000)
            if tab:
                page.get_by_role("tab", name=tab, exact=True).click()
            target = page.locator("label", has_text=label).first.get_attribute("for")
            thumb = page.locator(f'[id="{target}"] [role="slider"]')
            times = []
            for _ in range(2):
                before = results_text(page)
                thumb.focus()
                start = time.perf_counter()
                page.keyboard.press("ArrowRight")
                page.wait_for_function(
                    "b => ((document.body.innerText.match(/cost J[^\\n]*/) || [''])[0]) !== b",
                    arg=before, timeout=120_000, polling=10,
                )
                times.append(time.perf_counter() - start)
                time.sleep(1.0)
            context.close()
        return times[0], times[1]
    finally:
        server.terminate()
        server.wait(20)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--label", default="dx [m]", help="label of a linear slider to press ArrowRight on")
    parser.add_argument("--size", default="1440x900")
    parser.add_argument("--tab", default=None, help="panel tab to open first (this branch: Path)")
    args = parser.parse_args()
    width, height = map(int, args.size.split("x"))
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    firsts, seconds = [], []
    for i in range(args.runs):
        first, second = one_run(args.label, width, height, args.tab)
        firsts.append(first)
        seconds.append(second)
        print(f"run {i + 1}: first edit {1e3 * first:.0f} ms, second edit {1e3 * second:.0f} ms", flush=True)
    first, second = statistics.median(firsts), statistics.median(seconds)
    print(f"median of {args.runs}: first edit {1e3 * first:.0f} ms, second edit {1e3 * second:.0f} ms "
          f"(first / second: {first / second:.2f})")


if __name__ == "__main__":
    main()
