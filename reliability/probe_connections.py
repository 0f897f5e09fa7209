"""Connection and resource limits of a real ``tactile-serve``, probed from outside.

    python reliability/probe_connections.py [--tree DIR] [--cases slow_body,websockets,decode_bomb,fd_limit]

Starts ``tactile-serve`` in a subprocess on 127.0.0.1 (the shipped default model, an empty store) and measures:

* ``slow_body``: 64 connections from one address (127.0.0.2), then 200 from eight (127.0.0.2-9), that send a
  ``POST /v1/predict`` head claiming a 1 MB body and one byte of it, then nothing (slowloris). Meanwhile a normal
  predict from 127.0.0.1 every 0.25 s: its statuses and latency, and the time from the flood until the first one is
  served (the slots freed, or never held), capped at ``--slow-wait-s``.
* ``websockets``: 1,000 stream sockets opened at once, from 16 loopback addresses (127.0.0.2-17); how many were
  accepted, how many refused and how (close code and reason, HTTP status, connection error); server RSS before,
  at the peak and after; and a normal 60 Hz stream's p50/p99 and drop rate meanwhile.
* ``decode_bomb``: requests of 64 x 4096^2 black PNGs (base64 JSON) sent for ``--bomb-s`` seconds from two
  clients: their statuses, the server's CPU seconds, and a 60 Hz stream's drop rate meanwhile (and without).
* ``fd_limit``: a second server started under ``ulimit -n 512``; 600 idle connections opened; how many were
  accepted, refused with 503 or failed to connect; meanwhile, on a connection opened before, store reads
  (``GET /v1/models/default``) and a hot reload (an alias moved, then seen served).

``--tree DIR`` runs the server from another checkout (PYTHONPATH=DIR), e.g. the code before these limits existed,
for a before/after table. Prints a table and writes ``reliability/results/probe_connections.json`` (or ``--out``).
Default run: about 3 minutes on the 2-core box.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import os
import resource
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.common import free_port, machine_facts, pct_ms

KEY = "probe-key-" + os.urandom(6).hex()
SLOW_HEAD = (
    b"POST /v1/predict HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\n"
    b"Content-Length: 1000000\r\n\r\n{"
)


class Server:
    def __init__(self, tree: Path | None, tmp: Path, nofile: int | None = None, **env):
        self.port = free_port()
        self.log = tmp / f"serve-{self.port}.log"
        e = {k: v for k, v in os.environ.items() if not k.startswith("TACTILE_")}
        e.update(
            TACTILE_SHIPPED_MODELS="{}",
            TACTILE_API_KEY=KEY,
            TACTILE_LOG_LEVEL="WARNING",
            TACTILE_DEFAULT_MODEL_DIR=str(REPO / "service" / "default_model"),
        )
        e.update({f"TACTILE_{k.upper()}": str(v) for k, v in env.items()})
        if tree is not None:
            e["PYTHONPATH"] = str(tree)
        exe = Path(sys.executable).with_name("tactile-serve")
        cmd = [str(exe), "--host", "127.0.0.1", "--port", str(self.port), "--store", str(tmp / f"store-{self.port}")]

        def limit():
            if nofile is not None:
                resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, nofile))

        self.proc = subprocess.Popen(
            cmd, env=e, stdout=subprocess.DEVNULL, stderr=self.log.open("ab"), preexec_fn=limit, cwd=str(tree or REPO)
        )
        self.http = f"http://127.0.0.1:{self.port}"
        self.ws = f"ws://127.0.0.1:{self.port}"

    def wait_ready(self, timeout: float = 120) -> None:
        import httpx

        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if self.proc.poll() is not None:
                raise RuntimeError(self.log.read_text()[-2000:])
            try:
                if httpx.get(self.http + "/v2/health/ready", timeout=2).status_code == 200:
                    return
            except Exception:
                pass
            time.sleep(0.2)
        raise TimeoutError("tactile-serve not ready")

    def rss_mib(self) -> float:
        with open(f"/proc/{self.proc.pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
        return float("nan")

    def cpu_s(self) -> float:
        fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)


def _frames() -> list[bytes]:
    from tests.support import frames

    return frames(8, side=640, seed=0)  # at least the shipped sensors' crop box (538x452)


def _predict_body(frames: list[bytes]) -> dict:
    return {"sensor": "sim_tip_0", "frames": [base64.b64encode(frames[0]).decode()]}


# ------------------------------------------------------------------------------------------------ a 60 Hz stream


async def stream_60hz(url: str, frames: list[bytes], stop: asyncio.Event) -> dict:
    import websockets

    sent: dict[int, float] = {}
    lat: list[float] = []
    out = {"sent": 0, "answered": 0, "errors": 0, "dropped": 0}
    try:
        async with websockets.connect(url + "/v1/stream?sensor=sim_tip_0", max_size=None, open_timeout=20) as ws:

            async def reader():
                async for text in ws:
                    a = json.loads(text)
                    if "error" in a:
                        out["errors"] += 1
                        continue
                    out["answered"] += 1
                    out["dropped"] = max(out["dropped"], a.get("dropped", 0))
                    t = sent.pop(a["seq"], None)
                    if t is not None:
                        lat.append(time.perf_counter() - t)

            rx = asyncio.create_task(reader())
            seq = 0
            next_t = time.perf_counter()
            while not stop.is_set():
                sent[seq] = time.perf_counter()
                await ws.send(frames[seq % len(frames)])
                seq += 1
                out["sent"] = seq
                next_t += 1 / 60
                await asyncio.sleep(max(0.0, next_t - time.perf_counter()))
            await asyncio.sleep(1.0)
            rx.cancel()
    except Exception as e:  # the stream itself failing is a finding
        out["failure"] = f"{type(e).__name__}: {e}"[:200]
    out["p50_ms"], out["p99_ms"] = pct_ms(lat, 50), pct_ms(lat, 99)
    out["drop_rate"] = round(out["dropped"] / out["sent"], 3) if out["sent"] else None
    return out


# ------------------------------------------------------------------------------------------------ slow bodies


def _slowloris(port: int, n: int, addresses: int) -> list[socket.socket]:
    socks = []
    for i in range(n):
        s = socket.create_connection(
            ("127.0.0.1", port), timeout=10, source_address=(f"127.0.0.{2 + i % addresses}", 0)
        )
        s.sendall(SLOW_HEAD)
        socks.append(s)
    return socks


def probe_slow_body(srv: Server, frames: list[bytes], n: int, addresses: int, wait_s: float) -> dict:
    import httpx

    body = _predict_body(frames)
    socks = _slowloris(srv.port, n, addresses)
    t0 = time.monotonic()
    statuses: dict[str, int] = {}
    lat: list[float] = []
    freed_s = None
    with httpx.Client(base_url=srv.http, timeout=10) as http:
        while time.monotonic() - t0 < wait_s:
            t = time.perf_counter()
            try:
                code = str(http.post("/v1/predict", json=body).status_code)
            except httpx.HTTPError as e:
                code = type(e).__name__
            lat.append(time.perf_counter() - t)
            statuses[code] = statuses.get(code, 0) + 1
            if code == "200" and freed_s is None:
                freed_s = round(time.monotonic() - t0, 2)
            if freed_s is not None and time.monotonic() - t0 > freed_s + 1.0:
                break
            time.sleep(0.25)
    answers: dict[str, int] = {}
    for s in socks:
        s.settimeout(0.05)
        try:
            head = s.recv(64)
        except OSError:
            head = b""
        key = head.split(b"\r\n", 1)[0].decode(errors="replace") or "no answer yet"
        answers[key] = answers.get(key, 0) + 1
        s.close()
    return {
        "connections": n,
        "from_addresses": addresses,
        "predict_statuses": statuses,
        "predict_p50_ms": pct_ms(lat, 50),
        "predict_p99_ms": pct_ms(lat, 99),
        "slots_freed_after_s": freed_s,
        "capped_at_s": wait_s,
        "slow_sockets_got": answers,
    }


# ------------------------------------------------------------------------------------------------ 1,000 sockets


async def _open_many(url: str, n: int, addresses: int) -> dict:
    import websockets
    from websockets.exceptions import ConnectionClosed, InvalidStatus

    host, port = url.removeprefix("ws://").split(":")
    results: dict[str, int] = {}
    opened = []

    async def one(i: int):
        src = f"127.0.0.{2 + i % addresses}"
        try:
            sock = socket.socket()
            sock.setblocking(False)
            sock.bind((src, 0))
            await asyncio.get_running_loop().sock_connect(sock, (host, int(port)))
            ws = await websockets.connect(url + "/v1/stream?sensor=sim_tip_1", sock=sock, open_timeout=30)
            try:
                await asyncio.wait_for(ws.recv(), 1.5)  # a refused socket is closed at once
                kind = "accepted (message)"
            except asyncio.TimeoutError:
                kind = "accepted"
                opened.append(ws)
                return kind
            except ConnectionClosed as e:
                kind = f"closed {e.rcvd.code if e.rcvd else '?'}: {(e.rcvd.reason if e.rcvd else '')[:60]}"
            await ws.close()
            return kind
        except InvalidStatus as e:
            return f"HTTP {e.response.status_code}"
        except Exception as e:
            return f"{type(e).__name__}"

    kinds = await asyncio.gather(*(one(i) for i in range(n)))
    for k in kinds:
        results[k] = results.get(k, 0) + 1
    return {"results": results, "held": opened}


async def probe_websockets(srv: Server, frames: list[bytes], n: int) -> dict:
    stop = asyncio.Event()
    rss_before = srv.rss_mib()
    stream = asyncio.create_task(stream_60hz(srv.ws, frames, stop))
    await asyncio.sleep(2.0)
    t0 = time.monotonic()
    opened = await _open_many(srv.ws, n, 16)
    open_s = time.monotonic() - t0
    rss_peak = srv.rss_mib()
    await asyncio.sleep(3.0)
    stop.set()
    s = await stream
    for ws in opened["held"]:
        await ws.close()
    await asyncio.sleep(1.0)
    return {
        "sockets": n,
        "from_addresses": 16,
        "outcomes": opened["results"],
        "open_all_s": round(open_s, 2),
        "rss_mib": {"before": round(rss_before), "with_sockets": round(rss_peak), "after": round(srv.rss_mib())},
        "stream_60hz": s,
    }


# ------------------------------------------------------------------------------------------------ decode bomb


def _bomb_body() -> bytes:
    import cv2

    png = cv2.imencode(".png", np.zeros((4096, 4096), np.uint8))[1].tobytes()
    b = base64.b64encode(png).decode()
    return json.dumps({"sensor": "sim_tip_0", "frames": [b] * 64}).encode()


async def probe_decode_bomb(srv: Server, frames: list[bytes], seconds: float) -> dict:
    import httpx

    body = _bomb_body()
    out: dict = {"request_bytes": len(body), "frames": 64, "side": 4096}
    stop = asyncio.Event()
    quiet = asyncio.create_task(stream_60hz(srv.ws, frames, stop))
    await asyncio.sleep(seconds / 2)
    stop.set()
    out["stream_alone"] = await quiet
    statuses: dict[str, int] = {}
    lat: list[float] = []
    stop = asyncio.Event()
    cpu0 = srv.cpu_s()
    stream = asyncio.create_task(stream_60hz(srv.ws, frames, stop))

    async def bomber():
        async with httpx.AsyncClient(base_url=srv.http, timeout=60) as http:
            while not stop.is_set():
                t = time.perf_counter()
                try:
                    r = await http.post("/v1/predict", content=body, headers={"content-type": "application/json"})
                    code = f"{r.status_code} {r.json().get('code', '')}" if r.status_code != 200 else "200"
                except Exception as e:
                    code = type(e).__name__
                lat.append(time.perf_counter() - t)
                statuses[code] = statuses.get(code, 0) + 1

    t0 = time.monotonic()
    bombers = [asyncio.create_task(bomber()) for _ in range(2)]
    await asyncio.sleep(seconds)
    stop.set()
    await asyncio.gather(*bombers)
    out["stream_with_bombs"] = await stream
    out["bomb_statuses"] = statuses
    out["bomb_p50_ms"] = pct_ms(lat, 50)
    out["server_cpu_s"] = round(srv.cpu_s() - cpu0, 2)
    out["wall_s"] = round(time.monotonic() - t0, 1)
    out["cpu_s_per_bomb"] = round(out["server_cpu_s"] / max(1, sum(statuses.values())), 3)
    return out


# ------------------------------------------------------------------------------------------------ fd limit


def probe_fd_limit(tree: Path | None, tmp: Path, nofile: int, n: int) -> dict:
    import httpx

    srv = Server(tree, tmp, nofile=nofile, reload_poll_s=0.5)
    try:
        srv.wait_ready()
        keep = httpx.Client(base_url=srv.http, timeout=10, headers={"X-API-Key": KEY})
        keep.get("/v1/models/default")
        socks, refused_connect = [], 0
        for _ in range(n):
            try:
                socks.append(socket.create_connection(("127.0.0.1", srv.port), timeout=3))
            except OSError:
                refused_connect += 1
        time.sleep(1.0)
        got: dict[str, int] = {}
        for s in socks:
            s.settimeout(0.02)
            try:
                head = s.recv(256)
                key = (
                    head.split(b"\r\n", 1)[0].decode(errors="replace")
                    + (" too_many_connections" if b"too_many_connections" in head else "")
                    if head
                    else "closed"
                )
            except TimeoutError:
                key = "held open"
            except OSError as e:
                key = type(e).__name__
            got[key] = got.get(key, 0) + 1
        reads: dict[str, int] = {}
        for _ in range(10):
            try:
                code = str(keep.get("/v1/models/default").status_code)
            except httpx.HTTPError as e:
                code = type(e).__name__
            reads[code] = reads.get(code, 0) + 1
        reload = {"alias_put": None, "served_within_s": None}
        try:
            reload["alias_put"] = keep.put("/v1/models/default/aliases/canary", json={"version": "1"}).status_code
            t0 = time.monotonic()
            while time.monotonic() - t0 < 8:
                r = keep.get("/v1/models/default")
                if r.status_code == 200 and r.json().get("aliases", {}).get("canary") == "1":
                    reload["served_within_s"] = round(time.monotonic() - t0, 2)
                    break
                time.sleep(0.2)
        except httpx.HTTPError as e:
            reload["error"] = type(e).__name__
        for s in socks:
            s.close()
        keep.close()
        time.sleep(1.0)
        try:
            after = httpx.get(srv.http + "/v1/models/default", timeout=10).status_code
        except httpx.HTTPError as e:
            after = type(e).__name__
        log = srv.log.read_text(errors="replace")
        return {
            "ulimit_n": nofile,
            "connections_tried": n,
            "connect_failed": refused_connect,
            "answers": got,
            "store_reads_meanwhile": reads,
            "hot_reload": reload,
            "store_read_after": after,
            "emfile_in_log": log.count("Too many open files"),
        }
    finally:
        srv.stop()


# ------------------------------------------------------------------------------------------------ main


def _table(res: dict) -> str:
    rows = []
    for key in ("slow_body_64", "slow_body_200"):
        if key in res:
            r = res[key]
            rows.append(
                (
                    f"{key} ({r['from_addresses']} addr)",
                    f"predicts {r['predict_statuses']}, p50 {r['predict_p50_ms']} ms; slots freed after "
                    f"{r['slots_freed_after_s']} s (cap {r['capped_at_s']} s); slow sockets got {r['slow_sockets_got']}",
                )
            )
    if "websockets" in res:
        r = res["websockets"]
        s = r["stream_60hz"]
        rows.append(
            (
                "websockets_1000",
                f"{r['outcomes']} in {r['open_all_s']} s; RSS {r['rss_mib']} MiB; 60 Hz stream "
                f"p50 {s['p50_ms']} / p99 {s['p99_ms']} ms, dropped {s['drop_rate']}",
            )
        )
    if "decode_bomb" in res:
        r = res["decode_bomb"]
        a, b = r["stream_alone"], r["stream_with_bombs"]
        rows.append(
            (
                "decode_bomb",
                f"{r['bomb_statuses']}, {r['cpu_s_per_bomb']} CPU s each ({r['server_cpu_s']} s in "
                f"{r['wall_s']} s); 60 Hz stream dropped {a['drop_rate']} alone, {b['drop_rate']} "
                f"with bombs (p99 {a['p99_ms']} -> {b['p99_ms']} ms)",
            )
        )
    if "fd_limit" in res:
        r = res["fd_limit"]
        rows.append(
            (
                "fd_limit",
                f"ulimit -n {r['ulimit_n']}: {r['connections_tried']} tried, connect failed "
                f"{r['connect_failed']}, answers {r['answers']}; store reads {r['store_reads_meanwhile']}; "
                f"hot reload {r['hot_reload']}; read after {r['store_read_after']}; EMFILE in log {r['emfile_in_log']}",
            )
        )
    width = max(len(k) for k, _ in rows) if rows else 0
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


async def _async_cases(srv: Server, frames, args, res: dict) -> None:
    if "websockets" in args.cases:
        res["websockets"] = await probe_websockets(srv, frames, args.sockets)
        print("websockets done", flush=True)
    if "decode_bomb" in args.cases:
        res["decode_bomb"] = await probe_decode_bomb(srv, frames, args.bomb_s)
        print("decode_bomb done", flush=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tree", type=Path, help="run tactile-serve from this checkout (PYTHONPATH)")
    p.add_argument("--cases", default="slow_body,websockets,decode_bomb,fd_limit")
    p.add_argument("--slow-wait-s", type=float, default=20.0, help="how long to wait for the slots to be freed")
    p.add_argument("--sockets", type=int, default=1000)
    p.add_argument("--bomb-s", type=float, default=10.0)
    p.add_argument("--fd-ulimit", type=int, default=512)
    p.add_argument("--fd-connections", type=int, default=600)
    p.add_argument("--out", type=Path, default=REPO / "reliability" / "results" / "probe_connections.json")
    args = p.parse_args()
    args.cases = set(args.cases.split(","))
    frames = _frames()
    commit = (
        subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=args.tree or REPO, capture_output=True, text=True
        ).stdout.strip()
        or None
    )
    res: dict = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "tree": str(args.tree or REPO),
        "commit": commit,
        "machine": machine_facts(),
    }
    t_all = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="probe-connections-") as tmp:
        tmp = Path(tmp)
        srv = Server(args.tree, tmp)
        try:
            srv.wait_ready()
            if "slow_body" in args.cases:
                res["slow_body_64"] = probe_slow_body(srv, frames, 64, 1, args.slow_wait_s)
                time.sleep(1)
                res["slow_body_200"] = probe_slow_body(srv, frames, 200, 8, args.slow_wait_s)
                print("slow_body done", flush=True)
                time.sleep(1)
            asyncio.run(_async_cases(srv, frames, args, res))
        finally:
            srv.stop()
        if "fd_limit" in args.cases:
            res["fd_limit"] = probe_fd_limit(args.tree, tmp, args.fd_ulimit, args.fd_connections)
    res["wall_s"] = round(time.monotonic() - t_all, 1)
    print(_table(res))
    print(f"wall {res['wall_s']} s")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2, default=str))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
