"""Reliability: kill -9 of a real ``tactile-serve`` while fingertips stream over WebSocket and an engineer uploads a
checkpoint and moves aliases through the API, at a random moment; then restart on the same store.

After every kill: the store verifies (every version, every alias points at a version that exists), the restarted
service serves exactly what the store says (the versions and aliases of ``/v1/models`` are the store's), nothing
the killed service had confirmed (201/200) is lost, and an upload that was cut off is either whole or absent.
The number of trials is ``TACTILE_KILL_TRIALS`` (default 2; each costs a restart).
"""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
from websockets.sync.client import connect

from model_store import ModelStore
from support import KEY, build_default_model, frames, wait_for

TRIALS = int(os.environ.get("TACTILE_KILL_TRIALS", "2"))
FR = frames(4, seed=9)
TIPS = ["sim_tip_0", "sim_tip_1", "sim_tip_2"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve(port: int, store: Path, default_dir: Path, log: Path) -> subprocess.Popen:
    exe = Path(sys.executable).with_name("tactile-serve")
    env = {k: v for k, v in os.environ.items() if not k.startswith("TACTILE_")}
    env.update(
        TACTILE_DEFAULT_MODEL_DIR=str(default_dir),
        TACTILE_SHIPPED_MODELS="{}",
        TACTILE_API_KEY=KEY,
        TACTILE_RELOAD_POLL_S="0.1",
        TACTILE_UNLOAD_GRACE_S="0.2",
    )
    cmd = [str(exe), "--host", "127.0.0.1", "--port", str(port), "--store", str(store)]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=log.open("ab"))


def _wait_ready(base: str, proc: subprocess.Popen, log: Path) -> None:
    def ready():
        assert proc.poll() is None, log.read_text()[-3000:]
        try:
            return httpx.get(base + "/v2/health/ready", timeout=2).status_code == 200
        except httpx.HTTPError:
            return False

    wait_for(ready, 90, interval=0.1, what="tactile-serve ready")


def _models_view(base: str) -> dict:
    return {
        m["name"]: {"versions": m["versions"], "aliases": m["aliases"]}
        for m in httpx.get(base + "/v1/models", timeout=10).json()
    }


def _store_view(store: ModelStore) -> dict:
    return {
        n: {"versions": [v.version for v in store.versions(n)], "aliases": store.aliases(n)}
        for n in store.list_models()
    }


def _stream(port: int, stop: threading.Event, seen: list) -> None:
    """A hand of three fingertips streaming until the server dies."""
    try:
        with connect(f"ws://127.0.0.1:{port}/v1/stream", open_timeout=10) as ws:
            i = 0
            while not stop.is_set():
                tip = TIPS[i % 3]
                ws.send(bytes([len(tip)]) + tip.encode() + FR[i % len(FR)])
                seen.append(json.loads(ws.recv(timeout=10)))
                i += 1
    except Exception as e:  # the kill: connection reset / closed
        seen.append({"ended": type(e).__name__})


def _engineer(base: str, default_dir: Path, stop: threading.Event, confirmed: list) -> None:
    """Uploads and alias moves, as fast as the service takes them; records what the service confirmed."""
    files = {
        "file": ("model.safetensors", (default_dir / "model.safetensors").read_bytes()),
        "manifest": ("manifest.json", (default_dir / "manifest.json").read_bytes()),
    }
    with httpx.Client(base_url=base, timeout=30, headers={"X-API-Key": KEY}) as http:
        try:
            while not stop.is_set():
                r = http.post("/v1/models/default/versions", files=files, data={"aliases": "latest"})
                if r.status_code == 201:
                    confirmed.append(("version", r.json()["version"]))
                    v = r.json()["version"]
                    r = http.put("/v1/models/default/aliases/production", json={"version": v})
                    if r.status_code == 200:
                        confirmed.append(("production", v))
        except httpx.HTTPError:
            pass  # the kill


def test_kill_9_mid_stream_and_mid_upload_then_restart_serves_the_same_versions(tmp_path):
    default_dir = build_default_model(tmp_path / "default_model")
    store_dir = tmp_path / "store"
    log = tmp_path / "serve.log"
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    rng = random.Random(int(os.environ.get("TACTILE_KILL_SEED", "7")))
    proc = _serve(port, store_dir, default_dir, log)
    report = []
    try:
        _wait_ready(base, proc, log)
        for trial in range(TRIALS):
            stop = threading.Event()
            seen: list = []
            confirmed: list = []
            threads = [
                threading.Thread(target=_stream, args=(port, stop, seen), daemon=True),
                threading.Thread(target=_engineer, args=(base, default_dir, stop, confirmed), daemon=True),
            ]
            for t in threads:
                t.start()
            # The random moment counts from the first answer, so a slow box still kills mid-activity.
            wait_for(lambda: any("Fz" in a for a in seen), 60, what="the stream answering")
            delay = rng.uniform(0.0, 2.2)
            time.sleep(delay)
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
            stop.set()
            for t in threads:
                t.join(20)

            store = ModelStore(store_dir)
            for name in store.list_models():  # every version whole, every alias on an existing version
                for v in store.versions(name):
                    store.verify(name, v.version)
                for alias, v in store.aliases(name).items():
                    assert (Path(store.root) / "models" / name / v).is_dir(), (alias, v)
            on_disk = _store_view(store)
            for kind, v in confirmed:  # nothing the service confirmed is lost
                if kind == "version":
                    assert v in on_disk["default"]["versions"], (trial, confirmed, on_disk)
            last_prod = [v for kind, v in confirmed if kind == "production"]
            if last_prod:  # production is the last confirmed move, or a later one that was cut off after writing
                assert int(on_disk["default"]["aliases"]["production"]) >= int(last_prod[-1]), (confirmed, on_disk)
            answered = [a for a in seen if "Fz" in a]
            assert answered and all(a["version"] in on_disk["default"]["versions"] for a in answered)

            proc = _serve(port, store_dir, default_dir, log)
            _wait_ready(base, proc, log)
            assert _models_view(base) == on_disk, (trial, on_disk)
            # The restarted service serves production's version to the fingertips and answers at once.
            prod = on_disk["default"]["aliases"]["production"]
            wait_for(
                lambda: all(s["version"] == prod for s in httpx.get(base + "/v1/sensors").json()), what="sensors served"
            )
            with connect(f"ws://127.0.0.1:{port}/v1/stream?sensor=sim_tip_0", open_timeout=10) as ws:
                ws.send(FR[0])
                assert json.loads(ws.recv(timeout=10))["version"] == prod
            report.append(
                f"trial {trial}: kill after {delay:.2f} s, {len(answered)} frames answered, "
                f"{sum(k == 'version' for k, _ in confirmed)} uploads confirmed, {len(on_disk['default']['versions'])} versions "
                f"(numbers skipped by a kill: {sorted(set(range(1, int(on_disk['default']['versions'][-1]) + 1)) - set(map(int, on_disk['default']['versions'])))}), "
                f"leftovers in .tmp {len(store.pending_tmp())}"
            )
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(20)
    text = log.read_text()
    assert KEY not in text
    print("\n" + "\n".join(report))
