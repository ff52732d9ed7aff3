"""Log output never blocks the thread that logs: with the writer stuck on a stderr nobody reads, logging
returns at once, what does not fit the queue is dropped and counted, and the writer says so once it
can write again."""

from __future__ import annotations

import io
import logging
import threading

from facerig.infra.logoutput import LogOutput
from waiting import HANG_GUARD_S, wait_for


class StuckStream(io.StringIO):
    """A stream whose writes wait until ``free`` is set (a pipe nobody reads)."""

    def __init__(self) -> None:
        super().__init__()
        self.free = threading.Event()

    def write(self, s: str) -> int:
        self.free.wait(HANG_GUARD_S)
        return super().write(s)


def test_logging_never_waits_for_a_stuck_stream_and_counts_what_it_drops():
    stream = StuckStream()
    out = LogOutput(stream, logging.INFO, "x: %(message)s", records=10)
    logger = logging.getLogger("facerig.test.logoutput")
    root = logging.getLogger()
    saved = root.handlers[:], root.level
    root.handlers[:] = []
    out.start()
    try:
        done = threading.Event()

        def log_many() -> None:
            for i in range(500):
                logger.info("line %d", i)
            done.set()

        threading.Thread(target=log_many, daemon=True).start()
        assert done.wait(HANG_GUARD_S), "logging blocked on the stuck stream"
        assert out.pending in (9, 10)  # bounded: the rest were dropped (counted, reported below)
        stream.free.set()
        assert wait_for(lambda: out.pending == 0)
        logger.info("after")
        assert wait_for(lambda: "x: after" in stream.getvalue())
    finally:
        out.stop()
        root.handlers[:], root.level = saved
    text = stream.getvalue()
    assert "x: line 0\n" in text and "log line(s) dropped: the log output (stderr) was not being read" in text
    lost = sum(int(line.split()[1]) for line in text.splitlines() if line.startswith("facerig: "))  # each report
    assert lost + text.count("x: line ") == 500


def test_stop_gives_up_on_a_stream_that_never_drains():
    stream = StuckStream()
    out = LogOutput(stream, records=2)
    root = logging.getLogger()
    saved = root.handlers[:], root.level
    root.handlers[:] = []
    out.start()
    try:
        for i in range(5):
            logging.getLogger("facerig.test.logoutput").info("line %d", i)
        returned = threading.Event()
        threading.Thread(target=lambda: (out.stop(timeout=0.2), returned.set()), daemon=True).start()
        assert returned.wait(HANG_GUARD_S)
        assert out.handler not in root.handlers
    finally:
        stream.free.set()
        root.handlers[:], root.level = saved
