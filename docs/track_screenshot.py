"""The dashboard on a published track, photographed in headless Chromium (README's screenshot).

    python docs/track_screenshot.py [--track FILE] [--out docs/track.png] [--set key=value ...]

Needs Debian's chromium (/usr/bin/chromium) and the test extra (Playwright).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TRACK = ROOT.parent / "shared" / "tracks" / "f1tenth_Silverstone_centerline.csv"
SETTINGS = {"path.speed": 1.0, "path.speed_profile": "curvature", "path.smoothing": 0.01}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--track", type=Path, default=TRACK)
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "track.png")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()

    import viser
    from playwright.sync_api import sync_playwright

    from app.cli import parse_assignments
    from app.config import Config
    from app.dashboard import Dashboard

    config = Config({"path.shape": "file", "path.file": str(args.track.resolve()), **SETTINGS})
    config = config.replace(parse_assignments(args.set))
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    dash = Dashboard(server, config)
    try:
        if not dash.wait_idle(300) or dash.solution is None:
            sys.exit(f"no solution: {dash.status.content}")
        with sync_playwright() as pw, tempfile.TemporaryDirectory() as profile:
            context = pw.chromium.launch_persistent_context(
                profile,
                executable_path="/usr/bin/chromium",
                headless=True,
                args=["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run"],
                viewport={"width": 1400, "height": 900},
            )
            page = context.new_page()
            page.goto(f"http://127.0.0.1:{server.get_port()}")
            page.wait_for_function("() => !document.body.innerText.includes('Connecting')", timeout=60_000)
            time.sleep(5.0)  # the scene's first frames
            close = "() => document.querySelectorAll('.mantine-Notification-closeButton').forEach(b => b.click())"
            for _ in range(30):  # notices (viser's software-WebGL one) off the picture: they animate out
                page.evaluate(close)
                if page.locator(".mantine-Notification-root").count() == 0:
                    break
                time.sleep(0.5)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(args.out))
            context.close()
        print(f"{args.out}: {dash.solution.scenario.describe()}")
    finally:
        dash.close()
        server.stop()


if __name__ == "__main__":
    main()
