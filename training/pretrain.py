"""Tactile self-supervised pretraining: masked-image modelling on unlabelled TacTip frames.

No ImageNet weights can be downloaded here and a ViT trained from scratch on a few thousand labelled
frames tends to lose to a CNN. So the encoder is pretrained the MAE way (transformers'
``ViTMAEForPreTraining``: hide 75 % of the patches, reconstruct their pixels) on unlabelled frames with
far more variety than the labelled hand:

- frames rendered in memory from many *random* simulated fingertips (``tactile.sim.random_fingertip``),
  drawn from a seed stream disjoint from the hand's, and checked not to coincide with any fingertip of
  the folders given by ``--exclude`` (the hand the experiments test on);
- optionally the frames of real sensor folders, labels ignored. Only each real sensor's ``train`` and
  ``val`` frames are used: the ``test`` split the experiments report on (same seed, same split function)
  is left out, so no test frame is ever seen here.

The output folder is a plain transformers ``ViTModel`` folder (``config.json`` + ``model.safetensors``)
holding the MAE encoder — ViTMAE's encoder and ViT have identical parameter names — so TacViT's
``pretrained=DIR`` loads it like any local ViT snapshot. ``tactile_pretrain.json`` beside it records
what the encoder saw and its loss curve.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

# The CPU TacViT encoder the cpu profile uses (see docs/experiments.md); --arch-config overrides fields.
DEFAULT_ARCH: dict = {
    "patch_size": 8,
    "hidden_size": 192,
    "num_hidden_layers": 6,
    "num_attention_heads": 3,
    "intermediate_size": 768,
}
# A light decoder: MAE's decoder only has to make reconstruction possible; it is thrown away afterwards.
DEFAULT_DECODER: dict = {
    "decoder_hidden_size": 128,
    "decoder_num_hidden_layers": 2,
    "decoder_num_attention_heads": 4,
    "decoder_intermediate_size": 512,
}
ENCODER_KEYS = (
    "patch_size",
    "hidden_size",
    "num_hidden_layers",
    "num_attention_heads",
    "intermediate_size",
    "hidden_act",
    "layer_norm_eps",
    "qkv_bias",
    "hidden_dropout_prob",
    "attention_probs_dropout_prob",
)
META_FILE = "tactile_pretrain.json"


class PretrainError(ValueError):
    """Bad pretraining arguments or data, with what is wrong."""


@dataclass
class PretrainConfig:
    out: Path
    size: int = 64
    sim_fingertips: int = 200
    frames_per_fingertip: int = 30
    sim_spread: float = 1.5  # parameter spread of the random fingertips (1 = a hand's variation; wider = more variety)
    real: list[Path] = field(default_factory=list)
    real_limit: int | None = None  # first N frames of each real folder (before the split)
    # The experiments' split of each real sensor; its test part is excluded (see module docstring).
    split_seed: int = 0
    test_fraction: float = 0.25
    val_fraction: float = 0.1
    exclude: list[Path] = field(default_factory=list)  # labelled fingertip folders the random ones must differ from
    epochs: int = 10
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.05
    warmup_fraction: float = 0.05
    mask_ratio: float = 0.75
    # Per-patch normalised targets (the MAE paper's better setting). With raw binary pixels the loss sits at "grey
    # where unsure" and stalled at the mean frame's loss; normalised, an all-black patch is simply 0 (torch's
    # var + 1e-6 keeps it finite) and every patch with pins counts the same, so only the pins' layout pays.
    norm_pix_loss: bool = True
    arch: dict = field(default_factory=lambda: dict(DEFAULT_ARCH))
    decoder: dict = field(default_factory=lambda: dict(DEFAULT_DECODER))
    holdout_fraction: float = 0.05  # frames kept out of pretraining to report an honest reconstruction loss
    seed: int = 0
    device: str = "cpu"
    threads: int | None = None
    progress: bool = True

    def validate(self) -> None:
        if self.size < 8:
            raise PretrainError(f"--size must be >= 8, got {self.size}")
        p = int(self.arch.get("patch_size", 16))
        if p <= 0 or self.size % p:
            raise PretrainError(f"--size {self.size} is not a multiple of the patch size {p}")
        h, heads = int(self.arch.get("hidden_size", 0)), int(self.arch.get("num_attention_heads", 1))
        if h <= 0 or heads <= 0 or h % heads:
            raise PretrainError(f"hidden_size {h} must be a positive multiple of num_attention_heads {heads}")
        if not 0.0 < self.mask_ratio < 1.0:
            raise PretrainError(f"--mask-ratio must be in (0, 1), got {self.mask_ratio}")
        if self.epochs < 1:
            raise PretrainError(f"--epochs must be >= 1, got {self.epochs}")
        if self.batch_size < 1:
            raise PretrainError(f"--batch-size must be >= 1, got {self.batch_size}")
        if not 0 <= self.sim_spread <= 3:
            raise PretrainError(f"--spread must be in [0, 3], got {self.sim_spread}")
        if self.sim_fingertips < 0 or self.frames_per_fingertip < 0:
            raise PretrainError("--sim-fingertips and --frames-per-fingertip must be >= 0")
        if self.sim_fingertips * self.frames_per_fingertip == 0 and not self.real:
            raise PretrainError(
                "no frames to pretrain on: give --sim-fingertips/--frames-per-fingertip > 0 or --real DIR"
            )
        for d in self.real:
            if not Path(d).is_dir():
                raise PretrainError(f"--real {d}: not a directory (expected a sensor folder with processed_images/)")
        for d in self.exclude:
            if not Path(d).is_dir():
                raise PretrainError(f"--exclude {d}: not a directory")
        if not self.lr > 0:
            raise PretrainError(f"--lr must be > 0, got {self.lr}")


def _fingertip_params(sensor) -> dict:
    """A comparable dict of a simulated fingertip's parameters (dataclass, pydantic model or dict)."""
    if isinstance(sensor, dict):
        d = sensor
    elif hasattr(sensor, "model_dump"):
        d = sensor.model_dump()
    elif hasattr(sensor, "__dataclass_fields__"):
        d = asdict(sensor)
    else:
        d = dict(vars(sensor))
    return {k: v for k, v in d.items() if k not in {"id", "name", "sensor_id", "seed", "model_version"}}


def _excluded_fingertips(folders: Sequence[Path]) -> list[dict]:
    out = []
    for f in folders:
        p = Path(f) / "sensor.json"
        if p.is_file():
            out.append(_fingertip_params(json.loads(p.read_text())))
    return out


def _same_fingertip(a: dict, b: dict) -> bool:
    keys = set(a) & set(b)
    if not keys:
        return False
    return all(
        json.dumps(a[k], sort_keys=True, default=str) == json.dumps(b[k], sort_keys=True, default=str) for k in keys
    )


def sim_frames(cfg: PretrainConfig) -> tuple[np.ndarray, list[str]]:
    """Unlabelled preprocessed frames ``(N, size, size)`` uint8 from ``cfg.sim_fingertips`` random fingertips."""
    from tactile.preprocess import PreprocessParams, preprocess
    from training.experiments import simapi

    n, per = cfg.sim_fingertips, cfg.frames_per_fingertip
    if n * per == 0:
        return np.empty((0, cfg.size, cfg.size), np.uint8), []
    excluded = _excluded_fingertips(cfg.exclude)
    # A seed stream of its own ("tactile-pretrain" salt): the hand's fingertips come from generate(seed).
    root = np.random.SeedSequence([cfg.seed, 0x7074726E])
    params = PreprocessParams(size=cfg.size)
    out = np.empty((n * per, cfg.size, cfg.size), np.uint8)
    ids: list[str] = []
    it = range(n)
    if cfg.progress:
        from tqdm import tqdm

        it = tqdm(it, desc="rendering random fingertips", unit="tip")
    for k, child in zip(it, root.spawn(n)):
        rng = np.random.default_rng(child)
        sensor = simapi.random_fingertip(rng, spread=cfg.sim_spread, sensor_id=f"pretrain_tip_{k}")
        if any(_same_fingertip(_fingertip_params(sensor), e) for e in excluded):
            raise PretrainError(f"random fingertip {k} coincides with a fingertip of --exclude; change --seed")
        frames = simapi.render_unlabelled(sensor, per, rng)
        for j in range(per):
            out[k * per + j] = preprocess(frames[j], params)
        ids.append(str(getattr(sensor, "id", f"random_{k}")))
    return out, ids


def real_frames(cfg: PretrainConfig) -> tuple[np.ndarray, dict]:
    """The train + val frames of each real folder (its test split left out), preprocessed to ``cfg.size``."""
    from tactile.dataset import load_processed_frames, read_sensor_folder
    from training.experiments.splits import sensor_split

    chunks, used = [], {}
    for d in cfg.real:
        folder = read_sensor_folder(d, targets=("z",), size=cfg.size, limit=cfg.real_limit)
        split = sensor_split(len(folder), folder.sensor_id, cfg.split_seed, cfg.test_fraction, cfg.val_fraction)
        idx = split.trainval
        chunks.append(
            load_processed_frames(folder, folder.preprocess.with_overrides(size=cfg.size), idx, progress=cfg.progress)
        )
        used[folder.sensor_id] = {
            "folder": str(d),
            "frames": int(len(idx)),
            "test_frames_excluded": int(len(split.test)),
        }
    if not chunks:
        return np.empty((0, cfg.size, cfg.size), np.uint8), used
    return np.concatenate(chunks), used


def mae_config(cfg: PretrainConfig):
    from transformers import ViTMAEConfig

    return ViTMAEConfig(
        image_size=cfg.size,
        num_channels=1,
        mask_ratio=cfg.mask_ratio,
        norm_pix_loss=cfg.norm_pix_loss,
        **cfg.arch,
        **cfg.decoder,
    )


def encoder_config(mae_cfg):
    """The plain ViT config of the MAE encoder (what TacViT builds its ``ViTModel`` from)."""
    from transformers import ViTConfig

    kw = {k: getattr(mae_cfg, k) for k in ENCODER_KEYS if hasattr(mae_cfg, k)}
    return ViTConfig(image_size=mae_cfg.image_size, num_channels=mae_cfg.num_channels, **kw)


def _lr_at(step: int, total: int, warmup: int, base: float) -> float:
    if step < warmup:
        return base * (step + 1) / warmup
    t = (step - warmup) / max(1, total - warmup)
    return base * 0.5 * (1.0 + math.cos(math.pi * t))


def _patch_targets(frames: np.ndarray, patch: int, norm_pix: bool) -> np.ndarray:
    """(N, H, W) uint8 frames -> (N, patches, patch*patch) reconstruction targets, as ViTMAE computes them."""
    n, h, w = frames.shape
    x = frames.astype(np.float32).reshape(n, h // patch, patch, w // patch, patch).transpose(0, 1, 3, 2, 4)
    x = x.reshape(n, (h // patch) * (w // patch), patch * patch) / 255.0
    if norm_pix:
        x = (x - x.mean(-1, keepdims=True)) / np.sqrt(x.var(-1, ddof=1, keepdims=True) + 1e-6)
    return x


def _mean_frame_loss(train: np.ndarray, held: np.ndarray, patch: int, norm_pix: bool) -> float:
    """The loss of the trivial reconstruction "every masked patch is the training frames' mean target there", in
    the loss's own units: the MAE has learnt structure only where it gets below this (masks are random, so every
    patch position estimates it)."""
    if len(held) == 0:
        return float("nan")
    mean = np.zeros(_patch_targets(train[:1], patch, norm_pix).shape[1:], np.float64)
    for i in range(0, len(train), 1024):  # chunked: the float targets of every frame at once would be large
        mean += _patch_targets(train[i : i + 1024], patch, norm_pix).sum(0)
    mean /= len(train)
    return float(np.mean((_patch_targets(held, patch, norm_pix) - mean) ** 2))


def _heldout_loss(model, frames, batch_size: int, seed: int, device) -> float:
    """Mean reconstruction loss on held-out frames with a fixed masking noise (comparable across epochs)."""
    import torch

    if len(frames) == 0:
        return float("nan")
    model.eval()
    g = torch.Generator().manual_seed(seed)
    n_patches = (model.config.image_size // model.config.patch_size) ** 2
    noise = torch.rand(len(frames), n_patches, generator=g)
    total, count = 0.0, 0
    with torch.no_grad():
        for i in range(0, len(frames), batch_size):
            x = torch.from_numpy(frames[i : i + batch_size]).to(device, torch.float32).div_(255.0).unsqueeze(1)
            loss = model(pixel_values=x, noise=noise[i : i + batch_size].to(device)).loss
            total += float(loss) * len(x)
            count += len(x)
    model.train()
    return total / count


def pretrain(cfg: PretrainConfig) -> dict:
    """Run MAE pretraining and write the encoder folder to ``cfg.out``; returns the metadata written."""
    import torch
    from transformers import ViTMAEForPreTraining, ViTModel

    cfg.validate()
    out = Path(cfg.out)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    t0 = time.time()
    sim, sim_ids = sim_frames(cfg)
    real, real_used = real_frames(cfg)
    frames = np.concatenate([sim, real]) if len(real) else sim
    if len(frames) < 2:
        raise PretrainError(f"only {len(frames)} frames to pretrain on")
    rng = np.random.default_rng(cfg.seed)
    perm = rng.permutation(len(frames))
    n_hold = max(1, int(round(len(frames) * cfg.holdout_fraction))) if cfg.holdout_fraction > 0 else 0
    held, train = frames[perm[:n_hold]], frames[perm[n_hold:]]
    t_data = time.time() - t0
    # The loss of the trivial reconstruction, "every masked pixel is the training frames' mean there": the MAE
    # has learnt structure only where it gets below this (masks are random, so all pixels estimate it).
    mean_frame_loss = _mean_frame_loss(train, held, int(cfg.arch.get("patch_size", 16)), cfg.norm_pix_loss)

    mcfg = mae_config(cfg)
    device = torch.device(cfg.device)
    model = ViTMAEForPreTraining(mcfg).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, betas=(0.9, 0.95))
    steps_per_epoch = max(1, math.ceil(len(train) / cfg.batch_size))
    total = steps_per_epoch * cfg.epochs
    warmup = max(1, int(total * cfg.warmup_fraction))
    history: list[dict] = [
        {"epoch": 0, "train_loss": None, "heldout_loss": _heldout_loss(model, held, 256, cfg.seed, device)}
    ]
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc="MAE pretraining", unit="step")
    step = 0
    for epoch in range(1, cfg.epochs + 1):
        order = rng.permutation(len(train))
        run_loss, seen = 0.0, 0
        for b in range(steps_per_epoch):
            idx = np.sort(order[b * cfg.batch_size : (b + 1) * cfg.batch_size])
            x = torch.from_numpy(train[idx]).to(device, torch.float32).div_(255.0).unsqueeze(1)
            for group in opt.param_groups:
                group["lr"] = _lr_at(step, total, warmup, cfg.lr)
            loss = model(pixel_values=x).loss
            if not torch.isfinite(loss):
                raise PretrainError(f"loss became {float(loss)} at step {step}; lower --lr")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            run_loss += float(loss.detach()) * len(idx)
            seen += len(idx)
            step += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(epoch=epoch, loss=f"{run_loss / seen:.4f}")
        history.append(
            {
                "epoch": epoch,
                "train_loss": run_loss / seen,
                "heldout_loss": _heldout_loss(model, held, 256, cfg.seed, device),
            }
        )
    if bar is not None:
        bar.close()

    encoder = ViTModel(encoder_config(mcfg), add_pooling_layer=False)
    missing, unexpected = encoder.load_state_dict(model.vit.state_dict(), strict=False)
    if missing or unexpected:  # the two classes share parameter names; anything else is a transformers change
        raise PretrainError(f"MAE encoder does not map onto ViTModel: missing {missing}, unexpected {unexpected}")
    meta = {
        "kind": "tactile-mae-encoder",
        "image_size": cfg.size,
        "num_channels": 1,
        "arch": cfg.arch,
        "decoder": cfg.decoder,
        "mask_ratio": cfg.mask_ratio,
        "epochs": cfg.epochs,
        "batch_size": cfg.batch_size,
        "lr": cfg.lr,
        "seed": cfg.seed,
        "frames": {"sim": int(len(sim)), "real": int(len(real)), "train": int(len(train)), "heldout": int(len(held))},
        "sim_fingertips": cfg.sim_fingertips,
        "sim_spread": cfg.sim_spread,
        "frames_per_fingertip": cfg.frames_per_fingertip,
        "sim_fingertip_ids_sample": sim_ids[:5],
        "excluded_fingertip_folders": [str(p) for p in cfg.exclude],
        "real": real_used,
        "real_split": {
            "seed": cfg.split_seed,
            "test_fraction": cfg.test_fraction,
            "val_fraction": cfg.val_fraction,
            "note": "each real sensor's test split is excluded; train+val frames used without labels",
        },
        "history": history,
        "mean_frame_loss": mean_frame_loss,
        "norm_pix_loss": cfg.norm_pix_loss,
        "seconds": {"data": round(t_data, 1), "total": round(time.time() - t0, 1)},
    }
    _write_atomically(out, encoder, meta)
    return meta


def _write_atomically(out: Path, encoder, meta: dict) -> None:
    """Write into a temp folder beside ``out`` and rename: a crash never leaves a half-written encoder."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        encoder.save_pretrained(tmp)
        (tmp / META_FILE).write_text(json.dumps(meta, indent=2, default=str))
        if out.exists():
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def load_meta(folder: str | Path) -> dict:
    p = Path(folder) / META_FILE
    return json.loads(p.read_text()) if p.is_file() else {}


def _cli(
    out: Path,
    sim_fingertips: int,
    frames_per_fingertip: int,
    spread: float,
    real: list[Path],
    real_limit: int | None,
    exclude: list[Path],
    size: int,
    epochs: int,
    batch_size: int,
    lr: float,
    mask_ratio: float,
    norm_pix_loss: bool,
    arch_config: str | None,
    split_seed: int,
    test_fraction: float,
    seed: int,
    force: bool,
) -> None:
    import typer

    arch = dict(DEFAULT_ARCH)
    if arch_config:
        try:
            extra = (
                json.loads(Path(arch_config).read_text()) if Path(arch_config).is_file() else json.loads(arch_config)
            )
        except json.JSONDecodeError as e:
            raise typer.BadParameter(f"not JSON and not a JSON file: {e}", param_hint="--arch-config") from None
        if not isinstance(extra, dict):
            raise typer.BadParameter("must be a JSON object of ViT config fields", param_hint="--arch-config")
        unknown = set(extra) - set(ENCODER_KEYS)
        if unknown:
            raise typer.BadParameter(
                f"unknown ViT encoder fields {sorted(unknown)}; known: {', '.join(ENCODER_KEYS)}",
                param_hint="--arch-config",
            )
        arch.update(extra)
    if out.exists() and any(out.iterdir()) and not force:
        raise typer.BadParameter(f"{out} exists and is not empty; pass --force to replace it", param_hint="--out")
    cfg = PretrainConfig(
        out=out,
        size=size,
        sim_fingertips=sim_fingertips,
        frames_per_fingertip=frames_per_fingertip,
        sim_spread=spread,
        real=list(real),
        real_limit=real_limit,
        exclude=list(exclude),
        epochs=epochs,
        batch_size=batch_size,
        lr=lr,
        mask_ratio=mask_ratio,
        norm_pix_loss=norm_pix_loss,
        arch=arch,
        split_seed=split_seed,
        test_fraction=test_fraction,
        seed=seed,
    )
    try:
        meta = pretrain(cfg)
    except PretrainError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    h = meta["history"]
    typer.echo(
        f"wrote {out}: {meta['frames']['train']} frames, held-out reconstruction loss "
        f"{h[0]['heldout_loss']:.4f} -> {h[-1]['heldout_loss']:.4f} (mean-frame baseline {meta['mean_frame_loss']:.4f}) "
        f"in {meta['seconds']['total']:.0f} s"
    )


def main() -> None:
    import typer

    app = typer.Typer(add_completion=False, help=__doc__.split("\n\n")[0])

    @app.command()
    def run(
        out: Path = typer.Option(
            ..., "--out", help="encoder folder to write (a ViTModel folder TacViT's pretrained= loads)"
        ),
        sim_fingertips: int = typer.Option(200, help="random simulated fingertips to render (none of them the hand's)"),
        frames_per_fingertip: int = typer.Option(30, help="unlabelled frames rendered per random fingertip"),
        spread: float = typer.Option(
            1.5, help="parameter spread of the random fingertips (1 = a hand's variation, max 3)"
        ),
        real: list[Path] = typer.Option(
            [], "--real", help="real sensor folder(s); labels ignored, test split excluded"
        ),
        real_limit: int | None = typer.Option(None, help="first N frames of each --real folder (as the experiments)"),
        exclude: list[Path] = typer.Option(
            [], "--exclude", help="labelled fingertip folders the random ones must differ from"
        ),
        size: int = typer.Option(64, help="image side in pixels; must match the TacViT preset"),
        epochs: int = typer.Option(10),
        batch_size: int = typer.Option(64),
        lr: float = typer.Option(1e-3),
        mask_ratio: float = typer.Option(0.75, help="fraction of patches hidden from the encoder"),
        norm_pix_loss: bool = typer.Option(
            True, "--norm-pix-loss/--raw-pix-loss", help="reconstruct per-patch normalised pixels (default) or raw ones"
        ),
        arch_config: str | None = typer.Option(
            None, help="JSON object (or file) of ViT encoder fields, e.g. '{\"patch_size\": 8}'"
        ),
        split_seed: int = typer.Option(0, help="the experiments' seed, so the same real test split is excluded"),
        test_fraction: float = typer.Option(0.25, help="the experiments' test fraction per real sensor"),
        seed: int = typer.Option(0),
        force: bool = typer.Option(False, help="replace an existing --out folder"),
    ) -> None:
        """Masked-image-model pretraining of a TacViT encoder on unlabelled tactile frames."""
        _cli(
            out,
            sim_fingertips,
            frames_per_fingertip,
            spread,
            real,
            real_limit,
            exclude,
            size,
            epochs,
            batch_size,
            lr,
            mask_ratio,
            norm_pix_loss,
            arch_config,
            split_seed,
            test_fraction,
            seed,
            force,
        )

    app()


if __name__ == "__main__":
    main()
