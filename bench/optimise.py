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
    "fp32-channels-last-1thread": dict(precision="fp32", channels_last=True, threads=1),
    "bf16-weights-compile": dict(precision="bf16-weights", compile=True),
    "fp32-compile": dict(precision="fp32", compile=True),
    "int8-dynamic": dict(precision="fp32", int8=True),
    "bf16-weights-skip-corners": dict(precision="bf16-weights", skip_corners=True),
    "bf16-weights-skip-corners-1thread": dict(precision="bf16-weights", skip_corners=True, threads=1),
    "openvino-bf16": dict(precision="fp32", openvino="bf16"),
    "openvino-fp32": dict(precision="fp32", openvino="f32"),
}
CNN_ONLY = {"bf16-weights-channels-last", "fp32-channels-last", "fp32-channels-last-1thread"}
VIT_ONLY = {"fp32-eager-attn", "bf16-weights-skip-corners", "bf16-weights-skip-corners-1thread"}


def build_predictor(folder: Path, spec: dict):
    import torch

    from tactile.checkpoint import load_model, read_manifest
    from tactile.predictor import Predictor

    meta = read_manifest(folder / "manifest.json")
    model = load_model(folder / "model.safetensors", meta).eval()
    if spec.get("attn"):
        enc = getattr(model.encoder, "model", model.encoder)
        enc.set_attn_implementation(spec["attn"])
    if spec.get("skip_corners"):
        model = SkipCorners(model, meta.preprocess)
    if spec.get("int8"):
        # Dynamic int8 quantisation of every Linear (weights int8, activations quantised per batch).
        model = torch.ao.quantization.quantize_dynamic(model, {torch.nn.Linear}, dtype=torch.qint8)
    if spec.get("openvino"):
        return OpenVINOPredictor(model, meta, spec["openvino"])
    return Predictor(
        model,
        meta,
        precision=spec["precision"],
        channels_last=spec.get("channels_last", False),
        compile=spec.get("compile", False),
    )


class OpenVINOPredictor:
    """The model converted to OpenVINO (``openvino.convert_model`` from the torch module, dynamic batch) and compiled
    for the CPU at ``bf16`` or ``f32`` inference precision; the same preprocessing and denormalisation as the
    Predictor. Only here, for measurement: it is not a serving path."""

    def __init__(self, model, meta, precision: str):
        import openvino as ov
        import torch

        from tactile.predictor import Predictor

        self._pred = Predictor(model, meta)  # preprocessing, target spec and embeddings
        self.model = model
        s = meta.preprocess.size
        ov_model = ov.convert_model(model, example_input=torch.zeros(1, 1, s, s), input=[(-1, 1, s, s)])
        self._compiled = ov.Core().compile_model(
            ov_model, "CPU", {"INFERENCE_PRECISION_HINT": precision, "PERFORMANCE_HINT": "LATENCY"}
        )
        self._request = self._compiled.create_infer_request()

    def predict_processed(self, images):
        x = np.ascontiguousarray(np.asarray(images, np.float32)[:, None] / 255.0)
        out = self._request.infer({0: x})[0]
        return self._pred.spec.denormalise(np.asarray(out, np.float32))


class SkipCorners:
    """A TacViT that drops the patch tokens lying wholly outside the circle mask (always black) before the encoder.

    Attention then runs over fewer tokens; the CLS token and the kept patches keep their position embeddings. This
    changes the function the model computes (the black patches no longer take part in attention), so it is only
    usable with an accuracy figure from a trained model.
    """

    def __new__(cls, model, params):
        import torch
        from torch import nn

        cfg = model.config
        size, patch = cfg["image_size"], cfg["patch_size"]
        radius = (
            size / 2
            if params.circle_mask_radius is None
            else params.circle_mask_radius * size / ((params.bbox[2] - params.bbox[0]) if params.bbox else size)
        )
        c = (size - 1) / 2.0
        keep = [0]
        g = size // patch
        for i in range(g):
            for j in range(g):
                # Nearest point of the patch to the centre: a patch is dropped only if all its pixels are masked.
                y = min(max(c, i * patch), (i + 1) * patch - 1)
                x = min(max(c, j * patch), (j + 1) * patch - 1)
                if (y - c) ** 2 + (x - c) ** 2 <= radius**2:
                    keep.append(1 + i * g + j)

        class _Skip(nn.Module):
            def __init__(self):
                super().__init__()
                self.inner = model
                self.num_targets = model.num_targets
                self.config = model.config
                self.register_buffer("keep", torch.tensor(keep), persistent=False)
                self.kept_tokens, self.all_tokens = len(keep), 1 + g * g

            def features(self, x):
                m = self.inner
                ch = m.config["num_channels"]
                if x.shape[1] != ch:
                    x = x.expand(-1, ch, -1, -1)
                x = (x - m.pixel_mean.to(x.dtype)) / m.pixel_std.to(x.dtype)
                vit = getattr(m.encoder, "model", m.encoder)
                h = vit.embeddings(pixel_values=x).index_select(1, self.keep)
                for layer in vit.layers:  # transformers 5: ViTModel.layers (older: encoder.layer)
                    h = layer(h)
                    h = h[0] if isinstance(h, tuple) else h
                return vit.layernorm(h)[:, 0]

            def forward(self, x):
                return self.inner.head(self.features(x))

        return _Skip().eval()


def held_back_predictions(pred, val) -> np.ndarray:
    return np.concatenate([pred.predict_processed(val.images[i : i + 64]) for i in range(0, len(val.images), 64)])


def held_back_mae(pred, val) -> dict[str, float]:
    """Per-target MAE in units on the held-back frames (labelled frames only), through ``predict_processed``."""
    out = held_back_predictions(pred, val)
    err = np.abs(out - val.values)
    return {n: float(np.nanmean(err[:, j])) for j, n in enumerate(val.spec.names) if np.isfinite(err[:, j]).any()}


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
    return {
        "batch": batch,
        "calls": calls,
        "frames_per_s": round(calls * batch / wall, 2),
        "p50_ms_per_call": round(float(np.median(per_call)) * 1000, 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--arch", help="build an untrained checkpoint of this architecture (e.g. tacvit_b16_224, simple_cnn)"
    )
    ap.add_argument("--size", type=int, help="input size of the built checkpoint (default: the architecture's)")
    ap.add_argument("--checkpoint", help="a checkpoint folder (model.safetensors + manifest.json)")
    ap.add_argument("--data", help="the sensor folder it was trained on: MAE of each variant on its held-back split")
    ap.add_argument("--val-fraction", type=float, default=0.2)
    ap.add_argument(
        "--frames",
        metavar="A:B",
        help="held-back frames by index instead of the seeded split, e.g. 500:1100 "
        "for a model the experiments trained on the first 500 frames (it never saw these)",
    )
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
    is_cnn = meta.arch.startswith("simple_cnn")
    names = (
        args.variants.split(",")
        if args.variants
        else [v for v in VARIANTS if not (v in CNN_ONLY and not is_cnn) and not (v in VIT_ONLY and is_cnn)]
    )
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
        if args.frames:
            a, b = (int(x) for x in args.frames.split(":"))
            if not 0 <= a < b <= len(sf):
                raise SystemExit(f"--frames {args.frames}: {args.data} has {len(sf)} frames")
            va = np.arange(a, b)
        else:
            _, va = split_indices(len(sf), args.val_fraction, args.seed)
        val = TactileDataset([(sf, va)], meta.targets, meta.preprocess.with_overrides(size=meta.preprocess.size))
        images = val.images
    else:
        raw, _ = bench_frames(16)  # random weights: output drift on a few frames is enough
        images = np.stack([base.preprocess(decode_frame(f)) for f in raw])
    ref = base.predict_processed(images[:256])
    fp32_mae = None
    if val is not None:
        fp32_mae = held_back_mae(base, val)
        fp32_pred = held_back_predictions(base, val)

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
        row = {
            "variant": name,
            "ready_s": ready_s,
            **({"tokens": [pred.model.kept_tokens, pred.model.all_tokens]} if spec.get("skip_corners") else {}),
            "threads": torch.get_num_threads(),
            "loadavg": facts["loadavg"],
            "max_abs_delta_normalised": None,
        }
        # Output drift relative to fp32, in each target's normalised [-1, 1]-ish units.
        span = np.asarray([meta.targets.ranges[n][1] - meta.targets.ranges[n][0] for n in meta.targets.names])
        row["max_abs_delta_normalised"] = float(np.max(np.abs(out - ref) / span))
        if val is not None:
            mae = held_back_mae(pred, val)
            row["mae"] = mae
            row["mae_delta_pct_of_fp32"] = {k: round(100.0 * (mae[k] - fp32_mae[k]) / fp32_mae[k], 3) for k in mae}
            row["worst_abs_mae_delta_pct"] = max(abs(v) for v in row["mae_delta_pct_of_fp32"].values())
            # The bound: how far the variant's predictions move, as a fraction of the fp32 model's MAE.
            moved = np.abs(held_back_predictions(pred, val) - fp32_pred)
            row["pred_change_pct_of_fp32_mae"] = {
                n: round(100.0 * float(np.mean(moved[:, j])) / fp32_mae[n], 3)
                for j, n in enumerate(val.spec.names)
                if n in fp32_mae
            }
            row["worst_pred_change_pct"] = max(row["pred_change_pct_of_fp32_mae"].values())
        for b in batches:
            row[f"b{b}"] = time_variant(pred, images, b, seconds, max_calls=2000)
        row["loadavg_end"] = [round(x, 2) for x in __import__("os").getloadavg()]
        results.append(row)
        del pred
    torch.set_num_threads(default_threads)

    base_row = next((r for r in results if r["variant"] == "fp32" and "error" not in r), None)
    print(
        f"\n{meta.arch} ({meta.preprocess.size} px), machine: {facts['cpu_model']}, {facts['cpus']} CPUs, "
        f"torch {facts['torch']}, load average at start {facts['loadavg']}"
    )
    hdr = (
        ["variant", "ready s"]
        + [f"b{b} fr/s" for b in batches]
        + [f"b{b} x fp32" for b in batches]
        + ["max |d| norm", "MAE d % fp32", "pred moved % fp32 MAE"]
    )
    print(" | ".join(hdr))
    for r in results:
        if "error" in r:
            print(f"{r['variant']} | error: {r['error']}")
            continue
        cells = [r["variant"], str(r["ready_s"])]
        cells += [str(r[f"b{b}"]["frames_per_s"]) for b in batches]
        cells += [
            f"{r[f'b{b}']['frames_per_s'] / base_row[f'b{b}']['frames_per_s']:.2f}" if base_row else "-"
            for b in batches
        ]
        cells += [
            f"{r['max_abs_delta_normalised']:.2e}",
            str(r.get("worst_abs_mae_delta_pct", "-")),
            str(r.get("worst_pred_change_pct", "-")),
        ]
        print(" | ".join(cells))
    out = {
        "machine": facts,
        "arch": meta.arch,
        "size": meta.preprocess.size,
        "checkpoint": str(folder),
        "data": args.data,
        "frames": args.frames,
        "fp32_mae": fp32_mae,
        "held_back_frames": None if val is None else len(val),
        "results": results,
    }
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
