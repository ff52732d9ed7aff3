"""The mixer inside the control state: newest-wins, priority with takeover, gain and offset, status."""

from __future__ import annotations

import numpy as np
import pytest

from facerig.config import ConfigError, from_table
from facerig.control.mixer import MixerConfig, check_source_name
from facerig.control.state import ControlEvent, ControlState, SmoothingConfig
from facerig.runtime.config import ServeConfig

BOUNDS = {"eyes": np.array([[-4, 4], [-4, 4]]), "mouth": np.array([[-4, 4], [-4, 4]])}
OFF = SmoothingConfig(time_constant=0.0)


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def state(**mixer) -> tuple[ControlState, Clock]:
    clock = Clock()
    return ControlState(BOUNDS, OFF, clock=clock, mixer=MixerConfig(**mixer)), clock


def send(cs: ControlState, source: str, region: str, *values: float) -> None:
    cs.apply(ControlEvent(source, tuple((region, i, v) for i, v in enumerate(values))))


def test_latest_wins_per_axis_and_records_the_holder():
    cs, _ = state()
    send(cs, "osc", "mouth", 1.0, 2.0)
    cs.apply(ControlEvent("midi", (("mouth", 1, -3.0),)))
    assert cs.snapshot().latents["mouth"] == (1.0, -3.0)
    assert cs.mixer_status()["holders"] == {"eyes": None, "mouth": "midi", "head": None}  # the head pose is mixed too


def test_priority_source_holds_then_hands_back_after_going_quiet():
    cs, clock = state(mode="priority", priority=("show", "osc"), takeover_s=0.5)
    for i in range(30):  # osc streams every 0.1 s; the show speaks once at t = 1 s
        clock.now += 0.1
        send(cs, "osc", "mouth", 0.0, i / 10)
        if i == 9:
            send(cs, "show", "mouth", 3.0, 3.0)
        snap = cs.snapshot()
        if 9 <= i <= 13:  # within takeover_s of the show's message: the show holds, osc is ignored
            assert snap.latents["mouth"] == (3.0, 3.0), i
            assert cs.mixer_status()["holders"]["mouth"] == "show"
        elif i >= 15:  # the show went quiet: osc's own newest value shows at once
            assert snap.latents["mouth"] == pytest.approx((0.0, i / 10)), i
            assert cs.mixer_status()["holders"]["mouth"] == "osc"
    assert cs.snapshot().latents["eyes"] == (0.0, 0.0)  # nobody touched the eyes


def test_unlisted_sources_rank_below_listed_ones_and_the_last_holder_keeps_a_quiet_region():
    cs, clock = state(mode="priority", priority=("midi",), takeover_s=0.5)
    send(cs, "zmq_sub", "eyes", 1.0, 1.0)
    send(cs, "midi", "eyes", -1.0, -1.0)
    assert cs.snapshot().latents["eyes"] == (-1.0, -1.0)
    clock.now += 10  # everyone quiet: midi keeps what it set
    assert cs.snapshot().latents["eyes"] == (-1.0, -1.0)
    send(cs, "zmq_sub", "eyes", 2.0, 2.0)  # now the only live source
    assert cs.snapshot().latents["eyes"] == (2.0, 2.0)


def test_a_partial_message_keeps_the_regions_other_axes():
    cs, clock = state(mode="priority", priority=("osc",))
    send(cs, "zmq_sub", "mouth", 1.0, 2.0)
    cs.snapshot()
    cs.apply(ControlEvent("osc", (("mouth", 1, -2.0),)))  # /facerig/mouth/y only
    assert cs.snapshot().latents["mouth"] == (1.0, -2.0)


def test_gain_and_offset_apply_before_clamping():
    cs, _ = state(gain={"midi": 0.5}, offset={"osc": 1.0})
    send(cs, "midi", "eyes", 4.0, -2.0)
    send(cs, "osc", "mouth", 3.5, 0.0)
    snap = cs.snapshot()
    assert snap.latents["eyes"] == (2.0, -1.0)
    assert snap.latents["mouth"] == (4.0, 1.0)  # 4.5 clamped to the bound


def test_set_priority_live_and_back_to_latest():
    cs, _ = state()
    cs.set_priority("osc")
    st = cs.mixer_status()
    assert st["mode"] == "priority" and st["priority"] == ["osc"]
    cs.set_priority("midi")
    assert cs.mixer_status()["priority"] == ["midi", "osc"]
    cs.set_priority("latest")
    assert cs.mixer_status()["mode"] == "latest"


def test_status_counts_messages_and_ages():
    cs, clock = state()
    send(cs, "osc", "eyes", 0.0, 0.0)
    send(cs, "osc", "eyes", 0.0, 1.0)
    clock.now += 2.5
    src = cs.mixer_status()["sources"]["osc"]
    assert src == {"messages": 2, "age_s": 2.5}


@pytest.mark.parametrize("table, key", [
    ({"mode": "loudest"}, "mixer.mode"),
    ({"takeover_s": 0}, "mixer.takeover_s"),
    ({"priority": ["osc", "osc"]}, "mixer.priority"),
    ({"gain": {"osc": "x"}}, "mixer.gain"),
])
def test_bad_mixer_settings_name_the_key(table, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        from_table(ServeConfig, {"mixer": table}, "serve.toml")


def test_source_names_are_identifiers():
    assert check_source_name("zmq_sub") == "zmq_sub"
    for bad in ("", "a b", "../x", 3, "x" * 65):
        with pytest.raises(ValueError):
            check_source_name(bad)


def test_playback_moves_the_face_but_frames_keep_naming_the_newest_message():
    cs, _ = state()
    cs.apply(ControlEvent("zmq_pull", (("eyes", 0, 1.0),), seq=17, t=5.0))
    cs.apply(ControlEvent("show", (("mouth", 1, 2.0),), playback=True))  # a clip's frame
    snap = cs.snapshot()
    assert snap.latents["mouth"] == (0.0, 2.0)
    assert (snap.control_seq, snap.control_t, snap.applied) == (17, 5.0, 1)
