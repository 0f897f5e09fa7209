"""Quick serving figures: time to ready on an empty store, HTTP batch throughput and latency, one-socket streaming.

Starts the real ``tactile-serve`` (a subprocess, one uvicorn worker) on an empty temporary store seeded from a
default-model folder, then measures from the outside like a client would::

    python bench/serve_quick.py                                  # service/default_model/ if present
    python bench/serve_quick.py --arch simple_cnn --size 128     # or a freshly built (untrained) checkpoint
    python bench/serve_quick.py --default-model DIR --json out.json

Figures: ``ready_s`` (spawn -> /v2/health/ready == 200, including Python and torch imports, seeding the store with
verification, loading and warming); HTTP ``frames_per_s`` with ``--clients`` concurrent clients each posting
``--batch`` frames per request, and per-request p50/p99; one WebSocket streaming closed-loop (send, wait for the
answer) p50/p99 round trip and, at ``--rate`` Hz, p50/p99 and dropped frames.
"""

from __future__ import annotations

import argparse
import base64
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
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import free_port, wait_ready  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def pct(values, q):
    return round(float(np.percentile(np.asarray(values) * 1000.0, q)), 2)


def prepare_default_model(args, work: Path) -> Path:
    shipped = Path(args.default_model) if args.default_model else REPO / "service" / "default_model"
    if (shipped / "model.safetensors").is_file() and not args.arch:
        return shipped
    from tests.support import make_checkpoint

    arch = args.arch or "simple_cnn"
    folder = make_checkpoint(
        work / "default_model",
        arch=arch,
        size=args.size,
        **({"filters": 32, "fc_units": 512} if arch == "simple_cnn" else {}),
    )
    (folder / "sensors.json").write_text(json.dumps([{"id": f"sim_tip_{i}", "model": "default"} for i in range(5)]))
    return folder


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--default-model", help="checkpoint folder with sensors.json (default: service/default_model)")
    ap.add_argument(
        "--arch", help="build an untrained checkpoint of this architecture instead (simple_cnn, tacvit_test, ...)"
    )
    ap.add_argument("--size", type=int, default=128, help="input size of a built checkpoint")
    ap.add_argument("--frame-side", type=int, default=240, help="side of the synthetic raw camera frames sent")
    ap.add_argument("--requests", type=int, default=60, help="HTTP requests per client")
    ap.add_argument("--batch", type=int, default=16, help="frames per HTTP request")
    ap.add_argument("--clients", type=int, default=4, help="concurrent HTTP clients")
    ap.add_argument("--stream-frames", type=int, default=300, help="frames for each streaming run")
    ap.add_argument("--rate", type=float, default=60.0, help="frame rate of the paced streaming run (Hz)")
    ap.add_argument(
        "--frames",
        choices=("sim", "synthetic"),
        default=None,
        help="what to send: frames of the simulated fingertip the sensor is (default for the default model), "
        "or synthetic raw camera frames of --frame-side (default with --arch)",
    )
    ap.add_argument("--json", help="write the figures to this file too")
    args = ap.parse_args()

    from tests.support import frames

    work = Path(tempfile.mkdtemp(prefix="serve-bench-"))
    default_dir = prepare_default_model(args, work)
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    env = {
        **os.environ,
        "TACTILE_DEFAULT_MODEL_DIR": str(default_dir),
        "TACTILE_SHIPPED_MODELS": "{}",
        "TACTILE_LOG_LEVEL": "WARNING",
    }
    env.pop("TACTILE_API_KEY", None)
    cmd = [
        sys.executable,
        "-c",
        "from service.cli import main; main()",
        "--port",
        str(port),
        "--store",
        str(work / "store"),
    ]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    out: dict = {"default_model": str(default_dir), "cpu_count": os.cpu_count()}
    try:
        wait_ready(base, proc)
        out["ready_s"] = round(time.perf_counter() - t0, 2)
        sensors = [s["id"] for s in httpx.get(base + "/v1/sensors").json()]
        model = httpx.get(base + "/v1/models/default").json()
        out["model"] = {
            "arch": model["architecture"]["arch"],
            "input": model["preprocess"]["size"],
            "version": model["default_version"],
        }
        sensor = sensors[0]
        kind = args.frames or ("synthetic" if args.arch else "sim")
        if kind == "sim":  # what a hand rig sends: processed frames of that very fingertip
            from service.rig import contact_loop
            from tactile.frames import encode_png
            from tactile.sim import hand_fingertips, render_frames

            tip = {t.id: t for t in hand_fingertips(5, 0)}.get(sensor) or hand_fingertips(1, 0)[0]
            pool = [encode_png(im) for im in render_frames(tip, contact_loop(64, 0.0), rng=3)]
        else:
            pool = frames(64, side=args.frame_side, seed=3)
        out["frames"] = kind
        payloads = [base64.b64encode(f).decode() for f in pool]

        # --- HTTP batches --------------------------------------------------------------------------------
        latencies: list[float] = []
        lock = threading.Lock()
        bar = tqdm(total=args.requests * args.clients, desc="http", unit="req")

        def client(seed: int):
            rng = np.random.default_rng(seed)
            with httpx.Client(base_url=base, timeout=60) as c:
                for _ in range(args.requests):
                    idx = rng.integers(0, len(payloads), args.batch)
                    t = time.perf_counter()
                    r = c.post("/v1/predict", json={"sensor": sensor, "frames": [payloads[i] for i in idx]})
                    dt = time.perf_counter() - t
                    if r.status_code != 200:
                        raise SystemExit(f"HTTP {r.status_code}: {r.text[:300]}")
                    with lock:
                        latencies.append(dt)
                        bar.update()

        with httpx.Client(base_url=base) as c:  # warm the path once
            c.post("/v1/predict", json={"sensor": sensor, "frames": payloads[: args.batch]})
        t = time.perf_counter()
        threads = [threading.Thread(target=client, args=(i,)) for i in range(args.clients)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        wall = time.perf_counter() - t
        bar.close()
        out["http"] = {
            "clients": args.clients,
            "batch": args.batch,
            "requests": len(latencies),
            "frames_per_s": round(len(latencies) * args.batch / wall, 1),
            "p50_ms": pct(latencies, 50),
            "p99_ms": pct(latencies, 99),
        }

        # --- one socket, closed loop --------------------------------------------------------------------
        with TactileClient(f"http://127.0.0.1:{port}") as tc, tc.stream(sensor, answer_timeout=30) as ws:
            rtts = []
            for i in tqdm(range(args.stream_frames), desc="stream closed-loop", unit="frame"):
                ws.send(pool[i % len(pool)])
                rtts.append(ws.drain()[-1].rtt_ms / 1000.0)  # send to answer, on the client's clock
        out["stream_closed_loop"] = {
            "frames": len(rtts),
            "p50_ms": pct(rtts[10:], 50),
            "p99_ms": pct(rtts[10:], 99),
            "frames_per_s": round(len(rtts) / sum(rtts), 1),
        }

        # --- one socket at a fixed rate -----------------------------------------------------------------
        with TactileClient(f"http://127.0.0.1:{port}") as tc, tc.stream(sensor, answer_timeout=30) as ws:
            answers = []

            def reader():
                while len(answers) < args.stream_frames and (
                    ws.counts[sensor].sent < args.stream_frames or ws.pending() > 0
                ):
                    a = ws.recv(timeout=1)
                    if a is not None:
                        answers.append(a)

            rd = threading.Thread(target=reader)
            rd.start()
            period = 1.0 / args.rate
            start = time.perf_counter()
            for i in tqdm(range(args.stream_frames), desc=f"stream {args.rate:g} Hz", unit="frame"):
                target = start + i * period
                time.sleep(max(0.0, target - time.perf_counter()))
                ws.send(pool[i % len(pool)])
            rd.join(60)
            dropped = ws.counts[sensor].dropped
        rtts = [a.rtt_ms / 1000.0 for a in answers if a.rtt_ms is not None]
        out["stream_paced"] = {
            "rate_hz": args.rate,
            "sent": args.stream_frames,
            "answered": len(answers),
            "dropped": dropped,
            "p50_ms": pct(rtts, 50),
            "p99_ms": pct(rtts, 99),
            "server_latency_p50_ms": round(float(np.median([a.latency_ms for a in answers if a.latency_ms])), 2),
        }
    finally:
        proc.terminate()
        proc.wait(20)
    print(json.dumps(out, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
