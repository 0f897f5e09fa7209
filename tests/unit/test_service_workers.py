"""The decode pool runs waiting stream jobs before waiting batch jobs, first come first served within each."""

from __future__ import annotations

import threading

import pytest

from service.domain import Priority
from service.workers import PriorityPool

STREAM, BATCH = Priority.STREAM, Priority.BATCH


def test_waiting_stream_jobs_run_before_waiting_batch_jobs_in_arrival_order():
    pool = PriorityPool(1, "t")
    gate = threading.Event()
    ran: list[str] = []
    try:
        started = threading.Event()
        busy = pool.submit(BATCH, lambda: (started.set(), gate.wait(10)))  # holds the only thread
        assert started.wait(10)
        jobs = [pool.submit(BATCH, ran.append, f"b{i}") for i in range(3)]
        jobs += [pool.submit(STREAM, ran.append, f"s{i}") for i in range(2)]
        gate.set()
        for j in [busy, *jobs]:
            j.result(10)
        assert ran == ["s0", "s1", "b0", "b1", "b2"]
    finally:
        pool.shutdown()


def test_errors_reach_the_caller_and_shutdown_cancels_what_waits():
    pool = PriorityPool(1, "t")
    gate = threading.Event()

    def boom():
        raise ValueError("bad frame")

    with pytest.raises(ValueError, match="bad frame"):
        pool.submit(STREAM, boom).result(10)
    started = threading.Event()

    def hold():
        started.set()
        return gate.wait(10)

    busy = pool.submit(BATCH, hold)
    assert started.wait(10)
    waiting = pool.submit(BATCH, lambda: "never")
    pool.shutdown()
    gate.set()
    assert busy.result(10) is True
    assert waiting.cancelled()
    with pytest.raises(RuntimeError):
        pool.submit(BATCH, lambda: None)
    with pytest.raises(ValueError):
        PriorityPool(0, "t")
