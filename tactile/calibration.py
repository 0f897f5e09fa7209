"""Calibration: adapting a published model to a new fingertip from a few labelled frames.

A calibration takes a parent version (what the sensor is bound to, or that version's own parent when it is
itself an adapter), a CSV in the Bristol layout (``sensor_image`` + any of ``pose_z``, ``pose_Rx``, ``pose_Ry``,
``force_x``, ``force_y``, ``force_z``) and one frame per row, and produces an *adapter*: a few tensors applied
on top of the parent, never a full copy of it.

- CNN (``simple_cnn``, ``simple_cnn_lite``): candidates that are all closed-form once the frames' features are
  computed, chosen by k-fold cross-validation on the fitting frames: an affine map of the outputs (per target a
  row of a T x T matrix plus an offset, ridge-regularised towards the identity: it covers per-target scale and
  offset and the rotation between two sensors' tilt axes), the same after re-estimating the batch-norm statistics
  on the new fingertip's frames (AdaBN, no labels used), and a re-fitted output layer (ridge towards the parent's
  weights) with or without those statistics. The identity (no change) is a candidate too.
- TacViT: a fresh LoRA adapter (peft) on the attention projections of the parent's (merged) encoder plus the
  head's last layer, trained by AdamW on the fitting frames within the time budget, then the affine map.

Before/after: a seeded part of the uploaded frames (``holdout``) is held back from everything above. The
calibration is *better* only when the mean normalised MAE over the labelled targets (each target's MAE divided
by half its declared range, the units the model regresses in) is lower after than before; "before" is what the
sensor is served now. Otherwise the result says so and nobody binds it.

Adapter versions are ordinary store versions whose manifest carries an ``adapter`` section (kind, config,
parent ``name:version`` and the parent's weights sha256) next to the parent's ``checkpoint`` section; their
``model.safetensors`` holds only the adapter tensors. :func:`load_version` loads either kind of version.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tactile.checkpoint import CheckpointMeta, load_model, read_manifest, read_weights
from tactile.frames import FrameError, decode_frame
from tactile.preprocess import apply_gamma, preprocess
from tactile.targets import (
    IN_PLANE_TARGETS,
    LOSSES,
    TargetSpec,
    masked_loss,
    target,
    turn_angles,
    turn_in_plane,
    turnable,
)

ADAPTER_FORMAT = 1
# CSV columns a calibration may label (the Bristol layout's names), and the targets they are.
CALIBRATION_COLUMNS = {
    "pose_z": "z",
    "pose_Rx": "Rx",
    "pose_Ry": "Ry",
    "force_x": "Fx",
    "force_y": "Fy",
    "force_z": "Fz",
}
# Labels may lie this fraction of a target's declared range beyond either end: a linear output extrapolates a
# little (the franka fingertip's z reaches 6 mm against a cr-trained model's 1-5 mm), while a label in the wrong
# unit (m for mm, a force in grams) lands far outside and is refused.
RANGE_MARGIN = 0.25
# A calibration binds only when its held-back score (normalised MAE) is lower by more than this: a millionth of half
# a target's range, far below any label's precision and above float32 rounding of a near-zero score.
MIN_IMPROVEMENT = 1e-6
LORA_TARGETS = ("q_proj", "k_proj", "v_proj")
CNN_ARCHS = ("simple_cnn", "simple_cnn_lite")
ENV_TEST_HOLD = "TACTILE_CALIBRATION_TEST_HOLD_S"


class CalibrationError(ValueError):
    """Calibration input that cannot be used; the message names the row or file."""


class CalibrationCancelled(Exception):
    """Raised inside a calibration when its caller asked it to stop."""


# ----------------------------------------------------------------------------------------------- input


@dataclass
class CalibrationSet:
    names: list[str]  # frame file names, in CSV row order
    values: np.ndarray  # (N, T) in units over the parent's targets; NaN where the CSV has no column
    labelled: tuple[str, ...]  # the parent's targets the CSV labels
    images: np.ndarray | None = None  # (N, S, S) uint8, preprocessed for the parent
    # The decoded frames and the preprocessing ``images`` were made with: a calibration that estimates the skin's
    # rotation preprocesses them again at other angles. None = only ``images`` is known (no rotation estimate).
    decoded: list[np.ndarray] | None = None
    params: Any = None  # tactile.preprocess.PreprocessParams

    def at_rotation(self, degrees: float, idx=None, gamma: float | None = None) -> np.ndarray:
        """The frames (all, or ``idx``) preprocessed as ``images`` were, but with the skin turned by ``degrees``
        (any angle: past a whole turn either way it is brought back into the preprocessing's -360..360), and at
        ``gamma`` when given (``PreprocessParams.gamma``)."""
        params = self.params.with_overrides(rotate_deg=math.fmod(float(degrees), 360.0))
        if gamma is not None:
            params = params.with_overrides(gamma=float(gamma))
        pick = range(len(self.decoded)) if idx is None else idx
        return np.stack([preprocess(self.decoded[i], params) for i in pick])


def parse_targets_csv(text: str | bytes, spec: TargetSpec, margin: float = RANGE_MARGIN) -> CalibrationSet:
    """Rows of a Bristol-layout CSV -> names and labels over ``spec``'s targets, every problem naming its row."""
    if isinstance(text, (bytes, bytearray)):
        try:
            text = bytes(text).decode("utf-8-sig")
        except UnicodeDecodeError as e:
            raise CalibrationError(f"targets CSV is not UTF-8 text ({e})") from None
    reader = csv.DictReader(io.StringIO(text))
    columns = [c.strip() for c in (reader.fieldnames or [])]
    if not columns:
        raise CalibrationError("targets CSV is empty; expected a header with sensor_image and label columns")
    reader.fieldnames = columns
    if "sensor_image" not in columns:
        raise CalibrationError(f"targets CSV has no 'sensor_image' column (columns: {', '.join(columns)})")
    present = {CALIBRATION_COLUMNS[c] for c in columns if c in CALIBRATION_COLUMNS}
    labelled = tuple(t for t in spec.names if t in present)
    if not labelled:
        wanted = ", ".join(target(t).column for t in spec.names)
        raise CalibrationError(f"targets CSV labels none of the model's targets (expected any of: {wanted})")
    names: list[str] = []
    seen: dict[str, int] = {}
    rows = []
    for i, row in enumerate(reader, start=1):
        if None in row:
            raise CalibrationError(f"targets CSV row {i}: more fields than the header has columns")
        name = (row.get("sensor_image") or "").strip()
        if not name or "/" in name or "\\" in name or name in (".", ".."):
            raise CalibrationError(f"targets CSV row {i}: sensor_image {name!r} is not a plain file name")
        if name in seen:
            raise CalibrationError(f"targets CSV row {i}: frame {name!r} is already named in row {seen[name]}")
        seen[name] = i
        vals = []
        for t in spec.names:
            if t not in labelled:
                vals.append(np.nan)
                continue
            col = target(t).column
            raw = (row.get(col) or "").strip()
            try:
                v = float(raw)
            except ValueError:
                raise CalibrationError(f"targets CSV row {i} ({name}): {col} = {raw!r} is not a number") from None
            if not math.isfinite(v):
                raise CalibrationError(f"targets CSV row {i} ({name}): {col} = {raw!r} is not finite")
            lo, hi = spec.ranges[t]
            pad = margin * (hi - lo)
            if not lo - pad <= v <= hi + pad:
                raise CalibrationError(
                    f"targets CSV row {i} ({name}): {col} = {v:g} {target(t).unit} is outside the model's range "
                    f"[{lo:g}, {hi:g}] (with a margin of {margin:.0%} of it: [{lo - pad:g}, {hi + pad:g}]); "
                    "check the unit"
                )
            vals.append(v)
        names.append(name)
        rows.append(vals)
    if not rows:
        raise CalibrationError("targets CSV has a header but no rows")
    return CalibrationSet(names, np.asarray(rows, np.float32).reshape(len(rows), len(spec.names)), labelled)


def prepare_set(
    csv_text: str | bytes,
    frames: dict[str, bytes],
    meta: CheckpointMeta,
    overrides: dict | None = None,
    *,
    min_frames: int = 10,
    max_frames: int = 1000,
    max_side: int = 4096,
    max_bytes: int = 8 * 1024 * 1024,
) -> CalibrationSet:
    """Validate an upload (CSV + ``{file name: bytes}``) against the parent and preprocess every frame.

    Every row needs its frame and every frame its row; each frame must decode and fit the sensor's preprocessing.
    """
    cal = parse_targets_csv(csv_text, meta.targets)
    missing = [(i, n) for i, n in enumerate(cal.names, start=1) if n not in frames]
    if missing:
        i, n = missing[0]
        more = f" (and {len(missing) - 1} more rows)" if len(missing) > 1 else ""
        raise CalibrationError(f"targets CSV row {i} names frame {n!r}, which was not uploaded{more}")
    extra = sorted(set(frames) - set(cal.names))
    if extra:
        more = f" (and {len(extra) - 1} more)" if len(extra) > 1 else ""
        raise CalibrationError(f"frame {extra[0]!r} was uploaded but no row of the targets CSV names it{more}")
    if len(cal.names) < min_frames:
        raise CalibrationError(f"{len(cal.names)} labelled frames; a calibration needs at least {min_frames}")
    if len(cal.names) > max_frames:
        raise CalibrationError(f"{len(cal.names)} labelled frames; a calibration takes at most {max_frames}")
    params = meta.preprocess.with_overrides(**overrides) if overrides else meta.preprocess
    images = np.empty((len(cal.names), params.size, params.size), np.uint8)
    decoded = []
    for k, name in enumerate(cal.names):
        try:
            decoded.append(decode_frame(frames[name], max_side=max_side, max_bytes=max_bytes))
            images[k] = preprocess(decoded[-1], params)
        except FrameError as e:
            raise CalibrationError(f"frame {name!r} (row {k + 1}): {e}") from None
    cal.images, cal.decoded, cal.params = images, decoded, params
    return cal


def read_bristol_dir(root: str | Path, n: int | None = None, seed: int | None = None) -> tuple[bytes, dict[str, bytes]]:
    """A Bristol-layout folder (targets_images.csv + processed_images/) -> (CSV bytes, {file: bytes}).

    ``n`` keeps the first N rows, or a seeded random N when ``seed`` is given; the CSV is rewritten with only those
    rows, so what is uploaded is exactly what is used. The rows are chosen by the client library's reader (it must
    work without this package), so ``tactile-calibrate`` and ``TactileClient.calibrate`` send the same frames."""
    from tactile_client.calibration import read_bristol_dir as read

    try:
        return read(root, n, seed)
    except (FileNotFoundError, ValueError) as e:
        raise CalibrationError(str(e)) from None


# ----------------------------------------------------------------------------------------------- the adapted model


def _torch():
    import torch

    return torch


def _bn_names(model) -> list[str]:
    torch = _torch()
    return [n for n, m in model.named_modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]


def _last_linear(model, arch: str) -> str:
    return "out" if arch in CNN_ARCHS else f"head.{len(model.head) - 1}"


def adapt_model(base, arch: str, config: dict, tensors: dict | None = None, merged: bool = True):
    """Apply an adapter (``config`` + ``tensors``) to a freshly loaded parent model, in place; returns the model.

    The result is a plain model of the parent's architecture. With ``merged=False`` a LoRA adapter is put in as
    peft modules instead (what training uses; :func:`merge_adapter` folds them). ``merged=True`` folds the LoRA
    matrices into the base weights directly (W += alpha / r * B A, peft's own formula): the serving process then
    never imports peft, whose import holds the interpreter for seconds while fingertips stream.
    """
    torch = _torch()
    tensors = dict(tensors or {})
    if config.get("format") != ADAPTER_FORMAT:
        raise CalibrationError(
            f"adapter format {config.get('format')!r} is not supported (this code reads {ADAPTER_FORMAT})"
        )
    sd = base.state_dict()
    if config.get("bn_stats"):
        for bn in _bn_names(base):
            for stat in ("running_mean", "running_var"):
                k = f"{bn}.{stat}"
                if k not in tensors:
                    raise CalibrationError(f"adapter lacks tensor {k!r}")
                if tuple(tensors[k].shape) != tuple(sd[k].shape):
                    raise CalibrationError(
                        f"adapter tensor {k!r} has shape {tuple(tensors[k].shape)}, expected {tuple(sd[k].shape)}"
                    )
                sd[k].copy_(tensors.pop(k))
    if config.get("bn_params"):
        for bn in _bn_names(base):
            for part in ("weight", "bias"):
                _copy_tensor(sd, tensors, f"{bn}.{part}")
    for conv in config.get("convs") or []:
        for k in [k for k in sd if k.startswith(conv + ".")]:
            _copy_tensor(sd, tensors, k)
    if config.get("lora") and merged:
        _merge_lora_tensors(
            base, config["lora"], {k: tensors.pop(k) for k in [k for k in tensors if k.startswith("lora.")]}
        )
    elif config.get("lora"):
        _inject_lora(base, config["lora"])
        lora_sd = {k[len("lora.") :]: v for k, v in list(tensors.items()) if k.startswith("lora.")}
        for k in lora_sd:
            tensors.pop("lora." + k)
        own = {
            n: p for n, p in getattr(base, config["lora"].get("module", "encoder")).named_parameters() if "lora_" in n
        }
        if set(own) != set(lora_sd):
            missing = sorted(set(own) - set(lora_sd))[:1]
            unexpected = sorted(set(lora_sd) - set(own))[:1]
            raise CalibrationError(
                f"adapter LoRA tensors do not fit the parent (missing {missing}, unexpected {unexpected})"
            )
        with torch.no_grad():
            for n, p in own.items():
                if tuple(p.shape) != tuple(lora_sd[n].shape):
                    raise CalibrationError(
                        f"adapter tensor 'lora.{n}' has shape {tuple(lora_sd[n].shape)}, expected {tuple(p.shape)}"
                    )
                p.copy_(lora_sd[n])
    last = _last_linear(base, arch)
    if config.get("head"):
        for part in ("weight", "bias"):
            k = f"{last}.{part}"
            if k not in tensors or tuple(tensors[k].shape) != tuple(sd[k].shape):
                raise CalibrationError(f"adapter tensor {k!r} is missing or has the wrong shape")
            sd[k].copy_(tensors.pop(k))
    if config.get("affine"):
        w, b = tensors.pop("affine.weight", None), tensors.pop("affine.bias", None)
        t = base.num_targets
        if w is None or b is None or tuple(w.shape) != (t, t) or tuple(b.shape) != (t,):
            raise CalibrationError(f"adapter affine map must be affine.weight ({t}, {t}) and affine.bias ({t},)")
        # y' = W y + b on the normalised outputs folds into the last linear layer: exact, and nothing extra to run.
        lin = base.get_submodule(last)
        with torch.no_grad():
            lin.weight.copy_(w.to(lin.weight.dtype) @ lin.weight)
            lin.bias.copy_(w.to(lin.bias.dtype) @ lin.bias + b.to(lin.bias.dtype))
    if tensors:
        raise CalibrationError(f"adapter has tensors this configuration does not use: {sorted(tensors)[:3]}")
    return base.eval()


def lora_pairs(tensors: dict) -> dict[str, dict[str, Any]]:
    """Stored peft LoRA tensors (``lora.model.<path>.lora_A|lora_B.calibration.weight``) -> ``{path: {part: t}}``."""
    pairs: dict[str, dict[str, Any]] = {}
    for k, v in tensors.items():
        body = k[len("lora.") :]
        for part in ("lora_A", "lora_B"):
            marker = f".{part}.calibration.weight"
            if body.endswith(marker) and body.startswith("model."):
                pairs.setdefault(body[len("model.") : -len(marker)], {})[part] = v
                break
        else:
            raise CalibrationError(f"adapter tensor {k!r} is not a LoRA A/B matrix of this adapter")
    if not pairs:
        raise CalibrationError("adapter names LoRA but holds no LoRA tensors")
    return pairs


def check_lora_fit(path: str, lin, ab: dict, r: int) -> None:
    """CalibrationError unless ``lin`` is a Linear layer the pair ``ab`` of rank ``r`` fits."""
    torch = _torch()
    a, b = ab.get("lora_A"), ab.get("lora_B")
    if (
        not isinstance(lin, torch.nn.Linear)
        or a is None
        or b is None
        or tuple(a.shape) != (int(r), lin.in_features)
        or tuple(b.shape) != (lin.out_features, int(r))
    ):
        raise CalibrationError(f"adapter LoRA tensors for {path!r} do not fit the parent's layer")


def _merge_lora_tensors(model, lora: dict, tensors: dict) -> None:
    """Fold stored peft LoRA tensors (``lora.model.<path>.lora_A.calibration.weight`` and ``lora_B``) into the
    Linear layers they adapt: W += alpha / r * B @ A."""
    torch = _torch()
    if getattr(model, "has_lora", False):
        model.merge_lora()
    module = model.get_submodule(lora.get("module", "encoder"))
    scale = float(lora["alpha"]) / float(lora["r"])
    pairs = lora_pairs(tensors)
    with torch.no_grad():
        for path, ab in pairs.items():
            try:
                lin = module.get_submodule(path)
            except AttributeError:
                raise CalibrationError(f"adapter LoRA tensors name {path!r}, which the parent does not have") from None
            check_lora_fit(path, lin, ab, lora["r"])
            a, b = ab["lora_A"], ab["lora_B"]
            lin.weight += scale * (b.to(lin.weight.dtype) @ a.to(lin.weight.dtype))
    if lora.get("module", "encoder") == "encoder" and "lora_merged" in model.config:
        model.config["lora_merged"] = True


def _copy_tensor(sd: dict, tensors: dict, k: str) -> None:
    if k not in tensors:
        raise CalibrationError(f"adapter lacks tensor {k!r}")
    if k not in sd or tuple(tensors[k].shape) != tuple(sd[k].shape):
        raise CalibrationError(f"adapter tensor {k!r} does not fit the parent")
    sd[k].copy_(tensors.pop(k))


def _conv_names(model) -> list[str]:
    torch = _torch()
    return [n for n, m in model.named_modules() if isinstance(m, torch.nn.Conv2d)]


def _inject_lora(model, lora: dict) -> None:
    """A fresh LoRA adapter (peft) on a submodule: the (merged) TacViT encoder's attention projections, or the
    CNN's fully connected layers (``module`` "fc", targets "1" and "4")."""
    from peft import LoraConfig, LoraModel

    if getattr(model, "has_lora", False):
        model.merge_lora()  # the parent's own adapters first: the fresh one goes on the merged encoder
    cfg = LoraConfig(
        r=int(lora["r"]),
        lora_alpha=int(lora["alpha"]),
        lora_dropout=0.0,
        target_modules=list(lora.get("targets", LORA_TARGETS)),
    )
    module = lora.get("module", "encoder")
    setattr(model, module, LoraModel(getattr(model, module), cfg, "calibration"))


def merge_adapter(model):
    """Fold an injected LoRA adapter into the base weights (peft ``merge_and_unload``)."""
    import sys

    if "peft" not in sys.modules:
        return model  # nothing can hold a peft module then (and the import is not free)
    from peft import LoraModel

    for module in ("encoder", "fc"):
        if isinstance(getattr(model, module, None), LoraModel):
            setattr(model, module, getattr(model, module).merge_and_unload())
            if module == "encoder":
                model.config["lora_merged"] = True
    return model


def is_adapter(manifest: dict) -> bool:
    return isinstance(manifest.get("adapter"), dict)


def load_version(store, name: str, version: str, merge: bool = True):
    """(model, meta, manifest) of a store version: a full checkpoint, or its parent with the adapter applied.

    Every file is read once and verified in memory (sha256), the parent's hash is checked against what the
    adapter recorded, so an adapter is never applied to a parent other than the one it was fitted on."""
    from model_store.errors import IntegrityError

    manifest = store.manifest(name, version)
    weights = store.weights_bytes(name, version)
    if not is_adapter(manifest):
        meta = read_manifest(manifest)
        return load_model(weights, meta), meta, manifest
    ad = manifest["adapter"]
    parent = manifest.get("parent") or ad.get("parent")
    pname, _, pversion = str(parent).partition(":")
    pmanifest = store.manifest(pname, pversion)
    if is_adapter(pmanifest):
        raise IntegrityError(
            f"{name}:{version}: its parent {parent} is itself an adapter; adapters sit on full checkpoints"
        )
    psha = pmanifest.get("files", {}).get("model.safetensors")
    if psha != ad.get("parent_sha256"):
        raise IntegrityError(
            f"{name}:{version}: parent {parent} has weights sha256 {str(psha)[:12]}..., but the adapter was fitted on "
            f"{str(ad.get('parent_sha256'))[:12]}...; refused"
        )
    pmeta = read_manifest(pmanifest)
    base = load_model(store.weights_bytes(pname, pversion), pmeta)
    model = adapt_model(base, pmeta.arch, ad.get("config") or {}, read_weights(weights))
    if merge:
        merge_adapter(model)
    return model, read_manifest(manifest), manifest


def adapter_parent(manifest: dict) -> tuple[str, str] | None:
    """``(name, version)`` of the full checkpoint an adapter version applies to; None for a full checkpoint."""
    if not is_adapter(manifest):
        return None
    parent = manifest.get("parent") or manifest["adapter"].get("parent")
    pname, _, pversion = str(parent).partition(":")
    return pname, pversion


def read_adapter(store, name: str, version: str, parent_sha256: str) -> tuple[dict, dict]:
    """``(config, tensors)`` of an adapter version, verified (sha256 of its files), for an adapter bank whose
    parent's weights have ``parent_sha256``: an adapter fitted on other weights is refused."""
    from model_store.errors import IntegrityError

    manifest = store.manifest(name, version)
    if not is_adapter(manifest):
        raise IntegrityError(f"{name}:{version} is a full checkpoint, not an adapter")
    ad = manifest["adapter"]
    if ad.get("parent_sha256") != parent_sha256:
        raise IntegrityError(
            f"{name}:{version}: the adapter was fitted on weights {str(ad.get('parent_sha256'))[:12]}..., not on "
            f"{str(parent_sha256)[:12]}...; refused"
        )
    return dict(ad.get("config") or {}), read_weights(store.weights_bytes(name, version))


def validate_adapter(store) -> Callable[[Path, dict], None]:
    """A store ``publish(validate=...)`` hook for adapter versions: the adapter applies to its parent and the result
    gives finite outputs of the right shape for a blank frame."""

    def check(weights_path: Path, manifest: dict) -> None:
        torch = _torch()
        ad = manifest["adapter"]
        pname, _, pversion = str(manifest.get("parent")).partition(":")
        pmanifest = store.manifest(pname, pversion)
        if pmanifest.get("files", {}).get("model.safetensors") != ad.get("parent_sha256"):
            raise CalibrationError(
                f"parent {manifest.get('parent')} does not have the weights the adapter was fitted on"
            )
        pmeta = read_manifest(pmanifest)
        model = adapt_model(
            load_model(store.weights_path(pname, pversion), pmeta),
            pmeta.arch,
            ad.get("config") or {},
            read_weights(weights_path),
        )
        merge_adapter(model)
        s = pmeta.preprocess.size
        with torch.inference_mode():
            out = model(torch.zeros(1, 1, s, s))
        if tuple(out.shape) != (1, len(pmeta.targets.names)) or not bool(torch.isfinite(out).all()):
            raise CalibrationError("the adapted model gives no finite output of the right shape for a blank frame")

    return check


# ----------------------------------------------------------------------------------------------- fitting


@dataclass
class CalibrationOptions:
    seed: int = 0
    holdout: float = 0.25  # fraction of the uploaded frames held back for before/after
    folds: int = 5  # cross-validation folds choosing among the CNN candidates
    time_budget_s: float = 300.0
    lora_rank: int = 4
    lora_epochs: int = 60
    # Gradient fine-tuning of the CNN's batch-norm parameters, last convolution and output layer: epochs, capped so
    # that epochs x frames stays under gd_frame_passes (the cost is one forward + backward per frame pass). Measured
    # on franka_tactip_1 against the tactip parent (2026-12-22, 2 seeds): 40 epochs / 4000 passes left the fit
    # short of converged; 200 / 16000 took 100 frames from 0.23 mm, 1.70 / 1.92 deg to 0.20 mm, 1.57 / 1.82 deg and
    # 400 frames (53 epochs) from 0.175 mm, 1.46 / 1.70 deg to 0.14 mm, 1.09 / 1.29 deg, in 2-4x the time.
    gd_epochs: int = 200
    gd_frame_passes: int = 16000
    # Random whole-pixel shifts of the frames in each fine-tuning batch (the parents' own training augmentation).
    # Off: 2 px, measured on 2026-12-22 (2 seeds each), was no consistent gain. franka_tactip_1 on the tactip
    # parent: score 3 % lower at 25 and 100 frames, 2.4 % higher at 400 (Ry 1.24 -> 1.33 deg); the held-out
    # simulated fingertip: 1.9 % higher at 100 frames, 0.6 % lower at 400.
    gd_max_shift: int = 0
    # Convolutions the fine-tune trains, counted from the last; None = every one. A new fingertip differs from the
    # parent's in lens, lighting and wear, which the first convolutions see, not only the last. Measured on
    # 2026-12-22 (2 seeds each) against the last convolution alone: franka_tactip_1 on the tactip parent, score 14 %
    # lower at 25 frames, 9 % at 100 and 8 % at 400 (100 frames: Rx 1.40 -> 1.27, Ry 1.65 -> 1.32 deg); the held-out
    # simulated fingertip on its simple_cnn parent level (score 1 % higher at 100 frames, 1 % lower at 400).
    gd_convs: int | None = None
    # L2-SP (Li et al. 2018): lam * ||theta - theta_parent||^2 on the fine-tuned weights (and ||B||^2 on LoRA's B),
    # added to each batch's loss, so that what few frames cannot pin down stays the parent's. Off: measured on
    # 2026-12-22 at 100 frames, seeds 0-1, franka_tactip_1 on the tactip parent scored 3 % worse at 0.003 and
    # 16-22 % worse at 0.03 (its parent's prior is far from the new skin); on the held-out simulated fingertip the
    # closed form won the inner comparison either way, except seed 0 at 0.03 (18 % better).
    gd_l2sp: float = 0.0
    # Label-preserving rotations for the fine-tune: every frame is also preprocessed with the skin turned by each
    # of gd_rotate_views angles evenly over [-gd_rotate_deg, +gd_rotate_deg] around the angle it is fitted at,
    # with its in-plane targets ((Rx, Ry), (Fx, Fy)) turned to match, and each epoch shows each frame at one of
    # them, drawn at random. Turning a TacTip about its axis turns the image and those vectors together, so a few
    # frames teach more tilt directions. The direction the labels turn with the image is found from the parent on
    # the fitting frames (``label_turn_sign``). CNN fine-tunes only. Off: measured on 2026-12-22 (seeds 0-1),
    # +-10 deg (5 views) scored 3 % lower on franka_tactip_1 at 100 frames on the tactip parent (Rx 1.29 / 1.24 ->
    # 1.24 / 1.18 deg) but 8 % higher (seed 0) and level (seed 1) on the held-out simulated fingertip at 400;
    # +-20 deg (9 views) was level on franka.
    gd_rotate_deg: float = 0.0
    gd_rotate_views: int = 5
    # Turns of the skin onto its own pin lattice: the views above are also taken at every multiple of
    # 360 / gd_lattice_turns degrees (0 = off). A 331-pin TacTip's pins sit on a centred hexagonal lattice, so a
    # turn by 60 degrees puts pins where pins were; the tactip parent on cr_tactip frames turned by 60 or 300
    # degrees (labels turned to match) scored z 0.19-0.20 mm, tilt 0.5-1.1 deg, against 0.41-1.29 mm,
    # 1.6-3.4 deg at 15, 30, 45 or 90 degrees (200 held-back frames, 2026-12-24). Each epoch still shows each
    # frame once, at one view drawn at random, so an epoch costs the same. Off: at 6 turns, franka_tactip_1 on the
    # tactip parent at 100 frames (seed 0, 2026-12-24) scored 0.0800 (z 0.235 mm, 1.46 / 1.60 deg) against 0.0625
    # (0.179, 1.27 / 1.19): the parent tells the turned skins apart (5x its error unturned, above), and one network
    # fitting all six costs more than the directions they add.
    gd_lattice_turns: int = 0
    cnn_lora_rank: int = 8  # LoRA on the CNN's fully connected layers during fine-tuning
    inner_val: float = 0.2  # fraction of the fitting frames that compares fine-tuning against the closed-form fit
    # The closed-form fit replaces the fine-tune only when it is this much better on that inner split. The split
    # is small (8 frames at 50 uploads), and the fine-tune is fitted again on every frame while the inner split
    # judged it on 80 % of them, so a near tie goes to the fine-tune. Measured 2026-12-25 (franka_tactip_1 on the
    # tactip parents, 50 frames, pins' gamma estimated): the closed-form output layer won the split by 2 % and 9 %
    # on two of eight runs and scored 0.084 / 0.088 on the test frames, where the fine-tunes of the other six
    # scored 0.060-0.068.
    closed_form_min_gain: float = 0.1
    lr: float = 1e-3
    batch_size: int = 16
    # The fine-tunes' loss on the normalised targets (tactile.targets.LOSSES): "mse", or "l1", the error the
    # before/after check and the candidates' comparison score. MSE: franka_tactip_1 on the tactip parent at 100
    # frames (seeds 0-1, 2026-12-24) scored 0.0649 / 0.0650 under L1 (z 0.172 / 0.181 mm, Ry 1.45 / 1.43 deg)
    # against 0.0625 / 0.0642 (0.179 / 0.183 mm, Ry 1.19 / 1.29 deg).
    loss: str = "mse"
    # Estimate the new skin's in-plane rotation against the parent's training sensor from the fitting frames
    # (the parent's error over a grid of angles, coarse then fine) and fit at that angle. Two TacTips mounted at
    # different angles see the same contact as rotated images; an affine map of the outputs alone cannot undo that
    # for a CNN, whose filters are not rotation-invariant. Measured on franka_tactip_1 against the shipped tactip
    # model (trained on cr_tactip): the zero-shot tilt error falls from 16 deg to 3-4 deg at the estimated 125 deg.
    estimate_rotation: bool = True
    rotation_step_deg: float = 15.0
    rotation_fine_step_deg: float = 2.5
    rotation_frames: int = 100  # at most this many fitting frames score each angle (cost: one pass per angle)
    # The estimate replaces the sensor's angle only when the parent's error there is this much lower, so a sensor
    # already aligned (the parent's own) keeps its angle rather than moving with noise.
    rotation_min_gain: float = 0.1
    # Then estimate how large the new skin's pins should look to the parent (``PreprocessParams.gamma``, the
    # parent's error on the same frames at each of gamma_grid, at the angle found) and fit at that gamma. A parent
    # trained on one skin is sensitive to the size of its pins at the model's resolution; a skin of another type
    # (franka_tactip_1 is a standard TacTip, the tactip parent's cr_tactip a "midi") draws them differently.
    # Kept unless gamma_min_gain better, as the angle is.
    estimate_gamma: bool = True
    gamma_grid: tuple[float, ...] = (0.4, 0.5, 0.6, 0.7, 0.85, 1.0, 1.2, 1.4)
    gamma_min_gain: float = 0.1
    # Once the held-back frames have judged the recipe (before/after), fit it again on every uploaded frame and
    # serve that: with 100 frames the served adapter learns from 100 rather than 75. The before/after figures stay
    # those of the fit that never saw the held-back frames, so they estimate the served adapter without having
    # seen its frames (the refit has more data, so they are if anything pessimistic).
    refit_all: bool = True
    # When the time left cannot afford the judged fit and the refit at their planned epochs (a slower or busier
    # machine), both are shortened to the same number of epochs, so long as that keeps at least this fraction of the
    # plan; below it the judged fit gets all the time and is served as it is (1.0: never shorten). 0.4 because at 100
    # frames 80 epochs scored within 3 % of 200, and the refit on all 100 frames is 9-14 % better than the judged
    # fit on 75 (2026-12-22). A refit cut to a few epochs is not: 7 epochs instead of 15-19 lost at 400 frames on
    # the simulated fingertip.
    refit_min_epochs_fraction: float = 0.4
    # When the judged fit and the refit at their planned epochs (the frame-pass cap above) would leave time unused,
    # both are lengthened by the same factor to take up to this fraction of the time left, each to at most
    # gd_epochs (0 = off: the cap is the plan). The cap is what a slow machine must afford; on a faster one it left
    # a 400-frame calibration at 40-53 epochs using 120 of its 300 s. Measured against 0 (2026-12-24, AVX-512 box):
    # franka_tactip_1 on the tactip parent, 400 frames 11 % better (2 seeds; Rx / Ry 0.77-0.78 / 0.76-0.80 deg
    # against 0.87-0.92 / 0.92-0.94), 100 frames 0.1-2.5 % (4 seeds; the refit 200 epochs instead of 160); the
    # held-out simulated fingertip at 400 frames 6-7 % (2 seeds). Raising the cap instead made that fingertip's
    # judged fit leave no time for its refit. A fifth of the time stays spare: a shared box's speed varies.
    gd_budget_fill: float = 0.8

    def __post_init__(self) -> None:
        if self.gd_convs is not None and self.gd_convs < 1:
            raise ValueError(f"gd_convs must be at least 1 (or None for every convolution), not {self.gd_convs}")
        if self.gd_max_shift < 0:
            raise ValueError(f"gd_max_shift must be 0 (off) or a number of pixels, not {self.gd_max_shift}")
        if not 0 < self.refit_min_epochs_fraction <= 1:  # (also refuses NaN)
            raise ValueError(f"refit_min_epochs_fraction must be in (0, 1], not {self.refit_min_epochs_fraction}")
        if not 0 <= self.gd_budget_fill < 1:  # (also refuses NaN)
            raise ValueError(f"gd_budget_fill must be in [0, 1) (0 = off), not {self.gd_budget_fill}")
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be one of {', '.join(LOSSES)}, not {self.loss!r}")
        if not self.gd_l2sp >= 0:  # (also refuses NaN)
            raise ValueError(f"gd_l2sp must be 0 (off) or a positive weight, not {self.gd_l2sp}")
        try:
            turn_angles(self.gd_rotate_deg, self.gd_rotate_views)
        except ValueError as e:
            raise ValueError(f"gd_rotate_deg / gd_rotate_views: {e}") from None
        if not self.gamma_grid or not all(0.2 <= g <= 5.0 for g in self.gamma_grid):  # (also refuses NaN)
            raise ValueError(f"gamma_grid must hold gammas in [0.2, 5], not {self.gamma_grid}")
        if not 0 <= self.closed_form_min_gain < 1:
            raise ValueError(f"closed_form_min_gain must be in [0, 1), not {self.closed_form_min_gain}")
        if not 0 <= self.gamma_min_gain < 1:
            raise ValueError(f"gamma_min_gain must be in [0, 1), not {self.gamma_min_gain}")
        if self.gd_lattice_turns != 0 and not 2 <= self.gd_lattice_turns <= 12:
            raise ValueError(
                f"gd_lattice_turns must be 0 (off) or 2-12 turns of the lattice, not {self.gd_lattice_turns}"
            )


@dataclass
class CalibrationResult:
    config: dict  # the adapter's configuration (goes into the manifest)
    tensors: dict  # the adapter's tensors (go into model.safetensors)
    before: dict[str, float]  # held-back MAE per labelled target, in units, of what the sensor is served now
    after: dict[str, float]
    score_before: float  # mean normalised MAE over the labelled targets
    score_after: float
    fit_frames: int
    heldout_frames: int
    method: str
    candidates: dict[str, float] = field(default_factory=dict)  # method -> cross-validated score
    seconds: float = 0.0
    rotate_deg: float = 0.0  # the skin angle the adapter was fitted at (the sensor's preprocessing from now on)
    rotation: dict | None = None  # the estimate: angle -> the parent's score there, and what was chosen
    served_frames: int = 0  # frames the served adapter was fitted on (fit_frames, or all of them after a refit)
    gamma: float = 1.0  # the pins' gamma the adapter was fitted at (the sensor's preprocessing from now on)
    gamma_estimate: dict | None = None  # the parent's score at each gamma tried, and what was chosen

    @property
    def improved(self) -> bool:
        # Lower by more than float32 rounding: labels the parent already predicts exactly (score ~1e-7) otherwise
        # "improved" by 3e-11 on an AVX-512 box and bound an adapter that changed nothing.
        return self.score_after < self.score_before - MIN_IMPROVEMENT

    def metrics(self) -> dict:
        return {
            "before": self.before,
            "after": self.after,
            "score_before": self.score_before,
            "score_after": self.score_after,
            "score": "mean over the labelled targets of MAE / half the target's range",
            "fit_frames": self.fit_frames,
            "heldout_frames": self.heldout_frames,
            "method": self.method,
            "candidates": self.candidates,
            "seconds": round(self.seconds, 1),
            "rotate_deg": self.rotate_deg,
            "rotation": self.rotation,
            "served_frames": self.served_frames,
            "gamma": self.gamma,
            "gamma_estimate": self.gamma_estimate,
        }

    @property
    def preprocess_overrides(self) -> dict[str, float]:
        """What the calibration sets in the sensor's preprocessing: the angle and gamma it was fitted at."""
        return {"rotate_deg": self.rotate_deg, "gamma": self.gamma}


class _Progress:
    """Progress in [0, 1] and an ETA from the rate so far; cancellation and the time budget are checked here."""

    def __init__(self, report, should_stop, budget_s):
        self.report, self.should_stop, self.budget = report, should_stop, budget_s
        self.t0 = time.monotonic()
        self.last = -1.0

    def __call__(self, fraction: float, stage: str) -> None:
        if self.should_stop is not None and self.should_stop():
            raise CalibrationCancelled("cancelled")
        elapsed = time.monotonic() - self.t0
        if elapsed > self.budget:
            raise TimeoutError(f"the calibration ran past its time budget of {self.budget:.0f} s")
        fraction = min(1.0, max(0.0, fraction))
        if self.report is not None and (fraction - self.last >= 0.01 or fraction >= 1.0):
            eta = elapsed / fraction * (1 - fraction) if fraction > 0.02 else None
            self.report(fraction, None if eta is None else round(eta, 1), stage)
            self.last = fraction

    def left(self) -> float:
        return self.budget - (time.monotonic() - self.t0)


def _batched(fn, images: np.ndarray, batch: int = 64) -> np.ndarray:
    """``fn`` (a model, or its ``features``) over processed frames in batches, as float64."""
    torch = _torch()
    from tactile.preprocess import to_tensor

    outs = []
    with torch.inference_mode():
        for i in range(0, len(images), batch):
            outs.append(fn(to_tensor(images[i : i + batch])).float().numpy())
    return np.concatenate(outs).astype(np.float64)


def _predict_norm(model, images: np.ndarray) -> np.ndarray:
    return _batched(model, images)


def _features(model, images: np.ndarray) -> np.ndarray:
    return _batched(model.features, images)


def norm_score(
    pred_units: np.ndarray, values: np.ndarray, spec: TargetSpec, labelled
) -> tuple[float, dict[str, float]]:
    """(mean normalised MAE over ``labelled``, per-target MAE in units)."""
    scale = spec.scale()
    per, norm = {}, []
    for j, t in enumerate(spec.names):
        if t not in labelled:
            continue
        ok = np.isfinite(values[:, j])
        mae = float(np.mean(np.abs(pred_units[ok, j] - values[ok, j])))
        per[t] = mae
        norm.append(mae / float(scale[j]))
    return float(np.mean(norm)), per


def _ridge_towards(X: np.ndarray, y: np.ndarray, prior: np.ndarray, lam: float) -> tuple[np.ndarray, float]:
    """min ||X w + b - y||^2 + lam ||w - prior||^2 (b free), in the dual when X is wide."""
    xm, ym = X.mean(0), y.mean()
    Xc = X - xm
    r = (y - ym) - Xc @ prior
    n, d = Xc.shape
    if d > n:
        w = prior + Xc.T @ np.linalg.solve(Xc @ Xc.T + lam * np.eye(n), r)
    else:
        w = prior + np.linalg.solve(Xc.T @ Xc + lam * np.eye(d), Xc.T @ r)
    return w, float(ym - xm @ w)


def _fit_linear(X: np.ndarray, Y: np.ndarray, prior_w: np.ndarray, prior_b: np.ndarray, lam: float):
    """Per labelled target column, ridge towards the prior row; unlabelled targets keep the prior."""
    T = Y.shape[1]
    W, b = prior_w.copy(), prior_b.copy()
    for t in range(T):
        ok = np.isfinite(Y[:, t])
        if ok.sum() < 2:
            continue
        W[t], b[t] = _ridge_towards(X[ok], Y[ok, t], prior_w[t], lam)
    return W, b


def _cv_mae(X, Y, prior_w, prior_b, lam, folds, scale_norm) -> float:
    """Cross-validated mean normalised MAE of a linear fit of Y (normalised targets) on X."""
    n = len(X)
    idx = np.arange(n)
    errs = np.full(Y.shape, np.nan)
    for k in range(folds):
        val = idx[k::folds]
        tr = np.setdiff1d(idx, val)
        W, b = _fit_linear(X[tr], Y[tr], prior_w, prior_b, lam)
        errs[val] = np.abs(X[val] @ W.T + b - Y[val])
    cols = [t for t in range(Y.shape[1]) if np.isfinite(Y[:, t]).any()]
    return float(np.mean([np.nanmean(errs[:, t]) for t in cols])) * scale_norm


def _adabn(model, images: np.ndarray, batch: int = 64) -> None:
    """Re-estimate every batch-norm layer's statistics on ``images`` (cumulative average, no labels)."""
    torch = _torch()
    from tactile.preprocess import to_tensor

    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    saved = [m.momentum for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None
        m.train()
    with torch.no_grad():
        for i in range(0, len(images), batch):
            model(to_tensor(images[i : i + batch]))
    for m, mom in zip(bns, saved):
        m.momentum = mom
    model.eval()


LAMBDAS_AFFINE = (1e-3, 1e-2, 1e-1, 1.0)
LAMBDAS_HEAD = (0.003, 0.03, 0.3, 3.0, 30.0)


def _fit_cnn_closed(
    base_loader, meta: CheckpointMeta, images, Y, options: CalibrationOptions, progress: _Progress, only: str = ""
):
    """Choose (k-fold CV) and fit the closed-form CNN adapter on the fitting frames (Y normalised, NaN unlabelled);
    ``only`` names the candidate to fit instead of choosing (a refit of an already judged choice)."""
    import copy

    torch = _torch()
    T = Y.shape[1]
    eye, zero = np.eye(T), np.zeros(T)
    folds = max(2, min(options.folds, len(images) // 2))
    base = base_loader()
    last = base.get_submodule(_last_linear(base, meta.arch))
    w0 = last.weight.detach().double().numpy()
    b0 = last.bias.detach().double().numpy()
    variants = {"parent": base}
    progress(0.05, "features")
    bn = copy.deepcopy(base)
    _adabn(bn, images)
    variants["bn"] = bn
    cand: dict[str, tuple[float, Any]] = {}
    for k, (vname, model) in enumerate(variants.items()):
        F = _features(model, images)
        P = F @ w0.T + b0
        progress(0.15 + 0.3 * k, f"candidates ({vname})")
        prefix = "" if vname == "parent" else "bn+"
        if vname == "parent":
            errs = np.abs(P - Y)
            cand["identity"] = (
                float(np.mean([np.nanmean(errs[:, t]) for t in range(T) if np.isfinite(Y[:, t]).any()])),
                None,
            )
        else:
            errs = np.abs(P - Y)
            cand["bn"] = (
                float(np.mean([np.nanmean(errs[:, t]) for t in range(T) if np.isfinite(Y[:, t]).any()])),
                ("bn", None, None),
            )
        for lam in LAMBDAS_AFFINE:
            s = _cv_mae(P, Y, eye, zero, lam * len(P), folds, 1.0)
            cand[f"{prefix}affine(l={lam:g})"] = (s, (vname, "affine", lam))
        scale = float(np.mean(np.sum((F - F.mean(0)) ** 2, 1)))  # lambda relative to the features' own spread
        for lam in LAMBDAS_HEAD:
            s = _cv_mae(F, Y, w0, b0, lam * scale, folds, 1.0)
            cand[f"{prefix}head(l={lam:g})"] = (s, (vname, "head", lam * scale))
    best = only or min(cand, key=lambda k: cand[k][0])
    scores = {k: round(v[0], 5) for k, v in cand.items()}
    progress(0.8, "fitting " + best)
    choice = cand[best][1]
    tensors: dict = {}
    config = {"format": ADAPTER_FORMAT, "kind": "cnn", "bn_stats": False, "head": False, "affine": False}
    if choice is None:
        return config, tensors, best, scores
    vname, what, lam = choice
    model = variants[vname]
    F = _features(model, images)
    if vname == "bn":
        config["bn_stats"] = True
        sd = model.state_dict()
        for n in _bn_names(model):
            for stat in ("running_mean", "running_var"):
                tensors[f"{n}.{stat}"] = sd[f"{n}.{stat}"].detach().clone().contiguous()
    if what == "affine":
        P = F @ w0.T + b0
        W, b = _fit_linear(P, Y, eye, zero, lam * len(P))
        config["affine"] = True
        tensors["affine.weight"] = torch.tensor(W, dtype=torch.float32)
        tensors["affine.bias"] = torch.tensor(b, dtype=torch.float32)
    elif what == "head":
        W, b = _fit_linear(F, Y, w0, b0, lam)
        config["head"] = True
        name = _last_linear(model, meta.arch)
        tensors[f"{name}.weight"] = torch.tensor(W, dtype=torch.float32).contiguous()
        tensors[f"{name}.bias"] = torch.tensor(b, dtype=torch.float32).contiguous()
    return config, tensors, best, scores


def shift_frames(x, max_shift: int, generator):
    """Each frame of ``x`` (B, 1, H, W) moved by its own random whole-pixel (dx, dy) in [-max_shift, max_shift],
    zero fill: the translation augmentation the parents were trained with (``TactileDataset``), on frames that are
    already tensors."""
    torch = _torch()
    if max_shift <= 0:
        return x
    h, w = x.shape[-2:]
    padded = torch.nn.functional.pad(x, (max_shift, max_shift, max_shift, max_shift))
    offsets = torch.randint(0, 2 * max_shift + 1, (len(x), 2), generator=generator).tolist()
    return torch.stack([padded[i, :, oy : oy + h, ox : ox + w] for i, (oy, ox) in enumerate(offsets)])


def _masked_epoch(
    model,
    opt,
    x_all,
    y,
    mask,
    perm,
    batch_size: int,
    max_shift: int = 0,
    shift_gen=None,
    penalty=None,
    loss_kind: str = "mse",
) -> None:
    """One pass over ``perm`` in mini-batches: the masked ``loss_kind`` loss (unlabelled targets add nothing), one
    step each; each batch randomly shifted by up to ``max_shift`` pixels when that is above 0; ``penalty()`` (a
    scalar) added to every batch's loss when given."""
    for i in range(0, len(perm), batch_size):
        b = perm[i : i + batch_size]
        x = shift_frames(x_all[b], max_shift, shift_gen)  # the batch itself when max_shift is 0
        loss = masked_loss(model(x), y[b], mask[b], loss_kind)
        if penalty is not None:
            loss = loss + penalty()
        opt.zero_grad()
        loss.backward()
        opt.step()


def _fit_cnn_gd(
    base_loader,
    meta: CheckpointMeta,
    images,
    Y,
    options: CalibrationOptions,
    progress: _Progress,
    p0: float,
    p1: float,
    seconds: float,
    views: RotatedViews | None = None,
    epochs: int | None = None,
):
    """AdaBN, then AdamW on the batch-norm scales and shifts, the convolutions (``options.gd_convs``: all by
    default), LoRA on the fully connected layers and the output layer, then the affine map on top. The large
    fully connected weights stay the parent's (LoRA only), so the adapter stays small. With ``views`` (the same
    frames, turned) each epoch shows every frame at one of its views; AdaBN and the affine map use ``images``."""
    torch = _torch()
    from tactile.preprocess import to_tensor

    model = base_loader()
    _adabn(model, images)
    last, convs = _last_linear(model, meta.arch), _conv_names(model)
    convs = convs[-options.gd_convs :] if options.gd_convs is not None else convs
    conv_prefixes = tuple(c + "." for c in convs)
    bns = _bn_names(model)
    fc_linears = [n for n, m in model.fc.named_children() if isinstance(m, torch.nn.Linear)]
    lora = {"r": options.cnn_lora_rank, "alpha": 2 * options.cnn_lora_rank, "module": "fc", "targets": fc_linears}
    _inject_lora(model, lora)
    train = {f"{b}.{p}" for b in bns for p in ("weight", "bias")} | {f"{last}.weight", f"{last}.bias"}
    train |= {n for n, _ in model.named_parameters() if n.startswith(conv_prefixes) or "lora_" in n}
    for n, p in model.named_parameters():
        p.requires_grad_(n in train)
    params = [p for p in model.parameters() if p.requires_grad]
    penalty = None
    if options.gd_l2sp > 0:
        # L2-SP: the parent's weights are the prior. A LoRA delta B A starts at zero with B = 0, so B decays to 0.
        trained = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
        anchored = [(p, p.detach().clone()) for n, p in trained if "lora_" not in n]
        lora_b = [p for n, p in trained if "lora_B" in n]
        lam = options.gd_l2sp

        def penalty():
            total = sum(((p - p0) ** 2).sum() for p, p0 in anchored) + sum((p**2).sum() for p in lora_b)
            return lam * total

    # The cosine schedule runs over the epochs this fit can afford: planned from the caps, then shortened once the
    # first epochs show what one costs, so a fit cut by the time budget still anneals to a low learning rate
    # instead of stopping at a high one.
    # The caller's plan (shortened to leave time for a refit, or lengthened into spare time), else the frame-pass cap's.
    planned = _gd_epochs(options, len(images)) if epochs is None else max(1, min(options.gd_epochs, epochs))
    opt = torch.optim.AdamW(params, lr=options.lr, weight_decay=0.0)
    x_all = to_tensor(images)
    y = torch.tensor(np.nan_to_num(Y, nan=0.0), dtype=torch.float32)
    mask = torch.tensor(np.isfinite(Y), dtype=torch.float32)
    g = torch.Generator().manual_seed(options.seed)
    shift_gen = torch.Generator().manual_seed(options.seed + 2)  # its own: without shifts g draws as before
    epoch_data = (x_all, y, mask)
    if views is not None:
        V, N = views.images.shape[:2]
        x_views = to_tensor(views.images.reshape(V * N, *views.images.shape[2:])).reshape(V, N, *x_all.shape[1:])
        y_views = torch.tensor(np.nan_to_num(views.Y, nan=0.0), dtype=torch.float32)
        m_views = torch.tensor(np.isfinite(views.Y), dtype=torch.float32)
        view_gen, rows = torch.Generator().manual_seed(options.seed + 3), torch.arange(N)
    t0 = time.monotonic()
    ep = 0
    while ep < planned:
        for group in opt.param_groups:
            group["lr"] = options.lr * 0.5 * (1.0 + math.cos(math.pi * ep / planned))
        model.train()
        for m in model.modules():  # the statistics stay the new fingertip's (AdaBN); only the parameters train
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.eval()
        perm = torch.randperm(len(x_all), generator=g)
        if views is not None:
            pick = torch.randint(V, (N,), generator=view_gen)
            epoch_data = (x_views[pick, rows], y_views[pick, rows], m_views[pick, rows])
        _masked_epoch(
            model, opt, *epoch_data, perm, options.batch_size, options.gd_max_shift, shift_gen, penalty, options.loss
        )
        ep += 1
        elapsed = time.monotonic() - t0
        affordable = ep + int(max(0.0, seconds - elapsed) // (elapsed / ep))
        planned = max(ep, min(planned, affordable))
        progress(p0 + (p1 - p0) * ep / planned, f"fine-tuning epoch {ep}/{planned}")
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    sd = model.state_dict()
    keys = [f"{b}.{s}" for b in bns for s in ("running_mean", "running_var", "weight", "bias")]
    keys += [k for k in sd if k.startswith(conv_prefixes)] + [f"{last}.weight", f"{last}.bias"]
    tensors = {k: sd[k].detach().clone().contiguous() for k in keys}
    tensors.update(
        {f"lora.{n}": p.detach().clone().contiguous() for n, p in model.fc.named_parameters() if "lora_" in n}
    )
    merge_adapter(model)
    P = _predict_norm(model, images)
    T = Y.shape[1]
    W, b = _fit_linear(P, Y, np.eye(T), np.zeros(T), 1e-2 * len(P))
    tensors["affine.weight"] = torch.tensor(W, dtype=torch.float32)
    tensors["affine.bias"] = torch.tensor(b, dtype=torch.float32)
    config = {
        "format": ADAPTER_FORMAT,
        "kind": "cnn",
        "bn_stats": True,
        "bn_params": True,
        "convs": convs,
        "head": True,
        "affine": True,
        "lora": lora,
        "epochs": ep,
        "max_shift": options.gd_max_shift,
        "loss": options.loss,
    }
    if views is not None:
        config["rotate_views"] = views.info
    return config, tensors


def _check_reserve_s(options: CalibrationOptions) -> float:
    """Seconds the CNN fits leave at the end of the budget for the before/after check."""
    return 30 + 0.1 * options.time_budget_s


def _gd_epochs(options: CalibrationOptions, frames: int) -> int:
    """Epochs a full fine-tune on ``frames`` frames plans: ``gd_epochs``, capped so that epochs x frames stays
    under ``gd_frame_passes``."""
    return max(1, min(options.gd_epochs, options.gd_frame_passes // max(1, frames)))


def plan_fine_tunes(
    per_pass_s: float, seconds: float, frames: int, refit_frames: int, options: CalibrationOptions
) -> tuple[int, int | None]:
    """Epochs for the judged fine-tune on ``frames`` frames and for its refit on ``refit_frames`` (None: no refit),
    given the seconds one frame pass costs and the seconds left for both.

    Both run at their planned epochs when that fits, lengthened alike into the time it leaves
    (``options.gd_budget_fill``); otherwise both are shortened to the same epochs when that keeps at least
    ``options.refit_min_epochs_fraction`` of the plan (with a tenth of the time spare for the cost's noise);
    otherwise the judged fit keeps its plan and is served as it is: a refit cut to a few epochs is worse than one
    full fit (on the simulated fingertip with a loaded box, 7 epochs instead of 15-19 at 400 frames)."""
    planned = _gd_epochs(options, frames)
    # The refit is planned as the judged fit's epochs (fewer if its frame-pass cap says so): the least it may run.
    # With more time left when it starts, it runs up to its own plan (_fit_cnn's refit_gd).
    refit_epochs = min(planned, _gd_epochs(options, refit_frames)) if refit_frames else 0
    cost = per_pass_s * (planned * frames + refit_epochs * refit_frames)
    if cost <= seconds:
        scale = options.gd_budget_fill * seconds / cost if cost > 0 else 0.0
        if scale > 1:
            planned = min(options.gd_epochs, int(planned * scale))
            refit_epochs = min(options.gd_epochs, int(refit_epochs * scale))
        return planned, (refit_epochs if refit_frames else None)
    if not refit_frames:
        return planned, None
    shared = int(0.9 * seconds // (per_pass_s * (frames + refit_frames)))
    if shared >= max(1.0, options.refit_min_epochs_fraction * planned):
        return shared, min(shared, refit_epochs)
    return planned, None


def _fit_cnn(
    base_loader,
    meta: CheckpointMeta,
    images,
    Y,
    options: CalibrationOptions,
    progress: _Progress,
    refit_frames: int = 0,
    views: RotatedViews | None = None,
):
    """The closed-form candidates by k-fold CV; then, on an inner split of the fitting frames, the best of them
    against gradient fine-tuning; the winner is fitted again on all the fitting frames.

    Returns ``(config, tensors, method, candidates, refit)``: ``refit(images, Y, progress)`` fits the same choice
    on the ``refit_frames`` uploaded frames once the held-back ones have judged it, or returns None when the time
    left cannot afford that."""
    n = len(images)
    margin = _check_reserve_s(options)
    inner_tr, inner_val = split_heldout(n, options.inner_val, options.seed + 1)
    cfg_c, ten_c, method_c, cands = _fit_cnn_closed(
        base_loader, meta, images[inner_tr], Y[inner_tr], options, _scaled(progress, 0.0, 0.1)
    )
    # The budget's share: the trial run a third of what is left, the final run (on more frames) most of the rest.
    t_trial = time.monotonic()
    cfg_g, ten_g = _fit_cnn_gd(
        base_loader,
        meta,
        images[inner_tr],
        Y[inner_tr],
        options,
        progress,
        0.1,
        0.45,
        progress.left() / 3,
        views.take(inner_tr) if views is not None else None,
    )
    trial_s = time.monotonic() - t_trial
    scores = {}
    for label, cfg, ten in (("closed", cfg_c, ten_c), ("gd", cfg_g, ten_g)):
        m = merge_adapter(adapt_model(base_loader(), meta.arch, cfg, {k: v.clone() for k, v in ten.items()}))
        err = np.abs(_predict_norm(m, images[inner_val]) - Y[inner_val])
        scores[label] = float(
            np.mean([np.nanmean(err[:, t]) for t in range(Y.shape[1]) if np.isfinite(Y[inner_val, t]).any()])
        )
    cands = {
        **cands,
        f"inner-val {method_c}": round(scores["closed"], 5),
        f"inner-val fine-tuned bn-params+{'+'.join(cfg_g['convs'])}+lora(fc)+head+affine": round(scores["gd"], 5),
    }
    if _keep_unless_better(scores, "gd", "closed", options.closed_form_min_gain) == "gd":
        # The trial's cost per frame pass says whether the judged fit and the refit both fit in the time left.
        trial_per_pass = trial_s / (cfg_g["epochs"] * len(inner_tr))
        left = progress.left() - margin
        fit_epochs, refit_epochs = plan_fine_tunes(trial_per_pass, left, n, refit_frames, options)
        refit_planned = refit_epochs is not None
        need_refit = trial_per_pass * refit_epochs * refit_frames if refit_planned else 0.0
        t_fit = time.monotonic()
        cfg, ten = _fit_cnn_gd(
            base_loader,
            meta,
            images,
            Y,
            options,
            progress,
            0.45,
            0.95,
            max(1.0, left - need_refit),
            views,
            epochs=fit_epochs,
        )
        per_pass = (time.monotonic() - t_fit) / (cfg["epochs"] * n)  # the judged fit's own cost, for the refit

        def refit_gd(images_all, Y_all, sub, views_all=None):
            seconds = sub.left() - 10 - 0.05 * options.time_budget_s
            # The judged fit's epochs (fewer when the frame-pass cap says so) on all the frames, or no refit.
            own = _gd_epochs(options, len(images_all))
            if not refit_planned or per_pass * min(cfg["epochs"], own) * len(images_all) > seconds:
                return None
            # Its own plan, or the planner's when that lengthened it; shortened to what the time left affords.
            plan = max(own, refit_epochs)
            return _fit_cnn_gd(
                base_loader, meta, images_all, Y_all, options, sub, 0.0, 1.0, seconds, views_all, epochs=plan
            )

        shifts = f", {cfg['max_shift']}-px shifts" if cfg["max_shift"] else ""
        shifts += f", {cfg['loss']} loss" if cfg["loss"] != "mse" else ""
        if views is not None:
            k = options.gd_lattice_turns
            spread = f" over +-{options.gd_rotate_deg:g} deg" if options.gd_rotate_deg else ""
            shifts += f", {len(views.deltas)} views{spread}" + (f" x {k} lattice turns" if k else "")
        return (
            cfg,
            ten,
            (
                f"fine-tuned bn-params+{'+'.join(cfg['convs'])}+lora(fc, r={cfg['lora']['r']})+head+affine "
                f"({cfg['epochs']} epochs{shifts})"
            ),
            cands,
            refit_gd,
        )
    cfg, ten, method, more = _fit_cnn_closed(base_loader, meta, images, Y, options, _scaled(progress, 0.45, 0.95))

    def refit_closed(images_all, Y_all, sub, views_all=None):
        cfg, ten, _, _ = _fit_cnn_closed(base_loader, meta, images_all, Y_all, options, sub, only=method)
        return cfg, ten

    return cfg, ten, method, {**cands, **more}, refit_closed


def _scaled(progress, a: float, b: float) -> _Sub:
    return _Sub(progress, a, b)


class _Sub:
    """A progress that maps [0, 1] onto [a, b] of its parent (same clock, budget and cancellation)."""

    def __init__(self, parent: _Progress, a: float, b: float):
        self.parent, self.a, self.b = parent, a, b

    def __call__(self, fraction: float, stage: str) -> None:
        self.parent(self.a + (self.b - self.a) * fraction, stage)

    def left(self) -> float:
        return self.parent.left()


def _fit_tacvit(
    base_loader,
    meta: CheckpointMeta,
    images,
    Y,
    options: CalibrationOptions,
    progress: _Progress,
    refit_frames: int = 0,
    seconds: float | None = None,
    views: RotatedViews | None = None,  # not used: the rotated views are a CNN fine-tune's (gd_rotate_deg)
):
    """A fresh LoRA adapter plus the head's last layer by AdamW on the fitting frames, then the affine map; it stops
    early when the next epochs would not fit in ``seconds`` (default: the rest of the budget).

    Returns ``(config, tensors, method, candidates, refit)`` like :func:`_fit_cnn`; the refit is planned only when
    the first epoch's cost says this fit's epochs and the refit's both fit in the time left."""
    torch = _torch()
    if seconds is None:
        seconds = progress.left() - 10
    from tactile.preprocess import to_tensor

    model = base_loader()
    lora = {"r": options.lora_rank, "alpha": 2 * options.lora_rank, "targets": list(LORA_TARGETS)}
    _inject_lora(model, lora)
    last = _last_linear(model, meta.arch)
    for n, p in model.named_parameters():
        p.requires_grad_("lora_" in n or n.startswith(last + "."))
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=options.lr, weight_decay=0.0)
    x_all = to_tensor(images)
    y = torch.tensor(np.nan_to_num(Y, nan=0.0), dtype=torch.float32)
    mask = torch.tensor(np.isfinite(Y), dtype=torch.float32)
    g = torch.Generator().manual_seed(options.seed)
    t0 = time.monotonic()
    epochs = options.lora_epochs
    refit_planned = False
    for ep in range(epochs):
        model.train()
        perm = torch.randperm(len(x_all), generator=g)
        _masked_epoch(model, opt, x_all, y, mask, perm, options.batch_size, loss_kind=options.loss)
        progress(0.05 + 0.8 * (ep + 1) / epochs, f"LoRA epoch {ep + 1}/{epochs}")
        elapsed = time.monotonic() - t0
        per_epoch = elapsed / (ep + 1)
        if ep == 0 and refit_frames:
            need_refit = per_epoch * epochs * refit_frames / len(images)
            refit_planned = per_epoch * epochs + need_refit <= seconds
            if refit_planned:
                seconds -= need_refit
        # Leave time for the affine fit and the before/after check.
        if progress.left() < 2 * per_epoch + 10 or elapsed + per_epoch > seconds:
            break
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    lora_sd = {
        f"lora.{n}": p.detach().clone().contiguous() for n, p in model.encoder.named_parameters() if "lora_" in n
    }
    sd = model.state_dict()
    tensors = {**lora_sd, f"{last}.weight": sd[f"{last}.weight"].clone(), f"{last}.bias": sd[f"{last}.bias"].clone()}
    P = _predict_norm(model, images)
    T = Y.shape[1]
    W, b = _fit_linear(P, Y, np.eye(T), np.zeros(T), 1e-2 * len(P))
    tensors["affine.weight"] = torch.tensor(W, dtype=torch.float32)
    tensors["affine.bias"] = torch.tensor(b, dtype=torch.float32)
    config = {
        "format": ADAPTER_FORMAT,
        "kind": "lora",
        "bn_stats": False,
        "head": True,
        "affine": True,
        "lora": lora,
        "epochs": ep + 1,
    }

    per_frame_epoch = (time.monotonic() - t0) / ((ep + 1) * len(images))

    def refit(images_all, Y_all, sub, views_all=None):
        # The judged fit's epochs on all the frames, or no refit (see _fit_cnn).
        if not refit_planned or per_frame_epoch * (ep + 1) * len(images_all) > sub.left() - 10:
            return None
        cfg, ten, _, _, _ = _fit_tacvit(base_loader, meta, images_all, Y_all, options, sub, seconds=sub.left() - 10)
        return cfg, ten

    return config, tensors, f"lora(r={options.lora_rank})+head+affine", {}, refit


def _estimate_frames(idx: np.ndarray, options: CalibrationOptions) -> np.ndarray:
    """The fitting frames an estimate of the skin (its angle, its pins' gamma) scores the parent on: at most
    ``rotation_frames`` of them (one pass of the parent per value tried), the same ones for every estimate."""
    if len(idx) <= options.rotation_frames:
        return idx
    return np.sort(np.random.default_rng(options.seed + 2).choice(idx, options.rotation_frames, replace=False))


def _keep_unless_better(scores: dict, current, best, min_gain: float):
    """``best`` when its score is ``min_gain`` lower than ``current``'s, else ``current``: an estimate moves a
    sensor's setting, and the closed-form fit replaces the fine-tune, only for a clear gain, not with noise."""
    return best if scores[best] < (1.0 - min_gain) * scores[current] else current


def estimate_rotation(parent, spec: TargetSpec, cal: CalibrationSet, idx: np.ndarray, options: CalibrationOptions):
    """The skin angle at which ``parent`` fits frames ``idx`` of ``cal`` best, from a coarse grid refined around its
    best point; the sensor's current angle is kept unless the best is ``rotation_min_gain`` better.

    Returns ``(degrees, info)``; ``info`` records the current and best angles with the parent's scores there, and
    its MAE per target at both (``current_mae``, ``best_mae``): a turn changes tilt and shear, not depth."""
    current = float(cal.params.rotate_deg)
    idx = _estimate_frames(idx, options)
    vals = cal.values[idx]
    per_target: dict[float, dict[str, float]] = {}

    def score(deg: float) -> float:
        pred = spec.denormalise(_predict_norm(parent, cal.at_rotation(deg, idx)))
        total, per_target[deg] = norm_score(pred, vals, spec, cal.labelled)
        return total

    scores = {current: score(current)}
    for d in np.arange(0.0, 360.0, options.rotation_step_deg):
        scores.setdefault(float(d), score(float(d)))
    best = min(scores, key=scores.get)
    half = options.rotation_step_deg / 2
    for d in np.arange(best - half, best + half + 1e-9, options.rotation_fine_step_deg):
        deg = float(d) % 360.0
        scores.setdefault(deg, score(deg))
    best = min(scores, key=scores.get)
    chosen = _keep_unless_better(scores, current, best, options.rotation_min_gain)
    info = {
        "current_deg": current,
        "current_score": round(scores[current], 5),
        "best_deg": best,
        "best_score": round(scores[best], 5),
        "current_mae": {t: round(v, 4) for t, v in per_target[current].items()},
        "best_mae": {t: round(v, 4) for t, v in per_target[best].items()},
        "chosen_deg": chosen,
        "frames": len(idx),
        "angles": len(scores),
    }
    return chosen, info


def estimate_gamma(
    parent, spec: TargetSpec, cal: CalibrationSet, idx: np.ndarray, at_deg: float, options: CalibrationOptions
):
    """The pins' gamma (``PreprocessParams.gamma``) at which ``parent`` fits frames ``idx`` of ``cal`` best, turned
    by ``at_deg``, from ``options.gamma_grid``; the sensor's current gamma is kept unless the best is
    ``gamma_min_gain`` better. Returns ``(gamma, info)`` as :func:`estimate_rotation` does."""
    current = float(cal.params.gamma)
    idx = _estimate_frames(idx, options)
    # The gamma is the preprocessing's last step: the frames are preprocessed once and mapped to each gamma.
    plain = cal.at_rotation(at_deg, idx, gamma=1.0)
    if np.all((plain == 0) | (plain == 255)):
        # Thresholded at the model's size: every gamma gives the same frames, so there is nothing to estimate.
        why = "the frames are binary at the model's size: a gamma does not change them"
        return current, {"current_gamma": current, "chosen_gamma": current, "skipped": why, "frames": len(idx)}
    vals = cal.values[idx]
    scores: dict[float, float] = {}
    per_target: dict[float, dict[str, float]] = {}
    for g in sorted({current, *map(float, options.gamma_grid)}):
        pred = spec.denormalise(_predict_norm(parent, apply_gamma(plain, g)))
        scores[g], per_target[g] = norm_score(pred, vals, spec, cal.labelled)
    best = min(scores, key=lambda g: (scores[g], g != current))  # a tie keeps the current gamma
    chosen = _keep_unless_better(scores, current, best, options.gamma_min_gain)
    info = {
        "current_gamma": current,
        "best_gamma": best,
        "chosen_gamma": chosen,
        "scores": {f"{g:g}": round(v, 5) for g, v in scores.items()},
        "current_mae": {t: round(v, 4) for t, v in per_target[current].items()},
        "best_mae": {t: round(v, 4) for t, v in per_target[best].items()},
        "frames": len(idx),
    }
    return chosen, info


@dataclass
class RotatedViews:
    """Frames at several skin angles around the fitted one, each view with its targets turned to match."""

    images: np.ndarray  # (V, N, S, S) uint8; the view at delta 0 is the frames as fitted
    Y: np.ndarray  # (V, N, T) normalised targets, NaN where unlabelled
    deltas: tuple[float, ...]  # each view's turn of the skin, degrees
    sign: int  # the targets turned by sign x delta
    info: dict = field(default_factory=dict)  # how the sign was found (the adapter's manifest records it)

    def take(self, idx) -> RotatedViews:
        return RotatedViews(self.images[:, idx], self.Y[:, idx], self.deltas, self.sign, self.info)


def label_turn_sign(parent, spec: TargetSpec, cal: CalibrationSet, idx, at_deg: float, probe_deg: float):
    """+1 or -1: the way the in-plane targets turn when the frames' skin is turned by ``probe_deg``, from the
    parent on frames ``idx``: its predictions at ``at_deg +- probe_deg`` against the labels turned either way.
    A camera that sees the skin mirrored turns them the other way, so this is measured, not assumed.

    Returns ``(sign, info)``; ``info`` has the parent's error under either sign (normalised MAE over the pairs)."""
    pairs = [j for j, t in enumerate(spec.names) if t in IN_PLANE_TARGETS and t in cal.labelled]
    errs = {1: [], -1: []}
    for d in (probe_deg, -probe_deg):
        pred = _predict_norm(parent, cal.at_rotation(at_deg + d, idx))
        for sgn in errs:
            Y = spec.normalise(turn_in_plane(cal.values[idx], spec.names, sgn * d))
            errs[sgn].append(np.nanmean(np.abs(pred[:, pairs] - Y[:, pairs])))
    err = {sgn: float(np.mean(e)) for sgn, e in errs.items()}
    sign = min(err, key=err.get)
    return sign, {"probe_deg": probe_deg, "error_if_+1": round(err[1], 5), "error_if_-1": round(err[-1], 5)}


def rotated_views(parent, spec: TargetSpec, cal: CalibrationSet, fit_idx, at_deg: float, options) -> tuple:
    """``(RotatedViews over every uploaded frame, None)`` for ``options.gd_rotate_deg``, or ``(None, reason)``
    when the frames cannot be turned (no decoded frames, or a model with half of an in-plane pair)."""
    if cal.decoded is None:
        return None, "no decoded frames to turn"
    if not turnable(spec.names):
        return None, f"targets {', '.join(spec.names)} hold half of an in-plane pair"
    if not IN_PLANE_TARGETS & set(cal.labelled):
        sign, info = 1, {}  # nothing turns: the views only vary the image
    else:
        sign, info = label_turn_sign(parent, spec, cal, fit_idx, at_deg, max(options.gd_rotate_deg, 10.0))
    small = turn_angles(options.gd_rotate_deg, options.gd_rotate_views)
    k = options.gd_lattice_turns
    deltas = tuple(360.0 * i / k + d for i in range(k) for d in small) if k else small
    images = np.stack([cal.at_rotation(at_deg + d) for d in deltas])
    Y = np.stack([spec.normalise(turn_in_plane(cal.values, spec.names, sign * d)) for d in deltas])
    return RotatedViews(images, Y, deltas, sign, {**info, "sign": sign, "deltas": list(deltas)}), None


def split_heldout(n: int, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded (fit, held-back) indices; at least 3 frames on each side."""
    perm = np.random.default_rng(seed).permutation(n)
    k = min(n - 3, max(3, int(round(n * fraction))))
    return np.sort(perm[k:]), np.sort(perm[:k])


def calibrate(
    base_loader: Callable[[], Any],
    meta: CheckpointMeta,
    current,
    cal: CalibrationSet,
    options: CalibrationOptions | None = None,
    report=None,
    should_stop=None,
) -> CalibrationResult:
    """Fit an adapter for ``cal`` on a parent (``base_loader()`` builds a fresh copy of it, with ``meta``).

    ``current`` is the model the sensor is served now (the "before"; the parent itself when the sensor is not
    calibrated). ``report(progress, eta_s, stage)`` is called as it goes; ``should_stop()`` cancels it.
    """
    options = options or CalibrationOptions()
    progress = _Progress(report, should_stop, options.time_budget_s)
    t0 = time.monotonic()
    torch = _torch()
    torch.manual_seed(options.seed)
    if meta.arch in CNN_ARCHS:
        # Every copy of a CNN parent runs channels_last (NHWC), oneDNN's fast layout on CPU: a fine-tuning step of
        # simple_cnn_lite at 96 px, batch 16, took 49 ms against 96 ms NCHW on one core (55 -> 32 ms on two), and
        # the rotation search and closed-form fits run forward passes only. The adapter's tensors are stored
        # contiguous as before.
        load_nchw = base_loader

        def base_loader():
            return load_nchw().to(memory_format=torch.channels_last)

    spec = meta.targets
    fit, held = split_heldout(len(cal.names), options.holdout, options.seed)
    Y = np.asarray(spec.normalise(cal.values), np.float64)
    if meta.arch not in CNN_ARCHS and not meta.arch.startswith("tacvit"):
        raise CalibrationError(f"no calibration method for architecture {meta.arch!r}")
    progress(0.0, "starting")
    as_served = cal.images  # the frames as the sensor's preprocessing makes them now (the "before")
    images, rotate_deg, rotation = cal.images, float(cal.params.rotate_deg) if cal.params else 0.0, None
    gamma, gamma_estimate = float(cal.params.gamma) if cal.params else 1.0, None
    # One copy of the parent scores the frames for both estimates of the skin (angle, then gamma).
    wanted = (options.estimate_rotation or options.estimate_gamma) and cal.decoded is not None
    estimator = base_loader() if wanted else None
    if options.estimate_rotation and estimator is not None:
        progress(0.01, "estimating the skin's rotation")
        chosen, rotation = estimate_rotation(estimator, spec, cal, fit, options)
        if chosen != rotate_deg:
            images, rotate_deg = cal.at_rotation(chosen), chosen
    if options.estimate_gamma and estimator is not None:
        progress(0.02, "estimating the pins' gamma")
        chosen, gamma_estimate = estimate_gamma(estimator, spec, cal, fit, rotate_deg, options)
        if chosen != gamma:
            # From here on the frames are this sensor's at that gamma (the rotated views below too).
            gamma = chosen
            cal = dataclasses.replace(cal, params=cal.params.with_overrides(gamma=gamma))
            images = cal.at_rotation(rotate_deg)
    views, why_not = None, None
    if (options.gd_rotate_deg > 0 or options.gd_lattice_turns) and meta.arch in CNN_ARCHS:
        progress(0.03, "turning the frames for the fine-tune's rotated views")
        views, why_not = rotated_views(base_loader(), spec, cal, fit, rotate_deg, options)
    refitting = options.refit_all
    sub = _Sub(progress, 0.05, 0.5 if refitting else 0.85)
    fit_method = _fit_cnn if meta.arch in CNN_ARCHS else _fit_tacvit
    config, tensors, method, cands, refit = fit_method(
        base_loader,
        meta,
        images[fit],
        Y[fit],
        options,
        sub,
        len(images) if refitting else 0,
        views=views.take(fit) if views is not None else None,
    )
    if gamma_estimate is not None and gamma != gamma_estimate["current_gamma"]:
        method = f"gamma {gamma:g} + {method}"
    if rotation is not None and rotate_deg != rotation["current_deg"]:
        method = f"rotate {rotate_deg:g} deg + {method}"
    if why_not:
        method = f"{method} (no rotated views: {why_not})"
    progress(0.5 if refitting else 0.9, "before/after on the held-back frames")
    adapted = merge_adapter(adapt_model(base_loader(), meta.arch, config, {k: v.clone() for k, v in tensors.items()}))
    vals = cal.values[held]
    # "Before" is the sensor as it is served now (its own angle and gamma); "after" the adapter as it was fitted.
    before = spec.denormalise(_predict_norm(current, as_served[held]))
    after = spec.denormalise(_predict_norm(adapted, images[held]))
    sb, pb = norm_score(before, vals, spec, cal.labelled)
    sa, pa = norm_score(after, vals, spec, cal.labelled)
    served = len(fit)
    if refitting and sa < sb and tensors:
        # Judged on frames it never saw, the recipe is now fitted on all of them; the figures above stay the judge's.
        refitted = refit(images, Y, _Sub(progress, 0.55, 0.98), views)
        if refitted is None:
            method = f"{method}, not refitted (the time left could not afford it)"
        else:
            (config, tensors), served = refitted, len(images)
            method = f"{method}, refitted on all {served} frames"
            if "epochs" in config:  # a fine-tune's refit: the epochs it ran (a CNN's may run more than judged)
                method = f"{method} ({config['epochs']} epochs)"
    progress(1.0, "done")
    return CalibrationResult(
        config,
        tensors,
        pb,
        pa,
        sb,
        sa,
        len(fit),
        len(held),
        method,
        cands,
        time.monotonic() - t0,
        rotate_deg,
        rotation,
        served,
        gamma,
        gamma_estimate,
    )


# ----------------------------------------------------------------------------------------------- against a store


def rotate_reference(reference_frame: str, degrees: float) -> str:
    """A sensor's stored no-contact frame (processed, PNG, base64) turned by ``degrees``, so it stays comparable
    with its frames once their preprocessing turns the skin (at model size: the contact check is coarse)."""
    import base64

    import cv2

    from tactile.preprocess import rotate_frame

    img = cv2.imdecode(np.frombuffer(base64.b64decode(reference_frame), np.uint8), cv2.IMREAD_GRAYSCALE)
    ok, png = cv2.imencode(".png", rotate_frame(img, degrees, binary=True))
    return base64.b64encode(png.tobytes()).decode("ascii")


def with_preprocess_overrides(record, overrides: dict) -> dict:
    """The fields of sensor ``record`` with its ``preprocess_overrides`` replaced by ``overrides``, the current ones
    kept in ``previous_preprocess_overrides`` and a stored reference frame turned by the change of ``rotate_deg``.
    One path for a calibration that turns the skin and for the rollback that turns it back."""
    current = dict(record.preprocess_overrides or {})
    fields = {**record.model_dump(), "preprocess_overrides": overrides, "previous_preprocess_overrides": current}
    turn = float(overrides.get("rotate_deg", 0.0)) - float(current.get("rotate_deg", 0.0))
    if record.reference_frame and turn % 360:
        fields["reference_frame"] = rotate_reference(record.reference_frame, turn)
    return fields


def adapter_name(sensor_id: str) -> str:
    """The store model a sensor's calibrations are published under (one version per successful calibration)."""
    import hashlib

    name = f"cal-{sensor_id}"
    return name if len(name) <= 64 else f"cal-{hashlib.sha256(sensor_id.encode()).hexdigest()[:24]}"


def calibration_parent(store, ref: str) -> tuple[str, str]:
    """The full checkpoint a sensor bound to ``ref`` is calibrated on: the version itself, or its parent when the
    version is an adapter (so adapters never stack)."""
    info = store.resolve(ref)
    if is_adapter(info.manifest):
        pname, _, pversion = str(info.parent).partition(":")
        return pname, pversion
    return info.name, info.version


def calibrate_sensor(
    store,
    sensor_id: str,
    csv_text: bytes | str,
    frames: dict[str, bytes],
    options: CalibrationOptions | None = None,
    report=None,
    should_stop=None,
    on_published=None,
    min_frames: int = 10,
    max_frames: int = 1000,
) -> dict:
    """Calibrate a registered sensor: validate, fit, and when it helps publish the adapter and bind the sensor.

    Returns ``{"status": "succeeded" | "failed", "metrics", "model", "error"}``. The sensor's record keeps its
    earlier binding in ``previous_model`` (for a rollback). The adapter is published and the sensor bound to it in one
    store change; ``on_published(ref)`` is called after it.
    """
    from model_store import SensorRecord

    record = store.get_sensor(sensor_id)
    pname, pversion = calibration_parent(store, record.model)
    pinfo = store.resolve(f"{pname}:{pversion}")
    pmeta = read_manifest(pinfo.manifest)
    cal = prepare_set(
        csv_text, frames, pmeta, record.preprocess_overrides or None, min_frames=min_frames, max_frames=max_frames
    )
    parent_bytes = store.weights_bytes(pname, pversion)
    cur = store.resolve(record.model)
    current, _, _ = load_version(store, cur.name, cur.version)
    result = calibrate(lambda: load_model(parent_bytes, pmeta), pmeta, current, cal, options, report, should_stop)
    out = {"metrics": result.metrics(), "model": None, "error": None}
    if not result.improved:
        out.update(
            status="failed",
            error=(
                f"the calibration does not help: held-back score {result.score_after:.4f} after vs "
                f"{result.score_before:.4f} before (mean normalised MAE); the sensor keeps {record.model}"
            ),
        )
        return out
    from safetensors.torch import save

    checkpoint = pmeta.model_dump(mode="json")
    checkpoint["metrics"] = {
        "val_mae": result.after,
        "val_frames": result.heldout_frames,
        "calibration": result.metrics(),
    }
    checkpoint["provenance"] = {
        **checkpoint.get("provenance", {}),
        "parent": f"{pname}:{pversion}",
        "calibration": {"sensor": sensor_id, "frames": len(cal.names), "seed": (options or CalibrationOptions()).seed},
    }
    manifest = {
        "checkpoint": checkpoint,
        "adapter": {
            "format": ADAPTER_FORMAT,
            "kind": result.config["kind"],
            "parent": f"{pname}:{pversion}",
            "parent_sha256": pinfo.files["model.safetensors"],
            "sensor": sensor_id,
            "config": result.config,
        },
    }

    def rebound(fresh: SensorRecord, ref: str) -> SensorRecord:
        """The sensor bound to ``ref``, at the skin angle and pins' gamma the calibration was fitted at (the earlier
        binding and preprocessing are kept for a rollback)."""
        from tactile.preprocess import PreprocessParams

        overrides = dict(fresh.preprocess_overrides or {})
        unset = {k: PreprocessParams.model_fields[k].default for k in result.preprocess_overrides}
        changed = {k: v for k, v in result.preprocess_overrides.items() if float(overrides.get(k, unset[k])) != v}
        if changed:
            fields = with_preprocess_overrides(fresh, {**overrides, **changed})
        else:
            fields = {**fresh.model_dump(), "previous_preprocess_overrides": None}
        return SensorRecord(**{**fields, "model": ref, "previous_model": fresh.model})

    fresh = store.get_sensor(sensor_id)
    if not result.tensors:
        # The parent alone beats the sensor's current adapter: bind the parent itself, no new version needed.
        store.put_sensor(rebound(fresh, f"{pname}:{pversion}"))
        out.update(status="succeeded", model=f"{pname}:{pversion}")
        return out
    blob = save(
        {k: v.contiguous() for k, v in result.tensors.items()},
        metadata={"format": "pt", "adapter": result.config["kind"]},
    )

    def rebind(ref: str) -> SensorRecord:
        return rebound(store.get_sensor(sensor_id), ref)

    # The adapter version and the sensor's new binding are one store change: on a full disk (or any failure)
    # neither is made, never a served adapter the sensor does not use.
    info = store.publish(
        adapter_name(sensor_id),
        blob,
        manifest,
        parent=f"{pname}:{pversion}",
        aliases=("latest",),
        validate=validate_adapter(store),
        bind=rebind,
    )
    if on_published is not None:
        on_published(info.ref)
    out.update(status="succeeded", model=info.ref)
    return out


def run_job(
    store_root: str,
    job_id: str,
    time_budget_s: float = 300.0,
    min_frames: int = 10,
    max_frames: int = 1000,
    niceness: int = 10,
    threads: int = 1,
) -> None:
    """Run one stored calibration job to its end (the body of the service's worker process).

    Lowers its own priority and uses ``threads`` torch threads, so a serving process on the same cores keeps its
    latency. Progress, the result or the error go to the job's record; nothing is left half-done in the store
    (the adapter version and the sensor's binding to it are one store change).
    """
    import os

    from model_store import ModelStore
    from model_store.calibrations import CalibrationJobs

    if niceness:
        try:
            os.nice(niceness)
        except OSError:
            pass
    torch = _torch()
    torch.set_num_threads(max(1, threads))
    jobs = CalibrationJobs(store_root)
    store = ModelStore(store_root)
    rec = jobs.update(job_id, status="running", stage="loading", pid=os.getpid())
    if rec["status"] != "running":
        return  # cancelled before it started
    cancelled = [False]

    def report(progress, eta, stage):
        r = jobs.update(job_id, progress=round(float(progress), 3), eta_s=eta, stage=stage)
        cancelled[0] = r["status"] == "cancelled"

    try:
        # Test hook: hold the job in ``running`` for this long (cancellation still works), so a test can act on a
        # running job without racing it; unset in normal use.
        hold_until = time.monotonic() + float(os.environ.get(ENV_TEST_HOLD, "0") or 0)
        while time.monotonic() < hold_until:
            report(0.0, None, "held (test hook)")
            if cancelled[0]:
                raise CalibrationCancelled("cancelled")
            time.sleep(0.05)
        csv_bytes, frames = jobs.inputs(job_id)
        out = calibrate_sensor(
            store,
            rec["sensor"],
            csv_bytes,
            frames,
            CalibrationOptions(seed=int(rec.get("seed") or 0), time_budget_s=time_budget_s),
            report=report,
            should_stop=lambda: cancelled[0],
            on_published=lambda ref: jobs.update(job_id, model=ref, stage="published"),
            min_frames=min_frames,
            max_frames=max_frames,
        )
        jobs.update(
            job_id,
            status=out["status"],
            metrics=out["metrics"],
            model=out["model"],
            error=out["error"],
            progress=1.0,
            eta_s=0.0,
            stage="done",
        )
    except CalibrationCancelled:
        jobs.update(job_id, status="cancelled", stage="cancelled")
    except Exception as e:  # the job's error, for its record; the process itself ends normally
        jobs.update(job_id, status="failed", error=f"{type(e).__name__}: {e}" if not str(e) else str(e), stage="failed")
    if jobs.get(job_id)["status"] in ("succeeded", "failed", "cancelled"):
        jobs.drop_inputs(job_id)
