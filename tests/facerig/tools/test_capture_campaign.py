"""The capture campaign's CPU accounting: what tells a slow run from a busy or stolen machine."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from facerig.tools import capture_campaign as cc
from facerig.tools.serving import child_pids

linux = pytest.mark.skipif(not os.path.exists("/proc/stat"), reason="reads /proc (Linux)")


def test_cpu_shares_from_two_readings_of_the_tick_counters():
    # 1,000 ticks pass: 300 idle, 50 stolen -> 65% busy, 5% stolen; the server used 3 s of CPU in 2 s
    use = cc._cpu_use((10_000, 4_000, 100), (11_000, 4_300, 150), 1.0, 4.0, 2.0, 0.5, 2.5)
    assert use == {"cpu_busy_pct": 65.0, "cpu_steal_pct": 5.0, "serve_cores": 1.5, "render_cores": 1.0}
    assert cc._cpu_use(None, None, None, None, 2.0) == {}  # off Linux: nothing, not zeros


@linux
def test_the_process_tree_counts_its_children():
    child = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"],
                             stdin=subprocess.PIPE)
    try:
        # read in this order: CPU time only grows, so each figure read earlier is at most the later total
        own = cc._tree_cpu_s(os.getpid(), children=False)
        alone = cc._tree_cpu_s(child.pid)
        with_parent = cc._tree_cpu_s(os.getpid())
        assert own is not None and alone is not None and with_parent is not None
        assert with_parent >= own + alone - 1e-9  # this process's own time plus its child's
        assert child.pid in child_pids(os.getpid())
        ticks = cc._system_ticks()
        assert ticks is not None and ticks[0] > ticks[1] >= 0 and ticks[2] >= 0
    finally:
        child.stdin.close()
        child.wait(timeout=60)
    assert cc._tree_cpu_s(child.pid) is None  # gone: no figure rather than a wrong one
