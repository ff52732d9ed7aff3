"""Property tests of the controllers that take datagrams from outside (issue 15 part 5): OSC, VMC and
Live Link Face.  For any bytes, or a real message damaged, ``handle_packet`` never raises: what it cannot
take is counted under a reason, and the control state only ever holds finite values within the bounds."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from facerig.control.source import ControllerContext
from facerig.control.state import ControlState, SmoothingConfig
from facerig.wire import livelink, osc
from facerig.wire.arkit_map import default_mapping
from facerig_controllers.livelink import LiveLinkController
from facerig_controllers.osc import OSCController
from facerig_controllers.vmc import VMCController

# derandomize: the same examples every run, so the suite cannot flake; exploring is the campaign's job
FUZZ = settings(max_examples=200, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
BOUNDS = {"eyes": [[-4, 4], [-4, 4]], "mouth": [[-4, 4], [-4, 4]]}
MAPPING = default_mapping({"eyes": 2, "mouth": 2})

_text = st.text(alphabet=st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=16)
_arg = st.one_of(st.integers(-2**31, 2**31 - 1), st.floats(width=32), _text)
_addresses = st.sampled_from(["/facerig/eyes/xy", "/facerig/mouth/x", "/facerig/smoothing", "/facerig/status",
                              "/facerig/preset/save", "/facerig/cue/go", "/facerig/head/ypr", "/VMC/Ext/Blend/Val",
                              "/VMC/Ext/Blend/Apply", "/VMC/Ext/Bone/Pos", "/VMC/Ext/Root/Pos", "/VMC/Ext/OK",
                              "/VMC/Ext/T", "/x"])
_message = st.builds(lambda a, xs: osc.encode_message(a, xs), _addresses, st.lists(_arg, max_size=9))
_packets = st.one_of(st.binary(max_size=160), _message,
                     st.builds(lambda ms: osc.encode_bundle(ms, None), st.lists(_message, max_size=4)),
                     st.builds(lambda m, cut: m[:cut], _message, st.integers(0, 64)))


def _state() -> ControlState:
    return ControlState(BOUNDS, SmoothingConfig(time_constant=0))


def _sane(state: ControlState) -> bool:
    snap = state.snapshot()
    return all(math.isfinite(v) and -4 <= v <= 4 for vals in snap.targets.values() for v in vals) and all(
        math.isfinite(v) for v in snap.head)


@FUZZ
@given(st.lists(_packets, min_size=1, max_size=6))
def test_osc_never_raises_and_keeps_the_state_sane(packets):
    state = _state()
    ctrl = OSCController("127.0.0.1:0", ControllerContext(state), {})
    for p in packets:
        ctrl.handle_packet(p, lambda b: None)
    assert _sane(state)
    assert ctrl.stats()["received"] == len(packets)


@FUZZ
@given(st.lists(_packets, min_size=1, max_size=6))
def test_vmc_never_raises_and_keeps_the_state_sane(packets):
    state = _state()
    ctrl = VMCController("127.0.0.1:0", ControllerContext(state), {"arkit_mapping": MAPPING})
    for p in packets:
        ctrl.handle_packet(p)
    assert _sane(state)


@FUZZ
@given(st.lists(st.one_of(st.binary(max_size=300),
                          st.builds(lambda v, cut: livelink.encode(v, subject="iPhone")[:cut],
                                    st.lists(st.floats(width=32), min_size=61, max_size=61), st.integers(0, 300))),
                min_size=1, max_size=4))
def test_live_link_never_raises_and_keeps_the_state_sane(packets):
    state = _state()
    ctrl = LiveLinkController("127.0.0.1:0", ControllerContext(state), {"arkit_mapping": MAPPING})
    for p in packets:
        ctrl.handle_packet(p)
    assert _sane(state)
    stats = ctrl.stats()
    assert stats["received"] == len(packets)
    assert np.all(np.isfinite(list(state.snapshot().head)))
