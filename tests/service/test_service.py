"""tactile-serve through the real app (Starlette TestClient): every HTTP endpoint, auth, bad inputs, queue-full,
readiness, and the one code path shared by /v1/predict, OIP infer and the WebSocket."""

from __future__ import annotations

import json
import logging
import os
import struct
import threading
import time
import zlib

import cv2
import numpy as np
import pytest

from service.serving_table import ServingTable
from support import AUTH, KEY, SENSORS, b64, frames, make_checkpoint, make_settings, running, wait_for
from tactile.frames import encode_png
from tactile.predictor import Predictor

# The settings must come from the test, not from the shell that runs it.
pytestmark = pytest.mark.usefixtures("no_tactile_env")


@pytest.fixture
def client(tmp_path, default_dir):
    with running(make_settings(tmp_path, default_dir)) as c:
        yield c


FR = frames(4, seed=1)


def png_claiming(width: int, height: int, depth: int = 8) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, depth, 0, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + chunk + struct.pack(">I", zlib.crc32(chunk)) + b"\x00" * 16


# ------------------------------------------------------------------------------------------------ start-up


def test_empty_store_is_seeded_with_default_model_and_sensors(client):
    models = client.get("/v1/models").json()
    assert [m["name"] for m in models] == ["default"]
    assert models[0]["aliases"] == {"latest": "1", "production": "1"}
    assert models[0]["status"] == "ready"
    sensors = client.get("/v1/sensors").json()
    assert [s["id"] for s in sensors] == SENSORS
    assert all(s["model"] == "default" and s["version"] == "1" and s["status"] == "ready" for s in sensors)
    ready = client.get("/v2/health/ready").json()
    assert ready["ready"] and ready["models"][0]["version"] == "1" and ready["seconds_to_ready"] > 0


def test_missing_default_model_is_logged_and_service_still_answers(tmp_path, caplog):
    caplog.set_level(logging.INFO)
    with running(make_settings(tmp_path, tmp_path / "nowhere")) as c:
        assert c.get("/v1/models").json() == []
        assert c.get("/v2/health/ready").json()["models"] == []
        r = c.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64(FR[:1])})
        assert r.status_code == 404 and "unknown sensor" in r.json()["error"]
    assert "no default checkpoint" in caplog.text


def test_ready_is_503_until_models_are_loaded_and_warmed(tmp_path, default_dir, monkeypatch):
    gate = threading.Event()
    original = ServingTable._load_blocking

    def gated(self, key):
        gate.wait(20)
        return original(self, key)

    monkeypatch.setattr(ServingTable, "_load_blocking", gated)
    with running(make_settings(tmp_path, default_dir), ready=False) as c:
        assert c.get("/v2/health/live").status_code == 200
        wait_for(lambda: c.get("/v2/health/ready").json()["loading"] == ["default:1"], what="loading default:1")
        r = c.get("/v2/health/ready")
        assert r.status_code == 503 and r.json()["ready"] is False
        assert c.get("/v2/models/default/ready").status_code == 503
        r = c.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64(FR[:1])})
        assert r.status_code == 503 and r.headers["Retry-After"] == "1" and "loading" in r.json()["error"]
        gate.set()
        wait_for(lambda: c.get("/v2/health/ready").status_code == 200, what="ready")
        assert c.get("/v2/models/default/ready").json() == {
            "name": "default",
            "ready": True,
            "version": "1",
            "status": "ready",
        }


# ------------------------------------------------------------------------------------------------ predict


def test_predict_json_and_multipart_agree_and_keep_input_order(client):
    blank = encode_png(np.zeros((64, 64), np.uint8))
    batch = [FR[0], blank, FR[1]]
    r = client.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64(batch)})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["sensor"] == "sim_tip_0" and body["model"] == "default" and body["version"] == "1"
    assert body["units"] == {"z": "mm", "Rx": "deg", "Ry": "deg", "Fx": "N", "Fy": "N", "Fz": "N"}
    assert len(body["predictions"]) == 3 and set(body["predictions"][0]) == set(body["units"])
    files = [("frames", (f"f{i}.png", f, "image/png")) for i, f in enumerate(batch)]
    r2 = client.post("/v1/predict", data={"sensor": "sim_tip_0"}, files=files)
    assert r2.status_code == 200, r2.text
    assert r2.json()["predictions"] == body["predictions"]  # same frames, same batch: bit-identical
    # Reversed input -> reversed output (each frame's answer stays with it).
    rev = client.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64(batch[::-1])}).json()["predictions"]
    # Batch composition may move a value by float32 rounding (~1e-7), far less than frames differ (> 1e-5).
    for a, b in zip(body["predictions"], rev[::-1]):
        for t in a:
            assert a[t] == pytest.approx(b[t], rel=0, abs=1e-6)
    p0, p1 = body["predictions"][0], body["predictions"][1]
    assert max(abs(p0[t] - p1[t]) for t in p0) > 1e-5  # the blank frame really gets a different answer


def test_colour_and_jpeg_frames_are_accepted(client):
    rng = np.random.default_rng(0)
    colour = encode_png(rng.integers(0, 255, (48, 48, 3), dtype=np.uint8))
    ok, jpg = cv2.imencode(".jpg", rng.integers(0, 255, (48, 48), dtype=np.uint8))
    r = client.post("/v1/predict", json={"sensor": "sim_tip_1", "frames": b64([colour, jpg.tobytes()])})
    assert r.status_code == 200, r.text
    assert len(r.json()["predictions"]) == 2


def test_http_predict_oip_infer_and_websocket_give_identical_numbers(client):
    for frame in FR[:3]:
        http = client.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64([frame])}).json()["predictions"][0]
        oip = client.post(
            "/v2/models/default/infer",
            json={
                "inputs": [{"name": "frames", "shape": [1], "datatype": "BYTES", "data": b64([frame])}],
                "parameters": {"sensor": "sim_tip_0"},
            },
        ).json()
        oip_values = {o["name"]: o["data"][0] for o in oip["outputs"] if o["name"] in http}
        with client.websocket_connect("/v1/stream?sensor=sim_tip_0") as ws:
            ws.send_bytes(frame)
            answer = ws.receive_json()
        assert answer["seq"] == 0 and answer["dropped"] == 0 and answer["sensor"] == "sim_tip_0"
        ws_values = {t: answer[t] for t in http}
        assert http == oip_values == ws_values
        # The trust fields agree too (the same frame, batch and model output).
        trust = client.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64([frame])}).json()["trust"][0]
        oip_trust = {o["name"]: o["data"][0] for o in oip["outputs"] if o["name"] not in http}
        assert answer["trust"] == trust
        assert oip_trust == {
            "ood_score": trust["ood_score"],
            "ood_level": trust["ood_level"],
            "out_of_range": ",".join(trust["out_of_range"]),
            "contact": trust["contact"],
        }


# ------------------------------------------------------------------------------------------------ OIP


def test_oip_infer_metadata_and_model_ready(client):
    body = {
        "id": "req-7",
        "inputs": [{"name": "frames", "shape": [2, 1], "datatype": "BYTES", "data": [[x] for x in b64(FR[:2])]}],
    }
    r = client.post("/v2/models/default/infer", json=body)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["model_name"] == "default" and out["model_version"] == "1" and out["id"] == "req-7"
    assert [o["name"] for o in out["outputs"]] == [
        "z",
        "Rx",
        "Ry",
        "Fx",
        "Fy",
        "Fz",
        "ood_score",
        "ood_level",
        "out_of_range",
        "contact",
    ]
    assert all(o["shape"] == [2] and len(o["data"]) == 2 for o in out["outputs"])
    assert [o["datatype"] for o in out["outputs"]] == ["FP32"] * 7 + ["BYTES", "BYTES", "BOOL"]
    assert out["outputs"][5]["parameters"] == {"unit": "N"}
    assert out["outputs"][9]["parameters"] == {"basis": "predicted_depth"}  # no sensor: no reference frame
    # Requested outputs only; explicit version path.
    body["outputs"] = [{"name": "Fz"}]
    r = client.post("/v2/models/default/versions/1/infer", json=body)
    assert [o["name"] for o in r.json()["outputs"]] == ["Fz"]
    meta = client.get("/v2/models/default").json()
    assert meta["versions"] == ["1"] and meta["inputs"][0]["datatype"] == "BYTES"
    assert [o["name"] for o in meta["outputs"]] == [
        "z",
        "Rx",
        "Ry",
        "Fx",
        "Fy",
        "Fz",
        "ood_score",
        "ood_level",
        "out_of_range",
        "contact",
    ]
    assert client.get("/v2/models/default/ready").status_code == 200
    assert client.get("/v2").json()["name"] == "tactile-serve"


@pytest.mark.parametrize(
    "inputs, status, needle",
    [
        ([{"name": "frames", "shape": [1], "datatype": "FP32", "data": [1.0]}], 400, "BYTES"),
        ([{"name": "frames", "shape": [3], "datatype": "BYTES", "data": ["aGk="]}], 400, "holds 3 elements"),
        ([{"name": "frames", "shape": [1], "datatype": "BYTES", "data": ["%%%"]}], 400, "not valid base64"),
        ([{"name": "frames", "shape": [1], "datatype": "BYTES", "data": [7]}], 400, "base64 string"),
        ([], 400, "exactly one input"),
        ([{"name": "frames", "shape": [1], "datatype": "BYTES", "data": ["aGVsbG8="]}], 422, "neither PNG nor JPEG"),
    ],
)
def test_oip_bad_requests(client, inputs, status, needle):
    r = client.post("/v2/models/default/infer", json={"inputs": inputs})
    assert r.status_code == status, r.text
    assert needle in r.json()["error"]


def test_oip_unknown_model_and_output(client):
    body = {"inputs": [{"name": "frames", "shape": [1], "datatype": "BYTES", "data": b64(FR[:1])}]}
    r = client.post("/v2/models/nope/infer", json=body)
    assert r.status_code == 404 and "nope" in r.json()["error"]
    assert client.get("/v2/models/nope/ready").status_code == 404
    assert client.post("/v2/models/default/versions/9/infer", json=body).status_code == 404
    r = client.post("/v2/models/default/infer", json={**body, "outputs": [{"name": "torque"}]})
    assert r.status_code == 400 and "torque" in r.json()["error"]
    r = client.post("/v2/models/default/infer", json={**body, "parameters": {"sensor": "ghost"}})
    assert r.status_code == 404


# ------------------------------------------------------------------------------------------------ models API


def test_models_detail(client):
    d = client.get("/v1/models/default").json()
    assert d["versions"] == ["1"] and d["default_version"] == "1" and d["status"] == "ready" and d["last_error"] is None
    assert d["architecture"]["arch"] == "simple_cnn" and d["architecture"]["config"]["image_size"] == 32
    assert {t["name"]: t["unit"] for t in d["targets"]} == {
        "z": "mm",
        "Rx": "deg",
        "Ry": "deg",
        "Fx": "N",
        "Fy": "N",
        "Fz": "N",
    }
    assert d["targets"][0]["range"] == [0.0, 5.0]
    assert "val_mae" in d["metrics"] and d["provenance"]["note"] == "untrained test checkpoint"
    assert d["loaded"][0]["version"] == "1" and set(d["loaded"][0]["sensors"]) == set(SENSORS)
    assert d["version_details"][0]["files"]["model.safetensors"]
    assert client.get("/v1/models/default?version=7").status_code == 404
    assert client.get("/v1/models/nope").status_code == 404


@pytest.mark.parametrize(
    "path", ["/v1/models/a..b", "/v1/models/..%2F..%2Fetc", "/v1/models/%2E%2E", "/v1/sensors/a..b"]
)
def test_path_traversal_names_are_refused(client, path):
    r = client.get(path)
    assert r.status_code in (400, 404), r.text
    assert r.headers["content-type"].startswith("application/json") and r.json()["error"]


def _upload(client, ckpt_dir, name="default", headers=AUTH, manifest_as_text=False, **fields):
    weights = (ckpt_dir / "model.safetensors").read_bytes()
    manifest = (ckpt_dir / "manifest.json").read_text()
    files = {"file": ("model.safetensors", weights, "application/octet-stream")}
    data = dict(fields)
    if manifest_as_text:
        data["manifest"] = manifest
    else:
        files["manifest"] = ("manifest.json", manifest, "application/json")
    return client.post(f"/v1/models/{name}/versions", files=files, data=data, headers=headers)


def test_upload_publishes_and_serves_new_version(client, tmp_path):
    ckpt = make_checkpoint(tmp_path / "v2", seed=5)
    r = _upload(client, ckpt)
    assert r.status_code == 201, r.text
    assert r.json()["version"] == "2" and r.json()["aliases"] == ["latest"]
    # latest -> 2 is served beside production -> 1, without a restart.
    wait_for(
        lambda: {v["version"] for v in client.get("/v1/models/default").json()["loaded"]} == {"1", "2"},
        what="v2 loaded",
    )
    r = client.post(
        "/v2/models/default/versions/2/infer",
        json={"inputs": [{"name": "f", "shape": [1], "datatype": "BYTES", "data": b64(FR[:1])}]},
    )
    assert r.status_code == 200 and r.json()["model_version"] == "2"
    # Manifest as a text field, a new model name, explicit aliases.
    r = _upload(client, ckpt, name="fingertip-b", manifest_as_text=True, aliases="latest,production")
    assert r.status_code == 201, r.text
    assert sorted(r.json()["aliases"]) == ["latest", "production"]
    wait_for(lambda: client.get("/v2/models/fingertip-b/ready").status_code == 200, what="fingertip-b ready")


def test_upload_refuses_bad_checkpoints(client, tmp_path, default_dir):
    bad = tmp_path / "bad"
    bad.mkdir()
    manifest = json.loads((default_dir / "manifest.json").read_text())
    (bad / "manifest.json").write_text(json.dumps(manifest))
    cases = {
        "pickle": b"\x80\x04\x95" + os.urandom(200),
        "truncated": (default_dir / "model.safetensors").read_bytes()[:500],
        "garbage": os.urandom(1000),
    }
    for why, payload in cases.items():
        (bad / "model.safetensors").write_bytes(payload)
        r = _upload(client, bad)
        assert r.status_code == 422, (why, r.text)
        assert r.json()["code"] == "verification_failed" and r.json()["error"]
    # Shapes that disagree with the manifest's config.
    wrong = json.loads(json.dumps(manifest))
    wrong["checkpoint"]["config"]["fc_units"] = 32
    (bad / "model.safetensors").write_bytes((default_dir / "model.safetensors").read_bytes())
    (bad / "manifest.json").write_text(json.dumps(wrong))
    r = _upload(client, bad)
    assert r.status_code == 422 and "shape" in r.json()["error"]
    # A manifest whose recorded hash disagrees with the file, or that names a file outside its version folder.
    (bad / "model.safetensors").write_bytes((default_dir / "model.safetensors").read_bytes())
    for files in ({"model.safetensors": "0" * 64}, {"../../etc/passwd": "0" * 64}):
        (bad / "manifest.json").write_text(json.dumps({**manifest, "files": files}))
        r = _upload(client, bad)
        assert r.status_code == 422 and r.json()["code"] == "verification_failed", (files, r.text)
    # Malformed manifest JSON, missing file, wrong content type, bad name.
    r = client.post(
        "/v1/models/default/versions", files={"file": ("m", b"x")}, data={"manifest": "{not json"}, headers=AUTH
    )
    assert r.status_code == 400 and "manifest is not valid JSON" in r.json()["error"]
    r = client.post("/v1/models/default/versions", files={"manifest": ("m.json", b"{}")}, headers=AUTH)
    assert r.status_code == 422 and "'file'" in r.json()["error"]
    r = client.post("/v1/models/default/versions", data={"manifest": "{}"}, headers=AUTH)  # urlencoded
    assert r.status_code == 415
    r = client.post("/v1/models/default/versions", json={"file": "x"}, headers=AUTH)
    assert r.status_code == 415
    r = _upload(client, default_dir, name="bad..name")
    assert r.status_code == 400 and "invalid model name" in r.json()["error"]
    assert client.get("/v1/models/default").json()["versions"] == ["1"]  # nothing was published


def test_alias_move(client, tmp_path):
    assert _upload(client, make_checkpoint(tmp_path / "v2", seed=3)).status_code == 201
    r = client.put("/v1/models/default/aliases/production", json={"version": "2"}, headers=AUTH)
    assert r.status_code == 200 and r.json() == {"name": "default", "alias": "production", "version": "2"}
    # The bare name (and the sensors on it) now serve version 2.
    wait_for(lambda: client.get("/v2/models/default/ready").json().get("version") == "2", what="default -> 2")
    wait_for(lambda: client.get("/v1/sensors/sim_tip_0").json()["version"] == "2", what="sensor on v2")
    assert client.put("/v1/models/default/aliases/production", json={"version": "9"}, headers=AUTH).status_code == 404
    assert client.put("/v1/models/default/aliases/7", json={"version": "1"}, headers=AUTH).status_code == 400
    assert (
        client.put(
            "/v1/models/default/aliases/canary", content=b"{oops", headers={**AUTH, "content-type": "application/json"}
        ).status_code
        == 400
    )
    assert client.put("/v1/models/default/aliases/canary", json={"ver": "1"}, headers=AUTH).status_code == 422
    assert client.put("/v1/models/ghost/aliases/canary", json={"version": "1"}, headers=AUTH).status_code == 404


# ------------------------------------------------------------------------------------------------ sensors API


def test_sensor_register_with_shift_score_then_served_then_deleted(client):
    body = {"id": "lab_tip_9", "model": "default:production", "notes": "new fingertip", "sample_frames": b64(FR[:3])}
    r = client.post("/v1/sensors", json=body, headers=AUTH)
    assert r.status_code == 201, r.text
    out = r.json()
    assert out["id"] == "lab_tip_9" and out["model"] == "default:production" and out["wanted_version"] == "1"
    assert out["shift"]["frames"] == 3 and out["shift"]["level"] in ("in-distribution", "shifted", "far")
    assert out["shift"]["score"] > 0
    assert client.post("/v1/sensors", json=body, headers=AUTH).status_code == 409
    wait_for(lambda: client.get("/v1/sensors/lab_tip_9").json()["status"] == "ready", what="new sensor ready")
    r = client.post("/v1/predict", json={"sensor": "lab_tip_9", "frames": b64(FR[:1])})
    assert r.status_code == 200 and r.json()["sensor"] == "lab_tip_9"
    # Replace with overrides (multipart, frames as files).
    r = client.post(
        "/v1/sensors",
        data={
            "id": "lab_tip_9",
            "model": "default:1",
            "replace": "true",
            "preprocess_overrides": json.dumps({"input_mode": "raw"}),
        },
        files=[("frames", ("a.png", FR[0], "image/png"))],
        headers=AUTH,
    )
    assert r.status_code == 201, r.text
    assert r.json()["preprocess_overrides"] == {"input_mode": "raw"} and r.json()["shift"]["frames"] == 1
    assert client.delete("/v1/sensors/lab_tip_9", headers=AUTH).status_code == 204
    assert client.delete("/v1/sensors/lab_tip_9", headers=AUTH).status_code == 404
    assert client.get("/v1/sensors/lab_tip_9").status_code == 404
    wait_for(
        lambda: client.post("/v1/predict", json={"sensor": "lab_tip_9", "frames": b64(FR[:1])}).status_code == 404,
        what="gone",
    )


@pytest.mark.parametrize(
    "body, status, needle",
    [
        ({"id": "x1", "model": "ghost"}, 404, "ghost"),
        ({"id": "x1", "model": "default:nope"}, 404, "no alias"),
        ({"id": "../etc", "model": "default"}, 400, "invalid sensor id"),
        ({"id": "x1", "model": "de/fault"}, 400, "invalid model name"),
        ({"id": "x1", "model": "default", "preprocess_overrides": {"thresh": [4, 2]}}, 422, "odd"),
        ({"id": "x1", "model": "default", "preprocess_overrides": {"colour": 1}}, 422, "colour"),
        ({"id": "x1", "model": "default", "sample_frames": ["AAAA"]}, 422, "neither PNG nor JPEG"),
        ({"id": "x1", "model": "default", "sample_frames": ["@@"]}, 400, "base64"),
        ({"id": "x1"}, 422, "model"),
        ({"id": "x1", "model": "default", "bogus": 1}, 422, "bogus"),
    ],
)
def test_sensor_register_bad_inputs(client, body, status, needle):
    r = client.post("/v1/sensors", json=body, headers=AUTH)
    assert r.status_code == status, r.text
    assert needle in r.json()["error"] or needle in json.dumps(r.json().get("details"))
    assert client.get("/v1/sensors/x1").status_code == 404  # nothing half-registered


# ------------------------------------------------------------------------------------------------ auth

MUTATING = [
    ("post", "/v1/models/default/versions", {"files": {"file": ("m", b"x"), "manifest": ("m.json", b"{}")}}),
    ("put", "/v1/models/default/aliases/production", {"json": {"version": "1"}}),
    ("post", "/v1/sensors", {"json": {"id": "auth_tip", "model": "default"}}),
    ("delete", "/v1/sensors/sim_tip_2", {}),
]


@pytest.mark.parametrize("method, path, kw", MUTATING)
def test_auth_missing_wrong_and_accepted_key(client, method, path, kw, caplog):
    caplog.set_level(logging.DEBUG)
    call = getattr(client, method)
    r = call(path, **kw)
    assert r.status_code == 401 and r.headers["WWW-Authenticate"] == "Bearer"
    wrong = "wrong-key-0000"
    for headers in ({"Authorization": f"Bearer {wrong}"}, {"X-API-Key": wrong}):
        r = call(path, headers=headers, **kw)
        assert r.status_code == 403, r.text
        assert wrong not in r.text and KEY not in r.text
    r = call(path, headers={"X-API-Key": KEY}, **kw)
    assert r.status_code not in (401, 403), r.text  # past auth (the upload itself is then refused as invalid: 422)
    assert KEY not in r.text
    assert KEY not in caplog.text and wrong not in caplog.text


def test_no_key_configured_refuses_mutations_and_says_how(tmp_path, default_dir):
    with running(make_settings(tmp_path, default_dir, api_key=None)) as c:
        for method, path, kw in MUTATING:
            r = getattr(c, method)(path, headers=AUTH, **kw)
            assert r.status_code == 403 and "TACTILE_API_KEY" in r.json()["error"], r.text
        assert c.get("/v1/sensors").status_code == 200  # reading needs no key


# ------------------------------------------------------------------------------------------------ bad inputs


def _hostile_frames() -> dict[str, bytes]:
    png = FR[0]
    ok, jpg = cv2.imencode(".jpg", np.full((40, 40), 128, np.uint8))
    return {
        "empty": b"",
        "random bytes": os.urandom(300),
        "truncated png": png[: len(png) // 2],
        "truncated jpeg": jpg.tobytes()[:200],
        "png header only": png[:40],
        "60000x60000 png": png_claiming(60000, 60000),
        "zero-size png": png_claiming(0, 10),
        "16-bit png": encode_png(np.full((20, 20), 40000, np.uint16)),
    }


@pytest.mark.parametrize("kind", list(_hostile_frames()))
def test_hostile_frames_get_422_quickly(client, kind):
    frame = _hostile_frames()[kind]
    t0 = time.perf_counter()
    r = client.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64([FR[1], frame])})
    assert r.status_code == 422, (kind, r.text)
    assert r.json()["code"] == "bad_frame" and r.json()["error"].startswith("frame 1:")
    r = client.post("/v1/predict", data={"sensor": "sim_tip_0"}, files=[("frames", ("f.png", frame, "image/png"))])
    assert r.status_code == 422, (kind, r.text)
    assert time.perf_counter() - t0 < 5


def test_request_shape_errors(client):
    s = client.app.state.settings
    too_many = b64(FR[:1]) * (s.max_frames_per_request + 1)
    r = client.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": too_many})
    assert r.status_code == 413 and "limit" in r.json()["error"]
    files = [("frames", (f"{i}.png", FR[0], "image/png")) for i in range(s.max_frames_per_request + 1)]
    assert client.post("/v1/predict", data={"sensor": "sim_tip_0"}, files=files).status_code == 413
    r = client.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": ["###"]})
    assert r.status_code == 400 and "frames[0] is not valid base64" in r.json()["error"]
    r = client.post("/v1/predict", content=b'{"sensor": ', headers={"content-type": "application/json"})
    assert r.status_code == 400 and "not valid JSON" in r.json()["error"]
    assert client.post("/v1/predict", json=[1, 2]).status_code == 400
    assert client.post("/v1/predict", json={"frames": []}).status_code == 422
    assert client.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": []}).status_code == 422
    assert client.post("/v1/predict", data={"sensor": "sim_tip_0"}, files=[]).status_code in (415, 422)
    r = client.post("/v1/predict", json={"sensor": "ghost", "frames": b64(FR[:1])})
    assert r.status_code == 404 and "unknown sensor" in r.json()["error"]
    r = client.post("/v1/predict", json={"sensor": "../../etc/passwd", "frames": b64(FR[:1])})
    assert r.status_code == 400
    r = client.post("/v1/predict", content=b"x", headers={"content-type": "text/plain"})
    assert r.status_code == 415
    assert client.get("/v1/nothing-here").status_code == 404
    assert client.delete("/v1/predict").status_code == 405


def test_oversized_bodies_refused_before_reading(tmp_path, default_dir):
    with running(make_settings(tmp_path, default_dir, max_body_bytes=4096)) as c:
        r = c.post("/v1/predict", content=b"{" + b" " * 10000 + b"}", headers={"content-type": "application/json"})
        assert r.status_code == 413 and "limit is 4096" in r.json()["error"]

        def chunks():  # no Content-Length: counted as it streams
            for _ in range(10):
                yield b" " * 1000

        r = c.post("/v1/predict", content=chunks(), headers={"content-type": "application/json"})
        assert r.status_code == 413
        r = c.post(
            "/v1/predict",
            data={"sensor": "sim_tip_0"},
            files=[("frames", ("big.png", b"\x89PNG" + b"0" * 9000, "image/png"))],
        )
        assert r.status_code == 413
        assert c.get("/v2/health/live").status_code == 200


def test_queue_full_gets_503_with_retry_after(tmp_path, default_dir, monkeypatch):
    gate = threading.Event()
    gate.set()
    original = Predictor.serve_processed

    def gated(self, images):
        gate.wait(20)
        return original(self, images)

    monkeypatch.setattr(Predictor, "serve_processed", gated)
    settings = make_settings(tmp_path, default_dir, queue_size=4, max_frames_per_request=4, max_batch_size=1)
    with running(settings) as c:
        gate.clear()
        results = {}

        def post(tag, n):
            results[tag] = c.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64(FR[:1] * n)})

        a = threading.Thread(target=post, args=("a", 1))
        a.start()
        batcher = c.app.state.table.snapshot.models[("default", "1")].batcher
        time.sleep(0.2)  # "a" is now inside the (blocked) model call
        b = threading.Thread(target=post, args=("b", 4))
        b.start()
        wait_for(lambda: batcher.depth == 4, what="queue full")
        r = c.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64(FR[:1])})
        assert r.status_code == 503 and r.headers["Retry-After"] == "1"
        assert r.json()["code"] == "queue_full"
        metrics = c.get("/metrics").text
        assert 'tactile_queue_depth{model="default:1"} 4.0' in metrics
        gate.set()
        a.join(20)
        b.join(20)
        assert results["a"].status_code == 200 and results["b"].status_code == 200
        assert len(results["b"].json()["predictions"]) == 4
        assert 'tactile_queue_full_total{model="default:1"} 1.0' in c.get("/metrics").text


def test_unexpected_error_is_json_500_and_worker_survives(client, monkeypatch):
    def boom(self, values):
        raise RuntimeError("simulated bug")

    monkeypatch.setattr(Predictor, "to_dicts", boom)
    r = client.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64(FR[:1])})
    assert r.status_code == 500 and r.json()["code"] == "internal_error" and "incident" in r.json()["error"]
    monkeypatch.undo()
    assert client.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64(FR[:1])}).status_code == 200


# ------------------------------------------------------------------------------------------------ metrics


def test_metrics_exposes_requests_batches_versions(client):
    client.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64(FR[:2])})
    client.post("/v1/predict", json={"sensor": "ghost", "frames": b64(FR[:1])})
    text = client.get("/metrics").text
    assert 'tactile_requests_total{endpoint="/v1/predict",method="POST",status="200"} 1.0' in text
    assert 'tactile_requests_total{endpoint="/v1/predict",method="POST",status="404"} 1.0' in text
    assert 'tactile_request_latency_seconds_count{endpoint="/v1/predict",method="POST"} 2.0' in text
    assert 'tactile_batch_size_count{model="default:1"}' in text
    assert 'tactile_frames_total{model="default:1",priority="batch"} 2.0' in text
    assert 'tactile_model_loaded_info{model="default",version="1"} 1.0' in text
    for name in ("tactile_queue_depth", "tactile_dropped_frames", "tactile_reload_failures", "tactile_ws_connections"):
        assert f"# TYPE {name}" in text


def test_openapi_documents_every_endpoint(client):
    paths = client.get("/openapi.json").json()["paths"]
    for p in [
        "/v2/health/live",
        "/v2/health/ready",
        "/v2/models/{name}/ready",
        "/v2/models/{name}/infer",
        "/v2/models/{name}",
        "/v1/models",
        "/v1/models/{name}",
        "/v1/models/{name}/versions",
        "/v1/models/{name}/aliases/{alias}",
        "/v1/sensors",
        "/v1/sensors/{sensor_id}",
        "/v1/predict",
        "/metrics",
    ]:
        assert p in paths, p
    assert "multipart/form-data" in paths["/v1/predict"]["post"]["requestBody"]["content"]


def test_seeding_failure_is_reported_and_not_ready(tmp_path, default_dir):
    broken = tmp_path / "broken_default"
    broken.mkdir()
    (broken / "manifest.json").write_text((default_dir / "manifest.json").read_text())
    (broken / "model.safetensors").write_bytes(b"\x80\x04 pickle, not safetensors")
    with running(make_settings(tmp_path, broken), ready=False) as c:
        wait_for(lambda: c.get("/v2/health/ready").json()["error"], what="seeding error reported")
        r = c.get("/v2/health/ready")
        assert r.status_code == 503 and "seeding the store failed" in r.json()["error"]
        assert c.get("/v2/health/live").status_code == 200
        assert c.get("/v1/models").json() == []


def test_cli_refuses_an_unusable_store(tmp_path, capsys):
    from service.cli import main

    (tmp_path / "file").write_text("not a folder")
    with pytest.raises(SystemExit) as e:
        main(["--store", str(tmp_path / "file" / "store")])
    assert e.value.code == 2 and "cannot create model store" in capsys.readouterr().err
