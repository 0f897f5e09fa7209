"""The five-fingertip simulator: CLI and layout, determinism, physics, realism and fingertip differences."""

from __future__ import annotations

import csv
import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from tactile.dataset import read_sensor_folder
from tactile.frames import read_frame_file
from tactile.preprocess import PreprocessParams, is_processed, preprocess
from tactile.sim import (
    Fingertip,
    SimError,
    contact_forces,
    hand_fingertips,
    pin_ellipses,
    random_fingertip,
    render_frames,
    sample_poses,
)
from tactile.sim.cli import app
from tactile.sim.generate import CHUNK, CSV_COLUMNS, _draw_fingertips, generate
from tactile.sim.realism import frame_statistics, pin_shift
from tactile.sim.render import _assets

ALL_TARGETS = ("z", "Rx", "Ry", "Fx", "Fy", "Fz", "shear_x", "shear_y", "shear_Rz")


@pytest.fixture(scope="module")
def hand() -> list[Fingertip]:
    return hand_fingertips(5, 0)


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "hand"
    result = CliRunner().invoke(
        app,
        [
            "generate",
            "--sensors",
            "2",
            "--per-sensor",
            "7",
            "--seed",
            "3",
            "--out",
            str(out),
            "--workers",
            "1",
            "--no-progress",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "frames/s" in result.output
    return out


def _tree_hash(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(q for q in root.rglob("*") if q.is_file()):
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def test_cli_writes_bristol_layout(generated: Path):
    assert sorted(p.name for p in generated.iterdir()) == ["sim_tip_0", "sim_tip_1"]
    for folder in generated.iterdir():
        names = {p.name for p in folder.iterdir()}
        assert {
            "targets_images.csv",
            "processed_images",
            "processed_image_params.json",
            "collect_params.json",
            "sensor.json",
        } <= names
        with (folder / "targets_images.csv").open() as f:
            rows = list(csv.DictReader(f))
        assert tuple(rows[0].keys()) == CSV_COLUMNS
        for col in (
            "sensor_image",
            "pose_z",
            "pose_Rx",
            "pose_Ry",
            "force_x",
            "force_y",
            "force_z",
            "shear_x",
            "shear_y",
            "shear_Rz",
        ):
            assert col in rows[0]
        assert [r["sensor_image"] for r in rows] == [f"image_{k}.png" for k in range(1, 8)]
        assert all(r["pose_x"] == r["pose_y"] == r["pose_Rz"] == "0" for r in rows)
        collect = json.loads((folder / "collect_params.json").read_text())
        assert collect["pose_llims"][2:5] == [0.5, -25.0, -25.0] and collect["pose_ulims"][2:5] == [6.0, 25.0, 25.0]
        assert len(collect["force_llims"]) == len(collect["force_ulims"]) == 3
        params = json.loads((folder / "processed_image_params.json").read_text())
        assert {"bbox", "thresh", "circle_mask_radius"} <= set(params)
        sensor = json.loads((folder / "sensor.json").read_text())
        assert sensor["id"] == folder.name and sensor["generator"]["seed"] == 3
        x0, y0, x1, y1 = params["bbox"]
        for r in rows[:3]:
            frame = read_frame_file(folder / "processed_images" / r["sensor_image"])
            assert frame.shape == (sensor["frame_height"], sensor["frame_width"]) == (y1 - y0, x1 - x0)
            assert frame.dtype == np.uint8 and set(np.unique(frame)) <= {0, 255}
            assert is_processed(frame)
            # The shared pipeline recognises the frame as processed and only resizes it.
            assert preprocess(
                frame, PreprocessParams.from_bristol_json(folder / "processed_image_params.json", size=128)
            ).shape == (128, 128)


def test_reader_reads_all_targets_with_declared_ranges(generated: Path):
    folder = read_sensor_folder(generated / "sim_tip_1", targets=ALL_TARGETS)
    assert folder.present == ALL_TARGETS
    assert folder.sensor_id == "sim_tip_1" and len(folder) == 7
    assert np.isfinite(folder.values).all()
    collect = json.loads((generated / "sim_tip_1" / "collect_params.json").read_text())
    assert folder.ranges["z"] == (0.5, 6.0) and folder.ranges["Rx"] == (-25.0, 25.0)
    assert folder.ranges["Fz"] == (collect["force_llims"][2], collect["force_ulims"][2])
    assert folder.ranges["Fx"] == (collect["force_llims"][0], collect["force_ulims"][0])
    for j, t in enumerate(ALL_TARGETS):  # every label lies in its declared range
        lo, hi = folder.ranges[t]
        assert (folder.values[:, j] >= lo).all() and (folder.values[:, j] <= hi).all(), t


def test_same_seed_same_bytes_whatever_the_workers(tmp_path: Path):
    # Two fingertips are two render chunks: with two workers each chunk runs in another process.
    a = generate(tmp_path / "a", 2, 8, seed=11, workers=1, progress=False)
    generate(tmp_path / "b", 2, 8, seed=11, workers=2, progress=False)
    generate(tmp_path / "c", 2, 8, seed=12, workers=1, progress=False)
    assert a.frames == 16 and a.cpu_seconds > 0 and CHUNK >= 8
    assert _tree_hash(tmp_path / "a") == _tree_hash(tmp_path / "b")
    assert _tree_hash(tmp_path / "a") != _tree_hash(tmp_path / "c")
    assert not list(tmp_path.glob("*/.*partial"))


def test_fingertips_drawn_in_workers_are_the_hands():
    # 16 fingertips are enough for two drawing workers; each comes from its own stream, so the order of the
    # workers' answers must not reorder or change the hand.
    hand = hand_fingertips(16, 11, spread=1.5, prefix="rand_tip")
    assert _draw_fingertips(16, 11, 1.5, "rand_tip", workers=2, progress=False) == hand
    assert _draw_fingertips(16, 11, 1.5, "rand_tip", workers=1, progress=False) == hand
    assert [t.id for t in hand] == [f"rand_tip_{i}" for i in range(16)] and len(set(hand)) == 16


def test_existing_output_is_refused_without_overwrite(generated: Path):
    result = CliRunner().invoke(
        app, ["generate", "--sensors", "1", "--per-sensor", "2", "--out", str(generated), "--no-progress"]
    )
    assert result.exit_code == 2
    assert "already exist" in result.output and "--overwrite" in result.output
    bad = CliRunner().invoke(app, ["generate", "--sensors", "0", "--per-sensor", "2", "--out", str(generated / "x")])
    assert bad.exit_code != 0


def test_sensor_json_reproduces_the_fingertip(generated: Path):
    folder = generated / "sim_tip_0"
    tip = Fingertip.from_json(folder / "sensor.json")
    assert tip == hand_fingertips(2, 3)[0]
    with (folder / "targets_images.csv").open() as f:
        row = next(csv.DictReader(f))
    pose = np.array([[float(row[c]) for c in ("pose_z", "pose_Rx", "pose_Ry", "shear_x", "shear_y", "shear_Rz")]])
    forces = contact_forces(tip, pose)[0]
    assert np.allclose(
        forces, [float(row[c]) for c in ("force_x", "force_y", "force_z")], atol=0.12
    )  # label noise 0.02 N
    with pytest.raises(SimError):
        Fingertip.from_json(folder / "targets_images.csv")


def test_normal_force_rises_with_depth(hand):
    rng = np.random.default_rng(0)
    depths = np.linspace(0.5, 6.0, 12)
    for tip in hand:
        # Fixed tilt/slide/twist: strictly increasing in depth.
        base = sample_poses(rng, 20)
        fz = np.stack([contact_forces(tip, np.column_stack([np.full(20, z), base[:, 1:]]))[:, 2] for z in depths])
        assert (np.diff(fz, axis=0) > 0).all()
        # Random poses: the mean over each depth bin rises too.
        poses = sample_poses(rng, 2000)
        f = contact_forces(tip, poses)
        bins = np.digitize(poses[:, 0], [1.5, 2.5, 3.5, 4.5, 5.5])
        means = [f[bins == b, 2].mean() for b in range(6)]
        assert all(np.diff(means) > 0)
        assert 0 <= f[:, 2].min() and f[:, 2].max() < 15


def test_tangential_force_follows_slide_and_saturates_at_friction(hand):
    tip = hand[0]
    slides = np.linspace(0, 5, 11)
    poses = np.array([[3.0, 0, 0, s, 0, 0] for s in slides])
    f = contact_forces(tip, poses)
    assert f[0, 0] == 0 and (np.diff(f[:, 0]) >= 0).all() and f[-1, 0] > 0.3
    assert np.allclose(f[:, 1], 0)
    # Never beyond Coulomb friction; a light touch slides (saturates), a deep one sticks for longer.
    many = contact_forces(tip, sample_poses(np.random.default_rng(1), 3000))
    assert (np.hypot(many[:, 0], many[:, 1]) <= tip.friction * many[:, 2] + 1e-9).all()
    light = contact_forces(tip, np.array([[0.6, 0, 0, 5, 0, 0]]))[0]
    assert light[0] == pytest.approx(tip.friction * light[2])
    # Force signs follow the slide direction.
    assert contact_forces(tip, np.array([[3.0, 0, 0, 0, -2, 0]]))[0, 1] < 0


def test_contact_moves_pins_and_tilt_moves_the_contact(hand):
    tip = hand[1]
    rest = pin_ellipses(tip, np.array([[-2.0, 0, 0, 0, 0, 0]]))["centre"][0]
    depths = [1.0, 2.5, 4.0, 5.5]
    moved = pin_ellipses(tip, np.array([[z, 0, 0, 0, 0, 0] for z in depths]))["centre"]
    mean_disp = [np.linalg.norm(m - rest, axis=1).mean() for m in moved]
    assert all(np.diff(mean_disp) > 0) and mean_disp[-1] > 2.0
    # Where pins move most is off-centre towards the tilt: Ry > 0 moves it to +x, Rx > 0 to -y (in sensor axes).
    cx, cy = _assets(tip)["camera"].centre
    for pose, axis, sign in (([3.0, 0, 20, 0, 0, 0], 0, +1), ([3.0, 20, 0, 0, 0, 0], 1, -1)):
        d = np.linalg.norm(pin_ellipses(tip, np.array([pose]))["centre"][0] - rest, axis=1)
        hot = rest[d >= np.percentile(d, 90)]
        offset = hot[:, axis].mean() - (cx, cy)[axis]
        assert sign * offset > 10, (pose, offset)  # half a pin spacing, the right way
    # A slide moves the pattern along the slide; in frames the pins shift more for deeper presses.
    d = (
        pin_ellipses(tip, np.array([[3.0, 0, 0, 4, 0, 0]]))["centre"][0]
        - pin_ellipses(tip, np.array([[3.0, 0, 0, 0, 0, 0]]))["centre"][0]
    )
    assert d[:, 0].mean() > 0.5 and abs(d[:, 1].mean()) < 0.3 * d[:, 0].mean()
    frames = render_frames(tip, np.array([[1.0, 0, 0, 0, 0, 0], [1.5, 0, 0, 0, 0, 0], [2.5, 0, 0, 0, 0, 0]]), 0)
    assert pin_shift(frames[0], frames[1]) < pin_shift(frames[0], frames[2])


def test_frames_are_binary_realistic_and_deterministic(hand):
    poses = sample_poses(np.random.default_rng(5), 6)
    stats = []
    for tip in hand:
        frames = render_frames(tip, poses, 7)
        assert frames.shape == (6, tip.frame_height, tip.frame_width) and frames.dtype == np.uint8
        assert set(np.unique(frames)) == {0, 255}
        assert 400 <= tip.frame_width <= 460 and 400 <= tip.frame_height <= 460
        assert np.array_equal(frames, render_frames(tip, poses, 7))
        assert not np.array_equal(frames, render_frames(tip, poses, 8))  # camera noise differs
        stats += [frame_statistics(f) for f in frames]
    # The real band (franka_tactip_1 345 / 42 / 0.225, cr_tactip 331 / 46 / 0.235, widened by 5%).
    assert 314 <= np.median([s["blobs"] for s in stats]) <= 362
    assert 39.9 <= np.median([s["pin_area"] for s in stats]) <= 48.3
    assert 0.214 <= np.mean([s["white"] for s in stats]) <= 0.247
    raw = render_frames(hand[0], poses[:1], 7, raw=True)[0]
    assert not is_processed(raw) and raw.std() > 10


def test_fingertips_of_a_hand_differ(hand):
    ids = [t.id for t in hand]
    assert ids == [f"sim_tip_{i}" for i in range(5)]
    for key in (
        "lattice_rotation_deg",
        "contact_modulus_mpa",
        "focal_px",
        "distortion",
        "principal_offset_px",
        "pin_radius_mm",
    ):
        values = [json.dumps(getattr(t, key)) for t in hand]
        assert len(set(values)) == 5, key
    pose = np.array([[2.0, 5, -5, 1, 0, 0]])
    views = [cv2.resize(render_frames(t, pose, 0)[0], (128, 128), interpolation=cv2.INTER_AREA) > 127 for t in hand]
    same_tip = cv2.resize(render_frames(hand[0], pose, 1)[0], (128, 128), interpolation=cv2.INTER_AREA) > 127
    within = (views[0] != same_tip).mean()
    across = min((views[i] != views[j]).mean() for i in range(5) for j in range(i + 1, 5))
    assert across > 4 * within, (across, within)  # a different fingertip is a real shift, not noise
    fz = [contact_forces(t, np.array([[4.0, 0, 0, 0, 0, 0]]))[0, 2] for t in hand]
    assert max(fz) - min(fz) > 0.5  # stiffness differs: same depth, different force


def test_random_fingertips_for_pretraining_are_valid_and_varied():
    rng = np.random.default_rng(0)
    tips = [random_fingertip(rng, f"pre_{i}", spread=2.0) for i in range(3)]
    assert len({json.dumps(t.model_dump(exclude={"id"})) for t in tips}) == 3
    frames = [render_frames(t, sample_poses(rng, 2), rng) for t in tips]
    assert all(set(np.unique(f)) <= {0, 255} for f in frames)
    with pytest.raises(SimError):
        random_fingertip(rng, spread=5.0)


def test_a_fingertip_that_wants_pins_thinner_than_the_bound_gets_the_thinnest_legal_ones():
    """rand_tip_1020 of seed 11 (``training.sim_pretrain``'s own seed, spread 1.5) has small, dense pins: its pin-area
    calibration stepped to 0.090 mm, under the 0.1 mm the model accepts, and a 2000-fingertip pretraining failed
    there. It now stops at the bound and the fingertip renders."""
    tip = random_fingertip(np.random.default_rng([11, 1020, 0]), "rand_tip_1020", seed=11, spread=1.5)
    assert 0.1 < tip.pin_radius_mm < 0.101, tip.pin_radius_mm
    frames = render_frames(tip, sample_poses(np.random.default_rng(0), 2), 0)
    assert frames.shape[0] == 2 and set(np.unique(frames)) <= {0, 255}


def test_bad_inputs_raise_clear_errors(hand):
    with pytest.raises(SimError, match="poses must be"):
        render_frames(hand[0], np.zeros((2, 5)))
    with pytest.raises(SimError, match="NaN"):
        contact_forces(hand[0], np.array([[np.nan, 0, 0, 0, 0, 0]]))
    with pytest.raises(SimError):
        generate("/tmp/unused-sim-out", 1, 0, progress=False)
    with pytest.raises(SimError, match="prefix"):
        generate("/tmp/unused-sim-out", 1, 1, prefix="../escape", progress=False)


def test_camera_model_is_opencv_fisheye(hand):
    cam = _assets(hand[2])["camera"]
    pts = np.random.default_rng(0).normal(size=(200, 3)) * 6 + [0, 0, 14]
    ref, _ = cv2.fisheye.projectPoints(pts[None], cam.rvec, cam.tvec, cam.K, cam.D)
    assert np.abs(ref[0] - cam.project(pts)).max() < 1e-6
