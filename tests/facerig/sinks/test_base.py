"""Sink base: a bounded queue that drops the oldest and counts it; a slow consumer never blocks put()."""

import threading
import time

import numpy as np

from facerig.sinks.base import Frame, Sink, Topology


class SlowSink(Sink):
    name = "slow"

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.release = threading.Event()
        self.got = []

    def _open(self):
        pass

    def _send(self, frame):
        self.release.wait(5)
        self.got.append(frame.seq)
        return True


def frame(seq):
    return Frame(seq, time.time(), np.zeros((2, 2, 3), np.uint8), np.zeros((1, 3), np.float32), {}, 0, 0.0)


def test_put_never_blocks_and_drops_the_oldest():
    sink = SlowSink("x", Topology(np.zeros((1, 3), np.int32), np.zeros((1, 2), np.float32)), queue_size=2)
    sink.start()
    try:
        t0 = time.perf_counter()
        for i in range(100):
            sink.put(frame(i))
        assert time.perf_counter() - t0 < 0.5  # generous: put() only appends under a lock
        sink.release.set()
        deadline = time.time() + 5
        while 99 not in sink.got and time.time() < deadline:
            time.sleep(0.01)
        # The worker took one frame early; of the rest only the newest two survived the queue.
        assert sink.got[-2:] == [98, 99]
        assert sink.dropped == 100 - len(sink.got)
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
    deadline = time.time() + 5
    while sink.send_dropped < 1 and time.time() < deadline:
        time.sleep(0.01)
    assert sink.send_dropped == 1
    sink.put(frame(1))
    deadline = time.time() + 5
    while sink.send_dropped < 2 and time.time() < deadline:
        time.sleep(0.01)
    assert sink.send_dropped == 2  # the worker survived the first failure
    sink.stop()
