"""Shared pieces of the long reliability checks: a real ``tactile-serve`` on loopback (``bench.common.Server``, the
one server harness of the benchmarks and these checks), the five-fingertip rig that streams to it over WebSocket on
a fixed schedule through ``tactile_client``'s async streams, and samplers for server memory and latency.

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
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bench import common  # noqa: E402
from bench.common import free_port  # noqa: E402, F401 - the scripts' rig.free_port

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


class Server(common.Server):
    """``tactile-serve`` in a subprocess on 127.0.0.1 with the rig's API key, launched at once (``wait_ready()``
    next); its JSON log in ``log``. ``env``: TACTILE_* variables, e.g. ``TACTILE_WS_PENDING_FRAMES=8``."""

    def __init__(self, store: Path, default_dir: Path, log: Path, **env: str):
        spec = common.Server.tactile_serve(store, default_dir, log, api_key=KEY, **env)
        super().__init__(spec.name, spec.cmd, spec.env, spec.port, spec.ready_path, log_path=log, store=store)
        self.launch()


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
    """One fingertip's record over its socket(s): what was sent, what came back. The counts are
    ``tactile_client``'s, over every connection, so a reconnect after a dropped connection is accounted for, not
    hidden: ``unanswered_at_disconnect`` is the client's ``lost`` (frames in flight when a socket went away)."""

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

    def record(self, answer) -> None:
        """One ``tactile_client.StreamAnswer``."""
        if not answer.ok:
            code = answer.code or "?"
            self.errors[code] = self.errors.get(code, 0) + 1
            self.error_examples.setdefault(code, str(answer.error)[:300])
            return
        self.answered += 1
        self.versions[answer.version] = self.versions.get(answer.version, 0) + 1
        if answer.rtt_ms is not None:
            self.latencies.append((time.monotonic(), answer.rtt_ms / 1000.0, answer.latency_ms))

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
    base_url: str,
    stream: Stream,
    frames: list[bytes],
    rate_hz: float,
    stop: asyncio.Event,
    *,
    read: bool = True,
    drain_s: float = 15.0,
) -> None:
    """Send frames on ``WS /v1/stream?sensor=<stream.sensor>`` of the service at ``base_url`` at ``rate_hz`` on a
    fixed schedule (open loop: never waits for answers) until ``stop``; read the answers concurrently (unless
    ``read`` is False: a slow consumer, whose socket is expected to be cut and is not reopened); then wait up to
    ``drain_s`` for the tail. A connection that dies is recorded and reopened by the client (every 0.5 s until it
    opens again); the frames it left unanswered count as lost."""
    from tactile_client import AsyncTactileClient, TactileError

    period = 1.0 / rate_hz
    # No client keepalive pings: a starved client must not close a healthy socket (the server pings).
    options = dict(open_timeout=30, close_timeout=2, ping_interval=None, backoff_s=0.5, max_backoff_s=0.5)
    options["retries"] = 0 if not read else 10**6
    async with AsyncTactileClient(base_url) as tc:
        s = tc.stream(stream.sensor, **options)
        done_sending = asyncio.Event()

        async def receiver():
            while not (done_sending.is_set() and s.pending() == 0):
                answer = await s.recv(timeout=1.0)
                if answer is not None:
                    stream.record(answer)

        rx = None
        try:
            while not stop.is_set():
                try:
                    await s.__aenter__()
                    break
                except TactileError as e:  # not up (yet): keep trying, as a rig on a robot would
                    stream.disconnects.append((time.monotonic(), f"open: {e}"[:200]))
                    await asyncio.sleep(0.5)
            rx = asyncio.create_task(receiver()) if read else None
            t_next = time.monotonic()
            i = 0
            while not stop.is_set():
                now = time.monotonic()
                if now < t_next:
                    await asyncio.sleep(t_next - now)
                await s.send(frames[i % len(frames)])
                i += 1
                t_next += period
                if time.monotonic() - t_next > 1.0:  # fell more than a second behind (CPU starved): do not burst
                    t_next = time.monotonic()
                if rx is not None and rx.done():
                    rx.result()  # re-raise the receiver's failure
            done_sending.set()
            if rx is not None:
                try:
                    await asyncio.wait_for(rx, timeout=drain_s)
                except asyncio.TimeoutError:
                    pass
        except TactileError:
            pass  # the socket was cut for good (a slow consumer), or a reconnect gave up: recorded below
        finally:
            if rx is not None and not rx.done():
                rx.cancel()
                await asyncio.gather(rx, return_exceptions=True)
            await s.close()
            c = s.counts[stream.sensor]
            stream.sent, stream.dropped, stream.unanswered_at_disconnect = c.sent, c.dropped, c.lost
            stream.disconnects += [(d.at, d.reason) for d in s.disconnects]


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
