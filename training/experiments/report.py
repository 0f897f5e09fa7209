"""``report.md``: our numbers beside the paper's, and where we are worse, all computed from the tables.

Every comparison sentence is generated from the numbers (nothing is written by hand), so the report
cannot claim what the data does not show.
"""

from __future__ import annotations

import json
import math
import platform
from pathlib import Path

from training.experiments.profiles import REAL_CROSS, REAL_OWN, TR1_TE1, TR4_TEU, TR5_TE1, Profile
from training.experiments.tables import _fmt, table_markdown

# The paper's Tr4-TeU mean MAE over the five held-out fingertips (TacViT = ViT-B/16, ImageNet init).
PAPER_TR4_TEU = {
    "tacvit": {"z": 0.080, "Rx": 2.71, "Ry": 1.83, "Fx": 0.18, "Fy": 0.16, "Fz": 0.43},
    "cnn": {"z": 0.212, "Rx": 5.77, "Ry": 4.70, "Fx": 0.39, "Fy": 0.43, "Fz": 0.82},
}


def _ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or b == 0 or not (math.isfinite(a) and math.isfinite(b)):
        return None
    return a / b


def _vit_families(t: dict) -> list[str]:
    return [f for f in t["families"] if f != t["baseline"]]


def _paper_section(t: dict) -> list[str]:
    labels = t["family_labels"]
    base = t["baseline"]
    vits = _vit_families(t)
    targets = [tg for tg in t["targets"] if tg in PAPER_TR4_TEU["cnn"]]
    head = ["target", "paper TacViT", "paper CNN", "paper TacViT/CNN"]
    for f in vits:
        head.append(f"ours {labels[f]}")
    if base:
        head.append(f"ours {labels[base]}")
    for f in vits:
        head.append(f"ours {labels[f]}/CNN")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for tg in targets:
        pv, pc = PAPER_TR4_TEU["tacvit"][tg], PAPER_TR4_TEU["cnn"][tg]
        row = [f"{tg} ({t['units'][tg]})", _fmt(pv), _fmt(pc), _fmt(pv / pc)]
        row += [_fmt(t["mean"][f][tg]) for f in vits]
        if base:
            row.append(_fmt(t["mean"][base][tg]))
        row += [_fmt(t["ratio_to_cnn"].get(f, {}).get(tg)) for f in vits]
        lines.append("| " + " | ".join(row) + " |")
    lines.append("")

    # Plain statements, computed.
    for f in vits + ([base] if base else []):
        paper_key = "cnn" if f == base else "tacvit"
        worse = []
        for tg in targets:
            r = _ratio(t["mean"][f][tg], PAPER_TR4_TEU[paper_key][tg])
            if r is not None and r > 1:
                worse.append(f"{tg} {r:.1f}×")
        if worse:
            lines.append(
                f"- Our {labels[f]} is worse than the paper's {'CNN' if f == base else 'TacViT'} on "
                f"{len(worse)} of {len(targets)} targets (our MAE / paper MAE: {', '.join(worse)})."
            )
        else:
            lines.append(
                f"- Our {labels[f]} is at or below the paper's {'CNN' if f == base else 'TacViT'} "
                f"MAE on every target with a result."
            )
    if base:
        for f in vits:
            wins = [tg for tg in t["targets"] if (r := t["ratio_to_cnn"].get(f, {}).get(tg)) is not None and r < 1]
            losses = [tg for tg in t["targets"] if (r := t["ratio_to_cnn"].get(f, {}).get(tg)) is not None and r >= 1]
            lines.append(
                f"- On the unseen fingertip our {labels[f]} beats our CNN on {len(wins)} of {len(wins) + len(losses)} "
                f"targets"
                + (f" ({', '.join(wins)})" if wins else "")
                + (f"; it is worse on {', '.join(losses)}." if losses else ".")
                + " The paper's TacViT beat its CNN on all six."
            )
    return lines


def _gap_section(tables: dict) -> list[str]:
    """The paper's claim in one number per family: how much worse the unseen fingertip is than a seen one."""
    if TR4_TEU not in tables or TR5_TE1 not in tables:
        return []
    a, b = tables[TR4_TEU], tables[TR5_TE1]
    fams = [f for f in a["families"] if f in b["families"]]
    targets = [tg for tg in a["targets"] if tg in b["targets"]]
    if not fams or not targets:
        return []
    lines = [
        "## Generalisation gap: Tr4-TeU mean MAE / Tr5-Te1 mean MAE",
        "",
        "The same test frames, with and without their fingertip in the training set (1 = no loss on the "
        "unseen fingertip).",
        "",
        "| family | " + " | ".join(targets) + " |",
        "|---|" + "---|" * len(targets),
    ]
    for f in fams:
        lines.append(
            f"| {a['family_labels'][f]} | "
            + " | ".join(_fmt(_ratio(a["mean"][f][tg], b["mean"][f][tg])) for tg in targets)
            + " |"
        )
    lines.append("")
    return lines


def _pretrain_section(tables: dict, pretrain_meta: dict | None) -> list[str]:
    if not pretrain_meta:
        return []
    h = pretrain_meta.get("history", [])
    lines = ["## Tactile self-supervised pretraining", ""]
    fr = pretrain_meta.get("frames", {})
    lines.append(
        f"MAE ({pretrain_meta.get('mask_ratio')} of patches masked) on {fr.get('train')} unlabelled frames "
        f"({fr.get('sim')} from {pretrain_meta.get('sim_fingertips')} random simulated fingertips, none of them the "
        f"hand's; {fr.get('real')} real frames from the real sensors' train+val splits, their test splits excluded), "
        f"{pretrain_meta.get('epochs')} epochs, {pretrain_meta.get('seconds', {}).get('total')} s."
    )
    if len(h) >= 3 and all(e.get("heldout_loss") is not None for e in h):
        l0, l1, ln = h[0]["heldout_loss"], h[1]["heldout_loss"], h[-1]["heldout_loss"]
        if l0 > 0 and l1 > 0:
            lines += [
                "",
                f"Held-out reconstruction loss: {l0:.4f} at initialisation, {l1:.4f} after epoch 1 "
                f"({(l0 - l1) / l0:.0%} lower), {ln:.4f} after epoch {h[-1]['epoch']} ({(l1 - ln) / l1:.1%} lower "
                f"than after epoch 1).",
            ]
            base = pretrain_meta.get("mean_frame_loss")
            norm = bool(pretrain_meta.get("norm_pix_loss"))
            target = "per-patch normalised pixels" if norm else "raw pixels"
            if base is not None and math.isfinite(base) and base > 0:
                lines.append(
                    f"The targets are {target}. Reconstructing every masked patch as the training frames' "
                    f"mean target there scores {base:.4f}; the final loss is {ln / base:.0%} of that"
                    + (" — the encoder has learnt little beyond the frames' mean layout." if ln > 0.9 * base else ".")
                )
            if (l1 - ln) / l1 < 0.02:
                nxt = (
                    "a lower mask ratio, larger frames (at 64 px a pin is 1–2 pixels) or a feature target"
                    if norm
                    else "per-patch-normalised targets, longer training or a lower mask ratio"
                )
                lines.append(
                    f"After the first epoch the loss barely moved ({(l1 - ln) / l1:.1%} over "
                    f"{h[-1]['epoch'] - 1} more epochs). Next things to try: {nxt}."
                )
    if h:
        lines += ["", "| epoch | train loss | held-out reconstruction loss |", "|---|---|---|"]
        for e in h:
            lines.append(
                f"| {e['epoch']} | {_fmt(e['train_loss'], 4) if e['train_loss'] is not None else MISSING_} | "
                f"{_fmt(e['heldout_loss'], 4)} |"
            )
    lines.append("")
    for proto in (TR4_TEU, REAL_CROSS):
        t = tables.get(proto)
        if not t or "tacvit" not in t["families"] or "tacvit_pt" not in t["families"]:
            continue
        parts = []
        for tg in t["targets"]:
            r = _ratio(t["mean"]["tacvit_pt"][tg], t["mean"]["tacvit"][tg])
            if r is not None:
                parts.append(f"{tg} {r:.2f}")
        better = sum(1 for p in parts if float(p.split()[1]) < 1)
        lines.append(
            f"- {proto}: pretrained / from-scratch TacViT mean MAE: {', '.join(parts)} "
            f"(pretraining helps on {better} of {len(parts)} targets)."
        )
    lines.append("")
    return lines


def _constant_section(tables: dict, out: Path) -> list[str]:
    """Each family's mean MAE against predicting one constant (the test frames' own mean) for every frame:
    a ratio near 1 means the model has learnt next to nothing about that target."""
    import numpy as np

    from training.experiments.protocols import read_metrics

    truths: dict[tuple[str, str], dict[str, np.ndarray]] = {}
    for m in read_metrics(out):
        path = Path(out) / "runs" / m["id"] / "errors.npz"
        if not path.is_file():
            continue
        z = np.load(path)
        for e in m["evaluations"]:
            key = (e["protocol"], e["test_sensor"])
            if key in truths or f"{e['test_sensor']}__true" not in z:
                continue
            true = z[f"{e['test_sensor']}__true"]
            truths[key] = {t: true[:, j] for j, t in enumerate(m["targets"])}
    lines: list[str] = []
    for proto in (TR4_TEU, REAL_CROSS):
        t = tables.get(proto)
        if not t:
            continue
        base = {}
        for tg in t["targets"]:
            vals = []
            for s in t["sensors"]:
                y = truths.get((proto, s), {}).get(tg)
                if y is not None and np.isfinite(y).any():
                    y = y[np.isfinite(y)]
                    vals.append(float(np.mean(np.abs(y - y.mean()))))
            base[tg] = float(np.mean(vals)) if vals else None
        if not any(v for v in base.values()):
            continue
        if not lines:
            lines += [
                "## Against a constant prediction",
                "",
                "Mean MAE divided by the MAE of predicting, for every test frame, the mean of that fingertip's "
                "test labels (an oracle constant): near 1 = the model has learnt next to nothing about the "
                "target; the lower the better.",
                "",
            ]
        lines += [
            f"{proto}:",
            "",
            "| family | " + " | ".join(t["targets"]) + " |",
            "|---|" + "---|" * len(t["targets"]),
        ]
        lines.append("| constant MAE | " + " | ".join(_fmt(base[tg]) for tg in t["targets"]) + " |")
        for f in t["families"]:
            lines.append(
                f"| {t['family_labels'][f]} | "
                + " | ".join(_fmt(_ratio(t["mean"][f][tg], base[tg])) for tg in t["targets"])
                + " |"
            )
        lines.append("")
    return lines


def _before_section(tables: dict, before: Path) -> list[str]:
    """Each protocol's mean MAE per family in an earlier study (``before``'s tables.json) beside this one's, with
    the paper's Tr4-TeU numbers, and TacViT / CNN before and now: what changing the recipe bought."""
    try:
        old = json.loads((Path(before) / "tables.json").read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"--before {before}: cannot read its tables.json ({e})") from None
    lines = [
        f"## Before and after: against `{before}`",
        "",
        "Mean MAE over the test fingertips, per protocol: the earlier study's families, then this one's (same "
        "protocols, splits and seeds when both come from the same profile's data), and each TacViT family's "
        "MAE / the CNN's of the same study.",
        "",
    ]
    for proto, t in tables.items():
        o = old.get(proto)
        targets = [tg for tg in t["targets"] if o and tg in o["targets"]]
        # Targets come from finished runs: a protocol that a study run with --only skipped has none.
        if not targets:
            continue
        lines += [f"{proto}:", "", "| | " + " | ".join(targets) + " |", "|---|" + "---|" * len(targets)]
        if proto == TR4_TEU:
            for key, name in (("tacvit", "paper TacViT"), ("cnn", "paper CNN")):
                lines.append(f"| {name} | " + " | ".join(_fmt(PAPER_TR4_TEU[key].get(tg)) for tg in targets) + " |")
        for tag, tt in (("before", o), ("now", t)):
            for f in tt["families"]:
                cells = [_fmt((tt["mean"].get(f) or {}).get(tg)) for tg in targets]
                lines.append(f"| {tag}: {tt['family_labels'][f]} | " + " | ".join(cells) + " |")
        for tag, tt in (("before", o), ("now", t)):
            for f in _vit_families(tt):
                cells = [_fmt((tt["ratio_to_cnn"].get(f) or {}).get(tg)) for tg in targets]
                lines.append(f"| {tag}: {tt['family_labels'][f]} / CNN | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


MISSING_ = "—"


def write_report(
    profile: Profile,
    tables: dict,
    out: Path,
    run_info: dict,
    pretrain_meta: dict | None,
    before: Path | None = None,
) -> Path:
    out = Path(out)
    lines = [
        f"# Experiment report — profile `{profile.name}`",
        "",
        f"{profile.description}.",
        "",
        "Generated by `tactile-experiments run` from the finished runs; every number and comparison below is "
        "computed from `tables.json` (per-run metrics in `runs/<id>/metrics.json`).",
        "",
    ]
    lines += ["## Setup", ""]
    if run_info.get("wall_s") is None:
        lines.append(
            f"- Machine: {platform.machine()}; the `run` that trained these runs left no record of its "
            f"device or wall time in `study.json`."
        )
    else:
        lines.append(
            f"- Machine: {platform.machine()}, {run_info.get('cpu_count')} CPU threads, device "
            f"`{run_info.get('device')}`; wall time of the last `tactile-experiments run` "
            f"{run_info['wall_s'] / 60:.1f} min ({run_info.get('runs_done_now', 0)} runs trained by it, "
            f"{run_info.get('runs_skipped', 0)} reused)."
        )
    if run_info.get("rerendered"):
        lines.append(
            "- This report was re-rendered by `tactile-experiments report` from the finished runs (nothing trained)."
        )
    from training.experiments.protocols import read_metrics

    finished = read_metrics(out)
    if finished:
        train_s = sum(float(m.get("train_seconds") or 0) for m in finished)
        lines.append(
            f"- {len(finished)} finished runs in `runs/`; their training took {train_s / 60:.1f} min in total "
            f"(sum of the runs' own `train_seconds`, whichever invocation ran them)."
        )
    if pretrain_meta and pretrain_meta.get("seconds"):
        lines.append(
            f"- Tactile pretraining took {pretrain_meta['seconds'].get('total', 0) / 60:.1f} min "
            f"(of which rendering and reading frames {pretrain_meta['seconds'].get('data', 0) / 60:.1f} min)."
        )
    from training.experiments.runner import SIM_PRETRAIN_DIR

    sim_meta = out / SIM_PRETRAIN_DIR / "sim_pretrain.json"
    if sim_meta.is_file():
        sm = json.loads(sim_meta.read_text())
        cfg, last = sm.get("config", {}), (sm.get("history") or [{}])[-1]
        lines.append(
            f"- Supervised sim pretraining (the `simsup` families' start): {sm.get('frames')} labelled frames of "
            f"{cfg.get('fingertips')} random fingertips (spread {cfg.get('spread')}, seed {cfg.get('seed')}, none "
            f"of them the hand's), {cfg.get('epochs')} epochs, {sm.get('seconds', {}).get('total', 0) / 60:.1f} min; "
            f"validation score after its last epoch {last.get('val_score', float('nan')):.3f}."
        )
    lines.append(
        f"- Simulated hand: {profile.sim.sensors} fingertips × {profile.sim.per_sensor} frames (seed "
        f"{profile.sim.seed}); real sensors: {', '.join(run_info.get('real_sensors') or []) or 'absent (skipped)'}"
        + (f", first {profile.real.limit} frames each" if profile.real.limit else "")
        + "."
    )
    lines.append(
        f"- Splits per sensor: {profile.splits.test_fraction:.0%} test (the same frames in every protocol), "
        f"{profile.splits.val_fraction:.0%} of the rest for early stopping."
    )
    for f in profile.families:
        lines.append(
            f"- {f.label}: `{f.arch}` at {profile.size_of(f)} px, config {json.dumps(f.config)}, training "
            f"{json.dumps(f.train)}, init {f.init or 'scratch'}; protocols {', '.join(f.protocols)}."
        )
    lines.append("")

    if TR4_TEU in tables:
        lines += ["## Unseen fingertip (Tr4-TeU) against the paper", ""]
        lines += _paper_section(tables[TR4_TEU])
        lines.append("")
        lines.append(
            "Caveat: the paper's fingertips are physical TacTips; ours are simulated, so absolute numbers "
            "are not like for like — the ratios are the comparable part."
        )
        lines.append("")
    if before is not None:
        lines += _before_section(tables, before)
    lines += _constant_section(tables, out)
    lines += _gap_section(tables)
    if REAL_CROSS in tables and REAL_OWN in tables:
        a, b = tables[REAL_CROSS], tables[REAL_OWN]
        real = []
        for f in a["families"]:
            if f not in b["families"]:
                continue
            parts = [f"{tg} {_fmt(_ratio(a['mean'][f][tg], b['mean'][f][tg]))}×" for tg in a["targets"]]
            if parts:  # none when neither real protocol ran (a study run with --only)
                real.append(f"- {a['family_labels'][f]}: cross-sensor / own-sensor mean MAE: {', '.join(parts)}.")
        if real:
            lines += ["## Real sensors: unseen sensor vs own held-back split", "", *real, ""]
    lines += _pretrain_section(tables, pretrain_meta)
    incomplete = {p: t["missing_runs"] for p, t in tables.items() if t["missing_runs"]}
    if incomplete or run_info.get("failed"):
        lines += ["## Missing runs", ""]
        for p, ids in incomplete.items():
            lines.append(f"- {p}: {len(ids)} not finished: " + ", ".join(f"`{i}`" for i in ids))
        for f in run_info.get("failed") or []:
            lines.append(f"- `{f['id']}` failed in this invocation: {f['error']}")
        lines.append("")
    lines += ["## Tables", ""]
    for t in tables.values():
        lines.append(table_markdown(t))
    lines += ["## Figures", ""]
    figs = sorted((out / "figures").glob("*.png")) if (out / "figures").is_dir() else []
    for p in figs:
        lines.append(f"![{p.stem}](figures/{p.name})")
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


__all__ = ["PAPER_TR4_TEU", "write_report", "TR1_TE1"]
