"""A five-fingertip hand of real TacTip frames at 60 Hz against the shipped ``tactip`` model, served by a fresh
``tactile-serve`` on an empty store (so it serves what a clean clone serves).

Four more sensors are registered on ``tactip:production`` beside the seeded ``cr_tactip``; each streams a loop of real
cr_tactip frames over one hand socket (``tactile-rig``'s client). Prints a table: answered, dropped, lost, latency
percentiles and MAE against the frames' labels, plus the machine's load while it ran.

    python bench/tactip_rig.py [--seconds 20] [--rate 60] [--real-data ../shared/data/tactip_real] [--json out.json]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import free_port, wait_ready  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
KEY = "bench-key"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=60.0)
    ap.add_argument("--fingertips", type=int, default=5)
    ap.add_argument("--frames", type=int, default=120, help="distinct real frames in each fingertip's loop")
    ap.add_argument("--real-data", type=Path, default=ROOT.parent / "shared" / "data" / "tactip_real")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    import httpx
    import numpy as np

    from service.rig import Fingertip, stream
    from tactile.dataset import read_sensor_folder

    folder = read_sensor_folder(args.real_data / "cr_tactip", targets=("z", "Rx", "Ry"))
    rng = np.random.default_rng(0)
    store = Path(tempfile.mkdtemp(prefix="tactip_rig_")) / "store"
    port = free_port()
    env = {**os.environ, "TACTILE_STORE": str(store), "TACTILE_API_KEY": KEY, "TACTILE_LOG_LEVEL": "WARNING"}
    server = subprocess.Popen([sys.executable, "-m", "service.cli", "--port", str(port)], env=env, cwd=ROOT)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, server, interval_s=0.5)
        ids = ["cr_tactip"] + [f"cr_tactip_{k}" for k in range(1, args.fingertips)]
        for sid in ids[1:]:
            r = httpx.post(
                f"{url}/v1/sensors",
                headers={"X-API-Key": KEY},
                json={"id": sid, "model": "tactip:production", "notes": "bench: a copy of cr_tactip"},
            )
            r.raise_for_status()
        while not all(httpx.get(f"{url}/v1/sensors/{s}").json().get("status") == "ready" for s in ids):
            time.sleep(0.3)
        tips = []
        for sid in ids:
            idx = rng.choice(len(folder), args.frames, replace=False)
            frames = [folder.frame_paths[i].read_bytes() for i in idx]
            truth = [{"z": float(v[0]), "Rx": float(v[1]), "Ry": float(v[2])} for v in folder.values[idx]]
            tips.append(Fingertip(sid, frames, truth))
        load0 = os.getloadavg()
        result = asyncio.run(stream(url, tips, args.rate, args.seconds, "hand", live=False))
        result["loadavg_before"] = load0
        result["loadavg_after"] = os.getloadavg()
    finally:
        server.terminate()
        server.wait(timeout=30)
    tot = result["total"]
    print("| fingertips x rate | sent | answered | dropped | lost | answers/s | p50 ms | p99 ms |")
    print("|---|---|---|---|---|---|---|---|")
    print(
        f"| {args.fingertips} x {args.rate:g} Hz, {args.seconds:g} s | {tot['sent']} | {tot['answered']} | {tot['dropped']} | "
        f"{tot['lost']} | {tot['answered_per_s']:.1f} | {tot['p50_ms']:.1f} | {tot['p99_ms']:.1f} |"
    )
    for row in result["fingertips"]:
        print(f"  {row['sensor']}: MAE " + "  ".join(f"{k} {v:.3g}" for k, v in row["mae"].items()))
    print(f"load average before {load0[0]:.2f}, after {result['loadavg_after'][0]:.2f} (2 cores)")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
