"""Background work (loading a new model version) runs at a lower OS priority than serving."""

from __future__ import annotations

import os
import sys
import threading

import pytest

from service.workers import BACKGROUND_NICENESS, background_executor


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice values are a Linux feature")
def test_background_threads_run_niced_and_the_caller_does_not():
    def niceness():
        return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    mine = niceness()
    pool = background_executor(1, "t")
    try:
        theirs = pool.submit(niceness).result(10)
    finally:
        pool.shutdown()
    assert theirs == min(19, mine + BACKGROUND_NICENESS), (mine, theirs)
    assert niceness() == mine  # only the background thread changed
