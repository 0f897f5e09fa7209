"""tactile-rig against a real uvicorn: every frame sent is answered or reported dropped, in both socket modes."""

import asyncio
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from service.rig import app, build_fingertips, contact_loop, stream
from support import SENSORS, LiveServer, build_default_model, make_settings


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rig")
    with LiveServer(make_settings(tmp, build_default_model(tmp / "default"))) as server:
        yield server


def test_contact_loop_spans_the_real_ranges():
    poses = contact_loop(120, phase=0.0)
    assert poses.shape == (120, 6)
    assert 0.5 <= poses[:, 0].min() < 1.0 and 5.0 < poses[:, 0].max() <= 5.5
    assert np.abs(poses[:, 1:3]).max() <= 25 and np.abs(poses[:, 3:5]).max() <= 5


@pytest.mark.parametrize("mode", ["hand", "sockets"])
def test_rig_accounts_for_every_frame(live, mode):
    tips = build_fingertips(SENSORS, frames_per_loop=6, sim_seed=0, n_hand=5)
    result = asyncio.run(stream(live.http, tips, rate=20.0, seconds=1.0, mode=mode, live=False))
    total = result["total"]
    assert total["sent"] == 3 * 20
    assert total["lost"] == 0 and total["errors"] == 0
    assert total["answered"] + total["dropped"] == total["sent"] and total["answered"] > 0
    for row in result["fingertips"]:
        assert set(row["mae"]) == {"z", "Rx", "Ry", "Fx", "Fy", "Fz"}
        assert np.isfinite(row["p99_ms"]) and row["p50_ms"] > 0


def test_rig_cli_summary_and_errors(live, tmp_path):
    out = tmp_path / "rig.json"
    r = CliRunner().invoke(
        app,
        [
            "--url",
            live.http,
            "--rate",
            "10",
            "--seconds",
            "0.5",
            "--no-live",
            "--frames-per-loop",
            "4",
            "--json",
            str(out),
        ],
    )
    assert r.exit_code == 0, r.output
    summary = json.loads(out.read_text())
    assert {f["sensor"] for f in summary["fingertips"]} == set(SENSORS)  # the server's sim_tip_* sensors
    bad = CliRunner().invoke(app, ["--url", live.http, "--sensors", "not_a_tip", "--no-live"])
    assert bad.exit_code != 0 and "not a fingertip" in bad.output
    down = CliRunner().invoke(app, ["--url", "http://127.0.0.1:9", "--no-live"])
    assert down.exit_code == 2 and "cannot list sensors" in down.output
