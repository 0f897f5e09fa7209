"""One path per frame (service/served.py): what an outside probe of commit 83b99ae broke on it, through the real app.

* a version removed with ``--force`` (or every version of a model) stops being served at once, by every route;
* an alias at a missing version is reported as unresolvable (409), not "loading" forever;
* a non-finite prediction is valid JSON (null) on the WebSocket, and uploads probe more than a blank frame;
* a sensor's overrides cannot set the model's input size;
* a hand socket's unknown sensor ids cost no store read;
* admission is one reservation: frames being decoded and queued share the queue bound, counted once.
"""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest
from safetensors.torch import load_file, save_file

from model_store import ModelStore, SensorRecord
from service.batcher import Batcher
from service.domain import Priority, QueueFull
from service.metrics import Metrics
from support import AUTH, SENSORS, b64, frames, make_checkpoint, make_settings, running, wait_for
from tactile.checkpoint import CheckpointError, validate_checkpoint
from tactile.frames import encode_png

pytestmark = pytest.mark.usefixtures("no_tactile_env")

FR = frames(2, seed=3)


def _publish(store: ModelStore, ckpt, name="default", aliases=("latest",), validate=validate_checkpoint):
    manifest = json.loads((ckpt / "manifest.json").read_text())
    return store.publish(name, ckpt / "model.safetensors", manifest, aliases=aliases, validate=validate)


def test_readiness_counts_the_sensors_of_a_version_instead_of_listing_them(tmp_path, default_dir):
    with running(make_settings(tmp_path, default_dir)) as c:
        (served,) = c.get("/v2/health/ready").json()["models"]
        assert served["sensors"] == len(SENSORS) and not any(r.startswith("sensor:") for r in served["refs"]), served


def _served(client) -> set[tuple[str, str]]:
    return {(m["model"], m["version"]) for m in client.get("/v2/health/ready").json()["models"]}


def _strict_json(text: str):
    def refuse(name):
        raise ValueError(f"not JSON: {name}")

    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def v2_dir(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("v2"), seed=12)


# ------------------------------------------------------------------------------------------ force-removed versions


def test_a_force_removed_version_stops_serving_everywhere(tmp_path, default_dir, v2_dir):
    settings = make_settings(tmp_path, default_dir)
    with running(settings) as c:
        writer = ModelStore(settings.store)  # tactile-store in another process
        _publish(writer, v2_dir)  # default:2, latest
        writer.put_sensor(SensorRecord(id="tip_on_2", model="default:2"))
        wait_for(lambda: ("default", "2") in _served(c), what="v2 served")
        wait_for(
            lambda: c.post("/v1/predict", json={"sensor": "tip_on_2", "frames": b64(FR[:1])}).status_code == 200,
            what="tip_on_2 served",
        )
        with c.websocket_connect("/v1/stream?sensor=tip_on_2") as ws:
            ws.send_bytes(FR[0])
            assert ws.receive_json()["version"] == "2"

            writer.remove("default", "2", force=True)  # tactile-store rm default 2 --force

            wait_for(lambda: ("default", "2") not in _served(c), what="v2 no longer in readiness")
            r = c.post(
                "/v2/models/default/versions/2/infer",
                json={"inputs": [{"name": "frames", "shape": [1], "datatype": "BYTES", "data": b64(FR[:1])}]},
            )
            assert r.status_code == 404 and "no version '2'" in r.json()["error"], r.json()
            r = c.post("/v1/predict", json={"sensor": "tip_on_2", "frames": b64(FR[:1])})
            assert r.status_code == 409 and r.json()["code"] == "unresolvable", r.json()
            # The open stream is answered from the store's state too, not from the deleted version.
            ws.send_bytes(FR[1])
            answer = ws.receive_json()
            assert answer.get("code") == "unresolvable" and "version" not in answer, answer
        models = {m["name"]: m for m in c.get("/v1/models").json()}
        assert "2" not in models["default"]["versions"]


def test_removing_every_version_of_a_model_stops_its_sensors(tmp_path, default_dir, v2_dir):
    settings = make_settings(tmp_path, default_dir)
    with running(settings) as c:
        writer = ModelStore(settings.store)
        _publish(writer, v2_dir, name="extra", aliases=("latest", "production"))
        writer.put_sensor(SensorRecord(id="tip_extra", model="extra"))
        wait_for(
            lambda: c.post("/v1/predict", json={"sensor": "tip_extra", "frames": b64(FR[:1])}).status_code == 200,
            what="tip_extra served",
        )
        writer.remove("extra", "1", force=True)
        wait_for(lambda: ("extra", "1") not in _served(c), what="extra:1 no longer in readiness")
        r = c.post("/v1/predict", json={"sensor": "tip_extra", "frames": b64(FR[:1])})
        assert r.status_code == 409 and r.json()["code"] == "unresolvable", r.json()
        r = c.post(
            "/v2/models/extra/infer",
            json={"inputs": [{"name": "frames", "shape": [1], "datatype": "BYTES", "data": b64(FR[:1])}]},
        )
        assert r.status_code in (404, 409) and r.json()["code"] != "loading", r.json()
        assert "None" not in r.json()["error"]


# ------------------------------------------------------------------------------------------ a dangling alias


def test_an_alias_at_a_missing_version_is_unresolvable_not_loading(tmp_path, default_dir):
    settings = make_settings(tmp_path, default_dir)
    store = ModelStore(settings.store)
    _publish(store, default_dir, aliases=("latest",))
    # An alias file edited by hand (or restored from a backup) that points at a version the store does not have.
    (settings.store / "models" / "default" / "aliases.json").write_text(json.dumps({"latest": "1", "production": "7"}))
    with running(settings, ready=False) as c:
        wait_for(lambda: c.get("/v2/health/ready").json()["seconds_to_ready"] is not None, what="initial load done")
        r = c.post(
            "/v2/models/default/infer",
            json={"inputs": [{"name": "frames", "shape": [1], "datatype": "BYTES", "data": b64(FR[:1])}]},
        )
        assert r.status_code == 409 and r.json()["code"] == "unresolvable", r.json()
        assert "Retry-After" not in r.headers
        ready = c.get("/v2/models/default/ready")
        assert ready.status_code == 503 and ready.json()["status"] != "ready", ready.json()
        health = c.get("/v2/health/ready").json()
        assert any(f.startswith("default (unresolvable") for f in health["failed"]), health
        model = c.get("/v1/models/default").json()
        assert model["status"] == "unresolvable" and "7" in model["last_error"]["message"], model
        # default:latest still resolves and is served by its explicit reference.
        assert ("default", "1") in _served(c)


# ------------------------------------------------------------------------------------------ non-finite outputs


def _overflowing_checkpoint(tmp_path, default_dir):
    """The default checkpoint with its convolutions scaled by 1e25: finite on a blank frame, inf on lit pixels."""
    out = tmp_path / "overflow"
    out.mkdir()
    tensors = load_file(str(default_dir / "model.safetensors"))
    for k, v in tensors.items():
        if v.ndim == 4:  # convolution weights (a blank frame only meets their biases)
            tensors[k] = v * 1e25
    save_file(tensors, str(out / "model.safetensors"))
    manifest = json.loads((default_dir / "manifest.json").read_text())
    (out / "manifest.json").write_text(json.dumps(manifest))
    return out


def test_uploads_probe_lit_frames_not_only_a_blank_one(tmp_path, default_dir):
    ckpt = _overflowing_checkpoint(tmp_path, default_dir)
    manifest = json.loads((ckpt / "manifest.json").read_text())
    with pytest.raises(CheckpointError, match="non-finite values for a white frame"):
        validate_checkpoint(ckpt / "model.safetensors", manifest)
    settings = make_settings(tmp_path / "svc", default_dir)
    with running(settings) as c:
        files = {
            "file": ("model.safetensors", (ckpt / "model.safetensors").read_bytes(), "application/octet-stream"),
            "manifest": ("manifest.json", (ckpt / "manifest.json").read_text(), "application/json"),
        }
        r = c.post("/v1/models/default/versions", files=files, headers=AUTH)
        assert r.status_code == 422 and "non-finite" in r.json()["error"], r.json()


def test_a_non_finite_prediction_is_null_on_the_websocket_as_on_http(tmp_path, default_dir):
    ckpt = _overflowing_checkpoint(tmp_path, default_dir)
    settings = make_settings(tmp_path / "svc", default_dir)
    store = ModelStore(settings.store)
    # Published without the upload check (as an old store might hold it), and bound to a sensor.
    _publish(store, ckpt, name="overflow", aliases=("latest",), validate=None)
    store.put_sensor(SensorRecord(id="hot_tip", model="overflow"))
    with running(settings) as c:
        r = c.post("/v1/predict", json={"sensor": "hot_tip", "frames": b64(FR[:1])})
        assert r.status_code == 200
        http = _strict_json(r.text)["predictions"][0]
        assert any(v is None for v in http.values()), http  # the overflow reached the output
        with c.websocket_connect("/v1/stream?sensor=hot_tip") as ws:
            ws.send_bytes(FR[0])
            answer = _strict_json(ws.receive_text())  # before the fix: a literal NaN, invalid JSON
        assert {k: answer[k] for k in http} == http


# ------------------------------------------------------------------------------------------ overrides


def test_an_override_of_the_input_size_is_refused_at_registration(tmp_path, default_dir):
    with running(make_settings(tmp_path, default_dir)) as c:
        r = c.post(
            "/v1/sensors",
            headers=AUTH,
            json={"id": "tip_size", "model": "default", "preprocess_overrides": {"size": 128}},
        )
        assert r.status_code == 422 and "size" in r.json()["error"], r.json()
        assert c.get("/v1/sensors/tip_size").status_code == 404
        # The same rule in the predictor: a record that got past an older store still gets a clear 422 per frame.
        store = c.app.state.store
        (store.root / "sensors" / "tip_old.json").write_text(
            json.dumps(
                {"id": "tip_old", "model": "default", "preprocess_overrides": {"size": 128}, "notes": "", "created": ""}
            )
        )
        c.app.state.table.poke()
        wait_for(lambda: "tip_old" in c.app.state.table.snapshot.sensors, what="tip_old loaded")
        r = c.post("/v1/predict", json={"sensor": "tip_old", "frames": b64(FR[:1])})
        assert r.status_code == 422 and "size" in r.json()["error"], r.json()


# ------------------------------------------------------------------------------------------ unknown ids on a hand


def test_unknown_sensor_ids_on_a_hand_socket_cost_no_store_read(tmp_path, default_dir, monkeypatch):
    with running(make_settings(tmp_path, default_dir)) as c:
        store = c.app.state.store
        reads = []
        real = store.get_sensor
        monkeypatch.setattr(store, "get_sensor", lambda sid: reads.append(sid) or real(sid))
        with c.websocket_connect("/v1/stream") as ws:
            for i in range(50):
                sid = f"ghost_{i}".encode()
                ws.send_bytes(bytes([len(sid)]) + sid + FR[0])
            answers = [ws.receive_json() for _ in range(50)]
        assert all(a["code"] == "not_found" for a in answers), answers[:3]
        assert reads == []  # before: one threaded store read per unknown id


# ------------------------------------------------------------------------------------------ admission


def test_admission_is_one_reservation_counted_once():
    async def main():
        metrics = Metrics()
        b = Batcher(
            "m:1",
            lambda x: np.zeros((len(x), 2), np.float32),
            max_batch_size=4,
            max_wait_s=0.0,
            queue_size=4,
            metrics=metrics,
        )
        b.start()
        async with b.reserve(3, Priority.BATCH) as decoding:  # a request whose frames are being decoded
            assert b.in_use == 3 and b.depth == 0
            with pytest.raises(QueueFull):
                async with b.reserve(2, Priority.BATCH):
                    pass
            out = await decoding.run(np.zeros((3, 4, 4), np.uint8))
            assert out.shape == (3, 2)
        assert b.in_use == 0
        async with b.reserve(4, Priority.BATCH):  # a failed decode gives its slots back on exit
            pass
        assert b.in_use == 0
        await b.close()
        full = [
            s.value
            for m in metrics.registry.collect()
            if m.name == "tactile_queue_full"
            for s in m.samples
            if s.name.endswith("_total")
        ]
        assert full == [1.0]

    asyncio.run(asyncio.wait_for(main(), 10))


def test_finite_json_helper_keeps_numbers_and_nulls_the_rest():
    from service.served import json_safe

    out = json_safe({"a": 1.5, "b": float("nan"), "c": [float("inf"), 2], "d": np.float32(3.0), "e": "x"})
    assert out == {"a": 1.5, "b": None, "c": [None, 2], "d": 3.0, "e": "x"}


# ------------------------------------------------------------------------------------------ stream frame bounds


def test_stream_frames_hold_their_bytes_against_the_in_flight_budget_and_meet_the_pixel_cap(tmp_path, default_dir):
    big = encode_png(np.random.default_rng(0).integers(0, 256, (1100, 1100), dtype=np.uint8))  # ~1.2 MB, noise
    assert len(big) > 1024 * 1024
    settings = make_settings(tmp_path, default_dir, max_inflight_body_bytes=1024 * 1024, max_frame_pixels=512 * 512)
    with running(settings) as c, c.websocket_connect("/v1/stream?sensor=sim_tip_0") as ws:
        ws.send_bytes(big)  # more bytes than the whole process may hold in flight: refused, not taken
        refused = ws.receive_json()
        assert refused["code"] == "overloaded" and refused["seq"] == 0, refused
        ws.send_bytes(FR[0])  # the budget was not held by the refused frame
        answer = ws.receive_json()
        assert answer["seq"] == 1 and "z" in answer, answer
        wide = encode_png(np.zeros((600, 600), np.uint8))  # 360,000 pixels > 262,144: refused from its header
        ws.send_bytes(wide)
        capped = ws.receive_json()
        assert capped["code"] == "bad_frame" and "pixels" in capped["error"], capped
        assert c.app.state.body_budget.used == 0
