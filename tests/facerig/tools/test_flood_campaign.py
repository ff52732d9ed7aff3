"""The flood campaign (issue 15 part 1), small: every datagram a sender process sent is either received
by the server or counted as dropped by the kernel, and every malformed one it took is counted."""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.gl


def test_every_datagram_is_received_or_counted_as_a_kernel_drop():
    from facerig.tools.flood_campaign import campaign

    r = campaign(None, n_osc=2000, osc_rate=20000.0, n_zmq=200, zmq_rate=2000.0, quiet_s=1.0)
    assert r["sent"]["osc"] == 2000 and r["sent"]["zmq"] == 200
    # what was sent (the flood, the pings, the last status request) was received or dropped by the kernel
    assert r["osc_received_total"] + r["osc_kernel_dropped_reported"] == 2000 + r["osc_other_requests"]
    assert r["zmq_received"] == 200 and r["zmq_bad"] == 40  # every fifth ZeroMQ message is malformed
    assert sum(r["osc_bad_by_reason"].values()) > 0
    assert r["fps_before"] > 0 and r["fps_after"] > 0
