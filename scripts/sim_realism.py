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
    return ref, others[np.linspace(0, len(others) - 1, min(max_pairs, len(others))).astype(int)] if len(
        others
    ) else others


def slide_pairs(poses: np.ndarray, max_pairs: int = 40) -> np.ndarray:
    """Pairs of frames that differ in slide by 0.3..1.5 mm and hardly in anything else."""
    pairs = []
    for i in range(len(poses)):
        d = poses - poses[i]
        ok = (
            (np.abs(d[:, 0]) < 0.2)
            & (np.hypot(d[:, 1], d[:, 2]) < 4)
            & (np.abs(d[:, 5]) < 1.5)
            & (np.hypot(d[:, 3], d[:, 4]) > 0.3)
            & (np.hypot(d[:, 3], d[:, 4]) < 1.5)
        )
        pairs += [(i, j) for j in np.flatnonzero(ok) if j > i]
        if len(pairs) >= max_pairs:
            break
    return np.array(pairs[:max_pairs], dtype=int).reshape(-1, 2)


def pair_slope(frames_a, frames_b, delta) -> float:
    """Median pin shift per unit of ``delta`` between paired frames (256-px view pixels per mm)."""
    s = np.array([pin_shift(a, b) for a, b in zip(frames_a, frames_b)])
    return float(np.nanmedian(s / delta))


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


def _polar_labels() -> np.ndarray:
    yy, xx = np.mgrid[0:STAT_SIZE, 0:STAT_SIZE]
    c = (STAT_SIZE - 1) / 2.0
    radius = np.minimum((np.hypot(xx - c, yy - c) / (STAT_SIZE / 2) * 12).astype(int), 11)
    sector = ((np.arctan2(yy - c, xx - c) + np.pi) / (2 * np.pi) * 8).astype(int) % 8
    return (radius * 8 + sector).ravel()


def view_features(frames) -> dict[str, np.ndarray]:
    """Two feature sets: the 32x32 view's pixels, and the white fraction on a 12-radius x 8-sector polar grid
    (blind to where exactly the pins of a lattice sit, so it can transfer across fingertips)."""
    labels = _polar_labels()
    counts = np.maximum(np.bincount(labels, minlength=96), 1)
    pix, polar = [], []
    for f in frames:
        v = normalised_view(f)
        pix.append(cv2.resize(v.astype(np.float32), (32, 32), interpolation=cv2.INTER_AREA).ravel())
        polar.append(np.bincount(labels, v.ravel().astype(np.float64), minlength=96) / counts)
    return {"32×32 pixels": np.stack(pix), "polar white profile (12×8)": np.stack(polar)}


def learnability(tips, seed: int, per_sensor: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """R^2 of ridge regression to (z, Rx, Ry, Fx, Fy, Fz), per feature set: on a random 80/20 split, and with each
    fingertip held out (median over the held-out fingertips: a linear model extrapolating to a new fingertip can
    be wildly off)."""
    feats, ys = [], []
    for i, tip in enumerate(tips):
        poses = sample_poses(np.random.default_rng([seed, i, 11]), per_sensor)
        feats.append(view_features(render_frames(tip, poses, np.random.default_rng([seed, i, 12]))))
        ys.append(np.concatenate([poses[:, :3], contact_forces(tip, poses)], 1))
    y, g = np.concatenate(ys), np.repeat(np.arange(len(tips)), per_sensor)
    perm = np.random.default_rng(seed).permutation(len(y))
    cut = int(0.8 * len(y))
    out = []
    for name in feats[0]:
        x = np.concatenate([f[name] for f in feats])
        lam = 0.1 * len(x)
        within = ridge_r2(x[perm[:cut]], y[perm[:cut]], x[perm[cut:]], y[perm[cut:]], lam)
        held = np.median([ridge_r2(x[g != k], y[g != k], x[g == k], y[g == k], lam) for k in range(len(tips))], 0)
        out.append((name, within, held))
    return out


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
        "| sensor | kind | frames | blobs (median) | blobs p5–p95 | median pin area (px) | white fraction | pin shift per mm depth | per mm slide |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['name']} | {r['kind']} | {r['frames']} | {mark(r, 'blobs', '.0f')} | {r['blobs_p5']:.0f}–{r['blobs_p95']:.0f} "
            f"| {mark(r, 'pin_area', '.1f')} | {mark(r, 'white', '.3f')} | {r['shift']:.2f} | {r['slide_shift']:.2f} |"
        )
    lines.append("")
    lines.append(
        "Band (✓/✗): the two real sensors' span widened by 5% each way — blobs "
        f"{bands['blobs'][0]:.0f}–{bands['blobs'][1]:.0f}, pin area {bands['pin_area'][0]:.1f}–{bands['pin_area'][1]:.1f} px, "
        f"white {bands['white'][0]:.3f}–{bands['white'][1]:.3f}. Pin shift (256-px view pixels): median nearest-neighbour pin "
        "motion per mm of extra depth between a light calm frame and calm frames 0.25–1.75 mm deeper, and per mm of slide "
        "between frames that differ by a 0.3–1.5 mm slide and hardly otherwise; the simulated rows are rendered at the real "
        "sets' own poses, so the numbers compare like with like."
    )
    if r2:
        names = ("z", "Rx", "Ry", "Fx", "Fy", "Fz")
        lines += [
            "",
            "Learnability: ridge regression (λ = 0.1·N, standardised features) from simulated frames to the targets, R²:",
            "",
            "| features | split | " + " | ".join(names) + " |",
            "|---|---|" + "---:|" * len(names),
        ]
        for feature, within, held in r2:
            lines.append(
                f"| {feature} | random 80/20 over all fingertips | " + " | ".join(f"{v:.2f}" for v in within) + " |"
            )
            lines.append(
                f"| {feature} | train on 4, test the 5th (median over the 5) | "
                + " | ".join(f"{v:.2f}" for v in held)
                + " |"
            )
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
    fig, axes = plt.subplots(len(rows), ncol, figsize=(2.1 * ncol, 2.35 * len(rows)), dpi=72)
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
            ax.set_title(f"[{label}]\n{title}" if r == 0 else title, fontsize=8)
            if c == 0:
                ax.set_ylabel(f"{name}\n({kind})", fontsize=8)
    fig.suptitle(
        "Real sensors (rows 1-2: nearest real frame to each state) vs the five simulated fingertips", fontsize=10
    )
    fig.tight_layout(rect=(0, 0, 1, 0.98))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def draw_motion(path: Path, tip) -> None:
    """Where the contact moves the pins (image px, arrows x3) for a few states: the signal a model learns."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    states = [
        ("press z 4", (4, 0, 0, 0, 0, 0)),
        ("tilt Rx 20, z 3", (3, 20, 0, 0, 0, 0)),
        ("slide x 4 mm, z 3", (3, 0, 0, 4, 0, 0)),
        ("twist 5 deg, z 3", (3, 0, 0, 0, 0, 5)),
    ]
    rest = pin_ellipses(tip, np.array([[-2.0, 0, 0, 0, 0, 0]]))["centre"][0]
    fig, axes = plt.subplots(1, len(states), figsize=(3.2 * len(states), 3.4), dpi=72)
    for ax, (label, pose) in zip(axes, states):
        p = np.asarray(pose, float)[None]
        moved = pin_ellipses(tip, p)["centre"][0]
        d = moved - rest
        f = contact_forces(tip, p)[0]
        ax.quiver(
            rest[:, 0],
            rest[:, 1],
            d[:, 0],
            d[:, 1],
            np.hypot(d[:, 0], d[:, 1]),
            angles="xy",
            scale_units="xy",
            scale=1 / 3,
            width=0.004,
            cmap="viridis",
        )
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
    ap.add_argument(
        "--learn-frames", type=int, default=400, help="frames per fingertip for the learnability check (0 = skip)"
    )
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
    calm, slides = {}, {}
    for name, (folder, _idx, frames) in real.items():
        row = {"name": name, "kind": "real", **summarise(frames)}
        ref, others = calm_pairs(folder.values)
        calm[name] = (folder.values[ref], folder.values[others])
        row["shift"] = shift_slope(
            read_frame_file(folder.frame_paths[ref]),
            [read_frame_file(folder.frame_paths[k]) for k in others],
            folder.values[others, 0] - folder.values[ref, 0],
        )
        pairs = slide_pairs(folder.values)
        pa, pb = folder.values[pairs[:, 0]], folder.values[pairs[:, 1]]
        slides[name] = (pa, pb)
        row["slide_shift"] = pair_slope(
            [read_frame_file(folder.frame_paths[k]) for k in pairs[:, 0]],
            [read_frame_file(folder.frame_paths[k]) for k in pairs[:, 1]],
            np.hypot(*(pa[:, 3:5] - pb[:, 3:5]).T),
        )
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
        slopes = []
        for pa, pb in slides.values():
            f = render_frames(tip, np.vstack([pa, pb]), np.random.default_rng([args.seed, i, 5]))
            slopes.append(pair_slope(f[: len(pa)], f[len(pa) :], np.hypot(*(pa[:, 3:5] - pb[:, 3:5]).T)))
        row["slide_shift"] = float(np.mean(slopes))
        rows.append(row)
    sim_row = {
        "name": f"all {len(tips)} simulated",
        "kind": "sim",
        **summarise(sim_all),
        "shift": float(np.mean([r["shift"] for r in rows if r["kind"] == "sim"])),
        "slide_shift": float(np.mean([r["slide_shift"] for r in rows if r["kind"] == "sim"])),
    }
    rows.append(sim_row)
    real_rows = [r for r in rows if r["kind"] == "real"]
    bands = {k: band(real_rows, k) for k in ("blobs", "pin_area", "white")}
    r2 = learnability(tips, args.seed, args.learn_frames) if args.learn_frames else None
    meta = (
        f"Measured by `python scripts/sim_realism.py --seed {args.seed}` ({args.real_frames} real frames per sensor, "
        f"evenly spaced; {args.sim_frames} simulated frames per fingertip from the generator's pose stream; "
        f"fingertips of `tactile-sim generate --seed {args.seed}`)."
    )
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
