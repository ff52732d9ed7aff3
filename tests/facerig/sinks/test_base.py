"""Sink base: a bounded queue that drops the oldest and counts it; a slow consumer never blocks put()."""

import threading
import time

import numpy as np
import pytest

from facerig.sinks.base import Frame, Sink, Topology
from waiting import returns, wait_for


class SlowSink(Sink):
    name = "slow"

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.sending = threading.Event()  # set once the worker is inside _send
        self.release = threading.Event()
        self.got = []

    def _open(self):
        pass

    def _send(self, frame):
        self.sending.set()
        self.release.wait()  # a consumer stuck until the test lets it go
        self.got.append(frame.seq)
        return True


def frame(seq):
    return Frame(seq, time.time(), np.zeros((2, 2, 3), np.uint8), np.zeros((1, 3), np.float32), {}, 0, 0.0)


def test_put_never_blocks_and_drops_the_oldest():
    sink = SlowSink("x", Topology(np.zeros((1, 3), np.int32), np.zeros((1, 2), np.float32)), queue_size=2)
    sink.start()
    try:
        sink.put(frame(0))
        assert wait_for(sink.sending.is_set)  # the worker holds frame 0 and its consumer is stuck
        # put() does not wait for the consumer: were it to, these puts would block until release.
        returns(lambda: [sink.put(frame(i)) for i in range(1, 100)], what="put() with the consumer stuck")
        assert sink.got == []
        sink.release.set()
        assert wait_for(lambda: 99 in sink.got)
        # Of the 99 frames queued behind the stuck one, only the newest two survived the queue.
        assert sink.got == [0, 98, 99]
        assert sink.dropped == 97
        assert sink.stats()["dropped"] == sink.dropped
    finally:
        sink.release.set()
        sink.stop()


class FailingSink(SlowSink):
    def _send(self, frame):
        raise RuntimeError("consumer went away")


def test_a_failing_send_is_counted_not_fatal():
    sink = FailingSink("x", Topology(np.zeros((1, 3), np.int32), np.zeros((1, 2), np.float32)))
    sink.start()
    sink.put(frame(0))
    assert wait_for(lambda: sink.send_dropped >= 1)
    assert sink.send_dropped == 1
    sink.put(frame(1))
    assert wait_for(lambda: sink.send_dropped >= 2)
    assert sink.send_dropped == 2  # the worker survived the first failure
    sink.stop()


def test_each_send_is_timed_through_the_transports_own_call(monkeypatch):
    """``send_ms`` (the bench's publish_ms) spans ``_send``, whatever the transport does inside it."""
    import types

    from facerig.sinks import base

    clock = [100.0]
    monkeypatch.setattr(base, "time", types.SimpleNamespace(perf_counter=lambda: clock[0]))

    class TimedSink(SlowSink):
        def _send(self, frame):
            clock[0] += 0.007 if frame.seq == 0 else 0.003  # the transport's send takes 7 ms, then 3 ms
            self.got.append(frame.seq)
            return frame.seq == 0  # the second is refused by the transport: still timed

    sink = TimedSink("x", Topology(np.zeros((1, 3), np.int32), np.zeros((1, 2), np.float32)))
    sink.start()
    try:
        sink.put(frame(0))
        assert wait_for(lambda: sink.got == [0])
        sink.put(frame(1))
        assert wait_for(lambda: len(sink.send_ms) == 2)
    finally:
        sink.stop()
    assert list(sink.send_ms) == pytest.approx([7.0, 3.0])
    assert sink.sent == 1 and sink.send_dropped == 1


class ExitingSink(Sink):
    """A plugin that calls sys.exit in its first send: the per-frame catch does not take SystemExit."""

    name = "exiting"

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.got = []

    def _open(self):
        pass

    def _send(self, frame):
        if not self.got and frame.seq == 0:
            self.got.append(None)
            raise SystemExit(3)
        self.got.append(frame.seq)
        return True


def test_a_sink_thread_that_dies_is_started_again_and_counted(monkeypatch):
    monkeypatch.setattr("facerig.infra.backoff.RESTART_MIN_S", 0.01)
    sink = ExitingSink("x", Topology(np.zeros((1, 3), np.int32), np.zeros((1, 2), np.float32)), queue_size=4)
    sink.start()
    try:
        sink.put(frame(0))
        assert wait_for(lambda: sink.stats()["thread_restarts"] == 1)
        assert wait_for(lambda: 1 in sink.got, action=lambda: sink.put(frame(1)))
        assert sink._thread.is_alive()
    finally:
        returns(sink.stop)
    assert not sink._thread.is_alive()
