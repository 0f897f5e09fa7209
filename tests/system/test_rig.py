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


def _said(output: str, text: str) -> bool:
    """``text`` in a CLI's output, across the line wrapping and box of rich's error panel."""
    flat = " ".join(output.replace("│", " ").split())
    return text in flat


def _run(live, tmp_path, *args):
    out = tmp_path / f"rig{len(list(tmp_path.glob('rig*.json')))}.json"
    r = CliRunner().invoke(
        app, ["--url", live.http, "--rate", "10", "--seconds", "0.6", "--no-live", "--json", str(out), *args]
    )
    return r, (json.loads(out.read_text()) if out.is_file() else None)


def _bristol(folder, n=8, seed=4):
    from support import frames

    (folder / "processed_images").mkdir(parents=True)
    rows = ["sensor_image,pose_z,pose_Rx,pose_Ry,shear_x"]
    for i, f in enumerate(frames(n, seed=seed)):
        (folder / "processed_images" / f"image_{i + 1}.png").write_bytes(f)
        rows.append(f"image_{i + 1}.png,{1 + i * 0.1:.2f},{i - 4:.1f},{4 - i:.1f},0.5")
    (folder / "targets_images.csv").write_text("\n".join(rows) + "\n")
    return folder


def test_rig_streams_a_bristol_folder_with_its_ground_truth(live, tmp_path):
    data = _bristol(tmp_path / "tip")
    r, summary = _run(live, tmp_path, "--frames", str(data), "--sensors", "sim_tip_0,sim_tip_1")
    assert r.exit_code == 0, r.output
    assert "Bristol layout, 8 frames" in r.output
    tot = summary["total"]
    assert tot["sent"] == 2 * 6 and tot["lost"] == 0 and tot["errors"] == 0 and tot["answered"] > 0
    for row in summary["fingertips"]:
        assert set(row["mae"]) == {"z", "Rx", "Ry"}  # the targets the CSV holds, nothing invented
    # The MAE is against the CSV rows: the served model's own answer for frame 1 vs row 1.
    from service.rig import read_frames_dir

    frames, truth, _ = read_frames_dir(data)
    assert len(frames) == 8 and truth[0] == {"z": 1.0, "Rx": -4.0, "Ry": 4.0}


def test_rig_streams_a_plain_image_folder_per_sensor(live, tmp_path):
    from support import frames

    a, b = tmp_path / "a", tmp_path / "b"
    for folder, seed in ((a, 1), (b, 2)):
        folder.mkdir()
        for i, f in enumerate(frames(3, seed=seed)):
            (folder / f"frame_{i + 1}.png").write_bytes(f)
        (folder / "notes.txt").write_text("not a frame")
    r, summary = _run(live, tmp_path, "--frames", str(a), "--frames", str(b), "--sensors", "sim_tip_1,sim_tip_2")
    assert r.exit_code == 0, r.output
    assert summary["total"]["lost"] == 0 and summary["total"]["answered"] > 0
    assert all(row["mae"] == {} for row in summary["fingertips"]) and "no ground truth" in r.output
    bad = CliRunner().invoke(
        app,
        [
            "--url",
            live.http,
            "--no-live",
            "--sensors",
            "sim_tip_0,sim_tip_1,sim_tip_2",
            "--frames",
            str(a),
            "--frames",
            str(b),
        ],
    )
    assert bad.exit_code == 2 and _said(bad.output, "once per sensor")
    empty = tmp_path / "empty"
    empty.mkdir()
    bad = CliRunner().invoke(app, ["--url", live.http, "--no-live", "--frames", str(empty)])
    assert bad.exit_code == 2 and _said(bad.output, "no PNG/JPEG images")
    bad = CliRunner().invoke(app, ["--url", live.http, "--no-live", "--frames", str(a), "--camera", "0"])
    assert bad.exit_code == 2 and _said(bad.output, "not both")


def test_rig_streams_real_tactip_frames(live, tmp_path, real_data):
    r, summary = _run(live, tmp_path, "--frames", str(real_data / "cr_tactip"), "--sensors", "sim_tip_0")
    assert r.exit_code == 0, r.output
    tot = summary["total"]
    assert tot["sent"] == 6 and tot["lost"] == 0 and tot["errors"] == 0 and tot["answered"] > 0
    assert set(summary["fingertips"][0]["mae"]) == {"z", "Rx", "Ry"}


def test_rig_camera_that_does_not_open_is_a_clear_error(live):
    r = CliRunner().invoke(app, ["--url", live.http, "--no-live", "--camera", "57"])
    assert r.exit_code == 2 and _said(r.output, "no camera opens at index 57")


def test_rig_streams_a_camera(live, tmp_path, monkeypatch):
    """The camera path with cv2.VideoCapture replaced by a stand-in device (no camera on a CI box): every frame
    it captures is encoded and the newest is streamed."""
    import cv2

    from support import tip_image

    rng = np.random.default_rng(0)

    class FakeCapture:
        opened = []

        def __init__(self, index):
            self.index = index
            FakeCapture.opened.append(index)

        def isOpened(self):
            return True

        def read(self):
            time.sleep(0.01)
            return True, cv2.cvtColor(tip_image(rng, 64), cv2.COLOR_GRAY2BGR)

        def release(self):
            pass

    import time

    monkeypatch.setattr(cv2, "VideoCapture", FakeCapture)
    r, summary = _run(live, tmp_path, "--camera", "3", "--sensors", "sim_tip_0,sim_tip_2")
    assert r.exit_code == 0, r.output
    assert FakeCapture.opened == [3]  # one camera shared by both sensors, opened once
    assert summary["total"]["sent"] == 12 and summary["total"]["lost"] == 0 and summary["total"]["answered"] > 0
