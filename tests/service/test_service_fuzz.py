"""Property tests of the API: schemathesis cases generated from the service's own OpenAPI schema, and random
WebSocket messages. Whatever arrives, the answer is never a 5xx, every error is JSON, and the worker lives on."""

from __future__ import annotations

import json
import os

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from websockets.sync.client import connect

from support import AUTH, LiveServer, build_default_model, frames, make_settings

EXAMPLES = int(os.environ.get("TACTILE_FUZZ_EXAMPLES", "12"))


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    saved = {
        k: os.environ.pop(k) for k in list(os.environ) if k.startswith("TACTILE_") and k != "TACTILE_FUZZ_EXAMPLES"
    }
    tmp = tmp_path_factory.mktemp("fuzz")
    with LiveServer(make_settings(tmp, build_default_model(tmp / "default_model"))) as s:
        yield s
    os.environ.update(saved)


def test_openapi_fuzz_never_5xx(server):
    schema = schemathesis.openapi.from_url(server.http + "/openapi.json")
    seen: dict[int, int] = {}
    failures = []
    operations = [op.ok() for op in schema.get_all_operations()]
    assert len(operations) >= 14
    for op in operations:

        @settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), database=None)
        @given(case=op.as_strategy(), with_key=st.booleans())
        def check(case, with_key):
            r = case.call(base_url=server.http, headers=AUTH if with_key else None, timeout=30)
            seen[r.status_code] = seen.get(r.status_code, 0) + 1
            is_json = "json" in str(r.headers.get("content-type", ""))
            if r.status_code >= 500 or (r.status_code >= 400 and not is_json):
                failures.append(f"{op.method.upper()} {op.path} -> {r.status_code}: {r.text[:200]}")

        check()
    assert not failures, failures[:10]
    assert sum(seen.values()) >= len(operations) and any(code >= 400 for code in seen)
    assert httpx.get(server.http + "/v2/health/ready").status_code == 200


GOOD = frames(1, seed=2)[0]


@settings(max_examples=3 * EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), database=None)
@given(
    messages=st.lists(
        st.one_of(
            st.binary(max_size=300),
            st.text(max_size=50),
            st.builds(
                lambda sid, tail: bytes([len(sid)]) + sid + tail,
                st.sampled_from([b"sim_tip_0", b"sim_tip_1", b"ghost"]),
                st.binary(max_size=80),
            ),
            st.just(bytes([9]) + b"sim_tip_0" + GOOD),
        ),
        min_size=1,
        max_size=6,
    )
)
def test_hand_socket_survives_random_messages(server, messages):
    with connect(server.ws + "/v1/stream", open_timeout=10) as ws:
        for m in messages:
            ws.send(m)
        # A good frame after the noise is still answered: the socket and its lanes are alive.
        ws.send(bytes([9]) + b"sim_tip_0" + GOOD)
        while True:
            answer = json.loads(ws.recv(timeout=20))
            assert ("error" in answer and answer["code"] != "internal_error") or "Fz" in answer, answer
            if answer.get("sensor") == "sim_tip_0" and "Fz" in answer:
                last_good = answer
                expected = sum(1 for m in messages if isinstance(m, bytes) and m[:10] == bytes([9]) + b"sim_tip_0")
                if last_good["seq"] + last_good["dropped"] >= expected:
                    break
