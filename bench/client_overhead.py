"""Does ``tactile_client`` add latency or CPU? The streamers of bench/ and reliability/ before and after they moved
onto the client, in the same run, alternating round by round.

    python bench/client_overhead.py [--old c519095] [--rounds 4] [--seconds 8] [--json out.json]

``--old REF``: the commit whose ``bench/common.py`` (``ws_streams``, threads + websockets' sync client) and
``reliability/rig.py`` (``run_stream``, websockets' asyncio client) are the "old" streamers, read with ``git show``
(c519095 is the last commit before they moved). Two targets: ``bench/echo_server.py`` (answers at once: what is
left is the client, the transport and the machine) and ``tactile-serve`` on ``service/default_model`` (the hand the
docs measure). Per round and streamer: the 5 x 60 Hz hand socket (``ws_streams``), and for tactile-serve also five
30 Hz sockets through ``run_stream`` (the soak's shape); client p50 / p99 and the client process's CPU seconds per
frame (``time.process_time``, every thread). Prints a table of medians over the rounds and new / old ratios.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import json
import statistics
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bench import common  # noqa: E402
from bench.common import free_port, machine_facts, wait_port  # noqa: E402
from reliability import rig  # noqa: E402

SENSORS = [f"sim_tip_{i}" for i in range(5)]


def old_module(ref: str, path: str, name: str) -> types.ModuleType:
    """``path`` as it was at commit ``ref``, imported as module ``name``."""
    try:
        source = subprocess.run(
            ["git", "show", f"{ref}:{path}"], cwd=REPO, capture_output=True, text=True, check=True
        ).stdout
    except subprocess.CalledProcessError as e:
        raise SystemExit(f"cannot read {path} at {ref}: {e.stderr.strip()}") from None
    spec = importlib.util.spec_from_loader(name, loader=None)
    mod = importlib.util.module_from_spec(spec)
    mod.__file__ = str(REPO / path)  # its REPO = parents[1] is this checkout
    sys.modules[name] = mod  # before running it: dataclasses look their module up
    exec(compile(source, f"{ref}:{path}", "exec"), mod.__dict__)
    return mod


def timed(fn):
    c0, w0 = time.process_time(), time.perf_counter()
    out = fn()
    return out, time.process_time() - c0, time.perf_counter() - w0


def hand(ws_streams, port, frames, seconds) -> dict:
    r, cpu, _ = timed(
        lambda: ws_streams(port, SENSORS, frames, streams=5, rate_hz=60.0, duration_s=seconds, hand_socket=True)
    )
    return {
        "p50_ms": r["p50_ms"],
        "p99_ms": r["p99_ms"],
        "answered": r["answered"],
        "sent": r["sent"],
        "lost": r["lost"],
        "cpu_us_per_frame": round(1e6 * cpu / max(1, r["sent"]), 1),
    }


def soak_shape(mod, new: bool, base_http: str, frames, seconds) -> dict:
    async def main():
        stop = asyncio.Event()
        asyncio.get_running_loop().call_later(seconds, stop.set)
        streams = [mod.Stream(s) for s in SENSORS]
        url = (lambda s: base_http) if new else (lambda s: f"{base_http.replace('http', 'ws')}/v1/stream?sensor={s}")
        await asyncio.gather(*(mod.run_stream(url(s.sensor), s, frames, 30.0, stop) for s in streams))
        return streams

    streams, cpu, _ = timed(lambda: asyncio.run(main()))
    lat = np.array([x[1] for s in streams for x in s.latencies]) * 1000
    sent = sum(s.sent for s in streams)
    return {
        "p50_ms": round(float(np.percentile(lat, 50)), 2),
        "p99_ms": round(float(np.percentile(lat, 99)), 2),
        "answered": sum(s.answered for s in streams),
        "sent": sent,
        "lost": sum(s.lost for s in streams),
        "cpu_us_per_frame": round(1e6 * cpu / max(1, sent), 1),
    }


def median_of(rows: list[dict]) -> dict:
    keys = ("p50_ms", "p99_ms", "cpu_us_per_frame")
    out = {k: round(statistics.median(r[k] for r in rows), 2) for k in keys}
    out.update(sent=sum(r["sent"] for r in rows), answered=sum(r["answered"] for r in rows))
    out["lost"] = sum(r["lost"] for r in rows)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old", default="c519095", help="commit of the old streamers")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=8.0, help="per streamer per round")
    ap.add_argument("--json", help="write the rounds and medians here")
    args = ap.parse_args()
    if args.rounds < 1 or args.seconds <= 0:
        ap.error("--rounds >= 1 and --seconds > 0")
    old_common = old_module(args.old, "bench/common.py", "old_bench_common")
    old_rig = old_module(args.old, "reliability/rig.py", "old_reliability_rig")
    frames = rig.tip_frames("sim_tip_0", True)
    facts = machine_facts()
    rounds: dict[str, list[dict]] = {}

    def add(name, row):
        rounds.setdefault(name, []).append(row)
        print(f"  {name:<34} {json.dumps(row)}", flush=True)

    echo_port = free_port()
    echo = subprocess.Popen([sys.executable, str(REPO / "bench" / "echo_server.py"), "--port", str(echo_port)])
    work = Path(tempfile.mkdtemp(prefix="client-overhead-"))
    default_dir, model = rig.default_model_dir(work)
    server = common.Server.tactile_serve(work / "store", default_dir, work / "serve.log")
    try:
        wait_port(echo_port, 30)
        server.start(timeout_s=180)
        hand(common.ws_streams, server.port, frames, 2.0)  # warm the model path once
        for k in range(args.rounds):
            print(f"round {k + 1}/{args.rounds} (load {facts['loadavg'] if k == 0 else common.loadavg()})", flush=True)
            pairs = [("old", old_common.ws_streams), ("new", common.ws_streams)]
            for who, fn in pairs if k % 2 == 0 else pairs[::-1]:  # alternate which goes first
                add(f"echo hand 5x60Hz {who}", hand(fn, echo_port, frames, args.seconds))
            for who, fn in pairs if k % 2 == 0 else pairs[::-1]:
                add(f"tactile-serve hand 5x60Hz {who}", hand(fn, server.port, frames, args.seconds))
            shapes = [("old", old_rig, False), ("new", rig, True)]
            for who, mod, new in shapes if k % 2 == 0 else shapes[::-1]:
                add(f"tactile-serve 5 sockets x30Hz {who}", soak_shape(mod, new, server.http, frames, args.seconds))
    finally:
        server.stop()
        echo.terminate()
        echo.wait(10)
    summary = {}
    print(
        f"\n{model}; {facts['cpu_model']}, {facts['cpus']} CPUs, torch {facts['torch']}; load at the end {common.loadavg()}"
    )
    print(
        f"{'':<30} {'old p50/p99 ms':>16} {'new p50/p99 ms':>16} {'p50 new/old':>12} {'p99 new/old':>12} "
        f"{'client CPU us/frame old -> new':>32}"
    )
    for target in ("echo hand 5x60Hz", "tactile-serve hand 5x60Hz", "tactile-serve 5 sockets x30Hz"):
        o, n = median_of(rounds[f"{target} old"]), median_of(rounds[f"{target} new"])
        summary[target] = {
            "old": o,
            "new": n,
            "p50_ratio": round(n["p50_ms"] / o["p50_ms"], 3),
            "p99_ratio": round(n["p99_ms"] / o["p99_ms"], 3),
        }
        print(
            f"{target:<30} {o['p50_ms']:>7} / {o['p99_ms']:<7} {n['p50_ms']:>7} / {n['p99_ms']:<7} "
            f"{summary[target]['p50_ratio']:>12} {summary[target]['p99_ratio']:>12} "
            f"{o['cpu_us_per_frame']:>20} -> {n['cpu_us_per_frame']:<8}   lost {o['lost']} / {n['lost']}"
        )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        out = {"old": args.old, "model": model, "facts": facts, "rounds": rounds, "summary": summary}
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
