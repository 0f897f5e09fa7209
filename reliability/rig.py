"""Shared pieces of the long reliability checks: a real ``tactile-serve`` on loopback, the five-fingertip rig that
streams to it over WebSocket on a fixed schedule, and samplers for server memory and latency.

Everything runs on 127.0.0.1 and is bounded in time. The model is ``service/default_model/`` when it exists (what
the service seeds an empty store with), else a fresh simple_cnn checkpoint at 128 px (the Bristol CNN size), built
here; the store is a temporary folder unless ``--store`` is given.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
KEY = "reliability-key-" + os.urandom(6).hex()
TIPS = [f"sim_tip_{i}" for i in range(5)]
RESULTS = REPO / "reliability" / "results"
FIGURES = REPO / "docs" / "figures"


def default_model_dir(workdir: Path) -> tuple[Path, str]:
    """The default model folder (checkpoint + sensors.json) and a description of it (starting with
    "service/default_model" when it is the shipped one)."""
    shipped = REPO / "service" / "default_model"
    if (shipped / "model.safetensors").is_file() and (shipped / "manifest.json").is_file():
        manifest = json.loads((shipped / "manifest.json").read_text())
        ckpt = manifest.get("checkpoint", {})
        folder = workdir / "default_model"
        shutil.copytree(shipped, folder)
        _write_sensors(folder)
        return folder, f"service/default_model ({ckpt.get('arch')}, {ckpt.get('preprocess', {}).get('size')} px)"
    from tests.support import make_checkpoint

    folder = make_checkpoint(workdir / "default_model", arch="simple_cnn", size=128, filters=32, fc_units=512)
    _write_sensors(folder)
    return folder, "simple_cnn 128 px, 32 filters, fc 512 (untrained; service/default_model/ was not there yet)"


def _write_sensors(folder: Path) -> None:
    """Five fingertips on the default model (kept if the shipped sensors.json already lists them)."""
    path = folder / "sensors.json"
    existing = []
    if path.is_file():
        raw = json.loads(path.read_text())
        existing = raw.get("sensors", []) if isinstance(raw, dict) else raw
    ids = {e["id"] for e in existing}
    extra = [{"id": t, "model": "default", "notes": "reliability rig"} for t in TIPS if t not in ids]
    path.write_text(json.dumps(existing + extra))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``tactile-serve`` in a subprocess on 127.0.0.1, its JSON log in ``log``."""

    def __init__(self, store: Path, default_dir: Path, log: Path, **env: str):
        self.port = free_port()
        self.store = store
        self.log = log
        e = {k: v for k, v in os.environ.items() if not k.startswith("TACTILE_")}
        e.update(
            TACTILE_DEFAULT_MODEL_DIR=str(default_dir),
            TACTILE_SHIPPED_MODELS="{}",
            TACTILE_API_KEY=KEY,
            TACTILE_LOG_LEVEL="WARNING",
        )
        e.update({k: str(v) for k, v in env.items()})
        exe = Path(sys.executable).with_name("tactile-serve")
        cmd = [str(exe), "--host", "127.0.0.1", "--port", str(self.port), "--store", str(store)]
        self.proc = subprocess.Popen(cmd, env=e, stdout=subprocess.DEVNULL, stderr=log.open("ab"))

    @property
    def http(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def wait_ready(self, timeout: float = 120) -> float:
        import httpx

        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if self.proc.poll() is not None:
                raise RuntimeError(f"tactile-serve exited: {self.log.read_text()[-2000:]}")
            try:
                if httpx.get(self.http + "/v2/health/ready", timeout=2).status_code == 200:
                    return time.monotonic() - t0
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise TimeoutError("tactile-serve not ready")

    def rss_mib(self) -> float:
        with open(f"/proc/{self.proc.pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
        return float("nan")

    def metrics(self) -> str:
        import httpx

        return httpx.get(self.http + "/metrics", timeout=10).text

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)


def server_5xx(metrics_text: str) -> dict[str, float]:
    """``tactile_requests_total`` samples with a 5xx status (HTTP requests and WebSocket frames)."""
    out = {}
    for m in re.finditer(r"^tactile_requests_total\{([^}]*)\} (\S+)$", metrics_text, re.M):
        labels = dict(re.findall(r'(\w+)="([^"]*)"', m.group(1)))
        # Readiness answers 503 until the models are loaded, by design: not a failure.
        if labels.get("endpoint", "").endswith("/ready"):
            continue
        if labels.get("status", "").startswith("5") and float(m.group(2)) > 0:
            out[f"{labels.get('endpoint')} {labels.get('status')}"] = out.get(
                f"{labels.get('endpoint')} {labels.get('status')}", 0
            ) + float(m.group(2))
    return out


def raw_frames(n: int = 16, side: int = 240, seed: int = 0) -> list[bytes]:
    """Raw-camera-like grey frames (the whole pipeline runs: decode, threshold, mask, resize)."""
    from tests.support import frames

    return frames(n, side=side, seed=seed)


def tip_frames(sensor: str, shipped_model: bool, n: int = 64) -> list[bytes]:
    """What a fingertip of the rig sends: for the shipped default model (trained on the simulated hand), frames of
    that very simulated fingertip through a contact loop; for the stand-in model, synthetic raw 240x240 frames."""
    if not shipped_model:
        return raw_frames(16, side=240, seed=sum(map(ord, sensor)))
    from service.rig import build_fingertips  # tactile-rig's fingertips: the same hand, loop and rendering

    return build_fingertips([sensor], frames_per_loop=n, sim_seed=0, n_hand=len(TIPS))[0].frames


@dataclass
class Stream:
    """One fingertip's socket(s): what was sent when, what came back. Counts are summed over connections (the
    server numbers frames per socket), so a reconnect after a dropped connection is accounted for, not hidden."""

    sensor: str
    sent: int = 0
    answered: int = 0
    errors: dict = field(default_factory=dict)
    dropped: int = 0  # the server's counts, from the latest answer of each connection, summed
    latencies: list = field(default_factory=list)  # (answer time, client latency s, server latency ms)
    versions: dict = field(default_factory=dict)
    disconnects: list = field(default_factory=list)  # (monotonic time, reason)
    error_examples: dict = field(default_factory=dict)  # code -> the first message with that code
    unanswered_at_disconnect: int = 0

    @property
    def lost(self) -> int:
        return self.sent - self.answered - sum(self.errors.values()) - self.dropped

    def summary(self) -> dict:
        lat = np.array([x[1] for x in self.latencies]) * 1000 if self.latencies else np.array([np.nan])
        return {
            "sensor": self.sensor,
            "sent": self.sent,
            "answered": self.answered,
            "errors": dict(self.errors),
            "dropped": self.dropped,
            "lost": self.lost,
            "p50_ms": float(np.nanpercentile(lat, 50)),
            "p99_ms": float(np.nanpercentile(lat, 99)),
            "versions": dict(self.versions),
            "error_examples": dict(self.error_examples),
            "disconnects": [r for _, r in self.disconnects],
            "unanswered_at_disconnect": self.unanswered_at_disconnect,
        }


async def run_stream(
    url: str,
    stream: Stream,
    frames: list[bytes],
    rate_hz: float,
    stop: asyncio.Event,
    *,
    read: bool = True,
    drain_s: float = 15.0,
) -> None:
    """Send frames at ``rate_hz`` on a fixed schedule (open loop: never waits for answers) until ``stop``; read the
    answers concurrently (unless ``read`` is False: a slow consumer); then wait up to ``drain_s`` for the tail.
    A connection that dies is recorded (with the frames it left unanswered, which then count as lost) and reopened."""
    import websockets

    period = 1.0 / rate_hz
    t_next = time.monotonic()
    i = 0
    while not stop.is_set():
        conn = {"sent": 0, "answered": 0, "errors": 0, "dropped": 0}
        send_times: dict[int, float] = {}
        try:
            # No client keepalive pings: a starved client must not close a healthy socket (the server pings).
            async with websockets.connect(
                url, max_size=None, open_timeout=30, close_timeout=2, ping_interval=None
            ) as ws:
                done_sending = asyncio.Event()

                async def receiver():
                    while True:
                        if (
                            done_sending.is_set()
                            and conn["answered"] + conn["errors"] + conn["dropped"] >= conn["sent"]
                        ):
                            return
                        try:
                            text = await asyncio.wait_for(ws.recv(), timeout=1.0)
                        except asyncio.TimeoutError:
                            continue
                        now = time.monotonic()
                        a = json.loads(text)
                        if "error" in a:
                            conn["errors"] += 1
                            stream.errors[a.get("code", "?")] = stream.errors.get(a.get("code", "?"), 0) + 1
                            stream.error_examples.setdefault(a.get("code", "?"), str(a.get("error"))[:300])
                            send_times.pop(a.get("seq"), None)
                            continue
                        conn["answered"] += 1
                        stream.answered += 1
                        if a.get("dropped", 0) > conn["dropped"]:
                            stream.dropped += a["dropped"] - conn["dropped"]
                            conn["dropped"] = a["dropped"]
                        stream.versions[a["version"]] = stream.versions.get(a["version"], 0) + 1
                        t_sent = send_times.pop(a.get("seq"), None)
                        if t_sent is not None:
                            stream.latencies.append((now, now - t_sent, a.get("latency_ms")))

                rx = asyncio.create_task(receiver()) if read else None
                while not stop.is_set():
                    now = time.monotonic()
                    if now < t_next:
                        await asyncio.sleep(t_next - now)
                    send_times[conn["sent"]] = time.monotonic()
                    await ws.send(frames[i % len(frames)])
                    conn["sent"] += 1
                    stream.sent += 1
                    i += 1
                    t_next += period
                    if time.monotonic() - t_next > 1.0:  # fell more than a second behind (CPU starved): do not burst
                        t_next = time.monotonic()
                    if rx is not None and rx.done():
                        rx.result()  # re-raise the receiver's failure (connection closed)
                done_sending.set()
                if rx is not None:
                    try:
                        await asyncio.wait_for(rx, timeout=drain_s)
                    except asyncio.TimeoutError:
                        pass
                return
        except (websockets.ConnectionClosed, OSError, asyncio.TimeoutError) as e:
            code = getattr(getattr(e, "rcvd", None), "code", None)
            stream.disconnects.append((time.monotonic(), f"{type(e).__name__} (close code {code}): {e}"[:200]))
            if read:
                stream.unanswered_at_disconnect += conn["sent"] - conn["answered"] - conn["errors"] - conn["dropped"]
            else:
                return  # a slow consumer's socket is expected to be cut
            await asyncio.sleep(0.5)


def windows(latencies: list, t0: float, width_s: float) -> list[tuple[float, float, float, int]]:
    """(window start s, p50 ms, p99 ms, n) of client latencies in consecutive windows."""
    if not latencies:
        return []
    arr = np.array([(t - t0, lat * 1000) for t, lat, _ in latencies])
    out = []
    end = arr[:, 0].max()
    w = 0.0
    while w <= end:
        sel = arr[(arr[:, 0] >= w) & (arr[:, 0] < w + width_s), 1]
        if len(sel):
            out.append((w, float(np.percentile(sel, 50)), float(np.percentile(sel, 99)), int(len(sel))))
        w += width_s
    return out


def workdir(keep: str | None) -> Path:
    if keep:
        p = Path(keep)
        p.mkdir(parents=True, exist_ok=True)
        return p
    return Path(tempfile.mkdtemp(prefix="tactile-reliability-"))


def save_json(name: str, data: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / name
    path.write_text(json.dumps(data, indent=2, default=float))
    return path
