"""The shipped default model: an empty store is seeded with it, and it predicts the simulated hand it was trained on."""

import json
from pathlib import Path

import numpy as np

from service.rig import contact_loop
from service.settings import Settings
from support import b64, running
from tactile.frames import encode_png
from tactile.sim import contact_forces, hand_fingertips, render_frames


def test_empty_store_serves_the_default_model_and_its_sensors(tmp_path):
    settings = Settings(store=tmp_path / "store", reload_poll_s=0.2, log_json=True)
    assert (settings.default_model_dir / "model.safetensors").is_file()
    manifest = json.loads((settings.default_model_dir / "manifest.json").read_text())["checkpoint"]
    assert manifest["arch"].startswith("simple_cnn") and manifest["provenance"]["data"], (
        "provenance of the default model"
    )
    with running(settings) as client:
        sensors = {s["id"]: s for s in client.get("/v1/sensors").json() if s["model"].startswith("default")}
        assert sorted(sensors) == [f"sim_tip_{k}" for k in range(5)]
        assert all(s["status"] == "ready" and s["model"] == "default:production" for s in sensors.values())
        models = client.get("/v1/models/default").json()
        assert models["aliases"]["production"] == models["aliases"]["latest"] == "1"

        # Frames of the simulated fingertip sim_tip_3 (same seed as the training data, fresh contact states).
        tip = {t.id: t for t in hand_fingertips(5, 0)}["sim_tip_3"]
        poses = contact_loop(16, phase=0.3)
        frames = [encode_png(im) for im in render_frames(tip, poses, rng=123)]
        truth = np.concatenate([poses[:, :3], contact_forces(tip, poses)], 1)
        r = client.post("/v1/predict", json={"sensor": "sim_tip_3", "frames": b64(frames)})
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["units"] == {"z": "mm", "Rx": "deg", "Ry": "deg", "Fx": "N", "Fy": "N", "Fz": "N"}
        pred = np.array([[p[k] for k in ("z", "Rx", "Ry", "Fx", "Fy", "Fz")] for p in body["predictions"]])
        mae = np.abs(pred - truth).mean(0)
        # The checkpoint's own held-back MAE is z 0.28 mm, Rx/Ry 2.3/2.0 deg, Fz 0.51 N; a broken pipeline
        # (wrong preprocessing, wrong target order or units) lands far beyond twice that.
        val = manifest["metrics"]["val_mae"]
        for j, name in enumerate(("z", "Rx", "Ry", "Fx", "Fy", "Fz")):
            assert mae[j] < 2.5 * val[name], (name, mae[j], val[name])


TACTIP_DIR = Path(__file__).resolve().parents[2] / "service" / "tactip_model"


def _tactip_manifest() -> dict:
    return json.loads((TACTIP_DIR / "manifest.json").read_text())["checkpoint"]


def test_the_shipped_tactip_generalist_never_saw_the_new_fingertip_and_records_its_data():
    ck = _tactip_manifest()
    assert (TACTIP_DIR / "model.safetensors").stat().st_size < 20 * 2**20
    sensors = {d["sensor_id"] for d in ck["provenance"]["data"]}
    # It has seen the simulator: random fingertips mixed into its data, or a sim pretraining it started from.
    pre = ck["provenance"].get("sim_pretrain") or {}
    assert "cr_tactip" in sensors
    assert any(s.startswith("rand_tip") for s in sensors) or pre.get("frames", 0) > 0
    assert "franka_tactip_1" not in sensors and ck["provenance"]["excluded"] == ["franka_tactip_1"]
    assert set(ck["metrics"]["test_mae"]) == {"z", "Rx", "Ry"} and ck["metrics"]["test"]["sensor"] == "cr_tactip"
    assert ck["training"]["epochs_run"] >= 1 and ck["training"]["seed"] == ck["metrics"]["test"]["split_seed"]


def test_empty_store_serves_tactip_with_cr_tactip_on_real_frames_png_and_jpeg(tmp_path, real_data):
    import cv2

    from tactile.dataset import read_sensor_folder
    from training.experiments.splits import sensor_split

    ck = _tactip_manifest()
    t = ck["metrics"]["test"]
    folder = read_sensor_folder(real_data / "cr_tactip", targets=("z", "Rx", "Ry"))
    test = sensor_split(len(folder), "cr_tactip", t["split_seed"], t["test_fraction"], t["val_fraction"]).test[:48]
    png = [folder.frame_paths[i].read_bytes() for i in test]
    jpeg = [
        cv2.imencode(
            ".jpg", cv2.imread(str(folder.frame_paths[i]), cv2.IMREAD_UNCHANGED), [cv2.IMWRITE_JPEG_QUALITY, 90]
        )[1].tobytes()
        for i in test
    ]
    truth = folder.values[test]
    settings = Settings(store=tmp_path / "store", reload_poll_s=0.2, log_json=True)
    with running(settings) as client:
        cr = client.get("/v1/sensors/cr_tactip").json()
        assert cr["model"] == "tactip:production" and cr["status"] == "ready", cr
        assert client.get("/v1/models/tactip").json()["aliases"]["production"] == "1"
        preds = {}
        for kind, frames in (("png", png), ("jpeg", jpeg)):
            r = client.post("/v1/predict", json={"sensor": "cr_tactip", "frames": b64(frames)})
            assert r.status_code == 200, r.text
            assert r.json()["model"] == "tactip"
            preds[kind] = np.array([[p[k] for k in ("z", "Rx", "Ry")] for p in r.json()["predictions"]])
        mae = np.abs(preds["png"] - truth).mean(0)
        for j, name in enumerate(("z", "Rx", "Ry")):
            # 48 of the held-back frames: within 2x the checkpoint's own held-back MAE (a broken pipeline is far off).
            assert mae[j] < 2.0 * ck["metrics"]["test_mae"][name], (name, mae[j], ck["metrics"]["test_mae"][name])
            # A JPEG copy is snapped back to the binary frame it came from: nearly the same answer.
            assert (
                np.abs(preds["jpeg"][:, j] - preds["png"][:, j]).mean() < 0.25 * ck["metrics"]["test_mae"][name] + 1e-3
            )
        # Another sensor's frame size (franka is 445 x 440) goes through the same path.
        franka = sorted((real_data / "franka_tactip_1" / "processed_images").glob("*.png"))[:2]
        r = client.post("/v1/predict", json={"sensor": "cr_tactip", "frames": b64([f.read_bytes() for f in franka])})
        assert r.status_code == 200 and len(r.json()["predictions"]) == 2, r.text
