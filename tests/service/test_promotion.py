"""Safe promotion through the real app: a newer version worse on the same held-back frames never takes a served
reference's traffic (the binding stays, the refusal is reported); a better one does; a rollback is never refused."""

from __future__ import annotations

import json

import pytest

from model_store import ModelStore, SensorRecord
from support import SENSORS, b64, frames, make_settings, running, wait_for
from tactile.checkpoint import validate_checkpoint

pytestmark = pytest.mark.usefixtures("no_tactile_env")

FR = frames(1, seed=5)
DATA = [{"sensor_id": "sim_tip_0", "sha256": "ab" * 32, "frames": 50, "train_frames": 40, "val_frames": 10}]


def _manifest(ckpt, score: float, data=DATA) -> dict:
    manifest = json.loads((ckpt / "manifest.json").read_text())
    c = manifest["checkpoint"] if "checkpoint" in manifest else manifest
    c["metrics"] = {**(c.get("metrics") or {}), "val_score": score}
    c["provenance"] = {**(c.get("provenance") or {}), "data": data}
    c["training"] = {**(c.get("training") or {}), "seed": 0, "val_fraction": 0.2}
    return manifest


def _publish(store, ckpt, score, aliases=("latest", "production"), data=DATA):
    return store.publish(
        "default",
        ckpt / "model.safetensors",
        _manifest(ckpt, score, data),
        aliases=aliases,
        validate=validate_checkpoint,
    )


def _version(c, sensor="sim_tip_0"):
    r = c.post("/v1/predict", json={"sensor": sensor, "frames": b64(FR)})
    assert r.status_code == 200, r.text
    return r.json()["version"]


def test_a_worse_newer_version_never_takes_traffic_and_is_reported(tmp_path, default_dir):
    settings = make_settings(tmp_path, default_dir, shipped_models={})
    store = ModelStore(settings.store)
    _publish(store, default_dir, 0.030)  # v1, what the service starts on
    for s in SENSORS:
        store.put_sensor(SensorRecord(id=s, model="default"))
    with running(settings) as c:
        assert _version(c) == "1"
        writer = ModelStore(settings.store)
        _publish(writer, default_dir, 0.060)  # v2: twice the held-back error on the same frames
        wait_for(lambda: c.get("/v1/models/default").json().get("last_error"), what="refusal reported")
        model = c.get("/v1/models/default").json()
        assert model["last_error"]["version"] == "2" and "refused for promotion" in model["last_error"]["message"]
        assert [v["version"] for v in model["loaded"]] == ["1"]  # never loaded, never served
        assert _version(c) == "1"
        sensor = c.get("/v1/sensors/sim_tip_0").json()
        assert sensor["version"] == "1" and sensor["wanted_version"] == "2" and "refused" in sensor["error"]
        assert any(f == "default:2" for f in c.get("/v2/health/ready").json()["failed"])
        assert 'tactile_promotions_refused_total{model="default"} 1.0' in c.get("/metrics").text

        _publish(writer, default_dir, 0.029)  # v3: no worse, takes the traffic
        wait_for(lambda: _version(c) == "3", what="v3 served")

        writer.set_alias("default", "production", "1")  # a rollback to an older version: the operator's call
        wait_for(lambda: _version(c) == "1", what="rollback to v1 served")


def test_versions_validated_on_other_frames_are_not_compared(tmp_path, default_dir):
    settings = make_settings(tmp_path, default_dir, shipped_models={})
    store = ModelStore(settings.store)
    _publish(store, default_dir, 0.030)
    with running(settings) as c:
        assert (
            c.post(
                "/v2/models/default/infer",
                json={"inputs": [{"name": "frames", "shape": [1], "datatype": "BYTES", "data": b64(FR)}]},
            ).json()["model_version"]
            == "1"
        )
        other = [{**DATA[0], "sha256": "cd" * 32}]
        _publish(ModelStore(settings.store), default_dir, 0.090, data=other)  # worse, but on other frames
        wait_for(lambda: c.get("/v2/models/default/ready").json().get("version") == "2", what="v2 served")
