"""The SIGKILL take campaign (issue 15 part 4), once: a real server killed while it records."""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.gl


def test_a_take_killed_mid_recording_reads_back_with_every_reported_frame(tmp_path):
    from facerig.tools.take_campaign import campaign

    r = campaign(tmp_path, kills=1, head=None, seed=3)
    (run,) = r["runs"]
    assert run["read_back"] and run["whole_last_line"], run
    assert run["written_before_kill"] is not None and run["frames"] >= run["written_before_kill"] > 0
    assert r["failures"] == []
