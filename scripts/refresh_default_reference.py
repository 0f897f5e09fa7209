"""Add the mean-embedding calibration (reference["mean_embedding_null"], tactile.predictor) to the shipped default
model's distribution-shift reference, without retraining: the simulated hand is regenerated (tactile-sim, seed 0:
the same bytes, checked against the manifest's sha256 provenance), split as tactile-train split it, and the
reference rebuilt; every field it had must come out the same, then the new one is added.

    python scripts/refresh_default_reference.py [--data DIR]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--data", help="an existing tactile-sim --seed 0 hand (default: generate one in a temporary folder)"
    )
    args = ap.parse_args()

    import numpy as np

    from tactile.dataset import folder_fingerprint, load_processed_frames, read_sensor_folder, split_indices
    from tactile.predictor import Predictor
    from tactile.sim.generate import generate

    folder = REPO / "service" / "default_model"
    manifest = json.loads((folder / "manifest.json").read_text())
    ck = manifest["checkpoint"]
    p = Predictor.from_files(folder / "model.safetensors", manifest)
    data = Path(args.data) if args.data else Path(tempfile.mkdtemp()) / "sim_hand"
    provenance = ck["provenance"]["data"]
    per_sensor = max(d["frames"] for d in provenance)
    if not (data / "sim_tip_4").is_dir():
        generate(data, n_sensors=5, per_sensor=per_sensor, seed=0, progress=False)
    train, held = [], []
    for d in provenance:
        f = read_sensor_folder(data / d["sensor_id"], targets=p.target_names, size=p.params.size, limit=d["frames"])
        if folder_fingerprint(f.root) != d["sha256"]:
            raise SystemExit(f"{f.root} is not the data the default model was trained on (sha256 differs)")
        tr, va = split_indices(len(f), ck["training"]["val_fraction"], ck["training"]["seed"])
        train.append(load_processed_frames(f, p.params, tr))
        held.append(load_processed_frames(f, p.params, va))
    ref = p.build_reference(
        np.concatenate(train),
        np.concatenate(held),
        max_frames=ck["reference"]["train_frames"],
        seed=ck["training"]["seed"],
    )
    old = ck["reference"]
    for k, v in old.items():
        if k in ("white_fraction", "residual_variance", "variances"):
            assert np.allclose(
                np.asarray(ref[k] if k != "white_fraction" else list(ref[k].values())),
                np.asarray(v if k != "white_fraction" else list(v.values())),
                rtol=1e-4,
            ), k
        elif k in ("mean", "std", "components", "heldout_distances"):
            assert np.allclose(np.asarray(ref[k]), np.asarray(v), rtol=1e-3, atol=1e-5), k
        else:
            assert ref[k] == v, (k, ref[k], v)
    ck["reference"] = {**old, "mean_embedding_null": ref["mean_embedding_null"]}
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    print(json.dumps({"mean_embedding_null": ref["mean_embedding_null"]}))


if __name__ == "__main__":
    main()
