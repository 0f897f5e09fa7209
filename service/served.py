"""One served model version and the whole path of a frame through it, for every transport.

``POST /v1/predict``, ``POST /v2/models/{name}/infer`` and ``WS /v1/stream`` all call :meth:`ServedVersion.infer`:

1. admission: the request reserves its queue slots in the version's batcher (HTTP: at once or :class:`QueueFull`;
   streams: wait for room), before any work is spent on it;
2. decoding (header checks first) and preprocessing, with the sensor's overrides, in the shared priority pool;
3. the dynamic batcher runs the model on the stack, stream frames ahead of HTTP frames;
4. the outputs become contact targets in units, each with its trust fields (tactile.trust).

Only the priority differs between transports. Failures are the domain errors of :mod:`service.domain` (and the
store's), mapped to HTTP and WebSocket answers in :mod:`service.errors` alone.
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service.batcher import Batcher
from service.domain import BadFrame, Priority
from service.metrics import Metrics
from service.workers import PriorityPool
from tactile.frames import FrameError, decode_frame
from tactile.preprocess import OverrideError
from tactile.trust import assess, decode_reference_frame


@dataclass(frozen=True)
class SensorBinding:
    """What a sensor adds to its model's path: its id, preprocessing overrides and no-contact reference frame."""

    id: str
    overrides: dict | None = None
    reference_frame: str | None = None  # base64 PNG, processed (tactile.trust's contact flag)


@dataclass(frozen=True)
class InferenceResult:
    model: str
    version: str
    sensor: str | None
    target_names: tuple[str, ...]
    units: dict[str, str]
    values: np.ndarray  # (N, T) float32, physical units
    # One {target: value} per frame, input order. Non-finite values stay floats here; the response models send them
    # as null, and the stream through json_safe.
    predictions: list[dict[str, float]]
    latency_ms: float
    trust: list[dict] = field(default_factory=list)  # one tactile.trust.FrameTrust dict per frame, input order


class FrameDecoder:
    """Frame bytes -> a model's processed input, off the event loop, in the shared priority pool."""

    def __init__(self, threads: int, *, max_side: int, max_bytes: int, max_pixels: int | None = None):
        self.max_side = max_side
        self.max_bytes = max_bytes
        self.max_pixels = max_pixels  # width x height, from the header: decoding costs time in proportion
        # Stream frames are decoded before HTTP frames waiting in the same pool (service/workers.py).
        self._pool = PriorityPool(threads, "preprocess")

    def close(self) -> None:
        self._pool.shutdown()

    def _prepare(self, predictor, overrides: dict | None, data: bytes) -> np.ndarray:
        image = decode_frame(data, max_side=self.max_side, max_bytes=self.max_bytes, max_pixels=self.max_pixels)
        return predictor.preprocess(image, overrides)

    async def prepare(
        self, predictor, overrides: dict | None, frames: list[bytes], priority: Priority = Priority.BATCH
    ) -> np.ndarray:
        """``(N, S, S)`` uint8 processed frames; :class:`BadFrame` naming the first bad one."""
        if not frames:
            raise BadFrame("no frames given", code="no_frames")
        jobs = [
            asyncio.wrap_future(self._pool.submit(priority, self._prepare, predictor, overrides, f)) for f in frames
        ]
        results = await asyncio.gather(*jobs, return_exceptions=True)
        for i, r in enumerate(results):
            if isinstance(r, (FrameError, OverrideError)):
                raise BadFrame(str(r), i if len(frames) > 1 else None) from None
            if isinstance(r, BaseException):
                raise r
        return np.stack(results)


@dataclass(eq=False)
class ServedVersion:
    """A loaded, warmed model version with its batcher: the one object a frame's path goes through."""

    name: str
    version: str
    predictor: Any  # tactile.predictor.Predictor
    batcher: Batcher
    decoder: FrameDecoder
    manifest: dict
    loaded_at: float
    load_seconds: float
    metrics: Metrics | None = None
    # Decoded sensor reference frames, by base64 text: a sensor's is decoded once per version.
    _references: dict[str, tuple[np.ndarray | None, str | None]] = field(default_factory=dict, repr=False)

    @property
    def key(self) -> tuple[str, str]:
        return (self.name, self.version)

    @property
    def label(self) -> str:
        return f"{self.name}:{self.version}"

    async def infer(
        self, frames: list[bytes], priority: Priority, sensor: SensorBinding | None = None
    ) -> InferenceResult:
        """Frames (PNG/JPEG bytes) -> contact targets in units, in input order.

        Raises :class:`~service.domain.QueueFull`, :class:`~service.domain.Reloaded` or
        :class:`~service.domain.BadFrame`.
        """
        t0 = time.perf_counter()
        if not frames:
            raise BadFrame("no frames given", code="no_frames")
        overrides = sensor.overrides if sensor is not None else None
        async with self.batcher.reserve(len(frames), priority) as slots:
            processed = await self.decoder.prepare(self.predictor, overrides, frames, priority)
            outputs = await slots.run(processed)
        if self.metrics is not None:
            self.metrics.frames.labels(self.label, priority.label).inc(len(processed))
        predictor = self.predictor
        t = len(predictor.target_names)
        values, distances = outputs[:, :t], outputs[:, t]  # Predictor.serve_processed: targets, then the distance
        reference, why = self._reference(sensor)
        trust = assess(predictor, processed, values, distances, reference, why)
        return InferenceResult(
            model=self.name,
            version=self.version,
            sensor=sensor.id if sensor is not None else None,
            target_names=tuple(predictor.target_names),
            units=dict(predictor.units),
            values=values,
            predictions=predictor.to_dicts(values),
            latency_ms=(time.perf_counter() - t0) * 1000.0,
            trust=[x.to_dict() for x in trust],
        )

    def _reference(self, sensor: SensorBinding | None) -> tuple[np.ndarray | None, str | None]:
        text = sensor.reference_frame if sensor is not None else None
        if not text:
            return None, None
        hit = self._references.get(text)
        if hit is None:
            hit = decode_reference_frame(text, self.predictor.params.size)
            if len(self._references) >= 256:  # a handful of sensors per version; bounded anyway
                self._references.clear()
            self._references[text] = hit
        return hit

    async def close(self) -> None:
        await self.batcher.close()


def finite_or_none(v):
    """JSON has no NaN or infinity: a non-finite value is sent as null, on every transport."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def json_safe(obj):
    """``obj`` with every non-finite float replaced by None (dicts, lists and tuples followed)."""
    if isinstance(obj, float):
        return finite_or_none(obj)
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.floating):
        return finite_or_none(float(obj))
    return obj
