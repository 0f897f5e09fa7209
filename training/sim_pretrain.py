"""Supervised pretraining on many random simulated fingertips: TacViT's prior where no ImageNet weights can be had.

A TacViT trained on four fingertips sees four looks of a skin; the fifth differs in lens, lighting and pin layout.
Here it first learns the contact targets on hundreds of fingertips drawn with ``spread`` > 1 (every simulator
parameter ranges wider than a hand's variation, and the pin count varies), then fine-tunes on the task's data from
that checkpoint (``TrainConfig.init_checkpoint``). The fingertips are drawn from their own seed, so none of them is
one of the hand's; no real frame is used (the real sets have no forces, and their test frames must stay unseen).

The folder holds ``model.safetensors`` + ``manifest.json`` (a tactile checkpoint) and ``sim_pretrain.json`` (what it
was trained on and how long it took); a folder whose settings match is reused.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

META_FILE = "sim_pretrain.json"


@dataclass(frozen=True)
class SimPretrainConfig:
    arch: str
    model: dict = field(default_factory=dict)  # the family's config: the checkpoint must fit it exactly
    size: int = 64
    fingertips: int = 100
    frames_per_fingertip: int = 20
    spread: float = 1.5  # wider than a hand's variation (see tactile.sim.hand.random_fingertip)
    seed: int = 11  # the fingertips' own seed: never the hand's (seed 0 streams)
    epochs: int = 5
    batch_size: int = 64
    lr: float = 1e-3
    val_fraction: float = 0.1  # of each fingertip's frames, for the record (the cosine schedule runs all epochs)
    threads: int | None = None

    def key(self) -> dict:
        d = asdict(self)
        d.pop("threads")
        return d


def sim_pretrain(out: Path, cfg: SimPretrainConfig, progress: bool = True) -> Path:
    """Train (or reuse) the pretraining checkpoint in ``out``; returns ``out``."""
    from tactile.checkpoint import save_checkpoint
    from tactile.dataset import merged_target_spec, read_sensor_folder
    from tactile.sim.generate import generate
    from training.trainer import TrainConfig, fit

    out = Path(out)
    meta_path = out / META_FILE
    if meta_path.is_file() and (out / "model.safetensors").is_file():
        have = json.loads(meta_path.read_text()).get("config")
        if have == json.loads(json.dumps(cfg.key())):
            return out
    t0 = time.time()
    work = out.with_name(out.name + ".partial")
    shutil.rmtree(work, ignore_errors=True)
    corpus = work / "corpus"
    generate(
        corpus,
        n_sensors=cfg.fingertips,
        per_sensor=cfg.frames_per_fingertip,
        seed=cfg.seed,
        spread=cfg.spread,
        prefix="rand_tip",
        overwrite=True,
        progress=progress,
    )
    t_render = time.time() - t0
    folders = [read_sensor_folder(d, size=cfg.size) for d in sorted(corpus.iterdir()) if d.is_dir()]
    spec = merged_target_spec(folders)
    rng = np.random.default_rng(cfg.seed)
    train, val = [], []
    for f in folders:
        idx = rng.permutation(len(f))
        k = max(1, int(round(len(f) * cfg.val_fraction)))
        train.append((f, np.sort(idx[k:])))
        val.append((f, np.sort(idx[:k])))
    tc = TrainConfig(
        arch=cfg.arch,
        model={k: v for k, v in cfg.model.items() if k not in ("image_size", "num_targets")},
        epochs=cfg.epochs,
        batch_size=cfg.batch_size,
        lr=cfg.lr,
        lr_schedule="cosine",
        warmup_epochs=1,
        grad_clip=1.0,
        weight_decay=0.05,
        patience=cfg.epochs,
        max_shift=0,
        seed=cfg.seed,
        threads=cfg.threads,
        progress=progress,
        reference_frames=200,
    )
    result = fit(tc, train, val, spec, folders[0].preprocess.with_overrides(size=cfg.size))
    save_checkpoint(result.model, result.meta, work)
    shutil.rmtree(corpus, ignore_errors=True)  # the checkpoint and the record are what is kept
    record = {
        "config": cfg.key(),
        "frames": sum(len(f) for f in folders),
        "history": [{k: h[k] for k in ("epoch", "train_loss", "val_score", "seconds")} for h in result.history],
        "seconds": {"render": round(t_render, 1), "total": round(time.time() - t0, 1)},
    }
    (work / META_FILE).write_text(json.dumps(record, indent=1) + "\n")
    shutil.rmtree(out, ignore_errors=True)
    work.rename(out)
    return out
