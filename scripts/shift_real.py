"""Registration shift score on the real sensors: a model trained on cr_tactip, scored on held-out cr_tactip frames
and on franka_tactip_1 frames (a sensor it gets badly wrong), with the old score and the new one.

    tactile-train --arch simple_cnn --size 64 --data $REAL/cr_tactip --targets z,Rx,Ry --out /tmp/cr_cnn
    python scripts/shift_real.py --checkpoint /tmp/cr_cnn [--data $REAL]

The checkpoint's validation split (tactile-train's: split_indices(N, val_fraction, seed)) is cut in two halves:
the reference is rebuilt, as tactile-train now writes it, from the training frames and the first half; the second
half, never trained on nor used in the reference, is the held-out sample. Both scores use that same reference:
``mean-distance`` (the score before: mean frame distance / held-out median, bootstrap 99 % threshold) and
``mean-embedding`` (now: sqrt(n) x the distance of the sample's mean embedding, against held-out batches).
Samples are seeded random draws of n frames, as a registration would send. Also printed: the per-frame OOD levels
(tactile.trust) of the held-out cr frames and of 300 random franka frames.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True, help="a checkpoint folder trained on cr_tactip")
    ap.add_argument(
        "--data", default=os.environ.get("TACTILE_REAL_DATA", str(REPO.parent / "shared" / "data" / "tactip_real"))
    )
    ap.add_argument("--sizes", default="4,16,64")
    ap.add_argument("--samples", type=int, default=20, help="random samples per sensor and size")
    args = ap.parse_args()
    t0 = time.perf_counter()

    from tactile.dataset import load_processed_frames, read_sensor_folder, split_indices
    from tactile.predictor import Predictor

    ck = Path(args.checkpoint)
    p = Predictor.from_files(ck / "model.safetensors", ck / "manifest.json")
    names = list(p.target_names)
    training = p.meta.training or {}
    val_fraction, seed = float(training.get("val_fraction", 0.2)), int(training.get("seed", 0))
    root = Path(args.data)
    cr = read_sensor_folder(root / "cr_tactip", targets=names, size=p.params.size)
    fr = read_sensor_folder(root / "franka_tactip_1", targets=names, size=p.params.size)
    train_idx, val_idx = split_indices(len(cr), val_fraction, seed)
    ref_half, test_half = val_idx[::2], val_idx[1::2]
    x_train = load_processed_frames(cr, p.params, train_idx)
    x_ref = load_processed_frames(cr, p.params, ref_half)
    x_cr = load_processed_frames(cr, p.params, test_half)
    x_fr = load_processed_frames(fr, p.params)
    ref = p.build_reference(x_train, x_ref, seed=seed)
    new = Predictor(p.model, p.meta.model_copy(update={"reference": ref}))
    old = Predictor(
        p.model, p.meta.model_copy(update={"reference": {k: v for k, v in ref.items() if k != "mean_embedding_null"}})
    )

    def mae(x, folder, idx):
        pred = p.predict_processed(x)
        truth = folder.values[idx]
        return {n: round(float(np.nanmean(np.abs(pred[:, j] - truth[:, j]))), 3) for j, n in enumerate(names)}

    print(
        json.dumps(
            {
                "checkpoint": str(ck),
                "train_frames": len(x_train),
                "reference_heldout": len(x_ref),
                "cr_heldout_frames": len(x_cr),
                "franka_frames": len(x_fr),
            }
        )
    )
    print(json.dumps({"mae_cr_heldout": mae(x_cr, cr, test_half), "mae_franka": mae(x_fr, fr, np.arange(len(fr)))}))
    # Per frame (what every prediction carries): held-out cr frames vs 300 random franka frames.
    from tactile.trust import assess

    for sensor, x in (
        ("cr_tactip held-out", x_cr),
        ("franka_tactip_1", x_fr[np.sort(np.random.default_rng(0).choice(len(x_fr), 300, replace=False))]),
    ):
        out = new.serve_processed(x)
        trust = assess(new, x, out[:, : len(names)], out[:, len(names)])
        print(
            json.dumps(
                {
                    "per_frame": sensor,
                    "frames": len(x),
                    "levels": {
                        lv: sum(t.ood_level == lv for t in trust) for lv in ("in-distribution", "shifted", "far")
                    },
                    "out_of_range": sum(bool(t.out_of_range) for t in trust),
                }
            )
        )
    rng = np.random.default_rng(0)
    for n in [int(v) for v in args.sizes.split(",")]:
        for sensor, x in (("cr_tactip held-out", x_cr), ("franka_tactip_1", x_fr)):
            for label, pred in (("before (mean-distance)", old), ("after (mean-embedding)", new)):
                draws = [rng.choice(len(x), n, replace=False) for _ in range(args.samples)]
                res = [pred.shift_score(x[np.sort(i)]) for i in draws]
                scores = np.array([r["score"] for r in res])
                levels = {lv: sum(r["level"] == lv for r in res) for lv in ("in-distribution", "shifted", "far")}
                print(
                    json.dumps(
                        {
                            "n": n,
                            "sensor": sensor,
                            "score": label,
                            "median": round(float(np.median(scores)), 3),
                            "min": round(float(scores.min()), 3),
                            "max": round(float(scores.max()), 3),
                            "shifted_above": round(res[0]["details"]["thresholds"]["shifted"], 3),
                            "levels": levels,
                        }
                    )
                )
    print(json.dumps({"wall_s": round(time.perf_counter() - t0, 1)}))


if __name__ == "__main__":
    main()
