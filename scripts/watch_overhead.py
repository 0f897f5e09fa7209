"""What live viewers cost the hand: ``tactile-rig`` runs against a running ``tactile-serve`` with no viewer and with
three ``WS /v1/watch`` viewers (two reading everything, one stalled: it completes its handshake and never reads),
alternating, and the messages a reading viewer gets.

    tactile-serve &
    python scripts/watch_overhead.py [--url http://127.0.0.1:8000] [--rounds 3] [--seconds 10] [--rate 60]

Prints one row per rig run (the rig's own end-to-end p50/p99, client side) and, for the runs with viewers, what each
reading viewer received per second and what the service counted (``tactile_watch_messages_total``,
``tactile_watch_dropped_total``; messages handed to the stalled viewer = the service's count minus what the reading
viewers received). With ``--server-pid`` also the server's CPU time per answered frame (from /proc), and the CPU the
two reading viewers (this process) used, since on one small box the viewers' own work competes with the server.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import resource
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from urllib.parse import urlsplit

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.support import stalled_watch_socket  # noqa: E402


def _metric(text: str, name: str) -> float:
    m = re.search(rf"^{name} ([0-9.e+-]+)$", text, re.M)
    return float(m.group(1)) if m else 0.0


def stalled_viewer(host: str, port: int) -> socket.socket:
    """A /v1/watch socket that completes its handshake and never reads (tests.support's, as the tests use)."""
    try:
        return stalled_watch_socket(host, port)
    except RuntimeError as e:
        raise SystemExit(f"watch_overhead: {e}") from None


class ReadingViewers:
    """``n`` viewers of every sensor in a thread of their own, counting what they receive."""

    def __init__(self, ws_url: str, n: int):
        self.ws_url, self.n = ws_url, n
        self.counts = [{"messages": 0, "items": 0, "thumbnails": 0, "bytes": 0} for _ in range(n)]
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    async def _one(self, i: int) -> None:
        import websockets

        async with websockets.connect(self.ws_url + "/v1/watch", max_size=16 * 1024 * 1024) as ws:
            await ws.recv()  # hello
            self._ready.set()
            c = self.counts[i]
            while not self._stop.is_set():
                try:
                    raw = await asyncio.wait_for(ws.recv(), 0.5)
                except TimeoutError:
                    continue
                msg = json.loads(raw)
                c["messages"] += 1
                c["bytes"] += len(raw)
                c["items"] += len(msg["items"])
                c["thumbnails"] += sum("thumbnail" in it for it in msg["items"])

    async def _main(self) -> None:
        await asyncio.gather(*(self._one(i) for i in range(self.n)))

    def __enter__(self) -> ReadingViewers:
        self._thread.start()
        if not self._ready.wait(10):
            raise SystemExit("watch_overhead: no hello from /v1/watch")
        time.sleep(0.2)
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(10)


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def own_cpu_seconds() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def rig(url: str, seconds: float, rate: float) -> dict:
    exe = Path(sys.executable).with_name("tactile-rig")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "rig.json"
        cmd = [str(exe), "--url", url, "--rate", str(rate), "--seconds", str(seconds), "--no-live"]
        cmd += ["--frames-per-loop", "60", "--json", str(out)]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if not out.exists():
            raise SystemExit(f"watch_overhead: tactile-rig failed: {r.stderr[-2000:]}")
        return json.loads(out.read_text())["total"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--url", default="http://127.0.0.1:8000")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--rate", type=float, default=60.0, help="frames per second per fingertip")
    p.add_argument("--server-pid", type=int, default=None, help="the tactile-serve process, for its CPU time")
    args = p.parse_args()
    base = args.url.rstrip("/")
    parts = urlsplit(base)
    ws_url = base.replace("http://", "ws://").replace("https://", "wss://")
    rows = []
    for k in range(args.rounds):
        for viewers in (0, 3):
            before = httpx.get(base + "/metrics").text
            cpu0 = cpu_seconds(args.server_pid) if args.server_pid else None
            own0 = own_cpu_seconds()
            if viewers == 0:
                total, seen = rig(base, args.seconds, args.rate), None
            else:
                stalled = stalled_viewer(parts.hostname, parts.port or 80)
                try:
                    with ReadingViewers(ws_url, 2) as reading:
                        total = rig(base, args.seconds, args.rate)
                        time.sleep(0.3)
                    seen = reading.counts
                finally:
                    stalled.close()
            after = httpx.get(base + "/metrics").text
            cpu = cpu_seconds(args.server_pid) - cpu0 if args.server_pid else None
            own = own_cpu_seconds() - own0
            sent = _metric(after, "tactile_watch_messages_total") - _metric(before, "tactile_watch_messages_total")
            dropped = _metric(after, "tactile_watch_dropped_total") - _metric(before, "tactile_watch_dropped_total")
            rows.append((k, viewers, total, seen, sent, dropped, cpu, own))
    print(f"tactile-rig --rate {args.rate:g} --seconds {args.seconds:g} against {base}; 0 vs 3 viewers, alternating")
    print(
        f"{'round':>5} {'viewers':>7} {'sent':>6} {'answered':>8} {'dropped':>7} {'answers/s':>9} "
        f"{'p50 ms':>7} {'p99 ms':>7} {'srv ms/ans':>10} | {'msgs/s':>7} {'items/s':>7} {'thumbs/s':>8} {'KB/s':>6} "
        f"{'to stalled':>10} {'watch dropped':>13} {'viewers CPU %':>13}"
    )
    for k, viewers, t, seen, sent, dropped, cpu, own in rows:
        per_answer = f"{1000 * cpu / t['answered']:>10.2f}" if cpu is not None and t["answered"] else f"{'-':>10}"
        line = (
            f"{k:>5} {viewers:>7} {t['sent']:>6} {t['answered']:>8} {t['dropped']:>7} {t['answered_per_s']:>9.1f} "
            f"{t['p50_ms']:>7.1f} {t['p99_ms']:>7.1f} {per_answer} |"
        )
        if seen:
            secs = t["seconds"]
            per = seen[0]
            stalled_got = sent - sum(c["messages"] for c in seen)
            line += (
                f" {per['messages'] / secs:>7.1f} {per['items'] / secs:>7.1f} {per['thumbnails'] / secs:>8.1f} "
                f"{per['bytes'] / secs / 1024:>6.1f} {stalled_got:>10.0f} {dropped:>13.0f} {100 * own / secs:>13.1f}"
            )
        print(line)
    for viewers in (0, 3):
        sel = [r[2] for r in rows if r[1] == viewers]
        cpus = [r[6] / r[2]["answered"] for r in rows if r[1] == viewers and r[6] is not None and r[2]["answered"]]
        cpu_text = f", median server CPU {1000 * sorted(cpus)[len(cpus) // 2]:.2f} ms per answer" if cpus else ""
        p50 = sorted(t["p50_ms"] for t in sel)[len(sel) // 2]
        p99 = sorted(t["p99_ms"] for t in sel)[len(sel) // 2]
        ans = sum(t["answered"] for t in sel) / sum(t["seconds"] for t in sel)
        print(
            f"{len(sel)} runs, {viewers} viewers: median p50 {p50:.1f} ms, median p99 {p99:.1f} ms, "
            f"{ans:.1f} answers/s over all" + cpu_text
        )


if __name__ == "__main__":
    main()
