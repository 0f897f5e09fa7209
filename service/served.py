"""One served model version and the whole path of a frame through it, for every transport.

``POST /v1/predict``, ``POST /v2/models/{name}/infer`` and ``WS /v1/stream`` all call :meth:`ServedVersion.infer`:

1. admission: the request reserves its queue slots in the version's batcher (HTTP: at once or :class:`QueueFull`;
   streams: wait for room), before any work is spent on it;
2. decoding (header checks first) and preprocessing, with the sensor's overrides, in the shared priority pool;
3. the dynamic batcher runs the model on the stack, stream frames ahead of HTTP frames;
4. the outputs become contact targets in units, each with its trust fields (tactile.trust).
5. while anyone watches the live view (service/watch.py), the answer is mirrored to it; never waited on.

Only the priority differs between transports. Failures are the domain errors of :mod:`service.domain` (and the
store's), mapped to HTTP and WebSocket answers in :mod:`service.errors` alone.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import OrderedDict
from collections.abc import Callable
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


@dataclass
class AdapterInfo:
    """A calibration adapter resident in a served version's bank."""

    key: tuple[str, str]  # its own store version (e.g. cal-franka_tactip_1:2)
    nbytes: int
    loaded_at: float
    load_seconds: float
    inflight: int = 0  # frames of it on their way through the model: never evicted while > 0


@dataclass(eq=False)
class ServedVersion:
    """A loaded, warmed model version with its batcher: the one object a frame's path goes through.

    Calibrated sensors on this version are adapters in its bank (tactile.adapter_bank), not models of their own: a
    batch mixes frames of any of them and of the version itself. Adapters load on first use or when the serving
    table sees them bound, and the least recently used unused ones are evicted beyond ``adapter_budget_bytes``.
    """

    name: str
    version: str
    predictor: Any  # tactile.predictor.Predictor
    batcher: Batcher
    decoder: FrameDecoder
    manifest: dict
    loaded_at: float
    load_seconds: float
    metrics: Metrics | None = None
    # (name, version) of an adapter -> (config, tensors), verified against this version's weights (blocking; run in
    # ``loader``). None: this version serves no adapters.
    adapter_loader: Callable[[tuple[str, str]], tuple[dict, dict]] | None = None
    loader: Any = None  # the executor adapter reads run in (the serving table's low-priority loader)
    adapter_budget_bytes: int = 0  # 0: no limit
    watch: Any = None  # service.watch.WatchHub: answers are mirrored to live viewers while there are any
    # Decoded sensor reference frames, by base64 text: a sensor's is decoded once per version.
    _references: dict[str, tuple[np.ndarray | None, str | None]] = field(default_factory=dict, repr=False)
    _adapters: OrderedDict = field(default_factory=OrderedDict, repr=False)  # label -> AdapterInfo, LRU first
    _adapter_lock: asyncio.Lock | None = field(default=None, repr=False)

    @property
    def key(self) -> tuple[str, str]:
        return (self.name, self.version)

    @property
    def label(self) -> str:
        return f"{self.name}:{self.version}"

    async def infer(
        self,
        frames: list[bytes],
        priority: Priority,
        sensor: SensorBinding | None = None,
        adapter: tuple[str, str] | None = None,
    ) -> InferenceResult:
        """Frames (PNG/JPEG bytes) -> contact targets in units, in input order; ``adapter``: the calibration adapter
        (a store version on this one) they are answered with.

        Raises :class:`~service.domain.QueueFull`, :class:`~service.domain.Reloaded` or
        :class:`~service.domain.BadFrame`.
        """
        t0 = time.perf_counter()
        if not frames:
            raise BadFrame("no frames given", code="no_frames")
        overrides = sensor.overrides if sensor is not None else None
        name, version = adapter if adapter is not None else self.key
        label = await self.ensure_adapter(adapter) if adapter is not None else None
        info = self._adapters.get(label) if label is not None else None
        if info is not None:
            info.inflight += len(frames)
        try:
            async with self.batcher.reserve(len(frames), priority) as slots:
                processed = await self.decoder.prepare(self.predictor, overrides, frames, priority)
                outputs = await slots.run(processed, label)
        finally:
            if info is not None:
                info.inflight -= len(frames)
        if self.metrics is not None:
            self.metrics.frames.labels(f"{name}:{version}", priority.label).inc(len(processed))
        predictor = self.predictor
        t = len(predictor.target_names)
        values, distances = outputs[:, :t], outputs[:, t]  # Predictor.serve_processed: targets, then the distance
        reference, why = self._reference(sensor)
        trust = assess(predictor, processed, values, distances, reference, why)
        result = InferenceResult(
            model=name,
            version=version,
            sensor=sensor.id if sensor is not None else None,
            target_names=tuple(predictor.target_names),
            units=dict(predictor.units),
            values=values,
            predictions=predictor.to_dicts(values),
            latency_ms=(time.perf_counter() - t0) * 1000.0,
            trust=[x.to_dict() for x in trust],
        )
        watch = self.watch
        if watch is not None and watch.viewers:  # nobody watching: this test is all a frame costs
            watch.publish(result, processed, priority)
        return result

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

    # -- adapters ------------------------------------------------------------------------------------------

    def adapters(self) -> dict[str, AdapterInfo]:
        return dict(self._adapters)

    async def ensure_adapter(self, key: tuple[str, str]) -> str:
        """Make adapter ``key`` resident (a hit, or a verified load from the store) and most recently used."""
        label = f"{key[0]}:{key[1]}"
        if label in self._adapters:
            self._adapters.move_to_end(label)
            self._count("adapter_hits")
            return label
        if self.adapter_loader is None:
            raise RuntimeError(f"{self.label} serves no adapters")
        if self._adapter_lock is None:
            self._adapter_lock = asyncio.Lock()
        async with self._adapter_lock:
            if label in self._adapters:  # loaded while this one waited
                self._adapters.move_to_end(label)
                self._count("adapter_hits")
                return label
            self._count("adapter_misses")
            t0 = time.perf_counter()
            loop = asyncio.get_running_loop()
            config, tensors = await loop.run_in_executor(self.loader, self.adapter_loader, key)
            bank = await self.batcher.on_model_thread(self._add_to_bank, label, config, tensors)
            seconds = time.perf_counter() - t0
            self._adapters[label] = AdapterInfo(key, bank.nbytes(label), time.time(), seconds)
            if self.metrics is not None:
                self.metrics.adapter_loads.labels(self.label).inc()
                self.metrics.adapter_load_seconds.labels(self.label).observe(seconds)
            await self._evict(keep=label)
            self._observe_adapters()
        return label

    def _add_to_bank(self, label: str, config: dict, tensors: dict):
        bank = self.predictor.ensure_bank()
        bank.add(label, config, tensors)
        return bank

    async def _evict(self, keep: str | None = None) -> None:
        """Least recently used adapters with no frames in flight go while the bank is over its budget."""
        budget = self.adapter_budget_bytes
        while budget and sum(a.nbytes for a in self._adapters.values()) > budget:
            victim = next((k for k, a in self._adapters.items() if k != keep and a.inflight == 0), None)
            if victim is None:
                return  # everything left is in use (or is the one just loaded): over budget until it is not
            await self.drop_adapter(victim)
            self._count("adapter_evictions")

    async def drop_adapter(self, label: str) -> None:
        if self._adapters.pop(label, None) is not None and self.predictor.bank is not None:
            await self.batcher.on_model_thread(self.predictor.bank.remove, label)
        self._observe_adapters()

    def _count(self, name: str) -> None:
        if self.metrics is not None:
            getattr(self.metrics, name).labels(self.label).inc()

    def _observe_adapters(self) -> None:
        if self.metrics is not None:
            self.metrics.adapters.labels(self.label).set(len(self._adapters))

    async def close(self) -> None:
        await self.batcher.close()
        if self.metrics is not None:
            try:
                self.metrics.adapters.remove(self.label)
            except KeyError:
                pass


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
