"""Reliability: abuse of a live service (real uvicorn on 127.0.0.1, a tiny real checkpoint in a tmp store).

Hostile frames through every transport (``/v1/predict``, ``/v2/.../infer``, ``WS /v1/stream``), answered quickly with
a 4xx that says what is wrong while the server's peak memory stays bounded; huge and malformed bodies; a WebSocket
fed every kind of malformed message; and the API key on every mutating endpoint, enumerated from the app's routes
so a new endpoint cannot be missed, never leaking into logs or bodies.

Decision on frame kinds: a colour frame (BGR/RGBA PNG, colour JPEG) is a valid raw camera frame and is converted to
grey by the checkpoint's preprocessing (200); a frame with 16-bit (or 1-bit, 12-bit) samples is refused (422),
because the models were trained on 8-bit frames and rescaling would be a guess.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import struct
import time
import zlib

import cv2
import httpx
import numpy as np
import pytest
from fastapi.routing import APIRoute
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from support import AUTH, KEY, LiveServer, b64, build_default_model, make_settings, tip_image, wait_for
from tactile.frames import encode_png

MiB = 1024 * 1024
WS_LIMIT = 64 * 1024


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    saved = {k: os.environ.pop(k) for k in list(os.environ) if k.startswith("TACTILE_")}
    tmp = tmp_path_factory.mktemp("abuse")
    settings = make_settings(
        tmp, build_default_model(tmp / "default_model"), ws_max_message_bytes=WS_LIMIT, ws_max_sensors_per_socket=3
    )
    with LiveServer(settings) as s:
        yield s
    os.environ.update(saved)


# ------------------------------------------------------------------------------------------------ memory probe


def _reset_peak_rss() -> None:
    with open("/proc/self/clear_refs", "w") as f:  # "5" resets VmHWM (the peak RSS) of this process
        f.write("5")


def _rss_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(field)


class PeakRss:
    """Peak resident memory growth of this process (the in-thread server) over a block, in MiB."""

    def __enter__(self):
        _reset_peak_rss()
        self.before = _rss_kib("VmRSS")
        return self

    def __exit__(self, *exc):
        self.growth_mib = (_rss_kib("VmHWM") - self.before) / 1024


# ------------------------------------------------------------------------------------------------ hostile frames


def png_claiming(width: int, height: int, depth: int = 8, colour_type: int = 0) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour_type, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + chunk + struct.pack(">I", zlib.crc32(chunk)) + b"\x00" * 64


def jpeg_claiming(width: int, height: int, precision: int = 8) -> bytes:
    sof = struct.pack(">BHHB", precision, height, width, 1) + b"\x01\x11\x00"
    return b"\xff\xd8" + b"\xff\xc0" + struct.pack(">H", len(sof) + 2) + sof + b"\xff\xda\x00\x08" + b"\x00" * 200


def _corrupt_idat(png: bytes) -> bytes:
    b = bytearray(png)
    i = b.find(b"IDAT")
    b[i + 10 : i + 30] = bytes(20)
    return bytes(b)


GREY = tip_image(np.random.default_rng(7), 64)
GOOD = encode_png(GREY)
COLOUR = np.dstack([GREY, GREY // 2, GREY])
JPEG_GREY = cv2.imencode(".jpg", GREY)[1].tobytes()

VALID = {
    "grey png": GOOD,
    "colour (BGR) png": encode_png(COLOUR),
    "colour+alpha png": encode_png(np.dstack([COLOUR, np.full_like(GREY, 255)])),
    "colour jpeg": cv2.imencode(".jpg", COLOUR)[1].tobytes(),
    "grey jpeg": JPEG_GREY,
}
# frame -> a word the refusal must contain
HOSTILE = {
    "empty (0 bytes)": (b"", "empty"),
    "random bytes": (np.random.default_rng(1).bytes(4096), "neither PNG nor JPEG"),
    "png magic only": (GOOD[:8], "truncated"),
    "png truncated in IHDR": (GOOD[:20], "truncated"),
    "png truncated at half": (GOOD[: len(GOOD) // 2], "could not be decoded"),
    "png truncated at 95%": (GOOD[: len(GOOD) * 95 // 100], "could not be decoded"),
    "png with corrupt IDAT": (_corrupt_idat(GOOD), "could not be decoded"),
    "jpeg truncated at half": (JPEG_GREY[: len(JPEG_GREY) // 2], "could not be decoded"),
    "jpeg cut after its headers": (JPEG_GREY[:120], "could not be decoded"),
    "png claiming 60000x60000": (png_claiming(60000, 60000), "limit"),
    "png claiming 1x100000": (png_claiming(1, 100000), "limit"),
    "png claiming 2^32-1 square": (png_claiming(2**32 - 1, 2**32 - 1), "limit"),
    "jpeg claiming 65500x65500": (jpeg_claiming(65500, 65500), "limit"),
    "png claiming 0x10": (png_claiming(0, 10), "0x10"),
    "16-bit grey png": (encode_png(np.full((20, 20), 40000, np.uint16)), "16-bit"),
    "16-bit colour png": (encode_png(np.full((20, 20, 3), 40000, np.uint16)), "16-bit"),
    "1-bit png header": (png_claiming(64, 64, depth=1), "1-bit"),
    "12-bit jpeg header": (jpeg_claiming(64, 64, precision=12), "12-bit"),
    "bmp": (cv2.imencode(".bmp", GREY)[1].tobytes(), "neither PNG nor JPEG"),
    "tiff": (cv2.imencode(".tiff", GREY)[1].tobytes(), "neither PNG nor JPEG"),
}


def _oip(frame: bytes) -> dict:
    return {"inputs": [{"name": "frames", "shape": [1], "datatype": "BYTES", "data": b64([frame])}]}


def test_hostile_frames_through_every_transport_are_refused_quickly_with_bounded_memory(server):
    http = httpx.Client(base_url=server.http, timeout=30)
    slowest = 0.0
    with PeakRss() as mem, connect(server.ws + "/v1/stream?sensor=sim_tip_0", open_timeout=10) as ws:
        for kind, frame in VALID.items():  # colour and JPEG are raw camera frames: accepted, converted to grey
            r = http.post(
                "/v1/predict",
                files=[("frames", ("f", frame, "application/octet-stream"))],
                data={"sensor": "sim_tip_0"},
            )
            assert r.status_code == 200, (kind, r.text)
            assert http.post("/v2/models/default/infer", json=_oip(frame)).status_code == 200, kind
        seq = 0
        for kind, (frame, needle) in HOSTILE.items():
            t0 = time.perf_counter()
            r1 = http.post(
                "/v1/predict",
                files=[("frames", ("f", frame, "application/octet-stream"))],
                data={"sensor": "sim_tip_0"},
            )
            r2 = http.post("/v2/models/default/infer", json=_oip(frame))
            ws.send(frame)
            answer = json.loads(ws.recv(timeout=10))
            slowest = max(slowest, time.perf_counter() - t0)
            for r in (r1, r2):
                assert r.status_code == 422, (kind, r.status_code, r.text)
                body = r.json()
                assert body["code"] == "bad_frame" and needle in body["error"], (kind, body)
            assert answer["seq"] == seq and answer["code"] == "bad_frame" and needle in answer["error"], (kind, answer)
            seq += 1
        ws.send(GOOD)  # the socket is still streaming
        assert "Fz" in json.loads(ws.recv(timeout=10))
    # Three transports per hostile frame within a couple of seconds (header checks, no decoding of claimed sizes),
    # and nothing the size of a claimed image was ever allocated (60000x60000 would be 3.4 GiB).
    assert slowest < 3.0, slowest
    assert mem.growth_mib < 64, f"peak RSS grew {mem.growth_mib:.0f} MiB"
    print(
        f"\n{len(HOSTILE)} hostile frames x 3 transports: slowest {slowest * 1000:.0f} ms, peak RSS +{mem.growth_mib:.1f} MiB"
    )


def _raw_http(port: int, head: bytes, body_chunks=(), read_timeout: float = 10) -> tuple[int, bytes, float]:
    """Send a hand-made request, the body from a thread that stops when the server answers or hangs up;
    (status, body, seconds to the answer)."""
    import threading

    t0 = time.perf_counter()
    with socket.create_connection(("127.0.0.1", port), timeout=read_timeout) as s:
        answered = threading.Event()

        def send_body():
            try:
                s.sendall(head)
                for chunk in body_chunks:
                    if answered.is_set():
                        return
                    s.sendall(chunk)
            except OSError:
                pass  # the server answered and closed: what a body limit should do

        sender = threading.Thread(target=send_body, daemon=True)
        sender.start()
        got = b""
        try:
            while b"\r\n\r\n" not in got or len(got) < got.index(b"\r\n\r\n") + 4 + _content_length(got):
                more = s.recv(65536)
                if not more:
                    break
                got += more
        except (ConnectionResetError, TimeoutError):
            pass
        elapsed = time.perf_counter() - t0
        answered.set()
        try:
            s.shutdown(socket.SHUT_RDWR)  # stops a sender blocked in sendall
        except OSError:
            pass  # the server already hung up, which is what a body limit should do
        sender.join(10)
    status = int(got.split(b" ", 2)[1]) if got.startswith(b"HTTP/") else 0
    return status, got.partition(b"\r\n\r\n")[2], elapsed


def _content_length(raw: bytes) -> int:
    for line in raw.split(b"\r\n\r\n")[0].split(b"\r\n"):
        if line.lower().startswith(b"content-length:"):
            return int(line.split(b":")[1])
    return 0


def test_huge_and_malformed_bodies_are_refused_without_reading_them(server):
    port = server.port
    boundary = b"XyZ"
    limit = server.settings.max_body_bytes
    with PeakRss() as mem:
        # A multipart body claiming 10 GiB: refused from the header, the body is never read.
        head = (
            b"POST /v1/predict HTTP/1.1\r\nHost: localhost\r\nContent-Type: multipart/form-data; boundary=XyZ\r\n"
            b"Content-Length: 10737418240\r\n\r\n"
        )
        status, body, secs = _raw_http(port, head, [b"--XyZ\r\n"])
        assert status == 413 and b"limit" in body and secs < 2, (status, body, secs)
        # The same without a Content-Length (chunked): counted as it streams and cut off at the limit.
        part = b'--XyZ\r\nContent-Disposition: form-data; name="frames"; filename="f.png"\r\n\r\n'
        head = b"POST /v1/predict HTTP/1.1\r\nHost: localhost\r\nContent-Type: multipart/form-data; boundary=XyZ\r\nTransfer-Encoding: chunked\r\n\r\n"
        block = b"\x00" * MiB
        chunks = [b"%x\r\n%s\r\n" % (len(part), part)] + [b"%x\r\n%s\r\n" % (len(block), block)] * (limit // MiB + 16)
        t0 = time.perf_counter()
        status, body, secs = _raw_http(port, head, chunks, read_timeout=30)
        assert status == 413 and b"limit of %d bytes" % limit in body, (status, body[:200])
        sent_s = time.perf_counter() - t0
    # The multipart parser spools files to disk: a 64 MiB body never sits in memory.
    assert mem.growth_mib < 48, f"peak RSS grew {mem.growth_mib:.0f} MiB for a {limit // MiB} MiB streamed body"
    with httpx.Client(base_url=server.http, timeout=30) as http:
        cases = {
            # thousands of tiny parts: refused by count, not parsed one by one into memory
            "10000 frames parts": (
                b"".join(
                    b'--XyZ\r\nContent-Disposition: form-data; name="frames"; filename="%d"\r\n\r\nx\r\n' % i
                    for i in range(10000)
                )
                + b"--XyZ--\r\n",
                413,
            ),
            "10000 text fields": (
                b"".join(b'--XyZ\r\nContent-Disposition: form-data; name="f%d"\r\n\r\nx\r\n' % i for i in range(10000))
                + b"--XyZ--\r\n",
                413,
            ),
            "a 3 MiB text field": (
                b'--XyZ\r\nContent-Disposition: form-data; name="sensor"\r\n\r\n'
                + b"a" * (3 * MiB)
                + b"\r\n--XyZ--\r\n",
                400,
            ),
            # (the multipart parser drops an unterminated part, so the field is then missing)
            "no closing boundary": (b'--XyZ\r\nContent-Disposition: form-data; name="sensor"\r\n\r\nsim_tip_0', 422),
            "garbage": (os.urandom(5000), 400),
        }
        for why, (payload, status) in cases.items():
            t0 = time.perf_counter()
            r = http.post(
                "/v1/predict",
                content=payload,
                headers={"content-type": "multipart/form-data; boundary=" + boundary.decode()},
            )
            assert r.status_code == status, (why, r.status_code, r.text[:300])
            assert r.json()["error"] and time.perf_counter() - t0 < 5, why
        # JSON nested 100000 deep, and a frames list of a million entries.
        r = http.post(
            "/v1/predict", content=b"[" * 100000 + b"]" * 100000, headers={"content-type": "application/json"}
        )
        assert r.status_code == 400 and r.json()["error"], r.text[:300]
        r = http.post(
            "/v1/predict",
            content=b'{"sensor": "sim_tip_0", "frames": [' + b'"", ' * 1_000_000 + b'""]}',
            headers={"content-type": "application/json"},
        )
        assert r.status_code == 413 and "limit" in r.json()["error"], r.text[:300]
        assert http.get("/v2/health/ready").status_code == 200
    print(f"\n{limit // MiB} MiB streamed body refused after {sent_s:.1f} s, peak RSS +{mem.growth_mib:.1f} MiB")


# ------------------------------------------------------------------------------------------------ WebSocket


def _answers_until_good(ws, sensor: str) -> list[dict]:
    out = []
    while True:
        a = json.loads(ws.recv(timeout=15))
        out.append(a)
        if a.get("sensor") == sensor and "Fz" in a:
            return out


def test_websocket_malformed_messages_never_kill_a_socket_or_the_worker(server):
    hand = server.ws + "/v1/stream"
    garbage = [
        ("text", "hello"),
        ("empty text", ""),
        ("json text", json.dumps({"sensor": "sim_tip_0", "frame": "AAAA"})),
        ("empty binary", b""),
        ("one byte", b"\x05"),
        ("id length 0", b"\x00sim_tip_0" + GOOD),
        ("id longer than message", bytes([200]) + b"sim_tip_0"),
        ("id not UTF-8", bytes([4]) + b"\xff\xfe\xfd\xfc" + GOOD),
        ("id with a path", bytes([9]) + b"../../etc" + GOOD),
        ("unknown sensor", bytes([5]) + b"ghost" + GOOD),
        ("id only, no frame", bytes([9]) + b"sim_tip_1"),
        ("random frame", bytes([9]) + b"sim_tip_1" + os.urandom(500)),
        ("60000x60000 frame", bytes([9]) + b"sim_tip_1" + png_claiming(60000, 60000)),
        ("16-bit frame", bytes([9]) + b"sim_tip_1" + encode_png(np.full((20, 20), 40000, np.uint16))),
    ]
    good = bytes([9]) + b"sim_tip_0" + GOOD
    with connect(hand, open_timeout=10) as ws:
        for why, message in garbage:
            ws.send(message)
            ws.send(good)
            answers = _answers_until_good(ws, "sim_tip_0")
            errors = answers[:-1]
            assert len(errors) == 1, (why, answers)
            assert errors[0]["error"] and errors[0]["code"] not in ("internal_error",), (why, errors[0])
        # A socket streams at most ws_max_sensors_per_socket (3) sensors; the 4th is refused, the others go on.
        from model_store import ModelStore, SensorRecord

        store = ModelStore(server.settings.store)
        for extra in ("abuse_tip_a", "abuse_tip_b"):
            store.put_sensor(SensorRecord(id=extra, model="default"))
        wait_for(
            lambda: httpx.get(server.http + "/v1/sensors/abuse_tip_b").json()["status"] == "ready",
            what="sensors served",
        )
        ws.send(bytes([11]) + b"abuse_tip_a" + GOOD)  # lanes: sim_tip_0, sim_tip_1, abuse_tip_a
        assert "Fz" in json.loads(ws.recv(timeout=15))
        ws.send(bytes([11]) + b"abuse_tip_b" + GOOD)
        refused = json.loads(ws.recv(timeout=15))
        assert refused["code"] == "too_many_sensors" and refused["sensor"] == "abuse_tip_b", refused
        ws.send(good)
        assert "Fz" in json.loads(ws.recv(timeout=15))

    # Oversized messages: our JSON error then close 1009 (up to 2x the limit), or uvicorn's own 1009 beyond it.
    for size in (WS_LIMIT + 1, 3 * WS_LIMIT):
        with connect(server.ws + "/v1/stream?sensor=sim_tip_0", open_timeout=10, max_size=None) as ws:
            ws.send(b"\x89PNG" + b"\x00" * size)
            with pytest.raises(ConnectionClosed) as closed:
                while True:
                    a = json.loads(ws.recv(timeout=15))
                    assert a["code"] == "message_too_big" and str(WS_LIMIT) in a["error"], a
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009
    # Single-sensor sockets: bad or missing ids are refused with a message and a policy close.
    for query in ("?sensor=", "?sensor=..%2F..%2Fetc", "?sensor=" + "a" * 300, "?sensor=ghost"):
        with connect(server.ws + "/v1/stream" + query, open_timeout=10) as ws:
            try:
                first = json.loads(ws.recv(timeout=15))
                assert first["error"], first
                with pytest.raises(ConnectionClosed) as closed:
                    ws.recv(timeout=15)
                assert closed.value.rcvd.code == 1008, query
            except ConnectionClosed as e:
                pytest.fail(f"{query}: closed without an error message ({e})")
    # A client that vanishes mid-message (TCP reset) leaves no dead lane behind.
    with connect(server.ws + "/v1/stream?sensor=sim_tip_2", open_timeout=10) as ws:
        ws.send(GOOD)
        ws.socket.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        ws.socket.close()
    # The worker is alive and every socket is cleaned up.
    with connect(server.ws + "/v1/stream?sensor=sim_tip_0", open_timeout=10) as ws:
        ws.send(GOOD)
        assert "Fz" in json.loads(ws.recv(timeout=15))

    def open_sockets() -> float:
        for line in httpx.get(server.http + "/metrics").text.splitlines():
            if line.startswith("tactile_ws_connections "):
                return float(line.split()[1])
        return -1.0

    wait_for(lambda: open_sockets() == 0, what="all sockets closed")
    assert httpx.get(server.http + "/v2/health/ready").status_code == 200


# ------------------------------------------------------------------------------------------------ auth

# POSTs that only compute (inference): everything else that is not GET/HEAD changes the store and needs the key.
READ_ONLY_POSTS = {"/v1/predict", "/v2/models/{name}/infer", "/v2/models/{name}/versions/{version}/infer"}
PATH_VALUES = {
    "name": "default",
    "alias": "production",
    "version": "1",
    "sensor_id": "sim_tip_2",
    "job_id": "cal-20261215T000000-00000000",
}


def _walk_routes(routes, prefix: str = ""):
    """Every route of the app, through included routers (FastAPI >= 0.16x keeps them as included-router objects)."""
    for route in routes:
        inner = getattr(route, "original_router", None)
        if inner is not None:
            yield from _walk_routes(inner.routes, prefix + (getattr(route.include_context, "prefix", "") or ""))
        elif hasattr(route, "routes") and not isinstance(route, APIRoute):
            yield from _walk_routes(route.routes, prefix + getattr(route, "path", ""))
        else:
            yield prefix, route


def mutating_endpoints(app) -> list[tuple[str, str]]:
    out = []
    for prefix, route in _walk_routes(app.routes):
        methods = getattr(route, "methods", None) or set()
        path = prefix + route.path
        for method in sorted(methods - {"GET", "HEAD", "OPTIONS"}):
            if not (method == "POST" and path in READ_ONLY_POSTS):
                out.append((method, path))
    return out


def test_every_mutating_endpoint_needs_the_key_and_the_key_never_leaks(server, caplog):
    caplog.set_level(logging.DEBUG)
    endpoints = mutating_endpoints(server.app)
    # The four known ones are found, and every one of them documents its 401/403.
    assert {p for _, p in endpoints} >= {
        "/v1/models/{name}/versions",
        "/v1/models/{name}/aliases/{alias}",
        "/v1/sensors",
        "/v1/sensors/{sensor_id}",
    }
    doc = httpx.get(server.http + "/openapi.json").json()["paths"]
    wrong_keys = [
        {"Authorization": "Bearer wrong-key-0000"},
        {"X-API-Key": "wrong-key-0000"},
        {"X-API-Key": KEY[:-1]},
        {"X-API-Key": KEY + "x"},
        {"Authorization": "Bearer " + KEY.upper()},
        {"X-API-Key": "wr\u00f8ng-k\u00e9y".encode("latin-1")},  # not ASCII
    ]
    missing_keys = [
        {},
        {"Authorization": "Bearer"},
        {"Authorization": "Basic " + KEY},
        {"Authorization": KEY},
        {"X-API-Key": ""},
    ]
    body = {"version": "1", "id": "auth_tip", "model": "default"}
    with httpx.Client(base_url=server.http, timeout=30) as http:
        before = http.get("/v1/models/default").json()
        for method, template in endpoints:
            responses = doc[template][method.lower()]["responses"]
            assert {"401", "403"} <= set(responses), (method, template, sorted(responses))
            path = template.format(**PATH_VALUES)
            for headers in missing_keys:
                r = http.request(method, path, json=body, headers=headers)
                assert r.status_code == 401, (method, path, headers, r.text)
                assert r.headers["WWW-Authenticate"] == "Bearer" and "API key" in r.json()["error"]
            for headers in wrong_keys:
                r = http.request(method, path, json=body, headers=headers)
                assert r.status_code == 403, (method, path, headers, r.text)
                assert r.json()["code"] == "forbidden"
                for leaked in (*headers.values(), KEY):
                    leaked = leaked.decode("latin-1") if isinstance(leaked, bytes) else leaked
                    assert leaked.split()[-1] not in r.text, (method, path, r.text)
        # Nothing changed in the store.
        assert http.get("/v1/models/default").json()["versions"] == before["versions"]
        assert http.get("/v1/sensors/sim_tip_2").status_code == 200
        # A refused upload *with* the key: its error body names the problem, not the key.
        r = http.post(
            "/v1/models/default/versions", headers=AUTH, files={"file": ("m", b"x"), "manifest": ("m.json", b"{}")}
        )
        assert r.status_code == 422 and KEY not in r.text
        metrics = http.get("/metrics").text
    logged = caplog.text + "".join(str(getattr(rec, "__dict__", "")) for rec in caplog.records)
    assert caplog.records, "no log records captured"
    assert KEY not in logged and "wrong-key-0000" not in logged and KEY not in metrics
