"""Figures from the finished runs (matplotlib, Agg backend: no display needed).

- ``strip_<protocol>.png``: per-frame absolute error, one panel per target, the test fingertips along x and
  the families side by side within each fingertip (jittered points, the median as a bar) — the paper's
  strip plots.
- ``scatter_<protocol>.png``: predicted against true value, one row per family and one column per target,
  all test fingertips of the protocol pooled, with the identity line.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from training.experiments.profiles import Profile
from training.experiments.protocols import RunUnit
from training.experiments.tables import slug

_COLOURS = ["#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def collect_frames(out: Path, units: Sequence[RunUnit], protocol: str) -> dict:
    """``{family: {test_sensor: {"pred", "true", "abs_error"}}}`` of a protocol's finished runs, and target names."""
    import json

    data: dict = {}
    names: list[str] = []
    for u in units:
        evs = [e for e in u.evaluations if e.protocol == protocol]
        if not evs or not u.done(out):
            continue
        run = u.dir(out)
        meta = json.loads((run / "metrics.json").read_text())
        names = names or meta["targets"]
        z = np.load(run / "errors.npz")
        for e in evs:
            key = f"{e.test_sensor}__pred"
            if key not in z:
                continue
            data.setdefault(u.family, {})[e.test_sensor] = {
                "pred": z[f"{e.test_sensor}__pred"],
                "true": z[f"{e.test_sensor}__true"],
                "abs_error": z[f"{e.test_sensor}__abs_error"],
                "targets": meta["targets"],
            }
    return {"frames": data, "targets": names}


def strip_plot(profile: Profile, frames: dict, protocol: str, path: Path, seed: int = 0) -> Path | None:
    data, targets = frames["frames"], frames["targets"]
    if not data:
        return None
    from tactile.targets import target

    plt = _plt()
    fams = [f.key for f in profile.families if f.key in data]
    labels = {f.key: f.label for f in profile.families}
    sensors = list(dict.fromkeys(s for f in fams for s in data[f]))
    rng = np.random.default_rng(seed)
    ncol = min(3, len(targets))
    nrow = int(np.ceil(len(targets) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.2 * nrow), squeeze=False)
    width = 0.8 / max(1, len(fams))
    for j, tg in enumerate(targets):
        ax = axes[j // ncol][j % ncol]
        for k, f in enumerate(fams):
            for i, s in enumerate(sensors):
                d = data[f].get(s)
                if d is None or tg not in d["targets"]:
                    continue
                e = d["abs_error"][:, d["targets"].index(tg)]
                e = e[np.isfinite(e)]
                if not len(e):
                    continue
                x0 = i - 0.4 + width * (k + 0.5)
                ax.scatter(
                    x0 + rng.uniform(-width * 0.35, width * 0.35, len(e)),
                    e,
                    s=3,
                    alpha=0.35,
                    color=_COLOURS[k % len(_COLOURS)],
                    label=labels[f] if i == 0 else None,
                    linewidths=0,
                )
                ax.hlines(np.median(e), x0 - width * 0.45, x0 + width * 0.45, color="k", lw=1.5)
        ax.set_xticks(range(len(sensors)))
        ax.set_xticklabels(sensors, rotation=30, ha="right", fontsize=7)
        ax.set_ylabel(f"|error| {tg} ({target(tg).unit})")
        ax.set_yscale("symlog", linthresh=max(1e-3, _robust_floor(data, fams, tg)))
        ax.set_ylim(bottom=0)  # errors are >= 0: no negative half of the symlog axis
    for j in range(len(targets), nrow * ncol):
        axes[j // ncol][j % ncol].axis("off")
    handles, lbls = axes[0][0].get_legend_handles_labels()
    fig.legend(
        handles, lbls, loc="upper center", bbox_to_anchor=(0.5, 0.965), ncol=len(fams), markerscale=4, frameon=False
    )
    fig.suptitle(f"{protocol}: per-frame absolute error (bar: median)", y=0.995, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    fig.savefig(path, dpi=getattr(profile, "plot_dpi", 110))
    plt.close(fig)
    return path


def _robust_floor(data: dict, fams: list[str], tg: str) -> float:
    vals = []
    for f in fams:
        for d in data[f].values():
            if tg in d["targets"]:
                e = d["abs_error"][:, d["targets"].index(tg)]
                vals.append(e[np.isfinite(e)])
    v = np.concatenate(vals) if vals else np.array([1.0])
    return float(np.percentile(v, 10)) if len(v) else 1.0


def scatter_plot(
    profile: Profile, frames: dict, protocol: str, path: Path, max_points: int, seed: int = 0
) -> Path | None:
    data, targets = frames["frames"], frames["targets"]
    if not data:
        return None
    from tactile.targets import target

    plt = _plt()
    fams = [f.key for f in profile.families if f.key in data]
    labels = {f.key: f.label for f in profile.families}
    rng = np.random.default_rng(seed)
    fig, axes = plt.subplots(len(fams), len(targets), figsize=(2.6 * len(targets), 2.6 * len(fams)), squeeze=False)
    for r, f in enumerate(fams):
        for c, tg in enumerate(targets):
            ax = axes[r][c]
            ps, ts = [], []
            for d in data[f].values():
                if tg in d["targets"]:
                    j = d["targets"].index(tg)
                    ps.append(d["pred"][:, j])
                    ts.append(d["true"][:, j])
            if not ps:
                ax.axis("off")
                continue
            p, t = np.concatenate(ps), np.concatenate(ts)
            ok = np.isfinite(p) & np.isfinite(t)
            p, t = p[ok], t[ok]
            if len(p) > max_points:
                keep = rng.choice(len(p), max_points, replace=False)
                p, t = p[keep], t[keep]
            ax.scatter(t, p, s=2, alpha=0.4, color=_COLOURS[r % len(_COLOURS)], linewidths=0)
            if len(t):
                lo, hi = float(min(t.min(), p.min())), float(max(t.max(), p.max()))
                ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
            unit = target(tg).unit
            ax.set_xlabel(f"true {tg} ({unit})", fontsize=8)
            if c == 0:
                ax.set_ylabel(f"{labels[f]}\npredicted", fontsize=8)
            ax.tick_params(labelsize=7)
    fig.suptitle(f"{protocol}: predicted vs true (all test fingertips)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=getattr(profile, "plot_dpi", 100))
    plt.close(fig)
    return path


FIGURE_INPUTS = "figure_inputs.json"  # in figures/: each protocol's digest of what its figures were drawn from


def _figure_inputs_digest(profile: Profile, units: Sequence[RunUnit], out: Path, protocol: str) -> str:
    """A digest of everything a protocol's figures are drawn from: this module's code, the profile's plot settings
    and families, and the finished runs' errors and metrics files."""
    import hashlib
    import json

    h = hashlib.sha256(Path(__file__).read_bytes())
    labels = [(f.key, f.label) for f in profile.families]
    h.update(json.dumps([profile.name, profile.plot_dpi, profile.plot_max_points, profile.seed, labels]).encode())
    for u in units:
        if any(e.protocol == protocol for e in u.evaluations) and u.done(out):
            run = u.dir(out)
            h.update(u.id.encode())
            h.update((run / "errors.npz").read_bytes())
            h.update((run / "metrics.json").read_bytes())
    return h.hexdigest()


def write_plots(profile: Profile, units: Sequence[RunUnit], out: Path, protocols: Sequence[str]) -> list[Path]:
    """Each protocol's strip and scatter figures. A protocol whose figures are on disk, drawn from exactly the
    runs there are now (``FIGURE_INPUTS``), is not drawn again: rerunning a finished study, or one where only
    another protocol's runs changed, draws nothing (a rerun of the finished smoke study: 35.5 s before, 0.3 s)."""
    import json
    import os

    fig_dir = Path(out) / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    record = fig_dir / FIGURE_INPUTS
    try:
        drawn = json.loads(record.read_text())
    except (OSError, ValueError):
        drawn = {}
    written = []
    for proto in protocols:
        paths = (fig_dir / f"strip_{slug(proto)}.png", fig_dir / f"scatter_{slug(proto)}.png")
        digest = _figure_inputs_digest(profile, units, out, proto)
        if drawn.get(proto) == digest and all(p.is_file() for p in paths):
            written.extend(paths)
            continue
        drawn.pop(proto, None)
        frames = collect_frames(out, units, proto)
        for p in (
            strip_plot(profile, frames, proto, paths[0], seed=profile.seed),
            scatter_plot(profile, frames, proto, paths[1], profile.plot_max_points, seed=profile.seed),
        ):
            if p is not None:
                written.append(p)
        if all(p.is_file() for p in paths):
            drawn[proto] = digest
        # Recorded after the figures are saved, replaced whole: a crash leaves them to be drawn again.
        tmp = record.with_suffix(".tmp")
        tmp.write_text(json.dumps(drawn, indent=1))
        os.replace(tmp, record)
    return written
