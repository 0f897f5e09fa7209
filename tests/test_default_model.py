"""The shipped default model: an empty store is seeded with it, and it predicts the simulated hand it was trained on."""

import json

import numpy as np

from service.rig import contact_loop
from service.settings import Settings
from tactile.frames import encode_png
from tactile.sim import contact_forces, hand_fingertips, render_frames
from test_service_support import b64, running


def test_empty_store_serves_the_default_model_and_its_sensors(tmp_path):
    settings = Settings(store=tmp_path / "store", reload_poll_s=0.2, log_json=True)
    assert (settings.default_model_dir / "model.safetensors").is_file()
    manifest = json.loads((settings.default_model_dir / "manifest.json").read_text())["checkpoint"]
    assert manifest["arch"].startswith("simple_cnn") and manifest["provenance"]["data"], "provenance of the default model"
    with running(settings) as client:
        sensors = {s["id"]: s for s in client.get("/v1/sensors").json()}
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
