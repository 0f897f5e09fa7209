"""What a robot needs to know to believe one prediction: is the frame like the training data, are the targets
inside the model's declared ranges, and is the fingertip touching anything at all.

:func:`assess` turns a batch's outputs (targets in units and per-frame embedding distances, from
:meth:`tactile.predictor.Predictor.serve_processed`) into one :class:`FrameTrust` per frame:

- ``ood_score``: the frame's embedding distance (:meth:`Predictor._distances`) divided by the median distance of
  the checkpoint's held-out frames (about 1 in distribution); ``ood_level`` is ``in-distribution``, ``shifted``
  (above the 99th percentile of held-out frames' scores) or ``far`` (above every held-out frame's score).
  ``white_fraction_z``: the frame's white fraction against the training frames' (mean, std); beyond
  :data:`WHITE_FRACTION_SIGMAS` the level is at least ``shifted``. Without a usable reference in the checkpoint
  all three are None and ``ood_reason`` says why.
- ``out_of_range``: the targets whose predicted value lies outside the checkpoint's ranges (``meta.targets``),
  i.e. outside everything the model was trained on; an empty list when none does.
- ``contact``: with the sensor's no-contact reference frame (``SensorRecord.reference_frame``), contact is a change
  from it: the mean absolute difference of the processed frames (0..1) above :data:`CONTACT_CHANGE`
  (``contact_basis: "reference_frame"``). Without one it is the predicted depth: ``z`` at or above the low end of
  its training range (``"predicted_depth"``) — a model trained on contact frames only cannot say more than
  that, so this basis is the weaker one. None with ``contact_reason`` when neither is possible.
"""

from __future__ import annotations

import base64
from dataclasses import dataclass, field

import numpy as np

from tactile.predictor import white_fraction

# Mean absolute change (0..1 of full scale) of the processed frame from the no-contact reference above which the
# fingertip is in contact. Set on the simulated hand at 64 px (tactile.sim, sim_tip_0..2): re-rendered no-contact
# frames (camera noise, exposure) differ from their reference by at most 0.009; the shallowest trained press
# (z = 0.5 mm) changes a frame by at least 0.023.
CONTACT_CHANGE = 0.015

LEVELS = ("in-distribution", "shifted", "far")
# A frame whose white fraction (a model-free image statistic) is this many training standard deviations from the
# training mean is at least 'shifted', whatever its embedding: by Chebyshev's inequality at most 1 % of training
# frames are that far, whatever the distribution. A model's embedding can put a blank frame near its training
# frames (a CNN whose activations all go quiet on zero input); the white fraction cannot.
WHITE_FRACTION_SIGMAS = 10.0


@dataclass
class FrameTrust:
    ood_score: float | None = None
    ood_level: str | None = None
    ood_reason: str | None = None
    white_fraction_z: float | None = None
    out_of_range: list[str] = field(default_factory=list)
    contact: bool | None = None
    contact_basis: str | None = None
    contact_score: float | None = None
    contact_reason: str | None = None

    def to_dict(self) -> dict:
        d = dict(self.__dict__)  # flat fields: dataclasses.asdict's deep copy costs ~10x more per frame
        d["out_of_range"] = list(self.out_of_range)
        return d


def decode_reference_frame(text: str | None, size: int) -> tuple[np.ndarray | None, str | None]:
    """A sensor's stored reference frame (base64 PNG, processed) as ``(size, size)`` uint8, or (None, why not)."""
    if not text:
        return None, None
    from tactile.frames import FrameError, decode_frame

    try:
        image = decode_frame(base64.b64decode(text, validate=True))
    except (FrameError, ValueError) as e:
        return None, f"the sensor's reference frame cannot be read ({e}); re-capture it"
    if image.ndim != 2 or image.shape != (size, size):
        return None, (
            f"the sensor's reference frame is {'x'.join(map(str, image.shape))} but this model takes "
            f"{size}x{size} frames (captured for another model); re-capture it"
        )
    return image, None


def reference_change(processed: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Per frame, the mean absolute difference (0..1) between processed frames ``(N, S, S)`` and the reference."""
    diff = np.abs(np.asarray(processed, np.int16) - np.asarray(reference, np.int16)[None])
    return diff.reshape(len(diff), -1).mean(1) / 255.0


def assess(
    predictor,
    processed: np.ndarray,
    values: np.ndarray,
    distances: np.ndarray,
    reference_frame: np.ndarray | None = None,
    reference_reason: str | None = None,
) -> list[FrameTrust]:
    """One :class:`FrameTrust` per frame (see the module docstring)."""
    n = len(values)
    out = [FrameTrust() for _ in range(n)]
    names = list(predictor.target_names)

    problem = predictor.reference_problem()
    if problem is None and n and not np.all(np.isfinite(distances)):
        problem = "the model's embedding does not match the checkpoint's reference"
    if problem is None:
        med, shifted_at, far_at = predictor.frame_levels()
        scores = np.asarray(distances, np.float64) / med
        wf_ref = (predictor.reference or {}).get("white_fraction")
        wf_z = np.zeros(n)
        if wf_ref:
            wf_z = (white_fraction(processed) - wf_ref["mean"]) / max(wf_ref["std"], 1e-6)
        for t, s, z in zip(out, scores, wf_z):
            t.ood_score = round(float(s), 4)
            t.ood_level = LEVELS[2] if s > far_at else LEVELS[1] if s > shifted_at else LEVELS[0]
            if wf_ref:
                t.white_fraction_z = round(float(z), 2)
                if abs(z) > WHITE_FRACTION_SIGMAS and t.ood_level == LEVELS[0]:
                    t.ood_level = LEVELS[1]
    else:
        for t in out:
            t.ood_reason = problem

    lo, hi = predictor.spec.bounds()
    outside = (values < lo) | (values > hi)
    for t, row in zip(out, outside):
        t.out_of_range = [k for k, o in zip(names, row) if o]

    if reference_frame is not None:
        change = reference_change(processed, reference_frame)
        for t, c in zip(out, change):
            t.contact, t.contact_basis, t.contact_score = (
                bool(c > CONTACT_CHANGE),
                "reference_frame",
                round(float(c), 4),
            )
    elif "z" in names:
        z = values[:, names.index("z")]
        z_lo = float(predictor.spec.ranges["z"][0])
        why = "no reference frame for this sensor: judged from the predicted depth against the low end of its training range"
        if reference_reason:
            why = f"{reference_reason}; judged from the predicted depth instead"
        for t, v in zip(out, z):
            t.contact, t.contact_basis, t.contact_score = bool(v >= z_lo), "predicted_depth", round(float(v - z_lo), 4)
            t.contact_reason = why
    else:
        why = reference_reason or "no reference frame for this sensor"
        for t in out:
            t.contact_reason = f"{why}, and the model does not predict depth z"
    return out
