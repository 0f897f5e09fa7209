"""Rebuild ``service/tactip_model/``: the real-TacTip generalist an empty store is seeded with, as model ``tactip``.

What it is trained on, and why:
- labelled frames of 5000 random simulated fingertips (``training.sim_pretrain``: spread 1.5, 20 frames each, 10
  epochs), as the start: it has seen fingertips that differ in lens, lighting and pin layout rather than one
  sensor's look. Over two builds of each (splits 0 and 1), franka_tactip_1's mean calibrated tilt at 100 frames
  fell from 1.144 deg (100 fingertips) to 1.099 (500), 1.048 (2000) and 1.033 (5000), and 5000 against 500 took
  5 % off its score and 4 % off its depth (2026-12-24, results/calibration/README.md); ``--sim-pretrain-fingertips
  500`` is the build shipped until then. Ten pretraining epochs rather than five took another 7 % off that tilt
  over two builds and franka seeds 0-3 (1.054 -> 0.979 deg, depth level; 2026-12-25); ``--sim-pretrain-epochs 5``
  is the build shipped until then. The pretraining is most of the build's time (50 min with ``--threads 2``: 20
  drawing and rendering 100,000 frames, 30 training), so ``--sim-pretrain-dir`` keeps it for a build on the other
  split;
- then real ``cr_tactip`` frames (the train part of a seeded train / val / test split of its folder; val stops
  early, test is held back and only measured), so the model works on a real TacTip as it comes. On 2026-12-22 this
  start beat mixing 40 x 25 simulated frames into the real training set (the build until then) by 42-44 % on tilt and
  18 % on depth on the held-back cr_tactip frames (docs/training.md); ``--sim-fingertips 40 --no-sim-pretrain`` is
  that earlier recipe;
- for 120 epochs (cosine): the held-back tilt error kept falling with the length of the fine-tune, 0.32 / 0.31 deg
  at 20 epochs, 0.29 / 0.28 at 30, 0.25 / 0.24 at 50, 0.21 / 0.22 at 80 and 0.20 / 0.19 at 120 (2026-12-22,
  docs/training.md), at no cost to serving; 38 min (MSE, max-pool) and 54 min (L1, blurmax) on one core of the
  slower 2-core box;
- an L1 loss on the real frames and anti-aliased down-sampling (``pool="blurmax"``): each took 12-15 % off the
  held-back tilt error, together 26-28 % (z 0.065 mm, Rx 0.150, Ry 0.140 deg against 0.066 / 0.204 / 0.194 for
  the MSE max-pool build, 2026-12-24), and as a calibration parent on franka_tactip_1 at 100 frames it scored
  9-11 % better where the calibration could afford its refit (docs/training.md); ``--loss mse --pool max`` is the
  build shipped until then;
- an equal weight on every target: weighting depth 3x (or depth alone) made the held-back depth worse, and
  weighting it 1/3 took 12-17 % off the tilt for 2-3 % more depth (2026-12-25, results/tactip_depth_2026-12-25);
  the depth error falls only with more frames of the sensor (z ~ N^-0.10 to N^-0.11 over 540-2160 frames);
- never ``franka_tactip_1``: that sensor is the new fingertip of every evaluation here. Its frames are read only
  to record, in the manifest, how the generalist does on it zero-shot (nothing is chosen on that figure).

``simple_cnn_lite`` at 96 px: small enough to commit (< 1 MB) and to serve a 5 x 60 Hz hand on two cores, with a
pin ~5 px wide (at 64 px, 3.5 px). The manifest records the data (paths, hashes, frame counts, split seed), the
settings, the sim pretraining, the held-back test MAE on cr_tactip and the zero-shot MAE on franka_tactip_1.

    python scripts/build_tactip_model.py [--real-data ../shared/data/tactip_real] [--epochs 120]
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "service" / "tactip_model"
NEW_FINGERTIP = "franka_tactip_1"
TRAIN_SENSOR = "cr_tactip"


def main() -> None:
    from tactile.models.cnn import POOLS
    from tactile.targets import LOSSES

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--real-data", type=Path, default=ROOT.parent / "shared" / "data" / "tactip_real")
    ap.add_argument(
        "--sim-fingertips",
        type=int,
        default=0,
        help="random simulated fingertips mixed into the real frames (0 = none)",
    )
    ap.add_argument("--sim-frames", type=int, default=25, help="labelled frames per simulated fingertip (default 25)")
    ap.add_argument(
        "--sim-pretrain",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="first train on --sim-pretrain-fingertips random simulated fingertips x 20 frames "
        "(training.sim_pretrain), then start from it",
    )
    ap.add_argument(
        "--sim-pretrain-fingertips",
        type=int,
        default=5000,
        help="random fingertips of the sim pretraining (default 5000; 500 and 100 are the builds shipped before)",
    )
    ap.add_argument(
        "--sim-pretrain-epochs",
        type=int,
        default=10,
        help="epochs of the sim pretraining over its fingertips' frames (default 10; 5 is the build shipped before)",
    )
    ap.add_argument(
        "--sim-pretrain-dir",
        type=Path,
        default=None,
        help="keep the sim pretraining checkpoint here and reuse it when its settings match (a build on another "
        "split then skips drawing and training the fingertips again); one with other settings is trained again in "
        "its place; default: a temporary folder",
    )
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--epochs", type=int, default=120)
    ap.add_argument("--arch", default="simple_cnn_lite")
    ap.add_argument("--filters", type=int, default=None, help="conv filters (default: the architecture's)")
    ap.add_argument("--fc-units", type=int, default=None, help="fully connected width (default: the architecture's)")
    ap.add_argument(
        "--pool",
        choices=POOLS,
        default="blurmax",
        help="down-sampling: blurmax (anti-aliased, Zhang 2019; the default) or max-pool",
    )
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--max-shift", type=int, default=2, help="random translation augmentation in pixels (0 = off)")
    ap.add_argument(
        "--max-rotate",
        type=float,
        default=0.0,
        help="random turns of the skin up to this many degrees, tilt labels turned with it (0 = off)",
    )
    ap.add_argument("--loss", choices=LOSSES, default="l1", help="loss of the real fine-tune (default l1)")
    ap.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--test-fraction", type=float, default=0.2)
    ap.add_argument("--val-fraction", type=float, default=0.1)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()

    from tactile.checkpoint import save_checkpoint
    from tactile.dataset import TactileDataset, merged_target_spec, read_sensor_folder
    from tactile.predictor import Predictor
    from tactile.sim.generate import generate
    from training.evaluate import evaluate
    from training.experiments.splits import sensor_split
    from training.trainer import TrainConfig, fit

    real = args.real_data / TRAIN_SENSOR
    if not (real / "targets_images.csv").is_file():
        raise SystemExit(f"{real}: no cr_tactip folder (targets_images.csv); pass --real-data")
    t0 = time.time()
    work = Path(tempfile.mkdtemp(prefix="tactip_build_"))
    try:
        sim_root = work / "sim"
        sim_dirs = []
        if args.sim_fingertips > 0:  # 0: real frames only, to measure what the simulated fingertips add
            generate(
                sim_root,
                n_sensors=args.sim_fingertips,
                per_sensor=args.sim_frames,
                seed=args.seed + 7,
                spread=1.5,
                prefix="rand_tip",
                overwrite=True,
                progress=True,
            )
            sim_dirs = sorted(p for p in sim_root.iterdir() if (p / "targets_images.csv").is_file())
        cr = read_sensor_folder(real, size=args.size)
        sims = [read_sensor_folder(d, size=args.size) for d in sim_dirs]
        split = sensor_split(len(cr), cr.sensor_id, args.seed, args.test_fraction, args.val_fraction)
        spec = merged_target_spec([cr, *sims])
        train_parts = [(cr, split.train)] + [(f, np.arange(len(f))) for f in sims]
        val_parts = [(cr, split.val)]
        model = {"image_size": args.size}
        if args.filters:
            model["filters"] = args.filters
        if args.fc_units:
            model["fc_units"] = args.fc_units
        if args.pool != "max":
            model["pool"] = args.pool
        init = None
        if args.sim_pretrain:
            from training.sim_pretrain import SimPretrainConfig, sim_pretrain

            init = str(
                sim_pretrain(
                    args.sim_pretrain_dir or work / "sim_pretrained",
                    SimPretrainConfig(
                        arch=args.arch,
                        model=model,
                        size=args.size,
                        fingertips=args.sim_pretrain_fingertips,
                        epochs=args.sim_pretrain_epochs,
                        threads=args.threads,
                    ),
                )
            )
        cfg = TrainConfig(
            arch=args.arch,
            model=model,
            init_checkpoint=init,
            epochs=args.epochs,
            batch_size=args.batch_size,
            precision=args.precision,
            lr=1e-3,
            lr_schedule="cosine",
            patience=args.epochs,
            max_shift=args.max_shift,
            max_rotate_deg=args.max_rotate,
            loss=args.loss,
            seed=args.seed,
            val_fraction=args.val_fraction,
            threads=args.threads,
        )
        params = cr.preprocess.with_overrides(size=args.size)
        result = fit(cfg, train_parts, val_parts, spec, params)
        predictor = Predictor(result.model, result.meta)

        test = evaluate(predictor, TactileDataset([(cr, split.test)], spec, params)).mae
        zero_shot = None
        franka_dir = args.real_data / NEW_FINGERTIP
        if (franka_dir / "targets_images.csv").is_file():
            fr = read_sensor_folder(franka_dir, size=args.size)
            ds = TactileDataset([(fr, np.arange(len(fr)))], spec, fr.preprocess.with_overrides(size=args.size))
            zero_shot = {
                "sensor": NEW_FINGERTIP,
                "frames": len(fr),
                "mae": evaluate(predictor, ds).mae,
                "note": "never trained on; recorded only, nothing was chosen on it",
            }
        metrics = {
            **result.meta.metrics,
            "test_mae": test,
            "test": {
                "sensor": TRAIN_SENSOR,
                "frames": int(len(split.test)),
                "split_seed": args.seed,
                "test_fraction": args.test_fraction,
                "val_fraction": args.val_fraction,
            },
            "zero_shot": zero_shot,
        }
        provenance = {
            **result.meta.provenance,
            "built_by": "scripts/build_tactip_model.py",
            "excluded": [NEW_FINGERTIP],
        }
        if args.sim_fingertips:  # simulated fingertips mixed into the real frames (none by default)
            provenance["sim"] = {
                "fingertips": args.sim_fingertips,
                "frames_per_fingertip": args.sim_frames,
                "seed": args.seed + 7,
                "spread": 1.5,
                "prefix": "rand_tip",
            }
        if init:  # the start it fine-tuned from (its folder is temporary): what it was trained on, and how long
            provenance["sim_pretrain"] = json.loads((Path(init) / "sim_pretrain.json").read_text())
        # Temp sim folders are gone after the build; say what they were instead of where.
        for rec in provenance.get("data", []):
            if rec.get("sensor_id", "").startswith("rand_tip"):
                rec["path"] = (
                    f"tactile-sim generate --prefix rand_tip --seed {args.seed + 7} --spread 1.5 ({rec['sensor_id']})"
                )
        meta = result.meta.model_copy(update={"metrics": metrics, "provenance": provenance})
        staged = work / "ckpt"
        save_checkpoint(result.model, meta, staged)
        sensors = [
            {
                "id": TRAIN_SENSOR,
                "model": "tactip:production",
                "notes": "the real midi TacTip on the CR arm (dexterousrobot tactile_data_shear); processed frames",
            }
        ]
        (staged / "sensors.json").write_text(json.dumps(sensors, indent=2) + "\n")
        new = args.out.with_name(args.out.name + ".new")
        shutil.rmtree(new, ignore_errors=True)
        new.mkdir(parents=True)
        for name in ("model.safetensors", "manifest.json", "sensors.json"):
            shutil.copy2(staged / name, new / name)
        shutil.rmtree(args.out, ignore_errors=True)
        new.rename(args.out)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(
        json.dumps(
            {
                "test_mae": test,
                "zero_shot": zero_shot and zero_shot["mae"],
                "wall_s": round(time.time() - t0, 1),
                "best_epoch": result.best_epoch,
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
