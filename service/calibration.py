"""Calibration jobs in the service: a bounded queue and one worker process at a time.

A job runs ``tactile.calibration.run_job`` in a separate process (multiprocessing ``spawn``: a fresh interpreter,
none of the server's threads or sockets), niced by ``TACTILE_CALIBRATION_NICENESS`` and with
``TACTILE_CALIBRATION_THREADS`` torch threads, so fitting competes neither with the event loop nor with the model
threads for the GIL, and loses to them for the CPU. The job's state lives in the store directory
(``model_store.calibrations``); this class only starts, watches, times out and cancels worker processes.

On start-up, a job found ``running`` was interrupted by a stop or a crash of the service: it is marked failed,
saying so; ``queued`` jobs are queued again.

Several processes may share one store (``tactile-serve --ray`` replicas): each runs a job only after claiming it
(service/job_claims.py: an O_EXCL claim file in the job's folder), so a job runs once, not once per replica; an idle
manager takes queued jobs that other processes uploaded; a ``running`` job is marked interrupted only when its
claim's owner is gone; a sensor's "one job at a time" and the queue bound are checked against the store.
"""

from __future__ import annotations

import asyncio
import multiprocessing
import threading
import time
from collections import deque

from model_store.calibrations import FINAL, CalibrationJobs
from model_store.errors import NotFoundError
from service import job_claims
from service.logs import get_logger
from service.settings import Settings
from service.workers import cancel_and_wait

log = get_logger("calibration")


class JobConflict(Exception):
    """The sensor already has a queued or running calibration (its id is the argument)."""


class QueueFull(Exception):
    """As many calibrations as the queue holds are already waiting."""


INTERRUPTED = "the service stopped while this calibration was running (restart or crash); upload it again"


def _worker(
    store_root: str, job_id: str, budget: float, min_frames: int, max_frames: int, niceness: int, threads: int
) -> None:
    from tactile.calibration import run_job

    run_job(store_root, job_id, budget, min_frames, max_frames, niceness, threads)


class CalibrationManager:
    def __init__(self, store, settings: Settings, on_change=None):
        self.store = store
        self.settings = settings
        self.jobs = CalibrationJobs(store.root)
        self.on_change = on_change  # called after a job ends (the serving table reloads the sensor's new binding)
        self._queue: deque[str] = deque()
        self._proc = None
        self._current: str | None = None
        self._started_at = 0.0
        self._task: asyncio.Task | None = None
        self._ctx = multiprocessing.get_context("spawn")
        self._lock = threading.RLock()  # the queue step runs in a thread; cancel comes from requests
        self._final: set[str] = set()  # jobs seen in a final state (which they never leave): not read again
        self._scanned = 0.0
        self._beat = 0.0

    # ---- life cycle ---------------------------------------------------------------------------------------

    def recover(self) -> None:
        for rec in self.jobs.list():
            if rec["status"] in ("running", "queued") and job_claims.claim_alive(self.jobs.path(rec["id"])):
                continue  # another process on this store runs it (or is about to)
            if rec["status"] == "queued" and job_claims.claim_alive(self.jobs.path(rec["id"])) is False:
                # Claimed, and its claimer died before the worker started: interrupted like a running job.
                rec = {**rec, "status": "running"}
            if rec["status"] == "running":
                self.jobs.update(rec["id"], status="failed", error=INTERRUPTED, stage="failed")
                self.jobs.drop_inputs(rec["id"])
                log.warning("calibration interrupted by a restart", extra={"job": rec["id"], "sensor": rec["sensor"]})
            elif rec["status"] == "queued":
                self._queue.append(rec["id"])

    def start(self) -> None:
        self.recover()
        self._event_loop = asyncio.get_running_loop()
        self._task = self._event_loop.create_task(self._loop(), name="calibrations")

    async def stop(self) -> None:
        await cancel_and_wait(self._task)
        if self._proc is not None and self._proc.is_alive():
            await asyncio.to_thread(self._kill)
            self.jobs.update(self._current, status="failed", error=INTERRUPTED, stage="failed")

    # ---- queue --------------------------------------------------------------------------------------------

    def active_for(self, sensor: str) -> str | None:
        """The queued or running job of ``sensor``, if any, whichever process on this store has it."""
        for rec in self.jobs.list(sensor):
            if rec["status"] not in FINAL:
                return rec["id"]
        return None

    def queue_full(self) -> bool:
        return len(self._queue) >= self.settings.calibration_queue_size

    def submit(self, sensor: str, create) -> dict:
        """Create (``create()`` writes the job to the store) and queue a job, unless the sensor already has one or
        the queue is full: the check and the queueing happen under one lock, so two uploads cannot both pass."""
        with self._lock, job_claims.submit_lock(self.jobs.root):
            active = self.active_for(sensor)
            if active:
                raise JobConflict(active)
            if self.queue_full() or self._queued_in_store() >= self.settings.calibration_queue_size:
                raise QueueFull()
            rec = create()
            self._queue.append(rec["id"])
            return rec

    def _queued_in_store(self) -> int:
        return sum(1 for rec in self._unfinished() if rec["status"] == "queued")

    def _unfinished(self) -> list[dict]:
        """The store's jobs not (yet) seen final, oldest first (job ids start with their UTC creation time)."""
        out = []
        for rec in self.jobs.list():
            if rec["id"] in self._final:
                continue
            if rec["status"] in FINAL:
                self._final.add(rec["id"])
            else:
                out.append(rec)
        return out

    def cancel(self, job_id: str) -> dict:
        """Cancel a queued or running job: the worker is killed (a running job's partial work is discarded: it
        publishes atomically and binds only after publishing). Returns the job's record."""
        with self._lock:
            return self._cancel(job_id)

    def _cancel(self, job_id: str) -> dict:
        if job_id == self._current and self._proc is not None:
            self._kill()
            rec = self.jobs.get(job_id)
            if rec.get("model") and rec["status"] not in FINAL:
                # Killed between publishing and the final record: bound already means it finished.
                try:
                    bound = self.store.get_sensor(rec["sensor"]).model == rec["model"]
                except Exception:
                    bound = False
                if bound:
                    return self.jobs.update(job_id, status="succeeded", progress=1.0, eta_s=0.0, stage="done")
                name, _, version = rec["model"].partition(":")
                try:
                    self.store.remove(name, version, force=True)  # published but never bound: not kept
                except Exception as e:
                    log.warning("could not remove an unbound adapter", extra={"model": rec["model"], "error": str(e)})
            rec = self.jobs.update(job_id, status="cancelled", stage="cancelled", model=None)
            self._finish()
            return rec
        with_id = [j for j in self._queue if j == job_id]
        for j in with_id:
            self._queue.remove(j)
        rec = self.jobs.update(job_id, status="cancelled", stage="cancelled")
        if rec["status"] == "cancelled":
            self.jobs.drop_inputs(job_id)
        return rec

    # ---- the worker ---------------------------------------------------------------------------------------

    def _kill(self) -> None:
        p = self._proc
        if p is None:
            return
        if p.is_alive():
            p.terminate()
            p.join(5)
            if p.is_alive():
                p.kill()
                p.join(5)

    def _finish(self) -> None:
        self._proc, self._current = None, None
        if self.on_change is not None:  # runs in a worker thread; the serving table's poke belongs to the event loop
            self._event_loop.call_soon_threadsafe(self.on_change)

    def _launch(self, job_id: str) -> None:
        s = self.settings
        self._proc = self._ctx.Process(
            target=_worker,
            name=f"calibration-{job_id}",
            daemon=True,
            args=(
                str(self.store.root),
                job_id,
                s.calibration_time_budget_s,
                s.calibration_min_frames,
                s.calibration_max_frames,
                s.calibration_niceness,
                s.calibration_threads,
            ),
        )
        self._current = job_id
        self._started_at = self._beat = time.monotonic()
        self._proc.start()
        log.info("calibration started", extra={"job": job_id, "pid": self._proc.pid})

    async def _loop(self) -> None:
        while True:
            await asyncio.sleep(0.1)
            try:
                await asyncio.to_thread(self._step)
            except Exception as e:
                log.exception("calibration queue step failed", extra={"error": str(e)})

    def _step(self) -> None:
        with self._lock:
            self._step_locked()

    def _step_locked(self) -> None:
        if self._proc is not None:
            job_id = self._current
            if self._proc.is_alive():
                if time.monotonic() - self._beat >= job_claims.HEARTBEAT_S:
                    job_claims.heartbeat(self.jobs.path(job_id))
                    self._beat = time.monotonic()
                # The worker stops itself at its budget; this is the backstop for one that hangs.
                if time.monotonic() - self._started_at > self.settings.calibration_time_budget_s + 60:
                    self._kill()
                    self.jobs.update(
                        job_id,
                        status="failed",
                        stage="failed",
                        error=f"the calibration ran past its time budget "
                        f"({self.settings.calibration_time_budget_s:.0f} s) and was stopped",
                    )
                    self.jobs.drop_inputs(job_id)
                    self._finish()
                return
            code = self._proc.exitcode
            rec = self.jobs.get(job_id)
            if rec["status"] not in FINAL:
                self.jobs.update(
                    job_id,
                    status="failed",
                    stage="failed",
                    error=f"the calibration worker exited with code {code} before finishing",
                )
                self.jobs.drop_inputs(job_id)
            log.info("calibration ended", extra={"job": job_id, "status": self.jobs.get(job_id)["status"]})
            self._finish()
        if self._proc is None and not self._queue and time.monotonic() - self._scanned >= job_claims.HEARTBEAT_S:
            # Idle: take the queued jobs uploaded through other processes on this store (their claim decides).
            self._scanned = time.monotonic()
            self._queue.extend(
                r["id"]
                for r in self._unfinished()
                if r["status"] == "queued" and not (self.jobs.path(r["id"]) / job_claims.CLAIM).exists()
            )
        while self._queue and self._proc is None:
            job_id = self._queue.popleft()
            try:
                status = self.jobs.get(job_id)["status"]
            except NotFoundError:  # its folder was removed by hand
                continue
            if status == "queued" and job_claims.try_claim(self.jobs.path(job_id)):
                self._launch(job_id)
