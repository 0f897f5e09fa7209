"""The contact targets a tactile model predicts, and their normalisation.

A model always regresses targets normalised to [-1, 1] from the ranges a dataset declares; the
:class:`TargetSpec` a checkpoint carries turns them back into physical units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, field_validator, model_validator


@dataclass(frozen=True)
class Target:
    name: str  # the name users see in predictions ("z", "Rx", ...)
    unit: str
    column: str  # the Bristol layout's CSV column
    description: str


# The paper's six contact variables, in the order models emit them.
CONTACT_TARGETS: tuple[Target, ...] = (
    Target("z", "mm", "pose_z", "indentation depth"),
    Target("Rx", "deg", "pose_Rx", "tilt about x"),
    Target("Ry", "deg", "pose_Ry", "tilt about y"),
    Target("Fx", "N", "force_x", "tangential force along x"),
    Target("Fy", "N", "force_y", "tangential force along y"),
    Target("Fz", "N", "force_z", "normal force"),
)
# Shear of the Bristol datasets: optional extra targets, never predicted unless asked for.
SHEAR_TARGETS: tuple[Target, ...] = (
    Target("shear_x", "mm", "shear_x", "tangential slide along x before the frame"),
    Target("shear_y", "mm", "shear_y", "tangential slide along y before the frame"),
    Target("shear_Rz", "deg", "shear_Rz", "twist about z before the frame"),
)
ALL_TARGETS: dict[str, Target] = {t.name: t for t in CONTACT_TARGETS + SHEAR_TARGETS}
DEFAULT_TARGET_NAMES: tuple[str, ...] = tuple(t.name for t in CONTACT_TARGETS)
POSE_TARGET_NAMES: tuple[str, ...] = ("z", "Rx", "Ry")
FORCE_TARGET_NAMES: tuple[str, ...] = ("Fx", "Fy", "Fz")


def target(name: str) -> Target:
    try:
        return ALL_TARGETS[name]
    except KeyError:
        raise ValueError(f"unknown contact target {name!r}; known: {', '.join(ALL_TARGETS)}") from None


class TargetSpec(BaseModel):
    """Which targets a model predicts (in output order) and the ranges that normalise them.

    ``ranges[name] = (lo, hi)`` maps ``lo -> -1`` and ``hi -> +1``. Serialisable: checkpoints carry it.
    """

    model_config = ConfigDict(frozen=True)

    names: tuple[str, ...]
    ranges: dict[str, tuple[float, float]]

    @field_validator("names")
    @classmethod
    def _known(cls, names: tuple[str, ...]) -> tuple[str, ...]:
        if not names:
            raise ValueError("a model needs at least one target")
        for n in names:
            target(n)
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate targets in {names}")
        return names

    @model_validator(mode="after")
    def _ranges_cover_names(self) -> TargetSpec:
        for n in self.names:
            if n not in self.ranges:
                raise ValueError(f"no normalisation range for target {n!r}")
            lo, hi = self.ranges[n]
            if not (np.isfinite(lo) and np.isfinite(hi)) or hi <= lo:
                raise ValueError(f"range for {n!r} must be finite with hi > lo, got {(lo, hi)}")
        return self

    @property
    def units(self) -> dict[str, str]:
        return {n: target(n).unit for n in self.names}

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of every target, in output order (float64)."""
        lo = np.array([self.ranges[n][0] for n in self.names], dtype=np.float64)
        hi = np.array([self.ranges[n][1] for n in self.names], dtype=np.float64)
        return lo, hi

    def normalise(self, values: np.ndarray) -> np.ndarray:
        """Physical units -> [-1, 1]; NaN (absent target) stays NaN."""
        lo, hi = self.bounds()
        return (2.0 * (np.asarray(values, dtype=np.float64) - lo) / (hi - lo) - 1.0).astype(np.float32)

    def denormalise(self, values: np.ndarray) -> np.ndarray:
        """[-1, 1] -> physical units."""
        lo, hi = self.bounds()
        return ((np.asarray(values, dtype=np.float64) + 1.0) * 0.5 * (hi - lo) + lo).astype(np.float32)

    def scale(self) -> np.ndarray:
        """Units per normalised unit, per target: turns a normalised MAE into one in units."""
        lo, hi = self.bounds()
        return ((hi - lo) / 2.0).astype(np.float32)


# Targets that are the two in-plane components of one vector in the sensor's frame: turning the skin about its axis
# turns each pair as a 2-D vector and leaves depth and normal force as they are.
IN_PLANE_PAIRS: tuple[tuple[str, str], ...] = (("Rx", "Ry"), ("Fx", "Fy"))
IN_PLANE_TARGETS: frozenset[str] = frozenset(t for pair in IN_PLANE_PAIRS for t in pair)
# Which way those pairs turn when a frame is turned by +d degrees (``PreprocessParams.rotate_deg``, counter-clockwise
# on screen): by IMAGE_TURN_SIGN x d. -1 is what a camera that sees the skin as the image shows gives (the frame's x
# right, y down), and it is what was measured on every sensor here (2026-12-22, ``calibration.label_turn_sign``):
# the tactip parent on cr_tactip and franka_tactip_1, the simulated parent on its held-out fingertip. Training
# uses it; a calibration measures it again for its own sensor.
IMAGE_TURN_SIGN = -1


def turnable(names: tuple[str, ...]) -> bool:
    """Whether ``names`` can be turned in plane: every target of a pair comes with its partner."""
    return all((a in names) == (b in names) for a, b in IN_PLANE_PAIRS)


def turn_angles(max_deg: float, views: int) -> tuple[float, ...]:
    """The skin angles of turned views: ``views`` evenly over [-max_deg, +max_deg], the unturned one in the middle;
    ``(0.0,)`` when ``max_deg`` is 0 (off). Raises ValueError for an angle outside [0, 45] (or NaN) or a view count
    that is not odd and at least 3. The one check of the calibration's and the training's turned views."""
    if not 0 <= max_deg <= 45:  # (also refuses NaN)
        raise ValueError(f"the largest turn must be 0 (off) or an angle up to 45 degrees, not {max_deg}")
    if views < 3 or views % 2 == 0:
        raise ValueError(
            f"the turned views must be an odd number of at least 3 (the unturned in the middle), not {views}"
        )
    return tuple(float(d) for d in np.linspace(-max_deg, max_deg, views)) if max_deg else (0.0,)


def turn_in_plane(values: np.ndarray, names: tuple[str, ...], degrees: float) -> np.ndarray:
    """``values`` (N, T) in physical units over ``names``, with every in-plane pair turned by ``degrees``
    (counter-clockwise, x towards y). A pair with either component NaN becomes NaN in both."""
    if not turnable(names):
        raise ValueError(f"targets {names} hold half of an in-plane pair; they cannot be turned")
    dtype = np.asarray(values).dtype
    out = np.array(values, dtype=np.float64, copy=True)
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    for a, b in IN_PLANE_PAIRS:
        if a in names:
            i, j = names.index(a), names.index(b)
            x, y = out[:, i].copy(), out[:, j].copy()
            out[:, i], out[:, j] = c * x - s * y, s * x + c * y
    return out.astype(dtype if dtype.kind == "f" else np.float64)


# The training losses on normalised targets. "mse" is what every model here was trained with until 2026-12-24;
# "l1" is the error the targets are scored by (MAE), whose minimiser is the conditional median rather than the
# mean, so a few frames whose labels disagree with their images pull on it less.
LOSSES: tuple[str, ...] = ("mse", "l1")


def masked_loss(pred, y, mask, kind: str = "mse"):
    """Mean ``kind`` loss (``LOSSES``) of ``pred`` against ``y`` (torch tensors, normalised targets) over the
    entries ``mask`` marks labelled: an unlabelled target (a folder without forces) adds neither loss nor
    gradient. The one loss of training and calibration."""
    if kind == "mse":
        err = (pred - y) ** 2
    elif kind == "l1":
        err = (pred - y).abs()
    else:
        raise ValueError(f"loss must be one of {', '.join(LOSSES)}, not {kind!r}")
    return (err * mask).sum() / mask.sum().clamp(min=1.0)
