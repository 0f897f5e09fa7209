"""Test-time shifted views of a model on a held-back split, and whether its tilt error follows the applied shear.

Averaging a model's predictions over copies of each frame shifted by a few pixels (zero filled at the edge, as
the circle mask is) trades serving cost for less of the error a 1-px change of where the pins fall makes. The
table gives the MAE per target for the frame alone, a cross of 5 views (0 and +-PX along each axis) and a 3 x 3
grid of 9 views (-PX, 0, +PX along each), so the gain can be weighed against 5x and 9x the work per frame.

The second table asks whether frames slid further before they were taken (the folder's ``shear_x``, ``shear_y``,
mm) are the ones whose tilt the model gets wrong: the frame-by-frame correlation of |tilt error| with |shear|,
and the tilt MAE per quartile of |shear|. The split is the folder's ``sensor_split`` with ``--split-seed`` (what
``scripts/build_tactip_model.py --seed`` uses).

    python scripts/test_time_shifts.py service/tactip_model [--data ../shared/data/tactip_real/cr_tactip] [--px 2]
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", type=Path, help="checkpoint folder (model.safetensors + manifest.json)")
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "tactip_real" / "cr_tactip")
    ap.add_argument("--px", type=int, default=2, help="the views' shift in pixels at the model's input size")
    ap.add_argument("--split-seed", type=int, default=0)
    ap.add_argument("--test-fraction", type=float, default=0.2)
    ap.add_argument("--val-fraction", type=float, default=0.1)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if args.px < 1:
        ap.error("--px must be at least 1")

    import torch

    from tactile.checkpoint import load_model, read_manifest
    from tactile.dataset import find_targets_csv, load_processed_frames, read_sensor_folder
    from tactile.predictor import Predictor
    from training.evaluate import predict_each_view, view_shifts
    from training.experiments.splits import sensor_split

    torch.set_num_threads(args.threads)
    meta = read_manifest(args.model)
    model = load_model((args.model / "model.safetensors").read_bytes(), meta)
    predictor = Predictor(model, meta)
    data = read_sensor_folder(args.data, targets=meta.targets.names, size=meta.preprocess.size)
    split = sensor_split(len(data), data.sensor_id, args.split_seed, args.test_fraction, args.val_fraction)
    frames = load_processed_frames(data, data.preprocess.with_overrides(size=meta.preprocess.size), split.test)
    truth, names = data.values[split.test], meta.targets.names

    p = args.px
    view_sets = {
        "the frame alone": view_shifts(1, p),
        f"5 views (a cross, {p} px)": view_shifts(5, p),
        f"9 views (a 3 x 3 grid, {p} px)": view_shifts(9, p),
    }
    grid = view_shifts(9, p)  # holds every other set's shifts: each view is predicted once
    views = dict(zip(grid, predict_each_view(predictor, frames, grid)))
    print(
        f"{args.model}: {meta.arch} at {meta.preprocess.size} px; {len(truth)} held-back frames of {args.data.name}\n"
    )
    print("| views | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for label, shifts in view_sets.items():
        mae = np.abs(np.mean([views[v] for v in shifts], 0) - truth).mean(0)
        print(f"| {label} | " + " | ".join(f"{m:.4f}" for m in mae) + " |")

    tilts = [i for i, n in enumerate(names) if n in ("Rx", "Ry")]
    if not tilts:
        return
    with open(find_targets_csv(args.data), newline="") as f:
        rows = {r["sensor_image"]: r for r in csv.DictReader(f)}
    if "shear_x" not in next(iter(rows.values())):
        print("\nno shear_x / shear_y columns: no shear table")
        return
    files = [Path(data.frame_paths[i]).name for i in split.test]
    shear = np.array([np.hypot(float(rows[f]["shear_x"]), float(rows[f]["shear_y"])) for f in files])
    err = np.abs(views[(0, 0)] - truth)
    edges = np.quantile(shear, [0, 0.25, 0.5, 0.75, 1])
    quart = np.clip(np.searchsorted(edges, shear, side="right") - 1, 0, 3)
    print("\nThe frame alone: does the tilt error follow the shear slid before the frame (|shear|, mm)?\n")
    print(
        "| target | r(abs error, abs shear) | "
        + " | ".join(f"MAE, shear {edges[q]:.1f}-{edges[q + 1]:.1f}" for q in range(4))
        + " |"
    )
    print("|---|---|" + "---|" * 4)
    for t in tilts:
        r = np.corrcoef(err[:, t], shear)[0, 1]
        print(f"| {names[t]} | {r:.3f} | " + " | ".join(f"{err[quart == q, t].mean():.4f}" for q in range(4)) + " |")


if __name__ == "__main__":
    main()
