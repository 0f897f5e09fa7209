"""Image statistics that compare simulated and real processed frames.

Every statistic is taken on the same normalised view of a frame, real or simulated:

1. resize the processed frame (whatever its size) to 256 x 256 with ``cv2.INTER_AREA``;
2. re-binarise at 127 (``> 127`` is white), since the area resize makes grey edges;
3. 8-connected components of the white pixels; components under :data:`MIN_BLOB_PX` (8) pixels are
   threshold speckle, not pins, and are ignored.

``blobs`` is the number of remaining components, ``pin_area`` their median area in pixels (the median
is robust to the few merged pins and rim fragments), ``white`` the white fraction of the binarised view.
"""

from __future__ import annotations

import cv2
import numpy as np

STAT_SIZE = 256
MIN_BLOB_PX = 8
BINARY_LEVEL = 127
# Components larger than this are rim fragments or merged pins, not single pins (for centroids only).
MAX_PIN_PX = 150


def normalised_view(frame: np.ndarray) -> np.ndarray:
    """The 256 x 256 binary (0/1 uint8) view all statistics are taken on."""
    if frame.ndim != 2:
        raise ValueError(f"expected a single-channel frame, got shape {frame.shape}")
    small = cv2.resize(frame, (STAT_SIZE, STAT_SIZE), interpolation=cv2.INTER_AREA)
    return (small > BINARY_LEVEL).astype(np.uint8)


def _components(view: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    _, _, stats, centroids = cv2.connectedComponentsWithStats(view, connectivity=8)
    area = stats[1:, cv2.CC_STAT_AREA]
    keep = area >= MIN_BLOB_PX
    return area[keep], centroids[1:][keep]


def frame_statistics(frame: np.ndarray) -> dict[str, float]:
    """``{"blobs", "pin_area", "white"}`` of one processed frame (see the module docstring)."""
    view = normalised_view(frame)
    area, _ = _components(view)
    return {
        "blobs": float(len(area)),
        "pin_area": float(np.median(area)) if len(area) else 0.0,
        "white": float(view.mean()),
    }


def pin_centroids(frame: np.ndarray) -> np.ndarray:
    """``(K, 2)`` centroids (in 256-px view coordinates) of the components that are single pins."""
    area, centroids = _components(normalised_view(frame))
    return centroids[area <= MAX_PIN_PX]


def pin_shift(reference: np.ndarray, frame: np.ndarray, radius: float = 100.0) -> float:
    """Median distance (256-px view pixels) from each pin of ``reference`` within ``radius`` of the
    centre to the nearest pin of ``frame``: how far the contact moved the pins.

    Nearest-neighbour matching is only unambiguous while pins move less than half a spacing (~5 px),
    so compare frames whose depths differ by up to ~2 mm.
    """
    a, b = pin_centroids(reference), pin_centroids(frame)
    if len(a) == 0 or len(b) == 0:
        return float("nan")
    c = (STAT_SIZE - 1) / 2.0
    a = a[np.hypot(a[:, 0] - c, a[:, 1] - c) < radius]
    d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)).min(1)
    return float(np.median(d))
