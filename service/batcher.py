"""Dynamic batching: one batcher per loaded model version, shared by HTTP and WebSocket traffic.

Frames (already preprocessed) wait in a bounded queue. The batcher takes the first waiting frame, gathers more
until it has ``max_batch_size`` or ``max_wait`` has passed, and runs the model once on the stack in the model's own
worker thread (torch releases the GIL, so the event loop keeps serving). While the model runs, new frames queue up
and form the next batch, so under load batches fill by themselves and the wait costs nothing.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from service.logs import get_logger
from service.metrics import Metrics

log = get_logger("batcher")


class QueueFull(Exception):
    """The model's queue has no room for the request; the client should retry later (HTTP 503 + Retry-After)."""

    def __init__(self, model: str, depth: int, capacity: int, wanted: int):
        super().__init__(
            f"model {model} is overloaded: {depth} of {capacity} queue slots in use, the request needs {wanted}; retry later"
        )


class BatcherClosed(Exception):
    """The model version was unloaded (replaced by a reload) before the frames were queued."""


_STOP = object()


class Batcher:
    def __init__(
        self,
        label: str,
        predict: Callable[[np.ndarray], np.ndarray],
        *,
        max_batch_size: int,
        max_wait_s: float,
        queue_size: int,
        metrics: Metrics | None = None,
    ):
        self.label = label  # "name:version", the metrics label
        self._predict = predict
        self.max_batch_size = max_batch_size
        self.max_wait_s = max_wait_s
        self.capacity = queue_size
        self._metrics = metrics
        self._queue: asyncio.Queue | None = None
        self._task: asyncio.Task | None = None
        self._closed = False
        # One thread per model: batches of one model run one after another, different models run side by side.
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"model-{label}")

    @property
    def depth(self) -> int:
        return self._queue.qsize() if self._queue is not None else 0

    def start(self) -> None:
        self._queue = asyncio.Queue(maxsize=self.capacity)
        self._task = asyncio.get_running_loop().create_task(self._run(), name=f"batcher-{self.label}")

    async def submit(self, images: np.ndarray, *, wait: bool = False) -> np.ndarray:
        """Queue ``(N, S, S)`` uint8 images; return the model's ``(N, T)`` outputs in the same order.

        ``wait=False`` (HTTP): all or nothing, :class:`QueueFull` at once when the queue cannot take all N.
        ``wait=True`` (streams): wait for room; the stream's own drop-oldest buffer bounds what piles up behind.
        """
        if self._closed or self._queue is None:
            raise BatcherClosed(self.label)
        n = len(images)
        loop = asyncio.get_running_loop()
        futures = [loop.create_future() for _ in range(n)]
        q = self._queue
        if not wait:
            # No await between the check and the puts, so the check holds.
            if q.qsize() + n > q.maxsize:
                if self._metrics:
                    self._metrics.queue_full.labels(self.label).inc()
                raise QueueFull(self.label, q.qsize(), q.maxsize, n)
            for img, fut in zip(images, futures):
                q.put_nowait((img, fut))
        else:
            for img, fut in zip(images, futures):
                await q.put((img, fut))
        self._observe_depth()
        try:
            results = await asyncio.gather(*futures)
        except asyncio.CancelledError:
            for f in futures:
                f.cancel()  # the batcher skips frames nobody waits for
            raise
        return np.stack(results) if results else np.zeros((0, 0), np.float32)

    def _observe_depth(self) -> None:
        if self._metrics:
            self._metrics.queue_depth.labels(self.label).set(self.depth)

    async def _collect(self) -> list | None:
        q = self._queue
        first = await q.get()
        if first is _STOP:
            return None
        batch = [first]
        deadline = time.perf_counter() + self.max_wait_s
        while len(batch) < self.max_batch_size:
            try:
                item = q.get_nowait()
            except asyncio.QueueEmpty:
                remaining = deadline - time.perf_counter()
                if remaining <= 0:
                    break
                try:
                    async with asyncio.timeout(remaining):
                        item = await q.get()
                except TimeoutError:
                    break
            if item is _STOP:
                q.put_nowait(_STOP)  # finish this batch, stop after it
                break
            batch.append(item)
        return batch

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            batch = await self._collect()
            self._observe_depth()
            if batch is None:
                return
            live = [(img, fut) for img, fut in batch if not fut.done()]
            if not live:
                continue
            images = np.stack([img for img, _ in live])
            try:
                out = await loop.run_in_executor(self._executor, self._predict, images)
            except Exception as e:  # the model failed: every waiting request hears it, the batcher lives on
                log.exception("model call failed", extra={"model": self.label, "batch": len(live)})
                for _, fut in live:
                    if not fut.done():
                        fut.set_exception(e)
                continue
            if self._metrics:
                self._metrics.batch_size.labels(self.label).observe(len(live))
            for i, (_, fut) in enumerate(live):
                if not fut.done():
                    fut.set_result(out[i])

    async def close(self) -> None:
        """Stop taking frames, answer the ones already queued, then stop."""
        if self._closed:
            return
        self._closed = True
        if self._queue is not None and self._task is not None:
            await self._queue.put(_STOP)
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            # Frames a waiting stream queued behind the stop marker: tell their callers, never leave them hanging.
            while not self._queue.empty():
                item = self._queue.get_nowait()
                if item is not _STOP and not item[1].done():
                    item[1].set_exception(BatcherClosed(self.label))
        self._executor.shutdown(wait=False)
        if self._metrics:
            try:
                self._metrics.queue_depth.remove(self.label)
            except KeyError:
                pass
