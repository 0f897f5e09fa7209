"""In-process serving variants of one model: frames/s per batch size and how far predictions move from fp32.

    python bench/optimise.py --arch tacvit_b16_224 [--quick]              # random weights: speed, output drift
    python bench/optimise.py --checkpoint DIR --data SENSOR_DIR [--quick]  # a trained model: speed and MAE delta
    python bench/optimise.py ... --variants fp32,bf16-weights --json out.json

Every variant goes through :class:`tactile.predictor.Predictor` (the serving code path) on the same preprocessed
frames, one after another in this process, so their ratios are comparable even on a loaded machine. With a trained
checkpoint and its data folder, the held-back split (the trainer's seeded ``val_fraction`` split) is predicted by
each variant and the MAE delta against fp32 is reported as a fraction of the fp32 MAE (target: <= 1%).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import machine_facts, make_bench_checkpoint  # noqa: E402

VARIANTS = {
    # name: (Predictor kwargs, extra model surgery)
    "fp32": dict(precision="fp32"),
    "fp32-1thread": dict(precision="fp32", threads=1),
    "fp32-eager-attn": dict(precision="fp32", attn="eager"),
    "bf16-autocast": dict(precision="bf16"),
    "bf16-weights": dict(precision="bf16-weights"),
    "bf16-weights-1thread": dict(precision="bf16-weights", threads=1),
    "bf16-weights-channels-last": dict(precision="bf16-weights", channels_last=True),
    "fp32-channels-last": dict(precision="fp32", channels_last=True),
    "bf16-weights-compile": dict(precision="bf16-weights", compile=True),
    "fp32-compile": dict(precision="fp32", compile=True),
    "int8-dynamic": dict(precision="fp32", int8=True),
}
CNN_ONLY = {"bf16-weights-channels-last", "fp32-channels-last"}
VIT_ONLY = {"fp32-eager-attn"}


def build_predictor(folder: Path, spec: dict):
    import torch

    from tactile.checkpoint import load_model, read_manifest
    from tactile.predictor import Predictor

    meta = read_manifest(folder / "manifest.json")
    model = load_model(folder / "model.safetensors", meta).eval()
    if spec.get("attn"):
        enc = getattr(model.encoder, "model", model.encoder)
        enc.set_attn_implementation(spec["attn"])
    if spec.get("int8"):
        # Dynamic int8 quantisation of every Linear (weights int8, activations quantised per batch).
        model = torch.ao.quantization.quantize_dynamic(model, {torch.nn.Linear}, dtype=torch.qint8)
    return Predictor(model, meta, precision=spec["precision"], channels_last=spec.get("channels_last", False),
                     compile=spec.get("compile", False))


def time_variant(pred, images: np.ndarray, batch: int, seconds: float, max_calls: int) -> dict:
    x = images[:batch]
    if len(x) < batch:
        x = np.concatenate([x] * (batch // max(len(x), 1) + 1))[:batch]
    pred.predict_processed(x)  # warm (and compile) this shape
    calls, t0 = 0, time.perf_counter()
    per_call = []
    while calls < max_calls and (time.perf_counter() - t0 < seconds or calls < 2):
        t = time.perf_counter()
        pred.predict_processed(x)
        per_call.append(time.perf_counter() - t)
        calls += 1
    wall = time.perf_counter() - t0
    return {"batch": batch, "calls": calls, "frames_per_s": round(calls * batch / wall, 2),
            "p50_ms_per_call": round(float(np.median(per_call)) * 1000, 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arch", help="build an untrained checkpoint of this architecture (e.g. tacvit_b16_224, simple_cnn)")
    ap.add_argument("--size", type=int, help="input size of the built checkpoint (default: the architecture's)")
    ap.add_argument("--checkpoint", help="a checkpoint folder (model.safetensors + manifest.json)")
    ap.add_argument("--data", help="the sensor folder it was trained on: MAE of each variant on its held-back split")
    ap.add_argument("--val-fraction", type=float, default=0.2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--variants", help="comma-separated subset of: " + ", ".join(VARIANTS))
    ap.add_argument("--batches", default="1,16", help="batch sizes to time (default 1,16)")
    ap.add_argument("--seconds", type=float, default=6.0, help="timing per variant and batch size")
    ap.add_argument("--quick", action="store_true", help="2 s per cell")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args()
    if bool(args.arch) == bool(args.checkpoint):
        ap.error("give exactly one of --arch or --checkpoint")
    seconds = 2.0 if args.quick else args.seconds
    import tempfile

    import torch
    from tqdm import tqdm

    from bench.common import bench_frames
    from tactile.checkpoint import read_manifest
    from tactile.frames import decode_frame
    from tactile.models import model_info

    if args.arch:
        size = args.size or model_info(args.arch)["default_size"]
        folder = make_bench_checkpoint(Path(tempfile.mkdtemp(prefix="bench-opt-")) / "ckpt", args.arch, size)
    else:
        folder = Path(args.checkpoint)
    meta = read_manifest(folder / "manifest.json")
    is_cnn = meta.arch == "simple_cnn"
    names = args.variants.split(",") if args.variants else [
        v for v in VARIANTS if not (v in CNN_ONLY and not is_cnn) and not (v in VIT_ONLY and is_cnn)
    ]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        ap.error(f"unknown variants {unknown}; choose from {list(VARIANTS)}")
    batches = [int(b) for b in args.batches.split(",")]

    from tactile.predictor import Predictor

    base = Predictor.from_files(folder / "model.safetensors", folder / "manifest.json")
    val = None
    if args.data:
        from tactile.dataset import TactileDataset, read_sensor_folder, split_indices

        sf = read_sensor_folder(args.data, targets=list(meta.targets.names), size=meta.preprocess.size)
        _, va = split_indices(len(sf), args.val_fraction, args.seed)
        val = TactileDataset([(sf, va)], meta.targets, meta.preprocess.with_overrides(size=meta.preprocess.size))
        images = val.images
    else:
        raw, _ = bench_frames(64)
        images = np.stack([base.preprocess(decode_frame(f)) for f in raw])
    ref = base.predict_processed(images[:256])
    fp32_mae = None
    if val is not None:
        from training.evaluate import evaluate

        fp32_mae = evaluate(base, val).mae

    facts = machine_facts()
    results = []
    default_threads = torch.get_num_threads()
    for name in tqdm(names, desc="variants", unit="variant"):
        spec = VARIANTS[name]
        torch.set_num_threads(spec.get("threads", default_threads))
        t = time.perf_counter()
        try:
            pred = build_predictor(folder, spec)
            out = pred.predict_processed(images[:256])  # includes compilation for compiled variants
        except Exception as e:  # a variant this build cannot run is reported, not hidden
            results.append({"variant": name, "error": f"{type(e).__name__}: {e}"[:300]})
            continue
        ready_s = round(time.perf_counter() - t, 2)
        row = {"variant": name, "ready_s": ready_s, "threads": torch.get_num_threads(), "loadavg": facts["loadavg"],
               "max_abs_delta_normalised": None}
        # Output drift relative to fp32, in each target's normalised [-1, 1]-ish units.
        span = np.asarray([meta.targets.ranges[n][1] - meta.targets.ranges[n][0] for n in meta.targets.names])
        row["max_abs_delta_normalised"] = float(np.max(np.abs(out - ref) / span))
        if val is not None:
            mae = evaluate(pred, val).mae
            row["mae"] = mae
            row["mae_delta_pct_of_fp32"] = {k: round(100.0 * (mae[k] - fp32_mae[k]) / fp32_mae[k], 3) for k in mae}
            row["worst_abs_mae_delta_pct"] = max(abs(v) for v in row["mae_delta_pct_of_fp32"].values())
        for b in batches:
            row[f"b{b}"] = time_variant(pred, images, b, seconds, max_calls=2000)
        row["loadavg_end"] = [round(x, 2) for x in __import__("os").getloadavg()]
        results.append(row)
        del pred
    torch.set_num_threads(default_threads)

    base_row = next((r for r in results if r["variant"] == "fp32" and "error" not in r), None)
    print(f"\n{meta.arch} ({meta.preprocess.size} px), machine: {facts['cpu_model']}, {facts['cpus']} CPUs, "
          f"torch {facts['torch']}, load average at start {facts['loadavg']}")
    hdr = ["variant", "ready s"] + [f"b{b} fr/s" for b in batches] + [f"b{b} x fp32" for b in batches] + ["max |d| norm", "MAE d % fp32"]
    print(" | ".join(hdr))
    for r in results:
        if "error" in r:
            print(f"{r['variant']} | error: {r['error']}")
            continue
        cells = [r["variant"], str(r["ready_s"])]
        cells += [str(r[f"b{b}"]["frames_per_s"]) for b in batches]
        cells += [f"{r[f'b{b}']['frames_per_s'] / base_row[f'b{b}']['frames_per_s']:.2f}" if base_row else "-" for b in batches]
        cells += [f"{r['max_abs_delta_normalised']:.2e}", str(r.get("worst_abs_mae_delta_pct", "-"))]
        print(" | ".join(cells))
    out = {"machine": facts, "arch": meta.arch, "size": meta.preprocess.size, "checkpoint": str(folder),
           "data": args.data, "fp32_mae": fp32_mae, "held_back_frames": None if val is None else len(val),
           "results": results}
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
