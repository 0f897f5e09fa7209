"""Held-back cr_tactip depth error against the number of training frames (runs.json), per split, with a power-law
fit and the frames it would need to reach the 0.055 mm target. Writes depth_vs_frames.png and prints the fits.

    python results/tactip_depth_2026-12-25/plot_frames.py
"""

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

HERE = Path(__file__).resolve().parent
TARGET_Z = 0.055


def points(data: dict, split: int) -> tuple[np.ndarray, np.ndarray]:
    """(training frames, held-back z) of one split's builds: the fewer-frames runs and the full build."""
    tag = ", split 1"
    pts = [
        (int(k.split(",")[0].rsplit("_", 1)[1]), r["test_mae"]["z"])
        for k, r in data["runs"].items()
        if k.startswith("train_frames_") and k.endswith(tag) == (split == 1)
    ]
    full = data["shipped"] if split == 0 else data["shipped_split_1"]
    pts.append((data["shipped"]["train_frames"], full["test_mae"]["z"]))
    n, z = map(np.array, zip(*sorted(pts)))
    return n, z


def main() -> None:
    data = json.loads((HERE / "runs.json").read_text())
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    top = 0.0
    for split, colour in ((0, "C0"), (1, "C1")):
        n, z = points(data, split)
        if len(n) < 2:
            continue
        slope, icpt = np.polyfit(np.log(n), np.log(z), 1)
        need = float(np.exp((np.log(TARGET_Z) - icpt) / slope))
        top = max(top, need)
        print(
            f"split {split}: frames {n.tolist()}, z {np.round(z, 4).tolist()}; z ~ N^{slope:.3f}; "
            f"{TARGET_Z} mm at about {need:.0f} training frames ({need / n.max():.1f}x the {n.max()})"
        )
        ax.loglog(n, z, "o", color=colour, label=f"split {split} builds (600 held-back frames)")
        grid = np.geomspace(n.min(), need * 1.1, 50)
        ax.loglog(grid, np.exp(icpt) * grid**slope, "--", color=colour, label=f"split {split} fit: z ∝ N^{slope:.2f}")
    ax.axhline(TARGET_Z, color="k", lw=0.8, label=f"target {TARGET_Z} mm")
    ax.set_xlabel("cr_tactip training frames")
    ax.set_ylabel("held-back depth MAE (mm)")
    ax.set_yticks([0.05, 0.06, 0.07, 0.08])
    ax.set_yticklabels(["0.05", "0.06", "0.07", "0.08"])
    ax.set_title("tactip recipe: depth error against training frames")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(HERE / "depth_vs_frames.png", dpi=120)


if __name__ == "__main__":
    main()
