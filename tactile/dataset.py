"""Reading TacTip datasets in the Bristol group's folder layout.

A sensor folder holds ``targets*.csv`` (a ``sensor_image`` column naming each frame, plus label columns),
``processed_images/`` with the frames, and JSON sidecars: ``processed_image_params.json`` (the
preprocessing; older collections name it ``process_image_params.json``), ``collect_params.json`` (the sampling ranges that define normalisation) and, for
simulated fingertips, ``sensor.json``. Several folders combine into one :class:`TactileDataset`, one
sensor id per sample.
"""

from __future__ import annotations

import csv
import hashlib
import json
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tactile.frames import FrameError, read_frame_file
from tactile.preprocess import PreprocessParams, preprocess
from tactile.targets import (
    DEFAULT_TARGET_NAMES,
    IMAGE_TURN_SIGN,
    TargetSpec,
    target,
    turn_angles,
    turn_in_plane,
    turnable,
)


class DatasetError(ValueError):
    """A dataset folder that cannot be used, with what is wrong and where."""


class DatasetWarning(UserWarning):
    """A dataset folder that can be read, but perhaps not as its collector meant (e.g. no preprocessing sidecar)."""


# The preprocessing sidecar's names: the group's current one, then the name older collections used.
PREPROCESS_SIDECARS = ("processed_image_params.json", "process_image_params.json")


# Where each target's declared range lives in collect_params.json: (key suffix, index).
_RANGE_SOURCE = {
    "z": ("pose", 2),
    "Rx": ("pose", 3),
    "Ry": ("pose", 4),
    "shear_x": ("shear", 0),
    "shear_y": ("shear", 1),
    "shear_Rz": ("shear", 5),
    "Fx": ("force", 0),
    "Fy": ("force", 1),
    "Fz": ("force", 2),
}


@dataclass
class SensorFolder:
    """One fingertip's labelled frames, as read from disk (frames are not decoded yet)."""

    root: Path
    sensor_id: str
    frame_paths: list[Path]
    # (N, len(target_names)) in physical units; NaN where the dataset lacks the target.
    values: np.ndarray
    target_names: tuple[str, ...]
    present: tuple[str, ...]  # the requested targets this folder actually labels
    ranges: dict[str, tuple[float, float]]  # declared (or, failing that, observed) range per present target
    preprocess: PreprocessParams
    sensor_info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.frame_paths)


def find_image_dir(root: Path) -> Path:
    """A sensor folder's frames: ``processed_images/``, or ``images/`` in some older collections."""
    for name in ("processed_images", "images"):
        if (root / name).is_dir():
            return root / name
    raise DatasetError(f"{root}: no processed_images/ folder")


def find_targets_csv(root: Path) -> Path:
    preferred = root / "targets_images.csv"
    if preferred.is_file():
        return preferred
    found = sorted(root.glob("targets*.csv"))
    if not found:
        raise DatasetError(f"{root}: no targets*.csv (expected targets_images.csv beside processed_images/)")
    return found[0]


def _read_json(path: Path) -> dict:
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from None


def read_sensor_folder(
    root: str | Path, targets: Sequence[str] = DEFAULT_TARGET_NAMES, size: int = 128, limit: int | None = None
) -> SensorFolder:
    """Read a folder's labels and frame list. ``limit`` keeps the first N rows (quick experiments)."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: not a directory")
    for t in targets:
        target(t)
    csv_path = find_targets_csv(root)
    with csv_path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise DatasetError(f"{csv_path}: no rows")
    columns = set(rows[0])
    if "sensor_image" not in columns:
        raise DatasetError(f"{csv_path}: no 'sensor_image' column naming the frames")
    present = tuple(t for t in targets if target(t).column in columns)
    if not present:
        wanted = ", ".join(target(t).column for t in targets)
        raise DatasetError(f"{csv_path}: none of the target columns ({wanted}) is present")
    if limit is not None:
        rows = rows[:limit]

    image_dir = find_image_dir(root)
    frame_paths = [image_dir / r["sensor_image"] for r in rows]
    missing = [p.name for p in frame_paths if not p.is_file()]
    if missing:
        raise DatasetError(
            f"{image_dir}: {len(missing)} frames named in {csv_path.name} are missing, e.g. {missing[:3]}"
        )

    values = np.full((len(rows), len(targets)), np.nan, np.float32)
    for j, t in enumerate(targets):
        col = target(t).column
        if col in columns:
            try:
                values[:, j] = [float(r[col]) for r in rows]
            except ValueError as e:
                raise DatasetError(f"{csv_path}: column {col!r} is not numeric ({e})") from None

    collect = _read_json(root / "collect_params.json")
    ranges: dict[str, tuple[float, float]] = {}
    for j, t in enumerate(targets):
        if t not in present:
            continue
        kind, idx = _RANGE_SOURCE[t]
        lo, hi = collect.get(f"{kind}_llims"), collect.get(f"{kind}_ulims")
        if lo is not None and hi is not None and len(lo) > idx and hi[idx] > lo[idx]:
            ranges[t] = (float(lo[idx]), float(hi[idx]))
        else:  # no declared range: the observed one (widened if the column is constant)
            col = values[:, j]
            a, b = float(np.nanmin(col)), float(np.nanmax(col))
            ranges[t] = (a, b) if b > a else (a - 1.0, a + 1.0)

    params_path = next((root / n for n in PREPROCESS_SIDECARS if (root / n).is_file()), None)
    if params_path is not None:
        preprocess_params = PreprocessParams.from_bristol_json(params_path, size=size)
    else:
        warnings.warn(
            f"{root}: no preprocessing sidecar ({' or '.join(PREPROCESS_SIDECARS)}); using the default "
            "preprocessing (no crop, no threshold, no mask), which is right only for already-processed frames",
            DatasetWarning,
            stacklevel=2,
        )
        preprocess_params = PreprocessParams(size=size)
    info = _read_json(root / "sensor.json")
    sensor_id = str(info.get("id") or root.name)
    return SensorFolder(root, sensor_id, frame_paths, values, tuple(targets), present, ranges, preprocess_params, info)


def merged_target_spec(folders: Sequence[SensorFolder], names: Sequence[str] | None = None) -> TargetSpec:
    """The targets present in any folder, with ranges that cover every folder's range."""
    if names is None:
        names = [t for t in folders[0].target_names if any(t in f.present for f in folders)]
    ranges: dict[str, tuple[float, float]] = {}
    for t in names:
        spans = [f.ranges[t] for f in folders if t in f.ranges]
        if not spans:
            raise DatasetError(f"no folder labels target {t!r}")
        ranges[t] = (min(s[0] for s in spans), max(s[1] for s in spans))
    return TargetSpec(names=tuple(names), ranges=ranges)


def split_indices(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A seeded random (train, val) split of ``range(n)``; both sorted, val non-empty when n >= 2."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    perm = np.random.default_rng(seed).permutation(n)
    n_val = int(round(n * val_fraction))
    if val_fraction > 0 and n >= 2:
        n_val = max(1, min(n - 1, n_val))
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def folder_fingerprint(root: str | Path) -> str:
    """sha256 over the label CSVs, the sidecars and every frame's bytes: provenance for a checkpoint."""
    root = Path(root)
    h = hashlib.sha256()
    files = sorted(
        p for p in root.rglob("*") if p.is_file() and (p.suffix in {".csv", ".json", ".png", ".jpg", ".jpeg"})
    )
    for p in files:
        h.update(str(p.relative_to(root)).encode())
        h.update(b"\0")
        with p.open("rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


def load_processed_frames(
    folder: SensorFolder,
    params: PreprocessParams | None = None,
    indices: Sequence[int] | None = None,
    progress: bool = False,
) -> np.ndarray:
    """Decode and preprocess frames once into a uint8 ``(N, size, size)`` array (training caches this)."""
    params = params or folder.preprocess
    idx = range(len(folder)) if indices is None else indices
    out = np.empty((len(idx), params.size, params.size), np.uint8)
    it = idx
    if progress:
        from tqdm import tqdm

        it = tqdm(idx, desc=f"reading {folder.sensor_id}", unit="frame", leave=False)
    for k, i in enumerate(it):
        try:
            out[k] = preprocess(read_frame_file(folder.frame_paths[i]), params)
        except FrameError as e:
            raise DatasetError(str(e)) from None
    return out


class TactileDataset:
    """A torch ``Dataset`` over one or more sensor folders' preprocessed frames.

    Items are ``(image (1, S, S) float32, targets (T,) normalised float32 with 0 where absent,
    mask (T,) float32 1 = labelled, sensor index)``. Frames are preprocessed once and cached as uint8.

    Augmentation is a small random integer translation (``max_shift`` pixels, zero fill): the pins'
    pattern moves but its deformation, which encodes the contact, does not. With ``max_rotate_deg`` each frame is
    also read at ``rotate_views`` skin angles evenly over [-max_rotate_deg, +max_rotate_deg] (preprocessed again at
    full resolution, as a sensor's ``rotate_deg`` is), its in-plane targets turned to match
    (:func:`tactile.targets.turn_in_plane`, by :data:`IMAGE_TURN_SIGN` x the angle), and each item is one view drawn
    at random. No flips: a mirror is not a turn of the skin.
    """

    def __init__(
        self,
        parts: Sequence[tuple[SensorFolder, Sequence[int]]],
        spec: TargetSpec,
        params: PreprocessParams,
        max_shift: int = 0,
        seed: int = 0,
        progress: bool = False,
        max_rotate_deg: float = 0.0,
        rotate_views: int = 5,
    ):
        import torch

        if max_rotate_deg and not turnable(spec.names):
            raise DatasetError(f"targets {spec.names} hold half of an in-plane pair; frames cannot be turned")
        self.spec = spec
        self.params = params
        self.max_shift = max_shift
        try:
            self.deltas = turn_angles(max_rotate_deg, rotate_views)
        except ValueError as e:
            raise DatasetError(str(e)) from None
        self.sensor_ids = [f.sensor_id for f, _ in parts]
        images, values, sensors = [], [], []
        for s, (folder, idx) in enumerate(parts):
            idx = np.asarray(idx, dtype=np.int64)
            # Each folder's frames are already processed or are raw frames of that folder's own camera.
            folder_params = folder.preprocess.with_overrides(size=params.size)
            images.append(
                np.stack(
                    [
                        load_processed_frames(
                            folder, folder_params.with_overrides(rotate_deg=folder_params.rotate_deg + d), idx, progress
                        )
                        for d in self.deltas
                    ]
                )
            )
            cols = [folder.target_names.index(t) if t in folder.target_names else None for t in spec.names]
            v = np.stack(
                [folder.values[idx, c] if c is not None else np.full(len(idx), np.nan, np.float32) for c in cols], 1
            )
            values.append(v)
            sensors.append(np.full(len(idx), s, np.int64))
        # (views, N, S, S): view k is every frame with the skin turned by deltas[k]; one view (0) without turns
        views = (
            np.concatenate(images, 1) if images else np.empty((len(self.deltas), 0, params.size, params.size), np.uint8)
        )
        self.images = views[len(self.deltas) // 2]  # the frames as they are
        self._views = views if len(self.deltas) > 1 else None
        raw = np.concatenate(values) if values else np.empty((0, len(spec.names)), np.float32)
        self.values = raw  # physical units, NaN absent
        self.mask = np.isfinite(raw).astype(np.float32)
        self.targets = np.nan_to_num(spec.normalise(raw), nan=0.0).astype(np.float32)
        if self._views is not None:
            turned = [turn_in_plane(raw, spec.names, IMAGE_TURN_SIGN * d) for d in self.deltas]
            self._view_mask = np.stack([np.isfinite(t).astype(np.float32) for t in turned])
            self._view_targets = np.stack([np.nan_to_num(spec.normalise(t), nan=0.0) for t in turned]).astype(
                np.float32
            )
        self.sensor_index = np.concatenate(sensors) if sensors else np.empty(0, np.int64)
        self._rng = np.random.default_rng(seed)
        self._torch = torch

    def __len__(self) -> int:
        return len(self.images)

    def reseed(self, seed: int) -> None:
        """Restart the augmentation generator from ``seed``; the trainer does this every epoch, from (seed, epoch),
        so an epoch's shifts do not depend on the epochs before it (a resumed run draws what an uninterrupted one
        would)."""
        self._rng = np.random.default_rng(seed)

    def _shift(self, img: np.ndarray) -> np.ndarray:
        dx, dy = self._rng.integers(-self.max_shift, self.max_shift + 1, size=2)
        if dx == 0 and dy == 0:
            return img
        out = np.zeros_like(img)
        h, w = img.shape
        out[max(dy, 0) : h + min(dy, 0), max(dx, 0) : w + min(dx, 0)] = img[
            max(-dy, 0) : h + min(-dy, 0), max(-dx, 0) : w + min(-dx, 0)
        ]
        return out

    def __getitem__(self, i: int):
        torch = self._torch
        img, targets, mask = self.images[i], self.targets[i], self.mask[i]
        if self._views is not None:
            v = int(self._rng.integers(len(self.deltas)))
            img, targets, mask = self._views[v, i], self._view_targets[v, i], self._view_mask[v, i]
        if self.max_shift:
            img = self._shift(img)
        x = torch.from_numpy(np.ascontiguousarray(img)).to(torch.float32).div_(255.0).unsqueeze(0)
        return x, torch.from_numpy(targets), torch.from_numpy(mask), int(self.sensor_index[i])
