"""VMC and Live Link Face received in a receive process: the same result as on the server's thread, a
flood merged and counted over a real socket, a dead process started again."""

from __future__ import annotations

import os
import signal
import socket

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from facerig.control.receive import Gatherer, decode_batch, encode_batch
from facerig.control.source import ControllerContext
from facerig.control.state import ControlState, SmoothingConfig
from facerig.wire import livelink, osc
from facerig.wire.arkit_map import default_mapping
from facerig_controllers.avatar_receive import AvatarReader, AvatarSettings
from facerig_controllers.livelink import LiveLinkController
from facerig_controllers.vmc import VMCController
from waiting import wait_for

BOUNDS = {"eyes": [[-4, 4], [-4, 4]], "mouth": [[-4, 4], [-4, 4]]}
MAPPING = default_mapping({"eyes": 2, "mouth": 2})
COMPARED = ("received", "frames", "bones", "head_bones", "root", "ignored", "no_face", "unknown_blendshapes")


def make(cls, **options):
    state = ControlState(BOUNDS, SmoothingConfig(time_constant=0))
    return cls("127.0.0.1:0", ControllerContext(state), {"arkit_mapping": MAPPING, **options}), state


def m(address, *args):
    return osc.encode_message(address, list(args))


def through_process(cls, packets, cuts):
    """Datagrams through a real socket into AvatarReader -> batches (cut where ``cuts`` says) -> bytes ->
    the server's controller."""
    server, state = make(cls, receive="process")
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    reader = AvatarReader(rx, AvatarSettings(cls.__module__, cls.__name__, "127.0.0.1:0", {"arkit_mapping": MAPPING},
                                             state.region_dims))
    g = Gatherer()
    try:
        for i, packet in enumerate(packets):
            tx.sendto(packet, rx.getsockname())
            assert wait_for(lambda: _readable(rx))
            reader.drain(g)
            if i in cuts:
                server.apply_batch(decode_batch(encode_batch(g.batch())))
        server.apply_batch(decode_batch(encode_batch(g.batch())))
    finally:
        tx.close()
        reader.close()
    return server, state


def _readable(sock) -> bool:
    import select

    return bool(select.select([sock], [], [], 0)[0])


def on_thread(cls, packets):
    ctrl, state = make(cls, receive="thread")
    for packet in packets:
        if packet:  # as the thread's loop does: an empty datagram is its wake-up
            ctrl.handle_packet(packet)
    return ctrl, state


_value = st.floats(0, 1, width=32)
_vmc = st.one_of(
    st.builds(lambda n, v: m("/VMC/Ext/Blend/Val", n, v), st.sampled_from(["JawOpen", "EyeBlinkLeft", "MouthSmileLeft",
                                                                            "Nope"]), _value),
    st.just(m("/VMC/Ext/Blend/Apply")),
    st.builds(lambda y: m("/VMC/Ext/Bone/Pos", "Head", 0.0, 0.0, 0.0, 0.0, float(y), 0.0, 1.0), _value),
    st.builds(lambda t: m("/VMC/Ext/T", t), _value), st.just(m("/VMC/Ext/OK", 1)),
)
_vmc_packet = st.one_of(
    _vmc, st.builds(lambda ms: osc.encode_bundle(ms, None), st.lists(_vmc, min_size=1, max_size=4)),
    st.builds(lambda b, n: b[:n], st.just(m("/VMC/Ext/Blend/Val", "JawOpen", 0.5)), st.integers(1, 20)),  # cut short
)
_ll_packet = st.one_of(
    st.builds(lambda vs, f: livelink.encode(vs, subject="iPhone", frame=f), st.lists(_value, min_size=61, max_size=61),
              st.integers(0, 1000)),
    st.builds(lambda n: livelink.encode(np.zeros(61, np.float32), subject="x")[:n], st.integers(0, 60)),
)
SETTINGS = settings(max_examples=40, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(st.lists(_vmc_packet, max_size=12), st.sets(st.integers(0, 12)))
def test_vmc_through_the_receive_process_ends_where_the_thread_path_ends(packets, cuts):
    _same_ending(VMCController, packets, cuts)


@SETTINGS
@given(st.lists(_ll_packet, max_size=8), st.sets(st.integers(0, 8)))
def test_live_link_through_the_receive_process_ends_where_the_thread_path_ends(packets, cuts):
    _same_ending(LiveLinkController, packets, cuts)


def _same_ending(cls, packets, cuts):
    """The same targets, head pose, counts and state fields (only the number of events differs)."""
    a, sa = on_thread(cls, packets)
    b, sb = through_process(cls, packets, cuts)
    assert sb.snapshot().targets == sa.snapshot().targets
    assert np.allclose(sb.snapshot().head, sa.snapshot().head)
    da, db = a.stats(), b.stats()
    assert {k: db.get(k, 0) for k in COMPARED} == {k: da.get(k, 0) for k in COMPARED}
    assert db["bad_by_reason"] == da["bad_by_reason"]
    if packets:
        assert {k: db.get(k) for k in a.state_stats()} == a.state_stats()


def test_a_flood_over_a_real_socket_is_merged_and_every_datagram_accounted_for():
    ctrl, state = make(LiveLinkController)
    ctrl.start()
    try:
        assert ctrl._receiver is not None and ctrl._receiver.pid
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for i in range(2000):
            tx.sendto(livelink.encode(np.full(61, i / 4000, np.float32), subject="flood", frame=i), ctrl.address)
        carriers = []  # one more datagram now and then: it carries the kernel's count of those dropped before it

        def carry() -> None:
            if len(carriers) < 200:
                tx.sendto(livelink.encode(np.zeros(61, np.float32), subject="flood"), ctrl.address)
                carriers.append(1)

        assert wait_for(lambda: ctrl.stats().get("received", 0) + ctrl.stats().get("kernel_dropped", 0)
                        == 2000 + len(carriers), action=carry, poll_s=0.05)
        tx.close()
        s = ctrl.stats()
        assert s["frames"] == s["received"]
        assert s["subject"] == "flood"  # the process's state fields reach the server's status
        assert s["applied"] < s["received"]  # merged: fewer events than datagrams
    finally:
        ctrl.stop()


def test_a_receive_process_that_dies_is_started_again_and_counted():
    ctrl, state = make(VMCController)
    ctrl.start()
    try:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        os.kill(ctrl._receiver.pid, signal.SIGKILL)
        assert wait_for(lambda: ctrl.stats().get("process_restarts") == 1)
        bundle = osc.encode_bundle([m("/VMC/Ext/Blend/Val", "JawOpen", 1.0), m("/VMC/Ext/Blend/Apply")], None)
        before = state.snapshot().targets["mouth"]
        assert wait_for(lambda: state.snapshot().targets["mouth"] != before,
                        action=lambda: tx.sendto(bundle, ctrl.address))
        tx.close()
    finally:
        ctrl.stop()
