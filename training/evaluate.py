"""Evaluation through the one frame-to-targets path (:class:`tactile.predictor.Predictor`)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from tactile.predictor import Predictor


class Evaluation(NamedTuple):
    errors: np.ndarray  # (N, T) absolute errors in units, NaN where the frame has no label for the target
    mae: dict[str, float]  # per target, over labelled frames; targets no frame labels are left out


def evaluate(predictor_or_model, dataset, precision: str = "fp32") -> Evaluation:
    """Per-frame absolute errors in units and per-target MAE of a model on a ``TactileDataset``.

    A :class:`Predictor` is used as is; a bare model is wrapped in one over the dataset's targets and
    preprocessing, so both go through ``Predictor.predict_processed``. Errors follow the predictor's target
    order, restricted to targets the dataset has.
    """
    if isinstance(predictor_or_model, Predictor):
        predictor = predictor_or_model
    else:
        from tactile.checkpoint import CheckpointMeta

        meta = CheckpointMeta(arch="unknown", config={}, preprocess=dataset.params, targets=dataset.spec)
        predictor = Predictor(predictor_or_model, meta, precision=precision)
    if dataset.params.size != predictor.params.size:
        raise ValueError(f"dataset frames are {dataset.params.size} px but the model takes {predictor.params.size} px")
    pred = predictor.predict_processed(dataset.images)
    names = [n for n in predictor.target_names if n in dataset.spec.names]
    cols_p = [predictor.target_names.index(n) for n in names]
    cols_d = [list(dataset.spec.names).index(n) for n in names]
    errors = np.abs(pred[:, cols_p] - dataset.values[:, cols_d]).astype(np.float32)  # NaN labels stay NaN
    mae = {}
    for j, n in enumerate(names):
        col = errors[:, j]
        if np.isfinite(col).any():
            mae[n] = float(np.nanmean(col))
    return Evaluation(errors, mae)


# Test-time shifted views: how many views each frame is predicted from, and the shifts (columns, rows) they take.
TEST_VIEWS = (1, 5, 9)


def view_shifts(views: int, px: int) -> list[tuple[int, int]]:
    """The frame alone (1), a cross of 5 (0 and +-px along each axis) or a 3 x 3 grid of 9 (-px, 0, +px on each)."""
    if views not in TEST_VIEWS:
        raise ValueError(f"views must be one of {', '.join(map(str, TEST_VIEWS))}, not {views}")
    if px < 1 and views > 1:
        raise ValueError(f"a view's shift must be at least 1 px, not {px}")
    if views == 1:
        return [(0, 0)]
    if views == 5:
        return [(0, 0), (px, 0), (-px, 0), (0, px), (0, -px)]
    return [(dx, dy) for dx in (-px, 0, px) for dy in (-px, 0, px)]


def shift_frames(frames: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """Processed ``frames`` (N, S, S) moved by dx columns and dy rows; what leaves is dropped and zeros come in (the
    circle mask's black), so a view shows no pin that was not in the frame."""
    out = np.zeros_like(frames)
    s = frames.shape[1]
    ys, yd = (slice(0, s - dy), slice(dy, s)) if dy >= 0 else (slice(-dy, s), slice(0, s + dy))
    xs, xd = (slice(0, s - dx), slice(dx, s)) if dx >= 0 else (slice(-dx, s), slice(0, s + dx))
    out[:, yd, xd] = frames[:, ys, xs]
    return out


def predict_each_view(predictor: Predictor, frames: np.ndarray, shifts: list[tuple[int, int]]) -> list[np.ndarray]:
    """``predictor``'s predictions, in units, on each processed frame shifted by each of ``shifts`` in turn."""
    return [predictor.predict_processed(shift_frames(frames, *s)) for s in shifts]


def predict_views(predictor: Predictor, frames: np.ndarray, views: int = 1, px: int = 2) -> np.ndarray:
    """The mean, in units, of ``predictor``'s predictions on ``views`` shifted copies of each processed frame."""
    return np.mean(predict_each_view(predictor, frames, view_shifts(views, px)), axis=0)
