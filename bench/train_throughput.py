"""Training throughput (images/s) of registered architectures, fp32 vs bf16 autocast, on this CPU.

One training step is what ``training.trainer.fit`` does per batch: forward (under autocast for bf16),
masked MSE, backward, AdamW step, all parameters trainable. Batches are random frames of the
architecture's input size, so only compute is measured (the trainer caches decoded frames in memory).

    python bench/train_throughput.py                       # simple_cnn, tacvit_ti16_128, tacvit_s16_128
    python bench/train_throughput.py --arch simple_cnn --seconds 20 --batch-size 32 --repeats 5 --threads 1
"""

from __future__ import annotations

import argparse
import os
import statistics
import time


def prepare(arch: str, precision: str, batch_size: int, size: int | None = None):
    """A ready training step for one configuration, and its description."""
    import torch

    from tactile.models import create_model, model_info
    from tactile.targets import masked_loss
    from training.trainer import _param_groups

    size = size or model_info(arch)["default_size"]
    torch.manual_seed(0)
    model = create_model(arch, num_targets=3, image_size=size).train()
    opt = torch.optim.AdamW(_param_groups(model, 1e-4, 1.0, 0.01), lr=1e-4)
    x = torch.rand(batch_size, 1, size, size)
    y = torch.rand(batch_size, 3) * 2 - 1
    mask = torch.ones(batch_size, 3)

    def step():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            out = model(x)
        loss = masked_loss(out.float(), y, mask)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    info = {
        "arch": arch,
        "size": size,
        "precision": precision,
        "batch": batch_size,
        "params_m": sum(p.numel() for p in model.parameters()) / 1e6,
    }
    return step, info


def timed(step, batch_size: int, seconds: float) -> float:
    steps, t0 = 0, time.perf_counter()
    while True:
        step()
        steps += 1
        el = time.perf_counter() - t0
        if el >= seconds and steps >= 2:
            return steps * batch_size / el


def main(argv=None) -> None:
    import torch

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--arch", nargs="+", default=["simple_cnn", "tacvit_ti16_128", "tacvit_s16_128"])
    p.add_argument("--precision", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--seconds", type=float, default=15.0, help="timed seconds per configuration (after warm-up)")
    p.add_argument(
        "--warmup", type=int, default=2, help="untimed steps first (oneDNN picks kernels on the first calls)"
    )
    p.add_argument("--threads", type=int, default=os.cpu_count())
    p.add_argument("--repeats", type=int, default=3, help="rounds over all configurations")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, batch {args.batch_size}, "
        f"{args.seconds:g} s per configuration and round; load average before: {os.getloadavg()[0]:.2f}"
    )
    configs = []
    for arch in args.arch:
        for prec in args.precision:
            step, info = prepare(arch, prec, args.batch_size)
            for _ in range(args.warmup):
                step()
            configs.append((step, info, []))
    # Rounds interleave the configurations, so load from other processes hits them alike; the best round
    # is the least disturbed one, the median says what to expect on a busy machine.
    for r in range(args.repeats):
        for step, info, got in configs:
            got.append(timed(step, args.batch_size, args.seconds))
            print(
                f"  round {r + 1}: {info['arch']} {info['precision']}: {got[-1]:.1f} img/s (load {os.getloadavg()[0]:.2f})",
                flush=True,
            )
    print("\n| architecture | input | params (M) | precision | img/s best | img/s median | best vs fp32 |")
    print("|---|---|---|---|---|---|---|")
    best = {(i["arch"], i["precision"]): max(g) for _, i, g in configs}
    for _, i, got in configs:
        fp32 = best.get((i["arch"], "fp32"))
        rel = f"{max(got) / fp32:.2f}x" if fp32 else "-"
        print(
            f"| {i['arch']} | {i['size']} px | {i['params_m']:.1f} | {i['precision']} | {max(got):.1f} | "
            f"{statistics.median(got):.1f} | {rel} |"
        )
    print(f"\nload average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
