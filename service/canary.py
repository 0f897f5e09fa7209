"""Canary comparisons: a share of a sensor's HTTP frames also runs on a candidate model, and both answers are kept.

The sensor's answers always come from its bound model; the candidate runs after the answer is ready, in the
background at batch priority, so a canary costs the client nothing but model time. Each sensor keeps its last
``KEEP`` comparisons and running sums (``GET /v1/sensors/{id}/canary``).
"""

from __future__ import annotations

import asyncio
import random
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from service.domain import Priority
from service.logs import get_logger

log = get_logger("canary")

KEEP = 100  # comparisons kept per sensor (each a frame's two answers: a few hundred bytes)


@dataclass
class CanaryRecord:
    model: str = ""
    frames: int = 0
    abs_diff_sum: dict[str, float] = field(default_factory=dict)
    recent: deque = field(default_factory=lambda: deque(maxlen=KEEP))
    errors: int = 0


class CanaryLog:
    def __init__(self, metrics=None, rng: random.Random | None = None):
        self._by_sensor: dict[str, CanaryRecord] = {}
        self._tasks: set[asyncio.Task] = set()
        self._metrics = metrics
        self._rng = rng or random.Random()

    def maybe_compare(self, sensor: str, frames: list[bytes], primary, candidate) -> None:
        """With probability ``share``, run ``frames`` on the candidate route in the background and record both."""
        route, share = candidate
        if self._rng.random() >= share:
            return
        task = asyncio.get_running_loop().create_task(self._compare(sensor, frames, primary, route))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _compare(self, sensor: str, frames: list[bytes], primary, route) -> None:
        try:
            cand = await route.infer(frames, Priority.BATCH)
        except Exception as e:  # the candidate's failure is recorded, never the client's problem
            self._by_sensor.setdefault(sensor, CanaryRecord()).errors += 1
            log.warning("canary run failed", extra={"sensor": sensor, "error": str(e)})
            return
        model = f"{cand.model}:{cand.version}"
        # The record is looked up after the await: comparisons run concurrently, and one fetched before it could be
        # one another comparison has replaced since, whose frames would then be lost.
        rec = self._by_sensor.setdefault(sensor, CanaryRecord())
        if rec.model != model:  # a new candidate: start its comparison afresh
            self._by_sensor[sensor] = rec = CanaryRecord(model=model)
        diff = np.abs(np.asarray(cand.values, np.float64) - np.asarray(primary.values, np.float64))
        for j, t in enumerate(cand.target_names):
            rec.abs_diff_sum[t] = rec.abs_diff_sum.get(t, 0.0) + float(np.nansum(diff[:, j]))
        rec.frames += len(frames)
        for i in range(len(frames)):
            rec.recent.append(
                {
                    "at": time.time(),
                    "primary": {"model": f"{primary.model}:{primary.version}", **primary.predictions[i]},
                    "candidate": {"model": model, **cand.predictions[i]},
                }
            )
        if self._metrics is not None:
            self._metrics.canary_frames.labels(sensor).inc(len(frames))

    def summary(self, sensor: str) -> dict:
        rec = self._by_sensor.get(sensor) or CanaryRecord()
        n = max(rec.frames, 1)
        return {
            "candidate": rec.model or None,
            "frames_compared": rec.frames,
            "errors": rec.errors,
            "mean_abs_diff": {t: v / n for t, v in rec.abs_diff_sum.items()},
            "recent": list(rec.recent),
        }

    def forget(self, sensor: str) -> None:
        self._by_sensor.pop(sensor, None)

    async def drain(self) -> None:
        if self._tasks:
            await asyncio.gather(*list(self._tasks), return_exceptions=True)
