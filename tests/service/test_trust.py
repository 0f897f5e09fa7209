"""Trust in every answer: per-frame out-of-distribution score, out-of-range targets and the contact flag, on
/v1/predict, OIP infer and the WebSocket stream, with a tiny model trained here on simulated frames."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest
import torch

from support import AUTH, b64, bad_frames, make_checkpoint, make_settings, running, wait_for
from tactile.checkpoint import read_manifest, save_checkpoint
from tactile.frames import decode_frame, encode_png
from tactile.models import create_model, list_models
from tactile.predictor import Predictor
from tactile.sim import Fingertip, render_frames, sample_poses
from tactile.trust import CONTACT_CHANGE, assess

pytestmark = pytest.mark.usefixtures("no_tactile_env")

SIZE = 32


@pytest.fixture(scope="module")
def sim_model(tmp_path_factory):
    """A folder like service/default_model/: simple_cnn_lite trained for 8 epochs on 300 simulated frames of
    one fingertip (its reference: 210 training and 90 held-out frames), serving sensor sim_tip_0."""
    from tactile.dataset import merged_target_spec
    from tactile.sim.generate import generate
    from training.trainer import TrainConfig, fit, load_folders, make_parts

    root = tmp_path_factory.mktemp("trust")
    generate(root / "data", n_sensors=1, per_sensor=300, seed=0, workers=1, progress=False)
    folders = load_folders([root / "data" / "sim_tip_0"], size=SIZE)
    train, val = make_parts(folders, 0.3, 0)
    cfg = TrainConfig(arch="simple_cnn_lite", epochs=8, batch_size=32, progress=False, threads=1)
    res = fit(cfg, train, val, merged_target_spec(folders), folders[0].preprocess)
    out = save_checkpoint(res.model, res.meta, root / "model")
    (out / "sensors.json").write_text(json.dumps([{"id": "sim_tip_0", "model": "default"}]))
    return out, Fingertip.from_json(root / "data" / "sim_tip_0" / "sensor.json")


@pytest.fixture(scope="module")
def sim_client(sim_model, tmp_path_factory):
    with running(make_settings(tmp_path_factory.mktemp("store"), sim_model[0])) as c:
        yield c


def _oip(client, frames, sensor="sim_tip_0", outputs=None):
    body = {
        "inputs": [{"name": "frames", "shape": [len(frames)], "datatype": "BYTES", "data": b64(frames)}],
        "parameters": {"sensor": sensor},
    }
    if outputs:
        body["outputs"] = [{"name": o} for o in outputs]
    r = client.post("/v2/models/default/infer", json=body)
    assert r.status_code == 200, r.text
    return r.json()


def _ws(client, frames, sensor="sim_tip_0"):
    answers = []
    with client.websocket_connect(f"/v1/stream?sensor={sensor}") as ws:
        for f in frames:
            ws.send_bytes(f)
            answers.append(ws.receive_json())
    return answers


def _sim_frames(tip, n, seed, z=None):
    poses = sample_poses(np.random.default_rng(seed), n)
    if z is not None:
        poses[:, 0] = z
    return [encode_png(f) for f in render_frames(tip, poses, rng=seed + 1)]


def test_bad_frames_are_flagged_on_every_transport(sim_client, sim_model):
    tip = sim_model[1]
    good = _sim_frames(tip, 10, seed=11)
    bad = bad_frames()
    frames = [*good, *bad.values()]

    http = sim_client.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64(frames)}).json()["trust"]
    oip = {o["name"]: o for o in _oip(sim_client, frames)["outputs"]}
    ws = [a["trust"] for a in _ws(sim_client, frames)]
    for name, levels, scores in (
        ("http", [t["ood_level"] for t in http], [t["ood_score"] for t in http]),
        ("oip", oip["ood_level"]["data"], oip["ood_score"]["data"]),
        ("ws", [t["ood_level"] for t in ws], [t["ood_score"] for t in ws]),
    ):
        # Fresh frames of the training fingertip: 'shifted' is above the 99th percentile of held-out frames, so
        # nearly all of them are in distribution (one of ten allowed for that 1 %, and the 90-frame calibration).
        assert sum(lv == "in-distribution" for lv in levels[: len(good)]) >= 9, (name, levels, scores)
        for kind, level, score in zip(bad, levels[len(good) :], scores[len(good) :]):
            assert level in ("shifted", "far"), (name, kind, level, score)
            assert score > max(scores[: len(good)]), (name, kind, score)
    # The three transports agree frame by frame (batch composition may move a score in the 4th decimal).
    assert [t["ood_level"] for t in http] == oip["ood_level"]["data"]
    assert np.allclose([t["ood_score"] for t in http], oip["ood_score"]["data"], atol=2e-4)
    assert np.allclose([t["ood_score"] for t in http], [t["ood_score"] for t in ws], atol=2e-4)


def test_reference_frame_at_registration_decides_contact(sim_client, sim_model, tmp_path):
    tip = sim_model[1]
    no_contact = encode_png(render_frames(tip, np.array([[-3.0, 0, 0, 0, 0, 0]]), rng=5)[0])
    pressed = _sim_frames(tip, 3, seed=21, z=3.0)
    untouched = [encode_png(f) for f in render_frames(tip, np.tile([[-3.0, 0, 0, 0, 0, 0]], (2, 1)), rng=6)]

    # Without a reference frame contact comes from the predicted depth, and says so.
    t = sim_client.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64(pressed[:1])}).json()["trust"][0]
    assert t["contact_basis"] == "predicted_depth" and "no reference frame" in t["contact_reason"]

    body = {"id": "tip_ref", "model": "default", "reference_frame": base64.b64encode(no_contact).decode()}
    r = sim_client.post("/v1/sensors", json=body, headers=AUTH)
    assert r.status_code == 201, r.text
    assert r.json()["has_reference_frame"] is True
    stored = sim_client.app.state.store.get_sensor("tip_ref").reference_frame
    img = decode_frame(base64.b64decode(stored))
    assert img.shape == (SIZE, SIZE)  # stored processed, at the model's input size
    wait_for(lambda: sim_client.get("/v1/sensors/tip_ref").json()["status"] == "ready", what="tip_ref ready")

    frames = [*untouched, *pressed]
    http = sim_client.post("/v1/predict", json={"sensor": "tip_ref", "frames": b64(frames)}).json()["trust"]
    ws = [a["trust"] for a in _ws(sim_client, frames, "tip_ref")]
    oip = _oip(sim_client, frames, "tip_ref", outputs=["contact"])
    for trust in (http, ws):
        assert [t["contact"] for t in trust] == [False, False, True, True, True]
        assert all(t["contact_basis"] == "reference_frame" and t["contact_reason"] is None for t in trust)
        assert all(t["contact_score"] <= CONTACT_CHANGE for t in trust[:2])
    assert oip["outputs"] == [
        {
            "name": "contact",
            "shape": [5],
            "datatype": "BOOL",
            "parameters": {"basis": "reference_frame"},
            "data": [False, False, True, True, True],
        }
    ]

    # Multipart: the reference frame as a file part; a bad one is a 422 naming it.
    r = sim_client.post(
        "/v1/sensors",
        data={"id": "tip_ref2", "model": "default"},
        files=[("reference_frame", ("ref.png", no_contact, "image/png"))],
        headers=AUTH,
    )
    assert r.status_code == 201 and r.json()["has_reference_frame"] is True, r.text
    r = sim_client.post(
        "/v1/sensors",
        json={"id": "tip_bad", "model": "default", "reference_frame": base64.b64encode(b"nope").decode()},
        headers=AUTH,
    )
    assert r.status_code == 422 and "reference_frame" in r.json()["error"], r.text
    r = sim_client.post(
        "/v1/sensors",
        data={"id": "tip_bad", "model": "default"},
        headers=AUTH,
        files=[
            ("reference_frame", ("a.png", no_contact, "image/png")),
            ("reference_frame", ("b.png", no_contact, "image/png")),
        ],
    )
    assert r.status_code == 422 and "reference_frame" in r.json()["error"], r.text
    r = sim_client.post(
        "/v1/sensors", json={"id": "tip_bad", "model": "default", "reference_frame": "@@"}, headers=AUTH
    )
    assert r.status_code == 400 and "reference_frame" in r.json()["error"], r.text
    assert sim_client.get("/v1/sensors/tip_bad").status_code == 404


def test_checkpoint_without_reference_still_answers_with_reasons(tmp_path):
    ckpt = make_checkpoint(tmp_path / "ckpt", size=SIZE)
    manifest = json.loads((ckpt / "manifest.json").read_text())
    meta = read_manifest(manifest).model_copy(update={"reference": {}})
    model = create_model(meta.arch, **meta.config)
    from safetensors.torch import load_file

    model.load_state_dict(load_file(ckpt / "model.safetensors"))
    old = save_checkpoint(model, meta, tmp_path / "old")
    (old / "sensors.json").write_text(json.dumps([{"id": "sim_tip_0", "model": "default"}]))
    frames = bad_frames(64, 64)
    with running(make_settings(tmp_path, old)) as c:
        r = c.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64(list(frames.values()))})
        assert r.status_code == 200, r.text
        for t in r.json()["trust"]:
            assert (
                t["ood_score"] is None
                and t["ood_level"] is None
                and "no distribution-shift reference" in t["ood_reason"]
            )
            assert t["contact_basis"] == "predicted_depth" and isinstance(t["contact"], bool)
        out = _oip(c, list(frames.values()))
        names = [o["name"] for o in out["outputs"]]
        assert names == ["z", "Rx", "Ry", "Fx", "Fy", "Fz", "out_of_range", "contact"]
        assert "no distribution-shift reference" in out["parameters"]["ood_unavailable"]
        answer = _ws(c, list(frames.values())[:1])[0]
        assert "z" in answer and answer["trust"]["ood_score"] is None and answer["trust"]["ood_reason"]


def test_default_model_flags_bad_frames_and_passes_its_own_fingertips(tmp_path):
    """Per-frame trust and the registration score on the shipped model: frames of its own simulated fingertips are
    in distribution, black / white / noise / phone-like frames are not (bench/trust_check.py measures the scores)."""
    from service.settings import Settings
    from support import KEY
    from tactile.sim import hand_fingertips

    settings = Settings(store=tmp_path / "store", reload_poll_s=0.2, log_json=True, api_key=KEY)
    tip = {t.id: t for t in hand_fingertips(5, 0)}["sim_tip_1"]
    good = [encode_png(im) for im in render_frames(tip, sample_poses(np.random.default_rng(3), 16), rng=4)]
    bad = bad_frames()
    with running(settings) as client:
        r = client.post("/v1/predict", json={"sensor": "sim_tip_1", "frames": b64([*good, *bad.values()])})
        assert r.status_code == 200, r.text
        trust = r.json()["trust"]
        assert sum(t["ood_level"] == "in-distribution" for t in trust[:16]) >= 15, trust[:16]
        for kind, t in zip(bad, trust[16:]):
            assert t["ood_level"] in ("shifted", "far"), (kind, t)
        assert all(t["contact"] and t["contact_basis"] == "predicted_depth" for t in trust[:16])

        body = {"id": "lab_tip", "model": "default:production", "sample_frames": b64(good)}
        shift = client.post("/v1/sensors", json=body, headers=AUTH).json()["shift"]
        assert shift["level"] == "in-distribution" and shift["details"]["method"] == "mean-embedding", shift
        body = {**body, "replace": True, "sample_frames": b64(list(bad.values()))}
        shift = client.post("/v1/sensors", json=body, headers=AUTH).json()["shift"]
        assert shift["level"] in ("shifted", "far"), shift


# ------------------------------------------------------------------------------------------------ core


def test_every_architecture_splits_into_features_and_head():
    """serve_processed runs features once and the head on them; that is the model only if forward = head(features)."""
    from tactile.predictor import _split

    torch.manual_seed(0)
    for name in list_models():
        if name not in ("simple_cnn", "simple_cnn_lite", "tacvit_test"):
            continue  # the big TacViT presets are the same class as tacvit_test
        size = 32
        model = create_model(name, num_targets=3, image_size=size).eval()
        x = torch.rand(2, 1, size, size)
        features, head = _split(model)
        with torch.inference_mode():
            assert torch.equal(head(features(x)), model(x)), name


def test_serve_processed_is_one_model_call_with_the_embedding_distance(tmp_path):
    ckpt = make_checkpoint(tmp_path / "c", size=SIZE)
    p = Predictor.from_files(ckpt, ckpt / "manifest.json")
    rng = np.random.default_rng(0)
    imgs = (rng.random((5, SIZE, SIZE)) > 0.6).astype(np.uint8) * 255
    calls = []
    conv = p.model.conv
    hook = conv.register_forward_hook(lambda *a: calls.append(1))
    out = p.serve_processed(imgs)
    hook.remove()
    assert len(calls) == 1  # the convolutions ran once for targets and embedding together
    assert np.array_equal(out[:, :-1], p.predict_processed(imgs))
    expected = p._distances(p.embed_processed(imgs), p.meta.reference)
    assert np.allclose(out[:, -1], expected, rtol=1e-5)
    # channels-last: the same fp32 arithmetic in another order; bf16 precisions serve through the fp32 model, since
    # bf16 embeddings would move the distances (by up to 25 % on this model).
    for kw in ({"channels_last": True}, {"precision": "bf16-weights"}, {"precision": "bf16"}):
        fast = Predictor.from_files(ckpt, ckpt / "manifest.json", **kw).serve_processed(imgs)
        assert np.allclose(fast[:, -1], expected, rtol=1e-5), kw


def test_assess_flags_targets_outside_the_declared_ranges(tmp_path):
    ckpt = make_checkpoint(tmp_path / "c", size=SIZE)
    p = Predictor.from_files(ckpt, ckpt / "manifest.json")
    # ranges: z 0..5, Rx/Ry -15..15, Fx/Fy -2..2, Fz 0..10 (support.RANGES)
    values = np.array([[1.0, 0, 0, 0, 0, 1], [5.5, -20, 0, 0, 2.5, 1], [-0.1, 0, 0, 0, 0, 10.0]])
    processed = np.zeros((3, SIZE, SIZE), np.uint8)
    trust = assess(p, processed, values, np.ones(3))
    assert [t.out_of_range for t in trust] == [[], ["z", "Rx", "Fy"], ["z"]]
    # No reference frame: contact from the predicted depth against the low end of z's range (0 mm here).
    assert [t.contact for t in trust] == [True, True, False]
    assert all(t.contact_basis == "predicted_depth" for t in trust)
    # A reference frame of another model's size is not used, and the reason says so.
    from tactile.trust import decode_reference_frame

    ref, why = decode_reference_frame(base64.b64encode(encode_png(np.zeros((64, 64), np.uint8))).decode(), SIZE)
    assert ref is None and "64x64" in why
    trust = assess(p, processed, values, np.ones(3), ref, why)
    assert trust[0].contact_basis == "predicted_depth" and "64x64" in trust[0].contact_reason
