"""Which service process runs a stored calibration job, when several share one store (``tactile-serve --ray``
replicas, or two services on one shared filesystem path).

A process runs a job only after creating ``calibrations/<id>/claim.json`` with ``O_CREAT | O_EXCL``: the create is
atomic on a local filesystem and on NFS (v3 and later), so of two replicas that find the same queued job exactly one
gets the claim and the other skips the job. The owner touches the claim while its worker runs (the heartbeat); a
claim is dead when its owner is a process of this host that no longer exists, or, for an owner on another host, when
its heartbeat is older than :data:`STALE_S`. Uploads take ``calibrations/.submit.lock`` (flock, released by the kernel
if the holder dies) around "does this sensor have a job already?" and creating the job, so two uploads through two
replicas cannot both pass.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import time
from pathlib import Path

CLAIM = "claim.json"
# A claim whose owner (on another host) has not touched it for this long is dead. The owner touches it every
# HEARTBEAT_S while its worker runs; 30 s covers a stalled NFS server or a paused container.
STALE_S = 30.0
HEARTBEAT_S = 1.0


def owner() -> dict:
    return {"host": socket.gethostname(), "pid": os.getpid()}


def try_claim(job_dir: Path, replica: str | None = None) -> bool:
    """Claim the job in ``job_dir`` for this process; False when another process claimed it first."""
    try:
        fd = os.open(job_dir / CLAIM, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        return False
    try:
        os.write(fd, json.dumps({**owner(), "replica": replica, "at": time.time()}).encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    return True


def heartbeat(job_dir: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.utime(job_dir / CLAIM)


def read_claim(job_dir: Path) -> dict | None:
    try:
        return json.loads((job_dir / CLAIM).read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return {}  # being written, or torn: treated by its heartbeat alone


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def claim_alive(job_dir: Path, now: float | None = None) -> bool | None:
    """None: no claim. True: claimed by a process that still runs it (another one, or this one). False: dead."""
    claim = read_claim(job_dir)
    if claim is None:
        return None
    if claim.get("host") == socket.gethostname() and isinstance(claim.get("pid"), int):
        return _pid_alive(claim["pid"])
    try:
        age = (now or time.time()) - os.stat(job_dir / CLAIM).st_mtime
    except FileNotFoundError:
        return None
    return age < STALE_S


def mine(job_dir: Path) -> bool:
    claim = read_claim(job_dir)
    return bool(claim) and claim.get("host") == socket.gethostname() and claim.get("pid") == os.getpid()


@contextlib.contextmanager
def submit_lock(calibrations_root: Path):
    """Exclusive across every process on the store (flock), for check-then-create of a sensor's job."""
    fd = os.open(calibrations_root / ".submit.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)
