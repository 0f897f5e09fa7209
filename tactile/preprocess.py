"""The one image preprocessing pipeline shared by training and serving.

It is the Bristol group's pipeline, parameterised by the ``processed_image_params.json`` their datasets
carry: grey -> crop to ``bbox`` -> resize -> adaptive threshold ``[block, C]`` -> circle mask.

Already-processed frames (what ``processed_images/`` folders hold, and what a rig may send) are
recognised by content, per frame: a single-channel 8-bit image whose only values are 0 and 255 (or, for a
JPEG copy, nearly all pixels near 0 or 255) has been thresholded already, so cropping, thresholding and
masking are skipped; it is snapped back to 0/255 and only resized, whatever its size.
Anything else (grey levels, colour) is a raw camera frame and gets the whole pipeline. The decision is
a pure function of the pixels, so training and serving make it identically. ``input_mode`` can pin it
to ``raw`` or ``processed`` instead.

The output is a uint8 ``(size, size)`` image; :func:`to_tensor` scales it to float32 ``[0, 1]`` with a
channel axis. Everything is OpenCV with fixed interpolation, so the same params give the same bytes.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from tactile.frames import FrameError

InputMode = Literal["auto", "raw", "processed"]


class PreprocessParams(BaseModel):
    """Everything that decides the tensor a model sees. A checkpoint carries one."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    # Model input side in pixels (square). 128 for the CNN and CPU ViTs, 224 for the paper's ViT-B/16.
    size: int = Field(128, ge=8, le=1024)
    # Crop [x0, y0, x1, y1] of the raw camera frame; None = no crop.
    bbox: tuple[int, int, int, int] | None = None
    # Adaptive threshold [block, C] (Gaussian, as the group's code); None = keep grey levels.
    thresh: tuple[int, int] | None = None
    # Circle mask radius in bbox pixels (scaled with the resize); None = no mask.
    circle_mask_radius: float | None = None
    input_mode: InputMode = "auto"
    # In-plane rotation of the skin in degrees, counter-clockwise, applied to the frame (about the crop's centre)
    # before it is resized. Two TacTips mounted at different angles to their tool frames see the same contact as
    # rotated images: rotating the new one's frames onto the model's training sensor makes its tilt axes agree.
    # 0 = as the camera sees it. Set at registration when the mounting is known; a calibration estimates it.
    rotate_deg: float = Field(0.0, ge=-360.0, le=360.0)
    # Gamma on the processed frame's grey levels, applied last (255 * (v / 255) ** gamma). The resize leaves a
    # pin's edge pixels grey in proportion to how much of them the pin covers; below 1 brightens them, so pins look
    # larger, above 1 smaller. A model trained on one skin is sensitive to how large its pins look: the shipped
    # tactip's zero-shot tilt error on 150 frames of franka_tactip_1 (a standard TacTip; its own cr_tactip is a
    # "midi"), turned 117.5 deg, falls from 4.9 / 5.8 to 3.8 / 4.1 deg at 0.7, while on cr_tactip 0.85 doubles its
    # error. 1 = as preprocessed; a calibration estimates it. No effect on a binary output (a threshold at the
    # model's size), whose pixels are all 0 or 255.
    gamma: float = Field(1.0, ge=0.2, le=5.0)

    @field_validator("bbox")
    @classmethod
    def _bbox_ok(cls, v):
        if v is not None:
            x0, y0, x1, y1 = v
            if x0 < 0 or y0 < 0 or x1 <= x0 or y1 <= y0:
                raise ValueError(f"bbox must be [x0, y0, x1, y1] with x1 > x0 >= 0 and y1 > y0 >= 0, got {v}")
        return v

    @field_validator("thresh")
    @classmethod
    def _thresh_ok(cls, v):
        if v is not None and (v[0] < 3 or v[0] % 2 == 0):
            raise ValueError(f"adaptive threshold block must be odd and >= 3, got {v[0]}")
        return v

    @classmethod
    def from_bristol_json(cls, path: str | Path, size: int = 128, **overrides) -> PreprocessParams:
        """Read a dataset's ``processed_image_params.json`` (extra collection keys are ignored)."""
        raw = json.loads(Path(path).read_text())
        fields = {k: raw[k] for k in ("bbox", "thresh", "circle_mask_radius") if raw.get(k) is not None}
        return cls(size=size, **{**fields, **overrides})

    def with_overrides(self, **overrides) -> PreprocessParams:
        return self.model_validate({**self.model_dump(), **overrides})


# What a sensor may change about its model's preprocessing: where its skin sits in the camera frame and at what
# angle, its lighting (threshold), how large its pins look (gamma) and what its frames are. Never ``size``: that is
# the model's input, and a different one makes every prediction fail.
OVERRIDE_KEYS = ("bbox", "thresh", "circle_mask_radius", "input_mode", "rotate_deg", "gamma")


class OverrideError(ValueError):
    """A sensor's preprocess overrides that cannot apply; the message names the key and what is allowed."""


def validate_overrides(overrides, base: PreprocessParams | dict | None = None) -> PreprocessParams:
    """The one check of a sensor's ``preprocess_overrides``, used by the store, the service and the predictor.

    ``overrides`` must be a JSON object with keys from :data:`OVERRIDE_KEYS` whose values are valid on ``base``
    (the checkpoint's params; the defaults when not known, as in the store, which does not read checkpoints for
    this). Returns the params a frame of that sensor is preprocessed with; raises :class:`OverrideError`.
    """
    if base is None:
        base = PreprocessParams()
    elif not isinstance(base, PreprocessParams):
        base = PreprocessParams.model_validate(base)
    if not overrides:
        return base
    if not isinstance(overrides, dict):
        raise OverrideError(f"preprocess_overrides must be a JSON object, got {type(overrides).__name__}")
    bad = sorted(set(overrides) - set(OVERRIDE_KEYS))
    if bad:
        why = " (size is the model's input side and comes from the checkpoint)" if "size" in bad else ""
        raise OverrideError(f"preprocess_overrides may set {list(OVERRIDE_KEYS)}, not {bad}{why}")
    try:
        return base.with_overrides(**overrides)
    except ValueError as e:  # pydantic's ValidationError is a ValueError
        errors = getattr(e, "errors", None)
        if callable(errors):
            parts = [f"{'.'.join(str(p) for p in err.get('loc', ()))}: {err.get('msg', '')}" for err in errors()]
            raise OverrideError("invalid preprocess_overrides: " + "; ".join(parts)) from None
        raise OverrideError(f"invalid preprocess_overrides: {e}") from None


# A JPEG copy of a processed (binary) frame is no longer exactly 0/255: the codec leaves values near both ends
# and a little ringing at pin edges. Measured on the real sets' frames: at JPEG quality 50 at most 0.75 % of the
# pixels lie in (48, 208), at 75 and above none; a raw camera frame (simulated or real) has 25 % or more there.
_MID_LO, _MID_HI = 48, 208
_MAX_MID_FRACTION = 0.02


def is_processed(image: np.ndarray) -> bool:
    """A single-channel image holding only values near 0 and 255 has been thresholded already (exactly 0/255
    for a PNG, nearly so for a JPEG copy of one)."""
    if image.ndim != 2 or image.dtype != np.uint8:
        return False
    # Fast path without a histogram: every pixel is 0 or 255.
    if np.all((image == 0) | (image == 255)):
        return True
    mid = np.count_nonzero((image > _MID_LO) & (image < _MID_HI))
    return mid <= _MAX_MID_FRACTION * image.size


def _binarise(grey: np.ndarray) -> np.ndarray:
    """Snap a nearly binary frame (a JPEG copy of a processed one) back to 0/255, so it gives the model the
    same input as the PNG it was made from."""
    if np.all((grey == 0) | (grey == 255)):
        return grey
    return np.where(grey >= 128, np.uint8(255), np.uint8(0))


def _to_grey(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 1:
        return image[:, :, 0]
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    raise FrameError(f"frame has shape {image.shape}; expected grey (H, W) or colour (H, W, 3|4)")


def _circle_mask(size: int, radius: float) -> np.ndarray:
    mask = np.zeros((size, size), np.uint8)
    c = (size - 1) / 2.0
    yy, xx = np.ogrid[:size, :size]
    mask[(yy - c) ** 2 + (xx - c) ** 2 <= radius**2] = 255
    return mask


def rotate_frame(image: np.ndarray, degrees: float, binary: bool) -> np.ndarray:
    """Rotate about the image centre at full resolution (before any resize, so pins keep their shape); a binary
    frame is snapped back to 0/255 so it stays what a processed frame is."""
    h, w = image.shape
    m = cv2.getRotationMatrix2D(((w - 1) / 2.0, (h - 1) / 2.0), degrees, 1.0)
    out = cv2.warpAffine(image, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return _binarise(out) if binary else out


@functools.lru_cache(maxsize=64)
def _gamma_table(gamma: float) -> np.ndarray:
    return np.round(255.0 * (np.arange(256) / 255.0) ** gamma).astype(np.uint8)


def apply_gamma(processed: np.ndarray, gamma: float) -> np.ndarray:
    """``PreprocessParams.gamma`` on processed uint8 frames (the last step of :func:`preprocess`)."""
    return processed if gamma == 1.0 else _gamma_table(float(gamma))[processed]


def preprocess(image: np.ndarray, params: PreprocessParams) -> np.ndarray:
    """Decoded frame (uint8, grey or BGR) -> processed uint8 ``(size, size)`` image."""
    if image.dtype != np.uint8:
        raise FrameError(f"frame has dtype {image.dtype}; only 8-bit frames are supported")
    if image.size == 0:
        raise FrameError("frame is empty")
    grey = _to_grey(image)
    processed = params.input_mode == "processed" or (params.input_mode == "auto" and is_processed(grey))
    if processed:
        grey = _binarise(grey)
        if params.rotate_deg % 360:
            # Not snapped back to 0/255: thresholding the interpolated edges changes every pin's area by how the
            # turn falls on the pixel grid. A quarter turn of a frame whose width and height differ by an odd number
            # samples every edge halfway between two pixels, and the snap grew the pins by 8 % of the frame's white
            # (franka_tactip_1, 440x445), which made 90 and 270 deg look better to a parent than the skin's own angle.
            # The resize below averages the grey edges as it averages any processed frame's.
            grey = rotate_frame(grey, params.rotate_deg, binary=False)
        return apply_gamma(cv2.resize(grey, (params.size, params.size), interpolation=cv2.INTER_AREA), params.gamma)

    if params.bbox is not None:
        x0, y0, x1, y1 = params.bbox
        h, w = grey.shape
        if x1 > w or y1 > h:
            raise FrameError(
                f"frame is {w}x{h} but the sensor's crop box {list(params.bbox)} needs at least {x1}x{y1}; if it is an "
                "already-processed (thresholded) frame saved as JPEG (no longer exactly black and white, so taken for a "
                'raw camera frame), send it as PNG or set preprocess_overrides {"input_mode": "processed"}'
            )
        grey = grey[y0:y1, x0:x1]
    if params.rotate_deg % 360:
        grey = rotate_frame(grey, params.rotate_deg, binary=False)
    crop_w = grey.shape[1]
    out = cv2.resize(grey, (params.size, params.size), interpolation=cv2.INTER_AREA)
    if params.thresh is not None:
        block, c = params.thresh
        # The block is given for the crop's resolution; scale it to the model's, keeping it odd and >= 3.
        block = max(3, int(round(block * params.size / crop_w)) | 1)
        out = cv2.adaptiveThreshold(out, 255, cv2.ADAPTIVE_THRESH_GAUSSIAN_C, cv2.THRESH_BINARY, block, c)
    if params.circle_mask_radius is not None:
        r = params.circle_mask_radius * params.size / crop_w
        out = cv2.bitwise_and(out, _circle_mask(params.size, r))
    return apply_gamma(out, params.gamma)


def to_tensor(processed: np.ndarray | list[np.ndarray]):
    """Processed uint8 image(s) -> float32 torch tensor ``(1, H, W)`` or ``(B, 1, H, W)`` in [0, 1]."""
    import torch

    arr = np.stack(processed) if isinstance(processed, list) else processed
    t = torch.from_numpy(np.ascontiguousarray(arr)).to(torch.float32).div_(255.0)
    return t.unsqueeze(-3)
