"""Overload: ten times the sustainable rate, then recovery.

    python reliability/overload.py [--measure-s 15] [--load-s 20] [--factor 10]

1. Sustainable rate: closed-loop HTTP (``--clients`` concurrent clients, ``--frames`` frames per request) for
   ``--measure-s`` seconds gives the frames/s the service keeps up with; single-frame probes give the idle latency.
2. Overload for ``--load-s`` seconds at ``--factor`` x that rate: open-loop HTTP requests (half the load, bodies
   built once beforehand so the generator keeps up) and ``--ws-sockets`` WebSocket fingertip streams over the five
   fingertips sending open loop (the other half). Expected: the queue stays bounded
   (``tactile_queue_depth`` <= ``TACTILE_QUEUE_SIZE``), HTTP gets 503 with ``Retry-After`` instead of waiting,
   the streams drop their oldest frames and count them (lost = 0).
3. Recovery: the load stops; a single-frame probe every 100 ms; the recovery time is the time until five probes in
   a row are back within ``max(2 x idle p50, idle p99)``.
Writes reliability/results/overload.json and docs/figures/reliability_overload.png. Exit 1 if a check fails.
"""

from __future__ import annotations

import argparse
import asyncio
import re
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from reliability import rig  # noqa: E402


def _files(frames, i, n):
    return [("frames", (f"{j}.png", frames[(i + j) % len(frames)], "image/png")) for j in range(n)]


_BOUNDARY = "tactile-overload-7d1c"


def multipart_bodies(frames, sensors, n_frames, count) -> list[bytes]:
    """``count`` ready-made ``/v1/predict`` multipart bodies of ``n_frames`` frames each (sensor ``sensors[i % 5]``):
    building a body per request would make the generator, not the service, the bottleneck of the overload."""
    out = []
    for i in range(count):
        parts = [
            f'--{_BOUNDARY}\r\nContent-Disposition: form-data; name="sensor"\r\n\r\n{sensors[i % len(sensors)]}\r\n'.encode()
        ]
        for j in range(n_frames):
            parts.append(
                f'--{_BOUNDARY}\r\nContent-Disposition: form-data; name="frames"; filename="{j}.png"\r\n'
                "Content-Type: image/png\r\n\r\n".encode()
                + frames[(i + j) % len(frames)]
                + b"\r\n"
            )
        parts.append(f"--{_BOUNDARY}--\r\n".encode())
        out.append(b"".join(parts))
    return out


async def probe_once(http, frames, i) -> float:
    t = time.perf_counter()
    r = await http.post("/v1/predict", data={"sensor": "sim_tip_0"}, files=_files(frames, i, 1))
    if r.status_code != 200:
        return float("nan")
    return (time.perf_counter() - t) * 1000


async def queue_depth(http) -> float:
    text = (await http.get("/metrics")).text
    return sum(float(v) for v in re.findall(r"^tactile_queue_depth\{[^}]*\} (\S+)$", text, re.M))


async def run(server: rig.Server, args, frames):
    import httpx

    limits = httpx.Limits(max_connections=400, max_keepalive_connections=400)
    async with httpx.AsyncClient(base_url=server.http, timeout=120, limits=limits) as http:
        # -- idle latency and sustainable rate
        for i in range(5):
            await probe_once(http, frames, i)  # warm
        idle = [await probe_once(http, frames, i) for i in range(30)]
        done = 0
        t_end = time.monotonic() + args.measure_s

        measure_bodies = multipart_bodies(frames, ["sim_tip_1"], args.frames, 64)
        body_headers = {"content-type": f"multipart/form-data; boundary={_BOUNDARY}"}

        async def closed_loop(k):
            nonlocal done
            i = k
            while time.monotonic() < t_end:
                r = await http.post(
                    "/v1/predict", content=measure_bodies[i % len(measure_bodies)], headers=body_headers
                )
                if r.status_code == 200:
                    done += args.frames
                i += 1

        t0 = time.monotonic()
        await asyncio.gather(*(closed_loop(k) for k in range(args.clients)))
        sustainable = done / (time.monotonic() - t0)

        # -- overload
        target = args.factor * sustainable
        http_rate = target / 2 / args.load_frames  # requests/s (--load-frames per request; see its default's note)
        statuses: dict = {}
        client_errors: list[dict] = []
        retry_after = {"with": 0, "without": 0}
        refusals: dict[str, int] = {}
        depth: list[tuple[float, float]] = []
        stop = asyncio.Event()
        # --ws-sockets sockets over the five fingertips, so that no one socket's sensor has to go over the service's
        # per-sensor frame-rate limit to offer its share (that limit answers with back-pressure, not drops).
        streams = [rig.Stream(rig.TIPS[k % len(rig.TIPS)]) for k in range(args.ws_sockets)]
        bodies = multipart_bodies(frames, rig.TIPS, args.load_frames, 64)
        t_load = time.monotonic()
        ws_tasks = [
            asyncio.create_task(rig.run_stream(server.http, s, frames, target / 2 / len(streams), stop))
            for s in streams
        ]
        inflight: set = set()

        async def one(i):
            try:
                r = await http.post("/v1/predict", content=bodies[i % len(bodies)], headers=body_headers)
            except httpx.HTTPError as e:
                statuses[type(e).__name__] = statuses.get(type(e).__name__, 0) + 1
                # When and how, to tell a keep-alive race or a refused body from a server fault.
                client_errors.append(
                    {
                        "t_s": round(time.monotonic() - t_load, 3),
                        "type": type(e).__name__,
                        "message": str(e) or repr(e.__cause__ or e.__context__),
                    }
                )
                return
            statuses[r.status_code] = statuses.get(r.status_code, 0) + 1
            if r.status_code == 503:
                retry_after["with" if r.headers.get("retry-after") else "without"] += 1
                try:
                    code = r.json().get("code", "?")
                except ValueError:
                    code = "not JSON"
                refusals[code] = refusals.get(code, 0) + 1  # overloaded (at the door) or queue_full

        async def sampler():
            async with httpx.AsyncClient(base_url=server.http, timeout=30) as m:
                while not stop.is_set() or time.monotonic() - t_load < args.load_s + 2:
                    try:
                        depth.append((time.monotonic() - t_load, await queue_depth(m)))
                    except httpx.HTTPError:
                        pass
                    await asyncio.sleep(0.25)
                    if time.monotonic() - t_load > args.load_s + 30:
                        return

        samp = asyncio.create_task(sampler())
        i = 0
        sent_requests = 0
        t_next = time.monotonic()
        while time.monotonic() - t_load < args.load_s:
            now = time.monotonic()
            if now < t_next:
                await asyncio.sleep(t_next - now)
            if len(inflight) < args.max_inflight:
                task = asyncio.create_task(one(i))
                inflight.add(task)
                task.add_done_callback(inflight.discard)
                sent_requests += 1
            else:
                statuses["client-side skipped (max in flight)"] = (
                    statuses.get("client-side skipped (max in flight)", 0) + 1
                )
            i += 1
            t_next += 1.0 / http_rate
        stop.set()
        t_stop = time.monotonic()
        offered_http_frames = sent_requests * args.load_frames  # skipped sends were not offered

        # -- recovery: probes from the moment the load stops; requests still in flight are part of the load and
        # finish (or fail) on their own, so their statuses count too
        outstanding_at_stop = len(inflight)
        recovery = []
        threshold = max(2 * float(np.median(idle)), float(np.percentile(idle, 99)))
        in_a_row = 0
        recovered_at = None
        async with httpx.AsyncClient(base_url=server.http, timeout=60) as probe:
            j = 0
            while time.monotonic() - t_stop < args.recovery_max_s:
                t_sent = time.monotonic() - t_stop
                lat = await probe_once(probe, frames, j)
                recovery.append((t_sent, lat))
                in_a_row = in_a_row + 1 if lat <= threshold else 0
                if in_a_row == 5 and recovered_at is None:
                    recovered_at = recovery[-5][0]
                if recovered_at is not None and t_sent > recovered_at + 3:
                    break
                j += 1
                await asyncio.sleep(0.1)
        await asyncio.gather(*ws_tasks)
        if inflight:
            await asyncio.wait(list(inflight), timeout=60)
        statuses["unfinished after 60 s"] = len(inflight)
        samp.cancel()
        fivexx = rig.server_5xx(server.metrics())
    return {
        "idle": idle,
        "sustainable_fps": sustainable,
        "target_fps": target,
        "statuses": statuses,
        "retry_after": retry_after,
        "depth": depth,
        "streams": streams,
        "recovery": recovery,
        "recovered_at_s": recovered_at,
        "threshold_ms": threshold,
        "offered_http_fps": offered_http_frames / args.load_s,
        "t_load": t_load,
        "fivexx": fivexx,
        "http_outstanding_at_stop": outstanding_at_stop,
        "refusals": refusals,
        "client_errors": client_errors,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--measure-s", type=float, default=15)
    ap.add_argument("--load-s", type=float, default=20)
    ap.add_argument("--factor", type=float, default=10)
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--frames", type=int, default=8, help="frames per HTTP request")
    # 64 (the request limit): the generator's cost is per request, so big requests let one Python process on the
    # same two cores offer 10x. The 32-frame attempt at dad36b9 (6x offered, 25 s recovery: the server parsed hundreds
    # of bodies it then refused) predates the door's in-flight limit (reliability/results/overload_32frame_requests_dad36b9.json).
    ap.add_argument("--load-frames", type=int, default=64, help="frames per HTTP request during the overload")
    ap.add_argument("--max-inflight", type=int, default=300, help="HTTP requests the load generator keeps open at most")
    # 20: each socket's share of 10x stays under the service's 250 frames/s per-sensor limit.
    ap.add_argument(
        "--ws-sockets", type=int, default=20, help="WebSocket fingertip streams (over the five fingertip ids)"
    )
    ap.add_argument("--recovery-max-s", type=float, default=60)
    ap.add_argument("--figure", default=str(rig.FIGURES / "reliability_overload.png"))
    args = ap.parse_args()
    if min(args.clients, args.frames, args.load_frames, args.max_inflight, args.ws_sockets) < 1 or args.factor <= 0:
        ap.error("--clients, --frames, --load-frames, --max-inflight and --ws-sockets must be >= 1, --factor > 0")

    work = rig.workdir(None)
    default_dir, model = rig.default_model_dir(work)
    server = rig.Server(work / "store", default_dir, work / "serve.log")
    try:
        server.wait_ready()
        queue_size = 256  # TACTILE_QUEUE_SIZE default (not overridden here)
        frames = rig.tip_frames("sim_tip_0", model.startswith("service/default_model"))
        res = asyncio.run(run(server, args, frames))
        rss = server.rss_mib()
    finally:
        server.stop()

    streams = res["streams"]
    per = [s.summary() for s in streams]
    ws_sent = sum(p["sent"] for p in per)
    max_depth = max((d for _, d in res["depth"]), default=float("nan"))
    idle = np.array(res["idle"])
    statuses = res["statuses"]
    n503 = statuses.get(503, 0)
    result = {
        "command": " ".join(sys.argv),
        "model": model,
        "idle_latency_ms": {"p50": float(np.median(idle)), "p99": float(np.percentile(idle, 99))},
        "sustainable_fps": res["sustainable_fps"],
        "target_fps": res["target_fps"],
        "offered_http_fps": res["offered_http_fps"],
        "offered_ws_fps": ws_sent / args.load_s,
        "http_statuses": {str(k): v for k, v in statuses.items()},
        "retry_after_on_503": res["retry_after"],
        "http_503_codes": res["refusals"],
        "http_client_errors": res["client_errors"],
        "queue_depth_max": max_depth,
        "queue_size": queue_size,
        "streams": per,
        "ws_lost": sum(p["lost"] for p in per),
        "ws_dropped": sum(p["dropped"] for p in per),
        "http_outstanding_at_stop": res["http_outstanding_at_stop"],
        "recovery_threshold_ms": res["threshold_ms"],
        "recovery_s": res["recovered_at_s"],
        "recovery_probes": res["recovery"],
        "server_5xx": res["fivexx"],
        "server_rss_mib_end": rss,
    }
    offered = result["offered_http_fps"] + result["offered_ws_fps"]
    result["offered_factor"] = offered / res["sustainable_fps"]
    plot(res, Path(args.figure), model, args)
    path = rig.save_json("overload.json", result)
    checks = {
        "queue bounded": max_depth <= queue_size,
        "HTTP overload answered 503": n503 > 0,
        "every 503 has Retry-After": res["retry_after"]["without"] == 0,
        "no other 5xx": all(not str(k).startswith("5") or k == 503 for k in statuses),
        "streams dropped oldest, counted (lost == 0)": result["ws_lost"] == 0 and result["ws_dropped"] > 0,
        "recovered within 10 s": res["recovered_at_s"] is not None and res["recovered_at_s"] <= 10,
        f"offered >= 90 % of {args.factor:g} x the sustainable rate": offered >= 0.9 * res["target_fps"],
    }
    print(
        f"idle p50 {result['idle_latency_ms']['p50']:.1f} ms, sustainable {res['sustainable_fps']:.0f} frames/s, "
        f"offered {offered:.0f} frames/s = {offered / res['sustainable_fps']:.1f} x "
        f"(HTTP {result['offered_http_fps']:.0f}, WS {result['offered_ws_fps']:.0f})"
    )
    print(
        f"HTTP statuses {statuses} (503 codes {res['refusals']}); Retry-After {res['retry_after']}; "
        f"max queue depth {max_depth:.0f}/{queue_size}"
    )
    print(
        f"WS sent {ws_sent}, answered {sum(p['answered'] for p in per)}, dropped {result['ws_dropped']}, lost {result['ws_lost']}"
    )
    print(f"recovery to <= {res['threshold_ms']:.0f} ms: {res['recovered_at_s']} s after the load stopped")
    print(f"results: {path}; figure: {args.figure}")
    for name, ok in checks.items():
        print(f"  [{'ok' if ok else 'FAIL'}] {name}")
    return 0 if all(checks.values()) else 1


def plot(res, out: Path, model: str, args) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6))
    d = res["depth"]
    a1.plot([t for t, _ in d], [v for _, v in d], color="tab:orange")
    a1.axhline(256, color="k", ls="--", lw=1, label="TACTILE_QUEUE_SIZE")
    a1.axvspan(0, args.load_s, color="red", alpha=0.08, label=f"{args.factor:g}x sustainable load")
    a1.set_ylabel("queued frames")
    a1.set_xlabel("seconds from the start of the overload")
    a1.legend(fontsize=8)
    a1.set_title(
        f"overload ({model}): sustainable {res['sustainable_fps']:.0f} frames/s, offered {args.factor:g}x", fontsize=8
    )
    rec = res["recovery"]
    a2.plot([t for t, _ in rec], [v for _, v in rec], ".-", color="tab:blue", label="single-frame probe latency")
    a2.axhline(res["threshold_ms"], color="k", ls="--", lw=1, label="recovered threshold")
    if res["recovered_at_s"] is not None:
        a2.axvline(res["recovered_at_s"], color="tab:green", label=f"recovered after {res['recovered_at_s']:.1f} s")
    a2.set_yscale("log")
    a2.set_xlabel("seconds after the load stopped")
    a2.set_ylabel("ms")
    a2.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


if __name__ == "__main__":
    raise SystemExit(main())
