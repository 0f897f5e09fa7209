"""The live view in a real headless Chromium (Debian's chromium under its chromedriver, driven by selenium): a real
``tactile-serve`` subprocess, ``tactile-rig`` streaming five fingertips to it, and ``GET /ui`` showing five sensor
cards whose numbers change, and the models page listing what the store holds."""

from __future__ import annotations

import importlib.util
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from support import KEY, wait_for

REPO = Path(__file__).resolve().parents[2]
TIPS = [f"sim_tip_{i}" for i in range(5)]


def _screenshot_module():
    """scripts/ui_screenshot.py, whose browser setup this test shares (scripts/ is not a package)."""
    spec = importlib.util.spec_from_file_location("ui_screenshot", REPO / "scripts" / "ui_screenshot.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


shot = _screenshot_module()
pytestmark = pytest.mark.skipif(shot.missing_browser() is not None, reason=str(shot.missing_browser()))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def serve(tmp_path_factory):
    """``tactile-serve`` on a store seeded with the shipped default model alone (the CNN trained on the simulated
    hand, bound to its five fingertips): its answers follow the fingertips' contact, so the numbers move."""
    tmp = tmp_path_factory.mktemp("ui")
    default_dir = REPO / "service" / "default_model"
    sensors = json.loads((default_dir / "sensors.json").read_text())
    assert [s["id"] for s in sensors] == TIPS, sensors
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("TACTILE_")}
    env.update(
        TACTILE_DEFAULT_MODEL_DIR=str(default_dir),
        TACTILE_SHIPPED_MODELS="{}",
        TACTILE_API_KEY=KEY,
        TACTILE_LOG_LEVEL="WARNING",
    )
    log = tmp / "serve.log"
    exe = Path(sys.executable).with_name("tactile-serve")
    cmd = [str(exe), "--host", "127.0.0.1", "--port", str(port), "--store", str(tmp / "store")]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=log.open("ab"))
    url = f"http://127.0.0.1:{port}"
    # Labelled frames of one simulated fingertip, for a calibration job the models page shows (made meanwhile).
    sim = Path(sys.executable).with_name("tactile-sim")
    gen = subprocess.Popen(
        [str(sim), "generate", "--out", str(tmp / "cal"), "--sensors", "1", "--per-sensor", "12", "--seed", "7"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )

    def ready():
        assert proc.poll() is None, log.read_text()[-3000:]
        try:
            return httpx.get(url + "/v2/health/ready", timeout=2).status_code == 200
        except httpx.HTTPError:
            return False

    try:
        wait_for(ready, 60, interval=0.1, what="tactile-serve ready")
        assert gen.wait(60) == 0, gen.stderr.read().decode()[-2000:]
        yield url, tmp / "cal" / "sim_tip_0"
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()


def _cards(driver) -> dict[str, dict]:
    """Each card's sensor -> the numbers and labels it shows now."""
    return driver.execute_script(
        """
        const out = {};
        for (const card of document.querySelectorAll('.card[data-sensor]')) {
          const values = {};
          for (const v of card.querySelectorAll('.val[data-target]')) values[v.dataset.target] = v.textContent;
          const stats = {};
          for (const s of card.querySelectorAll('[data-stat]')) stats[s.dataset.stat] = s.textContent;
          out[card.dataset.sensor] = {
            values, stats,
            model: card.querySelector('.model').textContent,
            thumbnail: card.querySelector('img.thumb').getAttribute('src') || '',
          };
        }
        return out;
        """
    )


def test_the_live_view_shows_five_streaming_fingertips_and_the_models_page(serve):
    serve, cal_data = serve
    rig = shot.rig(serve, seconds=60, rate=30, sensors=",".join(TIPS), frames_per_loop=12)
    calibrate = None
    try:
        with shot.browser() as driver:
            driver.get(serve + "/ui")
            # The rig renders its frames first (a few seconds), then streams; each sensor gets a card.
            wait_for(lambda: len(_cards(driver)) == 5, 40, 0.2, what="five sensor cards")
            assert rig.poll() is None, rig.stderr.read().decode()[-2000:]
            wait_for(
                lambda: all(c["thumbnail"].startswith("data:image/png;base64,") for c in _cards(driver).values()),
                10,
                0.2,
                what="a thumbnail on every card",
            )
            first = _cards(driver)
            time.sleep(2.0)

            def moved() -> dict | None:
                # Every card shows new numbers and more answers than 2 s ago. On a 2-core box shared with other
                # work (and the rig and the browser) a fingertip may get no answer for a while: wait for it.
                now = _cards(driver)
                changed = all(
                    now[s]["values"] != first[s]["values"]
                    and int(now[s]["stats"]["answered"]) > int(first[s]["stats"]["answered"])
                    for s in TIPS
                )
                return now if changed else None

            second = wait_for(moved, 20, 0.25, what="every card's numbers to change")
            assert sorted(second) == TIPS
            for sensor in TIPS:
                a, b = first[sensor], second[sensor]
                assert set(b["values"]) == {"z", "Rx", "Ry", "Fx", "Fy", "Fz"}
                assert all(v not in ("–", "absent") for v in b["values"].values()), b
                [float(v) for v in b["values"].values()]  # each is a number (raises otherwise)
                assert b["values"] != a["values"], (sensor, a, b)  # they change as the fingertip moves
                assert int(b["stats"]["answered"]) > int(a["stats"]["answered"]) > 0, (sensor, a, b)
                assert b["model"] == "default:1 · stream"
                assert b["stats"]["latency"].endswith(" ms") and b["stats"]["dropped"].isdigit(), b
            assert driver.find_element("id", "conn").text == "watching"

            # The models page: models with versions and aliases, the sensors and their bindings, calibrations (a job
            # started now, by tactile-calibrate against the service).
            calibrate = subprocess.Popen(
                [str(Path(sys.executable).with_name("tactile-calibrate")), "--sensor", "sim_tip_0"]
                + ["--data", str(cal_data), "--server", serve, "--api-key", KEY],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
            )
            driver.find_element("css selector", "nav button[data-tab=store]").click()

            def rows(table: str) -> list[list[str]]:
                return driver.execute_script(
                    "return [...document.querySelectorAll(arguments[0] + ' tbody tr')]"
                    ".map(r => [...r.cells].map(c => c.textContent));",
                    table,
                )

            wait_for(lambda: rows("#models") and len(rows("#sensors")) == 5, 10, 0.2, what="the models page")
            (model,) = rows("#models")
            assert model[:5] == ["default", "1", "latest→1, production→1", "1", "ready"], model
            assert [r[:5] for r in rows("#sensors")] == [[t, "default:production", "1", "1", "ready"] for t in TIPS]
            (job,) = wait_for(lambda: rows("#calibrations"), 15, 0.2, what="the calibration job listed")
            assert job[1:3] in (["sim_tip_0", "queued"], ["sim_tip_0", "running"], ["sim_tip_0", "succeeded"]), job
            assert job[3].endswith(" %") and job[6] == "12", job  # its progress bar, and the frames it got
            progress = driver.execute_script("return document.querySelector('#calibrations progress').value")
            assert 0.0 <= progress <= 1.0
            severe = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
            assert severe == [], severe
    finally:
        for proc in (rig, calibrate):
            if proc is not None:
                proc.terminate()
                proc.wait(10)
