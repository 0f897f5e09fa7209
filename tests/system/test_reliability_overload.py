"""Reliability: under overload an HTTP request is admitted into a bounded pipeline or refused at once.

Frames still being decoded and preprocessed count against their model's queue (``TACTILE_QUEUE_SIZE``), so when
decoding is the bottleneck (big raw frames, a starved CPU) requests do not pile up, unbounded, in front of the
queue: the excess gets 503 + ``Retry-After`` immediately, and what was admitted is answered.
"""

from __future__ import annotations

import threading
import time

import pytest

from service.served import FrameDecoder
from support import b64, build_default_model, frames, make_settings, running

FR = frames(1, seed=3)


# The settings must come from the test, not from the shell that runs it.
pytestmark = pytest.mark.usefixtures("no_tactile_env")


def test_requests_beyond_the_queue_are_refused_before_decoding(tmp_path, monkeypatch):
    original = FrameDecoder._prepare
    preparing = {"now": 0, "max": 0}
    lock = threading.Lock()

    def slow_prepare(self, predictor, overrides, data):  # decoding is the bottleneck
        with lock:
            preparing["now"] += 1
            preparing["max"] = max(preparing["max"], preparing["now"])
        try:
            time.sleep(0.15)
            return original(self, predictor, overrides, data)
        finally:
            with lock:
                preparing["now"] -= 1

    monkeypatch.setattr(FrameDecoder, "_prepare", slow_prepare)
    settings = make_settings(
        tmp_path,
        build_default_model(tmp_path / "default_model"),
        queue_size=8,
        max_frames_per_request=4,
        preprocess_threads=1,
    )
    with running(settings) as c:
        results: list = []

        def post():
            t0 = time.perf_counter()
            r = c.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64(FR * 4)})
            results.append((r.status_code, time.perf_counter() - t0, r.headers.get("Retry-After"), r.json()))

        threads = [threading.Thread(target=post) for _ in range(8)]  # 32 frames for a queue of 8
        for t in threads:
            t.start()
            time.sleep(0.01)
        for t in threads:
            t.join(60)
    ok = [r for r in results if r[0] == 200]
    refused = [r for r in results if r[0] == 503]
    assert len(ok) + len(refused) == 8, [r[:2] for r in results]
    assert 1 <= len(ok) <= 2 and len(refused) >= 6, [r[:2] for r in results]
    for _status, seconds, retry_after, body in refused:
        assert retry_after == "1" and body["code"] == "queue_full" and "overloaded" in body["error"]
        assert seconds < 1.0, f"a refusal took {seconds:.2f} s: the request waited in front of the queue"
    assert all(len(r[3]["predictions"]) == 4 for r in ok)


def test_requests_beyond_the_in_flight_limit_are_shed_at_the_door_without_reading_their_bodies(tmp_path):
    import socket

    import httpx

    from support import LiveServer, wait_for

    settings = make_settings(tmp_path, build_default_model(tmp_path / "default_model"), max_inflight_requests=2)
    body = b'{"sensor": "sim_tip_0", "frames": ["' + b"A" * 4000
    with LiveServer(settings) as server:
        held = []
        try:
            # Two requests stay in flight: their headers promise a body that never finishes arriving.
            for _ in range(2):
                s = socket.create_connection(("127.0.0.1", server.port), timeout=10)
                s.sendall(
                    b"POST /v1/predict HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\n"
                    b"Content-Length: %d\r\n\r\n" % (len(body) + 10) + body
                )
                held.append(s)
            with httpx.Client(base_url=server.http, timeout=10) as http:
                wait_for(lambda: _inflight(server) == 2, 10, what="two requests in flight")
                t0 = time.perf_counter()
                # A third, 2 MB request: refused from its headers, quickly, with Retry-After.
                r = http.post("/v1/predict", content=b"x" * (2 << 20), headers={"content-type": "application/json"})
                assert r.status_code == 503 and r.headers["retry-after"] == str(settings.retry_after_s), r.text
                assert r.json()["code"] == "overloaded" and "2 inference requests in flight" in r.json()["error"]
                assert time.perf_counter() - t0 < 2
                # Requests other than inference still pass.
                assert http.get("/v2/health/ready").status_code == 200
                metrics = http.get("/metrics").text
                assert 'tactile_shed_requests_total{endpoint="/v1/predict"} 1.0' in metrics
                assert 'tactile_requests_total{endpoint="/v1/predict",method="POST",status="503"} 1.0' in metrics
                # The held clients go away: their slots free, the next request is served.
                for s in held:
                    s.close()
                held.clear()
                wait_for(lambda: _inflight(server) == 0, 10, what="held requests to end")
                r = http.post("/v1/predict", json={"sensor": "sim_tip_0", "frames": b64(FR)})
                assert r.status_code == 200, r.text
        finally:
            for s in held:
                s.close()


def _inflight(server) -> int:
    """The admission middleware's count of inference requests in flight."""
    from service.middleware import AdmissionMiddleware

    app = server.app.middleware_stack
    while app is not None and not isinstance(app, AdmissionMiddleware):
        app = getattr(app, "app", None)
    assert app is not None, "AdmissionMiddleware is not in the app's middleware stack"
    return app.inflight
