"""The paper's protocols as run units, and running one unit.

A *run unit* trains one model and evaluates it on one or more test fingertips. Its id names what it is
(``sim/Tr4-TeU/tacvit/heldout=sim_tip_2``), and it writes ``runs/<id>/`` atomically when done:
``metrics.json`` (MAE per target per test fingertip, in units), ``errors.npz`` (per-frame predictions,
truths and absolute errors) and ``predictions.csv``. A folder with ``metrics.json`` is a finished run,
so an interrupted study resumes where it stopped.

- sim Tr1-Te1: one unit per fingertip, trained on its train split, tested on its test split;
- sim Tr5-Te1: one unit trained on all five train splits, tested on each fingertip's test split;
- sim Tr4-TeU: one unit per held-out fingertip, trained on the other four, tested on the unseen one's
  test split (the same frames as its Tr1-Te1 test);
- real: one unit per real sensor, trained on its train split, tested on its own test split
  (``real Tr1-Te1``) and on the other sensor's test split (``real Tr1-TeU``, the unseen real sensor).
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from training.experiments.profiles import (
    REAL_CROSS,
    REAL_OWN,
    TR1_TE1,
    TR4_TEU,
    TR5_TE1,
    Family,
    Profile,
)
from training.experiments.splits import SensorSplit, sensor_split


@dataclass(frozen=True)
class Evaluation:
    protocol: str
    test_sensor: str


@dataclass(frozen=True)
class RunUnit:
    id: str
    domain: str  # "sim" or "real"
    family: str
    train_sensors: tuple[str, ...]
    evaluations: tuple[Evaluation, ...]

    @property
    def protocols(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(e.protocol for e in self.evaluations))

    def dir(self, out: Path) -> Path:
        return Path(out) / "runs" / self.id

    def done(self, out: Path) -> bool:
        return (self.dir(out) / "metrics.json").is_file()


def plan_units(profile: Profile, sim_sensors: Sequence[str], real_sensors: Sequence[str]) -> list[RunUnit]:
    """Every run unit of the study, in the order they run: the unseen-fingertip and unseen-sensor runs (the
    questions the study asks) first for every family, then Tr5-Te1 and Tr1-Te1, so a study cut short still
    answers them."""
    sim_sensors, real_sensors = list(sim_sensors), list(real_sensors)
    tr4, real, tr5, tr1 = [], [], [], []
    for fam in profile.families:
        want = set(fam.protocols)
        if len(sim_sensors) >= 2 and TR4_TEU in want:
            for s in sim_sensors:
                rest = tuple(x for x in sim_sensors if x != s)
                tr4.append(
                    RunUnit(f"sim/{TR4_TEU}/{fam.key}/heldout={s}", "sim", fam.key, rest, (Evaluation(TR4_TEU, s),))
                )
        if real_sensors and want & {REAL_OWN, REAL_CROSS}:
            for s in real_sensors:
                evals = []
                if REAL_OWN in want:
                    evals.append(Evaluation(REAL_OWN, s))
                if REAL_CROSS in want:
                    evals += [Evaluation(REAL_CROSS, o) for o in real_sensors if o != s]
                if evals:
                    real.append(RunUnit(f"real/Tr1/{fam.key}/train={s}", "real", fam.key, (s,), tuple(evals)))
        if sim_sensors and TR5_TE1 in want:
            tr5.append(
                RunUnit(
                    f"sim/{TR5_TE1}/{fam.key}/all",
                    "sim",
                    fam.key,
                    tuple(sim_sensors),
                    tuple(Evaluation(TR5_TE1, s) for s in sim_sensors),
                )
            )
        if sim_sensors and TR1_TE1 in want:
            for s in sim_sensors:
                tr1.append(
                    RunUnit(f"sim/{TR1_TE1}/{fam.key}/sensor={s}", "sim", fam.key, (s,), (Evaluation(TR1_TE1, s),))
                )
    return tr4 + real + tr5 + tr1


def filter_units(units: Sequence[RunUnit], pattern: str | None) -> list[RunUnit]:
    """``--only``: shell-style patterns (comma-separated) on the run id, or plain substrings."""
    if not pattern:
        return list(units)
    from fnmatch import fnmatch

    pats = [p.strip() for p in pattern.split(",") if p.strip()]
    return [u for u in units if any(fnmatch(u.id, p) or p in u.id for p in pats)]


@dataclass
class StudyData:
    """The sensor folders of a study, read once, with their splits."""

    folders: dict  # sensor id -> SensorFolder
    splits: dict[str, SensorSplit]
    domain: dict[str, str]  # sensor id -> "sim" | "real"


def load_study_data(profile: Profile, sim_dirs: Sequence[Path], real_dirs: Sequence[Path]) -> StudyData:
    from tactile.dataset import read_sensor_folder

    folders, splits, domain = {}, {}, {}
    for kind, dirs, limit in (("sim", sim_dirs, None), ("real", real_dirs, profile.real.limit)):
        for d in dirs:
            f = read_sensor_folder(d, size=profile.size, limit=limit)
            if f.sensor_id in folders:
                raise ValueError(
                    f"two sensor folders share the id {f.sensor_id!r}: {folders[f.sensor_id].root} and {d}"
                )
            folders[f.sensor_id] = f
            splits[f.sensor_id] = sensor_split(
                len(f), f.sensor_id, profile.seed, profile.splits.test_fraction, profile.splits.val_fraction
            )
            domain[f.sensor_id] = kind
    return StudyData(folders, splits, domain)


def resolve_device(name: str) -> str:
    if name != "auto":
        return name
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def predict_units(
    model, folder, indices, spec, size: int, device: str, batch_size: int = 256
) -> tuple[np.ndarray, np.ndarray]:
    """(predictions, truths) in physical units for a fingertip's frames; truths NaN where unlabelled."""
    import torch

    from tactile.dataset import TactileDataset
    from tactile.preprocess import PreprocessParams

    ds = TactileDataset([(folder, indices)], spec, PreprocessParams(size=size))
    model.eval()
    model.to(device)  # the trainer returns models on the CPU
    preds = []
    with torch.no_grad():
        for i in range(0, len(ds), batch_size):
            x = torch.from_numpy(ds.images[i : i + batch_size]).to(device, torch.float32).div_(255.0).unsqueeze(1)
            preds.append(model(x).float().cpu().numpy())
    model.to("cpu")
    pred = spec.denormalise(np.concatenate(preds)) if preds else np.empty((0, len(spec.names)), np.float32)
    return pred.astype(np.float32), ds.values.astype(np.float32)


def mae_per_target(pred: np.ndarray, true: np.ndarray, names: Sequence[str]) -> dict[str, float | None]:
    err = np.abs(pred - true)
    out: dict[str, float | None] = {}
    for j, n in enumerate(names):
        col = err[:, j][np.isfinite(err[:, j])]
        out[n] = float(col.mean()) if len(col) else None
    return out


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    return str(o)


def write_run_atomically(
    run_dir: Path, metrics: dict, arrays: dict[str, dict[str, np.ndarray]], names: Sequence[str]
) -> None:
    """Everything into a temp folder beside ``run_dir``, then one rename: a crash never leaves a half run."""
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{run_dir.name}.tmp-", dir=run_dir.parent))
    try:
        flat = {}
        for sensor, a in arrays.items():
            for k, v in a.items():
                flat[f"{sensor}__{k}"] = v
        np.savez_compressed(tmp / "errors.npz", **flat)
        with (tmp / "predictions.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["test_sensor", "frame_index", *[f"true_{n}" for n in names], *[f"pred_{n}" for n in names]])
            for sensor, a in arrays.items():
                for i in range(len(a["index"])):
                    w.writerow(
                        [
                            sensor,
                            int(a["index"][i]),
                            *[f"{v:.6g}" for v in a["true"][i]],
                            *[f"{v:.6g}" for v in a["pred"][i]],
                        ]
                    )
        (tmp / "metrics.json").write_text(json.dumps(metrics, indent=2, default=_json_default))
        if run_dir.exists():  # --force: replace the old run only once the new one is complete
            shutil.rmtree(run_dir)
        os.replace(tmp, run_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# Train one model: (family, train_parts, val_parts, spec, size, init_path, device, seed) -> (model, info dict).
TrainFn = Callable[..., tuple]


def execute_unit(
    unit: RunUnit,
    profile: Profile,
    data: StudyData,
    out: Path,
    train_fn: TrainFn,
    init_paths: dict[str, Path | None],
    device: str,
) -> dict:
    """Train and evaluate one unit; writes its run folder and returns its metrics."""
    from tactile.dataset import merged_target_spec

    fam: Family = profile.family(unit.family)
    size = profile.size_of(fam)
    train_folders = [data.folders[s] for s in unit.train_sensors]
    spec = merged_target_spec(train_folders)
    train_parts = [(data.folders[s], data.splits[s].train) for s in unit.train_sensors]
    val_parts = [(data.folders[s], data.splits[s].val) for s in unit.train_sensors]
    t0 = time.time()
    model, info = train_fn(
        family=fam,
        train_parts=train_parts,
        val_parts=val_parts,
        spec=spec,
        size=size,
        init=init_paths.get(fam.init_key) if fam.init else None,
        device=device,
        seed=profile.seed,
        run_dir=unit.dir(out),
    )
    train_s = time.time() - t0

    evaluations, arrays = [], {}
    for ev in unit.evaluations:
        folder = data.folders[ev.test_sensor]
        idx = data.splits[ev.test_sensor].test
        pred, true = predict_units(model, folder, idx, spec, size, device)
        mae = mae_per_target(pred, true, spec.names)
        evaluations.append(
            {
                "protocol": ev.protocol,
                "test_sensor": ev.test_sensor,
                "frames": int(len(idx)),
                "mae": mae,
                "units": spec.units,
            }
        )
        arrays[ev.test_sensor] = {
            "index": idx.astype(np.int64),
            "pred": pred,
            "true": true,
            "abs_error": np.abs(pred - true),
        }
    metrics = {
        "id": unit.id,
        "domain": unit.domain,
        "family": fam.key,
        "family_label": fam.label,
        "arch": fam.arch,
        "init": fam.init,
        "train_sensors": list(unit.train_sensors),
        "train_frames": int(sum(len(i) for _, i in train_parts)),
        "val_frames": int(sum(len(i) for _, i in val_parts)),
        "targets": list(spec.names),
        "units": spec.units,
        "ranges": {k: list(v) for k, v in spec.ranges.items()},
        "image_size": size,
        "evaluations": evaluations,
        "train": info,
        "train_seconds": round(train_s, 1),
        "profile": profile.name,
        "seed": profile.seed,
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    for e in evaluations:
        bad = [k for k, v in e["mae"].items() if v is None or not math.isfinite(v)]
        if bad:
            metrics.setdefault("warnings", []).append(f"{e['test_sensor']}: no finite MAE for {bad}")
    write_run_atomically(unit.dir(out), metrics, arrays, spec.names)
    return metrics


def read_metrics(out: Path) -> list[dict]:
    """Every finished run's metrics under ``out/runs``."""
    root = Path(out) / "runs"
    if not root.is_dir():
        return []
    return [
        json.loads(p.read_text())
        for p in sorted(root.rglob("metrics.json"))
        if not any(part.startswith(".") for part in p.relative_to(root).parts)
    ]
