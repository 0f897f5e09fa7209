"""A canary through the real app: a share of a sensor's HTTP frames also runs on a candidate, both answers are
recorded, and the sensor's answers never change."""

from __future__ import annotations

import json

import numpy as np
import pytest

from model_store import ModelStore
from support import AUTH, b64, frames, make_checkpoint, make_settings, running, wait_for
from tactile.checkpoint import validate_checkpoint

pytestmark = pytest.mark.usefixtures("no_tactile_env")

FR = frames(2, seed=8)


def test_a_canary_records_both_answers_and_never_changes_the_sensors(tmp_path, default_dir):
    settings = make_settings(tmp_path, default_dir)
    with running(settings) as c:
        before = c.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64(FR)}).json()
        cand = make_checkpoint(tmp_path / "cand", seed=33)
        ModelStore(settings.store).publish(
            "default",
            cand / "model.safetensors",
            json.loads((cand / "manifest.json").read_text()),
            aliases=("staging",),
            validate=validate_checkpoint,
        )
        r = c.put("/v1/sensors/sim_tip_0/canary", json={"model": "default:staging", "share": 1.0})
        assert r.status_code == 401  # a mutation: the key is required
        r = c.put("/v1/sensors/sim_tip_0/canary", json={"model": "default:staging", "share": 1.0}, headers=AUTH)
        assert r.status_code == 200 and r.json()["model"] == "default:staging", r.text
        wait_for(lambda: c.get("/v1/sensors/sim_tip_0/canary").json()["loaded"], what="candidate loaded")
        for _ in range(3):
            r = c.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64(FR)}).json()
            assert (
                r["version"] == "1" and r["predictions"] == before["predictions"]
            )  # the answers are the bound model's
        wait_for(lambda: c.get("/v1/sensors/sim_tip_0/canary").json()["frames_compared"] == 6, what="6 compared")
        state = c.get("/v1/sensors/sim_tip_0/canary").json()
        assert state["candidate"] == "default:2" and state["errors"] == 0
        last = state["recent"][-1]
        assert last["primary"]["model"] == "default:1" and last["candidate"]["model"] == "default:2"
        diff = np.mean([abs(x["primary"]["z"] - x["candidate"]["z"]) for x in state["recent"]])
        assert state["mean_abs_diff"]["z"] == pytest.approx(diff, rel=1e-6) and diff > 0
        assert 'tactile_canary_frames_total{sensor="sim_tip_0"} 6.0' in c.get("/metrics").text
        # Other sensors, and the stream, are not compared.
        c.post("/v1/predict", json={"sensor": "sim_tip_1", "frames": b64(FR)})
        assert c.get("/v1/sensors/sim_tip_1/canary").json()["frames_compared"] == 0
        # Bad requests.
        bad = c.put("/v1/sensors/sim_tip_0/canary", json={"model": "default:staging", "share": 0}, headers=AUTH)
        assert bad.status_code == 422
        bad = c.put("/v1/sensors/sim_tip_0/canary", json={"model": "nope:1", "share": 0.5}, headers=AUTH)
        assert bad.status_code == 404, bad.text
        # Stopped: no more comparisons.
        r = c.delete("/v1/sensors/sim_tip_0/canary", headers=AUTH)
        assert r.status_code == 200 and r.json()["model"] is None
        wait_for(lambda: not c.get("/v1/sensors/sim_tip_0/canary").json()["loaded"], what="canary off")
        c.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64(FR)})
        assert c.get("/v1/sensors/sim_tip_0/canary").json()["frames_compared"] == 6


def test_concurrent_first_comparisons_all_count():
    """Comparisons run concurrently: each one counts its frames into the candidate's record, even when several
    start before the first of them has made that record (they used to replace each other's)."""
    import asyncio
    from types import SimpleNamespace

    from service.canary import CanaryLog

    answer = SimpleNamespace(
        model="default",
        version="2",
        values=[[0.0, 0.0]] * 2,
        target_names=("z", "Rx"),
        predictions=[{"z": 0.0, "Rx": 0.0}] * 2,
    )
    primary = SimpleNamespace(model="default", version="1", values=[[1.0, 1.0]] * 2, predictions=answer.predictions)

    class Route:
        async def infer(self, frames, priority):
            await asyncio.sleep(0.01)
            return answer

    async def run():
        log = CanaryLog()
        for _ in range(3):
            log.maybe_compare("tip", [b"a", b"b"], primary, (Route(), 1.0))
        await log.drain()
        return log.summary("tip")

    summary = asyncio.run(run())
    assert summary["candidate"] == "default:2" and summary["frames_compared"] == 6
    assert summary["mean_abs_diff"] == {"z": 1.0, "Rx": 1.0}
