"""Waiting in tests: poll for an event under a hang guard; never assert how long something took (SPEC §8).

A *hang guard* is a deadline whose only job is to stop a test that would otherwise wait forever.  It is
generous (a minute) because the machines that run tests are shared and noisy: a test that passes
only when nothing else uses the cores is a flaky test, not a speed check.  Speed is measured by
``facerig bench``.  Tests check the event or the mechanism (a loop was woken, a build was cancelled,
a call returned without waiting for its consumer), and use these helpers to wait for it.

``tests/test_no_timing_asserts.py`` fails on an ``assert`` about a clock difference, unless the
assertion names a hang guard (an identifier containing ``hang_guard``).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

HANG_GUARD_S = 60.0  # seconds; only ever reached by a test that is hanging


def wait_for(pred: Callable[[], Any], hang_guard_s: float = HANG_GUARD_S,
             action: Callable[[], Any] | None = None, poll_s: float = 0.005) -> bool:
    """Poll ``pred()`` (calling ``action()`` before each poll, e.g. a resend) until it is true.

    Returns True as soon as it is, False once the hang guard has passed: use as ``assert wait_for(...)``.
    """
    hang_guard_deadline = time.monotonic() + hang_guard_s
    while True:
        if action is not None:
            action()
        if pred():
            return True
        if time.monotonic() >= hang_guard_deadline:
            return bool(pred())
        time.sleep(poll_s)


def returns(fn: Callable[..., Any], *args: Any, hang_guard_s: float = HANG_GUARD_S, what: str = "") -> Any:
    """``fn(*args)`` run in a helper thread; its result, or its exception re-raised here.

    Fails the test (AssertionError naming ``what``) if the call has not returned within the hang guard:
    for calls that would block forever if the mechanism under test broke (a stop that is never woken).
    """
    result: dict[str, Any] = {}

    def run() -> None:
        try:
            result["value"] = fn(*args)
        except BaseException as exc:  # noqa: BLE001 - handed to the test's thread
            result["error"] = exc

    t = threading.Thread(target=run, name="test-returns", daemon=True)
    t.start()
    t.join(hang_guard_s)
    if t.is_alive():
        raise AssertionError(f"hang guard: {what or getattr(fn, '__name__', 'the call')} did not return "
                             f"within {hang_guard_s:.0f} s (it is blocked, not slow)")
    if "error" in result:
        raise result["error"]
    return result.get("value")
