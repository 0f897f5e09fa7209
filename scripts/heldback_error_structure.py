"""How the held-back error of several builds of a model is made: per build, every ensemble (the builds' mean
prediction), and how far the builds' errors agree frame by frame.

Errors the builds share (correlated frame by frame) come from the frames or their labels, and no other build of the
network fixes them; errors they do not share are the builds' own variance, which an ensemble averages away. Every
build must use the same held-back split: the folder's ``sensor_split`` with ``--split-seed`` (what
``scripts/build_tactip_model.py --seed`` uses) and its test fraction.

    python scripts/heldback_error_structure.py service/tactip_model /tmp/tactip_128 /tmp/tactip_fc512 \
        [--data ../shared/data/tactip_real/cr_tactip] [--split-seed 0] [--test-fraction 0.2] [--val-fraction 0.1]
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="+", type=Path, help="checkpoint folders (model.safetensors + manifest.json)")
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "tactip_real" / "cr_tactip")
    ap.add_argument("--split-seed", type=int, default=0)
    ap.add_argument("--test-fraction", type=float, default=0.2)
    ap.add_argument("--val-fraction", type=float, default=0.1)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if len(args.models) < 2:
        ap.error("give at least two builds")

    import torch

    from tactile.checkpoint import load_model, read_manifest
    from tactile.dataset import load_processed_frames, read_sensor_folder
    from tactile.predictor import Predictor
    from training.experiments.splits import sensor_split

    torch.set_num_threads(args.threads)
    names = [str(m) for m in args.models]
    preds, truth, targets, test_files = {}, None, None, []
    for name, folder in zip(names, args.models):
        meta = read_manifest(folder)
        model = load_model((folder / "model.safetensors").read_bytes(), meta)
        data = read_sensor_folder(args.data, targets=meta.targets.names, size=meta.preprocess.size)
        split = sensor_split(len(data), data.sensor_id, args.split_seed, args.test_fraction, args.val_fraction)
        frames = load_processed_frames(data, data.preprocess.with_overrides(size=meta.preprocess.size), split.test)
        if targets is None:
            targets, truth = meta.targets.names, data.values[split.test]
            test_files = [data.frame_paths[i] for i in split.test]
        elif meta.targets.names != targets:
            ap.error(f"{folder} predicts {meta.targets.names}, the first build {targets}")
        preds[name] = Predictor(model, meta).predict_processed(frames)
        print(f"{name}: {meta.arch} at {meta.preprocess.size} px", flush=True)

    def mae(p):
        return np.abs(p - truth).mean(0)

    print(f"\n{len(truth)} held-back frames of {args.data.name}; MAE per target\n")
    print("| builds | " + " | ".join(targets) + " |")
    print("|---|" + "---|" * len(targets))
    for r in range(1, len(names) + 1):
        for combo in itertools.combinations(names, r):
            label = " + ".join(Path(c).name for c in combo) + ("" if r == 1 else f" (mean of {r})")
            print(f"| {label} | " + " | ".join(f"{v:.4f}" for v in mae(np.mean([preds[c] for c in combo], 0))) + " |")
    errors = np.stack([preds[n] - truth for n in names])  # (builds, frames, targets)
    print("\nFrame-by-frame correlation of the builds' errors (over every pair of builds):\n")
    print("| target | mean r | lowest r |")
    print("|---|---|---|")
    for t, name in enumerate(targets):
        r = np.corrcoef(errors[:, :, t])[np.triu_indices(len(names), 1)]
        print(f"| {name} | {r.mean():.3f} | {r.min():.3f} |")
    # Drift of the skin during collection would make the shared error follow the collection order (the frames'
    # numbers): compare the spread of its running mean over neighbours in that order with the order shuffled.
    k = 25
    numbers = np.array([int("".join(c for c in Path(f).stem if c.isdigit()) or 0) for f in test_files])
    shared = errors.mean(0)[np.argsort(numbers)]
    shuffled = np.random.default_rng(0).permutation(shared)
    print(f"\nThe builds' mean error, averaged over {k} neighbours in collection order (sd; the same shuffled):\n")
    for t, name in enumerate(targets):
        run = np.convolve(shared[:, t], np.ones(k) / k, mode="valid").std()
        ref = np.convolve(shuffled[:, t], np.ones(k) / k, mode="valid").std()
        print(f"- {name}: {run:.4f} ({ref:.4f} shuffled; the error itself {shared[:, t].std():.4f})")


if __name__ == "__main__":
    main()
