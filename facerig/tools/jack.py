"""A private JACK server (dummy backend) for MIDI through real rtmidi ports where there is no sound card.

These machines have no ALSA sequencer (../shared/MEASURED.md); JACK's dummy backend gives real MIDI
ports in user space.  :func:`private_jack` starts ``jackd`` under a name of its own and points this
process's JACK clients (and the subprocesses it starts) at it through ``JACK_DEFAULT_SERVER``, so it
neither needs nor disturbs a server someone else runs; it stops the server on exit.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Iterator

from facerig.errors import FacerigError

START_GUARD_S = 20.0  # jackd creates its socket in well under a second; this is a hang guard


def _die_with_parent() -> None:
    """In the child, before exec: Linux sends it SIGTERM when this process dies, however it dies (a
    killed campaign must not leave a JACK server behind)."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


@contextlib.contextmanager
def private_jack(name: str | None = None) -> Iterator[str]:
    """Run a JACK server for the duration of the block; yields its name.  FacerigError when jackd is
    missing (``apt-get install jackd2``) or does not start."""
    jackd = shutil.which("jackd")
    if jackd is None:
        raise FacerigError("jackd is not installed (apt-get install jackd2)")
    name = name or f"facerig-{os.getpid()}"
    # jackd's messages go to a file, never to a pipe: on a loaded machine the dummy backend reports an xrun
    # per missed cycle ("ProcessGraphAsyncMaster: Process error"), and once an undrained pipe's 64 KB were
    # full, jackd blocked in write(2) holding its engine lock, so every client's jack_client_close and
    # every MIDI message waited forever (a test suite hung in RtMidiIn's destructor that way).
    log = tempfile.TemporaryFile()
    proc = subprocess.Popen([jackd, "-n", name, "--no-realtime", "-d", "dummy", "-r", "48000", "-p", "256"],
                            stdout=log, stderr=subprocess.STDOUT, preexec_fn=_die_with_parent)
    sock = f"/dev/shm/jack_{name}_{os.getuid()}_0"
    guard = time.monotonic() + START_GUARD_S
    while not os.path.exists(sock) and proc.poll() is None and time.monotonic() < guard:
        time.sleep(0.02)
    if not os.path.exists(sock):
        proc.kill()
        proc.wait()
        log.seek(0)
        err = log.read().decode("utf-8", "replace")
        log.close()
        raise FacerigError(f"jackd did not start: {err.strip()[-300:]}")
    old = {k: os.environ.get(k) for k in ("JACK_DEFAULT_SERVER", "JACK_NO_START_SERVER")}
    os.environ["JACK_DEFAULT_SERVER"] = name
    os.environ["JACK_NO_START_SERVER"] = "1"
    try:
        yield name
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=START_GUARD_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
