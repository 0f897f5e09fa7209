#!/usr/bin/env python
"""Is the simulator realistic? Measure simulated and real processed frames the same way.

For the two real sensors (``../shared/data/tactip_real`` or ``$TACTILE_REAL_DATA``) and for the
simulated fingertips of ``tactile-sim generate`` (same seed, same pose stream), it computes on the
256-px binary view of :mod:`tactile.sim.realism` (INTER_AREA resize, re-binarise at 127, 8-connected
components of >= 8 px): blob count, median pin area (px) and white fraction; plus the pin shift per mm
of depth (median nearest-neighbour pin motion between a light and a deeper press, calm frames, both real
and simulated at the *same* real poses) and a learnability check (ridge regression on 32x32 views:
random split, and each fingertip held out with the other four for training).

Writes the Markdown table into docs/sim.md (between the realism markers), prints it, and draws
docs/figures/sim_vs_real.png (real and simulated frames side by side over several contact states) and
docs/figures/sim_pin_motion.png (the simulated pin motion field).

    python scripts/sim_realism.py               # ~30 s on 2 cores
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tactile.dataset import read_sensor_folder  # noqa: E402
from tactile.frames import read_frame_file  # noqa: E402
from tactile.sim import contact_forces, hand_fingertips, pin_ellipses, render_frames, sample_poses  # noqa: E402
from tactile.sim.realism import STAT_SIZE, frame_statistics, normalised_view, pin_shift  # noqa: E402

REAL_SENSORS = ("franka_tactip_1", "cr_tactip")
POSE_NAMES = ("z", "Rx", "Ry", "shear_x", "shear_y", "shear_Rz")
TABLE_START, TABLE_END = "<!-- realism-table:start -->", "<!-- realism-table:end -->"
# The band a simulated fingertip must land in: the span of the two real sensors, widened by 5% each way.
BAND_WIDEN = 0.05
# Contact states of the figure's columns: (label, pose z, Rx, Ry, shear_x, shear_y, shear_Rz).
FIGURE_STATES = (
    ("light touch", (1.0, 0, 0, 0, 0, 0)),
    ("deep press", (4.5, 0, 0, 0, 0, 0)),
    ("tilted (Rx 20)", (3.0, 20, 0, 0, 0, 0)),
    ("tilted (Ry -20)", (3.0, 0, -20, 0, 0, 0)),
    ("press + slide x", (3.0, 0, 0, 4, 0, 0)),
    ("press + twist", (3.0, 0, 0, 0, 0, 5)),
)


def real_root() -> Path:
    return Path(os.environ.get("TACTILE_REAL_DATA", REPO.parent / "shared" / "data" / "tactip_real"))


def load_real(name: str, n: int):
    folder = read_sensor_folder(real_root() / name, targets=POSE_NAMES)
    idx = np.linspace(0, len(folder) - 1, min(n, len(folder))).astype(int)
    frames = [read_frame_file(folder.frame_paths[i]) for i in idx]
    return folder, idx, frames


def summarise(frames) -> dict[str, float]:
    st = [frame_statistics(f) for f in frames]
    blobs = np.array([s["blobs"] for s in st])
    return {
        "frames": len(st),
        "blobs": float(np.median(blobs)),
        "blobs_p5": float(np.percentile(blobs, 5)),
        "blobs_p95": float(np.percentile(blobs, 95)),
        "pin_area": float(np.median([s["pin_area"] for s in st])),
        "white": float(np.mean([s["white"] for s in st])),
    }


def calm_pairs(poses: np.ndarray, max_pairs: int = 40) -> tuple[int, np.ndarray]:
    """A light calm reference frame and calm frames 0.25..1.75 mm deeper (little tilt, slide, twist)."""
    calm = (np.hypot(poses[:, 1], poses[:, 2]) < 6) & (np.hypot(poses[:, 3], poses[:, 4]) < 1.5)
    idx = np.flatnonzero(calm)
    ref = idx[np.argmin(poses[idx, 0])]
    dz = poses[idx, 0] - poses[ref, 0]
    others = idx[(dz > 0.25) & (dz <= 1.75)]
    return ref, others[np.linspace(0, len(others) - 1, min(max_pairs, len(others))).astype(int)] if len(others) else others


def shift_slope(ref_frame, frames, dz) -> float:
    """Median pin shift per mm of extra depth (256-px view pixels / mm)."""
    s = np.array([pin_shift(ref_frame, f) for f in frames])
    return float(np.nanmedian(s / dz))


def ridge_r2(x_tr, y_tr, x_te, y_te, lam: float) -> np.ndarray:
    mu, sd = x_tr.mean(0), x_tr.std(0) + 1e-6
    a, b = (x_tr - mu) / sd, (x_te - mu) / sd
    ym = y_tr.mean(0)
    w = np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ (y_tr - ym))
    pred = b @ w + ym
    return 1 - ((pred - y_te) ** 2).sum(0) / ((y_te - y_te.mean(0)) ** 2).sum(0)


def learnability(tips, seed: int, per_sensor: int) -> tuple[np.ndarray, np.ndarray]:
    """R^2 of ridge regression from 32x32 views to (z, Rx, Ry, Fx, Fy, Fz): random split, and leave-one-fingertip-out."""
    xs, ys = [], []
    for i, tip in enumerate(tips):
        poses = sample_poses(np.random.default_rng([seed, i, 11]), per_sensor)
        frames = render_frames(tip, poses, np.random.default_rng([seed, i, 12]))
        xs.append(np.stack([cv2.resize(normalised_view(f).astype(np.float32), (32, 32), interpolation=cv2.INTER_AREA).ravel() for f in frames]))
        ys.append(np.concatenate([poses[:, :3], contact_forces(tip, poses)], 1))
    x, y, g = np.concatenate(xs), np.concatenate(ys), np.repeat(np.arange(len(tips)), per_sensor)
    lam = 0.1 * len(x)
    perm = np.random.default_rng(seed).permutation(len(x))
    cut = int(0.8 * len(x))
    within = ridge_r2(x[perm[:cut]], y[perm[:cut]], x[perm[cut:]], y[perm[cut:]], lam)
    held = np.mean([ridge_r2(x[g != k], y[g != k], x[g == k], y[g == k], lam) for k in range(len(tips))], 0)
    return within, held


def band(real_rows: list[dict], key: str) -> tuple[float, float]:
    v = [r[key] for r in real_rows]
    return min(v) * (1 - BAND_WIDEN), max(v) * (1 + BAND_WIDEN)


def markdown_table(rows: list[dict], bands: dict, r2: tuple | None, meta: str) -> str:
    def mark(row, key, fmt):
        txt = format(row[key], fmt)
        if row["kind"] == "sim" and key in bands:
            lo, hi = bands[key]
            txt += " ✓" if lo <= row[key] <= hi else " ✗"
        return txt

    lines = [
        meta,
        "",
        "| sensor | kind | frames | blobs (median) | blobs p5–p95 | median pin area (px) | white fraction | pin shift (px/mm) |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['name']} | {r['kind']} | {r['frames']} | {mark(r, 'blobs', '.0f')} | {r['blobs_p5']:.0f}–{r['blobs_p95']:.0f} "
            f"| {mark(r, 'pin_area', '.1f')} | {mark(r, 'white', '.3f')} | {r['shift']:.2f} |"
        )
    lines.append("")
    lines.append(
        "Band (✓/✗): the two real sensors' span widened by 5% each way — blobs "
        f"{bands['blobs'][0]:.0f}–{bands['blobs'][1]:.0f}, pin area {bands['pin_area'][0]:.1f}–{bands['pin_area'][1]:.1f} px, "
        f"white {bands['white'][0]:.3f}–{bands['white'][1]:.3f}. Pin shift: median nearest-neighbour pin motion per mm of "
        "extra depth between a light calm frame and calm frames 0.25–1.75 mm deeper; the simulated rows are rendered at "
        "the real sets' own calm poses, so the numbers compare like with like."
    )
    if r2 is not None:
        within, held = r2
        names = ("z", "Rx", "Ry", "Fx", "Fy", "Fz")
        lines += [
            "",
            "Learnability (ridge regression on 32×32 views of the simulated frames, R²):",
            "",
            "| split | " + " | ".join(names) + " |",
            "|---|" + "---:|" * len(names),
            "| random 80/20 over all fingertips | " + " | ".join(f"{v:.2f}" for v in within) + " |",
            "| train 4 fingertips, test the 5th (mean) | " + " | ".join(f"{v:.2f}" for v in held) + " |",
        ]
    return "\n".join(lines)


def write_table(doc: Path, table: str) -> None:
    text = doc.read_text()
    if TABLE_START not in text or TABLE_END not in text:
        raise SystemExit(f"{doc} has no {TABLE_START} ... {TABLE_END} markers to write the table between")
    head, rest = text.split(TABLE_START, 1)
    _, tail = rest.split(TABLE_END, 1)
    doc.write_text(f"{head}{TABLE_START}\n{table}\n{TABLE_END}{tail}")


def nearest(poses: np.ndarray, pose) -> int:
    scale = np.array([1.0, 5.0, 5.0, 1.0, 1.0, 2.0])
    return int(np.argmin((((poses - np.asarray(pose)) / scale) ** 2).sum(1)))


def draw_figure(path: Path, real: dict, tips, seed: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(name, "real") for name in real] + [(t.id, "sim") for t in tips]
    ncol = len(FIGURE_STATES)
    fig, axes = plt.subplots(len(rows), ncol, figsize=(2.1 * ncol, 2.3 * len(rows)), dpi=72)
    axes = np.atleast_2d(axes)
    for r, (name, kind) in enumerate(rows):
        for c, (label, pose) in enumerate(FIGURE_STATES):
            ax = axes[r, c]
            if kind == "real":
                folder, _, _ = real[name]
                k = nearest(folder.values, pose)
                img = read_frame_file(folder.frame_paths[k])
                p = folder.values[k]
                title = f"z {p[0]:.1f} Rx {p[1]:.0f} Ry {p[2]:.0f}\nslide {p[3]:.1f},{p[4]:.1f} tw {p[5]:.0f}"
            else:
                tip = tips[[t.id for t in tips].index(name)]
                p = np.asarray(pose, float)
                img = render_frames(tip, p[None], np.random.default_rng([seed, r, c]))[0]
                f = contact_forces(tip, p[None])[0]
                title = f"z {p[0]:.1f} Rx {p[1]:.0f} Ry {p[2]:.0f}\nFz {f[2]:.1f} N Fx {f[0]:.1f} N"
            ax.imshow(img, cmap="gray", vmin=0, vmax=255, interpolation="antialiased")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(title, fontsize=7)
            if c == 0:
                ax.set_ylabel(f"{name}\n({kind})", fontsize=8)
            if r == 0:
                ax.text(0.5, 1.32, label, transform=ax.transAxes, ha="center", fontsize=9, weight="bold")
    fig.suptitle("Real (top rows, nearest real frame to each state) vs simulated fingertips", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def draw_motion(path: Path, tip) -> None:
    """Where the contact moves the pins (image px, arrows x3) for a few states: the signal a model learns."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    states = [("press z 4", (4, 0, 0, 0, 0, 0)), ("tilt Rx 20, z 3", (3, 20, 0, 0, 0, 0)),
              ("slide x 4 mm, z 3", (3, 0, 0, 4, 0, 0)), ("twist 5 deg, z 3", (3, 0, 0, 0, 0, 5))]
    rest = pin_ellipses(tip, np.array([[-2.0, 0, 0, 0, 0, 0]]))["centre"][0]
    fig, axes = plt.subplots(1, len(states), figsize=(3.2 * len(states), 3.4), dpi=72)
    for ax, (label, pose) in zip(axes, states):
        p = np.asarray(pose, float)[None]
        moved = pin_ellipses(tip, p)["centre"][0]
        d = moved - rest
        f = contact_forces(tip, p)[0]
        ax.quiver(rest[:, 0], rest[:, 1], d[:, 0], d[:, 1], np.hypot(d[:, 0], d[:, 1]), angles="xy",
                  scale_units="xy", scale=1 / 3, width=0.004, cmap="viridis")
        ax.set_xlim(0, tip.frame_width)
        ax.set_ylim(tip.frame_height, 0)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"{label}\nmax {np.hypot(*d.T).max():.1f} px, Fz {f[2]:.1f} N, Fx {f[0]:.2f} N", fontsize=8)
    fig.suptitle(f"{tip.id}: pin motion from rest (arrows x3)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sensors", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--real-frames", type=int, default=300, help="real frames measured per sensor (evenly spaced)")
    ap.add_argument("--sim-frames", type=int, default=200, help="simulated frames measured per fingertip")
    ap.add_argument("--learn-frames", type=int, default=400, help="frames per fingertip for the learnability check (0 = skip)")
    ap.add_argument("--doc", type=Path, default=REPO / "docs" / "sim.md")
    ap.add_argument("--figure", type=Path, default=REPO / "docs" / "figures" / "sim_vs_real.png")
    ap.add_argument("--no-write", action="store_true", help="print the table only")
    args = ap.parse_args()
    t0 = time.perf_counter()

    real = {}
    for name in REAL_SENSORS:
        if not (real_root() / name / "targets_images.csv").is_file():
            raise SystemExit(f"real sensor {name} not found under {real_root()} (set TACTILE_REAL_DATA)")
        real[name] = load_real(name, args.real_frames)
    tips = hand_fingertips(args.sensors, args.seed)

    rows = []
    calm = {}
    for name, (folder, idx, frames) in real.items():
        row = {"name": name, "kind": "real", **summarise(frames)}
        ref, others = calm_pairs(folder.values)
        calm[name] = (folder.values[ref], folder.values[others])
        row["shift"] = shift_slope(read_frame_file(folder.frame_paths[ref]), [read_frame_file(folder.frame_paths[k]) for k in others],
                                   folder.values[others, 0] - folder.values[ref, 0])
        rows.append(row)
    sim_all = []
    for i, tip in enumerate(tips):
        poses = sample_poses(np.random.default_rng([args.seed, i, 1]), args.sim_frames)  # generate's pose stream
        frames = render_frames(tip, poses, np.random.default_rng([args.seed, i, 3, 0]))
        sim_all += list(frames)
        row = {"name": tip.id, "kind": "sim", **summarise(frames)}
        slopes = []
        for ref_pose, other_poses in calm.values():
            f = render_frames(tip, np.vstack([ref_pose, other_poses]), np.random.default_rng([args.seed, i, 4]))
            slopes.append(shift_slope(f[0], f[1:], other_poses[:, 0] - ref_pose[0]))
        row["shift"] = float(np.mean(slopes))
        rows.append(row)
    sim_row = {"name": f"all {len(tips)} simulated", "kind": "sim", **summarise(sim_all),
               "shift": float(np.mean([r["shift"] for r in rows if r["kind"] == "sim"]))}
    rows.append(sim_row)
    real_rows = [r for r in rows if r["kind"] == "real"]
    bands = {k: band(real_rows, k) for k in ("blobs", "pin_area", "white")}
    r2 = learnability(tips, args.seed, args.learn_frames) if args.learn_frames else None
    meta = (f"Measured by `python scripts/sim_realism.py --seed {args.seed}` ({args.real_frames} real frames per sensor, "
            f"evenly spaced; {args.sim_frames} simulated frames per fingertip from the generator's pose stream; "
            f"fingertips of `tactile-sim generate --seed {args.seed}`).")
    table = markdown_table(rows, bands, r2, meta)
    print(table)
    if not args.no_write:
        write_table(args.doc, table)
        draw_figure(args.figure, real, tips, args.seed)
        draw_motion(args.figure.with_name("sim_pin_motion.png"), tips[0])
        print(f"\nwrote {args.doc}, {args.figure}, {args.figure.with_name('sim_pin_motion.png')}")
    print(f"({time.perf_counter() - t0:.1f} s; statistics at {STAT_SIZE} px)")


if __name__ == "__main__":
    main()
