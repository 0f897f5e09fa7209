"""Calibration jobs kept in the store directory, so none is lost when the service stops or crashes.

Layout::

    $TACTILE_STORE/calibrations/<id>/job.json          # the job's state (replaced atomically)
    $TACTILE_STORE/calibrations/<id>/targets.csv       # the upload, as received
    $TACTILE_STORE/calibrations/<id>/frames/<file>     # one frame per CSV row

A job folder is built in the store's ``.tmp/`` and renamed into place whole: a job exists with all its inputs or
not at all. ``job.json`` is rewritten by write-to-temp + rename under an ``flock`` of ``calibrations/.lock``, so the
worker process (progress) and the service (cancel) never lose each other's update, and a job that reached a final
state (``succeeded``, ``failed``, ``cancelled``) never leaves it.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import shutil
import uuid
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from model_store.errors import InvalidReferenceError, NotFoundError
from model_store.store import _store_full_on_enospc, _write_new_file

STATES = ("queued", "running", "succeeded", "failed", "cancelled")
FINAL = frozenset({"succeeded", "failed", "cancelled"})
_ID_RE = re.compile(r"cal-[0-9]{8}T[0-9]{6}-[0-9a-f]{8}")
_FRAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}")


def _utcnow() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds").replace("+00:00", "Z")


def check_job_id(job_id: Any) -> str:
    if not isinstance(job_id, str) or not _ID_RE.fullmatch(job_id):
        raise NotFoundError(f"no calibration {job_id!r} (ids look like cal-20261215T141500-1a2b3c4d)")
    return job_id


def check_frame_name(name: Any) -> str:
    if not isinstance(name, str) or not _FRAME_RE.fullmatch(name) or ".." in name:
        raise InvalidReferenceError(
            f"frame file name {name!r} is not a plain file name (1-128 of A-Z a-z 0-9 _ . -, no '..')"
        )
    return name


class CalibrationJobs:
    def __init__(self, store_root: str | os.PathLike):
        self.root = Path(store_root) / "calibrations"
        self._tmp = Path(store_root) / ".tmp"
        self.root.mkdir(parents=True, exist_ok=True)
        self._tmp.mkdir(parents=True, exist_ok=True)

    @contextlib.contextmanager
    def _locked(self):
        fd = os.open(self.root / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)

    def _write(self, path: Path, data: dict) -> None:
        """Replace ``path`` by a fully written, fsynced temp file (removed again if any step fails)."""
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
        _write_new_file(tmp, (json.dumps(data, indent=2, sort_keys=True)).encode())
        try:
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise

    def path(self, job_id: str) -> Path:
        return self.root / check_job_id(job_id)

    def create(self, sensor: str, csv_bytes: bytes, frames: dict[str, bytes], **fields) -> dict:
        """Write a new ``queued`` job with its inputs, atomically; returns its record."""
        for name in frames:
            check_frame_name(name)
        job_id = f"cal-{datetime.now(timezone.utc):%Y%m%dT%H%M%S}-{uuid.uuid4().hex[:8]}"
        work = self._tmp / f"{job_id}.job"
        with _store_full_on_enospc(f"calibration upload for sensor {sensor!r}"):
            try:
                os.mkdir(work)
                os.mkdir(work / "frames")
                # The inputs (up to calibration_max_frames files) are not fsynced one by one; job.json is.
                _write_new_file(work / "targets.csv", csv_bytes, durable=False)
                for name, data in frames.items():
                    _write_new_file(work / "frames" / name, data, durable=False)
                record = {
                    "id": job_id,
                    "sensor": sensor,
                    "status": "queued",
                    "frames": len(frames),
                    "progress": 0.0,
                    "eta_s": None,
                    "stage": "queued",
                    "metrics": None,
                    "model": None,
                    "error": None,
                    "created": _utcnow(),
                    "started": None,
                    "finished": None,
                    **fields,
                }
                self._write(work / "job.json", record)
                os.rename(work, self.root / job_id)
            except BaseException:
                shutil.rmtree(work, ignore_errors=True)
                raise
        return record

    def get(self, job_id: str) -> dict:
        p = self.path(job_id) / "job.json"
        try:
            return json.loads(p.read_text())
        except FileNotFoundError:
            raise NotFoundError(f"no calibration {job_id!r}") from None

    def inputs(self, job_id: str) -> tuple[bytes, dict[str, bytes]]:
        d = self.path(job_id)
        frames = {p.name: p.read_bytes() for p in sorted((d / "frames").iterdir())}
        return (d / "targets.csv").read_bytes(), frames

    def update(self, job_id: str, **fields) -> dict:
        """Merge ``fields`` into the job; a job in a final state is left as it is (its record is returned). On a
        full disk: :class:`StoreFullError`, and job.json is as it was."""
        with _store_full_on_enospc(f"updating calibration {job_id}"), self._locked():
            rec = self.get(job_id)
            if rec["status"] in FINAL:
                return rec
            if "status" in fields and fields["status"] not in STATES:
                raise ValueError(f"unknown job status {fields['status']!r}")
            if fields.get("status") == "running" and not rec.get("started"):
                fields.setdefault("started", _utcnow())
            if fields.get("status") in FINAL:
                fields.setdefault("finished", _utcnow())
            rec.update(fields)
            self._write(self.path(job_id) / "job.json", rec)
            return rec

    def list(self, sensor: str | None = None) -> list[dict]:
        out = []
        with contextlib.suppress(FileNotFoundError):
            for d in sorted(self.root.iterdir()):
                if not _ID_RE.fullmatch(d.name):
                    continue
                try:
                    rec = self.get(d.name)
                except (NotFoundError, ValueError):
                    continue
                if sensor is None or rec.get("sensor") == sensor:
                    out.append(rec)
        return out

    def drop_inputs(self, job_id: str) -> None:
        """The uploaded frames are not needed once a job is final (the record stays)."""
        shutil.rmtree(self.path(job_id) / "frames", ignore_errors=True)
        with contextlib.suppress(FileNotFoundError):
            (self.path(job_id) / "targets.csv").unlink()
