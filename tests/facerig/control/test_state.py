"""Control state: newest value wins, clamping, smoothing, atomic events, scheduled bundles."""

import threading

import numpy as np
import pytest

from facerig.control.state import ControlEvent, ControlState, OneEuro, SmoothingConfig

BOUNDS = {"eyes": [[-4, 4], [-4, 4]], "mouth": [[-4, 4], [-4, 4]]}


class Clock:
    def __init__(self, t=1000.0):
        self.t = t

    def __call__(self):
        return self.t


def state(tau=0.0, **kw):
    clock = Clock()
    return ControlState(BOUNDS, SmoothingConfig(time_constant=tau, **kw), clock=clock), clock


def ev(*axes, seq=None, t=None, received=1000.0):
    return ControlEvent("test", tuple(axes), seq=seq, t=t, received=received)


def test_starts_at_zero_and_newest_value_wins():
    s, _ = state()
    assert s.snapshot().latents == {"eyes": (0.0, 0.0), "mouth": (0.0, 0.0)}
    s.apply(ev(("eyes", 0, 1.0)))
    s.apply(ev(("eyes", 0, -2.0), ("mouth", 1, 3.0)))
    snap = s.snapshot()
    assert snap.latents["eyes"] == (-2.0, 0.0)
    assert snap.latents["mouth"] == (0.0, 3.0)
    assert snap.applied == 2


def test_out_of_range_is_clamped():
    s, _ = state()
    s.apply(ev(("eyes", 0, 100.0), ("eyes", 1, -9.0)))
    assert s.snapshot().latents["eyes"] == (4.0, -4.0)


def test_control_seq_and_t_follow_the_newest_event():
    s, _ = state()
    s.apply(ev(("eyes", 0, 1.0), received=1000.5))
    snap = s.snapshot()
    assert (snap.control_seq, snap.control_t) == (1, 1000.5)  # the server's count, receive time
    s.apply(ev(("eyes", 0, 1.0), seq=17, t=999.0))
    snap = s.snapshot()
    assert (snap.control_seq, snap.control_t) == (17, 999.0)  # the sender's own


def test_unknown_axis_is_refused():
    s, _ = state()
    with pytest.raises(KeyError):
        s.apply(ev(("nose", 0, 1.0)))
    with pytest.raises(KeyError):
        s.apply(ev(("eyes", 2, 1.0)))


def test_smoothing_approaches_the_target_and_lands_on_it():
    s, clock = state(tau=0.05, beta=0.0)
    s.snapshot()
    s.apply(ev(("mouth", 1, 3.0)))
    values = []
    for _ in range(60):
        clock.t += 1 / 30
        values.append(s.snapshot().latents["mouth"][1])
    assert 0.0 < values[0] < 3.0  # first frame moves part of the way
    assert all(b >= a for a, b in zip(values, values[1:], strict=False))  # monotone, no overshoot
    # A first-order filter with tau=50 ms covers 1 - exp(-dt/tau)-ish of the gap per 33 ms frame.
    assert values[0] == pytest.approx(3.0 * (1 / 30) / (1 / 30 + 0.05), rel=1e-6)
    assert values[-1] == 3.0  # snapped exactly, so the region stops re-decoding


def test_smoothing_off_jumps_and_can_be_changed_live():
    s, clock = state(tau=0.5)
    s.snapshot()
    s.set_smoothing(0.0)
    s.apply(ev(("eyes", 1, 2.0)))
    clock.t += 0.01
    assert s.snapshot().latents["eyes"][1] == 2.0
    with pytest.raises(ValueError):
        s.set_smoothing(float("nan"))
    with pytest.raises(ValueError):
        s.set_smoothing(-1.0)


def test_one_euro_lags_less_when_fast():
    slow = OneEuro(np.zeros(1), SmoothingConfig(time_constant=0.1, beta=0.0))
    fast = OneEuro(np.zeros(1), SmoothingConfig(time_constant=0.1, beta=5.0))
    for _ in range(3):
        a = slow.step(np.array([4.0]), 1 / 30, 0.1)[0]
        b = fast.step(np.array([4.0]), 1 / 30, 0.1)[0]
    assert b > a


def test_scheduled_events_apply_at_their_time_without_blocking():
    s, clock = state()
    s.apply(ev(("eyes", 0, 1.0)), at=clock.t + 0.5)
    assert s.snapshot().latents["eyes"][0] == 0.0  # not yet
    clock.t += 0.6
    assert s.snapshot().latents["eyes"][0] == 1.0


def test_scheduled_queue_is_bounded_and_counts_drops():
    s, clock = state()
    for i in range(ControlState.MAX_SCHEDULED + 5):
        s.apply(ev(("eyes", 0, 1.0)), at=clock.t + 10 + i)
    assert s.scheduled_dropped == 5


def test_events_apply_atomically_under_concurrency():
    s, _ = state()
    stop = threading.Event()

    def writer(v):
        while not stop.is_set():
            s.apply(ev(("eyes", 0, v), ("eyes", 1, v)))

    threads = [threading.Thread(target=writer, args=(v,)) for v in (1.0, -1.0)]
    for t in threads:
        t.start()
    try:
        for _ in range(2000):
            x, y = s.snapshot().latents["eyes"]
            assert x == y  # both axes of one event, never a mix of two
    finally:
        stop.set()
        for t in threads:
            t.join()
