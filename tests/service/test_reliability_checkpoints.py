"""Reliability: hostile checkpoints, at upload (``POST /v1/models/{name}/versions``) and at load (a version folder
written into the store behind the service's back: a hand-edited store, a buggy writer, a disk fault).

Each is refused with a message, publishes nothing (at upload) or leaves the previous version serving (at load), and
nothing in it ever executes: the pickles carry a ``__reduce__`` that would create a marker file. A manifest whose
config asks for a gigantic model is refused without the service allocating it.
"""

from __future__ import annotations

import hashlib
import io
import json
import pickle
import time
from pathlib import Path

import pytest

from model_store import ModelStore, SensorRecord
from support import AUTH, b64, frames, make_checkpoint, make_settings, running, wait_for

FR = frames(2, seed=4)


class Evil:
    """Unpickling this creates a marker file: proof of code execution if it ever happens."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def pickles(marker: Path) -> dict[str, bytes]:
    import torch

    buf = io.BytesIO()
    torch.save({"fc.1.weight": torch.zeros(2), "evil": Evil(marker)}, buf)
    return {
        "pickle protocol 2": pickle.dumps(Evil(marker), protocol=2),
        "pickle protocol 5": pickle.dumps({"state_dict": Evil(marker)}, protocol=5),
        "torch.save zip": buf.getvalue(),
    }


# The settings must come from the test, not from the shell that runs it.
pytestmark = pytest.mark.usefixtures("no_tactile_env")


def _peak_rss_mib() -> float:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmHWM:")) / 1024


def _reset_peak_rss() -> None:
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")


def _giant_config(manifest: dict) -> dict:
    """The same checkpoint, but its config asks for a 12000x12000 hidden layer (~600 MB of float32)."""
    m = json.loads(json.dumps(manifest))
    m["checkpoint"]["config"]["fc_units"] = 12000
    return m


def _upload(client, weights: bytes, manifest: dict | str, name: str = "default"):
    text = manifest if isinstance(manifest, str) else json.dumps(manifest)
    files = {
        "file": ("model.safetensors", weights, "application/octet-stream"),
        "manifest": ("manifest.json", text, "application/json"),
    }
    return client.post(f"/v1/models/{name}/versions", files=files, headers=AUTH)


def test_hostile_uploads_are_refused_publish_nothing_and_never_execute(tmp_path, default_dir):
    marker = tmp_path / "pwned"
    good_weights = (default_dir / "model.safetensors").read_bytes()
    manifest = json.loads((default_dir / "manifest.json").read_text())
    other = make_checkpoint(tmp_path / "other", fc_units=32)  # a real checkpoint of another shape
    cases: dict[str, tuple[bytes, dict | str, str]] = {
        **{
            why: (payload, manifest, "pickle" if "pickle" in why else "zip") for why, payload in pickles(marker).items()
        },
        "weights of another config": ((other / "model.safetensors").read_bytes(), manifest, "shape"),
        "truncated in the header": (good_weights[:40], manifest, "safetensors"),
        "truncated in the data": (good_weights[: len(good_weights) - 100], manifest, "safetensors"),
        "one byte": (b"{", manifest, "safetensors"),
        "unknown architecture": (
            good_weights,
            {**manifest, "checkpoint": {**manifest["checkpoint"], "arch": "os.system"}},
            "os.system",
        ),
        "manifest without checkpoint": (good_weights, {"files": {}}, "checkpoint"),
        "manifest that is a list": (good_weights, "[1, 2]", "JSON object"),
    }
    with running(make_settings(tmp_path, default_dir)) as c:
        store = ModelStore(c.app.state.settings.store)
        for why, (weights, m, needle) in cases.items():
            t0 = time.perf_counter()
            r = _upload(c, weights, m)
            assert r.status_code in (400, 422), (why, r.status_code, r.text)
            assert needle.lower() in r.json()["error"].lower(), (why, r.json())
            assert time.perf_counter() - t0 < 10, why
        # A config asking for a giant model is refused before the model is built (the weights disagree with it).
        _reset_peak_rss()
        before = _peak_rss_mib()
        r = _upload(c, good_weights, _giant_config(manifest))
        grown = _peak_rss_mib() - before
        assert r.status_code == 422 and "shape" in r.json()["error"], r.text
        assert grown < 150, f"the service allocated {grown:.0f} MiB for a checkpoint it then refused"
        # A manifest claiming another name/version (outside this model's folder) is published where the store says.
        r = _upload(
            c,
            good_weights,
            {
                **manifest,
                "name": "../../escaped",
                "version": "../../1",
                "files": {"model.safetensors": hashlib.sha256(good_weights).hexdigest()},
            },
        )
        assert r.status_code == 201 and r.json()["name"] == "default" and r.json()["version"] == "2", r.text
        assert not (Path(store.root).parent / "escaped").exists() and not (tmp_path / "escaped").exists()
        assert [v.version for v in store.versions("default")] == ["1", "2"]  # the refused ones published nothing
        assert store.pending_tmp() == []
        r = c.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64(FR[:1])})
        assert r.status_code == 200 and r.json()["version"] == "1"
    assert not marker.exists(), "a pickle in an upload was executed"


def _hand_written_version(
    store: ModelStore, name: str, version: str, weights: bytes, manifest: dict, *, files=None
) -> Path:
    """A version folder put into the store without going through publish (with hashes that match, unless given)."""
    vdir = Path(store.root) / "models" / name / version
    vdir.mkdir()
    (vdir / "model.safetensors").write_bytes(weights)
    body = {k: v for k, v in manifest.items() if k not in ("files",)}
    body.update(name=name, version=version, created="2026-01-01T00:00:00Z", parent=None)
    body["files"] = files if files is not None else {"model.safetensors": hashlib.sha256(weights).hexdigest()}
    (vdir / "manifest.json").write_text(json.dumps(body))
    return vdir


def test_hostile_versions_in_the_store_are_refused_at_load_and_the_old_version_keeps_serving(tmp_path, default_dir):
    marker = tmp_path / "pwned"
    good_weights = (default_dir / "model.safetensors").read_bytes()
    manifest = json.loads((default_dir / "manifest.json").read_text())
    other = (make_checkpoint(tmp_path / "other", fc_units=32) / "model.safetensors").read_bytes()
    settings = make_settings(tmp_path, default_dir)
    with running(settings) as c:
        store = ModelStore(settings.store)
        store.put_sensor(SensorRecord(id="tip_on_latest", model="default:latest"))
        wait_for(lambda: c.get("/v1/sensors/tip_on_latest").json()["status"] == "ready", what="sensor on latest")
        v1 = store.resolve("default:1")
        cases = {
            **{
                why: (payload, manifest, None, "pickle" if "pickle" in why else "zip")
                for why, payload in pickles(marker).items()
            },
            "weights of another config": (other, manifest, None, "shape"),
            "giant config": (good_weights, _giant_config(manifest), None, "shape"),
            "truncated weights": (good_weights[: len(good_weights) // 2], manifest, None, "safetensors"),
            "manifest naming a file outside": (good_weights, manifest, {"../../../etc/passwd": "0" * 64}, "passwd"),
            "hash mismatch": (good_weights, manifest, {"model.safetensors": "ab" * 32}, "sha256"),
        }
        version = 1
        for why, (weights, m, files, needle) in cases.items():
            version += 1
            vdir = _hand_written_version(store, "default", str(version), weights, m, files=files)
            _reset_peak_rss()
            before = _peak_rss_mib()
            store.set_alias("default", "latest", str(version))  # now the serving table must try it
            wait_for(
                lambda: (c.get("/v1/models/default").json()["last_error"] or {}).get("version") == str(version),
                what=f"{why}: refusal reported",
            )
            grown = _peak_rss_mib() - before
            model = c.get("/v1/models/default").json()
            assert needle in model["last_error"]["message"], (why, model["last_error"])
            assert model["status"] == "ready" and [v["version"] for v in model["loaded"]] == ["1"], (
                why,
                model["loaded"],
            )
            assert grown < 150, f"{why}: the service allocated {grown:.0f} MiB for a version it then refused"
            # Both the bare name (production) and the sensor that follows latest keep getting version 1.
            for sensor in ("sim_tip_0", "tip_on_latest"):
                r = c.post("/v1/predict", json={"sensor": sensor, "frames": b64(FR[:1])})
                assert r.status_code == 200 and r.json()["version"] == "1", (why, sensor, r.text)
            assert c.get("/v2/health/ready").json()["failed"] == [f"default:{version}"], why
            assert str(version) in json.dumps(c.get("/v1/sensors/tip_on_latest").json()["error"])
        # A symbolic link in place of the weights (even to the good file) is refused as well.
        version += 1
        vdir = _hand_written_version(
            store, "default", str(version), b"", manifest, files={"model.safetensors": v1.files["model.safetensors"]}
        )
        (vdir / "model.safetensors").unlink()
        (vdir / "model.safetensors").symlink_to(v1.weights)
        store.set_alias("default", "latest", str(version))
        wait_for(
            lambda: (c.get("/v1/models/default").json()["last_error"] or {}).get("version") == str(version),
            what="symlink refused",
        )
        assert "symbolic link" in c.get("/v1/models/default").json()["last_error"]["message"]
        # Back to a good version: the error clears and the service was never unready.
        store.set_alias("default", "latest", "1")
        wait_for(lambda: c.get("/v1/models/default").json()["last_error"] is None, what="error cleared")
        assert c.get("/v2/health/ready").status_code == 200
    assert not marker.exists(), "a pickle in the store was executed"
