"""Where the adapter bank's resident memory goes: five random CNN adapters of one kind on the shipped ``tactip``
parent (channels_last, as served), a hand's worth of mixed batches (1-8 frames, each row one of the five or the
parent), one torch thread.

For each adapter kind and glibc malloc setting it runs a fresh process and prints a table: median and p90 ms per
batch, RSS before the bank, after its adapters are added, after the batches, and after ``malloc_trim(0)`` (memory
that glibc holds freed for reuse, handed back). The bytes the bank's batch plans hold of their own are given too.
Not a test: prints.

    python bench/adapter_bank_memory.py [--batches 1000] [--model service/tactip_model]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
KINDS = {
    "last convolution": "bn_stats+bn_params+convs+lora+head+affine",
    "every convolution": "bn_stats+bn_params+all-convs+lora+head+affine",
}
# glibc settings that return freed memory to the system at once instead of keeping it for the next allocation
MALLOC = {"glibc default": {}, "MALLOC_TRIM_THRESHOLD_=0": {"MALLOC_TRIM_THRESHOLD_": "0"}}


def worker(kind: str, batches: int, model: str) -> dict:
    import ctypes
    import gc
    import random
    import time

    import psutil
    import torch

    from tactile.adapter_bank import AdapterBank, random_cnn_adapter
    from tactile.checkpoint import load_model, read_manifest

    torch.set_num_threads(1)
    proc = psutil.Process()

    def rss() -> float:
        return proc.memory_info().rss / 2**20

    folder = Path(model)
    meta = read_manifest(folder)
    parent = load_model((folder / "model.safetensors").read_bytes(), meta)
    parent = parent.to(memory_format=torch.channels_last).eval()
    before = rss()
    bank = AdapterBank(parent, meta.arch)
    keys = [f"tip{i}" for i in range(5)]
    for i, k in enumerate(keys):
        bank.add(k, *random_cnn_adapter(parent, kind, seed=i))
    added = rss()
    rng = random.Random(0)
    size = meta.preprocess.size
    times = []
    with torch.inference_mode():
        for _ in range(batches):
            n = rng.randint(1, 8)
            rows = [rng.choice([*keys, None]) for _ in range(n)]
            x = torch.rand(n, 1, size, size).contiguous(memory_format=torch.channels_last)
            t0 = time.perf_counter()
            bank(x, rows)
            times.append(time.perf_counter() - t0)
    after = rss()

    def own_bytes(o, seen) -> int:
        if isinstance(o, torch.Tensor):
            key = o.untyped_storage().data_ptr()
            if key in seen:
                return 0
            seen.add(key)
            return o.untyped_storage().nbytes()
        if isinstance(o, dict):
            return sum(own_bytes(v, seen) for v in o.values())
        if isinstance(o, (list, tuple)):
            return sum(own_bytes(v, seen) for v in o)
        return 0

    shared = {t.untyped_storage().data_ptr() for t in parent.state_dict().values()}
    for k in keys:
        own_bytes(list(bank._state.entries[k].values()), shared)
    plans = own_bytes(list(bank._state.plans.values()), shared) / 2**20
    gc.collect()
    ctypes.CDLL("libc.so.6").malloc_trim(0)
    timed = sorted(times[min(100, batches // 2) :])
    return {
        "median_ms": round(timed[len(timed) // 2] * 1e3, 2),
        "p90_ms": round(timed[int(len(timed) * 0.9)] * 1e3, 2),
        "rss_before_mib": round(before, 1),
        "rss_added_mib": round(added, 1),
        "rss_after_mib": round(after, 1),
        "rss_trimmed_mib": round(rss(), 1),
        "plans": len(bank._state.plans),
        "plan_tensors_mib": round(plans, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batches", type=int, default=1000)
    ap.add_argument("--model", default=str(ROOT / "service" / "tactip_model"))
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(worker(args.worker, args.batches, args.model)))
        return
    if args.batches < 2:
        ap.error("--batches must be at least 2")
    print(f"five adapters on {args.model}, {args.batches} mixed batches of 1-8 frames, one thread\n")
    print(
        "| adapters | malloc | median ms | p90 ms | RSS: before | adapters added | after batches | after malloc_trim | plans hold |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for label, kind in KINDS.items():
        for mlabel, env in MALLOC.items():
            out = subprocess.run(
                [sys.executable, __file__, "--worker", kind, "--batches", str(args.batches), "--model", args.model],
                env={**os.environ, **env, "PYTHONPATH": str(ROOT)},
                capture_output=True,
                text=True,
                check=True,
            )
            r = json.loads(out.stdout.strip().splitlines()[-1])
            print(
                f"| {label} | {mlabel} | {r['median_ms']} | {r['p90_ms']} | {r['rss_before_mib']} | "
                f"{r['rss_added_mib']} | {r['rss_after_mib']} | {r['rss_trimmed_mib']} | "
                f"{r['plan_tensors_mib']} MiB in {r['plans']} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
