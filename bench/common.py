"""Shared pieces of the benchmark suite: machine facts, frames, checkpoints, server processes and the load drivers.

Everything here talks to loopback only and every loop is bounded by a duration and a count.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import os
import platform
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# The shared test helpers (tiny checkpoints, synthetic frames) live in tests/support.py, importable from the repo root.
if str(Path(__file__).resolve().parents[1]) not in sys.path:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

REPO = Path(__file__).resolve().parents[1]
REAL_DATA = Path(os.environ.get("TACTILE_REAL_DATA", REPO.parent / "shared" / "data" / "tactip_real"))


# ---- machine facts --------------------------------------------------------------------------------------------


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def cpu_flags() -> set[str]:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def machine_facts() -> dict:
    """What every number depends on; recorded beside each result (the box is shared, so the load average too)."""
    import torch

    flags = cpu_flags()
    return {
        "cpu_model": cpu_model(),
        "cpus": os.cpu_count(),
        "amx_bf16": "amx_bf16" in flags,
        "avx512_bf16": "avx512_bf16" in flags,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "torch_interop_threads": torch.get_num_interop_threads(),
        "python": platform.python_version(),
        "loadavg": [round(x, 2) for x in os.getloadavg()],
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "host": platform.node(),
    }


def loadavg() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def pct_ms(values, q) -> float | None:
    if not len(values):
        return None
    return round(float(np.percentile(np.asarray(values, dtype=np.float64) * 1000.0, q)), 2)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, timeout_s: float) -> None:
    """Until something accepts TCP connections on loopback ``port``."""
    end = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1):
                return
        except OSError:
            if time.monotonic() > end:
                raise RuntimeError(f"nothing listening on port {port} after {timeout_s:.0f} s") from None
            time.sleep(0.1)


def wait_ready(base_url: str, proc: subprocess.Popen, timeout_s: float = 120.0, interval_s: float = 0.05) -> float:
    """Until the tactile-serve ``proc`` at ``base_url`` answers /v2/health/ready with 200; the seconds it took.
    SystemExit when the process exits first or ``timeout_s`` passes."""
    import httpx

    t0 = time.perf_counter()
    while True:
        try:
            if httpx.get(base_url + "/v2/health/ready", timeout=1).status_code == 200:
                return time.perf_counter() - t0
        except httpx.HTTPError:
            pass
        if proc.poll() is not None:
            raise SystemExit(f"tactile-serve exited with {proc.returncode}")
        if time.perf_counter() - t0 > timeout_s:
            raise SystemExit(f"tactile-serve not ready after {timeout_s:.0f} s")
        time.sleep(interval_s)


# ---- frames and checkpoints -----------------------------------------------------------------------------------


def bench_frames(n: int = 64, seed: int = 0) -> tuple[list[bytes], str]:
    """PNG frames to send: real TacTip processed images when the data folder is there, else the simulated hand's
    raw camera frames (fingertip ``sim_tip_0`` through the rig's contact loop), which the shipped default model
    was trained on: its crop box needs the simulated camera's frame size, so arbitrary synthetic frames are refused."""
    folder = REAL_DATA / "cr_tactip" / "processed_images"
    if folder.is_dir():
        files = sorted(folder.glob("*.png"))
        if files:
            rng = np.random.default_rng(seed)
            pick = rng.choice(len(files), size=min(n, len(files)), replace=False)
            return [files[i].read_bytes() for i in pick], f"real: {folder} ({len(pick)} processed 420x420 binary PNGs)"
    from service.rig import build_fingertips

    tip = build_fingertips(["sim_tip_0"], n, 0, 5)[0]  # hand seed 0: the hand the default model was trained on
    return tip.frames, f"simulated: fingertip {tip.sensor} of the simulated hand (tactile-rig's frames), {n} raw frames"


def b64(frames: list[bytes]) -> list[str]:
    return [base64.b64encode(f).decode() for f in frames]


def make_bench_checkpoint(out_dir: Path, arch: str, size: int, seed: int = 0) -> Path:
    """An untrained checkpoint of ``arch`` (LoRA merged, as ``tactile-train`` writes them) plus ``sensors.json``
    listing five fingertips ``sim_tip_0..4``, so ``tactile-serve`` seeds a store from it."""
    import torch

    from tactile.checkpoint import CheckpointMeta, save_checkpoint
    from tactile.models import create_model
    from tactile.preprocess import PreprocessParams
    from tactile.targets import DEFAULT_TARGET_NAMES, TargetSpec
    from tests.support import RANGES

    torch.manual_seed(seed)
    config = {"image_size": size}
    if arch == "simple_cnn":
        config.update(filters=32, fc_units=512)
    model = create_model(arch, num_targets=len(DEFAULT_TARGET_NAMES), **config).eval()
    if hasattr(model, "merge_lora"):
        model.merge_lora()
    meta = CheckpointMeta(
        arch=arch,
        config=dict(model.config),
        preprocess=PreprocessParams(size=size, thresh=(11, -5), circle_mask_radius=size * 0.48),
        targets=TargetSpec(names=DEFAULT_TARGET_NAMES, ranges=RANGES),
        provenance={"data": [], "note": "untrained benchmark checkpoint (random weights)", "seed": seed},
    )
    folder = save_checkpoint(model, meta, out_dir)
    (folder / "sensors.json").write_text(json.dumps([{"id": f"sim_tip_{i}", "model": "default"} for i in range(5)]))
    return folder


# ---- server processes -----------------------------------------------------------------------------------------


@dataclass
class Server:
    """A server subprocess on 127.0.0.1 (tactile-serve, or a comparison server with its own ready path), with a
    psutil handle for CPU and RSS sampling when psutil is there. The one harness of the benchmarks and the
    reliability checks: ``Server.tactile_serve(...)`` builds a tactile-serve; ``start()`` = ``launch()`` +
    ``wait_ready()``."""

    name: str
    cmd: list[str]
    env: dict
    port: int
    ready_path: str = "/v2/health/ready"
    proc: subprocess.Popen | None = None
    ready_s: float | None = None
    log_path: Path | None = None
    store: Path | None = None
    _ps: object = None

    @classmethod
    def tactile_serve(
        cls,
        store: Path,
        default_dir: Path,
        log: Path | None,
        *,
        api_key: str | None = None,
        port: int | None = None,
        **env,
    ) -> Server:
        """``tactile-serve --store STORE`` seeded from ``default_dir`` (no shipped models), the caller's TACTILE_*
        variables removed, ``env`` added (names as given, e.g. ``TACTILE_WS_PENDING_FRAMES=8``)."""
        port = port or free_port()
        e = {k: v for k, v in os.environ.items() if not k.startswith("TACTILE_")}
        e.update(TACTILE_DEFAULT_MODEL_DIR=str(default_dir), TACTILE_SHIPPED_MODELS="{}", TACTILE_LOG_LEVEL="WARNING")
        if api_key:
            e["TACTILE_API_KEY"] = api_key
        e.update({k: str(v) for k, v in env.items()})
        exe = Path(sys.executable).with_name("tactile-serve")
        cmd = [str(exe)] if exe.exists() else [sys.executable, "-c", "from service.cli import main; main()"]
        cmd += ["--host", "127.0.0.1", "--port", str(port), "--store", str(store)]
        return cls("tactile-serve", cmd, e, port, "/v2/health/ready", log_path=log, store=store)

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    http = base

    @property
    def ws(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    @property
    def log(self) -> Path | None:
        return self.log_path

    def launch(self) -> None:
        """Start the process (its output appended to ``log_path``); does not wait."""
        log = open(self.log_path, "ab") if self.log_path else subprocess.DEVNULL
        try:
            self.proc = subprocess.Popen(self.cmd, env=self.env, stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
        finally:
            if log is not subprocess.DEVNULL:
                log.close()  # the child has its own copy
        try:
            import psutil

            self._ps = psutil.Process(self.proc.pid)
        except ImportError:  # CPU and RSS of children need psutil (the bench extra); rss_mib() reads /proc
            self._ps = None

    def _log_tail(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-2000:] if self.log_path else ""
        except OSError:
            return ""

    def wait_ready(self, timeout: float = 120.0, interval_s: float = 0.1) -> float:
        """Until ``ready_path`` answers 200; the seconds it took. RuntimeError (with the log's tail) when the
        process exits first, TimeoutError after ``timeout``."""
        import httpx

        t0 = time.perf_counter()
        while True:
            try:
                if httpx.get(self.base + self.ready_path, timeout=2).status_code == 200:
                    self.ready_s = round(time.perf_counter() - t0, 2)
                    return time.perf_counter() - t0
            except httpx.HTTPError:
                pass
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"{self.name} exited with {self.proc.returncode} before it was ready (log: {self.log_path})\n"
                    + self._log_tail()
                )
            if time.perf_counter() - t0 > timeout:
                raise TimeoutError(f"{self.name} not ready after {timeout:.0f} s (log: {self.log_path})")
            time.sleep(interval_s)

    def start(self, timeout_s: float = 300.0) -> None:
        """Launch and wait until ready; RuntimeError (the process stopped) when it exits or is not ready in time."""
        t0 = time.perf_counter()
        self.launch()
        try:
            self.wait_ready(timeout_s)
        except TimeoutError as e:
            self.stop()
            raise RuntimeError(str(e)) from None
        self.ready_s = round(time.perf_counter() - t0, 2)

    def processes(self):
        """The server and its children (LitServe runs its model in worker processes)."""
        if self._ps is None:
            return []
        import psutil

        try:
            return [self._ps, *self._ps.children(recursive=True)]
        except psutil.NoSuchProcess:
            return []

    def cpu_seconds(self) -> float:
        """User + system CPU seconds of the server and its children so far."""
        total = 0.0
        for p in self.processes():
            try:
                t = p.cpu_times()
                total += t.user + t.system
            except Exception:
                pass
        return total

    def rss_mib(self) -> float:
        """The server process's resident memory (MiB), from /proc."""
        try:
            with open(f"/proc/{self.proc.pid}/status") as f:
                for line in f:
                    if line.startswith("VmRSS:"):
                        return int(line.split()[1]) / 1024
        except OSError:
            pass
        return float("nan")

    def metrics(self) -> str:
        import httpx

        return httpx.get(self.base + "/metrics", timeout=10).text

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        kids = []
        if self._ps is not None:
            import psutil

            try:
                kids = self._ps.children(recursive=True)
            except psutil.NoSuchProcess:
                pass
        self.proc.terminate()
        try:
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
        for k in kids:  # only the children of the server we started
            try:
                k.kill()
            except Exception:
                pass


class ResourceMeter:
    """Samples CPU% (100 = one core) and RSS of a server and its children while a load runs."""

    def __init__(self, server: Server, interval_s: float = 0.25):
        self.server = server
        self.interval = interval_s
        self.cpu: list[float] = []
        self.rss: list[int] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = 0.0
        self._cpu0 = 0.0

    def _loop(self):
        while not self._stop.wait(self.interval):
            rss = 0
            for p in self.server.processes():
                try:
                    rss += p.memory_info().rss
                except Exception:
                    pass
            self.rss.append(rss)

    def __enter__(self):
        self._t0 = time.perf_counter()
        self._cpu0 = self.server.cpu_seconds()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(5)
        wall = time.perf_counter() - self._t0
        self.cpu_pct = round(100.0 * (self.server.cpu_seconds() - self._cpu0) / max(wall, 1e-9), 1)
        self.rss_mb = round(max(self.rss) / 2**20, 1) if self.rss else None


# ---- load drivers ---------------------------------------------------------------------------------------------


@dataclass
class HttpClientSpec:
    """How to post a batch of frames to one server: a URL and a function frames -> (json body). For tactile-serve,
    ``HttpClientSpec.tactile(base_url, sensor)``: requests go through ``tactile_client`` (the same JSON body)."""

    url: str
    body: object = None  # callable(list[str] b64 frames) -> dict
    count: object = None  # callable(response json) -> number of predictions answered
    sensor: str | None = None  # set: tactile-serve at base URL ``url``, through TactileClient.predict

    @classmethod
    def tactile(cls, base_url: str, sensor: str) -> HttpClientSpec:
        return cls(base_url, sensor=sensor)


class _Refused(Exception):
    """A non-200 answer: ``kind`` is what the load drivers count ("HTTP 503")."""

    def __init__(self, kind: str):
        self.kind = kind


@contextlib.contextmanager
def _poster(spec: HttpClientSpec, payloads: list[str], timeout_s: float):
    """A function posting a list of base64 frames and returning how many predictions came back; raises _Refused
    or the transport's error. tactile-serve through ``tactile_client`` (base64 JSON, as the other servers get)."""
    import httpx

    if spec.sensor is not None:
        from tactile_client import TactileClient, TactileError

        raw = {p: base64.b64decode(p) for p in payloads}  # the client encodes frames itself
        with TactileClient(spec.url, timeout=timeout_s) as tc:

            def post(frames: list[str]) -> int:
                try:
                    return len(tc.predict([raw[f] for f in frames], sensor=spec.sensor, encoding="json"))
                except TactileError as e:
                    raise _Refused(f"HTTP {e.status}") from None

            yield post
        return
    with httpx.Client(timeout=timeout_s) as c:

        def post(frames: list[str]) -> int:
            r = c.post(spec.url, json=spec.body(frames))
            if r.status_code != 200:
                raise _Refused(f"HTTP {r.status_code}")
            return spec.count(r.json())

        yield post


def http_load(
    spec: HttpClientSpec,
    payloads: list[str],
    *,
    clients: int,
    batch: int,
    duration_s: float,
    max_requests: int,
    timeout_s: float = 120.0,
    seed: int = 0,
) -> dict:
    """``clients`` threads each posting ``batch`` frames per request, closed loop, until ``duration_s`` or
    ``max_requests`` in all. A request started before the deadline is waited for (bounded by ``timeout_s``)."""
    import httpx

    lat: list[float] = []
    errors: list[str] = []
    frames_done = [0]
    lock = threading.Lock()
    issued = [0]
    deadline = time.perf_counter() + duration_s

    def client(i: int):
        rng = np.random.default_rng(seed + i)
        with _poster(spec, payloads, timeout_s) as post:
            while time.perf_counter() < deadline:
                with lock:
                    if issued[0] >= max_requests:
                        return
                    issued[0] += 1
                idx = rng.integers(0, len(payloads), batch)
                t = time.perf_counter()
                try:
                    n = post([payloads[j] for j in idx])
                except _Refused as e:
                    with lock:
                        errors.append(e.kind)
                    continue
                except httpx.HTTPError as e:
                    with lock:
                        errors.append(type(e).__name__)
                    continue
                dt = time.perf_counter() - t
                with lock:
                    if n != batch:
                        errors.append(f"answered {n} of {batch}")
                    lat.append(dt)
                    frames_done[0] += n

    t0 = time.perf_counter()
    threads = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    wall = time.perf_counter() - t0
    return {
        "shape": "http",
        "clients": clients,
        "batch": batch,
        "requests": len(lat),
        "frames": frames_done[0],
        "wall_s": round(wall, 2),
        "frames_per_s": round(frames_done[0] / wall, 2) if wall else None,
        "p50_ms": pct_ms(lat, 50),
        "p99_ms": pct_ms(lat, 99),
        "errors": len(errors),
        "error_kinds": sorted(set(errors))[:5],
    }


def http_streams(
    spec: HttpClientSpec,
    payloads: list[str],
    *,
    streams: int,
    rate_hz: float,
    duration_s: float,
    timeout_s: float = 10.0,
) -> dict:
    """Fingertip streams for servers without WebSockets: each stream posts one frame per tick (closed loop, one
    request in flight); a tick that comes while the previous frame is still in flight is dropped, as a rig would."""
    import httpx

    period = 1.0 / rate_hz
    ticks = int(round(duration_s * rate_hz))
    sent = [0] * streams
    dropped = [0] * streams
    lat: list[float] = []
    lock = threading.Lock()
    start = time.perf_counter() + 0.2

    def stream(k: int):
        with _poster(spec, payloads, timeout_s) as post:
            i = 0
            while i < ticks:
                t_tick = start + i * period + k * period / streams  # stagger the fingertips within a tick
                now = time.perf_counter()
                if now < t_tick:
                    time.sleep(t_tick - now)
                t = time.perf_counter()
                try:
                    ok = post([payloads[(k * 7 + i) % len(payloads)]]) == 1
                except (_Refused, httpx.HTTPError):
                    ok = False
                done = time.perf_counter()
                with lock:
                    sent[k] += 1
                    if ok:
                        lat.append(done - t)
                    else:
                        dropped[k] += 1
                # Ticks that passed while this frame was in flight never got sent: the rig lost them.
                nxt = int(np.floor((done - start - k * period / streams) / period)) + 1
                skipped = max(0, min(ticks, nxt) - (i + 1))
                with lock:
                    dropped[k] += skipped
                i = max(i + 1, nxt)

    threads = [threading.Thread(target=stream, args=(k,)) for k in range(streams)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    total = streams * ticks
    answered = len(lat)
    return {
        "shape": "streams",
        "transport": "http",
        "streams": streams,
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        "offered": total,
        "sent": sum(sent),
        "answered": answered,
        "dropped": total - answered,
        "answered_per_s": round(answered / duration_s, 2),
        "p50_ms": pct_ms(lat, 50),
        "p99_ms": pct_ms(lat, 99),
    }


def ws_streams(
    port: int,
    sensors: list[str],
    payloads: list[bytes],
    *,
    streams: int,
    rate_hz: float,
    duration_s: float,
    hand_socket: bool = False,
) -> dict:
    """``streams`` fingertips at ``rate_hz`` on ``WS /v1/stream`` through ``tactile_client``'s async streams: one
    socket per fingertip (or one hand socket), senders paced by the clock and a reader per socket in one event
    loop; end-to-end latency from the client's timestamps (``StreamAnswer.rtt_ms``). Every frame sent is answered
    or counted in the server's ``dropped``; ``lost`` is what is neither (error answers included)."""
    if hand_socket and streams > len(sensors):
        raise ValueError("a hand socket carries each sensor once")
    return asyncio.run(_ws_streams(port, sensors, payloads, streams, rate_hz, duration_s, hand_socket))


async def _ws_streams(port, sensors, payloads, streams, rate_hz, duration_s, hand_socket) -> dict:
    from tactile_client import AsyncTactileClient

    period = 1.0 / rate_hz
    ticks = int(round(duration_s * rate_hz))
    lat: list[float] = []
    server_lat: list[float] = []
    late_sends = [0]
    errors: list[str] = []

    def tip_id(k: int) -> str:
        return sensors[k % len(sensors)]

    groups = [list(range(streams))] if hand_socket else [[k] for k in range(streams)]
    async with AsyncTactileClient(f"http://127.0.0.1:{port}") as tc, contextlib.AsyncExitStack() as stack:
        socks = []
        for g in groups:
            s = (
                tc.hand([tip_id(k) for k in g], open_timeout=30)
                if hand_socket
                else tc.stream(tip_id(g[0]), open_timeout=30)
            )
            socks.append(await stack.enter_async_context(s))
        start = time.perf_counter() + 0.3
        sending = [True]

        async def sender(s, tips: list[int]):
            for i in range(ticks):
                for k in tips:
                    t_tick = start + i * period + k * period / max(streams, 1)
                    now = time.perf_counter()
                    if now < t_tick:
                        await asyncio.sleep(t_tick - now)
                    elif now - t_tick > period:
                        late_sends[0] += 1
                    frame = payloads[(k * 7 + i) % len(payloads)]
                    await (s.send(tip_id(k), frame) if hand_socket else s.send(frame))

        async def reader(s):
            last = time.perf_counter()
            while sending[0] or s.pending() > 0:
                a = await s.recv(timeout=0.25)  # short: notice soon that the senders are done
                if a is None:
                    if s.pending() > 0 and time.perf_counter() - last > 15:
                        errors.append("answer timeout")
                        return
                    continue
                last = time.perf_counter()
                if not a.ok:
                    errors.append(a.code or "error")
                    continue
                if a.rtt_ms is not None:
                    lat.append(a.rtt_ms / 1000.0)
                server_lat.append((a.latency_ms if a.latency_ms is not None else float("nan")) / 1000.0)

        readers = [asyncio.create_task(reader(s)) for s in socks]
        await asyncio.gather(*(sender(s, g) for s, g in zip(socks, groups)))
        sending[0] = False
        try:
            await asyncio.wait_for(asyncio.gather(*readers), timeout=30)
        except asyncio.TimeoutError:
            errors.append("drain timeout")
        counts = [c for s in socks for c in s.counts.values()]
    total = streams * ticks
    answered = len(server_lat)
    n_dropped = sum(c.dropped for c in counts)
    return {
        "shape": "streams",
        "transport": "ws-hand" if hand_socket else "ws",
        "streams": streams,
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        "offered": total,
        "sent": sum(c.sent for c in counts),
        "answered": answered,
        "dropped": n_dropped,
        "lost": total - answered - n_dropped,
        "late_sends": late_sends[0],
        "answered_per_s": round(answered / duration_s, 2),
        "p50_ms": pct_ms(lat, 50),
        "p99_ms": pct_ms(lat, 99),
        "max_ms": pct_ms(lat, 100),
        "server_p50_ms": pct_ms([x for x in server_lat if x == x], 50),
        "errors": len(errors),
        "error_kinds": sorted(set(errors))[:5],
    }


def python_cmd(*args: str) -> list[str]:
    return [sys.executable, *args]
