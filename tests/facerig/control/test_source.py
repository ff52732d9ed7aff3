"""The controller base class's lifecycle (facerig.control.source): a loop that dies of an exception is
started again with backoff and counted (issue 15 part 3), one that returns stays ended."""

from __future__ import annotations

import threading

from facerig.control.source import Controller, ControllerContext
from waiting import wait_for


class _Flaky(Controller):
    name = "flaky"

    def __init__(self, failures: int) -> None:
        super().__init__("x", ControllerContext(target=None))  # type: ignore[arg-type]
        self.failures, self.runs = failures, 0
        self.running = threading.Event()

    def _open(self) -> None:
        pass

    def _run(self) -> None:
        self.runs += 1
        if self.runs <= self.failures:
            raise RuntimeError(f"bug number {self.runs}")
        self.running.set()
        self.stopping.wait()


def test_a_loop_that_dies_is_restarted_with_backoff_and_counted(monkeypatch, caplog):
    monkeypatch.setattr("facerig.infra.backoff.RESTART_MIN_S", 0.01)
    c = _Flaky(failures=3)
    c.start()
    try:
        assert wait_for(c.running.is_set)
        assert c.runs == 4 and c.stats()["thread_restarts"] == 3
        assert "a loop died; starting it again" in caplog.text
    finally:
        c.stop()
    assert not any(t.is_alive() for t in c._threads)


def test_stop_during_the_backoff_ends_the_thread_at_once(monkeypatch):
    monkeypatch.setattr("facerig.infra.backoff.RESTART_MIN_S", 3600.0)  # only stop can end the wait
    c = _Flaky(failures=1)
    c.start()
    assert wait_for(lambda: c.stats().get("thread_restarts") == 1)
    c.stop(timeout=5.0)
    assert not any(t.is_alive() for t in c._threads) and c.runs == 1


def test_backoff_doubles_to_its_ceiling_and_starts_low_again_after_a_long_run():
    from facerig.infra.backoff import RESTART_MAX_S, RESTART_MIN_S, RESTART_RESET_S, Backoff

    b = Backoff()
    delays = [b.next() for _ in range(8)]
    assert delays[0] == RESTART_MIN_S and delays[1] == 2 * RESTART_MIN_S and delays[-1] == RESTART_MAX_S
    b.started()
    b._since -= RESTART_RESET_S + 1  # it then ran longer than the reset time before dying again
    assert b.next() == RESTART_MIN_S
