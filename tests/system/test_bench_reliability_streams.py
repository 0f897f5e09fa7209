"""The streamers of bench/ and reliability/ (on tactile_client) and their one server harness (bench.common.Server),
against real servers: every frame accounted for, latencies from the client's timestamps, a dropped connection
reopened and its frames counted lost."""

from __future__ import annotations

import asyncio
import json

import pytest

from bench.common import HttpClientSpec, Server, b64, http_load, http_streams, ws_streams
from reliability import rig
from support import SENSORS, LiveServer, frames, make_settings

FR = frames(6, seed=8)

pytestmark = pytest.mark.usefixtures("no_tactile_env")


@pytest.fixture(scope="module")
def live(tmp_path_factory, default_dir):
    with pytest.MonkeyPatch.context() as mp:
        import os

        for k in list(os.environ):
            if k.startswith("TACTILE_"):
                mp.delenv(k)
        with LiveServer(make_settings(tmp_path_factory.mktemp("streams"), default_dir, ws_pending_frames=4)) as s:
            yield s


@pytest.mark.parametrize("hand", [True, False])
def test_ws_streams_accounts_for_every_frame(live, hand):
    r = ws_streams(live.port, SENSORS, FR, streams=3, rate_hz=20.0, duration_s=1.0, hand_socket=hand)
    assert r["transport"] == ("ws-hand" if hand else "ws") and r["offered"] == r["sent"] == 60
    assert r["answered"] + r["dropped"] == 60 and r["lost"] == 0 and r["errors"] == 0
    assert r["p50_ms"] > 0 and r["p99_ms"] >= r["p50_ms"] and r["max_ms"] >= r["p99_ms"] and r["server_p50_ms"] > 0
    with pytest.raises(ValueError, match="each sensor once"):
        ws_streams(live.port, SENSORS, FR, streams=4, rate_hz=20.0, duration_s=0.2, hand_socket=True)


def test_ws_streams_counts_error_answers(live):
    r = ws_streams(live.port, ["ghost_tip"], FR, streams=1, rate_hz=20.0, duration_s=0.3, hand_socket=True)
    assert r["answered"] == 0 and r["errors"] == r["sent"] == 6 and r["error_kinds"] == ["not_found"]


def test_http_load_and_streams_through_the_client(live):
    payloads = b64(FR)
    spec = HttpClientSpec.tactile(live.http, SENSORS[0])
    r = http_load(spec, payloads, clients=2, batch=3, duration_s=1.0, max_requests=8)
    assert r["requests"] == 8 and r["frames"] == 24 and r["errors"] == 0 and r["p50_ms"] > 0
    bad = http_load(
        HttpClientSpec.tactile(live.http, "ghost_tip"), payloads, clients=1, batch=1, duration_s=1, max_requests=2
    )
    assert bad["requests"] == 0 and bad["errors"] == 2 and bad["error_kinds"] == ["HTTP 404"]
    s = http_streams(spec, payloads, streams=2, rate_hz=10.0, duration_s=0.5)
    assert s["offered"] == 10 and s["answered"] + s["dropped"] == 10 and s["answered"] > 0
    # A server that is not tactile-serve keeps its own body and count functions.
    plain = HttpClientSpec(
        live.http + "/v1/predict", lambda fr: {"sensor": SENSORS[1], "frames": fr}, lambda js: len(js["predictions"])
    )
    assert http_load(plain, payloads, clients=1, batch=2, duration_s=1.0, max_requests=2)["frames"] == 4


def test_reliability_run_stream_records_answers_and_versions(live):
    async def main():
        stop = asyncio.Event()
        asyncio.get_running_loop().call_later(1.0, stop.set)
        streams = [rig.Stream(s) for s in SENSORS[:2]]
        await asyncio.gather(*(rig.run_stream(live.http, s, FR, 20.0, stop) for s in streams))
        return streams

    for s in asyncio.run(main()):
        summary = s.summary()
        assert s.sent >= 5 and s.lost == 0 and s.answered + s.dropped == s.sent and not s.errors
        assert summary["p50_ms"] > 0 and set(s.versions) == {"1"} and summary["disconnects"] == []
        assert all(t > 0 and lat > 0 and srv is not None for t, lat, srv in s.latencies)


def test_server_harness_and_run_stream_across_a_restart(tmp_path, default_dir):
    """reliability.rig.Server is bench.common.Server: launch, ready, metrics, RSS; killing it mid-stream is a
    recorded disconnect, the stream reopens on the next server on the same port, and its frames count lost."""
    store, log = tmp_path / "store", tmp_path / "serve.log"
    first = rig.Server(store, default_dir, log, TACTILE_WS_PENDING_FRAMES="4")
    assert isinstance(first, Server) and first.http.endswith(str(first.port))
    servers = [first]
    try:
        assert first.wait_ready() > 0 and first.rss_mib() > 10 and "tactile_requests_total" in first.metrics()

        async def main():
            stop = asyncio.Event()
            s = rig.Stream(SENSORS[0])
            task = asyncio.create_task(rig.run_stream(first.http, s, FR, 30.0, stop))
            await asyncio.sleep(1.5)
            await asyncio.to_thread(first.proc.kill)
            await asyncio.to_thread(first.proc.wait)
            again = Server.tactile_serve(store, default_dir, log, api_key=rig.KEY, port=first.port)
            servers.append(again)
            await asyncio.to_thread(again.start, 120)
            await asyncio.sleep(1.5)
            stop.set()
            await task
            return s

        s = asyncio.run(main())
        assert len(s.disconnects) >= 1 and s.answered > 0 and s.sent > 60
        # Lost only to the kill (frames in flight then); the tail after the restart was drained.
        assert s.unanswered_at_disconnect > 0 and s.lost == s.unanswered_at_disconnect
        assert any(t > s.disconnects[0][0] for t, _, _ in s.latencies)  # answers again after the reconnect
        assert json.loads(json.dumps(s.summary()))["sensor"] == SENSORS[0]
    finally:
        for srv in servers:
            srv.stop()
    with pytest.raises(RuntimeError, match="exited"):
        Server("false", ["false"], {}, 1, "/").start(timeout_s=10)
