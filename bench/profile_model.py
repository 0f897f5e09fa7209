"""Where a model's time goes: torch.profiler's top operators for one serving variant.

python bench/profile_model.py --arch tacvit_b16_224 --precision bf16-weights --threads 1 --batch 8
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import loadavg, make_bench_checkpoint  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arch", default="tacvit_b16_224")
    ap.add_argument("--size", type=int)
    ap.add_argument("--precision", default="bf16-weights")
    ap.add_argument("--threads", type=int)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--calls", type=int, default=3)
    ap.add_argument("--top", type=int, default=15)
    args = ap.parse_args()
    import torch
    from torch.profiler import ProfilerActivity, profile

    from tactile.models import model_info
    from tactile.predictor import Predictor

    if args.threads:
        torch.set_num_threads(args.threads)
    size = args.size or model_info(args.arch)["default_size"]
    folder = make_bench_checkpoint(Path(tempfile.mkdtemp(prefix="bench-prof-")) / "ckpt", args.arch, size)
    pred = Predictor.from_files(folder / "model.safetensors", folder / "manifest.json", precision=args.precision)
    x = np.zeros((args.batch, size, size), np.uint8)
    x[:, size // 4 : 3 * size // 4] = 255
    pred.predict_processed(x)
    la = loadavg()
    t = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(args.calls):
            pred.predict_processed(x)
    wall = time.perf_counter() - t
    print(
        f"{args.arch} {args.precision}, {torch.get_num_threads()} threads, batch {args.batch}: "
        f"{args.calls * args.batch / wall:.2f} frames/s under the profiler (load average {la})"
    )
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.top))


if __name__ == "__main__":
    main()
