"""OSC received in a receive process: the same result as on the server's thread, a flood bounded,
a dead process started again."""

import os
import signal
import socket

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from facerig.control.receive import Gatherer, decode_batch, encode_batch
from facerig.control.source import ControllerContext
from facerig.control.state import ControlState, SmoothingConfig
from facerig.wire import osc
from facerig_controllers.osc import OSCController
from facerig_controllers.osc_receive import OSCIntake, ReceiveSettings
from waiting import wait_for

BOUNDS = {"eyes": [[-4, 4], [-4, 4]], "mouth": [[-4, 4], [-4, 4]]}
PEER = ("127.0.0.1", 40000)
COMPARED = ("received", "messages", "replies", "show_commands")


def make(**options):
    state = ControlState(BOUNDS, SmoothingConfig(time_constant=0))
    return OSCController("127.0.0.1:0", ControllerContext(state, lambda: {"fps": 30.0}), options), state


class _Sent:
    """A stand-in UDP socket: what the server would have sent."""

    def __init__(self):
        self.sent = []

    def sendto(self, data, peer):
        self.sent.append((data, peer))


def through_process(packets, cuts, **options):
    """Packets through OSCIntake -> batches (cut where ``cuts`` says) -> bytes -> the controller."""
    ctrl, state = make(receive="process", **options)
    ctrl._udp = _Sent()
    intake = OSCIntake(ReceiveSettings(region_dims=state.region_dims, bundle_timetags=ctrl.bundle_timetags))
    g = Gatherer()
    replies = []
    for i, packet in enumerate(packets):
        replies += intake.take(g, packet, PEER, 1000.0 + i)
        if i in cuts:
            ctrl.apply_batch(decode_batch(encode_batch(g.batch())))
    ctrl.apply_batch(decode_batch(encode_batch(g.batch())))
    return ctrl, state, replies + [d for d, _ in ctrl._udp.sent]


def on_thread(packets, **options):
    ctrl, state = make(receive="thread", **options)
    replies = []
    for i, packet in enumerate(packets):
        ctrl.handle_packet(packet, replies.append, now=1000.0 + i)
    return ctrl, state, replies


def msg(address, *args):
    return osc.encode_message(address, list(args))


_number = st.floats(-6, 6, width=32)
_message = st.one_of(
    st.builds(lambda r, x, y: msg(f"/facerig/{r}/xy", x, y), st.sampled_from(["eyes", "mouth", "nose"]), _number, _number),
    st.builds(lambda r, s, x: msg(f"/facerig/{r}/{s}", x), st.sampled_from(["eyes", "mouth"]), st.sampled_from("xyz"), _number),
    st.builds(lambda x: msg("/facerig/eyes/xy", x, "no"), _number),
    st.builds(lambda a, b, c: msg("/facerig/head/ypr", a, b, c), _number, _number, _number),
    st.just(msg("/facerig/ping")),
    st.just(msg("/facerig/status")),
    st.builds(lambda t: msg("/facerig/smoothing", t), st.floats(0, 1, width=32)),
    st.just(msg("/facerig/preset/warm")),  # no show folder here: counted as no_show, by the server
    st.just(msg("/facerig/unknown")),
)
_packet = st.one_of(
    _message,
    st.builds(lambda ms: osc.encode_bundle(ms, None), st.lists(_message, min_size=1, max_size=3)),
    st.builds(lambda m, n: m[:n], _message, st.integers(1, 12)),  # cut short
)


@settings(max_examples=150, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_packet, max_size=25), st.sets(st.integers(0, 25)))
def test_the_receive_process_path_ends_where_the_thread_path_ends(packets, cuts):
    """Whatever the packets and however they are cut into batches: the same targets, smoothing,
    replies and counts as when the server's own thread handles each packet (only the number of
    control events differs: merged values are one event)."""
    a, sa, ra = on_thread(packets)
    b, sb, rb = through_process(packets, cuts)
    assert sb.snapshot().targets == sa.snapshot().targets
    assert sb.time_constant == sa.time_constant
    assert sorted(rb) == sorted(ra)
    da, db = a.stats(), b.stats()
    assert {k: db.get(k, 0) for k in COMPARED} == {k: da.get(k, 0) for k in COMPARED}
    assert db["bad_by_reason"] == da["bad_by_reason"]


def test_pings_are_answered_by_the_process_and_status_by_the_server():
    ctrl, state, replies = through_process([msg("/facerig/ping"), msg("/facerig/status")], set())
    assert [osc.decode_packet(r)[0].address for r in replies] == ["/facerig/pong", "/facerig/status"]


def test_time_tagged_bundles_are_forwarded_when_time_tags_apply():
    g = Gatherer()
    intake = OSCIntake(ReceiveSettings(region_dims={"eyes": 2}, bundle_timetags=True))
    intake.take(g, osc.encode_bundle([msg("/facerig/eyes/x", 1.0)], 5000.0), PEER, 1.0)
    intake.take(g, msg("/facerig/eyes/y", 2.0), PEER, 1.0)
    assert [i[0] for i in g.batch().items] == ["raw", "axes"]


def test_a_sender_outside_allow_is_counted_there():
    g = Gatherer()
    intake = OSCIntake(ReceiveSettings(region_dims={"eyes": 2}, allow=("10.0.0.0/8",)))
    assert intake.take(g, msg("/facerig/ping"), PEER, 1.0) == []
    b = g.batch()
    assert b.counts == {"received": 1} and b.bad == {"not_allowed": 1} and not b.items


def test_a_flood_is_merged_into_few_events_over_a_real_socket():
    ctrl, state = make()
    ctrl.start()
    try:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for i in range(2000):
            tx.sendto(msg("/facerig/eyes/xy", i / 1024, -i / 1024), ctrl.address)  # exact in float32
        tx.close()
        assert wait_for(lambda: ctrl.stats().get("received", 0) + ctrl.stats().get("kernel_dropped", 0) >= 2000)
        s = ctrl.stats()
        assert s["received"] + s["kernel_dropped"] == 2000
        assert s["applied"] + s["coalesced"] // 2 == s["received"]  # every value applied or merged away
        if not s["kernel_dropped"]:  # the newest value reached the state
            assert wait_for(lambda: state.snapshot().targets["eyes"] == (1999 / 1024, -1999 / 1024))
    finally:
        ctrl.stop()


def test_a_receive_process_that_dies_is_started_again_and_counted():
    ctrl, state = make()
    ctrl.start()
    try:
        host, port = ctrl.address
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        os.kill(ctrl._receiver.pid, signal.SIGKILL)
        assert wait_for(lambda: ctrl.stats().get("process_restarts") == 1)
        assert wait_for(lambda: state.snapshot().targets["mouth"] == (2.0, 0.0),
                        action=lambda: tx.sendto(msg("/facerig/mouth/x", 2.0), (host, port)))
        tx.close()
    finally:
        ctrl.stop()
    assert ctrl._receiver.pid is None
