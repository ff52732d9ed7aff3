"""ZeroMQ control in: message handling from frames, then real SUB and PULL sockets on 127.0.0.1."""

import json
import subprocess
import sys

import msgpack
import pytest
import zmq

from facerig.control.source import ControllerContext
from facerig.control.state import ControlState, SmoothingConfig
from facerig.errors import FacerigError
from facerig_controllers.zmq_control import ZMQPullController, ZMQSubController
from waiting import returns, wait_for

BOUNDS = {"eyes": [[-4, 4], [-4, 4]], "mouth": [[-4, 4], [-4, 4]]}


def make(cls=ZMQPullController, endpoint="tcp://127.0.0.1:*", **options):
    state = ControlState(BOUNDS, SmoothingConfig(time_constant=0))
    return cls(endpoint, ControllerContext(state), options), state


def stop_releases_everything(ctrl):
    """stop() returns (under the hang guard: a ZeroMQ context whose sockets linger blocks term() for
    good), the receive thread ends, and the endpoint can be bound again."""
    address = ctrl.address
    returns(ctrl.stop, what=f"{ctrl.name}.stop")
    assert wait_for(lambda: not any(t.is_alive() for t in ctrl._threads))
    assert ctrl._sock is None and ctrl._zctx is None
    again, _ = make(type(ctrl), address)
    again.start()
    again.stop()


def test_module_import_does_not_import_zmq():
    code = "import sys, facerig_controllers.zmq_control, facerig_controllers.osc; print('zmq' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


# -- from frames (no sockets) ---------------------------------------------------------------------------
def test_json_and_msgpack_apply_with_seq_and_t():
    ctrl, state = make()
    ctrl.handle_message([b'{"eyes": [0.5, -1.0], "mouth": [2.0, 0.0], "seq": 17, "t": 1765564800.123}'])
    snap = state.snapshot()
    assert snap.targets == {"eyes": (0.5, -1.0), "mouth": (2.0, 0.0)}
    assert snap.control_seq == 17 and snap.control_t == 1765564800.123
    ctrl.handle_message([msgpack.packb({"mouth": [9.0], "seq": 18})])  # clamped, fewer axes
    snap = state.snapshot()
    assert snap.targets["mouth"] == (4.0, 0.0) and snap.control_seq == 18 and snap.applied == 2
    assert ctrl.stats() == {"bad": 0, "bad_by_reason": {}, "received": 2, "applied": 2}


def test_smoothing_message():
    ctrl, state = make()
    ctrl.handle_message([b'{"smoothing": 0.05}'])
    assert state.time_constant == 0.05 and state.snapshot().applied == 0


@pytest.mark.parametrize("parts,reason", [
    ([b'{"eyes": [1]}', b"x"], "multipart"),
    ([], "multipart"),
    ([b"[1]"], "not_object"),
    ([b"\xc1\xc1"], "malformed"),
    ([b'{"nose": [1]}'], "unknown_region"),
    ([b'{"eyes": [1, 2, 3]}'], "too_many_axes"),
    ([b'{"eyes": ["a"]}'], "wrong_type"),
    ([b'{"eyes": [NaN]}'], "not_finite"),
    ([b'{"eyes": [1], "seq": 2.5}'], "bad_seq"),
    ([b'{"eyes": [1], "t": Infinity}'], "bad_t"),
    ([b"{" + b" " * 70_000 + b"}"], "oversize"),
])
def test_bad_messages_are_dropped_whole_and_counted(parts, reason):
    ctrl, state = make()
    ctrl.handle_message(parts)
    assert ctrl.stats()["bad_by_reason"] == {reason: 1}
    assert state.snapshot().applied == 0 and state.snapshot().targets["eyes"] == (0.0, 0.0)


# -- real sockets ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("receive", ["process", "thread"])
def test_pull_receives_json_and_msgpack(receive):
    """In a receive process (the default) messages that come together may be merged into one event: the
    newest value per axis and the newest message's seq and t, as the mixer would have kept anyway."""
    ctrl, state = make(ZMQPullController, receive=receive)
    ctrl.start()
    ctx = zmq.Context()
    push = ctx.socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 0)
    try:
        assert ctrl.address.startswith("tcp://127.0.0.1:")
        push.connect(ctrl.address)
        push.send(json.dumps({"eyes": [1.0, 2.0], "seq": 5}).encode())
        push.send_multipart([b"{}", b"{}"])
        push.send(b"not an object")
        push.send(msgpack.packb({"mouth": [-1.5, 7.0], "seq": 6, "t": 123.0}))
        assert wait_for(lambda: state.snapshot().targets == {"eyes": (1.0, 2.0), "mouth": (-1.5, 4.0)})
        snap = state.snapshot()
        assert 1 <= snap.applied <= 2
        assert snap.control_seq == 6 and snap.control_t == 123.0
        assert wait_for(lambda: ctrl.stats()["received"] == 4)
        assert ctrl.stats()["bad_by_reason"] == {"multipart": 1, "malformed": 1}
    finally:
        push.close()
        ctx.destroy(linger=0)
        stop_releases_everything(ctrl)


def test_sub_is_subscribed_to_everything():
    ctrl, state = make(ZMQSubController)
    ctrl.start()
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.setsockopt(zmq.LINGER, 0)
    try:
        pub.connect(ctrl.address)
        # PUB drops until the subscription has travelled: resend until it lands (no fixed sleep).
        assert wait_for(lambda: state.snapshot().targets["eyes"] == (-2.0, 0.5),
                        action=lambda: pub.send(b'{"eyes": [-2.0, 0.5]}'))
    finally:
        pub.close()
        ctx.destroy(linger=0)
        stop_releases_everything(ctrl)


@pytest.mark.parametrize("cls,flag", [(ZMQSubController, "--zmq-in"), (ZMQPullController, "--zmq-pull")])
def test_address_in_use_is_one_clear_error(cls, flag):
    first, _ = make(cls)
    first.start()
    try:
        second, _ = make(cls, first.address)
        with pytest.raises(FacerigError, match=flag) as info:
            second.start()
        assert first.address in str(info.value) and "\n" not in str(info.value)
    finally:
        first.stop()


@pytest.mark.parametrize("endpoint", ["nonsense", "tcp://127.0.0.1:99999", "tcp://127.0.0.1", "bogus://x:1"])
def test_bad_endpoint_is_one_clear_error(endpoint):
    ctrl, _ = make(ZMQPullController, endpoint)
    with pytest.raises(FacerigError, match=r"zmq_pull: cannot bind .*--zmq-pull"):
        ctrl.start()


def test_default_endpoints():
    assert make(ZMQSubController, None)[0].endpoint == "tcp://127.0.0.1:5557"
    assert make(ZMQPullController, None)[0].endpoint == "tcp://127.0.0.1:5558"


# -- the receive process (receive = "process", the default) ---------------------------------------------
def test_the_receive_process_merges_values_and_forwards_smoothing():
    from facerig.control.receive import Gatherer, decode_batch, encode_batch
    from facerig_controllers.zmq_receive import take

    g = Gatherer()
    dims = {"eyes": 2, "mouth": 2}
    take(g, [b'{"eyes": [1, 2], "seq": 1}'], dims, 65536, 10.0)
    take(g, [b'{"eyes": [3], "seq": 2, "t": 9.5}'], dims, 65536, 11.0)
    take(g, [b'{"smoothing": 0.2}'], dims, 65536, 12.0)
    take(g, [b"{}", b"{}"], dims, 65536, 13.0)
    take(g, [b'{"nose": [1]}'], dims, 65536, 14.0)
    ctrl, state = make()
    ctrl.apply_batch(decode_batch(encode_batch(g.batch())))
    snap = state.snapshot()
    assert snap.targets["eyes"] == (3.0, 2.0) and snap.control_seq == 2 and snap.control_t == 9.5
    assert state.time_constant == 0.2
    s = ctrl.stats()
    assert s["received"] == 5 and s["coalesced"] == 1 and s["applied"] == 1
    assert s["bad_by_reason"] == {"multipart": 1, "unknown_region": 1}


def test_a_receive_process_that_dies_binds_its_port_again():
    import os
    import signal

    ctrl, state = make(ZMQPullController)
    ctrl.start()
    ctx = zmq.Context()
    push = ctx.socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 0)
    try:
        os.kill(ctrl._receiver.pid, signal.SIGKILL)
        assert wait_for(lambda: ctrl.stats().get("process_restarts") == 1)
        push.connect(ctrl.address)  # the same endpoint as before
        assert wait_for(lambda: state.snapshot().targets["mouth"] == (1.0, 0.0),
                        action=lambda: push.send(b'{"mouth": [1]}'))
    finally:
        push.close()
        ctx.destroy(linger=0)
        stop_releases_everything(ctrl)
