"""The one path from frame bytes to contact targets, shared by every transport.

``POST /v1/predict``, ``POST /v2/models/{name}/infer`` and ``WS /v1/stream`` all call :meth:`Inference.infer_frames`:
decode (header checks first) and preprocess with the route's sensor overrides in a thread pool, queue the processed
images on the model's batcher, and turn the model's outputs into physical units. Nothing transport-specific happens
in between, so the transports cannot disagree about a frame; only their priority differs: stream frames go ahead of
HTTP frames in both the pool and the batcher, so a hand's control loop is not held up by a lab's batch.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass, field

import numpy as np

from service.batcher import BatcherClosed, QueueFull
from service.errors import ApiError, frame_error, unavailable
from service.registry import Route
from service.metrics import Metrics
from service.settings import Settings
from service.workers import BATCH, STREAM, PriorityPool
from tactile.frames import FrameError, decode_frame
from tactile.trust import assess, decode_reference_frame


@dataclass(frozen=True)
class InferenceResult:
    model: str
    version: str
    sensor: str | None
    target_names: tuple[str, ...]
    units: dict[str, str]
    values: np.ndarray  # (N, T) float32, physical units
    predictions: list[dict[str, float]]  # one {target: value} per frame, input order
    latency_ms: float
    trust: list[dict] = field(default_factory=list)  # one tactile.trust.FrameTrust dict per frame, input order


class Inference:
    def __init__(self, settings: Settings, metrics: Metrics | None = None):
        self.settings = settings
        self.metrics = metrics
        # Stream frames are decoded before HTTP frames waiting in the same pool (service/workers.py).
        self._pool = PriorityPool(settings.preprocess_threads, "preprocess")
        # Frames of HTTP requests being decoded/preprocessed, per model batcher: they count against its queue.
        self._preparing: dict[object, int] = {}
        # Decoded sensor reference frames, by (base64 text, model input size): a stream decodes its sensor's once.
        self._references: dict[tuple[str, int], tuple[np.ndarray | None, str | None]] = {}

    def close(self) -> None:
        self._pool.shutdown()

    def _prepare(self, predictor, overrides: dict | None, data: bytes) -> np.ndarray:
        image = decode_frame(data, max_side=self.settings.max_frame_side, max_bytes=self.settings.max_frame_bytes)
        return predictor.preprocess(image, overrides)

    async def prepare_frames(self, predictor, overrides: dict | None, frames: list[bytes], *, priority: int = BATCH) -> np.ndarray:
        """Decode and preprocess off the event loop; ``(N, S, S)`` uint8. 422 naming the first bad frame."""
        if not frames:
            raise ApiError(422, "no frames given", code="no_frames")
        jobs = [asyncio.wrap_future(self._pool.submit(priority, self._prepare, predictor, overrides, f)) for f in frames]
        results = await asyncio.gather(*jobs, return_exceptions=True)
        for i, r in enumerate(results):
            if isinstance(r, FrameError):
                raise frame_error(r, i if len(frames) > 1 else None)
            if isinstance(r, BaseException):
                raise r
        return np.stack(results)

    async def infer_frames(self, route: Route, frames: list[bytes], *, wait: bool = False, transport: str = "http") -> InferenceResult:
        """Frames (PNG/JPEG bytes) -> contact targets in units, through the route's model batcher.

        ``wait`` is for streams (wait for queue room); HTTP gets 503 + Retry-After at once when the queue is full.
        """
        t0 = time.perf_counter()
        if wait:
            processed = await self.prepare_frames(route.model.predictor, route.overrides, frames, priority=STREAM)
        else:
            # Admission before decoding: an HTTP request enters the bounded pipeline (frames being prepared + queued
            # <= TACTILE_QUEUE_SIZE) or gets 503 at once, instead of waiting, unbounded, in front of the queue.
            batcher = route.model.batcher
            n = len(frames)
            preparing = self._preparing.get(batcher, 0)
            if batcher.depth + preparing + n > batcher.capacity:
                if self.metrics is not None:
                    self.metrics.queue_full.labels(route.model.label).inc()
                full = QueueFull(route.model.label, batcher.depth + preparing, batcher.capacity, n)
                raise unavailable(str(full), self.settings.retry_after_s, code="queue_full")
            self._preparing[batcher] = preparing + n
            try:
                processed = await self.prepare_frames(route.model.predictor, route.overrides, frames)
            finally:
                left = self._preparing.get(batcher, n) - n
                if left > 0:
                    self._preparing[batcher] = left
                else:
                    self._preparing.pop(batcher, None)
        return await self.infer_processed(route, processed, wait=wait, t0=t0, transport=transport)

    async def infer_processed(
        self, route: Route, processed: np.ndarray, *, wait: bool = False, t0: float | None = None, transport: str = "http"
    ) -> InferenceResult:
        t0 = time.perf_counter() if t0 is None else t0
        model = route.model
        try:
            values = await model.batcher.submit(processed, wait=wait)
        except QueueFull as e:
            raise unavailable(str(e), self.settings.retry_after_s, code="queue_full") from None
        except BatcherClosed:
            raise unavailable(
                f"model {model.label} was just replaced by a reload; retry", self.settings.retry_after_s, code="reloaded"
            ) from None
        if self.metrics is not None:
            self.metrics.frames.labels(model.label, transport).inc(len(processed))
        predictor = model.predictor
        t = len(predictor.target_names)
        values, distances = values[:, :t], values[:, t]  # Predictor.serve_processed: targets, then the distance
        reference, why = self._reference(route, predictor.params.size)
        trust = assess(predictor, processed, values, distances, reference, why)
        return InferenceResult(
            model=model.name,
            version=model.version,
            sensor=route.sensor,
            target_names=tuple(predictor.target_names),
            units=dict(predictor.units),
            values=values,
            predictions=predictor.to_dicts(values),
            latency_ms=(time.perf_counter() - t0) * 1000.0,
            trust=[x.to_dict() for x in trust],
        )

    def _reference(self, route: Route, size: int) -> tuple[np.ndarray | None, str | None]:
        text = route.reference_frame
        if not text:
            return None, None
        key = (text, size)
        hit = self._references.get(key)
        if hit is None:
            hit = decode_reference_frame(text, size)
            if len(self._references) >= 256:  # a handful of sensors; bounded anyway
                self._references.clear()
            self._references[key] = hit
        return hit
