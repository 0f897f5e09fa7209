"""``tactile-train``: train a registered architecture on TacTip sensor folders.

Writes a checkpoint folder (``model.safetensors`` + ``manifest.json``) and/or publishes it to the model
store. Bad input (an empty folder, a CSV without targets, frames that do not decode, a bad schedule) is
one line on stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import fields
from pathlib import Path

EXIT_USAGE = 2


def _arch_table() -> str:
    from tactile.models import list_models, model_info

    rows = []
    for name in list_models():
        info = model_info(name)
        rows.append(f"  {name:<18} {info['default_size']:>4} px  {info['description']}")
    return "registered architectures (--arch):\n" + "\n".join(rows)


def build_parser() -> argparse.ArgumentParser:
    from tactile.models import list_models
    from tactile.models.cnn import POOLS
    from tactile.targets import LOSSES

    p = argparse.ArgumentParser(
        prog="tactile-train",
        description="Train a tactile model (TacViT or the baseline CNN) on one or more TacTip sensor folders, "
        "validate on a held-back split with early stopping, and write a checkpoint or publish it to the model store.",
        epilog=_arch_table()
        + "\n\nunfreeze schedules (--unfreeze): comma-separated GROUP:EPOCH, cumulative. Groups: head, lora, blocksK "
        "(last K encoder blocks), all.\n  default: head:0,lora:2,blocks4:5,all:8 with --pretrained; all:0 from scratch."
        "\n\nexamples:\n  tactile-train --arch simple_cnn --data ../shared/data/tactip_real/cr_tactip --out runs/cnn"
        "\n  tactile-train --arch tacvit_s16_128 --data sensorA sensorB --publish tacvit-s --store /srv/store"
        "\n  tactile-train --resume runs/cnn --epochs 60",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--arch", choices=list_models(), metavar="NAME", help="architecture (see the list below)")
    p.add_argument("--data", nargs="+", metavar="DIR", help="sensor folders (targets*.csv + processed_images/)")
    p.add_argument("--out", metavar="CKPT_DIR", help="checkpoint folder (default runs/<arch>-<time> when publishing)")
    p.add_argument("--publish", metavar="NAME", help="publish the checkpoint to the model store under NAME")
    p.add_argument(
        "--store", metavar="DIR", help="model store root (default $TACTILE_STORE, else ~/.local/share/tactile/store)"
    )
    p.add_argument(
        "--alias", action="append", metavar="ALIAS", help="aliases to point at the published version (default: latest)"
    )
    p.add_argument("--parent", metavar="REF", help="the store version this model derives from (provenance)")
    p.add_argument("--epochs", type=int, help="maximum epochs (default 40)")
    p.add_argument("--batch-size", type=int, help="batch size (default 32)")
    p.add_argument("--lr", type=float, help="learning rate (default 1e-3; 3e-4 for a TacViT from scratch)")
    p.add_argument("--weight-decay", type=float, help="AdamW weight decay (default 0.01)")
    p.add_argument(
        "--val-fraction", type=float, default=0.2, help="held-back validation fraction per folder (default 0.2)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed for the split, initialisation and shuffling (default 0)")
    p.add_argument("--size", type=int, help="model input size in px (default: the architecture's)")
    p.add_argument(
        "--targets", help="comma-separated targets, e.g. z,Rx,Ry (default: every contact target the data labels)"
    )
    p.add_argument("--pretrained", metavar="PATH", help="local ViT snapshot folder to initialise the encoder from")
    p.add_argument(
        "--unfreeze", metavar="SCHEDULE", help="gradual unfreezing schedule, e.g. head:0,lora:2,blocks4:5,all:8"
    )
    p.add_argument("--precision", choices=["fp32", "bf16"], help="fp32, or bf16 autocast on CPU (default fp32)")
    p.add_argument("--patience", type=int, help="early-stopping patience in epochs (default 8)")
    p.add_argument(
        "--lr-schedule", choices=["plateau", "cosine"], help="plateau (default) or cosine annealing over --epochs"
    )
    p.add_argument("--warmup-epochs", type=float, help="linear LR warm-up before the cosine schedule (default 0)")
    p.add_argument("--grad-clip", type=float, help="clip the gradient norm to this (default off)")
    p.add_argument(
        "--lr-patience", type=int, help="halve the LR after this many epochs without improvement (default 3)"
    )
    p.add_argument(
        "--time-limit", type=float, metavar="MINUTES", help="stop after the epoch that would overrun this budget"
    )
    p.add_argument("--max-shift", type=int, help="random translation augmentation in px (default 0 = off)")
    p.add_argument(
        "--max-rotate",
        type=float,
        help="random turns of the skin up to this many degrees, (Rx, Ry) and (Fx, Fy) turned with it (default 0 = off)",
    )
    p.add_argument("--loss", choices=LOSSES, help="training loss on the normalised targets (default mse)")
    p.add_argument("--dropout", type=float, help="dropout of the CNN's FC layers / the TacViT head")
    p.add_argument("--lora-r", type=int, help="LoRA rank (TacViT; 0 = no adapters)")
    p.add_argument(
        "--pool",
        choices=POOLS,
        help="the CNN's down-sampling: max (default) or blurmax, an anti-aliased max-pool (Zhang 2019)",
    )
    p.add_argument("--resume", metavar="CKPT_DIR", help="continue the run whose resume state is in CKPT_DIR")
    p.add_argument("--limit", type=int, metavar="N", help="use only the first N frames of each folder")
    p.add_argument("--workers", type=int, default=0, help="DataLoader workers (default 0: frames are cached in memory)")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: all cores)")
    p.add_argument(
        "--device",
        default="cpu",
        help="cpu (default) or cuda[:N] on a GPU machine; the checkpoint is CPU-side either way",
    )
    p.add_argument("--no-merge", action="store_true", help="keep LoRA adapters unmerged in the checkpoint")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def _fail(msg: str) -> int:
    print(f"tactile-train: error: {msg}", file=sys.stderr)
    return EXIT_USAGE


def _epoch_line(epochs: int, spec):
    """Without progress bars (logs, CI), one line per epoch on stderr."""

    def line(rec: dict) -> None:
        maes = " ".join(f"{n} {v:.4g} {spec.units[n]}" for n, v in rec["val_mae"].items())
        print(
            f"epoch {rec['epoch']}/{epochs} loss {rec['train_loss']:.4f} val score {rec['val_score']:.4f} {maes} "
            f"({rec['seconds']:.0f} s, {rec['img_per_s']:.0f} img/s)",
            file=sys.stderr,
            flush=True,
        )

    return line


def run(args) -> int:
    from tactile.checkpoint import read_manifest, save_checkpoint
    from tactile.dataset import merged_target_spec, read_sensor_folder
    from tactile.models import model_info
    from tactile.preprocess import PreprocessParams
    from tactile.targets import TargetSpec, target
    from training.trainer import (
        TrainConfig,
        TrainError,
        _fingerprint,
        fit,
        load_folders,
        make_parts,
        read_resume_state,
    )

    # A run that could not be published (bad --publish, --alias, --store or --parent) fails before any frame is read.
    store = _open_store(args)
    _check_parent(args.parent, args.publish, store)
    resume_info = None
    if args.resume:
        resume_info, _ = read_resume_state(args.resume)
        cfg = TrainConfig(
            **{f.name: resume_info["cfg"][f.name] for f in fields(TrainConfig) if f.name in resume_info["cfg"]}
        )
        cfg.time_limit_s = cfg.threads = None  # budgets of the earlier invocation, not of the run
        for flag, value in (("arch", args.arch), ("pretrained", args.pretrained), ("size", args.size)):
            stored = {"arch": cfg.arch, "pretrained": cfg.pretrained, "size": resume_info["params"]["size"]}[flag]
            if value is not None and value != stored:
                raise TrainError(f"--{flag} {value} differs from the resumed run's {stored}; drop it when resuming")
        if args.data:
            raise TrainError("--data is taken from the resume state; drop it when resuming")
        # The run's own target spec and preprocessing: ranges observed on its frames must not be recomputed.
        spec = TargetSpec.model_validate(resume_info["spec"])
        params = PreprocessParams.model_validate(resume_info["params"])
        folders, train_parts, val_parts = [], [], []
        for rec in resume_info["data"]:
            f = read_sensor_folder(rec["path"], targets=spec.names, size=params.size)
            if rec.get("sha256") and _fingerprint(Path(rec["path"])) != rec["sha256"]:
                raise TrainError(f"{rec['path']} changed since the run started (content hash differs); start a new run")
            n_needed = max(rec["train"] + rec["val"]) + 1
            if len(f) < n_needed:
                raise TrainError(f"{rec['path']} has {len(f)} frames now; the resumed run used {n_needed}")
            folders.append(f)
            train_parts.append((f, rec["train"]))
            if rec["val"]:
                val_parts.append((f, rec["val"]))
        out_dir = Path(args.out or args.resume)
    else:
        if not args.arch or not args.data:
            raise TrainError("--arch and --data are required (or --resume CKPT_DIR)")
        if args.pretrained:
            from tactile.models.tacvit import read_snapshot_config

            if not args.arch.startswith("tacvit"):
                raise TrainError("--pretrained applies to TacViT architectures only")
            read_snapshot_config(args.pretrained)  # fail before reading any frames
        size = args.size or model_info(args.arch)["default_size"]
        spec_names = None
        if args.targets:
            spec_names = [t.strip() for t in args.targets.split(",") if t.strip()]
            for t in spec_names:
                try:
                    target(t)
                except ValueError as e:
                    raise TrainError(f"--targets: {e}") from None
        folders = load_folders(args.data, targets=spec_names, size=size, limit=args.limit)
        train_parts, val_parts = make_parts(folders, args.val_fraction, args.seed)
        cfg = TrainConfig(arch=args.arch, seed=args.seed, val_fraction=args.val_fraction, pretrained=args.pretrained)
        if args.out:
            out_dir = Path(args.out)
        elif args.publish:
            out_dir = Path("runs") / f"{args.arch}-{time.strftime('%Y%m%d-%H%M%S')}"
        else:
            raise TrainError("say where the model goes: --out CKPT_DIR and/or --publish NAME")
        model_cfg = dict(cfg.model)
        if args.dropout is not None:
            model_cfg["head_dropout" if args.arch.startswith("tacvit") else "dropout"] = args.dropout
        if args.lora_r is not None:
            if not args.arch.startswith("tacvit"):
                raise TrainError("--lora-r applies to TacViT architectures only")
            model_cfg["lora_r"] = args.lora_r
        if args.pool is not None:
            if not args.arch.startswith("simple_cnn"):
                raise TrainError("--pool applies to the CNN architectures (simple_cnn, simple_cnn_lite) only")
            model_cfg["pool"] = args.pool
        cfg.model = model_cfg
    flag_of = {"max_rotate_deg": "max-rotate"}  # config fields whose flag is not the field's own name
    for name, value in (
        ("epochs", args.epochs),
        ("batch_size", args.batch_size),
        ("lr", args.lr),
        ("weight_decay", args.weight_decay),
        ("unfreeze", args.unfreeze),
        ("precision", args.precision),
        ("patience", args.patience),
        ("max_shift", args.max_shift),
        ("max_rotate_deg", args.max_rotate),
        ("loss", args.loss),
        ("threads", args.threads),
        ("lr_patience", args.lr_patience),
        ("lr_schedule", args.lr_schedule),
        ("warmup_epochs", args.warmup_epochs),
        ("grad_clip", args.grad_clip),
        ("time_limit_s", args.time_limit * 60 if args.time_limit is not None else None),
    ):
        if value is not None:
            if resume_info is not None and name not in ("epochs", "patience", "threads", "time_limit_s"):
                raise TrainError(
                    f"--{flag_of.get(name, name.replace('_', '-'))} cannot change when resuming "
                    "(only --epochs, --patience, --threads, --time-limit)"
                )
            setattr(cfg, name, value)
    cfg.workers = args.workers
    cfg.device = args.device  # may change on resume: the resume state is device-free
    cfg.merge_lora = not args.no_merge
    cfg.progress = not args.no_progress
    cfg.out_dir = str(out_dir)

    if resume_info is None:
        spec = merged_target_spec(folders, spec_names)
        params = folders[0].preprocess  # the first folder's preprocessing at --size goes in the checkpoint
    print(
        f"tactile-train: {cfg.arch} on {sum(len(i) for _, i in train_parts)} train / "
        f"{sum(len(i) for _, i in val_parts)} val frames from {len(folders)} folder(s); targets {', '.join(spec.names)}; "
        f"{params.size} px; out {out_dir}",
        file=sys.stderr,
    )
    parent = args.parent or (resume_info.get("parent") if resume_info else None)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise TrainError(f"--out {out_dir}: cannot create the checkpoint folder ({e.strerror or e})") from None
    try:
        result = fit(
            cfg,
            train_parts,
            val_parts,
            spec,
            params,
            resume_from=args.resume,
            parent=parent,
            on_epoch=None if cfg.progress else _epoch_line(cfg.epochs, spec),
        )
    except KeyboardInterrupt:
        print(f"tactile-train: interrupted; continue with: tactile-train --resume {out_dir}", file=sys.stderr)
        return 130
    meta = result.meta
    if resume_info is not None:
        meta = meta.model_copy(
            update={"provenance": {**meta.provenance, "resumed_from": str(Path(args.resume).resolve())}}
        )
    save_checkpoint(result.model, meta, out_dir)
    maes = meta.metrics.get("val_mae") or meta.metrics.get("train_mae") or {}
    kind = "val" if meta.metrics.get("val_mae") else "train (no validation frames)"
    print(
        f"best epoch {result.best_epoch} of {meta.training['epochs_run']}; {kind} MAE: "
        + ", ".join(f"{n} {v:.4g} {spec.units[n]}" for n, v in maes.items())
    )
    print(f"checkpoint: {out_dir}")
    if store is not None:
        from model_store import StoreError
        from tactile.checkpoint import validate_checkpoint

        manifest = {"checkpoint": read_manifest(out_dir).model_dump(mode="json")}
        try:
            info = store.publish(
                args.publish,
                out_dir / "model.safetensors",
                manifest,
                parent=args.parent,
                aliases=tuple(args.alias or ("latest",)),
                validate=validate_checkpoint,
            )
        except StoreError as e:
            raise TrainError(f"publishing failed ({e}); the checkpoint is kept in {out_dir}") from None
        print(f"published {info.name}:{info.version} to {store.root}")
    return 0


def _open_store(args):
    """The model store ``--publish`` goes to, with the name, the aliases and the store folder checked by the store's
    own rules, so a run that could not be published fails before it trains. None without ``--publish``."""
    from training.trainer import TrainError

    if not args.publish:
        unused = [flag for flag, value in (("--alias", args.alias), ("--store", args.store)) if value]
        if unused:
            raise TrainError(f"{' and '.join(unused)} only apply with --publish NAME (nothing is published without it)")
        return None
    from model_store import (
        ModelStore,
        StoreError,
        check_alias,
        check_name,
        default_root,
    )

    try:
        check_name(args.publish, "model name")
        for alias in args.alias or ():
            check_alias(alias)
    except StoreError as e:
        raise TrainError(f"--publish: {e}") from None
    root = Path(args.store) if args.store else default_root()
    try:
        store = ModelStore(root)
    except StoreError as e:
        raise TrainError(f"--store: {e}") from None
    for d in (store.root / "models", store.root / ".tmp"):
        if not os.access(d, os.W_OK | os.X_OK):
            raise TrainError(f"--store: {d} is not writable; the model could not be published")
    return store


def _check_parent(parent: str | None, publish: str | None, store) -> None:
    """When publishing, ``--parent`` (NAME, NAME:ALIAS, NAME:VERSION, or a VERSION of the published model) must be in
    the store, as ``publish`` records it resolved. Without ``--publish`` it is provenance only, taken as given."""
    from training.trainer import TrainError

    if parent is None or store is None:
        return
    from model_store import StoreError

    ref = f"{publish}:{parent}" if parent.isdigit() else parent
    try:
        store.resolve(ref)
    except StoreError as e:
        raise TrainError(f"--parent {parent}: {e}") from None


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from tactile.checkpoint import CheckpointError
    from tactile.dataset import DatasetError
    from tactile.frames import FrameError
    from tactile.models.tacvit import PretrainedError
    from training.trainer import TrainError

    try:
        return run(args)
    except (DatasetError, CheckpointError, PretrainedError, TrainError, FrameError) as e:
        return _fail(str(e))
    except ImportError as e:
        return _fail(f"{e} (is the model store installed?)")


if __name__ == "__main__":
    sys.exit(main())
