"""Helpers for tests and benchmarks of the service: tiny real checkpoints and synthetic TacTip-like frames.

Nothing here is used by the running service. The checkpoints are real (built by ``tactile.models``, saved by
``tactile.checkpoint.save_checkpoint``, with a distribution-shift reference), just small and untrained.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tactile.frames import encode_png
from tactile.targets import DEFAULT_TARGET_NAMES

RANGES = {"z": (0.0, 5.0), "Rx": (-15.0, 15.0), "Ry": (-15.0, 15.0), "Fx": (-2.0, 2.0), "Fy": (-2.0, 2.0), "Fz": (0.0, 10.0)}


def tip_image(rng: np.random.Generator, side: int = 64) -> np.ndarray:
    """A grey frame with a bright disc of dots, roughly what a TacTip camera sees."""
    img = np.full((side, side), 40, np.uint8)
    yy, xx = np.mgrid[:side, :side]
    c = side / 2 + rng.normal(0, side / 32, 2)
    img[(yy - c[0]) ** 2 + (xx - c[1]) ** 2 < (side * 0.42) ** 2] = 90
    for _ in range(side // 2):
        y, x = rng.integers(side // 8, side - side // 8, 2)
        img[max(0, y - 1) : y + 2, max(0, x - 1) : x + 2] = 230
    noise = rng.integers(0, 12, img.shape, dtype=np.uint8)
    return np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)


def frames(n: int, side: int = 64, seed: int = 0) -> list[bytes]:
    rng = np.random.default_rng(seed)
    return [encode_png(tip_image(rng, side)) for _ in range(n)]


def make_checkpoint(out_dir: str | Path, arch: str = "simple_cnn", size: int = 32, seed: int = 0, **config) -> Path:
    """A small untrained checkpoint folder (model.safetensors + manifest.json) with a shift reference."""
    import torch

    from tactile.checkpoint import CheckpointMeta, save_checkpoint
    from tactile.models import create_model
    from tactile.predictor import Predictor
    from tactile.preprocess import PreprocessParams, preprocess
    from tactile.targets import TargetSpec

    torch.manual_seed(seed)
    if arch == "simple_cnn":
        config = {"image_size": size, "filters": 4, "fc_units": 16, **config}
    else:
        config = {"image_size": size, **config}
    model = create_model(arch, num_targets=len(DEFAULT_TARGET_NAMES), **config).eval()
    meta = CheckpointMeta(
        arch=arch,
        config=dict(model.config),
        preprocess=PreprocessParams(size=size, thresh=(11, -5)),
        targets=TargetSpec(names=DEFAULT_TARGET_NAMES, ranges=RANGES),
        provenance={"data": [], "note": "untrained test checkpoint", "seed": seed},
        metrics={"val_mae": {t: None for t in DEFAULT_TARGET_NAMES}},
    )
    rng = np.random.default_rng(seed)
    imgs = np.stack([preprocess(tip_image(rng), meta.preprocess) for _ in range(24)])
    reference = Predictor(model, meta).build_reference(imgs[:16], imgs[16:])
    meta = meta.model_copy(update={"reference": reference})
    return save_checkpoint(model, meta, out_dir)


def bad_frames(height: int = 480, width: int = 640, seed: int = 0) -> dict[str, bytes]:
    """Frames no tactile model should answer with confidence, as PNG bytes at a camera's size: all black, all white,
    uniform noise and a phone-like colour photo (a smooth gradient with shapes and text)."""
    import cv2

    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:height, :width]
    photo = np.stack([xx * 255.0 / width, yy * 255.0 / height, np.full((height, width), 128.0)], -1).astype(np.uint8)
    cv2.circle(photo, (width // 3, height // 2 - 40), height // 6, (20, 200, 40), -1)
    cv2.rectangle(photo, (width * 3 // 5, height // 5), (width * 7 // 8, height * 3 // 5), (230, 30, 30), -1)
    cv2.putText(photo, "HELLO", (width // 6, height * 7 // 8), cv2.FONT_HERSHEY_SIMPLEX, 3, (255, 255, 255), 6)
    return {
        "black": encode_png(np.zeros((height, width), np.uint8)),
        "white": encode_png(np.full((height, width), 255, np.uint8)),
        "noise": encode_png(rng.integers(0, 256, (height, width), dtype=np.uint8)),
        "photo": encode_png(photo),
    }
