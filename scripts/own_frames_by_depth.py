"""What a sensor's own frames teach the generalist's network, and where its error lies by contact depth.

Trains ``simple_cnn_lite`` from scratch on a seeded 80 % of one Bristol-layout folder (the recipe of
``scripts/build_tactip_model.py``'s real fine-tune: 96 px, 2-px shifts, cosine, L1, blurmax) and prints the MAE of
the other 20 % per 1-mm band of depth. On franka_tactip_1 this is a reference for its calibrations, not a model to
serve: nothing is chosen on it, and its checkpoint is not kept.

    python scripts/own_frames_by_depth.py [--data ../shared/data/tactip_real/franka_tactip_1] [--epochs 40]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    from tactile.models.cnn import POOLS
    from tactile.targets import LOSSES

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "tactip_real" / "franka_tactip_1")
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--pool", choices=POOLS, default="blurmax")
    ap.add_argument("--loss", choices=LOSSES, default="l1")
    ap.add_argument("--val-fraction", type=float, default=0.2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    if not args.data.is_dir():
        ap.error(f"--data {args.data} is not a folder")

    from tactile.dataset import TactileDataset, merged_target_spec
    from tactile.predictor import Predictor
    from training.evaluate import evaluate
    from training.trainer import TrainConfig, fit, load_folders, make_parts

    folders = load_folders([args.data], targets=["z", "Rx", "Ry"], size=args.size)
    train_parts, val_parts = make_parts(folders, val_fraction=args.val_fraction, seed=args.seed)
    spec = merged_target_spec(folders)
    cfg = TrainConfig(
        arch="simple_cnn_lite",
        model={"image_size": args.size, "pool": args.pool},
        epochs=args.epochs,
        batch_size=32,
        lr=1e-3,
        lr_schedule="cosine",
        patience=args.epochs,
        max_shift=2,
        loss=args.loss,
        seed=args.seed,
        threads=args.threads,
    )
    t0 = time.monotonic()
    res = fit(cfg, train_parts, val_parts, spec, folders[0].preprocess)
    errors, mae = evaluate(Predictor(res.model, res.meta), TactileDataset(val_parts, spec, res.meta.preprocess))
    folder, idx = val_parts[0]
    print(
        f"\n{folder.sensor_id}: {len(train_parts[0][1])} frames trained, {len(idx)} held back, "
        f"{args.epochs} epochs in {time.monotonic() - t0:.0f} s (best epoch {res.best_epoch})\n"
    )
    print("| depth (mm) | frames | z (mm) | Rx (°) | Ry (°) |")
    print("|---|---|---|---|---|")
    z = folder.values[idx, list(folder.target_names).index("z")]
    for lo, hi in ((0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (5, 7)):
        m = (z >= lo) & (z < hi)
        if m.any():
            e = np.nanmean(errors[m], axis=0)
            print(f"| {lo}–{hi} | {m.sum()} | {e[0]:.3f} | {e[1]:.2f} | {e[2]:.2f} |")
    print(f"| all | {len(idx)} | {mae['z']:.3f} | {mae['Rx']:.2f} | {mae['Ry']:.2f} |")


if __name__ == "__main__":
    main()
