"""tactile-serve on Ray Serve against plain uvicorn, in one run on one machine (docs/scale-out.md).

    pip install -e ".[ray,bench]"
    python bench/ray_serve.py [--seconds 12] [--json bench/results/ray_serve_<commit>.json]

Each server is the real CLI as a subprocess on 127.0.0.1 with a fresh store seeded from the shipped default CNN
(``service/default_model``), started and stopped before the next, so no two compete for the cores:

- ``uvicorn``: ``tactile-serve`` (one process);
- ``ray-1``: ``tactile-serve --ray --replicas 1`` (a local Ray: GCS, raylet, Serve's controller and proxy, one
  replica);
- ``ray-2``: ``tactile-serve --ray --replicas 2``.

Loads (bench/common.py's drivers, through tactile_client): HTTP batch posts, closed loop (``--clients`` x
``--batch`` frames); the hand, 5 fingertips x 60 Hz on one WebSocket (as tactile-rig sends it) and on five. Server CPU
(the process tree: Ray's processes included) is sampled during each load, so frames/s per core is frames per CPU
second. Then the fault, on ``ray-2``: five fingertip sockets at 60 Hz and an HTTP batch load run while one replica's
process is killed (SIGKILL) mid-run; it reports, per socket that was on the killed replica, the time from the kill
to its next answer, the frames lost in the gap (the client's counts), the close code, the 5xx and transport errors of
the batch load, and whether (and when) Ray started a replacement replica.

Prints the tables and writes them with the machine facts to ``--json``. The machine is shared: compare within a run.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import (
    REPO,
    HttpClientSpec,
    ResourceMeter,
    Server,
    b64,
    bench_frames,
    free_port,
    http_load,
    loadavg,
    machine_facts,
    ws_streams,
)

SENSORS = [f"sim_tip_{i}" for i in range(5)]


def make_server(kind: str, work: Path, default_dir: Path) -> Server:
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("TACTILE_", "RAY_"))}
    env.update(TACTILE_DEFAULT_MODEL_DIR=str(default_dir), TACTILE_SHIPPED_MODELS="{}", TACTILE_LOG_LEVEL="WARNING")
    store = Path(tempfile.mkdtemp(prefix=f"store-{kind}-", dir=work))
    exe = Path(sys.executable).with_name("tactile-serve")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-c", "from service.cli import main; main()"]
    cmd += ["--host", "127.0.0.1", "--port", str(port), "--store", str(store)]
    if kind.startswith("ray-"):
        cmd += ["--ray", "--replicas", kind.split("-", 1)[1]]
    return Server(name=kind, cmd=cmd, env=env, port=port, ready_path="/v2/health/ready", log_path=work / f"{kind}.log")


def replicas_answering(base: str, n: int = 40) -> set[str]:
    import httpx

    with httpx.Client(timeout=10) as c:
        return {c.get(base + "/v2/health/live").headers.get("x-tactile-replica", "?") for _ in range(n)}


def wait_replicas(base: str, want: int, timeout_s: float = 180.0) -> float:
    t0 = time.perf_counter()
    while len(replicas_answering(base)) < want:
        if time.perf_counter() - t0 > timeout_s:
            raise RuntimeError(f"{want} replicas did not answer within {timeout_s:.0f} s")
        time.sleep(0.5)
    return round(time.perf_counter() - t0, 2)


def cpu_metered(server: Server, fn):
    with ResourceMeter(server) as meter:
        row = fn()
    row["server_cpu_pct"] = meter.cpu_pct
    row["server_rss_mib"] = meter.rss_mb
    per_s = row.get("frames_per_s") or row.get("answered_per_s")
    row["frames_per_cpu_s"] = round(per_s / (meter.cpu_pct / 100.0), 1) if per_s and meter.cpu_pct else None
    row["loadavg"] = loadavg()
    return row


# ---- the fault ------------------------------------------------------------------------------------------------


async def _fault_streams(base, frames, seconds, rate, kill_at, first_replica: dict, on_kill) -> dict:
    """Five fingertip sockets at ``rate`` through tactile_client (which reconnects), each answer's arrival time kept.
    ``first_replica`` gets each socket's replica (its first message says it); at ``kill_at`` s ``on_kill()`` runs
    in a thread and returns the id of the replica it killed."""
    from tactile_client import AsyncTactileClient

    period = 1.0 / rate
    ticks = int(seconds * rate)
    arrivals: dict[str, list[tuple[float, int]]] = {s: [] for s in SENSORS}
    errors: list[str] = []
    killed: dict = {}
    sending = [True]
    async with AsyncTactileClient(base) as tc:
        streams = {}
        for s in SENSORS:
            streams[s] = await tc.stream(s, open_timeout=30, retries=20, max_backoff_s=0.5).__aenter__()
        start = time.perf_counter() + 0.2

        async def sender(k: int, s: str):
            for i in range(ticks):
                t = start + i * period + k * period / len(SENSORS)
                now = time.perf_counter()
                if now < t:
                    await asyncio.sleep(t - now)
                try:
                    await streams[s].send(frames[(k * 7 + i) % len(frames)])
                except Exception as e:  # no reconnect within the client's retries
                    errors.append(f"{s}: {type(e).__name__}: {e}")
                    return

        async def killer():
            await asyncio.sleep(max(0.0, start + kill_at - time.perf_counter()))
            killed["replica"] = await asyncio.to_thread(on_kill)
            killed["at"] = time.perf_counter()

        async def reader(s: str):
            st = streams[s]
            while sending[0] or st.pending() > 0:
                try:
                    a = await st.recv(timeout=0.25)
                except Exception as e:
                    errors.append(f"{s}: {type(e).__name__}: {e}")
                    return
                if a is None:
                    continue
                if s not in first_replica and a.raw.get("replica"):
                    first_replica[s] = a.raw["replica"]
                if a.ok:  # when, and on which socket of the stream (reconnects so far)
                    arrivals[s].append((time.perf_counter(), st.reconnects))

        readers = [asyncio.create_task(reader(s)) for s in SENSORS]
        kill_task = asyncio.create_task(killer())
        await asyncio.gather(*(sender(k, s) for k, s in enumerate(SENSORS)))
        sending[0] = False
        await kill_task
        try:
            await asyncio.wait_for(asyncio.gather(*readers), 30)
        except asyncio.TimeoutError:
            errors.append("drain timeout")
        out = {
            "arrivals": arrivals,
            "counts": {s: vars(st.counts[s]) for s, st in streams.items()},
            "reconnects": {s: st.reconnects for s, st in streams.items()},
            "disconnects": {
                s: [getattr(d, "reason", str(d)) for d in getattr(st, "disconnects", [])] for s, st in streams.items()
            },
            "errors": errors,
            "killed": killed,
        }
        for st in streams.values():
            await st.close()
    return out


def replica_pids(server: Server) -> dict[str, int]:
    """Replica id -> pid, from a second driver connected to the bench server's local Ray."""
    code = (
        "import json, ray\n"
        "ray.init(address='auto', configure_logging=False, log_to_driver=False)\n"
        "from service.ray_serve import replica_pids\n"
        "print(json.dumps(replica_pids()))\n"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=90, env=env, cwd=REPO)
    if out.returncode != 0:
        raise RuntimeError(f"could not read the replicas' pids: {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def fault(server: Server, frames, seconds: float, kill_at: float, rate: float, clients: int, batch: int) -> dict:
    before = replicas_answering(server.base)
    pids = replica_pids(server)  # read before the run: the second driver costs CPU
    first_replica: dict[str, str] = {}

    def kill() -> str:
        tally: dict[str, int] = {}
        for r in first_replica.values():
            tally[r] = tally.get(r, 0) + 1
        victim = max(tally, key=tally.get)  # the replica serving most of the fingertip sockets
        os.kill(pids[victim], signal.SIGKILL)
        return victim

    http_row: dict = {}

    def batch_load():
        spec = HttpClientSpec.tactile(server.base, SENSORS[0])
        http_row.update(
            http_load(spec, b64(frames), clients=clients, batch=batch, duration_s=seconds, max_requests=10**6)
        )

    th = threading.Thread(target=batch_load)
    th.start()
    res = asyncio.run(_fault_streams(server.base, frames, seconds, rate, kill_at, first_replica, kill))
    th.join()
    victim, t_kill = res["killed"]["replica"], res["killed"]["at"]
    on_victim = sorted(s for s, r in first_replica.items() if r == victim)
    served_again = {}
    for s in on_victim:  # the first answer on a socket opened after the kill
        after = [t for t, reconnects in res["arrivals"][s] if t > t_kill and reconnects > 0]
        served_again[s] = round(after[0] - t_kill, 3) if after else None
    longest_gap_others = {}
    for s in SENSORS:
        if s in on_victim:
            continue
        ts = [t for t, _ in res["arrivals"][s]]
        longest_gap_others[s] = round(max((b - a for a, b in zip(ts, ts[1:])), default=0.0), 3)
    t0 = time.perf_counter()
    replacement = {"restarted": False}
    while time.perf_counter() - t0 < 120:
        now = replicas_answering(server.base, 20)
        if len(now) == 2 and victim not in now:
            replacement = {"restarted": True, "answering_after_kill_s": round(time.perf_counter() - t_kill, 1)}
            break
        time.sleep(0.5)
    replacement["replicas_after"] = sorted(replicas_answering(server.base, 20))
    return {
        "replicas_before": sorted(before),
        "killed": victim,
        "sockets_on_killed": on_victim,
        "served_again_s": served_again,
        "longest_gap_other_sockets_s": longest_gap_others,
        "counts": res["counts"],
        "lost_total": sum(c["lost"] for c in res["counts"].values()),
        "dropped_total": sum(c["dropped"] for c in res["counts"].values()),
        "reconnects": res["reconnects"],
        "disconnect_reasons": res["disconnects"],
        "stream_errors": res["errors"][:10],
        "http": http_row,
        "replacement": replacement,
    }


# ---- main -----------------------------------------------------------------------------------------------------


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=12.0, help="each measured load")
    ap.add_argument("--clients", type=int, default=4, help="closed-loop HTTP clients")
    ap.add_argument("--batch", type=int, default=16, help="frames per HTTP request")
    ap.add_argument("--rate", type=float, default=60.0, help="frames per second per fingertip")
    ap.add_argument("--fault-seconds", type=float, default=20.0)
    ap.add_argument("--kill-at", type=float, default=6.0, help="seconds into the fault run")
    ap.add_argument("--servers", default="uvicorn,ray-1,ray-2")
    ap.add_argument("--no-fault", action="store_true")
    ap.add_argument("--default-model", default=str(REPO / "service" / "default_model"))
    ap.add_argument("--json", default=None, help="default: bench/results/ray_serve_<commit>.json")
    args = ap.parse_args()

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=REPO)
    commit = commit.stdout.strip() or "unknown"
    status = subprocess.run(["git", "status", "--porcelain"], capture_output=True, text=True, cwd=REPO).stdout
    dirty = any(ln and not ln[3:].startswith("bench/results/") for ln in status.splitlines())
    t_start = time.perf_counter()
    frames, frames_note = bench_frames(64)
    work = Path(tempfile.mkdtemp(prefix="ray-bench-"))
    out: dict = {
        "command": " ".join(["python", "bench/ray_serve.py", *sys.argv[1:]]),
        "commit": commit,
        "dirty": dirty,
        "machine": machine_facts(),
        "frames": frames_note,
        "settings": vars(args),
        "servers": {},
    }
    for kind in args.servers.split(","):
        server = make_server(kind, work, Path(args.default_model))
        print(f"[{kind}] starting ({' '.join(server.cmd[-6:])})", flush=True)
        server.start(300)
        row: dict = {"ready_s": server.ready_s}
        try:
            if kind.startswith("ray-"):
                row["all_replicas_s"] = wait_replicas(server.base, int(kind.split("-")[1]))
            spec = HttpClientSpec.tactile(server.base, SENSORS[0])
            http_load(spec, b64(frames), clients=args.clients, batch=args.batch, duration_s=3, max_requests=10**6)
            row["http"] = cpu_metered(
                server,
                lambda spec=spec: http_load(
                    spec,
                    b64(frames),
                    clients=args.clients * (2 if kind == "ray-2" else 1),
                    batch=args.batch,
                    duration_s=args.seconds,
                    max_requests=10**6,
                ),
            )
            row["http_same_clients"] = (
                cpu_metered(
                    server,
                    lambda spec=spec: http_load(
                        spec,
                        b64(frames),
                        clients=args.clients,
                        batch=args.batch,
                        duration_s=args.seconds,
                        max_requests=10**6,
                    ),
                )
                if kind == "ray-2"
                else None
            )
            # One fingertip (60 frames/s: what the proxy's per-message cost alone adds), then the hand.
            for name, n, hand in (("ws_1_socket", 1, False), ("ws_hand", 5, True), ("ws_5_sockets", 5, False)):
                row[name] = cpu_metered(
                    server,
                    lambda n=n, hand=hand: ws_streams(
                        server.port,
                        SENSORS,
                        frames,
                        streams=n,
                        rate_hz=args.rate,
                        duration_s=args.seconds,
                        hand_socket=hand,
                    ),
                )
            if kind == "ray-2" and not args.no_fault:
                print("[ray-2] fault: killing a replica mid-stream", flush=True)
                row["fault"] = fault(
                    server, frames, args.fault_seconds, args.kill_at, args.rate, max(1, args.clients // 2), args.batch
                )
        finally:
            server.stop()
            time.sleep(3)  # Ray's processes let go of the cores before the next server
        out["servers"][kind] = row
        print(json.dumps({kind: {k: v for k, v in row.items() if k != "fault"}}, default=str)[:2000], flush=True)
    out["wall_s"] = round(time.perf_counter() - t_start, 1)
    print_tables(out)
    path = Path(args.json) if args.json else REPO / "bench" / "results" / f"ray_serve_{commit}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2, default=str))
    print(f"\nwrote {path}")


def print_tables(out: dict) -> None:
    m = out["machine"]
    print(
        f"\ncommit {out['commit']}{' (dirty tree)' if out['dirty'] else ''}, {m['cpu_model']}, {m['cpus']} CPUs, "
        f"torch {m['torch']}, load at start {m['loadavg']}, wall {out['wall_s']} s"
    )
    cores = m["cpus"] or 1
    print(
        "\n| server | HTTP frames/s | frames/s per core | frames per CPU-s | server CPU % | 1 x 60 Hz p50 / p99 ms |"
        " 1 x 60 Hz answered/dropped/lost | hand p50 / p99 ms | hand answered/dropped/lost | 5 sockets p50 / p99 ms |"
        " 5 sockets answered/dropped/lost |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for kind, row in out["servers"].items():
        h, wh, w5 = row["http"], row["ws_hand"], row["ws_5_sockets"]
        w1 = row.get("ws_1_socket") or {"p50_ms": None, "p99_ms": None, "answered": "", "dropped": "", "lost": ""}
        print(
            f"| {kind} ({h['clients']} clients x {h['batch']}) | {h['frames_per_s']} | "
            f"{round(h['frames_per_s'] / cores, 1)} | {h['frames_per_cpu_s']} | {h['server_cpu_pct']} | "
            f"{w1['p50_ms']} / {w1['p99_ms']} | {w1['answered']}/{w1['dropped']}/{w1['lost']} | "
            f"{wh['p50_ms']} / {wh['p99_ms']} | {wh['answered']}/{wh['dropped']}/{wh['lost']} | "
            f"{w5['p50_ms']} / {w5['p99_ms']} | {w5['answered']}/{w5['dropped']}/{w5['lost']} |"
        )
        same = row.get("http_same_clients")
        if same:
            print(
                f"| {kind} ({same['clients']} clients x {same['batch']}) | {same['frames_per_s']} | "
                f"{round(same['frames_per_s'] / cores, 1)} | {same['frames_per_cpu_s']} | {same['server_cpu_pct']} |"
                " | | | | | |"
            )
    base = out["servers"].get("uvicorn", {}).get("http", {}).get("frames_per_s")
    for kind in ("ray-1", "ray-2"):
        r = out["servers"].get(kind, {}).get("http", {}).get("frames_per_s")
        if base and r:
            print(f"{kind} / uvicorn HTTP frames/s: {r / base:.2f}")
    f = out["servers"].get("ray-2", {}).get("fault")
    if f:
        h = f["http"]
        print(f"\nfault (ray-2): killed replica {f['killed']} serving sockets {f['sockets_on_killed']}")
        print("| socket | served again after (s) | sent | answered | dropped | lost | reconnects | why it closed |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- |")
        for s, c in f["counts"].items():
            print(
                f"| {s} | {f['served_again_s'].get(s, '(other replica; longest gap ' + str(f['longest_gap_other_sockets_s'].get(s)) + ' s)')} | "
                f"{c['sent']} | {c['answered']} | {c['dropped']} | {c['lost']} | {f['reconnects'][s]} | "
                f"{'; '.join(f['disconnect_reasons'][s]) or '-'} |"
            )
        print(
            f"batch load beside it ({h.get('clients')} clients x {h.get('batch')}): {h.get('requests')} requests answered, "
            f"{h.get('errors')} errors {h.get('error_kinds')}; Ray replaced the replica: {f['replacement']}"
        )


if __name__ == "__main__":
    main()
