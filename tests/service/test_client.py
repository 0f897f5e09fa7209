"""tactile_client against the real app under a real uvicorn (support.LiveServer): health, models, sensors, predict
from bytes / a file / a numpy array (equal to the service's own JSON answer), typed errors, single-sensor and hand
streams with loss accounting, and reconnect across a server restart on the same port and store."""

from __future__ import annotations

import asyncio
import socket
import threading

import httpx
import numpy as np
import pytest
import tactile_client
from tactile_client import (
    AsyncTactileClient,
    Forbidden,
    Invalid,
    NotFound,
    TactileClient,
    Unauthorized,
    pack,
    unpack,
)

from support import KEY, SENSORS, LiveServer, frames, make_settings, tip_image, wait_for
from tactile.calibration import MIN_IMPROVEMENT
from tactile.frames import encode_png

FR = frames(6, seed=21)

pytestmark = pytest.mark.usefixtures("no_tactile_env")


@pytest.fixture(scope="module")
def server(tmp_path_factory, default_dir):
    with pytest.MonkeyPatch.context() as mp:
        import os

        for k in list(os.environ):
            if k.startswith("TACTILE_"):
                mp.delenv(k)
        settings = make_settings(tmp_path_factory.mktemp("client"), default_dir, ws_pending_frames=4)
        with LiveServer(settings) as live:
            yield live


def service_json(server: LiveServer, sensor: str, frame_list: list[bytes]) -> dict:
    files = [("frames", (f"f{i}.png", f, "image/png")) for i, f in enumerate(frame_list)]
    r = httpx.post(server.http + "/v1/predict", data={"sensor": sensor}, files=files, timeout=30)
    assert r.status_code == 200, r.text
    return r.json()


def test_framing_round_trip_and_png_encoder():
    assert unpack(pack("tip_é", b"\x89PNGdata")) == ("tip_é", b"\x89PNGdata")
    with pytest.raises(ValueError):
        unpack(b"\x05ab")
    with pytest.raises(ValueError):
        pack("", b"x")
    import cv2

    rng = np.random.default_rng(0)
    for shape in [(17, 23), (9, 11, 3), (5, 4, 4)]:
        a = rng.integers(0, 256, shape, dtype=np.uint8)
        back = cv2.imdecode(np.frombuffer(tactile_client.encode_png(a), np.uint8), cv2.IMREAD_UNCHANGED)
        want = a if a.ndim == 2 else a[:, :, [2, 1, 0, 3][: a.shape[2]]]  # OpenCV reads colour as BGR(A)
        assert np.array_equal(back, want)
    with pytest.raises(TypeError):
        tactile_client.encode_png(np.zeros((4, 4), np.float32))


def test_health_models_sensors(server):
    with TactileClient(server.http) as tc:
        h = tc.health()
        assert h.ready and h.status == 200 and h.models and not h.failed
        names = [m["name"] for m in tc.models()]
        assert "default" in names
        assert sorted(s["id"] for s in tc.sensors()) == sorted(SENSORS)


def test_sensors_follow_pages(server):
    with TactileClient(server.http, api_key=KEY) as tc:
        extra = [f"page_tip_{i:02d}" for i in range(3)]
        for s in extra:
            tc.register_sensor(s, "default", notes="paging")
        # The list comes from the loaded table: a sensor registered a moment ago shows after the next reload.
        wait_for(lambda: len(tc.sensors()) == len(SENSORS) + len(extra), what="the new sensors listed")
        import tactile_client.client as mod

        old, mod.PAGE = mod.PAGE, 2  # pages of two: the client must follow X-Next-Offset
        try:
            ids = [s["id"] for s in tc.sensors()]
        finally:
            mod.PAGE = old
        assert ids == sorted(SENSORS + extra) and len(ids) == len(set(ids))
        for s in extra:
            tc.delete_sensor(s)


def test_predict_bytes_path_and_array_equal_the_service_json(server, tmp_path):
    img = tip_image(np.random.default_rng(5), 64)
    png = encode_png(img)
    path = tmp_path / "frame.png"
    path.write_bytes(FR[1])
    want = service_json(server, "sim_tip_0", [FR[0], FR[1], png])
    with TactileClient(server.http) as tc:
        got = tc.predict([FR[0], path, img], sensor="sim_tip_0")
        assert (got.sensor, got.model, got.version) == (want["sensor"], want["model"], want["version"])
        assert got.units == want["units"] and got.latency_ms > 0 and len(got) == 3
        for frame, pred, trust in zip(got, want["predictions"], want["trust"]):
            assert frame.targets == pytest.approx(pred, rel=1e-6, abs=1e-6)
            assert frame.units == want["units"] and frame["Fz"] == frame.targets["Fz"]
            assert frame.trust.ood_level == trust["ood_level"] and frame.trust.contact == trust["contact"]
            assert frame.trust.out_of_range == trust["out_of_range"]
            assert frame.trust.ood_score == pytest.approx(trust["ood_score"])
        one = tc.predict(str(path), sensor="sim_tip_0")  # one frame, as a str path
        assert len(one) == 1 and one[0].targets == pytest.approx(want["predictions"][1], rel=1e-6, abs=1e-6)
        as_json = tc.predict([FR[0], path, img], sensor="sim_tip_0", encoding="json")  # base64 in a JSON body
        assert [f.targets for f in as_json] == [f.targets for f in got]
        with pytest.raises(ValueError, match="multipart"):
            tc.predict(FR[0], sensor="sim_tip_0", encoding="xml")


def test_predict_a_large_frame_multipart(server):
    big = encode_png(np.random.default_rng(1).integers(0, 256, (480, 640), dtype=np.uint8))
    assert len(big) > 200_000  # beyond what a JSON curl command line takes
    with TactileClient(server.http) as tc:
        assert len(tc.predict(big, sensor="sim_tip_1")) == 1


def test_typed_errors(server, tmp_path):
    with TactileClient(server.http) as tc:
        with pytest.raises(NotFound) as e:
            tc.predict(FR[0], sensor="no_such_tip")
        assert e.value.status == 404 and e.value.code == "not_found"
        with pytest.raises(Invalid) as e:
            tc.predict(b"not an image", sensor="sim_tip_0")
        assert e.value.status in (400, 422) and e.value.code == "bad_frame"
        with pytest.raises(Unauthorized) as e:
            tc.register_sensor("tip_nokey", "default")
        assert e.value.status == 401 and e.value.code == "unauthorized"
    with TactileClient(server.http, api_key="wrong") as tc, pytest.raises(Forbidden) as e:
        tc.register_sensor("tip_badkey", "default")
    assert e.value.status == 403


def test_register_and_publish(server, tmp_path):
    from support import make_checkpoint

    ckpt = make_checkpoint(tmp_path / "ckpt", seed=3)
    with TactileClient(server.http, api_key=KEY) as tc:
        pub = tc.publish("clientnet", ckpt, aliases=("staging",))
        assert pub["name"] == "clientnet" and "staging" in pub["aliases"]
        created = tc.register_sensor("client_tip", "clientnet:staging", notes="by the client", sample_frames=FR[:3])
        assert created["model"] == "clientnet:staging" and created["shift"]["frames"] == 3
        with pytest.raises(tactile_client.Conflict) as e:
            tc.register_sensor("client_tip", "default")
        assert e.value.status == 409
        again = tc.register_sensor("client_tip", "default", reference_frame=FR[0], replace=True)
        assert again["replaced"] and again["has_reference_frame"]
        tc.delete_sensor("client_tip")


def test_async_client(server):
    async def main():
        async with AsyncTactileClient(server.http) as tc:
            h = await tc.health()
            got = await tc.predict([FR[0]], sensor="sim_tip_2")
            with pytest.raises(NotFound):
                await tc.predict(FR[0], sensor="nope")
            async with tc.stream("sim_tip_2") as s:
                for f in FR:
                    await s.send(f)
                answers = await s.drain()
            return h, got, answers, s.counts["sim_tip_2"]

    h, got, answers, c = asyncio.run(main())
    want = service_json(server, "sim_tip_2", [FR[0]])
    assert h.ready and got[0].targets == pytest.approx(want["predictions"][0], rel=1e-6, abs=1e-6)
    seqs = [a.seq for a in answers]
    assert seqs == sorted(seqs) and c.answered + c.dropped == c.sent == len(FR) and c.lost == 0


def test_stream_counts_and_order(server):
    n = 40
    with TactileClient(server.http) as tc, tc.stream("sim_tip_0") as s:
        for i in range(n):
            s.send(FR[i % len(FR)])
        answers = s.drain()
        c = s.counts["sim_tip_0"]
    assert c.sent == n and c.answered + c.dropped == n and c.lost == 0 and c.answered == len(answers)
    seqs = [a.seq for a in answers]
    assert seqs == sorted(seqs) and seqs[-1] == n - 1  # the newest frame is always answered
    assert all(a.ok and a.sensor == "sim_tip_0" and "Fz" in a.targets and a.trust is not None for a in answers)


def test_hand_counts_per_sensor(server):
    n = 15
    with TactileClient(server.http) as tc, tc.hand(SENSORS) as h:
        for i in range(n):
            for tip in SENSORS:
                h.send(tip, FR[i % len(FR)])
        answers = h.drain()
        counts = h.counts
    for tip in SENSORS:
        c = counts[tip]
        mine = [a.seq for a in answers if a.sensor == tip]
        assert c.sent == n and c.answered + c.dropped == n and c.lost == 0 and len(mine) == c.answered
        assert mine == sorted(mine) and mine[-1] == n - 1


def test_hand_unknown_sensor_gets_error_answers(server):
    with TactileClient(server.http) as tc, tc.hand(["sim_tip_0", "ghost_tip"]) as h:
        h.send("ghost_tip", FR[0])
        h.send("sim_tip_0", FR[0])
        answers = h.drain()
        counts = h.counts
    ghost = [a for a in answers if a.sensor == "ghost_tip"]
    assert len(ghost) == 1 and ghost[0].code == "not_found" and not ghost[0].ok
    assert counts["ghost_tip"].answered == 1 and counts["sim_tip_0"].answered == 1


def test_stream_unknown_sensor_raises_not_found(server):
    with TactileClient(server.http) as tc, pytest.raises(NotFound) as e:
        with tc.stream("ghost_tip") as s:
            s.recv(timeout=5)
            s.recv(timeout=5)
    assert e.value.code == "not_found"


def _live_on(settings, port: int) -> LiveServer:
    """A LiveServer on a given port (the first one's, after it stopped)."""
    live = LiveServer(settings)
    live.sock.close()
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", port))
    live.sock, live.port = sock, port
    live.thread = threading.Thread(target=live.server.run, kwargs={"sockets": [sock]}, daemon=True)
    return live


def test_stream_and_hand_reconnect_after_server_restart(tmp_path, default_dir):
    settings = make_settings(tmp_path, default_dir, ws_pending_frames=4)
    first = LiveServer(settings)
    first.__enter__()
    port = first.port
    tc = TactileClient(first.http)
    s = tc.stream("sim_tip_0", retries=12, backoff_s=0.1, max_backoff_s=1.0)
    h = tc.hand(SENSORS[:2], retries=12, backoff_s=0.1, max_backoff_s=1.0)
    s.__enter__()
    h.__enter__()
    second = None
    try:
        for i in range(10):
            s.send(FR[i % len(FR)])
            h.send(SENSORS[i % 2], FR[i % len(FR)])
        before = s.drain()
        h.drain()
        assert s.counts["sim_tip_0"].answered + s.counts["sim_tip_0"].dropped == 10
        first.__exit__(None, None, None)  # the service stops (uvicorn closes the sockets) ...
        second = _live_on(settings, port)
        restart = threading.Thread(target=second.__enter__)
        restart.start()  # ... and a new one starts on the same port and store while the client sends
        for i in range(10):
            s.send(FR[i % len(FR)])
            h.send(SENSORS[i % 2], FR[i % len(FR)])
        s.drain()
        h.drain()
        restart.join(60)
        for i in range(5):  # after the reconnect, the stream keeps counting
            s.send(FR[i])
            h.send(SENSORS[i % 2], FR[i])
        after = s.drain()
        h.drain()
        c = s.counts["sim_tip_0"]
        assert s.reconnects >= 1 and h.reconnects >= 1
        assert c.sent == 25 and c.answered + c.dropped + c.lost == 25 and c.in_flight == 0
        assert after and after[-1].seq == 24 and after[-1].socket_seq < 24 and before[-1].seq == 9
        for tip in SENSORS[:2]:
            hc = h.counts[tip]
            assert hc.sent == 12 or hc.sent == 13
            assert hc.answered + hc.dropped + hc.lost == hc.sent and hc.in_flight == 0
    finally:
        s.close()
        h.close()
        tc.close()
        if second is not None and second.thread.is_alive():
            second.__exit__(None, None, None)


def test_async_stream_reconnects_after_server_restart(tmp_path, default_dir):
    settings = make_settings(tmp_path, default_dir, ws_pending_frames=4)
    first = LiveServer(settings)
    first.__enter__()
    servers = []

    def restart_on_same_port():
        servers.append(_live_on(settings, first.port))
        servers[0].__enter__()

    async def main():
        async with AsyncTactileClient(first.http) as tc, tc.stream("sim_tip_1", retries=12, max_backoff_s=1.0) as s:
            for f in FR:
                await s.send(f)
            await s.drain()
            await asyncio.to_thread(first.__exit__, None, None, None)
            restart = asyncio.create_task(asyncio.to_thread(restart_on_same_port))
            for f in FR:
                await s.send(f)
            await s.drain()
            await restart
            for f in FR[:3]:
                await s.send(f)
            after = await s.drain()
            return s.counts["sim_tip_1"], s.reconnects, after

    try:
        c, reconnects, after = asyncio.run(main())
    finally:
        if servers and servers[0].thread.is_alive():
            servers[0].__exit__(None, None, None)
    n = 2 * len(FR) + 3
    assert reconnects >= 1 and c.sent == n and c.answered + c.dropped + c.lost == n and c.in_flight == 0
    assert after and after[-1].seq == n - 1 and after[-1].socket_seq < n - 1


# ---- calibrate ------------------------------------------------------------------------------------------------

TARGET_COLUMNS = {"z": "pose_z", "Rx": "pose_Rx", "Ry": "pose_Ry", "Fx": "force_x", "Fy": "force_y", "Fz": "force_z"}


def _bristol_dir(folder, store_root, n: int, kind: str = "learnable", seed: int = 3):
    """A Bristol-layout folder of ``n`` frames labelled from the served default model's own outputs: ``learnable``
    a linear map of them (an adapter fits it), ``exact`` the outputs themselves (nothing beats the parent)."""
    import csv

    from model_store import ModelStore
    from tactile.checkpoint import read_manifest
    from tactile.frames import decode_frame
    from tactile.predictor import Predictor

    store = ModelStore(store_root)
    info = store.resolve("default")
    predictor = Predictor.from_files(store.weights_bytes(info.name, info.version), info.manifest)
    meta = read_manifest(info.manifest)
    fr = frames(n, seed=seed)
    pred = predictor.predict([decode_frame(f) for f in fr])
    if kind == "learnable":
        norm = meta.targets.normalise(pred)
        norm = (norm - norm.mean(0)) / (norm.std(0) + 1e-9) * 0.3 + 0.1
        labels = meta.targets.denormalise(np.clip(norm, -0.9, 0.9))
    else:
        lo = np.array([meta.targets.ranges[t][0] for t in meta.targets.names])
        hi = np.array([meta.targets.ranges[t][1] for t in meta.targets.names])
        labels = np.clip(pred, lo, hi)
    (folder / "processed_images").mkdir(parents=True)
    with (folder / "targets_images.csv").open("w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["sensor_image", *[TARGET_COLUMNS[t] for t in meta.targets.names]])
        for i, (frame, row) in enumerate(zip(fr, labels)):
            (folder / "processed_images" / f"image_{i + 1}.png").write_bytes(frame)
            w.writerow([f"image_{i + 1}.png", *[f"{x:.6f}" for x in row]])
    return folder


@pytest.fixture
def cal_server(tmp_path, default_dir):
    settings = make_settings(tmp_path, default_dir, calibration_min_frames=10, calibration_niceness=0)
    with LiveServer(settings) as live:
        yield live, tmp_path / "store"


def test_client_chooses_the_rows_as_tactile_calibrate_does(tmp_path):
    from tactile.calibration import read_bristol_dir as cli_rows

    data = tmp_path / "tip"
    (data / "processed_images").mkdir(parents=True)
    lines = ["sensor_image,pose_z,pose_Rx"] + [f"image_{i}.png,{i * 0.1:.1f},{-i}" for i in range(1, 31)]
    (data / "targets_images.csv").write_text("\n".join(lines) + "\n")
    for i in range(1, 31):
        (data / "processed_images" / f"image_{i}.png").write_bytes(FR[i % len(FR)] + bytes([i]))
    for n, seed in [(None, None), (7, None), (7, 3), (30, 5), (50, None)]:
        assert tactile_client.read_bristol_dir(data, n, seed) == cli_rows(data, n, seed), (n, seed)
    csv_bytes, files = tactile_client.read_bristol_dir(data, 5)
    assert list(files) == [f"image_{i}.png" for i in range(1, 6)] and csv_bytes.count(b"\n") == 6
    with pytest.raises(FileNotFoundError, match="not a directory"):
        tactile_client.read_bristol_dir(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match="targets"):
        tactile_client.read_bristol_dir(data / "processed_images")
    with pytest.raises(ValueError, match="at least 1"):
        tactile_client.read_bristol_dir(data, 0)


def test_calibrate_waits_with_progress_and_returns_the_job(cal_server, tmp_path, capsys):
    live, store_root = cal_server
    data = _bristol_dir(tmp_path / "tip_data", store_root, 30)
    seen = []
    with TactileClient(live.http, api_key=KEY) as tc:
        job = tc.calibrate("sim_tip_0", data, frames=25, progress=seen.append, poll_s=0.1, timeout=120)
        assert job.succeeded and job.status == "succeeded" and job.frames == 25 and job.model == "cal-sim_tip_0:1"
        assert job.metrics["score_after"] < job.metrics["score_before"] and job.progress == 1.0
        assert set(job.metrics["before"]) == set(TARGET_COLUMNS)
        assert seen[-1] == job and {j.status for j in seen} >= {"succeeded"} and all(j.id == job.id for j in seen)
        assert [j.id for j in tc.calibrations("sim_tip_0")] == [job.id]
        assert tc.sensor("sim_tip_0")["model"] == "cal-sim_tip_0:1"
        # The default progress is a bar on stderr.
        queued = tc.calibrate("sim_tip_1", data, frames=12, wait=False)
        assert queued.status in ("queued", "running") and queued.frames == 12
        done = tc.wait_calibration(queued.id, poll_s=0.1, timeout=120)
        assert done.succeeded and "calibrating sim_tip_1" in capsys.readouterr().err
        with pytest.raises(Unauthorized):
            TactileClient(live.http).calibrate("sim_tip_2", data, wait=False)
        with pytest.raises(NotFound):
            tc.calibrate("no_such_tip", data, wait=False)
        with pytest.raises(FileNotFoundError):
            tc.calibrate("sim_tip_2", tmp_path / "nothing_here")


def test_a_calibration_that_does_not_help_raises_calibration_failed(cal_server, tmp_path):
    live, store_root = cal_server
    data = _bristol_dir(tmp_path / "exact", store_root, 24, kind="exact")

    async def main():
        async with AsyncTactileClient(live.http, api_key=KEY) as tc:
            with pytest.raises(tactile_client.CalibrationFailed) as e:
                await tc.calibrate("sim_tip_2", data, frames=None, progress=False, poll_s=0.1, timeout=120)
            queued = await tc.calibrate("sim_tip_2", data, frames=10, seed=1, wait=False)
            cancelled = await tc.cancel_calibration(queued.id)
            with pytest.raises(tactile_client.CalibrationFailed) as c:
                await tc.wait_calibration(queued.id, progress=False, poll_s=0.1, timeout=60)
            return e.value, cancelled, c.value

    failed, cancelled, c = asyncio.run(main())
    assert failed.code == "failed" and failed.status == 0 and "does not help" in failed.message
    m = failed.job.metrics  # "not better" as the rule reads it (float32 rounding either way)
    assert m["score_after"] >= m["score_before"] - MIN_IMPROVEMENT and failed.job.frames == 24
    assert cancelled.status == "cancelled" and c.code == "cancelled" and c.job.id == cancelled.id


def test_messages_about_no_frame_are_not_counted_as_answers():
    from tactile_client.stream import _Accounting

    acc = _Accounting(["tip"], single=True)
    acc.sent("tip", 1.0, acc.generation)
    assert acc.answer('{"replica": "r-1"}') is None  # e.g. which replica serves the socket
    assert acc.pending() == 1 and acc.counts()["tip"].answered == 0
    a = acc.answer('{"seq": 0, "sensor": "tip", "z": 1.5, "replica": "r-1", "dropped": 0}', 1.25)
    assert a.targets == {"z": 1.5} and a.rtt_ms == 250.0 and acc.pending() == 0


def test_frames_skipped_before_an_error_answer_count_as_dropped():
    """Error answers (e.g. "loading" while a restarted service warms up) carry no "dropped": the frames before
    the answered seq that got no answer were dropped (a lane answers in order and drops its oldest)."""
    from tactile_client.stream import _Accounting

    acc = _Accounting(["tip"], single=True)
    for _ in range(5):
        acc.sent("tip", 0.0, acc.generation)
    for seq in (1, 2, 3, 4):
        a = acc.answer(f'{{"seq": {seq}, "sensor": "tip", "error": "loading", "code": "loading"}}', 0.1)
        assert a.seq == seq and not a.ok
    c = acc.counts()["tip"]
    assert (c.sent, c.answered, c.dropped, c.lost, acc.pending()) == (5, 4, 1, 0, 0)
    # A later "dropped" count that includes the inferred drop is not counted twice.
    acc.sent("tip", 0.0, acc.generation)
    acc.answer('{"seq": 5, "sensor": "tip", "z": 1.0, "dropped": 1}', 0.2)
    assert acc.counts()["tip"].dropped == 1 and acc.pending() == 0
