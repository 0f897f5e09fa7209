"""The few simulator entry points the experiments and the pretraining use, in one place.

``tactile.sim`` is written alongside this package; keeping every call to it here means one file to
adapt if its names move.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def random_fingertip(rng: np.random.Generator, spread: float = 1.5, sensor_id: str = "pretrain_tip"):
    """A new random fingertip. ``spread > 1`` widens every parameter range beyond a hand's variation
    (and varies the pin count), which is what pretraining wants: more variety than the five."""
    import tactile.sim as sim

    return sim.random_fingertip(rng, sensor_id=sensor_id, spread=spread)


def render_unlabelled(sensor, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` frames of ``sensor`` at random contact poses over the real sets' ranges (labels discarded)."""
    import tactile.sim as sim

    poses = sim.sample_poses(rng, n)
    return np.asarray(sim.render_frames(sensor, poses, rng))


def generate_hand(out: Path, n_sensors: int, per_sensor: int, seed: int, progress: bool = True) -> list[Path]:
    """The labelled hand: ``out/sim_tip_<k>/`` folders in the Bristol layout (a half-written hand is replaced)."""
    from tactile.sim.generate import generate

    generate(Path(out), n_sensors=n_sensors, per_sensor=per_sensor, seed=seed, overwrite=True, progress=progress)
    return sorted(p for p in Path(out).iterdir() if p.is_dir() and (p / "targets_images.csv").is_file())
