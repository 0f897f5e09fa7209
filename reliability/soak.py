"""Soak: the five-fingertip rig streaming to a real tactile-serve for a long time.

    python reliability/soak.py --minutes 30 --rate 150

Five WebSocket streams (one per fingertip, ``rate / 5`` Hz each, open loop on a fixed schedule) plus one HTTP
``/v1/predict`` a second, against the default model, on 127.0.0.1. Reports sent / answered / dropped / lost per
fingertip (lost = sent - answered - errors - reported dropped, which must be 0), the 5xx the server counted, the
server's RSS sampled every few seconds (growth after warm-up must stay under 5 %), and p99 latency over time
(plotted to docs/figures/reliability_soak.png; numbers to reliability/results/soak.json). Exit 1 if a check fails.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from reliability import rig  # noqa: E402


async def soak(server: rig.Server, minutes: float, rate: float, sample_s: float, frames: dict[str, list[bytes]]):
    import httpx
    from tqdm import tqdm

    stop = asyncio.Event()
    streams = [rig.Stream(t) for t in rig.TIPS]
    per_tip = rate / len(streams)
    rss: list[tuple[float, float]] = []
    http_status: dict[int, int] = {}
    t0 = time.monotonic()
    tasks = [asyncio.create_task(rig.run_stream(server.http, s, frames[s.sensor], per_tip, stop)) for s in streams]

    async def http_probe():
        async with httpx.AsyncClient(base_url=server.http, timeout=30) as http:
            i = 0
            while not stop.is_set():
                tip = rig.TIPS[i % 5]
                files = [("frames", ("f.png", frames[tip][i % len(frames[tip])], "image/png"))]
                try:
                    r = await http.post("/v1/predict", data={"sensor": tip}, files=files)
                    http_status[r.status_code] = http_status.get(r.status_code, 0) + 1
                except httpx.HTTPError as e:
                    http_status[type(e).__name__] = http_status.get(type(e).__name__, 0) + 1
                i += 1
                await asyncio.sleep(1.0)

    probe = asyncio.create_task(http_probe())
    total = minutes * 60
    with tqdm(total=int(total), unit="s", desc="soak", file=sys.stderr) as bar:
        while (elapsed := time.monotonic() - t0) < total:
            rss.append((elapsed, server.rss_mib()))
            sent = sum(s.sent for s in streams)
            answered = sum(s.answered for s in streams)
            bar.set_postfix(
                sent=sent, answered=answered, dropped=sum(s.dropped for s in streams), rss=f"{rss[-1][1]:.0f}M"
            )
            await asyncio.sleep(sample_s)
            bar.n = min(int(time.monotonic() - t0), int(total))
            bar.refresh()
    stop.set()
    await asyncio.gather(*tasks, probe)
    rss.append((time.monotonic() - t0, server.rss_mib()))
    return streams, rss, http_status, t0


def plot(streams, rss, t0, out: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lat = [x for s in streams for x in s.latencies]
    w = rig.windows(lat, t0, 10.0)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    xs = [x[0] / 60 for x in w]
    a1.plot(xs, [x[2] for x in w], label="p99", color="tab:red")
    a1.plot(xs, [x[1] for x in w], label="p50", color="tab:blue")
    a1.set_ylabel("frame latency, ms (client)")
    a1.set_yscale("log")
    a1.legend()
    a1.grid(alpha=0.3)
    a1.set_title(title, fontsize=9)
    a2.plot([t / 60 for t, _ in rss], [r for _, r in rss], color="tab:green")
    a2.set_ylabel("server RSS, MiB")
    a2.set_xlabel("minutes")
    a2.grid(alpha=0.3)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--rate", type=float, default=150.0, help="frames/s over all five fingertips")
    ap.add_argument(
        "--warmup-minutes",
        type=float,
        default=None,
        help="RSS growth is measured after this (default 10%% of the run, at least 1 min)",
    )
    ap.add_argument("--sample-s", type=float, default=3.0, help="RSS sampling period")
    ap.add_argument("--store", help="store folder (default: a new temporary one)")
    ap.add_argument("--figure", default=str(rig.FIGURES / "reliability_soak.png"))
    args = ap.parse_args()

    work = rig.workdir(None)
    default_dir, model = rig.default_model_dir(work)
    store = Path(args.store) if args.store else work / "store"
    server = rig.Server(store, default_dir, work / "serve.log")
    try:
        ready_s = server.wait_ready()
        print(f"tactile-serve ready in {ready_s:.1f} s on port {server.port}; model: {model}", file=sys.stderr)
        frames = {t: rig.tip_frames(t, model.startswith("service/default_model")) for t in rig.TIPS}
        streams, rss, http_status, t0 = asyncio.run(soak(server, args.minutes, args.rate, args.sample_s, frames))
        fivexx = rig.server_5xx(server.metrics())
    finally:
        server.stop()

    warm = args.warmup_minutes if args.warmup_minutes is not None else max(1.0, args.minutes * 0.1)
    after = np.array([r for t, r in rss if t >= warm * 60])
    k = max(1, len(after) // 10)
    start_rss, end_rss = float(np.median(after[:k])), float(np.median(after[-k:]))
    growth = (end_rss - start_rss) / start_rss * 100
    per = [s.summary() for s in streams]
    totals = {k2: sum(p[k2] for p in per) for k2 in ("sent", "answered", "dropped", "lost")}
    totals["disconnects"] = sum(len(p["disconnects"]) for p in per)
    totals["errors"] = {}
    for p in per:
        for code, n in p["errors"].items():
            totals["errors"][code] = totals["errors"].get(code, 0) + n
    all_lat = np.array([x[1] for s in streams for x in s.latencies]) * 1000
    # Server-side latency (frame read by the service -> answer): the gap to the client's figure is time the frames
    # spent in the sockets before the service read them, or answers spent before the client read them.
    srv_lat = np.array([x[2] for s in streams for x in s.latencies if x[2] is not None])
    w = rig.windows([x for s in streams for x in s.latencies], t0, 10.0)
    result = {
        "command": " ".join(sys.argv),
        "model": model,
        "minutes": args.minutes,
        "rate_fps": args.rate,
        "duration_s": rss[-1][0],
        "totals": totals,
        "achieved_send_fps": totals["sent"] / rss[-1][0],
        "answered_fps": totals["answered"] / rss[-1][0],
        "per_fingertip": per,
        "latency_ms": {
            "p50": float(np.percentile(all_lat, 50)),
            "p99": float(np.percentile(all_lat, 99)),
            "max": float(all_lat.max()),
            "p99_of_10s_windows_max": max(x[2] for x in w),
            "server_side_p50": float(np.percentile(srv_lat, 50)),
            "server_side_p99": float(np.percentile(srv_lat, 99)),
        },
        "http_probe_status": {str(k2): v for k2, v in http_status.items()},
        "server_5xx": fivexx,
        "rss_mib": {
            "warmup_min": warm,
            "start_after_warmup": start_rss,
            "end": end_rss,
            "max": float(max(r for _, r in rss)),
            "growth_pct": growth,
            "samples": [(round(t, 1), round(r, 1)) for t, r in rss],
        },
        "p99_windows": w,
    }
    title = (
        f"soak: 5 fingertips x {args.rate / 5:.0f} Hz, {args.minutes:g} min, {model}\n"
        f"sent {totals['sent']}, answered {totals['answered']}, dropped {totals['dropped']}, lost {totals['lost']}; "
        f"RSS growth after warm-up {growth:+.1f} %"
    )
    plot(streams, rss, t0, Path(args.figure), title)
    path = rig.save_json("soak.json", result)
    checks = {
        "lost == 0": totals["lost"] == 0,
        "no 5xx": not fivexx and not any(str(k2).startswith("5") for k2 in http_status),
        "rss growth < 5 %": growth < 5.0,
        "no internal errors": "internal_error" not in totals["errors"],
        "no dropped connections": totals["disconnects"] == 0,
    }
    print(
        f"sent {totals['sent']}  answered {totals['answered']}  dropped {totals['dropped']}  lost {totals['lost']}  "
        f"errors {totals['errors']}  disconnects {totals['disconnects']}"
    )
    print(
        f"latency p50 {result['latency_ms']['p50']:.1f} ms  p99 {result['latency_ms']['p99']:.1f} ms; "
        f"RSS {start_rss:.0f} -> {end_rss:.0f} MiB ({growth:+.2f} %), max {result['rss_mib']['max']:.0f} MiB; 5xx {fivexx or 0}; "
        f"http probe {http_status}"
    )
    print(f"results: {path}; figure: {args.figure}")
    for name, ok in checks.items():
        print(f"  [{'ok' if ok else 'FAIL'}] {name}")
    return 0 if all(checks.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
