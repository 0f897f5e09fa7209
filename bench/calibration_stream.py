"""A 60 Hz fingertip stream's latency with and without a calibration job running beside it.

Starts the real ``tactile-serve`` (a subprocess) on an empty store seeded from ``service/default_model`` (or
``--default-model``), streams ``sim_tip_0`` at ``--rate`` over a WebSocket for ``--seconds`` with no job (the
baseline), then keeps streaming while calibrations of the other fingertips run one after another (each uploads
``--frames`` labelled frames of its own simulated fingertip through ``POST /v1/sensors/{id}/calibrations``). A frame
counts as "during a calibration" when a job was ``running`` when it was sent (the job status is polled every 0.1 s).
Prints a table (and ``--json FILE``): answered, dropped, p50, p99 and max end-to-end latency per phase.

    python bench/calibration_stream.py --seconds 30 --frames 100 --jobs 3
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
from tactile_client import TactileClient

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import free_port, wait_ready  # noqa: E402

KEY = "bench-calibration-key"


def pct(values, q):
    return round(float(np.percentile(values, q)) * 1000, 1) if values else None


def upload(tip, n: int):
    cols = {"z": "pose_z", "Rx": "pose_Rx", "Ry": "pose_Ry", "Fx": "force_x", "Fy": "force_y", "Fz": "force_z"}
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(["sensor_image", *cols.values()])
    files = []
    for i in range(n):
        name = f"image_{i}.png"
        t = tip.truth[i % len(tip.truth)]
        w.writerow([name, *[f"{t[k]:.5f}" for k in cols]])
        files.append(("frames", (name, tip.frames[i % len(tip.frames)], "image/png")))
    return [("targets", ("targets.csv", out.getvalue().encode(), "text/csv"))] + files


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--default-model", default=None)
    ap.add_argument("--seconds", type=float, default=30.0, help="baseline stream length")
    ap.add_argument("--rate", type=float, default=60.0)
    ap.add_argument("--frames", type=int, default=100, help="labelled frames per calibration")
    ap.add_argument("--jobs", type=int, default=3, help="calibrations run one after another (sim_tip_1, ...)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    from service.rig import build_fingertips

    work = Path(tempfile.mkdtemp(prefix="calib-bench-"))
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    env = {**os.environ, "TACTILE_LOG_LEVEL": "WARNING", "TACTILE_API_KEY": KEY}
    if args.default_model:
        env["TACTILE_DEFAULT_MODEL_DIR"] = args.default_model
    cmd = [
        sys.executable,
        "-c",
        "from service.cli import main; main()",
        "--port",
        str(port),
        "--store",
        str(work / "store"),
    ]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sensors = [f"sim_tip_{i}" for i in range(args.jobs + 1)]
    tips = {t.sensor: t for t in build_fingertips(sensors, max(64, args.frames), 0, 5)}
    try:
        wait_ready(base, proc, interval_s=0.1)

        running = threading.Event()
        stop = threading.Event()
        jobs_done = threading.Event()
        job_log: list[dict] = []

        def calibrations():
            with httpx.Client(base_url=base, timeout=120, headers={"Authorization": f"Bearer {KEY}"}) as c:
                for s in sensors[1:]:
                    r = c.post(f"/v1/sensors/{s}/calibrations", files=upload(tips[s], args.frames))
                    if r.status_code != 202:
                        raise SystemExit(f"calibration upload refused: {r.status_code} {r.text[:300]}")
                    url = r.headers["location"]
                    t = time.perf_counter()
                    while True:
                        j = c.get(url).json()
                        (running.set if j["status"] == "running" else running.clear)()
                        if j["status"] in ("succeeded", "failed", "cancelled"):
                            break
                        time.sleep(0.1)
                    running.clear()
                    job_log.append(
                        {
                            "sensor": s,
                            "status": j["status"],
                            "wall_s": round(time.perf_counter() - t, 1),
                            "metrics": {
                                k: (j.get("metrics") or {}).get(k) for k in ("score_before", "score_after", "method")
                            },
                        }
                    )
            jobs_done.set()

        tip = tips["sim_tip_0"]
        samples: list[tuple[str, float]] = []
        phases: dict[int, str] = {}
        with TactileClient(base) as tc, tc.stream("sim_tip_0") as ws:
            answered = [0]

            def reader():
                while not stop.is_set() or ws.pending() > 0:
                    a = ws.recv(timeout=1)
                    if a is None:
                        continue
                    answered[0] += 1
                    if a.rtt_ms is not None:
                        samples.append((phases[a.seq], a.rtt_ms / 1000.0))

            rd = threading.Thread(target=reader, daemon=True)
            rd.start()
            period = 1.0 / args.rate
            start = time.perf_counter()
            i = 0
            job_thread = None
            while True:
                now = time.perf_counter()
                if job_thread is None and now - start > args.seconds:
                    job_thread = threading.Thread(target=calibrations, daemon=True)
                    job_thread.start()
                if jobs_done.is_set():
                    break
                phase = "none" if job_thread is None else ("during" if running.is_set() else "between")
                time.sleep(max(0.0, start + i * period - time.perf_counter()))
                phases[i] = phase  # before the send: the answer may come before send() returns
                ws.send(tip.frames[i % len(tip.frames)])
                i += 1
            stop.set()
            rd.join(30)
            dropped = ws.counts["sim_tip_0"].dropped
        out = {
            "rate_hz": args.rate,
            "sent": i,
            "answered": answered[0],
            "dropped": dropped,
            "jobs": job_log,
            "phases": {},
        }
        for phase in ("none", "during"):
            lat = [d for p, d in samples if p == phase]
            sent = sum(1 for p in phases.values() if p == phase)
            out["phases"][phase] = {
                "sent": sent,
                "answered": len(lat),
                "p50_ms": pct(lat, 50),
                "p99_ms": pct(lat, 99),
                "max_ms": pct(lat, 100),
            }
    finally:
        proc.terminate()
        proc.wait(20)
    print(f"{'phase':<22} {'sent':>6} {'answered':>9} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8}")
    for phase, label in (("none", "no calibration"), ("during", "calibration running")):
        r = out["phases"][phase]
        print(f"{label:<22} {r['sent']:>6} {r['answered']:>9} {r['p50_ms']!s:>8} {r['p99_ms']!s:>8} {r['max_ms']!s:>8}")
    print(f"dropped over the whole run: {dropped} of {i}")
    for j in job_log:
        print(f"  {j['sensor']}: {j['status']} in {j['wall_s']} s, {j['metrics']}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
