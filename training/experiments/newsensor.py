"""The new-sensor protocol: zero-shot, then MAE on a new fingertip against the number of calibration frames.

``tactile-experiments newsensor`` (and ``python scripts/calibration_curve.py``, the same code) writes a table, the
per-run JSON and a figure under ``--out``.

The parent checkpoint(s) never saw the new fingertip. For every seed, the new fingertip's folder is split at random
into calibration candidates and a test set (everything else); for N in --frames the first N of the shuffled
candidates are given to ``tactile.calibration.calibrate`` (the code the service and tactile-calibrate run: its own
held-back part of those N decides before/after), and the adapted model is scored on the test set. N = 0 is the
parent as it is. Rows whose labels lie outside the parent's ranges (plus the calibration margin) are left out of
the calibration frames only, as a client of the API would have to; the test set keeps every frame.

    tactile-experiments newsensor --parent /tmp/cnn_cr --data ../shared/data/tactip_real/franka_tactip_1 \
        --frames 0 25 50 100 400 --seeds 0 1 2 --out results/calibration
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parent", nargs="+", help="checkpoint folder(s) (model.safetensors + manifest.json)")
    ap.add_argument(
        "--name",
        nargs="+",
        help="a name per --parent for the table and figure (default: the checkpoint folder's name)",
    )
    ap.add_argument("--data", help="the new fingertip's Bristol-layout folder")
    ap.add_argument("--from-json", nargs="+", help="only draw the table and figure from earlier runs' JSON files")
    ap.add_argument("--frames", nargs="+", type=int, default=[0, 25, 50, 100, 400])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--test", type=int, default=None, help="score on this many test frames (default: all the rest)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default="results/calibration")
    ap.add_argument(
        "--no-rotation",
        dest="rotation",
        action="store_false",
        help="do not let the calibration estimate the skin's rotation (what it did before 2026-12-21)",
    )
    ap.add_argument(
        "--test-views",
        type=int,
        default=1,
        help="score the mean prediction over this many (1, 5 or 9) shifted views of each test frame "
        "(training.evaluate.view_shifts; default 1: the frame alone, as the service serves it)",
    )
    ap.add_argument("--view-px", type=int, default=2, help="the shifted views' shift in pixels (default 2)")
    ap.add_argument(
        "--save-predictions",
        action="store_true",
        help="also write each row's predictions on its test frames to OUT/predictions/NAME_sSEED_nFRAMES.npz "
        "(NAME with anything but letters, digits, '.', '-' and '_' as '_') "
        "(pred, target, names, test: the test frames' row numbers), to compare fits frame by frame",
    )
    ap.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="set a tactile.calibration.CalibrationOptions field for every calibration (repeatable), e.g. gd_epochs=80",
    )
    args = ap.parse_args(argv)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.from_json:
        rows = [r for f in args.from_json for r in json.loads(Path(f).read_text())]
        targets = [t for t in ("z", "Rx", "Ry", "Fx", "Fy", "Fz") if any(t in r for r in rows)]
        _table(rows, out / "calibration_curve.md", targets)
        _figure(rows, out / "calibration_curve.png", targets)
        print(f"wrote {out}/calibration_curve.{{md,png}}")
        return 0
    if not args.parent or not args.data:
        ap.error("--parent and --data are required (or --from-json)")
    if args.name and len(args.name) != len(args.parent):
        ap.error(f"--name gives {len(args.name)} names for {len(args.parent)} --parent folders")
    names = args.name or [Path(p).name for p in args.parent]

    import torch

    from tactile.calibration import RANGE_MARGIN, CalibrationOptions, CalibrationSet, calibrate, norm_score
    from tactile.checkpoint import load_model, read_manifest
    from tactile.dataset import load_processed_frames, read_frame_file, read_sensor_folder
    from tactile.predictor import Predictor

    try:
        overrides = calibration_overrides(args.option)
    except ValueError as e:
        ap.error(str(e))
    options = {"options": overrides} if overrides else {}  # what every row records of them
    from training.evaluate import predict_each_view, view_shifts

    try:
        shifts = view_shifts(args.test_views, args.view_px)
    except ValueError as e:
        ap.error(f"--test-views / --view-px: {e}")
    if args.test_views > 1:
        options["test_views"] = {"views": args.test_views, "px": args.view_px}

    def predict(model, meta, frames) -> tuple[np.ndarray, np.ndarray]:
        """The prediction scored (the mean over the test views) and the frame alone's, for the same fit."""
        each = predict_each_view(Predictor(model, meta), frames, shifts)
        return np.mean(each, axis=0), each[shifts.index((0, 0))]

    torch.set_num_threads(args.threads)
    rows = []
    for parent, name in zip(args.parent, names):
        meta = read_manifest(parent)
        weights = (Path(parent) / "model.safetensors").read_bytes()
        spec = meta.targets
        folder = read_sensor_folder(args.data, targets=spec.names, size=meta.preprocess.size)
        t0 = time.monotonic()
        params = folder.preprocess.with_overrides(size=meta.preprocess.size)
        images = load_processed_frames(folder, params)
        print(
            f"{parent}: {meta.arch}, {len(images)} frames of {folder.sensor_id} read in {time.monotonic() - t0:.0f} s",
            flush=True,
        )
        values = folder.values
        labelled = tuple(t for t in spec.names if t in folder.present)
        lo, hi = spec.bounds()
        pad = RANGE_MARGIN * (hi - lo)
        in_range = np.all(np.isnan(values) | ((values >= lo - pad) & (values <= hi + pad)), axis=1)
        parent_model = load_model(weights, meta)
        for seed in args.seeds:
            perm = np.random.default_rng(1000 + seed).permutation(len(images))
            n_max = max(args.frames)
            pool = [i for i in perm[: n_max * 2] if in_range[i]][:n_max]
            test = np.setdiff1d(np.arange(len(images)), perm[: n_max * 2])
            if args.test:  # a random subset: the folder's row order is not random (it follows the collection)
                test = np.sort(
                    np.random.default_rng(2000 + seed).choice(test, min(args.test, len(test)), replace=False)
                )
            base_pred, base_alone = predict(parent_model, meta, images[test])
            # The pool's decoded frames, as an upload has them (the calibration may turn the skin), read once per
            # seed: every N takes a prefix of the pool. The test frames at each angle an adapter was fitted at, too.
            pool_decoded = [read_frame_file(folder.frame_paths[i]) for i in pool] if args.rotation else None
            test_at = {(params.rotate_deg, params.gamma): images[test]}
            for n in args.frames:
                t1 = time.monotonic()
                run = {"parent": str(parent), "name": name, "arch": meta.arch, "seed": seed, "frames": n}
                if n == 0:
                    pred, alone, method = base_pred, base_alone, "parent"
                else:
                    idx = np.array(pool[:n])
                    decoded = pool_decoded[:n] if pool_decoded is not None else None
                    cal = CalibrationSet([str(i) for i in idx], values[idx], labelled, images[idx], decoded, params)
                    try:
                        res = calibrate(
                            lambda: load_model(weights, meta),
                            meta,
                            parent_model,
                            cal,
                            CalibrationOptions(seed=seed, **overrides),
                        )
                    except TimeoutError as e:
                        rows.append(
                            {**run, "method": f"failed: {e}", "seconds": round(time.monotonic() - t1, 1), **options}
                        )
                        print(json.dumps(rows[-1]), flush=True)
                        continue
                    from tactile.calibration import adapt_model, merge_adapter

                    adapted = merge_adapter(adapt_model(load_model(weights, meta), meta.arch, res.config, res.tensors))
                    at = (res.rotate_deg, res.gamma)
                    if at not in test_at:  # served at the angle and gamma it was fitted at
                        test_at[at] = load_processed_frames(
                            folder, params.with_overrides(rotate_deg=res.rotate_deg, gamma=res.gamma), test
                        )
                    pred, alone = predict(adapted, meta, test_at[at])
                    if not res.improved:  # refused: the sensor keeps its parent, as the service does
                        pred, alone = base_pred, base_alone
                    method = res.method + ("" if res.improved else " (refused: not better on its held-back frames)")
                    if "rotate_views" in res.config:  # the served adapter's turned views and how their sign was found
                        run["rotate_views"] = res.config["rotate_views"]
                score, per = norm_score(pred, values[test], spec, labelled)
                row = {
                    **run,
                    "test_frames": len(test),
                    "score": round(score, 5),
                    **{t: round(v, 4) for t, v in per.items()},
                    "method": method,
                    "seconds": round(time.monotonic() - t1, 1),
                    "rotation": args.rotation,
                    **options,
                }
                if args.test_views > 1:  # the same fit on the frame alone, beside the views' figure
                    s1, per1 = norm_score(alone, values[test], spec, labelled)
                    row["one_view"] = {"score": round(s1, 5), **{t: round(v, 4) for t, v in per1.items()}}
                rows.append(row)
                print(json.dumps(row), flush=True)
                if args.save_predictions:
                    (out / "predictions").mkdir(exist_ok=True)
                    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_")  # names like "tactip, L1 + blurmax"
                    np.savez_compressed(
                        out / "predictions" / f"{stem}_s{seed}_n{n}.npz",
                        pred=pred.astype(np.float32),
                        target=values[test].astype(np.float32),
                        test=test,
                        names=np.array(spec.names),
                    )
    (out / "calibration_curve.json").write_text(json.dumps(rows, indent=2) + "\n")
    _table(rows, out / "calibration_curve.md", labelled)
    _figure(rows, out / "calibration_curve.png", labelled)
    print(f"wrote {out}/calibration_curve.{{json,md,png}}")
    return 0


def calibration_overrides(items: list[str]) -> dict:
    """``FIELD=VALUE`` strings -> CalibrationOptions fields, each VALUE parsed (by pydantic) as that field's type."""
    import dataclasses
    import typing

    from pydantic import TypeAdapter, ValidationError

    from tactile.calibration import CalibrationOptions

    kinds = typing.get_type_hints(CalibrationOptions)  # the declared types: a None default says nothing of its type
    names = [f.name for f in dataclasses.fields(CalibrationOptions) if f.name != "seed"]  # --seeds chooses it
    out: dict = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or key not in names:
            raise ValueError(f"--option {item!r}: expected FIELD=VALUE with FIELD one of: {', '.join(names)}")
        kind = kinds[key]
        try:
            out[key] = TypeAdapter(kind).validate_python(raw.strip())
        except ValidationError:
            raise ValueError(f"--option {item!r}: {raw!r} is not a {getattr(kind, '__name__', kind)}") from None
    try:  # values of the right type that the options still refuse (gd_convs=0, ...): before any calibration runs
        CalibrationOptions(**out)
    except ValueError as e:
        raise ValueError(f"--option: {e}") from None
    return out


def _label(r: dict) -> str:
    """A curve's name: the parent, and whether its calibrations could turn the skin (rows written before
    2026-12-21 carry no "rotation" field: they could not)."""
    name = r.get("name") or Path(r["parent"]).name
    views = f", {r['test_views']['views']} test views" if r.get("test_views") else ""
    return f"{r['arch']} ({name}{', rotation estimated' if r.get('rotation') else ''}{views})"


def _table(rows, path: Path, targets) -> None:
    lines = [
        "| parent | frames | seeds | "
        + " | ".join(f"{t} MAE (mean ± sd over seeds)" for t in targets)
        + " | s per calibration |",
        "|" + "---|" * (len(targets) + 4),
    ]
    keys = sorted({(_label(r), r["frames"]) for r in rows})
    for label, n in keys:
        rs = [r for r in rows if _label(r) == label and r["frames"] == n and "score" in r]
        if not rs:
            continue
        cells = [f"{np.mean([r[t] for r in rs]):.3f} ± {np.std([r[t] for r in rs]):.3f}" for t in targets]
        lines.append(
            f"| {label} | {n} | {len(rs)} | " + " | ".join(cells) + f" | {np.mean([r['seconds'] for r in rs]):.0f} |"
        )
    path.write_text("\n".join(lines) + "\n")


def _figure(rows, path: Path, targets) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # At most three panels a row: six targets (a simulated fingertip's forces too) in one row are unreadable.
    cols = min(3, len(targets))
    rows_ = math.ceil(len(targets) / cols)
    fig, axes = plt.subplots(rows_, cols, figsize=(4 * cols, 3.2 * rows_ + 0.4), squeeze=False)
    for ax in axes.flat[len(targets) :]:
        ax.set_visible(False)
    axes = axes.flat[: len(targets)]
    for label in sorted({_label(r) for r in rows}):
        rs = [r for r in rows if _label(r) == label and "score" in r]
        ns = sorted({r["frames"] for r in rs})
        for ax, t in zip(axes, targets):
            m = [np.mean([r[t] for r in rs if r["frames"] == n]) for n in ns]
            s = [np.std([r[t] for r in rs if r["frames"] == n]) for n in ns]
            ax.errorbar(ns, m, yerr=s, marker="o", capsize=3, label=label)
    units = {"z": "mm", "Rx": "deg", "Ry": "deg", "Fx": "N", "Fy": "N", "Fz": "N"}
    for ax, t in zip(axes, targets):
        ax.set_xscale("symlog", linthresh=25)
        ax.set_xlabel("calibration frames")
        ax.set_ylabel(f"{t} MAE ({units.get(t, '')})")
        ax.grid(alpha=0.3)
    # The legend goes under the panels: inside one it hides the zero-shot points, which sit at the top.
    handles, names = axes[0].get_legend_handles_labels()
    ncol = min(len(names), 2) or 1
    fig.legend(handles, names, loc="lower center", ncol=ncol, fontsize=8, frameon=False)
    fig.suptitle("new fingertip: test MAE vs calibration frames")
    fig.tight_layout(rect=(0, (0.06 + 0.06 * math.ceil(len(names) / ncol)) / rows_, 1, 1))
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    sys.exit(main())
