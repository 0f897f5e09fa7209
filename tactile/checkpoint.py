"""The checkpoint format: ``model.safetensors`` + ``manifest.json``.

``manifest.json`` is ``{"checkpoint": CheckpointMeta}``; the model store adds its own keys (name,
version, files with sha256, ...) beside ``checkpoint`` and keeps that section as written here. The meta
carries everything needed to rebuild and use the model: architecture and constructor config,
preprocessing, targets with units and ranges, training settings, metrics, provenance and the
training-data embedding statistics for distribution-shift scoring.

Weights are read with ``safetensors.torch.load_file`` only; nothing on the load path unpickles. A
checkpoint that does not fit the architecture its meta names (a missing, unexpected or mis-shaped
tensor, non-finite values) is refused with a :class:`CheckpointError` that names the tensor.
"""

from __future__ import annotations

import json
import os
import struct
import tempfile
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from tactile.preprocess import PreprocessParams
from tactile.targets import TargetSpec

FORMAT = 1
WEIGHTS_FILE = "model.safetensors"
MANIFEST_FILE = "manifest.json"


_UMASK = os.umask(0)
os.umask(_UMASK)


class CheckpointError(ValueError):
    """A checkpoint that cannot be used, naming the file or tensor at fault."""


class CheckpointMeta(BaseModel):
    model_config = ConfigDict(extra="forbid")

    format: int = FORMAT
    arch: str
    config: dict[str, Any]
    preprocess: PreprocessParams
    targets: TargetSpec
    # What the encoder was initialised from (a local folder); None = trained from scratch.
    pretrained: str | None = None
    lora_merged: bool = False
    # epochs, unfreeze schedule, lr, batch size, precision, seed, history, ...
    training: dict[str, Any] = Field(default_factory=dict)
    # {"val_mae": {"z": ...}, "val_frames": n, ...} in the targets' units
    metrics: dict[str, Any] = Field(default_factory=dict)
    # {"data": [{"path", "sensor_id", "sha256", "frames"}], "seed", "code_version", "parent"}
    provenance: dict[str, Any] = Field(default_factory=dict)
    # training-data embedding statistics (see tactile.predictor.Predictor.shift_score)
    reference: dict[str, Any] = Field(default_factory=dict)


def _fsync_write(path: Path, data: bytes) -> None:
    """Write ``path`` atomically: a reader sees the old file or the whole new one, never half."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; a checkpoint is an ordinary file
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _json_normalise(value):
    return json.loads(json.dumps(value))


def save_checkpoint(model, meta: CheckpointMeta, out_dir: str | Path) -> Path:
    """Write ``out_dir/model.safetensors`` and ``out_dir/manifest.json``; returns ``out_dir``.

    The meta's ``config`` and ``lora_merged`` are taken from the model, so they always describe the
    weights being written.
    """
    from safetensors.torch import save

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    config = _json_normalise(model.config)
    meta = meta.model_copy(update={"config": config, "lora_merged": bool(config.get("lora_merged", meta.lora_merged))})
    tensors = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    _fsync_write(out / WEIGHTS_FILE, save(tensors, metadata={"format": "pt", "arch": meta.arch}))
    manifest = {"checkpoint": meta.model_dump(mode="json")}
    _fsync_write(out / MANIFEST_FILE, (json.dumps(manifest, indent=2) + "\n").encode())
    return out


def read_manifest(path_or_dict: str | Path | dict) -> CheckpointMeta:
    """The :class:`CheckpointMeta` of a manifest.json path, a checkpoint folder, or a manifest dict
    (the store's whole manifest, or just its ``checkpoint`` section)."""
    where = "manifest"
    if isinstance(path_or_dict, dict):
        raw = path_or_dict
    else:
        p = Path(path_or_dict)
        if p.is_dir():
            p = p / MANIFEST_FILE
        where = str(p)
        if not p.is_file():
            raise CheckpointError(f"{p}: no such manifest")
        try:
            raw = json.loads(p.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise CheckpointError(f"{p}: not valid JSON ({e})") from None
    if not isinstance(raw, dict):
        raise CheckpointError(f"{where}: expected a JSON object")
    section = raw.get("checkpoint", raw if "arch" in raw else None)
    if not isinstance(section, dict):
        raise CheckpointError(f"{where}: no 'checkpoint' section")
    fmt = section.get("format", FORMAT)
    if fmt != FORMAT:
        raise CheckpointError(f"{where}: checkpoint format {fmt!r} is not supported (this code reads format {FORMAT})")
    try:
        return CheckpointMeta.model_validate(section)
    except ValidationError as e:
        problems = "; ".join(f"{'.'.join(str(x) for x in err['loc'])}: {err['msg']}" for err in e.errors())
        raise CheckpointError(f"{where}: invalid checkpoint section ({problems})") from None


def _weights_file(weights_path: str | Path | bytes) -> Path | str:
    if isinstance(weights_path, (bytes, bytearray, memoryview)):
        return "weights in memory"  # only names the source in errors
    p = Path(weights_path)
    return p / WEIGHTS_FILE if p.is_dir() else p


def _check_safetensors_header(p: Path, data: bytes | None = None) -> None:
    """Refuse anything that is not a safetensors file before a byte of it is parsed as tensors."""
    if data is not None:
        size, head = len(data), bytes(data[:9])
    else:
        if not p.is_file():
            raise CheckpointError(f"{p}: no such weights file")
        size = p.stat().st_size
        with p.open("rb") as f:
            head = f.read(9)
    # Structure first: a valid safetensors file may itself start with 0x80 or "PK" (its header length is
    # little-endian), so the pickle/zip magic only words the refusal of a file that is not safetensors.
    valid = len(head) >= 9 and struct.unpack("<Q", head[:8])[0] + 8 <= size and head[8:9] == b"{"
    if valid:
        return
    if head[:2] == b"PK" or head[:1] == b"\x80":
        raise CheckpointError(
            f"{p}: is a pickle / torch.save file; only safetensors weights are loaded (pickles never are)"
        )
    if len(head) < 9:
        raise CheckpointError(f"{p}: truncated ({size} bytes); not a safetensors file")
    raise CheckpointError(f"{p}: not a safetensors file (bad or truncated header)")


def read_weights(weights_path: str | Path | bytes) -> dict:
    """The tensors of a safetensors file (or of its bytes, e.g. the exact bytes the store verified), refusing
    anything else."""
    from safetensors import SafetensorError
    from safetensors.torch import load, load_file

    p = _weights_file(weights_path)
    data = bytes(weights_path) if isinstance(weights_path, (bytes, bytearray, memoryview)) else None
    _check_safetensors_header(p, data)
    try:
        return load(data) if data is not None else load_file(str(p), device="cpu")
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{p}: unreadable safetensors file ({e})") from None


def load_model(weights_path: str | Path, meta: CheckpointMeta):
    """Rebuild ``meta.arch`` from ``meta.config`` and load the weights strictly; the model is in eval mode.

    The encoder is never re-initialised from ``meta.pretrained``: the checkpoint holds all the weights.
    """
    import torch

    from tactile.models import create_model

    p = _weights_file(weights_path)
    tensors = read_weights(weights_path if isinstance(weights_path, (bytes, bytearray, memoryview)) else p)
    config = dict(meta.config)
    config.pop("pretrained", None)
    if "lora_merged" in config and bool(config["lora_merged"]) != meta.lora_merged:
        raise CheckpointError(
            f"{p}: manifest says lora_merged={meta.lora_merged} but the config says {config['lora_merged']}"
        )
    # Shapes first, on the meta device (no memory): a manifest whose config asks for a giant model is refused
    # before anything is allocated, instead of the service building it only to find the weights disagree.
    try:
        with torch.device("meta"):
            probe = create_model(meta.arch, **config)
    except (TypeError, ValueError) as e:
        raise CheckpointError(
            f"{p}: cannot build architecture {meta.arch!r} from the manifest's config ({e})"
        ) from None
    except Exception:  # an architecture that cannot be built on the meta device: checked after the real build
        probe = None
    if probe is not None:
        _check_model_against(p, meta, probe, tensors, torch)
    try:
        model = create_model(meta.arch, **config)
    except (TypeError, ValueError) as e:
        raise CheckpointError(
            f"{p}: cannot build architecture {meta.arch!r} from the manifest's config ({e})"
        ) from None
    _check_model_against(p, meta, model, tensors, torch)
    model.load_state_dict(tensors, strict=True)
    model.pretrained_from = meta.pretrained  # provenance only; nothing is read from it
    return model.eval()


def _check_model_against(p: Path, meta: CheckpointMeta, model, tensors: dict, torch) -> None:
    """The built (or meta-device) model matches the manifest and every tensor of the file, name and shape."""
    if model.num_targets != len(meta.targets.names):
        raise CheckpointError(
            f"{p}: the model has {model.num_targets} outputs but the manifest names {len(meta.targets.names)} targets"
        )
    size = model.config.get("image_size")
    if size is not None and int(size) != meta.preprocess.size:
        raise CheckpointError(
            f"{p}: the model takes {size} px input but the preprocessing makes {meta.preprocess.size} px"
        )
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing:
        raise CheckpointError(
            f"{p}: missing tensor {missing[0]!r}" + (f" (+{len(missing) - 1} more)" if len(missing) > 1 else "")
        )
    if unexpected:
        raise CheckpointError(
            f"{p}: unexpected tensor {unexpected[0]!r} for {meta.arch}"
            + (f" (+{len(unexpected) - 1} more)" if len(unexpected) > 1 else "")
        )
    for name, ref in expected.items():
        t = tensors[name]
        if tuple(t.shape) != tuple(ref.shape):
            raise CheckpointError(
                f"{p}: tensor {name!r} has shape {tuple(t.shape)} but the config needs {tuple(ref.shape)}"
            )
        if t.is_floating_point() != ref.is_floating_point():
            raise CheckpointError(f"{p}: tensor {name!r} has dtype {t.dtype}, expected {ref.dtype}")
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise CheckpointError(f"{p}: tensor {name!r} holds NaN or infinite values")


def validate_checkpoint(weights_path: str | Path, manifest_dict: dict) -> None:
    """Everything a service would do to a checkpoint before serving it; raises :class:`CheckpointError`.

    Parses the meta, loads the weights strictly and runs probe frames through the model to check the output: a
    blank frame, a white one and random pin-like binary frames (processed frames are 0/1). A blank frame alone
    let through checkpoints whose activations overflow on any lit pixel, and then every real frame was NaN.
    """
    import numpy as np
    import torch

    meta = read_manifest(manifest_dict)
    model = load_model(weights_path, meta)
    s = meta.preprocess.size
    rng = np.random.default_rng(0)  # fixed: the same probes every time
    probes = {
        "a blank frame": np.zeros((1, 1, s, s), np.float32),
        "a white frame": np.ones((1, 1, s, s), np.float32),
        "random binary frames": (rng.random((4, 1, s, s)) < 0.3).astype(np.float32),
    }
    with torch.inference_mode():
        for what, x in probes.items():
            out = model(torch.from_numpy(x))
            if tuple(out.shape) != (len(x), len(meta.targets.names)):
                raise CheckpointError(
                    f"{Path(weights_path).name}: the model outputs shape {tuple(out.shape)}, "
                    f"expected ({len(x)}, {len(meta.targets.names)})"
                )
            if not bool(torch.isfinite(out).all()):
                raise CheckpointError(f"{Path(weights_path).name}: the model outputs non-finite values for {what}")
