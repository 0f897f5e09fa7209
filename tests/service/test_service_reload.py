"""Hot reload: store changes made by another process-like writer (a second ModelStore on the same folder, as
tactile-train would) are served without a restart; a version that fails to load leaves the old one serving and is
reported in /v1/models and /metrics."""

from __future__ import annotations

import os
import stat

import pytest

from model_store import ModelStore, SensorRecord
from support import SENSORS, b64, frames, make_checkpoint, make_settings, running, served_version, wait_for
from tactile.checkpoint import validate_checkpoint

FR = frames(2, seed=4)


# The settings must come from the test, not from the shell that runs it.
pytestmark = pytest.mark.usefixtures("no_tactile_env")


@pytest.fixture(scope="module")
def v2_dir(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("v2"), seed=11)


def _publish(store: ModelStore, ckpt, name="default", aliases=("latest",)):
    import json

    manifest = json.loads((ckpt / "manifest.json").read_text())
    return store.publish(name, ckpt / "model.safetensors", manifest, aliases=aliases, validate=validate_checkpoint)


def _corrupt(path):
    os.chmod(path, stat.S_IRUSR | stat.S_IWUSR)  # published files are read-only
    data = bytearray(path.read_bytes())
    data[-8:] = bytes(b ^ 0xFF for b in data[-8:])
    path.write_bytes(bytes(data))


def _loaded(client, name="default") -> dict[str, list[str]]:
    return {v["version"]: v["refs"] for v in client.get(f"/v1/models/{name}").json()["loaded"]}


def test_publish_alias_and_sensor_changes_are_served_without_restart(tmp_path, default_dir, v2_dir):
    settings = make_settings(tmp_path, default_dir)
    with running(settings) as c:
        writer = ModelStore(settings.store)  # a separate writer, like tactile-train publishing into the store
        with c.websocket_connect("/v1/stream?sensor=sim_tip_0") as ws:
            ws.send_bytes(FR[0])
            assert ws.receive_json()["version"] == "1"

            info = _publish(writer, v2_dir)  # latest -> 2, production stays 1
            assert info.version == "2"
            wait_for(lambda: _loaded(c).get("2") == ["default:latest"], what="v2 loaded for default:latest")
            assert "default" in _loaded(c)["1"] and "default:production" in _loaded(c)["1"]
            assert served_version(c, "sim_tip_0") == "1"

            writer.put_sensor(SensorRecord(id="tip_on_latest", model="default:latest"))
            wait_for(lambda: served_version(c, "tip_on_latest") == "2", what="new sensor served by v2")
            r = c.post("/v1/predict", json={"sensor": "tip_on_latest", "frames": b64(FR[:1])})
            assert r.status_code == 200 and r.json()["version"] == "2"

            writer.set_alias("default", "production", "2")
            wait_for(lambda: served_version(c, "sim_tip_0") == "2", what="production moved to 2")
            # The open socket follows the move: no reconnect needed.
            ws.send_bytes(FR[1])
            answer = ws.receive_json()
            assert answer["version"] == "2" and answer["seq"] == 1
        assert c.get("/v2/models/default/ready").json()["version"] == "2"
        # Version 1 is no longer referenced: unloaded after the grace period.
        wait_for(lambda: list(_loaded(c)) == ["2"], what="v1 unloaded")
        wait_for(
            lambda: 'tactile_model_loaded_info{model="default",version="1"}' not in c.get("/metrics").text, what="gauge"
        )


def test_failed_reload_keeps_the_old_version_serving_and_reports_it(tmp_path, default_dir, v2_dir):
    settings = make_settings(tmp_path, default_dir)
    with running(settings) as c:
        writer = ModelStore(settings.store)
        writer.put_sensor(SensorRecord(id="tip_on_latest", model="default:latest"))
        wait_for(lambda: served_version(c, "tip_on_latest") == "1", what="sensor on latest=1")

        bad = _publish(writer, v2_dir, aliases=())  # not served yet
        _corrupt(bad.path / "model.safetensors")
        writer.set_alias("default", "latest", bad.version)  # now the serving table must try it, and fail

        wait_for(lambda: c.get("/v1/models/default").json()["last_error"], what="last_error reported")
        model = c.get("/v1/models/default").json()
        assert model["last_error"]["version"] == "2" and "sha256" in model["last_error"]["message"]
        assert model["status"] == "ready" and [v["version"] for v in model["loaded"]] == ["1"]
        assert "default:latest" in model["loaded"][0]["refs"]  # latest still served by the old version
        sensor = c.get("/v1/sensors/tip_on_latest").json()
        assert sensor["version"] == "1" and sensor["wanted_version"] == "2" and sensor["status"] == "ready"
        assert "failed to load" in sensor["error"]
        r = c.post("/v1/predict", json={"sensor": "tip_on_latest", "frames": b64(FR[:1])})
        assert r.status_code == 200 and r.json()["version"] == "1"
        metrics = c.get("/metrics").text
        failures = [
            line for line in metrics.splitlines() if line.startswith('tactile_reload_failures_total{model="default"}')
        ]
        assert failures and float(failures[0].split()[-1]) >= 1
        assert c.get("/v2/health/ready").json()["failed"] == ["default:2"]

        # Pointing latest back at a good version clears the error.
        writer.set_alias("default", "latest", "1")
        wait_for(lambda: c.get("/v1/models/default").json()["last_error"] is None, what="error cleared")


def test_a_broken_model_at_start_does_not_hold_back_the_others(tmp_path, default_dir, v2_dir):
    settings = make_settings(tmp_path, default_dir)
    store = ModelStore(settings.store)
    import json

    good = json.loads((default_dir / "manifest.json").read_text())
    store.publish("default", default_dir / "model.safetensors", good, aliases=("latest", "production"))
    for s in SENSORS:
        store.put_sensor(SensorRecord(id=s, model="default"))
    broken = _publish(store, v2_dir, name="broken")
    _corrupt(broken.path / "model.safetensors")
    with running(settings) as c:
        assert c.get("/v2/health/ready").status_code == 200
        assert c.get("/v1/models/broken").json()["status"] == "failed"
        assert c.get("/v2/models/broken/ready").status_code == 503
        body = {"inputs": [{"name": "f", "shape": [1], "datatype": "BYTES", "data": b64(FR[:1])}]}
        r = c.post("/v2/models/broken/infer", json=body)
        assert r.status_code == 503 and r.json()["code"] == "model_failed" and "Retry-After" in r.headers
        assert c.post("/v2/models/default/infer", json=body).status_code == 200


class _AliasMovedMidRead:
    """A store through which the serving table reads while another writer moves ``default:latest`` once, between the
    serving table's read of the model aliases and its read of the sensors (the window of the CI race this guards)."""

    def __init__(self, store: ModelStore, writer: ModelStore, to: str):
        self._store, self._writer, self._to, self.moved = store, writer, to, False

    def __getattr__(self, name):
        return getattr(self._store, name)

    def list_sensors(self):
        if not self.moved:
            self.moved = True
            self._writer.set_alias("default", "latest", self._to)
        return self._store.list_sensors()


def test_references_are_read_from_one_state_of_the_store(tmp_path, default_dir, v2_dir):
    from service.metrics import Metrics
    from service.serving_table import ServingTable

    settings = make_settings(tmp_path, default_dir)
    store = ModelStore(settings.store)
    v1 = _publish(store, default_dir, aliases=("production", "latest"))
    _publish(store, v2_dir, aliases=())  # version 2, no alias yet
    store.put_sensor(SensorRecord(id="tip_on_latest", model="default:latest"))
    moving = _AliasMovedMidRead(store, ModelStore(settings.store), to="2")
    table = ServingTable(moving, settings, Metrics())

    generation, refs, _unresolved, sensors = table._desired()
    assert moving.moved
    ((rec, sensor_key, err),) = sensors
    # One state: the alias reference and the sensor following it agree (before the fix: latest -> 1, sensor -> 2).
    assert refs["default:latest"] == sensor_key == ("default", "2"), (refs, sensor_key)
    assert refs["default"] == ("default", str(v1.version))
    assert generation == store.generation()
