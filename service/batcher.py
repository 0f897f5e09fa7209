"""Dynamic batching: one batcher per loaded model version, shared by HTTP and WebSocket traffic.

Frames (already preprocessed) wait in a bounded queue. The batcher takes the first waiting frame, gathers more
until it has ``max_batch_size`` or ``max_wait`` has passed, and runs the model once on the stack in the model's own
worker thread (torch releases the GIL, so the event loop keeps serving). While the model runs, new frames queue up
and form the next batch, so under load batches fill by themselves and the wait costs nothing. Stream frames are
taken before HTTP frames, so a lab's batch job does not hold up a hand's control loop.

Admission is one check, here: a request :meth:`Batcher.reserve` s its queue slots *before* its frames are decoded
(decoding a 64-frame request takes longer than the model's call), so frames being decoded and frames queued share
one bound, ``queue_size``, and a request the queue cannot take is refused before any work is spent on it.
"""

from __future__ import annotations

import asyncio
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from service.domain import Priority, QueueFull, Reloaded
from service.logs import get_logger
from service.metrics import Metrics

log = get_logger("batcher")


# While both lines wait, stream-only batches in a row before HTTP frames get one (HTTP gets every 4th batch).
STREAM_TURNS = 3


class Batcher:
    def __init__(
        self,
        label: str,
        predict: Callable[[np.ndarray], np.ndarray],
        *,
        max_batch_size: int,
        max_wait_s: float,
        queue_size: int,
        stream_budget_s: float = 0.0,
        metrics: Metrics | None = None,
    ):
        self.label = label  # "name:version", the metrics label
        self._predict = predict
        self.max_batch_size = max_batch_size
        self.max_wait_s = max_wait_s
        self.capacity = queue_size
        # While streams are active, an HTTP batch is cut to what the model runs in this time, so a fingertip frame
        # arriving during it waits at most about this long for the model (0: no cut).
        self.stream_budget_s = stream_budget_s
        self._seconds_per_frame: float | None = None  # running estimate from the model's last calls
        self._last_stream_frame = -1e9  # monotonic time a stream frame was last queued
        self._stream_turns = 0  # stream-only batches in a row
        self._metrics = metrics
        # Two lines, one capacity: stream frames (a control loop waits on each) go before HTTP batch frames (a lab
        # waits on the whole batch); see _collect for the turns.
        self._lines: dict[Priority, deque] = {p: deque() for p in Priority}
        self._changed: asyncio.Condition | None = None  # frames queued, or room freed, or closing
        self._task: asyncio.Task | None = None
        self._closed = False
        self._reserved = 0  # slots of requests whose frames are being decoded (see reserve)
        # One thread per model: batches of one model run one after another, different models run side by side.
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"model-{label}")

    @property
    def depth(self) -> int:
        """Frames queued for the model."""
        return sum(len(line) for line in self._lines.values())

    @property
    def in_use(self) -> int:
        """Queue slots taken: frames queued plus frames reserved and still being decoded."""
        return self.depth + self._reserved

    @property
    def closed(self) -> bool:
        return self._closed

    def start(self) -> None:
        self._changed = asyncio.Condition()
        self._task = asyncio.get_running_loop().create_task(self._run(), name=f"batcher-{self.label}")

    async def _notify(self) -> None:
        async with self._changed:
            self._changed.notify_all()

    async def on_model_thread(self, fn, *args):
        """Run ``fn(*args)`` on this version's model thread, between model calls (changing an adapter bank there
        cannot race a forward pass)."""
        return await asyncio.get_running_loop().run_in_executor(self._executor, fn, *args)

    def reserve(self, n: int, priority: Priority) -> Reservation:
        """``async with batcher.reserve(n, priority) as slots: ... await slots.run(images)``.

        ``Priority.BATCH`` (HTTP): all or nothing, :class:`QueueFull` at once when the queue cannot take all N.
        ``Priority.STREAM``: wait for room, then go ahead of HTTP frames; the stream's own drop-oldest buffer bounds
        what piles up behind. :class:`Reloaded` once the batcher is closing. Slots not used are given back on exit.
        """
        return Reservation(self, n, priority)

    async def submit(self, images: np.ndarray, priority: Priority = Priority.BATCH) -> np.ndarray:
        """Reserve and run in one step, for images already preprocessed: the model's ``(N, T)`` outputs, in order."""
        async with self.reserve(len(images), priority) as slots:
            return await slots.run(images)

    async def _take_slots(self, n: int, priority: Priority) -> None:
        if self._closed or self._changed is None:
            raise Reloaded(self.label)
        if priority is Priority.BATCH or n > self.capacity:
            # No await between the check and the count, so the check holds.
            if self.in_use + n > self.capacity:
                if self._metrics:
                    self._metrics.queue_full.labels(self.label).inc()
                raise QueueFull(self.label, self.in_use, self.capacity, n)
        else:
            async with self._changed:
                await self._changed.wait_for(lambda: self._closed or self.in_use + n <= self.capacity)
            if self._closed:
                raise Reloaded(self.label)
        self._reserved += n

    async def _give_back(self, n: int) -> None:
        self._reserved -= n
        await self._notify()  # room freed for waiting streams

    async def _queue(self, images: np.ndarray, priority: Priority, adapter: str | None = None) -> np.ndarray:
        """Frames whose slots are reserved -> the line of their priority; their outputs once the model ran.
        ``adapter``: the calibration adapter these frames are answered with (batches may mix adapters)."""
        if self._closed:
            raise Reloaded(self.label)
        loop = asyncio.get_running_loop()
        futures = [loop.create_future() for _ in range(len(images))]
        self._lines[priority].extend((img, adapter, fut) for img, fut in zip(images, futures))
        if priority is Priority.STREAM:
            self._last_stream_frame = time.monotonic()
        await self._notify()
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

    def _take(self, batch: list, stream_only: bool, limit: int) -> None:
        """Stream frames only, or (an HTTP turn) HTTP frames first and stream frames in what room is left."""
        first, then = (
            (self._lines[Priority.STREAM], None)
            if stream_only
            else (self._lines[Priority.BATCH], self._lines[Priority.STREAM])
        )
        while len(batch) < limit and (first or then):
            batch.append((first or then).popleft())

    def _batch_limit(self, stream_only: bool) -> int:
        streaming = time.monotonic() - self._last_stream_frame < 1.0
        if stream_only or not streaming or not self.stream_budget_s or self._seconds_per_frame is None:
            return self.max_batch_size
        return max(1, min(self.max_batch_size, int(self.stream_budget_s / self._seconds_per_frame)))

    def _observe_call(self, frames: int, seconds: float) -> None:
        per_frame = seconds / frames
        old = self._seconds_per_frame
        self._seconds_per_frame = per_frame if old is None else 0.8 * old + 0.2 * per_frame

    async def _collect(self) -> list | None:
        """The next batch (stream frames first, see below); None once closed and empty."""
        async with self._changed:
            await self._changed.wait_for(lambda: self.depth > 0 or self._closed)
        if self.depth == 0:
            return None
        # Stream frames get batches of their own (a model call's time grows with its batch, so HTTP frames in it
        # would delay the fingertips' answers). When both wait, HTTP gets every (STREAM_TURNS + 1)-th batch (cut to
        # the stream budget): streams that alone could keep the model busy cannot starve HTTP requests already
        # admitted to the queue, and a stream frame waits at most one such HTTP batch.
        stream_only = bool(self._lines[Priority.STREAM]) and not (
            self._lines[Priority.BATCH] and self._stream_turns >= STREAM_TURNS
        )
        self._stream_turns = self._stream_turns + 1 if stream_only else 0
        limit = self._batch_limit(stream_only)
        batch: list = []
        self._take(batch, stream_only, limit)
        deadline = time.perf_counter() + self.max_wait_s
        while len(batch) < limit and not self._closed:
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                break
            try:
                async with self._changed:
                    async with asyncio.timeout(remaining):
                        await self._changed.wait_for(
                            lambda: (
                                self._lines[Priority.STREAM]
                                or (self._lines[Priority.BATCH] and not stream_only)
                                or self._closed
                            )
                        )
                        # (on an HTTP turn, stream frames arriving in the wait join the batch)
            except TimeoutError:
                break
            self._take(batch, stream_only, limit)
        await self._notify()  # room freed for waiting streams
        return batch

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            batch = await self._collect()
            self._observe_depth()
            if batch is None:
                return
            live = [(img, ad, fut) for img, ad, fut in batch if not fut.done()]
            if not live:
                continue
            images = np.stack([img for img, _, _ in live])
            adapters = [ad for _, ad, _ in live]
            args = (images, adapters) if any(a is not None for a in adapters) else (images,)
            t0 = time.perf_counter()
            try:
                out = await loop.run_in_executor(self._executor, self._predict, *args)
            except Exception as e:  # the model failed: every waiting request hears it, the batcher lives on
                log.exception("model call failed", extra={"model": self.label, "batch": len(live)})
                for _, _, fut in live:
                    if not fut.done():
                        fut.set_exception(e)
                continue
            self._observe_call(len(live), time.perf_counter() - t0)
            if self._metrics:
                self._metrics.batch_size.labels(self.label).observe(len(live))
            for i, (_, _, fut) in enumerate(live):
                if not fut.done():
                    fut.set_result(out[i])

    async def close(self) -> None:
        """Stop taking frames, answer the ones already queued, then stop. Streams still waiting for room, and
        requests whose frames were still being decoded, are told (:class:`Reloaded`), never left waiting."""
        if self._closed:
            return
        self._closed = True
        if self._changed is not None and self._task is not None:
            await self._notify()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
        self._executor.shutdown(wait=False)
        if self._metrics:
            try:
                self._metrics.queue_depth.remove(self.label)
            except KeyError:
                pass


class Reservation:
    """Queue slots held for one request's frames while they are decoded; see :meth:`Batcher.reserve`."""

    def __init__(self, batcher: Batcher, n: int, priority: Priority):
        self.batcher = batcher
        self.n = n
        self.priority = priority
        self._held = 0

    async def __aenter__(self) -> Reservation:
        await self.batcher._take_slots(self.n, self.priority)
        self._held = self.n
        return self

    async def run(self, images: np.ndarray, adapter: str | None = None) -> np.ndarray:
        """Queue the decoded frames in the reserved slots (the queue's count moves from reserved to queued)."""
        if len(images) != self._held:
            raise ValueError(f"{len(images)} frames for {self._held} reserved slots")
        self.batcher._reserved -= self._held
        self._held = 0
        return await self.batcher._queue(images, self.priority, adapter)

    async def __aexit__(self, *exc) -> None:
        if self._held:
            held, self._held = self._held, 0
            await self.batcher._give_back(held)
