"""How much matrix-multiply throughput this CPU gives torch, at a large square shape and at ViT-B/16-224's own
shapes, against what the whole TacViT ViT-B/16-224 forward reaches — the ceiling the serving target sits under.

    python bench/matmul_peak.py [--threads 2] [--seconds 2] [--batch 16]

Prints TFLOP/s (2·M·N·K per matmul) for fp32 and bf16 at 4096³ and at the three linear-layer shapes of one ViT-B
block for ``--batch`` frames (197 tokens each: QKV 768→2304, projection 768→768, MLP 768→3072 and 3072→768), then
the upper bound those rates put on frames/s (the linear layers alone), then the model's frames/s in bf16 weights
and the TFLOP/s that implies (35 GFLOP a frame = the usual 17.6 G multiply-adds, counted from the layers).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

TOKENS = 197  # 14 x 14 patches + the class token at 224 px, patch 16
WIDTH, MLP, DEPTH = 768, 3072, 12


def vit_b_gflop_per_frame() -> float:
    """FLOPs (2 x multiply-adds) of ViT-B/16-224's linear layers, attention products and patch embedding: ~35."""
    per_block = TOKENS * WIDTH * (3 * WIDTH) + TOKENS * WIDTH * WIDTH + 2 * TOKENS * WIDTH * MLP  # QKV, proj, MLP
    per_block += 2 * TOKENS * TOKENS * WIDTH  # scores and the weighted sum
    patch_embed = TOKENS * 3 * 16 * 16 * WIDTH
    return 2 * (DEPTH * per_block + patch_embed) / 1e9


def timed(fn, seconds: float) -> float:
    """Seconds per call, after a warm-up, over at least ``seconds``."""
    fn()
    fn()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return (time.perf_counter() - t0) / n


def matmul_tflops(m: int, k: int, n: int, dtype, seconds: float) -> float:
    import torch

    a = torch.randn(m, k).to(dtype)
    b = torch.randn(k, n).to(dtype)
    with torch.inference_mode():
        s = timed(lambda: torch.mm(a, b), seconds)
    return 2 * m * n * k / s / 1e12


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--seconds", type=float, default=2.0, help="time per measurement")
    ap.add_argument("--batch", type=int, default=16, help="frames per ViT-B call")
    args = ap.parse_args()
    if args.seconds <= 0 or args.batch < 1 or (args.threads is not None and args.threads < 1):
        ap.error("--seconds must be positive, --batch and --threads at least 1")
    import torch

    from bench.common import cpu_model, make_bench_checkpoint
    from tactile.predictor import Predictor

    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"{cpu_model()}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    rows = tokens = args.batch * TOKENS  # every linear layer sees (frames x tokens) rows
    shapes = {
        "4096 x 4096 x 4096": (4096, 4096, 4096),
        f"QKV {rows} x 768 x 2304": (tokens, WIDTH, 3 * WIDTH),
        f"proj {rows} x 768 x 768": (tokens, WIDTH, WIDTH),
        f"MLP up {rows} x 768 x 3072": (tokens, WIDTH, MLP),
        f"MLP down {rows} x 3072 x 768": (tokens, MLP, WIDTH),
    }
    print(f"{'matmul':<28} {'fp32 TFLOP/s':>13} {'bf16 TFLOP/s':>13}")
    linear_s = 0.0  # one frame's linear layers, all 12 blocks, at the measured bf16 rates
    for name, (m, k, n) in shapes.items():
        f32 = matmul_tflops(m, k, n, torch.float32, args.seconds)
        b16 = matmul_tflops(m, k, n, torch.bfloat16, args.seconds)
        print(f"{name:<28} {f32:>13.2f} {b16:>13.2f}")
        if m == tokens:
            linear_s += DEPTH * 2 * TOKENS * k * n / (b16 * 1e12)
    print(
        f"ViT-B's linear layers alone at these bf16 rates: {1 / linear_s:.0f} frames/s at most "
        "(attention, GELU, layer norms and the rest taken as free)"
    )

    folder = make_bench_checkpoint(Path(tempfile.mkdtemp(prefix="bench-peak-")) / "ckpt", "tacvit_b16_224", 224)
    predictor = Predictor.from_files(folder / "model.safetensors", folder / "manifest.json", precision="bf16-weights")
    import numpy as np

    images = np.random.default_rng(0).integers(0, 256, (args.batch, 224, 224), dtype=np.uint8)
    s = timed(lambda: predictor.predict_processed(images), args.seconds * 2)
    fps = args.batch / s
    gflop = vit_b_gflop_per_frame()
    print(
        f"TacViT ViT-B/16-224, bf16 weights, batch {args.batch}: {fps:.1f} frames/s = "
        f"{fps * gflop / 1000:.2f} TFLOP/s ({gflop:.1f} GFLOP a frame); 60 frames/s would need {60 * gflop / 1000:.2f} TFLOP/s"
    )


if __name__ == "__main__":
    main()
