"""The held-back splits every experiment and the pretraining agree on.

Each sensor's frames are split once, by a seed derived from the profile seed and the sensor id, into
``test`` (never trained on, never seen by pretraining), ``val`` (early stopping) and ``train``. Every
protocol tests a fingertip on the same ``test`` frames, so Tr1-Te1, Tr5-Te1 and Tr4-TeU numbers for a
fingertip are comparable frame for frame.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from tactile.dataset import split_indices


@dataclass(frozen=True)
class SensorSplit:
    train: np.ndarray
    val: np.ndarray
    test: np.ndarray

    @property
    def trainval(self) -> np.ndarray:
        """Every frame a protocol that holds this sensor out entirely may still not use: train + val."""
        return np.sort(np.concatenate([self.train, self.val]))


def sensor_seed(seed: int, sensor_id: str) -> int:
    # crc32 is stable across processes and Python versions (hash() is salted per process).
    return (int(seed) * 1_000_003 + zlib.crc32(sensor_id.encode())) % (2**32)


def sensor_split(n: int, sensor_id: str, seed: int, test_fraction: float, val_fraction: float) -> SensorSplit:
    """Split ``range(n)`` into train / val / test; ``val_fraction`` is of the frames left after the test split."""
    if n < 3:
        raise ValueError(f"sensor {sensor_id!r} has {n} frames; a train/val/test split needs at least 3")
    if not 0.0 < test_fraction < 1.0:
        raise ValueError(f"test_fraction must be in (0, 1), got {test_fraction}")
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
    s = sensor_seed(seed, sensor_id)
    rest, test = split_indices(n, test_fraction, s)
    tr, va = split_indices(len(rest), val_fraction, s + 1)
    return SensorSplit(train=rest[tr], val=rest[va], test=test)
