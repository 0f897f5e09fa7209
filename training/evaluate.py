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
