"""The OSC controller: routing and counting from bytes, then real UDP and TCP sockets on 127.0.0.1."""

import json
import logging
import math
import random
import socket
import struct
import threading
import time

import pytest

from facerig.control.source import ControllerContext, ShowError
from facerig.control.state import ControlState, SmoothingConfig
from facerig.errors import FacerigError
from facerig.wire import osc
from facerig_controllers.osc import OSCController
from waiting import returns, wait_for

BOUNDS = {"eyes": [[-4, 4], [-4, 4]], "mouth": [[-4, 4], [-4, 4]]}


def make_state(clock=time.time):
    return ControlState(BOUNDS, SmoothingConfig(time_constant=0), clock=clock)


def make(state=None, status=lambda: {"fps": 30.0, "frames": 7}, **options):
    state = state or make_state()
    return OSCController("127.0.0.1:0", ControllerContext(state, status), options), state


def msg(address, *args):
    return osc.encode_message(address, list(args))


def feed(ctrl, data, now=None):
    replies = []
    ctrl.handle_packet(data, replies.append, now=now)
    return [osc.decode_packet(r)[0] for r in replies]


# -- routing from bytes (no sockets) ------------------------------------------------------------------
def test_latent_addresses_set_axes():
    ctrl, state = make()
    feed(ctrl, msg("/facerig/eyes/xy", 1.0, -2))  # an int where a float is expected
    feed(ctrl, msg("/facerig/mouth/x", 0.5))
    feed(ctrl, msg("/facerig/mouth/y", -0.25))
    assert state.snapshot().targets == {"eyes": (1.0, -2.0), "mouth": (0.5, -0.25)}
    feed(ctrl, msg("/facerig/eyes/z", 3.0))  # fewer values set the first axes
    assert state.snapshot().targets["eyes"] == (3.0, -2.0)
    feed(ctrl, msg("/facerig/eyes/z", 9.0, -9.0))  # clamped by the state
    snap = state.snapshot()
    assert snap.targets["eyes"] == (4.0, -4.0) and snap.applied == 5
    s = ctrl.stats()
    assert s["received"] == 5 and s["messages"] == 5 and s["applied"] == 5 and s["bad"] == 0


BAD_MESSAGES = [
    (msg("/facerig/eyes/xy", 1.0), "wrong_arg_count"),
    (msg("/facerig/eyes/xy", 1.0, 2.0, 3.0), "wrong_arg_count"),
    (msg("/facerig/eyes/x"), "wrong_arg_count"),
    (msg("/facerig/eyes/z"), "wrong_arg_count"),
    (msg("/facerig/eyes/z", 1.0, 2.0, 3.0), "too_many_axes"),
    (msg("/facerig/eyes/xy", "a", 1.0), "wrong_type"),
    (msg("/facerig/eyes/x", "0.5"), "wrong_type"),
    (b"/facerig/eyes/x\x00,T\x00\x00", "wrong_type"),  # a bool is not a number
    (msg("/facerig/eyes/xy", math.nan, 0.0), "not_finite"),
    (msg("/facerig/mouth/y", math.inf), "not_finite"),
    (msg("/facerig/mouth/x", -math.inf), "not_finite"),
    (msg("/facerig/nose/xy", 1.0, 2.0), "unknown_region"),
    (msg("/facerig/eyes/w", 1.0), "unknown_address"),
    (msg("/facerig/eyes", 1.0), "unknown_address"),
    (msg("/other/eyes/x", 1.0), "unknown_address"),
    (msg("/facerig"), "unknown_address"),
    (msg("/facerig/preset/smile"), "no_show"),  # show commands without a show folder
    (msg("/facerig/clip/play", "walk"), "no_show"),
    (msg("/facerig/record/start"), "no_show"),
    (msg("/facerig/cue/go", "1"), "no_show"),
    (msg("/facerig/preset/smile", "slow"), "wrong_type"),  # argument errors come first
    (msg("/facerig/preset/smile", -1.0), "bad_value"),
    (msg("/facerig/preset/save"), "wrong_arg_count"),
    (msg("/facerig/preset/save", 3), "wrong_type"),
    (msg("/facerig/preset/a/b"), "unknown_address"),
    (msg("/facerig/clip/play"), "wrong_arg_count"),
    (msg("/facerig/clip/play", "walk", 2), "wrong_type"),
    (msg("/facerig/clip/speed", math.nan), "not_finite"),
    (msg("/facerig/clip/rewind"), "unknown_address"),
    (msg("/facerig/record/start", "a", "b"), "wrong_arg_count"),
    (msg("/facerig/cue/go", "1", "2"), "wrong_arg_count"),
    (msg("/facerig/cue/load"), "wrong_arg_count"),
    (msg("/facerig/cue/fire", "1"), "unknown_address"),
    (msg("/facerig/source"), "wrong_arg_count"),
    (msg("/facerig/source", "a b"), "bad_value"),
    (msg("/facerig/source", 3), "bad_value"),
    (msg("/facerig/smoothing", -0.5), "bad_smoothing"),
    (msg("/facerig/smoothing", "x"), "wrong_type"),
    (msg("/facerig/smoothing"), "wrong_arg_count"),
    (b"", "malformed"),
    (b"garbage!", "malformed"),
    (b"/facerig/eyes/xy\x00\x00\x00\x00,ff\x00\x00\x00\x00\x00", "malformed"),  # truncated
    (b"/facerig/eyes/x\x00,q\x00\x00\x00\x00\x00\x00", "malformed"),  # unknown type tag
]


@pytest.mark.parametrize("data,reason", BAD_MESSAGES, ids=[f"{i}-{r}" for i, (_, r) in enumerate(BAD_MESSAGES)])
def test_bad_input_is_dropped_and_counted(data, reason):
    ctrl, state = make()
    assert feed(ctrl, data) == []
    s = ctrl.stats()
    assert s["bad_by_reason"] == {reason: 1} and s["bad"] == 1 and s["received"] == 1
    assert "applied" not in s
    assert state.snapshot().applied == 0


class FakeShow:
    """Records ShowTarget calls; names in ``refuse`` raise ShowError as the real show does."""

    def __init__(self, refuse=()):
        self.calls = []
        self.refuse = set(refuse)

    def __getattr__(self, method):
        def call(*args):
            if args and args[0] in self.refuse:
                raise ShowError("unknown_preset", f"no preset {args[0]!r}")
            self.calls.append((method, args))
            return "take-name" if method == "record_start" else None
        return call


SHOW_ROUTES = [
    (msg("/facerig/preset/smile"), ("preset_recall", ("smile", None))),
    (msg("/facerig/preset/smile", 2), ("preset_recall", ("smile", 2.0))),  # an int where a float goes
    (msg("/facerig/preset/smile", 0.5), ("preset_recall", ("smile", 0.5))),
    (msg("/facerig/preset/save", "grin"), ("preset_save", ("grin",))),
    (msg("/facerig/clip/play", "blink"), ("clip_play", ("blink", None))),  # the clip's own loop setting
    (msg("/facerig/clip/play", "blink", 1), ("clip_play", ("blink", True))),
    (msg("/facerig/clip/play", "blink", 0), ("clip_play", ("blink", False))),
    (b"/facerig/clip/play\x00\x00,sT\x00blink\x00\x00\x00", ("clip_play", ("blink", True))),  # OSC true
    (msg("/facerig/clip/stop"), ("clip_stop", ())),
    (msg("/facerig/clip/speed", -0.5), ("clip_speed", (-0.5,))),
    (msg("/facerig/record/start"), ("record_start", ())),
    (msg("/facerig/record/start", "scene1"), ("record_start", ("scene1",))),
    (msg("/facerig/record/stop"), ("record_stop", ())),
    (msg("/facerig/cue/go"), ("cue_go", ())),
    (msg("/facerig/cue/go", "1.50"), ("cue_go", ("1.50",))),  # as QLab's network cues send it
    (msg("/facerig/cue/go", 1.1), ("cue_go", ("1.1",))),  # a float32 1.1 is 1.10000002 on the wire
    (msg("/facerig/cue/go", 12), ("cue_go", ("12",))),
    (msg("/facerig/cue/stop"), ("cue_stop", ())),
    (msg("/facerig/cue/stop", "3"), ("cue_stop", ("3",))),
    (msg("/facerig/cue/resume"), ("cue_resume", ())),
    (msg("/facerig/cue/load", "4"), ("cue_load", ("4",))),
    (msg("/facerig/cue/all_off"), ("all_off", ())),
    (msg("/facerig/cue/reset"), ("reset", ())),
]


@pytest.mark.parametrize("data,call", SHOW_ROUTES, ids=[c[0] + str(i) for i, (_, c) in enumerate(SHOW_ROUTES)])
def test_show_addresses_call_the_show(data, call):
    show = FakeShow()
    state = make_state()
    ctrl = OSCController("127.0.0.1:0", ControllerContext(state, lambda: {}, show=show), {})
    assert feed(ctrl, data) == []
    assert show.calls == [call]
    s = ctrl.stats()
    assert s["show_commands"] == 1 and s["bad"] == 0
    assert state.snapshot().applied == 0  # a show command is not a latent message


def test_what_the_show_refuses_is_counted_under_its_reason(caplog):
    show = FakeShow(refuse={"nope"})
    ctrl = OSCController("127.0.0.1:0", ControllerContext(make_state(), lambda: {}, show=show), {})
    with caplog.at_level(logging.WARNING, logger="facerig.control.source"):
        for _ in range(3):
            feed(ctrl, msg("/facerig/preset/nope"))
    feed(ctrl, msg("/facerig/preset/ok", 1.0))
    assert ctrl.stats()["bad_by_reason"] == {"unknown_preset": 3}
    assert show.calls == [("preset_recall", ("ok", 1.0))]
    assert sum("unknown_preset" in r.getMessage() for r in caplog.records) == 1  # logged once, then counted


def test_a_bundle_mixes_latents_and_show_commands():
    show = FakeShow()
    state = make_state()
    ctrl = OSCController("127.0.0.1:0", ControllerContext(state, lambda: {}, show=show), {})
    bundle = osc.encode_bundle([osc.encode_message("/facerig/eyes/xy", [1.0, 2.0]),
                                osc.encode_message("/facerig/cue/go", ["7"])])
    feed(ctrl, bundle)
    assert show.calls == [("cue_go", ("7",))]
    assert state.snapshot().targets["eyes"] == (1.0, 2.0)


def test_smoothing_sets_the_time_constant():
    ctrl, state = make()
    feed(ctrl, msg("/facerig/smoothing", 0.05))
    assert state.time_constant == pytest.approx(0.05)  # OSC floats are 32-bit
    feed(ctrl, msg("/facerig/smoothing", 0))
    assert state.time_constant == 0.0


def test_source_sets_the_mixer_priority():
    ctrl, state = make()
    feed(ctrl, msg("/facerig/source", "midi"))
    assert state.mixer_status()["mode"] == "priority" and state.mixer_status()["priority"] == ["midi"]
    feed(ctrl, msg("/facerig/source", "latest"))
    assert state.mixer_status()["mode"] == "latest"
    assert ctrl.stats()["bad"] == 0


def test_ping_and_status_reply():
    ctrl, _ = make()
    assert feed(ctrl, msg("/facerig/ping")) == [osc.Message("/facerig/pong", (), None)]
    (reply,) = feed(ctrl, msg("/facerig/status"))
    assert reply.address == "/facerig/status"
    assert json.loads(reply.args[0]) == {"fps": 30.0, "frames": 7}
    assert ctrl.stats()["replies"] == 2


def test_status_with_numpy_values_is_plain_json():
    import numpy as np

    ctrl, _ = make(status=lambda: {"latents": {"eyes": (np.float32(0.5), np.float64(1.0))}, "a": np.arange(2)})
    (reply,) = feed(ctrl, msg("/facerig/status"))
    assert json.loads(reply.args[0]) == {"latents": {"eyes": [0.5, 1.0]}, "a": [0, 1]}


def test_status_that_raises_still_answers():
    def broken():
        raise RuntimeError("boom")

    ctrl, _ = make(status=broken)
    (reply,) = feed(ctrl, msg("/facerig/status"))
    assert "boom" in json.loads(reply.args[0])["error"]


def test_failing_reply_is_counted_not_raised():
    ctrl, _ = make()

    def reply(_):
        raise OSError("gone")

    ctrl.handle_packet(msg("/facerig/ping"), reply)
    assert ctrl.stats()["reply_failed"] == 1


def test_bundle_is_one_atomic_event():
    ctrl, state = make()
    bundle = osc.encode_bundle([
        msg("/facerig/eyes/xy", 1.0, 2.0),
        osc.encode_bundle([msg("/facerig/mouth/x", -1.0)]),
        msg("/facerig/mouth/y", 3),
    ])
    feed(ctrl, bundle)
    snap = state.snapshot()
    assert snap.applied == 1
    assert snap.targets == {"eyes": (1.0, 2.0), "mouth": (-1.0, 3.0)}
    assert ctrl.stats()["messages"] == 3 and ctrl.stats()["applied"] == 1


def test_bad_message_inside_a_bundle_is_counted_and_the_rest_applies():
    ctrl, state = make()
    bundle = osc.encode_bundle([
        msg("/facerig/eyes/x", 1.5),
        msg("/facerig/eyes/y", math.nan),
        msg("/facerig/nose/x", 1.0),
        msg("/facerig/mouth/xy", 0.5, 0.5),
        msg("/facerig/ping"),
    ])
    replies = feed(ctrl, bundle)
    snap = state.snapshot()
    assert snap.applied == 1 and snap.targets == {"eyes": (1.5, 0.0), "mouth": (0.5, 0.5)}
    assert ctrl.stats()["bad_by_reason"] == {"not_finite": 1, "unknown_region": 1}
    assert [r.address for r in replies] == ["/facerig/pong"]


def test_bundle_time_tags_are_ignored_by_default():
    ctrl, state = make()
    feed(ctrl, osc.encode_bundle([msg("/facerig/eyes/x", 2.0)], at=time.time() + 30))
    assert state.snapshot().targets["eyes"] == (2.0, 0.0)


def test_bundle_time_tags_schedule_without_blocking(monkeypatch):
    """A future bundle is handed to the state's schedule; the receive path never sleeps or waits for it."""
    now = [1_000_000.0]
    state = make_state(clock=lambda: now[0])
    ctrl, _ = make(state, bundle_timetags=True)

    me = threading.get_ident()

    def refuse_here(original):
        def wait(*args, **kwargs):
            if threading.get_ident() == me:
                raise AssertionError("the OSC receive path waited instead of scheduling the bundle")
            return original(*args, **kwargs)
        return wait

    with monkeypatch.context() as m:  # every way this thread could wait for the time tag
        m.setattr(time, "sleep", refuse_here(time.sleep))
        for cls, name in ((threading.Event, "wait"), (threading.Condition, "wait"),
                          (threading.Condition, "wait_for")):
            m.setattr(cls, name, refuse_here(getattr(cls, name)))
        feed(ctrl, osc.encode_bundle([msg("/facerig/eyes/xy", 1.0, 1.0)], at=now[0] + 5.0), now=now[0])
        feed(ctrl, osc.encode_bundle([msg("/facerig/mouth/x", 2.0)]), now=now[0])  # immediate
    assert state.snapshot().targets == {"eyes": (0.0, 0.0), "mouth": (2.0, 0.0)}
    now[0] += 5.0
    assert state.snapshot().targets == {"eyes": (1.0, 1.0), "mouth": (2.0, 0.0)}


def test_nested_bundles_with_different_time_tags_become_one_event_each():
    now = [1_000_000.0]
    state = make_state(clock=lambda: now[0])
    ctrl, _ = make(state, bundle_timetags=True)
    bundle = osc.encode_bundle([
        msg("/facerig/eyes/x", 1.0),
        osc.encode_bundle([msg("/facerig/eyes/y", 2.0), msg("/facerig/mouth/x", 3.0)], at=now[0] + 1),
    ], at=now[0] - 1)
    feed(ctrl, bundle, now=now[0])
    assert state.snapshot().targets == {"eyes": (1.0, 0.0), "mouth": (0.0, 0.0)}
    now[0] += 1
    snap = state.snapshot()
    assert snap.targets == {"eyes": (1.0, 2.0), "mouth": (3.0, 0.0)} and snap.applied == 2


def test_time_tags_far_ahead_are_dropped():
    ctrl, state = make(bundle_timetags=True, bundle_max_ahead_s=10)
    feed(ctrl, osc.encode_bundle([msg("/facerig/eyes/x", 1.0)], at=time.time() + 3600))
    assert ctrl.stats()["bad_by_reason"] == {"timetag_too_far": 1}
    assert state.snapshot().applied == 0


def test_fuzzed_packets_never_raise_and_counters_add_up():
    ctrl, state = make()
    rng = random.Random(2024)
    seeds = [
        msg("/facerig/eyes/xy", 0.5, -1.0),
        msg("/facerig/mouth/z", 1, 2.5),
        msg("/facerig/smoothing", 0.01),
        msg("/facerig/ping"),
        osc.encode_bundle([msg("/facerig/eyes/x", 1.0), osc.encode_bundle([msg("/facerig/mouth/y", 2.0)])]),
    ]
    n = 3000
    decoded_packets = decoded_messages = 0
    for _ in range(n):
        data = bytearray(rng.choice(seeds))
        for _ in range(rng.randint(0, 3)):
            pos = rng.randrange(len(data))
            data[pos] = rng.randrange(256) if rng.random() < 0.7 else 0
        if rng.random() < 0.2:
            del data[rng.randrange(len(data)):]
        data = bytes(data)
        try:
            decoded_messages += len(osc.decode_packet(data))
            decoded_packets += 1
        except osc.OSCDecodeError:
            pass
        ctrl.handle_packet(data, lambda _: None)
    s = ctrl.stats()
    assert s["received"] == n
    assert s["bad_by_reason"].get("malformed", 0) == n - decoded_packets
    assert s["messages"] == decoded_messages
    assert s["bad"] - s["bad_by_reason"].get("malformed", 0) <= decoded_messages
    for values in state.snapshot().targets.values():
        assert all(math.isfinite(v) and -4 <= v <= 4 for v in values)


# -- real sockets ---------------------------------------------------------------------------------------
@pytest.fixture
def server():
    ctrl, state = make()
    ctrl.start()
    yield ctrl, state
    ctrl.stop()


def udp_send(addr, data, want_reply=False, timeout=2.0):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(timeout)
        s.sendto(data, addr)
        if want_reply:
            return osc.decode_packet(s.recvfrom(65536)[0])[0]
    return None


def tcp_read_packet(sock, decoder, timeout=2.0):
    sock.settimeout(timeout)
    while True:
        packets = decoder.feed(sock.recv(65536))
        if packets:
            return osc.decode_packet(packets[0])[0]


def test_udp_sets_state_and_clamps(server):
    ctrl, state = server
    udp_send(ctrl.address, msg("/facerig/eyes/xy", 1.0, 12.0))
    assert wait_for(lambda: state.snapshot().targets["eyes"] == (1.0, 4.0))
    assert ctrl.stats()["received"] == 1


def test_udp_bundle_applies_atomically(server):
    ctrl, state = server
    udp_send(ctrl.address, osc.encode_bundle([msg("/facerig/eyes/xy", 1.0, 2.0), msg("/facerig/mouth/xy", 3.0, -1.0)]))
    assert wait_for(lambda: state.snapshot().applied == 1)
    assert state.snapshot().targets == {"eyes": (1.0, 2.0), "mouth": (3.0, -1.0)}


def test_udp_ping_and_status_reply_to_the_sender(server):
    ctrl, _ = server
    assert udp_send(ctrl.address, msg("/facerig/ping"), want_reply=True).address == "/facerig/pong"
    reply = udp_send(ctrl.address, msg("/facerig/status"), want_reply=True)
    assert reply.address == "/facerig/status" and json.loads(reply.args[0])["frames"] == 7


def test_udp_garbage_is_counted_and_the_server_keeps_going(server):
    ctrl, state = server
    for data in (b"", b"\x00" * 7, b"#bundle\x00" + b"\xff" * 40, b"/facerig/eyes/x\x00,f\x00\x00"):
        udp_send(ctrl.address, data)
    udp_send(ctrl.address, msg("/facerig/eyes/x", -1.0))
    assert wait_for(lambda: state.snapshot().targets["eyes"] == (-1.0, 0.0))
    assert wait_for(lambda: ctrl.stats()["received"] == 5)
    assert ctrl.stats()["bad"] == 4


@pytest.mark.parametrize("framing", [osc.SLIP, osc.LENGTH])
def test_tcp_both_framings(server, framing):
    ctrl, state = server
    with socket.create_connection(ctrl.address, timeout=2) as s:
        stream = osc.frame(msg("/facerig/eyes/x", 2.0), framing) + osc.frame(
            osc.encode_bundle([msg("/facerig/mouth/xy", 1.0, 1.0), msg("/facerig/eyes/y", -3.0)]), framing)
        for i in range(0, len(stream), 5):  # arbitrary segmenting must not matter
            s.sendall(stream[i:i + 5])
        s.sendall(osc.frame(msg("/facerig/ping"), framing))
        decoder = osc.StreamDecoder(framing)
        assert tcp_read_packet(s, decoder).address == "/facerig/pong"  # replied in the client's framing
        s.sendall(osc.frame(msg("/facerig/status"), framing))
        reply = tcp_read_packet(s, decoder)
        assert json.loads(reply.args[0]) == {"fps": 30.0, "frames": 7}
    snap = state.snapshot()
    assert snap.targets == {"eyes": (2.0, -3.0), "mouth": (1.0, 1.0)} and snap.applied == 2


def test_tcp_oversize_length_closes_that_connection_only(server):
    ctrl, state = server
    with socket.create_connection(ctrl.address, timeout=2) as s:
        s.sendall(struct.pack(">I", 10_000_000) + b"x" * 100)
        s.settimeout(2)
        assert s.recv(10) == b""  # closed by the server
    assert ctrl.stats()["bad_by_reason"] == {"oversize": 1}
    with socket.create_connection(ctrl.address, timeout=2) as s:
        s.sendall(osc.frame_slip(msg("/facerig/eyes/x", 1.0)))
        assert wait_for(lambda: state.snapshot().targets["eyes"] == (1.0, 0.0))


def test_tcp_connections_are_bounded():
    ctrl, state = make(max_connections=2)
    ctrl.start()
    try:
        a = socket.create_connection(ctrl.address, timeout=2)
        b = socket.create_connection(ctrl.address, timeout=2)
        assert wait_for(lambda: ctrl.stats().get("tcp_connections") == 2)
        c = socket.create_connection(ctrl.address, timeout=2)
        c.settimeout(2)
        try:
            assert c.recv(10) == b""
        except ConnectionResetError:
            pass
        assert wait_for(lambda: ctrl.stats().get("tcp_refused") == 1)
        a.close()
        c.close()
        b.sendall(osc.frame_length_prefixed(msg("/facerig/mouth/x", 1.0)))
        assert wait_for(lambda: state.snapshot().targets["mouth"] == (1.0, 0.0))
        b.close()
    finally:
        ctrl.stop()


def test_stop_wakes_every_loop_even_with_a_client_connected(monkeypatch):
    """stop() ends the UDP loop, the accept loop and an idle client's connection by waking them (an
    empty datagram, a connection to itself, a socket shutdown), not by their socket timeouts: with
    those set to an hour, only the wake-ups can end the threads before the hang guard."""
    monkeypatch.setattr("facerig_controllers.osc.POLL_S", 3600.0)
    ctrl, _ = make()
    ctrl.start()
    s = socket.create_connection(ctrl.address, timeout=2)
    try:
        assert wait_for(lambda: len(ctrl._conns) == 1 and all(t.is_alive() for t in ctrl._conns.values()))
        threads = [*ctrl._threads, *ctrl._conns.values()]
        assert len(threads) == 3 and all(t.is_alive() for t in threads)
        returns(ctrl.stop, what="OSCController.stop with a client connected")
        assert wait_for(lambda: not any(t.is_alive() for t in threads))
        assert not ctrl._conns
    finally:
        s.close()


def test_udp_only_option():
    ctrl, state = make(tcp=False)
    ctrl.start()
    try:
        udp_send(ctrl.address, msg("/facerig/eyes/x", 1.0))
        assert wait_for(lambda: state.snapshot().applied == 1)
        assert len(ctrl._threads) == 1
    finally:
        ctrl.stop()


def test_bind_failure_names_the_address_and_flag():
    ctrl, _ = make()
    ctrl.start()
    try:
        host, port = ctrl.address
        other = OSCController(f"{host}:{port}", ControllerContext(make_state()))
        with pytest.raises(FacerigError, match=rf"127\.0\.0\.1:{port}.*--osc"):
            other.start()
    finally:
        ctrl.stop()


@pytest.mark.parametrize("endpoint", ["nonsense", "127.0.0.1:99999", "no.such.host.invalid:9000"])
def test_bad_endpoint_is_one_clear_error(endpoint):
    with pytest.raises(FacerigError, match="--osc"):
        OSCController(endpoint, ControllerContext(make_state())).start()


@pytest.mark.parametrize("option,value,message", [
    ("max_packet", 1 << 30, "max_packet: .* must be 16 to 16777216"),
    ("max_packet", 8, "max_packet"),
    ("max_connections", 100_000, "max_connections"),
    ("rcvbuf", 1 << 40, "rcvbuf"),
])
def test_settings_that_raise_what_a_sender_can_make_facerig_hold_have_upper_bounds(option, value, message):
    with pytest.raises(ValueError, match=message):
        make(**{option: value})


def test_an_idle_tcp_client_is_closed_and_its_slot_freed(monkeypatch):
    monkeypatch.setattr("facerig_controllers.osc.POLL_S", 0.05)
    ctrl, state = make(max_connections=1, tcp_idle_s=0.3)
    ctrl.start()
    try:
        idle = socket.create_connection(ctrl.address, timeout=2)
        assert wait_for(lambda: ctrl.stats().get("tcp_idle_closed") == 1)
        idle.settimeout(2)
        assert idle.recv(10) == b""  # facerig closed it
        idle.close()
        busy = socket.create_connection(ctrl.address, timeout=2)  # the one slot is free again
        busy.sendall(osc.frame_length_prefixed(msg("/facerig/mouth/x", 1.0)))
        assert wait_for(lambda: state.snapshot().targets["mouth"] == (1.0, 0.0))
        busy.close()
    finally:
        ctrl.stop()


class _Sent:
    def __init__(self) -> None:
        self.sent: list[tuple[bytes, object]] = []

    def sendto(self, data: bytes, peer: object) -> None:
        self.sent.append((data, peer))


def test_a_udp_reply_beyond_loopback_is_at_most_a_few_times_its_request():
    ctrl, _ = make(udp_reply_factor=8)
    big = osc.encode_message("/facerig/status", ["x" * 5000])  # a /facerig/status reply is several KB
    far, near = _Sent(), _Sent()
    ctrl._udp_reply(far, ("192.0.2.7", 9000), 24, big)
    ctrl._udp_reply(near, ("127.0.0.1", 9000), 24, big)
    assert near.sent == [(big, ("127.0.0.1", 9000))]  # loopback: anything
    (data, peer), = far.sent
    assert len(data) <= 8 * 24 and peer == ("192.0.2.7", 9000)
    (m,) = osc.decode_packet(data)
    assert m.address == "/facerig/status" and "ask over TCP" in json.loads(m.args[0])["error"]
    assert ctrl.stats()["reply_too_large"] == 1
    small = _Sent()
    ctrl._udp_reply(small, ("192.0.2.7", 9000), 24, b"y" * 100)  # within 8 x 24
    assert small.sent == [(b"y" * 100, ("192.0.2.7", 9000))]


def test_an_allow_list_drops_other_senders_and_counts_them():
    ctrl, state = make(allow=["10.0.0.0/8"])
    ctrl.start()
    try:
        udp_send(ctrl.address, msg("/facerig/mouth/x", 1.0))
        assert wait_for(lambda: ctrl.stats().get("bad_by_reason", {}).get("not_allowed") == 1)
        c = socket.create_connection(ctrl.address, timeout=2)  # TCP from 127.0.0.1: closed at once
        c.settimeout(2)
        try:
            assert c.recv(10) == b""
        except ConnectionResetError:
            pass
        c.close()
        assert wait_for(lambda: ctrl.stats()["bad_by_reason"]["not_allowed"] == 2)
        assert state.snapshot().targets["mouth"] == (0.0, 0.0)
    finally:
        ctrl.stop()
    ctrl, state = make(allow=["127.0.0.1", "192.168.1.0/24"])
    ctrl.start()
    try:
        udp_send(ctrl.address, msg("/facerig/mouth/x", 1.0))
        assert wait_for(lambda: state.snapshot().targets["mouth"] == (1.0, 0.0))
    finally:
        ctrl.stop()
    with pytest.raises(ValueError):
        make(allow=["not-an-address"])


@pytest.mark.skipif(__import__("facerig.control.source", fromlist=["x"]).SO_RXQ_OVFL is None,
                    reason="SO_RXQ_OVFL is Linux's")
def test_datagrams_the_kernel_dropped_for_a_full_buffer_are_counted():
    ctrl, _ = make(rcvbuf=4096, receive="thread")  # this test reads the socket itself
    ctrl._open()
    try:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        packet = msg("/facerig/eyes/xy", 1.0, 2.0)
        for _ in range(500):  # far more than a 4 KiB buffer holds: nobody reads yet
            tx.sendto(packet, ctrl.address)
        ctrl._udp.settimeout(0.2)
        got = 0
        with pytest.raises(TimeoutError):
            while True:
                ctrl.recv_datagram(ctrl._udp, 65536)
                got += 1
        tx.sendto(packet, ctrl.address)  # the next datagram carries the count of those dropped before it
        ctrl.recv_datagram(ctrl._udp, 65536)
        tx.close()
        assert got + 1 + ctrl.stats()["kernel_dropped"] == 501
        assert ctrl.stats()["kernel_dropped"] > 0
    finally:
        ctrl._close()
