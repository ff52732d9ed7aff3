"""The consumer campaign (issue 15 part 2) end to end, briefly: a real server, healthy subscribers beside a
stalled and a flapping one.  It checks that the campaign measures what it says, not a speed."""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.gl


def test_the_campaign_counts_every_consumer_and_the_healthy_ones_receive(tmp_path):
    from facerig.tools.consumer_campaign import campaign, markdown

    r = campaign(None, seconds=2.0, healthy=2, size="128x128")
    loaded = r["loaded"]
    assert len(loaded["subscribers"]) == 2 and all(s["received"] > 0 for s in loaded["subscribers"])
    assert loaded["flapping"]["connections"] >= 1
    assert loaded["sink"]["subscriber_drops"] == "not visible to a PUB socket"
    assert loaded["sink"]["subscriptions"].get("frame", 0) >= 3  # 2 healthy + the stalled one (+ the flapper)
    assert "2 healthy + 1 stalled + 1 flapping" in markdown(r)
