"""Calibration uploads: a Bristol-layout folder -> ``POST /v1/sensors/{id}/calibrations``, then the job's record.

A Bristol-layout folder holds ``targets_images.csv`` (a ``sensor_image`` column and the pose/force columns) beside
``processed_images/`` (or ``images/`` in older collections). The rows uploaded are chosen as ``tactile-calibrate``
chooses them (``tactile.calibration.read_bristol_dir``): the first N, or with a seed a seeded random N (numpy's
``default_rng(seed).choice``, kept in file order), and the CSV is rewritten with only those rows.
"""

from __future__ import annotations

import csv
import io
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from tactile_client.errors import TactileError

ENDED = ("succeeded", "failed", "cancelled")


def _find_targets_csv(root: Path) -> Path:
    preferred = root / "targets_images.csv"
    if preferred.is_file():
        return preferred
    found = sorted(root.glob("targets*.csv"))
    if not found:
        raise FileNotFoundError(f"{root}: no targets*.csv (expected targets_images.csv beside processed_images/)")
    return found[0]


def _find_image_dir(root: Path) -> Path:
    for name in ("processed_images", "images"):
        if (root / name).is_dir():
            return root / name
    raise FileNotFoundError(f"{root}: no processed_images/ folder")


def read_bristol_dir(root, n: int | None = None, seed: int | None = None) -> tuple[bytes, dict[str, bytes]]:
    """``(CSV bytes, {file name: frame bytes})`` of a Bristol-layout folder, with ``n`` rows (None: all)."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: not a directory")
    if n is not None and n < 1:
        raise ValueError(f"frames must be at least 1, got {n}")
    csv_path, image_dir = _find_targets_csv(root), _find_image_dir(root)
    with csv_path.open(newline="") as f:
        reader = csv.DictReader(f)
        header = reader.fieldnames or []
        rows = list(reader)
    if "sensor_image" not in header:
        raise ValueError(f"{csv_path}: no sensor_image column (the frame file of each row)")
    if n is not None and n < len(rows):
        if seed is None:
            rows = rows[:n]
        else:
            try:
                import numpy as np
            except ImportError:
                raise ImportError(
                    "a seeded random choice of rows needs numpy (pip install 'tactile-client[numpy]'); "
                    "without a seed the first N rows are sent"
                ) from None
            keep = np.sort(np.random.default_rng(seed).choice(len(rows), n, replace=False))
            rows = [rows[i] for i in keep]
    out = io.StringIO()
    w = csv.DictWriter(out, fieldnames=header, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    frames = {}
    for r in rows:
        p = image_dir / (r.get("sensor_image") or "")
        if p.is_file():  # a missing frame is refused by the service, naming its row
            frames[p.name] = p.read_bytes()
    return out.getvalue().encode(), frames


def upload_parts(csv_bytes: bytes, frames: dict[str, bytes], seed: int | None) -> tuple[dict, list]:
    """The multipart form of ``POST /v1/sensors/{id}/calibrations``: ``targets`` (the CSV), ``frames``, ``seed``."""
    files = [("targets", ("targets.csv", csv_bytes, "text/csv"))]
    files += [("frames", (name, data, "image/png")) for name, data in frames.items()]
    return {"seed": str(seed or 0)}, files


@dataclass(frozen=True)
class CalibrationResult:
    """A calibration job's record (``GET /v1/calibrations/{id}``). ``metrics`` holds the held-back MAE
    ``before``/``after`` per target (in the targets' units), ``score_before``/``score_after`` (mean normalised
    MAE), ``method``, ``fit_frames`` and ``heldout_frames``; ``model`` is ``name:version`` of the adapter."""

    id: str
    sensor: str
    status: str
    frames: int
    progress: float
    eta_s: float | None = None
    stage: str | None = None
    metrics: dict | None = None
    model: str | None = None
    parent: str | None = None
    error: str | None = None
    created: str | None = None
    started: str | None = None
    finished: str | None = None
    raw: dict = field(repr=False, default_factory=dict)

    @property
    def ended(self) -> bool:
        return self.status in ENDED

    @property
    def succeeded(self) -> bool:
        return self.status == "succeeded"

    @classmethod
    def from_json(cls, d: dict) -> CalibrationResult:
        return cls(
            id=d["id"],
            sensor=d["sensor"],
            status=d["status"],
            frames=int(d.get("frames") or 0),
            progress=float(d.get("progress") or 0.0),
            eta_s=d.get("eta_s"),
            stage=d.get("stage"),
            metrics=d.get("metrics"),
            model=d.get("model"),
            parent=d.get("parent"),
            error=d.get("error"),
            created=d.get("created"),
            started=d.get("started"),
            finished=d.get("finished"),
            raw=d,
        )


class CalibrationFailed(TactileError):
    """A calibration ended ``failed`` or ``cancelled`` (``code``); ``job`` is its final record. ``status`` is 0:
    the service answered every request; the job itself did not succeed."""

    def __init__(self, job: CalibrationResult):
        super().__init__(0, job.status, job.error or f"calibration {job.id} {job.status}", body=job.raw)
        self.job = job


class ProgressBar:
    """A one-line progress bar on stderr (a new line per change when stderr is not a terminal)."""

    def __init__(self, stream=None, width: int = 30):
        self.stream = stream or sys.stderr
        self.width = width
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.last = None

    def __call__(self, job: CalibrationResult) -> None:
        pct = round(100 * max(0.0, min(1.0, job.progress)))
        done = round(self.width * pct / 100)
        eta = f", eta {job.eta_s:.0f} s" if job.eta_s is not None and not job.ended else ""
        stage = f", {job.stage}" if job.stage and not job.ended else ""
        line = f"calibrating {job.sensor} [{'#' * done}{'.' * (self.width - done)}] {pct:3d}% {job.status}{eta}{stage}"
        if self.tty:
            self.stream.write("\r" + line.ljust(100) + ("\n" if job.ended else ""))
        elif (job.status, pct, job.stage) != self.last:
            self.stream.write(line + "\n")
        self.stream.flush()
        self.last = (job.status, pct, job.stage)


def reporter(progress):
    """``progress``: True (a stderr bar), False/None (silent) or a callable taking each CalibrationResult."""
    if progress is True:
        return ProgressBar()
    if not progress:
        return lambda job: None
    if callable(progress):
        return progress
    raise TypeError("progress is True, False or a callable(CalibrationResult)")


def finished(job: CalibrationResult) -> CalibrationResult:
    """The job when it succeeded; CalibrationFailed when it failed or was cancelled."""
    if job.status in ("failed", "cancelled"):
        raise CalibrationFailed(job)
    return job


def check_timeout(t0: float, timeout: float | None, job: CalibrationResult) -> None:
    if timeout is not None and time.monotonic() - t0 > timeout:
        raise TimeoutError(f"calibration {job.id} still {job.status} after {timeout:.0f} s (it keeps running)")
