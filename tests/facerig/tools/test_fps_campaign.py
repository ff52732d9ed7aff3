"""The live-output fps campaign (``python -m facerig.tools.fps_campaign``) on the synthetic head, briefly:
what its figures are made of (frames a subscriber received in the window, the video sink's encodes and
datagrams a receiver got, the jpeg topic's frames, the plate's render stage, NDI's frames at a receiver),
never how fast anything ran (SPEC §8)."""

from __future__ import annotations

import pytest

from facerig.tools import fps_campaign

pytestmark = pytest.mark.gl


def _have_ndi() -> bool:
    try:
        import cyndilib  # noqa: F401
    except (ImportError, OSError):
        return False
    return True


def test_one_round_of_every_setting_reports_received_frames_and_what_each_output_did(synthetic_head):
    # ndi where cyndilib (the ndi extra) is installed; CI's bootstrap installs it
    settings = tuple(s for s in fps_campaign.SETTINGS if s != "ndi" or _have_ndi())
    res = fps_campaign.run(synthetic_head, frames=12, rounds=1, fps=30.0, settings=settings)
    runs = {r["setting"]: r for r in res["runs"]}
    assert set(runs) == set(settings) and set(res["summary"]) == set(settings)
    for r in runs.values():
        assert r["frames"] == 12 and 0 < r["frames_received"] <= 12 and r["fps"] > 0
    # Encoded counts can fall short of 12 on a loaded machine: a sink's bounded queue drops (and counts)
    # frames its encoder could not take; that is the design, not a failure.
    video = runs["video"]["video"]
    assert video["encoded"] > 0 and video["received_datagrams"] > 0 and video["mbit_s"] > 0
    assert video["refused"] == 0  # a receiver was listening
    jpeg = runs["jpeg"]["jpeg"]
    assert jpeg["encoded"] > 0 and jpeg["received"] > 0 and jpeg["kb_per_frame"] > 0
    src = runs["sources"]["sources"]
    assert src["sent"]["osc"] > 0 and src["sent"]["zmq_sub"] > 0
    assert src["messages"].get("osc", 0) > 0 and src["messages"].get("zmq_sub", 0) > 0  # taken, not just sent
    assert src["clip"] == "blink"  # the looping clip was playing
    if res["midi"].startswith("on"):  # a private JACK server where jackd is installed (CI installs it)
        assert src["sent"]["midi"] > 0 and src["messages"].get("midi", 0) > 0
    else:
        assert "left out" in res["midi"] and "midi" not in src["sent"]
    for key in fps_campaign.AVATAR_OUT:  # a VMC bundle / a Live Link packet per frame, all received
        out = runs[key][key]
        assert out["sent"] >= 11 and out["received_datagrams"] >= out["sent"] and out["refused"] == 0
        assert out["bytes_per_frame"] > 300
    plate = runs["plate"]["plate"]  # the synthetic head has no plate: the demo head's portrait as a file
    assert plate["file"].endswith("plate.png") and plate["gl_ms_p50"] > 0
    if "ndi" in runs:  # every frame sent to a receiver in another process, which received frames
        ndi = runs["ndi"]["ndi"]
        assert ndi["sent"] >= 11 and ndi["failed"] == 0 and ndi["connections"] >= 1 and ndi["receiver_frames"] > 0
    assert "jpeg" not in runs["off"] and "video" not in runs["off"] and "sources" not in runs["off"]
    assert "plate" not in runs["off"] and runs["off"]["gl_ms_p50"] > 0 and runs["off"]["render_ms_p50"] > 0
    assert res["summary"]["off"]["ratio"] == 1.0 and res["summary"]["off"]["ratio_paired"] == 1.0
    assert all(r["load_1min"] >= 0 for r in runs.values()) and res["machine"]["load_1min"]["max"] >= 0
    text = fps_campaign.table(res)
    assert "vs off" in text and "video" in text and "jpeg" in text
