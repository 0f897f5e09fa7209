"""Worker threads: a pool whose waiting jobs run in priority order, and background threads at a lower OS priority.

Frame decoding runs in a pool shared by every transport. With a plain FIFO pool, one 64-frame HTTP request puts 64
jobs in front of the next fingertip frame, and a lab's batches hold up a hand's control loop. Here stream frames
(``Priority.STREAM``) are taken before HTTP frames (``Priority.BATCH``); within one priority, jobs run in the order
they came.
"""

from __future__ import annotations

import itertools
import os
import queue
import sys
import threading
from concurrent.futures import Future, ThreadPoolExecutor

from service.domain import Priority

_STOP = (float("inf"), 0, None, (), None)


class PriorityPool:
    def __init__(self, threads: int, name: str):
        if threads < 1:
            raise ValueError("a pool needs at least one thread")
        self._jobs: queue.PriorityQueue = queue.PriorityQueue()
        self._order = itertools.count()  # ties in priority run first come, first served
        self._closed = False
        self._lock = threading.Lock()
        self._threads = [threading.Thread(target=self._work, name=f"{name}_{i}", daemon=True) for i in range(threads)]
        for t in self._threads:
            t.start()

    def submit(self, priority: Priority, fn, *args) -> Future:
        future: Future = Future()
        with self._lock:
            if self._closed:
                raise RuntimeError("the pool is shut down")
            self._jobs.put((priority, next(self._order), fn, args, future))
        return future

    def _work(self) -> None:
        while True:
            _, _, fn, args, future = self._jobs.get()
            if fn is None:
                return
            if not future.set_running_or_notify_cancel():
                continue  # cancelled while it waited
            try:
                result = fn(*args)
            except BaseException as e:  # handed to the caller, as concurrent.futures does
                future.set_exception(e)
            else:
                future.set_result(result)

    def shutdown(self) -> None:
        """Cancel the jobs still waiting and stop the threads once their current job is done (without waiting)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        while True:
            try:
                job = self._jobs.get_nowait()
            except queue.Empty:
                break
            if job[4] is not None:
                job[4].cancel()
        for _ in self._threads:
            self._jobs.put(_STOP)


# How much lower than the serving threads background work runs (added to the nice value; 19 is the lowest).
BACKGROUND_NICENESS = 10


def _lower_this_threads_priority() -> None:
    # On Linux a thread is a task with its own nice value; elsewhere this would re-nice the whole process.
    if sys.platform.startswith("linux") and hasattr(os, "setpriority"):
        tid = threading.get_native_id()
        try:
            os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + BACKGROUND_NICENESS))
        except OSError:
            pass  # not permitted: background work then competes as an equal, as before


def background_executor(threads: int, name: str) -> ThreadPoolExecutor:
    """Threads for work nobody is waiting on in real time (verifying, loading and warming a new model version):
    the OS runs them when the serving threads (event loop, decoding, model calls) leave a core free."""
    return ThreadPoolExecutor(max_workers=threads, thread_name_prefix=name, initializer=_lower_this_threads_priority)


async def cancel_and_wait(task) -> None:
    """Cancel a background task and wait until it has stopped, whatever it ended with (shutdown must go on)."""
    import asyncio

    if task is None:
        return
    task.cancel()
    try:
        await task
    except (asyncio.CancelledError, Exception):
        pass
