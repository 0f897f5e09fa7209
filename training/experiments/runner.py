"""Running a whole study: data, tactile pretraining, every run unit, then tables, figures and the report.

Layout of ``OUT``::

    data/sim/sim_tip_<k>/        the simulated hand (generated once, reused; never committed)
    pretrained/tactile_mae/      the MAE-pretrained encoder (a ViTModel folder) + tactile_pretrain.json
    runs/<run id>/               metrics.json, errors.npz, predictions.csv (+ checkpoint/, not committed)
    tables.md|csv|json, table_<protocol>.md, figures/strip_*.png, figures/scatter_*.png, report.md, study.json
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from training.experiments.profiles import REAL_PROTOCOLS, Family, Profile
from training.experiments.protocols import (
    RunUnit,
    StudyData,
    execute_unit,
    filter_units,
    load_study_data,
    plan_units,
    read_metrics,
    resolve_device,
)

SIM_DIR = Path("data") / "sim"
PRETRAIN_DIR = Path("pretrained") / "tactile_mae"
SIM_PRETRAIN_DIR = Path("pretrained") / "sim_supervised"
CHECKPOINT_DIR = "checkpoint"


class StudyError(ValueError):
    """A study that cannot run as asked (missing snapshot, mismatched data, ...)."""


def default_real_root() -> Path:
    """``$TACTILE_REAL_DATA`` or ``../shared/data/tactip_real`` beside the repository."""
    env = os.environ.get("TACTILE_REAL_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "shared" / "data" / "tactip_real"


def _console():
    import sys

    from rich.console import Console

    # A log file (nohup) gets long lines instead of rich's 80-column wrapping.
    return Console(highlight=False, width=None if sys.stdout.isatty() else 220)


# -- data ---------------------------------------------------------------------------------------------


def ensure_sim_hand(profile: Profile, out: Path, console) -> list[Path]:
    """Generate the hand into ``out/data/sim`` unless a complete one with the same settings is there."""
    from training.experiments import simapi

    root = Path(out) / SIM_DIR
    marker = root / "hand.json"
    want = {"sensors": profile.sim.sensors, "per_sensor": profile.sim.per_sensor, "seed": profile.sim.seed}
    if marker.is_file():
        have = json.loads(marker.read_text())
        if have != want:
            raise StudyError(
                f"{root} holds a hand generated with {have}, but profile {profile.name!r} wants {want}; "
                "use another --out or delete that folder"
            )
        dirs = sorted(p for p in root.iterdir() if p.is_dir() and (p / "targets_images.csv").is_file())
        if len(dirs) == profile.sim.sensors:
            console.print(f"simulated hand: reusing {len(dirs)} fingertips in {root}")
            return dirs
    console.print(
        f"simulated hand: generating {profile.sim.sensors} fingertips × {profile.sim.per_sensor} frames "
        f"(seed {profile.sim.seed}) into {root}"
    )
    t0 = time.time()
    root.mkdir(parents=True, exist_ok=True)
    dirs = simapi.generate_hand(root, profile.sim.sensors, profile.sim.per_sensor, profile.sim.seed)
    if len(dirs) != profile.sim.sensors:
        raise StudyError(f"the simulator wrote {len(dirs)} sensor folders into {root}, expected {profile.sim.sensors}")
    marker.write_text(json.dumps(want))
    console.print(f"simulated hand: done in {time.time() - t0:.0f} s")
    return dirs


def find_real_sensors(profile: Profile, real_root: Path | None, console) -> list[Path]:
    if real_root is None:
        console.print(
            f"[yellow]real sensors: no real-data folder given — skipping the real-sensor protocols "
            f"({', '.join(REAL_PROTOCOLS)})[/yellow]"
        )
        return []
    if not Path(real_root).is_dir():
        console.print(
            f"[yellow]real sensors: {real_root} is absent — skipping the real-sensor protocols "
            f"({', '.join(REAL_PROTOCOLS)})[/yellow]"
        )
        return []
    dirs = [Path(real_root) / s for s in profile.real.sensors]
    missing = [d for d in dirs if not d.is_dir()]
    if missing:
        console.print(
            f"[yellow]real sensors: {', '.join(map(str, missing))} absent — skipping the real-sensor protocols[/yellow]"
        )
        return []
    return dirs


# -- training adapter ---------------------------------------------------------------------------------


def train_family(
    *,
    family: Family,
    train_parts,
    val_parts,
    spec,
    size: int,
    init: Path | None,
    device: str,
    seed: int,
    run_dir: Path,
    on_epoch=None,
    threads: int | None = None,
):
    """Train one model of ``family`` with the project's trainer; saves its checkpoint in ``run_dir``'s sibling
    staging folder and returns ``(model, info)``."""
    from training.trainer import TrainConfig, fit

    model_cfg = {k: v for k, v in family.config.items() if k not in {"image_size", "num_targets"}}
    known = set(TrainConfig.__dataclass_fields__)
    unknown = set(family.train) - known
    if unknown:
        raise StudyError(f"family {family.key!r}: unknown training settings {sorted(unknown)}")
    # "simsup" starts from a tactile checkpoint of the same architecture; "tactile" / "imagenet" from a ViT snapshot.
    from_checkpoint = family.init == "simsup"
    cfg = TrainConfig(
        arch=family.arch,
        model=model_cfg,
        pretrained=str(init) if init and not from_checkpoint else None,
        init_checkpoint=str(init) if init and from_checkpoint else None,
        seed=seed,
        progress=False,
        reference_frames=200,
        threads=threads,
        device=device,
        **family.train,
    )
    params = train_parts[0][0].preprocess.with_overrides(size=size)
    result = fit(cfg, train_parts, val_parts, spec, params, on_epoch=on_epoch)
    h = result.history
    info = {
        "best_epoch": result.best_epoch,
        "epochs_run": len(h),
        "val_mae": result.meta.metrics.get("val_mae"),
        "history": [
            {k: r[k] for k in ("epoch", "train_loss", "val_score", "seconds", "img_per_s") if k in r} for r in h
        ],
        "config": {k: v for k, v in asdict(cfg).items() if k not in {"out_dir", "progress"}},
        "pretrained": result.meta.pretrained,
    }
    return result.model, info, result.meta


# -- the study ----------------------------------------------------------------------------------------


@dataclass
class StudyOptions:
    out: Path
    force: bool = False
    only: str | None = None
    real_root: Path | None = None
    pretrained: Path | None = None  # ImageNet snapshot for families with init="imagenet"
    publish_best: str | None = None
    publish_from: str = "sim/Tr5-Te1/*"
    store: Path | None = None
    save_checkpoints: bool = True
    threads: int | None = None
    # The training seed (initialisation, batch order, augmentation), apart from the profile seed that fixes the data
    # and splits: a second study with another training seed on the same frames measures run-to-run spread.
    # None = the profile seed.
    train_seed: int | None = None


def ensure_pretrained_encoder(
    profile: Profile,
    out: Path,
    sim_dirs: Sequence[Path],
    real_dirs: Sequence[Path],
    force: bool,
    console,
    threads: int | None = None,
) -> Path:
    from tactile.models import model_info
    from training.pretrain import PretrainConfig, pretrain

    target = Path(out) / PRETRAIN_DIR
    if (target / "config.json").is_file() and not force:
        _check_encoder_matches(profile, target, real_dirs)
        console.print(f"tactile pretraining: reusing {target}")
        return target
    fam = next(f for f in profile.families if f.init == "tactile")
    # The encoder must have the exact shape of the family's TacViT (preset defaults + the family's overrides).
    cfg = {**model_info(fam.arch)["config"], **fam.config}
    arch = {
        "patch_size": cfg["patch_size"],
        "hidden_size": cfg["hidden_size"],
        "num_hidden_layers": cfg["num_layers"],
        "num_attention_heads": cfg["num_heads"],
        "intermediate_size": cfg.get("intermediate_size") or 4 * cfg["hidden_size"],
    }
    p = profile.pretrain
    pc = PretrainConfig(
        out=target,
        size=profile.size_of(fam),
        sim_fingertips=p.sim_fingertips,
        frames_per_fingertip=p.frames_per_fingertip,
        real=list(real_dirs) if p.use_real else [],
        real_limit=profile.real.limit,
        split_seed=profile.seed,
        test_fraction=profile.splits.test_fraction,
        val_fraction=profile.splits.val_fraction,
        exclude=list(sim_dirs),
        epochs=p.epochs,
        batch_size=p.batch_size,
        lr=p.lr,
        mask_ratio=p.mask_ratio,
        norm_pix_loss=p.norm_pix_loss,
        arch=arch,
        seed=profile.seed,
        progress=True,
        threads=threads,
    )
    console.print(
        f"tactile pretraining: MAE on {p.sim_fingertips} random fingertips × {p.frames_per_fingertip} frames"
        f"{' + real train/val frames' if pc.real else ''}, {p.epochs} epochs → {target}"
    )
    meta = pretrain(pc)
    h = meta["history"]
    console.print(
        f"tactile pretraining: held-out reconstruction loss {h[0]['heldout_loss']:.4f} → "
        f"{h[-1]['heldout_loss']:.4f} in {meta['seconds']['total']:.0f} s"
    )
    return target


def sim_pretrain_dir(profile: Profile, family: Family) -> Path:
    """Where ``family``'s supervised sim pretraining goes, relative to the study folder: the profile's first family
    that starts from one gets ``SIM_PRETRAIN_DIR`` (the layout of every study before 2026-12-24), every other one
    its own folder beside it, since each architecture needs its own."""
    first = next(f for f in profile.families if f.init == "simsup")
    return SIM_PRETRAIN_DIR if family.key == first.key else SIM_PRETRAIN_DIR.with_name(f"sim_supervised-{family.key}")


def ensure_sim_pretrained(
    profile: Profile, out: Path, console, threads: int | None = None, family: Family | None = None
) -> Path:
    """Supervised pretraining on many random simulated fingertips for ``family`` (default: the profile's first
    family that starts from it), in its own architecture."""
    from training.sim_pretrain import SimPretrainConfig, sim_pretrain

    fam = family or next(f for f in profile.families if f.init == "simsup")
    sp = profile.sim_pretrain
    cfg = SimPretrainConfig(
        arch=fam.arch,
        model=dict(fam.config),
        size=profile.size_of(fam),
        fingertips=sp.sim_fingertips,
        frames_per_fingertip=sp.frames_per_fingertip,
        epochs=sp.epochs,
        batch_size=sp.batch_size,
        lr=sp.lr,
        threads=threads,
    )
    target = Path(out) / sim_pretrain_dir(profile, fam)
    console.print(
        f"supervised sim pretraining of {fam.key} ({fam.arch}): {sp.sim_fingertips} random fingertips x "
        f"{sp.frames_per_fingertip} labelled frames, {sp.epochs} epochs -> {target}"
    )
    t0 = time.time()
    sim_pretrain(target, cfg, progress=False)
    console.print(f"supervised sim pretraining: ready in {time.time() - t0:.0f} s")
    return target


def _check_encoder_matches(profile: Profile, target: Path, real_dirs: Sequence[Path]) -> None:
    """A reused encoder must have been pretrained on exactly the real train+val frames this study's split leaves:
    with another frame limit or split its frames could include this study's test frames."""
    from tactile.dataset import read_sensor_folder
    from training.experiments.splits import sensor_split
    from training.pretrain import load_meta

    meta = load_meta(target)
    split = meta.get("real_split", {})
    want = {
        "seed": profile.seed,
        "test_fraction": profile.splits.test_fraction,
        "val_fraction": profile.splits.val_fraction,
    }
    have = {k: split.get(k) for k in want}
    problems = []
    if meta.get("real") and have != want:
        problems.append(f"its real split was {have}, this study's is {want}")
    for d in real_dirs if profile.pretrain and profile.pretrain.use_real else []:
        n = len(read_sensor_folder(d, targets=("z",), limit=profile.real.limit))
        sid = Path(d).name
        expected = len(
            sensor_split(n, sid, profile.seed, profile.splits.test_fraction, profile.splits.val_fraction).trainval
        )
        got = (meta.get("real") or {}).get(sid, {}).get("frames")
        if got != expected:
            problems.append(f"it used {got} frames of {sid}, this study's train+val split has {expected}")
    if problems:
        raise StudyError(
            f"the pretrained encoder in {target} does not match this study ({'; '.join(problems)}): its "
            "frames could include test frames. Re-run with --force or delete that folder"
        )


def _unit_cost(unit: RunUnit, profile: Profile, data: StudyData) -> float:
    """A rough relative training cost (frames × epochs × model factor) for the ETA."""
    fam = profile.family(unit.family)
    frames = sum(len(data.splits[s].train) for s in unit.train_sensors)
    factor = 1.0 if fam.role == "cnn" else 1.7  # measured: CNN 226 img/s, the CPU TacViT 135 img/s at 64 px
    return frames * fam.train.get("epochs", 40) * factor * (profile.size_of(fam) / 64) ** 2


def run_study(profile: Profile, opts: StudyOptions) -> dict:
    import torch

    console = _console()
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    if opts.threads:
        torch.set_num_threads(opts.threads)
    t_start = time.time()
    device = resolve_device(profile.device)
    if any(f.init == "imagenet" for f in profile.families):
        if opts.pretrained is None:
            raise StudyError(
                f"profile {profile.name!r} initialises TacViT from an ImageNet ViT snapshot: pass "
                "--pretrained PATH (a local google/vit-base-patch16-224 folder); nothing is downloaded"
            )
        from tactile.models.tacvit import read_snapshot_config

        read_snapshot_config(opts.pretrained)  # a clear error now, not after hours of other runs
    if opts.publish_best:
        _check_publish_target(profile, opts)  # a bad name or store fails now, not after every run has trained

    sim_dirs = ensure_sim_hand(profile, out, console)
    real_dirs = find_real_sensors(profile, opts.real_root, console)
    data = load_study_data(profile, sim_dirs, real_dirs)
    sim_ids = [s for s, d in data.domain.items() if d == "sim"]
    real_ids = [s for s, d in data.domain.items() if d == "real"]
    units = plan_units(profile, sim_ids, real_ids)
    selected = filter_units(units, opts.only)
    if opts.only and not selected:
        raise StudyError(f"--only {opts.only!r} matches none of the {len(units)} runs (e.g. {units[0].id})")
    todo = [u for u in selected if opts.force or not u.done(out)]
    skipped = len(selected) - len(todo)

    init_paths: dict[str, Path | None] = {"imagenet": opts.pretrained}
    pretrain_meta = None
    if profile.pretrain is not None and any(profile.family(u.family).init == "tactile" for u in selected):
        if (
            any(profile.family(u.family).init == "tactile" for u in todo)
            or (out / PRETRAIN_DIR / "config.json").is_file()
        ):
            init_paths["tactile"] = ensure_pretrained_encoder(
                profile, out, sim_dirs, real_dirs, opts.force and bool(todo), console, opts.threads
            )
    for fam in (f for f in profile.families if f.init == "simsup"):
        target = out / sim_pretrain_dir(profile, fam)
        if profile.sim_pretrain is not None and any(u.family == fam.key for u in todo):
            init_paths[fam.init_key] = ensure_sim_pretrained(profile, out, console, opts.threads, fam)
        elif (target / "model.safetensors").is_file():
            init_paths[fam.init_key] = target
    if (out / PRETRAIN_DIR).is_dir():
        from training.pretrain import load_meta

        pretrain_meta = load_meta(out / PRETRAIN_DIR) or None

    console.print(
        f"[bold]{profile.name}[/bold]: {len(units)} runs planned, {len(selected)} selected, "
        f"{skipped} already finished, {len(todo)} to run (device {device})"
    )
    failed: list[dict] = []
    done_now = _run_units(todo, profile, data, out, init_paths, device, opts, console, failed)

    metrics = read_metrics(out)
    outputs = finish_outputs(
        profile,
        units,
        out,
        metrics,
        pretrain_meta,
        {
            "device": device,
            "cpu_count": os.cpu_count(),
            "wall_s": time.time() - t_start,
            "runs_done_now": done_now,
            "runs_skipped": skipped,
            "real_sensors": real_ids,
            "failed": failed,
        },
    )
    if opts.publish_best:
        outputs["published"] = publish_best(profile, units, out, metrics, opts, console)
    console.print(f"wrote {out / 'report.md'} ({time.time() - t_start:.0f} s)")
    if failed:
        console.print(f"[red]{len(failed)} run(s) failed: {', '.join(f['id'] for f in failed)}[/red]")
    return outputs


def _run_units(todo, profile, data, out, init_paths, device, opts, console, failed: list) -> int:
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    if not todo:
        return 0
    done = 0
    costs = {u.id: _unit_cost(u, profile, data) for u in todo}
    total_cost = sum(costs.values())
    done_cost, t0 = 0.0, time.time()
    columns = [
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.fields[count]}"),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
    ]
    with Progress(*columns, console=console, transient=False) as bar:
        # The bar counts cost units (frames × epochs) so its ETA weighs a Tr4 ViT run more than a Tr1 CNN one.
        task = bar.add_task("study", total=total_cost, count=f"0/{len(todo)} runs")
        runs_task = bar.add_task("runs", total=len(todo), count="", visible=True)
        for i, u in enumerate(todo, 1):
            if not opts.force and u.done(out):  # finished meanwhile by another invocation on the same folder
                console.print(f"[{i}/{len(todo)}] {u.id} finished meanwhile elsewhere; skipped")
                done_cost += costs[u.id]
                bar.update(task, completed=done_cost, count=f"{i}/{len(todo)} runs")
                bar.update(runs_task, advance=1)
                continue
            bar.update(task, description=f"{u.id}")
            t_u = time.time()

            def on_epoch(rec, _u=u):
                bar.update(
                    runs_task,
                    description=f"epoch {rec['epoch']} loss {rec['train_loss']:.4f} "
                    f"val {rec.get('val_score', float('nan')):.4f}",
                )

            def train_fn(**kw):
                if opts.train_seed is not None:
                    kw["seed"] = opts.train_seed
                model, info, meta = train_family(**kw, on_epoch=on_epoch, threads=opts.threads)
                info = {**info, "seed": kw["seed"]}
                if opts.save_checkpoints:
                    _stash_checkpoint(model, meta, out, u)
                return model, info

            try:
                execute_unit(u, profile, data, out, train_fn, init_paths, device)
            except Exception as e:  # one failed run must not cost the others; it shows up as missing
                import traceback

                failed.append({"id": u.id, "error": f"{type(e).__name__}: {e}"})
                console.print(f"[red][{i}/{len(todo)}] {u.id} FAILED: {type(e).__name__}: {e}[/red]")
                console.print(traceback.format_exc())
                bar.update(runs_task, advance=1)
                continue
            _move_checkpoint(out, u)
            done += 1
            done_cost += costs[u.id]
            bar.update(task, completed=done_cost, count=f"{i}/{len(todo)} runs")
            bar.update(runs_task, advance=1)
            elapsed = time.time() - t0
            eta = elapsed / done_cost * (total_cost - done_cost) if done_cost else float("nan")
            m = json.loads((u.dir(out) / "metrics.json").read_text())
            maes = "; ".join(
                f"{e['test_sensor']}: " + " ".join(f"{k} {v:.3g}" for k, v in e["mae"].items() if v is not None)
                for e in m["evaluations"][:2]
            )
            console.print(
                f"[{i}/{len(todo)}] {u.id} done in {time.time() - t_u:.0f} s (best epoch "
                f"{m['train'].get('best_epoch')}/{m['train'].get('epochs_run')}) — {maes} — elapsed "
                f"{elapsed / 60:.1f} min, ETA {eta / 60:.1f} min"
            )
    return done


def _staging(out: Path, u: RunUnit) -> Path:
    return Path(out) / ".staging" / u.id


def _stash_checkpoint(model, meta, out: Path, u: RunUnit) -> None:
    from tactile.checkpoint import save_checkpoint

    save_checkpoint(model, meta, _staging(out, u) / CHECKPOINT_DIR)


def _move_checkpoint(out: Path, u: RunUnit) -> None:
    """The checkpoint goes into the run folder only after metrics.json is there (the run is complete)."""
    import shutil

    src = _staging(out, u) / CHECKPOINT_DIR
    if src.is_dir():
        dst = u.dir(out) / CHECKPOINT_DIR
        if dst.exists():
            shutil.rmtree(dst)
        os.replace(src, dst)


def finish_outputs(
    profile: Profile,
    units: Sequence[RunUnit],
    out: Path,
    metrics: list[dict],
    pretrain_meta,
    run_info: dict,
    before: Path | None = None,
) -> dict:
    from training.experiments.plots import write_plots
    from training.experiments.report import write_report
    from training.experiments.tables import build_tables, write_tables

    tables = build_tables(profile, units, metrics)
    written = write_tables(tables, out)
    figs = write_plots(profile, units, out, list(tables))
    report = write_report(profile, tables, out, run_info, pretrain_meta, before)
    study = {
        "profile": _profile_dict(profile),
        "run_info": run_info,
        "runs_planned": [u.id for u in units],
        "runs_finished": sorted(m["id"] for m in metrics if m["id"] in {u.id for u in units}),
    }
    (Path(out) / "study.json").write_text(json.dumps(study, indent=2, default=str))
    return {"tables": tables, "files": [str(p) for p in written + figs + [report]]}


def _profile_dict(profile: Profile) -> dict:
    return json.loads(json.dumps(asdict(profile), default=str))


# -- publishing ---------------------------------------------------------------------------------------


def _published_name(opts: StudyOptions, family_key: str) -> str:
    return f"{opts.publish_best}-{family_key.replace('_', '-')}"


def _check_publish_target(profile: Profile, opts: StudyOptions) -> None:
    """``--publish-best``'s names (one per family) and ``--store`` by the store's own rules, before any work."""
    if not opts.store:
        raise StudyError("--publish-best needs --store DIR (the model store to publish into)")
    from model_store import ModelStore, StoreError, check_name

    try:
        for fam in profile.families:
            check_name(_published_name(opts, fam.key), "model name")
        ModelStore(opts.store)
    except StoreError as e:
        raise StudyError(f"--publish-best {opts.publish_best} --store {opts.store}: {e}") from None


def publish_best(
    profile: Profile, units: Sequence[RunUnit], out: Path, metrics: list[dict], opts: StudyOptions, console
) -> list[dict]:
    """Per family, the finished run matching ``publish_from`` with the lowest mean normalised test MAE,
    published as ``<NAME>-<family>`` with its test metrics in the manifest."""
    from fnmatch import fnmatch

    from model_store.store import ModelStore
    from tactile.checkpoint import MANIFEST_FILE, WEIGHTS_FILE

    store = ModelStore(opts.store)
    published = []
    by_id = {m["id"]: m for m in metrics}
    for fam in profile.families:
        cands = []
        for u in units:
            m = by_id.get(u.id)
            if m is None or u.family != fam.key or not fnmatch(u.id, opts.publish_from):
                continue
            ck = u.dir(out) / CHECKPOINT_DIR
            if not (ck / WEIGHTS_FILE).is_file():
                continue
            scores = []
            for e in m["evaluations"]:
                for t, v in e["mae"].items():
                    lo, hi = m["ranges"][t]
                    if v is not None:
                        scores.append(v / ((hi - lo) / 2))
            cands.append((float(np.mean(scores)) if scores else float("inf"), u, m, ck))
        if not cands:
            console.print(
                f"[yellow]publish: no finished run with a checkpoint matches {opts.publish_from!r} for "
                f"{fam.key}[/yellow]"
            )
            continue
        score, u, m, ck = min(cands, key=lambda c: c[0])
        manifest = json.loads((ck / MANIFEST_FILE).read_text())
        manifest["checkpoint"]["metrics"] = {
            **manifest["checkpoint"].get("metrics", {}),
            "experiment": {
                "run_id": u.id,
                "profile": profile.name,
                "test_score_normalised": score,
                "evaluations": m["evaluations"],
            },
        }
        name = _published_name(opts, fam.key)
        info = store.publish(name, ck / WEIGHTS_FILE, manifest)
        console.print(f"published {u.id} as {name}:{info.version}")
        published.append({"name": name, "version": info.version, "run": u.id})
    return published
