"""The dynamic batcher on its own: batches fill up to the limit, every caller gets its own frame's answer, the
queue is bounded (all or nothing for HTTP), a model error reaches its callers only, and closing answers or refuses
every frame (none is left hanging)."""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import pytest

from service.batcher import Batcher
from service.domain import Priority, QueueFull, Reloaded


def _images(values):
    return np.stack([np.full((4, 4), v, np.uint8) for v in values])


class Model:
    """Answers each image with (its value, batch size) and can be held inside a call."""

    def __init__(self):
        self.batches: list[int] = []
        self.gate = threading.Event()
        self.gate.set()
        self.fail_on: int | None = None

    def __call__(self, images):
        self.gate.wait(10)
        if self.fail_on is not None and self.fail_on in images[:, 0, 0]:
            raise RuntimeError("model blew up")
        self.batches.append(len(images))
        return np.stack([[float(img[0, 0]), float(len(images))] for img in images]).astype(np.float32)


class TimedModel(Model):
    """A model whose call takes a fixed time per frame."""

    def __init__(self, seconds_per_frame: float):
        super().__init__()
        self.seconds_per_frame = seconds_per_frame

    def __call__(self, images):
        time.sleep(self.seconds_per_frame * len(images))
        return super().__call__(images)


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 20))


def test_batches_fill_and_answers_go_to_their_callers():
    async def main():
        model = Model()
        b = Batcher("m:1", model, max_batch_size=4, max_wait_s=0.05, queue_size=64)
        b.start()
        results = await asyncio.gather(*(b.submit(_images([v])) for v in range(10)))
        await b.close()
        return model, results

    model, results = run(main())
    assert [int(r[0, 0]) for r in results] == list(range(10))
    assert max(model.batches) == 4 and sum(model.batches) == 10
    assert len(model.batches) <= 4  # batched, not one call per frame


def test_queue_full_is_all_or_nothing_and_streams_wait():
    async def main():
        model = Model()
        b = Batcher("m:1", model, max_batch_size=1, max_wait_s=0.0, queue_size=3)
        b.start()
        model.gate.clear()
        first = asyncio.create_task(b.submit(_images([1])))
        await asyncio.sleep(0.05)  # taken by the batcher, held inside the model
        queued = asyncio.create_task(b.submit(_images([2, 3])))
        await asyncio.sleep(0.01)
        with pytest.raises(QueueFull):
            await b.submit(_images([4, 5]))  # 2 + 2 > 3: refused whole
        assert b.depth == 2
        waiting = asyncio.create_task(b.submit(_images([6, 7]), Priority.STREAM))  # a stream waits for room instead
        await asyncio.sleep(0.01)
        model.gate.set()
        out = await asyncio.gather(first, queued, waiting)
        await b.close()
        return out

    first, queued, waiting = run(main())
    assert [int(x) for x in queued[:, 0]] == [2, 3] and [int(x) for x in waiting[:, 0]] == [6, 7]


def test_model_error_reaches_its_callers_and_the_batcher_lives_on():
    async def main():
        model = Model()
        model.fail_on = 13
        b = Batcher("m:1", model, max_batch_size=8, max_wait_s=0.0, queue_size=16)
        b.start()
        with pytest.raises(RuntimeError, match="blew up"):
            await b.submit(_images([13]))
        ok = await b.submit(_images([5]))
        await b.close()
        return ok

    assert int(run(main())[0, 0]) == 5


def test_close_answers_queued_frames_and_refuses_the_rest():
    async def main():
        model = Model()
        b = Batcher("m:1", model, max_batch_size=1, max_wait_s=0.0, queue_size=2)
        b.start()
        model.gate.clear()
        held = asyncio.create_task(b.submit(_images([1])))
        await asyncio.sleep(0.05)  # inside the held model call
        queued = asyncio.create_task(b.submit(_images([2, 3])))  # fills the queue
        await asyncio.sleep(0.01)
        behind = asyncio.create_task(b.submit(_images([4, 5]), Priority.STREAM))  # a stream waiting for room
        await asyncio.sleep(0.01)
        closing = asyncio.create_task(b.close())  # while frames 4 and 5 wait for room
        await asyncio.sleep(0.01)
        model.gate.set()
        await closing
        with pytest.raises(Reloaded):
            await b.submit(_images([9]))
        return await asyncio.gather(held, queued, behind, return_exceptions=True), model

    (held, queued, behind), model = run(main())
    assert int(held[0, 0]) == 1 and [int(x) for x in queued[:, 0]] == [2, 3]
    # Frames still waiting for room when the close began: their caller is told, not left waiting forever.
    assert isinstance(behind, Reloaded)
    assert sum(model.batches) == 3  # the queued frames 1-3 ran, 4 and 5 did not


def test_stream_frames_go_before_queued_http_frames_in_batches_of_their_own():
    async def main():
        model = Model()
        b = Batcher("m:1", model, max_batch_size=4, max_wait_s=0.0, queue_size=64)
        b.start()
        model.gate.clear()
        held = asyncio.create_task(b.submit(_images([0])))
        await asyncio.sleep(0.05)  # the model is busy with frame 0
        lab = asyncio.create_task(b.submit(_images(list(range(10, 22)))))  # a 12-frame HTTP batch queues first
        await asyncio.sleep(0.01)
        hand = [asyncio.create_task(b.submit(_images([v]), Priority.STREAM)) for v in (1, 2)]  # then two stream frames
        await asyncio.sleep(0.01)
        order = []
        model.gate.set()
        for coro in asyncio.as_completed([lab, *hand]):
            out = await coro
            order.append(int(out[0, 0]))
        await held
        await b.close()
        return order, model.batches

    order, batches = run(main())
    # The two stream frames ran first, on their own (HTTP frames in their batch would only delay them); the HTTP
    # request's 12 frames then filled the following batches.
    assert batches == [1, 2, 4, 4, 4], batches
    assert order[-1] == 10 and sorted(order[:2]) == [1, 2], order


def test_while_streams_are_active_http_batches_are_cut_to_the_stream_budget():
    async def main():
        model = TimedModel(0.004)  # 4 ms a frame
        b = Batcher("m:1", model, max_batch_size=8, max_wait_s=0.0, queue_size=64, stream_budget_s=0.010)
        b.start()
        await b.submit(_images([1]), Priority.STREAM)  # a fingertip streams: the model's time per frame is now known
        await b.submit(_images(list(range(10, 18))))  # an 8-frame HTTP request: cut to 10 ms / 4 ms = 2 frames a call
        cut = list(model.batches)
        b._last_stream_frame = time.monotonic() - 5  # no stream frame for a while: whole batches again
        await b.submit(_images(list(range(20, 28))))
        await b.close()
        return cut, model.batches[len(cut) :]

    cut, whole = run(main())
    # A frame takes at least 4 ms, so no cut call holds more than 2 (a stall on a busy machine only lowers it).
    assert cut[0] == 1 and sum(cut[1:]) == 8 and max(cut[1:]) <= 2, cut
    assert whole == [8], whole


def test_streams_that_keep_the_model_busy_do_not_starve_an_admitted_http_request():
    async def main():
        model = TimedModel(0.002)
        b = Batcher("m:1", model, max_batch_size=8, max_wait_s=0.0, queue_size=64, stream_budget_s=0.004)
        b.start()
        stop = asyncio.Event()
        answered = [0]

        async def fingertip(v):  # always a frame waiting: on its own enough to keep the model busy
            while not stop.is_set():
                await b.submit(_images([v]), Priority.STREAM)
                answered[0] += 1

        tips = [asyncio.create_task(fingertip(v)) for v in range(1, 7) for _ in range(2)]  # two in flight each
        await asyncio.sleep(0.05)
        t0 = time.perf_counter()
        out = await asyncio.wait_for(b.submit(_images(list(range(10, 26)))), 5)  # a 16-frame HTTP request
        http_s = time.perf_counter() - t0
        before = answered[0]
        await asyncio.sleep(0.05)
        stop.set()
        await asyncio.gather(*tips)
        await b.close()
        return out, http_s, before, answered[0]

    out, http_s, before, after = run(main())
    assert [int(v) for v in out[:, 0]] == list(range(10, 26))
    # 16 frames at 2 ms, in cut batches alternating with the fingertips' own: well under a second, not "never".
    assert http_s < 1.0, http_s
    assert after > before > 0  # and the fingertips kept being answered throughout
