"""Safe promotion: a newer version takes a reference's traffic only if it is no worse on the same held-back frames.

An upload moves ``latest`` (and an operator may move ``production``) in one store write; every sensor following that
alias would switch at once. Before the serving table moves a served reference to a *newer* version it compares the
two checkpoints' held-back scores (``metrics.val_score``, mean normalised MAE on the validation frames). The
comparison is made only where it means something: both versions were validated on the same frames (the same data
fingerprints, validation counts, split seed and fraction, and targets). A candidate more than
``TACTILE_PROMOTION_TOLERANCE`` worse is refused: the reference keeps its version and the refusal is reported.
Moving to an *older* version is a rollback, an operator's decision, and is never refused.
"""

from __future__ import annotations

import math
from typing import Any


def held_back(manifest: dict) -> tuple[Any, float] | None:
    """``(what the score was measured on, the score)`` of a checkpoint's manifest, or None when it has none."""
    c = manifest.get("checkpoint") if isinstance(manifest.get("checkpoint"), dict) else manifest
    metrics = c.get("metrics") or {}
    score = metrics.get("val_score")
    data = (c.get("provenance") or {}).get("data") or []
    training = c.get("training") or {}
    if not isinstance(score, (int, float)) or not math.isfinite(score) or not data:
        return None
    try:
        frames = tuple(sorted((str(d["sha256"]), int(d.get("val_frames") or 0)) for d in data))
    except (KeyError, TypeError, ValueError):
        return None
    targets = c.get("targets") or {}
    basis = (
        frames,
        training.get("seed"),
        training.get("val_fraction"),
        tuple(targets.get("names") or ()),
        repr(targets.get("ranges")),
    )
    return basis, float(score)


def refusal(current: dict, candidate: dict, tolerance: float) -> str | None:
    """Why ``candidate`` must not replace ``current`` (their manifests), or None when it may."""
    a, b = held_back(current), held_back(candidate)
    if a is None or b is None or a[0] != b[0]:
        return None  # not measured on the same frames: nothing to compare
    if b[1] > a[1] * (1.0 + tolerance):
        return (
            f"held-back score {b[1]:.4g} is worse than the serving version's {a[1]:.4g} on the same validation frames "
            f"(more than {tolerance:.0%} worse)"
        )
    return None


def is_newer(candidate: str, current: str) -> bool:
    try:
        return int(candidate) > int(current)
    except ValueError:
        return False
