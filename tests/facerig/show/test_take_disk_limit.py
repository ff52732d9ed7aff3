"""A take on a disk that fills up mid-recording, in a real ``facerig serve`` (issue 15 part 4): the process
may write files of at most 12 KB (``RLIMIT_FSIZE``: past it the kernel cuts a write short, then fails
the next with EFBIG, as a full disk cuts and fails them with ENOSPC).  The show goes on rendering, the
status names the error, and the take reads back with every line whole: a frame is either in the file or
counted as failed, never half-written.  The grid cache is written under the same limit (a fresh cache
folder), so start-up on a full disk is covered too."""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import time

import pytest

from facerig.tools.serving import free_port, status, wait_until_up
from facerig.wire.track import read_track
from waiting import HANG_GUARD_S, wait_for

pytestmark = pytest.mark.gl
LIMIT = 12_000


def _limit_file_size() -> None:
    resource.setrlimit(resource.RLIMIT_FSIZE, (LIMIT, LIMIT))  # Python ignores SIGXFSZ: writes fail instead


def test_a_disk_that_fills_mid_take_costs_frames_not_the_show(tmp_path):
    from facerig.tools.send import send

    osc = free_port()
    show = tmp_path / "show"
    env = {**os.environ, "FACERIG_CACHE": str(tmp_path / "cache")}
    cmd = [sys.executable, "-m", "facerig", "serve", "--osc", f"127.0.0.1:{osc}", "--zmq-out", "none", "--zmq-in",
           "none", "--zmq-pull", "none", "--web", "none", "--vmc", "none", "--midi", "none", "--show", str(show),
           "--size", "128x128"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=_limit_file_size)
    try:
        wait_until_up(proc, osc, HANG_GUARD_S)
        send("/facerig/record/start", ["full"], to=f"127.0.0.1:{osc}", timeout=5.0)

        def recording() -> dict:
            return ((status(osc) or {}).get("show") or {}).get("recording") or {}

        assert wait_for(lambda: recording().get("failed", 0) >= 30), recording()
        rec, frames = recording(), status(osc)["frames"]
        assert "File too large" in rec["error"] and rec["written"] > 0
        time.sleep(1.0)
        assert status(osc)["frames"] > frames + 10  # still rendering
        send("/facerig/record/stop", [], to=f"127.0.0.1:{osc}", timeout=5.0)
        assert wait_for(lambda: not recording())
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=HANG_GUARD_S)
    assert proc.returncode == 0 and "Traceback" not in err, err
    assert "no latent grid" not in err  # a grid that cannot be cached is still used
    assert "cannot write to" in err and "the show goes on" in err
    path = show / "takes" / "full.jsonl"
    data = path.read_bytes()
    assert 0 < len(data) <= LIMIT and data.endswith(b"\n")  # cut back to the last whole line
    assert len(read_track(path)) == rec["written"]  # every frame reported written is there, no other
