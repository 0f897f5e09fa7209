"""Training TacViT and the baseline CNN on TacTip sensor folders: the library behind ``tactile-train``.

Usage from code (the experiments use this)::

    folders = load_folders(["data/sensor_a"], targets=None, size=128)
    train_parts, val_parts = make_parts(folders, val_fraction=0.2, seed=0)
    spec = merged_target_spec(folders)
    result = fit(TrainConfig(arch="simple_cnn", epochs=30), train_parts, val_parts, spec, folders[0].preprocess)
    save_checkpoint(result.model, result.meta, "ckpt/")

What training does, and why:
- the loss is MSE on targets normalised to [-1, 1] by the data's declared ranges, masked so a target a
  folder does not label (e.g. forces on the real sets) contributes neither loss nor gradient;
- AdamW; early stopping on the validation mean normalised MAE (every target weighs the same whatever its
  unit) with patience, keeping the best epoch's weights; the learning rate halves when validation stalls
  (or anneals on a cosine over the epoch budget);
- gradual unfreezing (pretrained encoders): head first, then LoRA, then the last encoder blocks, then
  everything, on an epoch schedule; patience restarts whenever a new group is unfrozen, so early stopping
  cannot end a run in a frozen phase. From scratch everything trains from epoch 0 (a frozen random
  encoder is noise);
- determinism: every random draw of an epoch (shuffle order, augmentation shifts, dropout) is reseeded
  from (seed, epoch), and deterministic algorithms are requested, so two runs with the same seed give
  identical weights and a resumed run continues exactly as the uninterrupted one would (the resume state
  therefore needs no generator states: they are a function of the seed and the epoch);
- resumable: after every epoch the model, optimizer, scheduler, best weights and counters are written to
  ``<out>/resume/`` as safetensors (tensors, optimizer state flattened) + JSON (everything else), never
  pickle; ``state.json`` is replaced atomically last, so a crash leaves the previous epoch's state.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from tactile.checkpoint import CheckpointMeta, _fsync_write
from tactile.dataset import (
    DatasetError,
    SensorFolder,
    TactileDataset,
    folder_fingerprint,
    read_sensor_folder,
    split_indices,
)
from tactile.preprocess import PreprocessParams
from tactile.targets import DEFAULT_TARGET_NAMES, LOSSES, TargetSpec, masked_loss, turn_angles

RESUME_DIR = "resume"
RESUME_FORMAT = 1


class TrainError(ValueError):
    """A training request that cannot be carried out (bad schedule, mismatched resume state, ...)."""


@dataclass
class TrainConfig:
    arch: str = "simple_cnn"
    # Extra constructor config for the architecture (dropout, lora_r, head_hidden, ...).
    model: dict = field(default_factory=dict)
    # Local folder with a ViT snapshot to initialise the encoder from; None = from scratch.
    pretrained: str | None = None
    # A tactile checkpoint folder (model.safetensors + manifest.json, e.g. supervised pretraining on many simulated
    # fingertips) of the same architecture to start from: every tensor but the output layer is loaded. None = off.
    init_checkpoint: str | None = None
    # Upper bound: early stopping usually ends first. ~40 epochs of 2400 frames converge the CNN.
    epochs: int = 40
    # 32 is the Bristol group's batch size; small batches also regularise on a few thousand frames.
    batch_size: int = 32
    # None = 1e-3 for the CNN and for head/LoRA fine-tuning of a pretrained encoder, 3e-4 for a ViT trained
    # from scratch (transformers from scratch diverge at 1e-3 with AdamW and no warm-up).
    lr: float | None = None
    # AdamW's default; not applied to biases, norms, position embeddings or the CLS token.
    weight_decay: float = 0.01
    # Learning-rate multiplier for the encoder's own (non-LoRA) weights. None = 0.1 when pretrained (keep
    # what was learnt), 1.0 from scratch.
    encoder_lr_mult: float | None = None
    # "group:epoch,..." e.g. "head:0,lora:2,blocks4:5,all:8"; None = that for pretrained TacViT, "all:0" otherwise.
    unfreeze: str | None = None
    # "bf16" = torch.autocast on CPU (AMX/AVX512-BF16 machines run matmuls ~2x faster); weights stay fp32.
    precision: Literal["fp32", "bf16"] = "fp32"
    # Epochs without a better validation score before stopping; 8 lets the halved LR have an effect.
    patience: int = 8
    # "plateau": halve the LR after lr_patience epochs without improvement (open-ended runs); "cosine":
    # anneal it per step to 1% over `epochs` (a fixed epoch budget, e.g. a time-boxed CPU run, ends annealed).
    lr_schedule: Literal["plateau", "cosine"] = "plateau"
    lr_patience: int = 3
    # Linear warm-up from 1% of the LR over this many epochs, then the cosine (cosine schedule only). A ViT from
    # scratch sits on a plateau for several epochs at 1e-3 without it.
    warmup_epochs: float = 0.0
    # Clip the gradient norm to this (None = off); the usual guard for transformers trained from scratch.
    grad_clip: float | None = None
    seed: int = 0
    # Recorded in the checkpoint; the split itself is made by make_parts.
    val_fraction: float = 0.2
    # Random translation augmentation in pixels (0 = off); the pins move, their deformation does not.
    max_shift: int = 0
    # Random turns of the skin up to this many degrees either way (0 = off), its (Rx, Ry) and (Fx, Fy) turned with
    # it: each frame is read at rotate_views angles evenly over the range (TactileDataset), one drawn per item.
    max_rotate_deg: float = 0.0
    rotate_views: int = 5
    # The training loss on the normalised targets (tactile.targets.LOSSES): "mse", or "l1", the error the
    # targets are scored by.
    loss: str = "mse"
    # Torch CPU threads; None = all cores.
    threads: int | None = None
    # A CNN on the CPU trains channels_last (NHWC, oneDNN's fast layout): one step (batch 64) of simple_cnn_lite
    # at 96 px took 288 ms against 434 ms NCHW on one core of a 2-core EPYC, 158 against 287 ms on two
    # (2026-12-22). Only float rounding differs; checkpoints are written contiguous either way. TacViT ignores it.
    channels_last: bool = True
    # "cpu" (every test and the cpu profile), "cuda"/"cuda:N" for the paper profile on a GPU machine. The returned
    # model is always on the CPU: checkpoints, reference statistics and serving are CPU-side.
    device: str = "cpu"
    # DataLoader workers; 0 is right here: frames are cached in memory, and it keeps runs deterministic.
    workers: int = 0
    # Fold LoRA into the encoder for the returned (served) model; the resume state keeps the adapters.
    merge_lora: bool = True
    # Frames used for the distribution-shift reference statistics (more = slower for big ViTs).
    reference_frames: int = 1000
    # Stop after the epoch at which another epoch would exceed this many seconds of training; None = no limit.
    time_limit_s: float | None = None
    # Where the resume state goes after each epoch; None = no resume state.
    out_dir: str | None = None
    progress: bool = True


@dataclass
class TrainResult:
    model: object
    meta: CheckpointMeta
    history: list[dict]
    best_epoch: int


# -- data -------------------------------------------------------------------------------------------


def load_folders(
    dirs: Sequence[str | Path], targets: Sequence[str] | None = None, size: int = 128, limit: int | None = None
) -> list[SensorFolder]:
    """Read each sensor folder (labels and frame list; frames are decoded later)."""
    if not dirs:
        raise DatasetError("no data folders given")
    names = tuple(targets) if targets else DEFAULT_TARGET_NAMES
    return [read_sensor_folder(d, targets=names, size=size, limit=limit) for d in dirs]


def make_parts(folders: Sequence[SensorFolder], val_fraction: float, seed: int):
    """A seeded per-folder split, so every sensor is represented in validation."""
    train, val = [], []
    for f in folders:
        if len(f) == 0:
            raise DatasetError(f"{f.root}: no frames")
        tr, va = split_indices(len(f), val_fraction, seed)
        train.append((f, tr))
        if len(va):
            val.append((f, va))
    return train, val


_FINGERPRINTS: dict[tuple, str] = {}


def _fingerprint(root: Path) -> str:
    """folder_fingerprint, cached per process for unchanged folders (experiments train many times)."""
    root = root.resolve()
    stamp = tuple(sorted((p.name, p.stat().st_mtime_ns) for p in root.iterdir() if p.is_file()))
    key = (str(root), stamp)
    if key not in _FINGERPRINTS:
        _FINGERPRINTS[key] = folder_fingerprint(root)
    return _FINGERPRINTS[key]


def code_version() -> str:
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10, check=False
        )
        if out.returncode == 0 and re.fullmatch(r"[0-9a-f]{40}", out.stdout.strip()):
            return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    from importlib.metadata import PackageNotFoundError, version

    try:
        return f"tactile-serving {version('tactile-serving')}"
    except PackageNotFoundError:
        import tactile

        return f"tactile {tactile.__version__}"


# -- unfreezing -------------------------------------------------------------------------------------


def parse_unfreeze(schedule: str) -> list[tuple[str, int]]:
    """``"head:0,lora:2,blocks4:5,all:8"`` -> ``[("head", 0), ("lora", 2), ...]`` sorted by epoch."""
    out = []
    for item in (s.strip() for s in schedule.split(",")):
        if not item:
            continue
        m = re.fullmatch(r"([A-Za-z]+\d*):(\d+)", item)
        if not m:
            raise TrainError(f"unfreeze schedule item {item!r} is not GROUP:EPOCH (e.g. head:0,lora:2,blocks4:5,all:8)")
        out.append((m.group(1), int(m.group(2))))
    if not out:
        raise TrainError("empty unfreeze schedule")
    out.sort(key=lambda ge: ge[1])
    if out[0][1] != 0:
        raise TrainError(f"unfreeze schedule {schedule!r} trains nothing at epoch 0; start a group at 0 (e.g. head:0)")
    return out


def default_unfreeze(model) -> str:
    if getattr(model, "pretrained_from", None) is None:
        return "all:0"
    k = min(4, int(model.config.get("num_layers", 4)))
    if getattr(model, "has_lora", False):
        return f"head:0,lora:2,blocks{k}:5,all:8"
    return f"head:0,blocks{k}:3,all:6"


def _apply_unfreeze(model, schedule, epoch: int, groups: dict[str, set[str]]) -> list[str]:
    active = [g for g, e in schedule if e <= epoch]
    trainable = set().union(*(groups[g] for g in active))
    for n, p in model.named_parameters():
        p.requires_grad_(n in trainable)
    return active


# -- optimiser --------------------------------------------------------------------------------------


def _no_decay(name: str, p) -> bool:
    return p.ndim < 2 or "position_embeddings" in name or "cls_token" in name


def _param_groups(model, lr: float, encoder_lr_mult: float, weight_decay: float):
    fast = set(model.param_group("head"))
    fast |= {n for n, _ in model.named_parameters() if "lora_" in n}
    buckets: dict[tuple[bool, bool], list] = {}
    for n, p in model.named_parameters():
        buckets.setdefault((n in fast, _no_decay(n, p)), []).append(p)
    groups = []
    for (is_fast, no_decay), params in sorted(buckets.items()):
        groups.append(
            {
                "params": params,
                "lr": lr * (1.0 if is_fast else encoder_lr_mult),
                "weight_decay": 0.0 if no_decay else weight_decay,
            }
        )
    return groups


def _flatten_optimizer(opt) -> tuple[dict, dict]:
    import torch

    sd = opt.state_dict()
    tensors, extra = {}, {}
    for idx, st in sd["state"].items():
        for k, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"opt.{idx}.{k}"] = v.detach().contiguous()
            else:
                extra.setdefault(str(idx), {})[k] = v
    return tensors, {"param_groups": sd["param_groups"], "extra": extra}


def _unflatten_optimizer(tensors: dict, info: dict) -> dict:
    state: dict[int, dict] = {}
    for key, v in tensors.items():
        if key.startswith("opt."):
            _, idx, k = key.split(".", 2)
            state.setdefault(int(idx), {})[k] = v
    for idx, st in info.get("extra", {}).items():
        state.setdefault(int(idx), {}).update(st)
    return {"state": state, "param_groups": info["param_groups"]}


# -- resume state -----------------------------------------------------------------------------------


def write_resume_state(out_dir: Path, tensors: dict, info: dict) -> Path:
    """Tensors to a new ``state-EPOCH.safetensors``, then ``state.json`` naming it, replaced atomically."""
    from safetensors.torch import save

    d = Path(out_dir) / RESUME_DIR
    d.mkdir(parents=True, exist_ok=True)
    name = f"state-{info['epoch']:04d}.safetensors"
    _fsync_write(d / name, save({k: v.contiguous() for k, v in tensors.items()}))
    _fsync_write(d / "state.json", (json.dumps({**info, "tensors": name}, indent=1) + "\n").encode())
    for old in d.glob("state-*.safetensors"):
        if old.name != name:
            old.unlink(missing_ok=True)
    return d


def read_resume_state(ckpt_dir: str | Path) -> tuple[dict, dict]:
    from tactile.checkpoint import CheckpointError, read_weights

    d = Path(ckpt_dir)
    if (d / RESUME_DIR).is_dir():
        d = d / RESUME_DIR
    state_json = d / "state.json"
    if not state_json.is_file():
        raise TrainError(f"{ckpt_dir}: no resume state ({RESUME_DIR}/state.json); was it written by tactile-train?")
    try:
        info = json.loads(state_json.read_text())
    except json.JSONDecodeError as e:
        raise TrainError(f"{state_json}: not valid JSON ({e})") from None
    if info.get("format") != RESUME_FORMAT:
        raise TrainError(f"{state_json}: resume format {info.get('format')!r} is not supported")
    try:
        tensors = read_weights(d / info["tensors"])
    except CheckpointError as e:
        raise TrainError(f"resume state: {e}") from None
    return info, tensors


def load_resume_state(resume_from: str | Path, cfg: TrainConfig, spec: TargetSpec) -> tuple[dict, dict]:
    """``read_resume_state``, refused when it is another architecture's or predicts other targets."""
    info, tensors = read_resume_state(resume_from)
    if info["arch"] != cfg.arch:
        raise TrainError(f"resume state is for {info['arch']}, not {cfg.arch}")
    if list(info["spec"]["names"]) != list(spec.names):
        raise TrainError(f"resume state predicts {info['spec']['names']}, not {list(spec.names)}")
    return info, tensors


def restore_run_state(run: _Run, info: dict, tensors: dict) -> RunState:
    """Put the optimizer and scheduler back where the resume state left them; the counters and best weights."""
    run.opt.load_state_dict(_unflatten_optimizer(tensors, info["optimizer"]))
    run.sched.load_state_dict(info["scheduler"])
    best_state = {k[5:]: v for k, v in tensors.items() if k.startswith("best.")}
    if not best_state:
        raise TrainError("resume state has no best weights")
    return RunState(
        epoch=info["epoch"],
        history=info["history"],
        best_score=info["best_score"],
        best_epoch=info["best_epoch"],
        bad_epochs=info["bad_epochs"],
        best_state=best_state,
        wall_before=info.get("wall_s", 0.0),
    )


def save_resume_state(run: _Run, state: RunState) -> Path:
    """After an epoch: the last and best weights, the optimizer and scheduler, the counters and what the run
    trains on, to ``<cfg.out_dir>/resume/`` (see ``write_resume_state``)."""
    cfg, model = run.cfg, run.model
    tensors = {f"model.{k}": v for k, v in model.state_dict().items()}
    tensors.update({f"best.{k}": v for k, v in state.best_state.items()})
    opt_tensors, opt_info = _flatten_optimizer(run.opt)
    tensors.update(opt_tensors)
    tensors = {k: v.detach().cpu() for k, v in tensors.items()}
    return write_resume_state(
        Path(cfg.out_dir),
        tensors,
        {
            "format": RESUME_FORMAT,
            "epoch": state.epoch,
            "best_score": state.best_score,
            "best_epoch": state.best_epoch,
            "bad_epochs": state.bad_epochs,
            "history": state.history,
            "arch": cfg.arch,
            "model_config": model.config,
            "pretrained_from": run.pretrained,
            "cfg": asdict(cfg),
            "spec": run.spec.model_dump(mode="json"),
            "params": run.params.model_dump(mode="json"),
            "optimizer": opt_info,
            "scheduler": run.sched.state_dict(),
            "data": _parts_record(run.train_parts, run.val_parts),
            "parent": run.parent,
            "wall_s": state.wall_before + time.monotonic() - run.t_start,
        },
    )


# -- loss and validation metrics -------------------------------------------------------------------


def _epoch_seed(seed: int, epoch: int) -> int:
    return int(np.random.SeedSequence([seed, epoch]).generate_state(1)[0])


def _validate(
    model, dataset: TactileDataset, precision: str, batch: int = 256, device=None
) -> tuple[np.ndarray, np.ndarray]:
    """Per-target normalised MAE over labelled val frames, and the number of labelled frames per target."""
    import torch

    from tactile.preprocess import to_tensor

    model.eval()
    abs_sum = np.zeros(len(dataset.spec.names))
    count = np.zeros(len(dataset.spec.names))
    device = torch.device(device or "cpu")
    with torch.inference_mode(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
        for i in range(0, len(dataset), batch):
            out = model(to_tensor(dataset.images[i : i + batch]).to(device)).float().cpu().numpy()
            m = dataset.mask[i : i + batch]
            abs_sum += (np.abs(out - dataset.targets[i : i + batch]) * m).sum(0)
            count += m.sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return abs_sum / count, count


@dataclass
class RunState:
    """What a run carries from epoch to epoch: the counters and best weights the resume state holds."""

    epoch: int = 0  # epochs done
    history: list[dict] = field(default_factory=list)
    best_score: float = float("inf")
    best_epoch: int = -1  # 0-based
    bad_epochs: int = 0
    best_state: dict | None = None
    wall_before: float = 0.0  # seconds of training in earlier invocations of a resumed run
    stop_reason: str = "epochs"

    def update_best(self, epoch: int, score: float, model) -> bool:
        """Count ``epoch``'s validation score: keep the weights when it is the best so far."""
        if score < self.best_score:
            self.best_score, self.best_epoch, self.bad_epochs = score, epoch, 0
            self.best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
            return True
        self.bad_epochs += 1
        return False


@dataclass
class _Run:
    """One fit's fixed parts: what it trains on, the model and its optimiser, schedule and provenance."""

    cfg: TrainConfig
    spec: TargetSpec
    params: PreprocessParams
    train_parts: list
    val_parts: list
    parent: str | None
    device: object
    model: object
    opt: object
    sched: object
    schedule: list[tuple[str, int]]
    schedule_text: str
    groups: dict[str, set[str]]
    lr: float
    enc_mult: float
    pretrained: str | None  # the ViT snapshot the encoder started from
    t_start: float


def _check_config(cfg: TrainConfig):
    """Refuse bad settings before any data is read or model built; returns the torch device."""
    import torch

    if cfg.precision not in ("fp32", "bf16"):
        raise TrainError(f"precision must be fp32 or bf16, got {cfg.precision!r}")
    if cfg.epochs < 1 or cfg.batch_size < 1 or cfg.patience < 1:
        raise TrainError("epochs, batch size and patience must be >= 1")
    if cfg.loss not in LOSSES:
        raise TrainError(f"loss must be one of {', '.join(LOSSES)}, got {cfg.loss!r}")
    if cfg.lr_schedule not in ("plateau", "cosine"):
        raise TrainError(f"lr schedule must be plateau or cosine, got {cfg.lr_schedule!r}")
    if cfg.warmup_epochs < 0 or (cfg.warmup_epochs > 0 and cfg.lr_schedule != "cosine"):
        raise TrainError(f"warm-up ({cfg.warmup_epochs} epochs) needs the cosine schedule and must be >= 0")
    if cfg.grad_clip is not None and not cfg.grad_clip > 0:
        raise TrainError(f"grad clip must be > 0, got {cfg.grad_clip}")
    try:
        turn_angles(cfg.max_rotate_deg, cfg.rotate_views)
    except ValueError as e:
        raise TrainError(f"max rotate / rotate views: {e}") from None
    try:
        device = torch.device(cfg.device)
    except RuntimeError as e:
        raise TrainError(f"device {cfg.device!r}: {e}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise TrainError(f"device {cfg.device!r} asked for, but torch sees no CUDA GPU here")
    if device.type not in ("cpu", "cuda"):
        raise TrainError(f"device must be cpu or cuda[:N], got {cfg.device!r}")
    return device


def _datasets(cfg: TrainConfig, train_parts, val_parts, spec: TargetSpec, params: PreprocessParams):
    train_ds = TactileDataset(
        train_parts,
        spec,
        params,
        max_shift=cfg.max_shift,
        seed=cfg.seed,
        progress=cfg.progress,
        max_rotate_deg=cfg.max_rotate_deg,
        rotate_views=cfg.rotate_views,
    )
    val_ds = TactileDataset(val_parts, spec, params, progress=cfg.progress)
    if len(train_ds) == 0:
        raise DatasetError("no training frames")
    if not train_ds.mask.any():
        raise DatasetError(f"no training frame labels any of the targets {list(spec.names)}")
    return train_ds, val_ds


def _build_model(cfg: TrainConfig, spec: TargetSpec, params: PreprocessParams, resume: tuple[dict, dict] | None):
    """The model a run starts from: the resume state's last weights, or a new one (pretrained encoder and
    ``init_checkpoint`` applied)."""
    from tactile.models import create_model
    from tactile.models.tacvit import PretrainedError

    if resume is not None:
        info, tensors = resume
        model = create_model(cfg.arch, **info["model_config"])
        model.pretrained_from = info.get("pretrained_from")
        model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")}, strict=True)
        return model
    extra = dict(cfg.model)
    for key, value in (("num_targets", len(spec.names)), ("image_size", params.size)):
        if extra.get(key, value) != value:
            raise TrainError(f"model config {key}={extra[key]} contradicts the data ({key} {value})")
        extra[key] = value
    if cfg.pretrained is not None:
        extra["pretrained"] = cfg.pretrained
    try:
        model = create_model(cfg.arch, **extra)
    except PretrainedError:
        raise
    except (TypeError, ValueError) as e:
        raise TrainError(f"bad model config for {cfg.arch}: {e}") from None
    if not hasattr(model, "pretrained_from"):
        model.pretrained_from = None
    if cfg.init_checkpoint is not None:
        _load_init_checkpoint(model, cfg.arch, cfg.init_checkpoint)
    return model


def _build_optimizer(cfg: TrainConfig, model, lr: float, enc_mult: float, steps_per_epoch: int):
    """AdamW over the parameter groups, and the LR scheduler (stepped per batch for cosine, per epoch for plateau)."""
    import torch

    opt = torch.optim.AdamW(_param_groups(model, lr, enc_mult, cfg.weight_decay), lr=lr)
    if cfg.lr_schedule == "cosine":
        total_steps = cfg.epochs * steps_per_epoch
        warm = min(round(cfg.warmup_epochs * steps_per_epoch), total_steps - 1)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=total_steps - warm, eta_min=lr * 0.01)
        if warm > 0:
            ramp = torch.optim.lr_scheduler.LinearLR(opt, start_factor=0.01, total_iters=warm)
            sched = torch.optim.lr_scheduler.SequentialLR(opt, [ramp, sched], milestones=[warm])
    else:
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=0.5, patience=cfg.lr_patience)
    return opt, sched


def _setup(
    cfg, train_parts, val_parts, spec, params, parent, device, resume, steps_per_epoch: int, t_start: float
) -> _Run:
    model = _build_model(cfg, spec, params, resume)
    model.to(device)  # before the optimizer is built, so its state lives beside the weights
    if cfg.channels_last and device.type == "cpu" and not cfg.arch.startswith("tacvit"):
        import torch

        model.to(memory_format=torch.channels_last)  # see TrainConfig.channels_last
    schedule_text = cfg.unfreeze or default_unfreeze(model)
    schedule = parse_unfreeze(schedule_text)
    try:
        groups = {g: set(model.param_group(g)) for g, _ in schedule}
    except ValueError as e:
        raise TrainError(f"unfreeze schedule {schedule_text!r}: {e}") from None
    pretrained = model.pretrained_from
    lr = (
        cfg.lr
        if cfg.lr is not None
        else (1e-3 if (pretrained is not None or not cfg.arch.startswith("tacvit")) else 3e-4)
    )
    enc_mult = cfg.encoder_lr_mult if cfg.encoder_lr_mult is not None else (0.1 if pretrained is not None else 1.0)
    opt, sched = _build_optimizer(cfg, model, lr, enc_mult, steps_per_epoch)
    return _Run(
        cfg,
        spec,
        params,
        train_parts,
        val_parts,
        parent,
        device,
        model,
        opt,
        sched,
        schedule,
        schedule_text,
        groups,
        lr,
        enc_mult,
        pretrained,
        t_start,
    )


# -- one epoch --------------------------------------------------------------------------------------


def _seed_epoch(seed: int, epoch: int, loader) -> None:
    """Every random draw of an epoch comes from (seed, epoch): reproducible and resumable."""
    import torch

    es = _epoch_seed(seed, epoch)
    torch.manual_seed(es)  # dropout
    loader.generator.manual_seed(es)  # shuffle order
    loader.dataset.reseed(es)  # augmentation shifts


def train_one_epoch(model, loader, opt, sched, cfg: TrainConfig, device, epoch: int) -> tuple[float, int]:
    """One pass over ``loader``; returns the mean training loss per frame and the number of frames seen."""
    import torch
    from tqdm.auto import tqdm

    model.train()
    loss_sum, n_seen = 0.0, 0
    batches = tqdm(
        loader, desc=f"epoch {epoch + 1}", unit="batch", leave=False, disable=not cfg.progress, dynamic_ncols=True
    )
    for x, y, mask, _ in batches:
        x, y, mask = x.to(device), y.to(device), mask.to(device)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.precision == "bf16"):
            out = model(x)
        loss = masked_loss(out.float(), y, mask, cfg.loss)
        if not torch.isfinite(loss):
            raise TrainError(f"training diverged at epoch {epoch + 1} (loss {loss.item()}); lower --lr")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        if cfg.lr_schedule == "cosine":
            sched.step()
        loss_sum += loss.item() * len(x)
        n_seen += len(x)
        batches.set_postfix(loss=f"{loss.item():.4f}")
    return loss_sum / max(n_seen, 1), n_seen


def validate(model, dataset: TactileDataset, precision: str, device) -> tuple[float, dict[str, float]]:
    """The early-stopping score (mean normalised MAE over the targets the frames label) and each such target's
    MAE in its own unit."""
    mae_norm, counts = _validate(model, dataset, precision, device=device)
    labelled = counts > 0
    scale = dataset.spec.scale()
    val_mae = {n: float(mae_norm[j] * scale[j]) for j, n in enumerate(dataset.spec.names) if labelled[j]}
    return float(np.mean(mae_norm[labelled])), val_mae


def _report_epoch(bar, cfg: TrainConfig, spec: TargetSpec, rec: dict, improved: bool) -> None:
    """The epoch bar's postfix and, with progress on, one line per epoch (``*`` marks a new best)."""
    from tqdm.auto import tqdm

    maes = " ".join(f"{n} {v:.3g}{spec.units[n]}" for n, v in rec["val_mae"].items())
    bar.set_postfix_str(f"loss {rec['train_loss']:.4f} | val {maes}")
    if cfg.progress:
        tqdm.write(
            f"epoch {rec['epoch']}/{cfg.epochs} loss {rec['train_loss']:.4f} val score {rec['val_score']:.4f} "
            f"{maes}{' *' if improved else ''}"
        )


def _stop_reason(cfg: TrainConfig, state: RunState, rec: dict, t_start: float) -> str | None:
    """Why the run ends after this epoch (``time_limit``, ``early_stop``), or None to go on."""
    from tqdm.auto import tqdm

    elapsed = time.monotonic() - t_start
    if cfg.time_limit_s is not None and elapsed + rec["seconds"] > cfg.time_limit_s and state.epoch < cfg.epochs:
        if cfg.progress:
            tqdm.write(
                f"time limit: another epoch would pass {cfg.time_limit_s:.0f} s; best epoch {state.best_epoch + 1}"
            )
        return "time_limit"
    if state.bad_epochs >= cfg.patience:
        if cfg.progress:
            tqdm.write(
                f"early stop: no better validation score for {cfg.patience} epochs; best epoch {state.best_epoch + 1}"
            )
        return "early_stop"
    return None


# -- the loop ---------------------------------------------------------------------------------------


def fit(
    cfg: TrainConfig,
    train_parts,
    val_parts,
    spec: TargetSpec,
    params: PreprocessParams,
    *,
    resume_from: str | Path | None = None,
    parent: str | None = None,
    on_epoch: Callable[[dict], None] | None = None,
) -> TrainResult:
    """Train ``cfg.arch`` on ``train_parts``, early-stop on ``val_parts``; returns the best model and its meta.

    ``parts`` are ``[(SensorFolder, indices)]``. ``params`` is the checkpoint's preprocessing (each folder's
    own params, at ``params.size``, are used to read its frames). ``resume_from`` is a folder holding a
    resume state written by an earlier ``fit`` with the same data.
    """
    import torch
    from tqdm.auto import tqdm

    device = _check_config(cfg)
    torch.set_num_threads(cfg.threads or os.cpu_count() or 1)
    deterministic_before = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True, warn_only=True)
    torch.manual_seed(cfg.seed)  # model initialisation
    t_start = time.monotonic()
    try:
        train_ds, val_ds = _datasets(cfg, train_parts, val_parts, spec, params)
        resume = load_resume_state(resume_from, cfg, spec) if resume_from is not None else None
        steps_per_epoch = -(-len(train_ds) // cfg.batch_size)
        run = _setup(cfg, train_parts, val_parts, spec, params, parent, device, resume, steps_per_epoch, t_start)
        state = restore_run_state(run, *resume) if resume is not None else RunState()
        loader = torch.utils.data.DataLoader(
            train_ds,
            batch_size=cfg.batch_size,
            shuffle=True,
            generator=torch.Generator(),
            num_workers=cfg.workers,
            drop_last=False,
        )
        active_before = [g for g, e in run.schedule if e < state.epoch]
        bar = tqdm(
            range(state.epoch, cfg.epochs),
            desc=f"train {cfg.arch}",
            unit="epoch",
            initial=state.epoch,
            total=cfg.epochs,
            disable=not cfg.progress,
            dynamic_ncols=True,
        )
        for epoch in bar:
            t0 = time.monotonic()
            active = _apply_unfreeze(run.model, run.schedule, epoch, run.groups)
            if active != active_before and epoch > 0:
                state.bad_epochs = 0  # a newly unfrozen group gets a fresh patience budget
            active_before = active
            _seed_epoch(cfg.seed, epoch, loader)
            train_loss, n_seen = train_one_epoch(run.model, loader, run.opt, run.sched, cfg, device, epoch)
            # No validation frames: the training loss is all there is.
            score, val_mae = validate(run.model, val_ds, cfg.precision, device) if len(val_ds) else (train_loss, {})
            improved = state.update_best(epoch, score, run.model)
            if cfg.lr_schedule == "plateau":
                run.sched.step(score)
            state.epoch = epoch + 1
            rec = {
                "epoch": epoch + 1,
                "train_loss": train_loss,
                "val_score": score,
                "val_mae": val_mae,
                "lr": run.opt.param_groups[0]["lr"],
                "groups": active,
                "seconds": round(time.monotonic() - t0, 3),
                "img_per_s": round(n_seen / max(time.monotonic() - t0, 1e-9), 1),
            }
            state.history.append(rec)
            _report_epoch(bar, cfg, spec, rec, improved)
            if cfg.out_dir is not None:
                save_resume_state(run, state)
            if on_epoch is not None:
                on_epoch(rec)
            if (reason := _stop_reason(cfg, state, rec, t_start)) is not None:
                state.stop_reason = reason
                break
        bar.close()
        return finalise(run, state, train_ds, val_ds)
    finally:
        torch.use_deterministic_algorithms(deterministic_before)


def finalise(run: _Run, state: RunState, train_ds: TactileDataset, val_ds: TactileDataset) -> TrainResult:
    """The best epoch's weights on the CPU (LoRA merged if asked), the checkpoint meta with the training record
    and provenance, the held-back metrics through the serving predictor, and the distribution-shift reference."""
    import torch

    from tactile.models import merge_lora
    from tactile.predictor import Predictor
    from training.evaluate import evaluate

    cfg, model, spec = run.cfg, run.model, run.spec
    if state.best_state is None:
        raise TrainError(
            f"resume state already covers {state.epoch} epochs; ask for more than {state.epoch} with --epochs"
        )
    model.load_state_dict(state.best_state)
    model.to("cpu")
    if cfg.merge_lora:
        merge_lora(model)
    model.eval()
    wall = state.wall_before + time.monotonic() - run.t_start
    training = {
        "epochs_max": cfg.epochs,
        "epochs_run": len(state.history),
        "best_epoch": state.best_epoch + 1,
        "stopped_early": state.stop_reason == "early_stop",
        "stop_reason": state.stop_reason,
        "time_limit_s": cfg.time_limit_s,
        "batch_size": cfg.batch_size,
        "lr": run.lr,
        "weight_decay": cfg.weight_decay,
        "encoder_lr_mult": run.enc_mult,
        "unfreeze": [[g, e] for g, e in run.schedule],
        "unfreeze_text": run.schedule_text,
        "precision": cfg.precision,
        "patience": cfg.patience,
        "lr_schedule": cfg.lr_schedule,
        "lr_patience": cfg.lr_patience,
        "warmup_epochs": cfg.warmup_epochs,
        "grad_clip": cfg.grad_clip,
        "seed": cfg.seed,
        "val_fraction": cfg.val_fraction,
        "max_shift": cfg.max_shift,
        "max_rotate_deg": cfg.max_rotate_deg,
        "loss": cfg.loss,
        "rotate_views": cfg.rotate_views,
        "threads": torch.get_num_threads(),
        "wall_s": round(wall, 1),
        "torch": torch.__version__,
        "history": state.history,
        "model_overrides": cfg.model,
        "init_checkpoint": getattr(model, "init_checkpoint", None),
    }
    provenance = {
        "data": _data_provenance(run.train_parts, run.val_parts),
        "seed": cfg.seed,
        "code_version": code_version(),
        "parent": run.parent,
    }
    meta = CheckpointMeta(
        arch=cfg.arch,
        config=json.loads(json.dumps(model.config)),
        preprocess=run.params,
        targets=spec,
        pretrained=run.pretrained,
        lora_merged=bool(model.config.get("lora_merged", False)),
        training=training,
        provenance=provenance,
    )
    predictor = Predictor(model, meta)
    ev = evaluate(predictor, val_ds if len(val_ds) else train_ds)
    metrics = {
        "val_mae" if len(val_ds) else "train_mae": ev.mae,
        "val_frames": len(val_ds),
        "train_frames": len(train_ds),
        "val_score": float(state.best_score),
        "units": dict(spec.units),
    }
    reference = predictor.build_reference(
        train_ds.images, val_ds.images if len(val_ds) else None, max_frames=cfg.reference_frames, seed=cfg.seed
    )
    meta = meta.model_copy(update={"metrics": metrics, "reference": reference})
    return TrainResult(model, meta, state.history, state.best_epoch + 1)


def _load_init_checkpoint(model, arch: str, path: str) -> None:
    """Start ``model`` from a tactile checkpoint of the same architecture: every tensor whose name and shape match
    (the output layer differs when the targets do). The checkpoint must have been built from the same config
    apart from its targets, or it is refused naming what differs."""
    from tactile.checkpoint import CheckpointError, read_manifest, read_weights

    folder = Path(path)
    try:
        meta = read_manifest(folder / "manifest.json")
        tensors = read_weights(folder / "model.safetensors")
    except (CheckpointError, OSError) as e:
        raise TrainError(f"init checkpoint {path}: {e}") from None
    if meta.arch != arch:
        raise TrainError(f"init checkpoint {path} is a {meta.arch}, not a {arch}")
    differ = {
        k: (meta.config.get(k), v)
        for k, v in model.config.items()
        if k not in ("num_targets", "lora_merged") and meta.config.get(k, v) != v
    }
    if differ:
        detail = ", ".join(f"{k} {a!r} there vs {b!r} here" for k, (a, b) in differ.items())
        raise TrainError(f"init checkpoint {path} has another model config ({detail})")
    own = model.state_dict()
    usable = {k: v for k, v in tensors.items() if k in own and own[k].shape == v.shape}
    if len(usable) < len(own) // 2:
        raise TrainError(f"init checkpoint {path}: only {len(usable)} of {len(own)} tensors fit this model")
    model.load_state_dict(usable, strict=False)
    model.init_checkpoint = str(folder.resolve())


def _parts_record(train_parts, val_parts) -> list[dict]:
    rec: dict[str, dict] = {}
    for kind, parts in (("train", train_parts), ("val", val_parts)):
        for folder, idx in parts:
            root = Path(folder.root).resolve()
            r = rec.setdefault(str(root), {"path": str(root), "sha256": _fingerprint(root), "train": [], "val": []})
            r[kind] = [int(i) for i in idx]
    return list(rec.values())


def _data_provenance(train_parts, val_parts) -> list[dict]:
    out: dict[str, dict] = {}
    for kind, parts in (("train_frames", train_parts), ("val_frames", val_parts)):
        for folder, idx in parts:
            root = Path(folder.root).resolve()
            r = out.setdefault(
                str(root),
                {
                    "path": str(root),
                    "sensor_id": folder.sensor_id,
                    "sha256": _fingerprint(root),
                    "frames": 0,
                    "train_frames": 0,
                    "val_frames": 0,
                    "targets": list(folder.present),
                },
            )
            r[kind] += len(idx)
            r["frames"] += len(idx)
    return list(out.values())
