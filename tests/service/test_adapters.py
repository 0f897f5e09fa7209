"""Calibrated sensors served as adapters on one backbone, through the real app.

* one loaded backbone serves every adapter bound to it; a batch mixes frames of several adapters and of the
  backbone itself, and each answer equals the adapter merged into a plain model;
* adapters are evicted under the memory budget (LRU) and load again on their next frame, still exact;
* an adapter that cannot apply to the backbone never takes the sensor's traffic.
"""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest
import torch
from safetensors.torch import save

from model_store import ModelStore, SensorRecord
from service.domain import Priority
from support import b64, frames, make_settings, running, wait_for
from tactile.calibration import ADAPTER_FORMAT, load_version, validate_adapter
from tactile.checkpoint import validate_checkpoint
from tactile.frames import decode_frame
from tactile.predictor import Predictor

pytestmark = pytest.mark.usefixtures("no_tactile_env")

FR = frames(3, seed=21)


def _adapter(store: ModelStore, kinds: set[str], seed: int) -> tuple[dict, dict]:
    """Plausible random tensors of each kind, on the default test checkpoint (simple_cnn, 32 px)."""
    g = torch.Generator().manual_seed(seed)
    from safetensors.torch import load

    sd = load(store.weights_bytes("default", "1"))
    cfg: dict = {"format": ADAPTER_FORMAT, "kind": "cnn"}
    ten: dict = {}
    bns = sorted({k.rsplit(".", 1)[0] for k in sd if k.endswith("running_mean")})
    if "bn_stats" in kinds:
        cfg["bn_stats"] = True
        for n in bns:
            c = sd[f"{n}.running_mean"].shape[0]
            ten[f"{n}.running_mean"] = torch.randn(c, generator=g) * 0.3
            ten[f"{n}.running_var"] = torch.rand(c, generator=g) * 2 + 0.3
    if "convs" in kinds:
        cfg["convs"] = ["conv.8"]
        ten["conv.8.weight"] = sd["conv.8.weight"] * (1 + 0.3 * torch.randn(sd["conv.8.weight"].shape, generator=g))
    if "head" in kinds:
        cfg["head"] = True
        ten["out.weight"] = sd["out.weight"] + 0.5 * torch.randn(sd["out.weight"].shape, generator=g)
        ten["out.bias"] = 0.5 * torch.randn(6, generator=g)
    if "affine" in kinds:
        cfg["affine"] = True
        ten["affine.weight"] = torch.eye(6) + 0.3 * torch.randn(6, 6, generator=g)
        ten["affine.bias"] = 0.3 * torch.randn(6, generator=g)
    return cfg, ten


def _publish_adapter(store: ModelStore, sensor: str, cfg: dict, ten: dict, parent_sha256: str | None = None):
    pinfo = store.resolve("default:1")
    manifest = {
        "checkpoint": store.manifest("default", "1")["checkpoint"],
        "adapter": {
            "format": ADAPTER_FORMAT,
            "kind": cfg["kind"],
            "parent": "default:1",
            "parent_sha256": parent_sha256 or pinfo.files["model.safetensors"],
            "sensor": sensor,
            "config": cfg,
        },
    }
    blob = save({k: v.contiguous() for k, v in ten.items()})
    check = validate_adapter(store) if parent_sha256 is None else None
    return store.publish(f"cal-{sensor}", blob, manifest, parent="default:1", aliases=("latest",), validate=check)


KINDS = {"sim_tip_0": {"bn_stats", "head"}, "sim_tip_1": {"affine"}, "sim_tip_2": {"convs", "bn_stats"}}


def _store_with_adapters(settings) -> ModelStore:
    store = ModelStore(settings.store)
    manifest = json.loads((settings.default_model_dir / "manifest.json").read_text())
    store.publish(
        "default",
        settings.default_model_dir / "model.safetensors",
        manifest,
        aliases=("latest", "production"),
        validate=validate_checkpoint,
    )
    for i, (sensor, kinds) in enumerate(KINDS.items()):
        _publish_adapter(store, sensor, *_adapter(store, kinds, seed=i))
        store.put_sensor(SensorRecord(id=sensor, model=f"cal-{sensor}"))  # follows the adapter model's latest
    store.put_sensor(SensorRecord(id="plain_tip", model="default"))
    return store


def _merged(store: ModelStore, ref: str, frame: bytes) -> np.ndarray:
    name, _, version = ref.partition(":")
    model, meta, _ = load_version(store, name, version)
    return Predictor(model, meta).predict([decode_frame(frame)])[0]


def _values(answer: dict) -> np.ndarray:
    return np.array([answer[t] for t in ("z", "Rx", "Ry", "Fx", "Fy", "Fz")])


def test_one_backbone_serves_mixed_batches_that_equal_the_merged_models(tmp_path, default_dir):
    # A wide batching window: frames sent together are batched together.
    settings = make_settings(tmp_path, default_dir, max_batch_wait_ms=50.0)
    store = _store_with_adapters(settings)
    with running(settings) as c:
        ready = c.get("/v2/health/ready").json()
        assert [(m["model"], m["version"]) for m in ready["models"]] == [("default", "1")]  # one backbone
        loaded = c.get("/v1/models/default").json()["loaded"]
        assert loaded[0]["adapters"] == sorted(f"cal-{s}:1" for s in KINDS)
        cal = c.get("/v1/models/cal-sim_tip_0").json()["loaded"]
        assert cal[0]["adapter_of"] == "default:1" and cal[0]["resident"] and cal[0]["sensors"] == ["sim_tip_0"]

        version = c.app.state.table.snapshot.models[("default", "1")]
        calls: list[list] = []
        real = version.batcher._predict

        def recording(images, adapters=None):
            calls.append(list(adapters) if adapters is not None else [None] * len(images))
            return real(images) if adapters is None else real(images, adapters)

        version.batcher._predict = recording
        # Every sensor's frames on one hand socket, sent back to back: batches mix adapters and the backbone.
        sensors = [*KINDS, "plain_tip"]
        with c.websocket_connect("/v1/stream") as ws:
            for f in FR:
                for s in sensors:
                    ws.send_bytes(bytes([len(s)]) + s.encode() + f)
            answers = [ws.receive_json() for _ in range(len(FR) * len(sensors))]
        assert any(len(set(call)) >= 3 for call in calls), calls  # a batch of several adapters (and the backbone)
        by = {(a["sensor"], a["seq"]): a for a in answers}
        for s in sensors:
            ref = f"cal-{s}:1" if s in KINDS else "default:1"
            for seq, f in enumerate(FR):
                a = by[(s, seq)]
                assert (a["model"], a["version"]) == tuple(ref.split(":")), a
                np.testing.assert_allclose(_values(a), _merged(store, ref, f), rtol=1e-4, atol=1e-4)
        # HTTP answers the same.
        r = c.post("/v1/predict", json={"sensor": "sim_tip_2", "frames": b64(FR[:1])}).json()
        np.testing.assert_allclose(_values(r["predictions"][0]), _merged(store, "cal-sim_tip_2:1", FR[0]), atol=1e-4)
        metrics = c.get("/metrics").text
        assert 'tactile_adapters{model="default:1"} 3.0' in metrics
        assert 'tactile_adapter_loads_total{model="default:1"} 3.0' in metrics


def test_adapters_are_evicted_under_the_budget_and_load_again_exactly(tmp_path, default_dir):
    settings = make_settings(tmp_path, default_dir, adapter_memory_mib=1e-6)  # room for none beside the one in use
    store = _store_with_adapters(settings)
    with running(settings) as c:
        for _ in range(2):
            for s in KINDS:
                r = c.post("/v1/predict", json={"sensor": s, "frames": b64(FR[:1])})
                assert r.status_code == 200, r.text
                np.testing.assert_allclose(
                    _values(r.json()["predictions"][0]), _merged(store, f"cal-{s}:1", FR[0]), rtol=1e-4, atol=1e-4
                )
        version = c.app.state.table.snapshot.models[("default", "1")]
        assert len(version.adapters()) == 1  # only the last one used
        metrics = c.get("/metrics").text
        evictions = float(metrics.split('tactile_adapter_evictions_total{model="default:1"} ')[1].split()[0])
        misses = float(metrics.split('tactile_adapter_misses_total{model="default:1"} ')[1].split()[0])
        assert evictions >= 6 and misses >= 6, (evictions, misses)
        resident = {m["version"]: m["resident"] for m in c.get("/v1/models/cal-sim_tip_0").json()["loaded"]}
        assert resident == {"1": False}


def test_an_adapter_that_cannot_apply_never_takes_the_sensors_traffic(tmp_path, default_dir):
    settings = make_settings(tmp_path, default_dir)
    store = _store_with_adapters(settings)
    with running(settings) as c:
        good = c.post("/v1/predict", json={"sensor": "sim_tip_1", "frames": b64(FR[:1])}).json()
        assert good["model"] == "cal-sim_tip_1" and good["version"] == "1"
        # Version 2, fitted on other parent weights (published without the store's check), moves latest.
        _publish_adapter(
            ModelStore(settings.store), "sim_tip_1", *_adapter(store, {"affine"}, seed=9), parent_sha256="0" * 64
        )
        wait_for(lambda: c.get("/v1/sensors/sim_tip_1").json().get("error"), what="the refusal reported")
        sensor = c.get("/v1/sensors/sim_tip_1").json()
        assert sensor["wanted_version"] == "2" and "fitted on" in sensor["error"], sensor
        r = c.post("/v1/predict", json={"sensor": "sim_tip_1", "frames": b64(FR[:1])}).json()
        assert r["model"] == "cal-sim_tip_1" and r["version"] == "1" and r["predictions"] == good["predictions"]


def test_served_version_infer_mixes_adapters_in_one_model_call(tmp_path, default_dir):
    """The same through ServedVersion.infer directly: concurrent calls for different adapters share a model call."""
    settings = make_settings(tmp_path, default_dir, max_batch_wait_ms=100.0)
    store = _store_with_adapters(settings)
    with running(settings) as c:
        version = c.app.state.table.snapshot.models[("default", "1")]
        keys = [(f"cal-{s}", "1") for s in KINDS] + [None]

        async def together():
            return await asyncio.gather(*(version.infer([FR[0]], Priority.BATCH, None, k) for k in keys))

        results = c.portal.call(together)
        # the bank shares the fp32 serving copy, channels_last as the settings ask, not the plain model
        predictor = version.predictor
        assert settings.channels_last and predictor.precision == "fp32"
        shared = {p.data_ptr() for p in predictor.bank.model.parameters()}
        assert shared == {p.data_ptr() for p in predictor._serve_model.parameters()}
        assert predictor.bank.channels_last
        for k, res in zip(keys, results):
            ref = f"{k[0]}:{k[1]}" if k else "default:1"
            np.testing.assert_allclose(res.values[0], _merged(store, ref, FR[0]), rtol=1e-4, atol=1e-4)
