"""Paper-style tables from the finished runs: per test fingertip, mean ± std over fingertips, TacViT/CNN ratio.

One table per protocol. Rows are the test fingertips (for Tr4-TeU: the held-out one), columns are the
targets with every family side by side, then the mean and the (population) standard deviation over
fingertips, then the ratio of each non-baseline family's mean MAE to the CNN's (< 1: better than the
CNN). A run the plan expects but that has not finished is a missing cell ("—") and is listed by id.
Written as Markdown, CSV (long format: one MAE per row) and JSON.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from tactile.targets import target
from training.experiments.profiles import ALL_PROTOCOLS, Profile
from training.experiments.protocols import RunUnit

MISSING = "—"


def _fmt(v: float | None, digits: int = 3) -> str:
    if v is None or not math.isfinite(v):
        return MISSING
    if v == 0:
        return "0"
    mag = math.floor(math.log10(abs(v)))
    # 3 significant digits, but never more than 4 decimals.
    return f"{v:.{max(0, min(4, digits - 1 - mag))}f}"


def build_tables(profile: Profile, units: Sequence[RunUnit], metrics: Sequence[dict]) -> dict:
    """``{protocol: table}`` for every protocol some planned unit evaluates."""
    by_id = {m["id"]: m for m in metrics}
    fam_order = [f.key for f in profile.families]
    labels = {f.key: f.label for f in profile.families}
    baseline = profile.baseline.key
    tables: dict[str, dict] = {}
    for proto in ALL_PROTOCOLS:
        planned = [(u, e) for u in units for e in u.evaluations if e.protocol == proto]
        if not planned:
            continue
        sensors = list(dict.fromkeys(e.test_sensor for _, e in planned))
        families = [k for k in fam_order if any(u.family == k for u, _ in planned)]
        cells: dict[str, dict[str, dict[str, float | None]]] = {s: {f: {} for f in families} for s in sensors}
        targets: list[str] = []
        missing: list[str] = []
        for u, e in planned:
            m = by_id.get(u.id)
            if m is None:
                if u.id not in missing:
                    missing.append(u.id)
                continue
            ev = next(
                (x for x in m["evaluations"] if x["protocol"] == proto and x["test_sensor"] == e.test_sensor), None
            )
            if ev is None:
                missing.append(f"{u.id} ({e.test_sensor})")
                continue
            for t, v in ev["mae"].items():
                if t not in targets:
                    targets.append(t)
                cells[e.test_sensor][u.family][t] = v
        targets = [t for t in ("z", "Rx", "Ry", "Fx", "Fy", "Fz", "shear_x", "shear_y", "shear_Rz") if t in targets]
        mean: dict[str, dict[str, float | None]] = {f: {} for f in families}
        std: dict[str, dict[str, float | None]] = {f: {} for f in families}
        count: dict[str, dict[str, int]] = {f: {} for f in families}
        for f in families:
            for t in targets:
                vals = [cells[s][f].get(t) for s in sensors]
                vals = [v for v in vals if v is not None and math.isfinite(v)]
                count[f][t] = len(vals)
                mean[f][t] = float(np.mean(vals)) if vals else None
                std[f][t] = float(np.std(vals)) if vals else None
        ratio: dict[str, dict[str, float | None]] = {}
        if baseline in families:
            for f in families:
                if f == baseline:
                    continue
                ratio[f] = {}
                for t in targets:
                    a, b = mean[f][t], mean[baseline][t]
                    ratio[f][t] = a / b if a is not None and b not in (None, 0) else None
        tables[proto] = {
            "protocol": proto,
            "targets": targets,
            "units": {t: target(t).unit for t in targets},
            "families": families,
            "family_labels": {f: labels[f] for f in families},
            "baseline": baseline if baseline in families else None,
            "sensors": sensors,
            "rows": [{"test_sensor": s, "mae": cells[s]} for s in sensors],
            "mean": mean,
            "std": std,
            "n": count,
            "ratio_to_cnn": ratio,
            "missing_runs": missing,
            "complete": not missing,
        }
    return tables


def table_markdown(t: dict) -> str:
    fams, targets, labels = t["families"], t["targets"], t["family_labels"]
    head = ["test fingertip"] + [f"{tg} ({t['units'][tg]}) {labels[f]}" for tg in targets for f in fams]
    lines = [f"### {t['protocol']}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in t["rows"]:
        cells = [row["test_sensor"]] + [_fmt(row["mae"][f].get(tg)) for tg in targets for f in fams]
        lines.append("| " + " | ".join(cells) + " |")
    ms = ["**mean ± std**"] + [
        f"**{_fmt(t['mean'][f][tg])}** ± {_fmt(t['std'][f][tg])}" if t["mean"][f][tg] is not None else MISSING
        for tg in targets
        for f in fams
    ]
    lines.append("| " + " | ".join(ms) + " |")
    if t["ratio_to_cnn"]:
        lines += ["", f"Ratio of mean MAE to the {labels[t['baseline']]}'s (< 1 = better than the CNN):", ""]
        lines += ["| family | " + " | ".join(targets) + " |", "|---|" + "---|" * len(targets)]
        for f, r in t["ratio_to_cnn"].items():
            lines.append(f"| {labels[f]} | " + " | ".join(_fmt(r.get(tg)) for tg in targets) + " |")
    if t["missing_runs"]:
        lines += [
            "",
            f"**Incomplete: {len(t['missing_runs'])} run(s) not finished** (cells {MISSING}; means over "
            "the finished fingertips only): " + ", ".join(f"`{m}`" for m in t["missing_runs"]),
        ]
    return "\n".join(lines) + "\n"


def write_tables(tables: dict, out: Path) -> list[Path]:
    """``tables.md``, ``tables.csv``, ``tables.json`` and one ``table_<protocol>.md`` per protocol."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    md = ["# Results tables", "", "MAE per target in the target's units on each fingertip's held-back test frames.", ""]
    for proto, t in tables.items():
        text = table_markdown(t)
        md.append(text)
        p = out / f"table_{slug(proto)}.md"
        p.write_text(text)
        written.append(p)
    (out / "tables.md").write_text("\n".join(md))
    (out / "tables.json").write_text(json.dumps(tables, indent=2))
    with (out / "tables.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["protocol", "test_sensor", "family", "target", "unit", "mae"])
        for proto, t in tables.items():
            for row in t["rows"]:
                for fam in t["families"]:
                    for tg in t["targets"]:
                        v = row["mae"][fam].get(tg)
                        w.writerow(
                            [proto, row["test_sensor"], fam, tg, t["units"][tg], "" if v is None else f"{v:.6g}"]
                        )
            for stat in ("mean", "std"):
                for fam in t["families"]:
                    for tg in t["targets"]:
                        v = t[stat][fam][tg]
                        w.writerow([proto, stat, fam, tg, t["units"][tg], "" if v is None else f"{v:.6g}"])
            for fam, r in t["ratio_to_cnn"].items():
                for tg in t["targets"]:
                    v = r.get(tg)
                    w.writerow([proto, "ratio_to_cnn", fam, tg, "", "" if v is None else f"{v:.6g}"])
    written += [out / "tables.md", out / "tables.json", out / "tables.csv"]
    return written


def slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in text)
