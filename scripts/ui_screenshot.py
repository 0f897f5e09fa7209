"""Screenshot of the live view (``GET /ui``) while ``tactile-rig`` streams: ``docs/figures/live_view.png``.

Starts nothing but the rig and the browser: point it at a running ``tactile-serve`` (its sim_tip_* sensors).

    tactile-serve &                                  # the shipped models, sim_tip_0 ... sim_tip_4
    python scripts/ui_screenshot.py [--url http://127.0.0.1:8000] [--out docs/figures/live_view.png]

The browser is Debian's headless Chromium under its chromedriver (``apt-get install chromium chromium-driver``),
driven by selenium; the same setup as tests/system/test_ui_browser.py (``browser()`` below, which it imports).
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"


def missing_browser() -> str | None:
    """Why the browser cannot run here, or None."""
    chromium = shutil.which("chromium") or (CHROMIUM if Path(CHROMIUM).exists() else None)
    driver = shutil.which("chromedriver") or (CHROMEDRIVER if Path(CHROMEDRIVER).exists() else None)
    if chromium is None or driver is None:
        return "Debian's chromium and chromium-driver are not installed (apt-get install chromium chromium-driver)"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (pip install -e '.[test]')"
    return None


@contextmanager
def browser(width: int = 1440, height: int = 900):
    """Headless Chromium under chromedriver; one window of ``width`` x ``height`` CSS pixels."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium") or CHROMIUM
    for arg in (
        "--headless=new",
        "--no-sandbox",  # root in a container has no user namespace for the sandbox
        "--disable-dev-shm-usage",
        "--disable-gpu",
        "--disable-extensions",
        "--no-first-run",
        f"--window-size={width},{height}",
    ):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(shutil.which("chromedriver") or CHROMEDRIVER), options=options)
    try:
        yield driver
    finally:
        driver.quit()


def rig(url: str, seconds: float, rate: float = 60.0, sensors: str = "", frames_per_loop: int = 60) -> subprocess.Popen:
    """``tactile-rig`` streaming the server's sim_tip_* fingertips (or ``sensors``) in the background."""
    exe = Path(sys.executable).with_name("tactile-rig")
    cmd = [str(exe), "--url", url, "--rate", str(rate), "--seconds", str(seconds), "--no-live"]
    cmd += ["--frames-per-loop", str(frames_per_loop)]
    if sensors:
        cmd += ["--sensors", sensors]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--url", default="http://127.0.0.1:8000", help="a running tactile-serve")
    p.add_argument("--out", type=Path, default=Path("docs/figures/live_view.png"))
    p.add_argument("--rate", type=float, default=60.0, help="frames per second per fingertip")
    p.add_argument("--settle", type=float, default=12.0, help="seconds of streaming before the screenshot")
    p.add_argument("--width", type=int, default=1440)
    p.add_argument("--height", type=int, default=1000)
    p.add_argument("--models-out", type=Path, default=None, help="also a screenshot of the models page")
    args = p.parse_args()
    why = missing_browser()
    if why:
        raise SystemExit(f"ui_screenshot: {why}")
    proc = rig(args.url, args.settle + 20, args.rate)
    try:
        with browser(args.width, args.height) as driver:
            driver.get(args.url.rstrip("/") + "/ui")
            time.sleep(args.settle)
            if proc.poll() not in (None, 0):
                raise SystemExit(f"ui_screenshot: tactile-rig failed: {proc.stderr.read().decode()[-2000:]}")
            args.out.parent.mkdir(parents=True, exist_ok=True)
            driver.save_screenshot(str(args.out))
            print(f"wrote {args.out} ({args.out.stat().st_size // 1024} KB)")
            if args.models_out is not None:
                driver.find_element("css selector", "nav button[data-tab=store]").click()
                time.sleep(2.5)
                driver.save_screenshot(str(args.models_out))
                print(f"wrote {args.models_out}")
    finally:
        proc.terminate()
        proc.wait(10)


if __name__ == "__main__":
    main()
