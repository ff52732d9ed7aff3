"""VMC and Live Link Face in, from bytes: what moves the face, what waits, what is counted; then one real
UDP socket each."""

import socket

import numpy as np
import pytest
from avatar_bus import unity_euler

from facerig.control.source import ControllerContext
from facerig.control.state import ControlState, SmoothingConfig
from facerig.errors import FacerigError
from facerig.wire import arkit, livelink, osc
from facerig.wire.arkit_map import default_mapping
from facerig_controllers.livelink import LiveLinkController
from facerig_controllers.vmc import VMCController
from waiting import wait_for

BOUNDS = {"eyes": [[-4, 4], [-4, 4]], "mouth": [[-4, 4], [-4, 4]]}
MAPPING = default_mapping({"eyes": 2, "mouth": 2})


def make(cls, **options):
    state = ControlState(BOUNDS, SmoothingConfig(time_constant=0))
    return cls("127.0.0.1:0", ControllerContext(state), options), state


def m(address, *args):
    return osc.encode_message(address, list(args))


def expected(**values):
    c = np.zeros(arkit.COUNT)
    for name, v in values.items():
        c[arkit.index(name)] = v
    return {k: tuple(v) for k, v in MAPPING.to_latents(c).items()}


def close(a, b):
    return all(np.allclose(a[k], b[k]) for k in b)


# -- VMC --------------------------------------------------------------------------------------------------
def test_blend_values_wait_for_apply_across_datagrams_in_every_spelling():
    ctrl, state = make(VMCController)
    ctrl.handle_packet(m("/VMC/Ext/Blend/Val", "jawOpen", 0.5))
    ctrl.handle_packet(m("/VMC/Ext/Blend/Val", "EyeBlinkLeft", 1.0))  # UpperCamel
    ctrl.handle_packet(m("/VMC/Ext/Blend/Val", "eyeBlink_R", 1.0))  # ARKit's raw string
    assert state.snapshot().applied == 0 and ctrl.stats()["pending"] == 3  # half a frame: nothing moves
    ctrl.handle_packet(m("/VMC/Ext/Blend/Apply"))
    snap = state.snapshot()
    assert snap.applied == 1 and close(snap.targets, expected(jawOpen=0.5, eyeBlinkLeft=1, eyeBlinkRight=1))
    # The next frame sends only what changed: the rest stays where it was (the avatar's state persists).
    ctrl.handle_packet(osc.encode_bundle([m("/VMC/Ext/Blend/Val", "jawopen", 0.0), m("/VMC/Ext/Blend/Apply")]))
    assert close(state.snapshot().targets, expected(eyeBlinkLeft=1, eyeBlinkRight=1))
    st = ctrl.stats()
    assert st["frames"] == 2 and st["bad"] == 0 and st["pending"] == 0 and st["names"] == "arkit"


def test_a_reference_senders_bundle_root_bones_every_value_apply_ok_and_t():
    ctrl, state = make(VMCController)
    values = np.random.default_rng(3).uniform(0, 1, arkit.COUNT)
    frame = [m("/VMC/Ext/Root/Pos", "root", 0.0, 0.9, 0.0, 0.0, 0.0, 0.0, 1.0),
             m("/VMC/Ext/Bone/Pos", "Hips", 0.0, 0.9, 0.0, 0.0, 0.0, 0.0, 1.0),
             m("/VMC/Ext/Bone/Pos", "Neck", 0.0, 0.1, 0.0, *unity_euler(0, -10, 0)),
             m("/VMC/Ext/Bone/Pos", "Head", 0.0, 0.1, 0.0, *unity_euler(-15, -10, 0)),
             *[m("/VMC/Ext/Blend/Val", arkit.spell(i, "UpperCamel"), float(v)) for i, v in enumerate(values)],
             m("/VMC/Ext/Blend/Val", "A", 1.0),  # VRM presets beside Perfect Sync: ignored
             m("/VMC/Ext/Blend/Apply"), m("/VMC/Ext/OK", 1, 3, 0, 1), m("/VMC/Ext/T", 12.25),
             m("/VMC/Ext/Cam", "Camera", 0.0), m("/VMC/Ext/Hmd/Pos", "hmd", 0.0)]
    ctrl.handle_packet(osc.encode_bundle(frame))
    snap = state.snapshot()
    want = {k: tuple(v) for k, v in MAPPING.to_latents(values.astype(np.float32)).items()}
    assert close(snap.targets, want)
    assert snap.head == pytest.approx((20.0, 15.0, 0.0), abs=1e-3)  # Neck and Head composed
    st = ctrl.stats()
    assert (st["sender_ok"], st["sender_time"], st["root"], st["bones"], st["head_bones"]) == (1, 12.25, 1, 1, 2)
    assert st["ignored"] == 2 and st["bad"] == 0 and st["applied"] == 1


def test_vrm_presets_drive_the_face_when_no_arkit_names_come():
    ctrl, state = make(VMCController)
    ctrl.handle_packet(osc.encode_bundle([m("/VMC/Ext/Blend/Val", "Blink", 1.0), m("/VMC/Ext/Blend/Val", "A", 1.0),
                                          m("/VMC/Ext/Blend/Val", "MyClip", 1.0), m("/VMC/Ext/Blend/Apply")]))
    assert close(state.snapshot().targets, expected(eyeBlinkLeft=1, eyeBlinkRight=1, jawOpen=0.8))
    assert ctrl.stats()["names"] == "vrm" and ctrl.stats()["unknown_blendshapes"] == 1


@pytest.mark.parametrize("data, reason", [
    (m("/VMC/Ext/Blend/Val", "jawOpen", 1), "wrong_type"),  # an int is not a float
    (m("/VMC/Ext/Blend/Val", 3.0, 1.0), "wrong_type"),
    (m("/VMC/Ext/Blend/Val", "jawOpen"), "wrong_arg_count"),
    (m("/VMC/Ext/Blend/Val", "jawOpen", float("nan")), "not_finite"),
    (m("/VMC/Ext/Bone/Pos", "Head", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), "wrong_arg_count"),
    (m("/VMC/Ext/Bone/Pos", "Head", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), "bad_value"),
    (m("/VMC/Ext/Bone/Pos", "Head", "x", 0.0, 0.0, 0.0, 0.0, 0.0, 1.0), "wrong_type"),
    (m("/VMC/Ext/Root/Pos", "root", 0, 0, 0, 0, 0, 0, 1), "wrong_type"),
    (m("/VMC/Ext/OK", 1.0), "wrong_type"),
    (m("/VMC/Ext/T", "now"), "wrong_type"),
    (b"/VMC\0\0\0\0,f\0\0", "malformed"),
])
def test_wrong_types_and_malformed_datagrams_are_counted_and_the_rest_applies(data, reason):
    ctrl, state = make(VMCController)
    ctrl.handle_packet(osc.encode_bundle([data, m("/VMC/Ext/Blend/Val", "mouthSmileLeft", 1.0),
                                          m("/VMC/Ext/Blend/Apply")]) if reason != "malformed" else data)
    st = ctrl.stats()
    assert st["bad_by_reason"] == {reason: 1}
    if reason != "malformed":
        assert close(state.snapshot().targets, expected(mouthSmileLeft=1))


def test_a_head_bone_alone_moves_the_head_at_once_and_values_are_clamped():
    ctrl, state = make(VMCController)
    ctrl.handle_packet(m("/VMC/Ext/Bone/Pos", "Head", 0.0, 0.0, 0.0, *unity_euler(0, -90, 0)))
    assert state.snapshot().head == pytest.approx((45.0, 0.0, 0.0))  # bounded to +-45 degrees of yaw
    ctrl.handle_packet(osc.encode_bundle([m("/VMC/Ext/Blend/Val", "jawOpen", 7.0), m("/VMC/Ext/Blend/Apply")]))
    assert close(state.snapshot().targets, expected(jawOpen=1.0))


def test_vmc_over_a_real_udp_socket():
    ctrl, state = make(VMCController)
    ctrl.start()
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(osc.encode_bundle([m("/VMC/Ext/Blend/Val", "jawOpen", 1.0), m("/VMC/Ext/Blend/Apply")]),
                     ctrl.address)
            assert wait_for(lambda: state.snapshot().applied == 1)
        assert close(state.snapshot().targets, expected(jawOpen=1.0))
    finally:
        ctrl.stop()


def test_a_busy_port_is_one_clear_error():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        ctrl = VMCController(f"127.0.0.1:{port}", ControllerContext(ControlState(BOUNDS)))
        with pytest.raises(FacerigError, match=f"127.0.0.1:{port}.*--vmc"):
            ctrl.start()


# -- Live Link Face -----------------------------------------------------------------------------------------
def packet(head=(0.0, 0.0, 0.0), subject="iPhone", **values):
    v = np.zeros(61, np.float32)
    for name, x in values.items():
        v[arkit.index(name)] = x
    v[52:55] = head
    return livelink.encode(v, subject=subject)


def test_live_link_packets_move_the_face_and_the_head():
    ctrl, state = make(LiveLinkController)
    ctrl.handle_packet(packet(head=(np.radians(20), np.radians(-10), np.radians(5)), jawOpen=1.0, mouthSmileRight=0.4))
    snap = state.snapshot()
    assert close(snap.targets, expected(jawOpen=1.0, mouthSmileRight=0.4))
    assert snap.head == pytest.approx((20.0, -10.0, 5.0), abs=1e-3)
    ctrl.handle_packet(livelink.encode(None, subject="iPhone"))  # no face: the face holds
    assert state.snapshot().applied == 1 and close(state.snapshot().targets, expected(jawOpen=1.0, mouthSmileRight=0.4))
    st = ctrl.stats()
    assert (st["frames"], st["no_face"], st["bad"], st["subject"]) == (1, 1, 0, "iPhone")


def eyes_packet(left, right, **values):
    """A packet with eye rotations (yaw, pitch in degrees) and, optionally, eyeLook coefficients."""
    v = np.zeros(61, np.float32)
    for name, x in values.items():
        v[arkit.index(name)] = x
    v[55:61] = np.radians([left[0], left[1], 0.0, right[0], right[1], 0.0])
    return livelink.encode(v, subject="iPhone")


def test_live_link_eye_rotations_move_the_gaze_when_the_packet_has_no_eye_look_coefficients():
    ctrl, state = make(LiveLinkController)
    # Both eyes 45 degrees towards the subject's left: out for the left eye, in for the right.
    ctrl.handle_packet(eyes_packet((45.0, 0.0), (45.0, 0.0)))
    assert close(state.snapshot().targets, expected(eyeLookOutLeft=1.0, eyeLookInRight=1.0))
    assert state.snapshot().targets["eyes"][0] == pytest.approx(1.6)  # the default mapping's gaze extreme
    # Half-way down and to the subject's right.
    ctrl.handle_packet(eyes_packet((-22.5, -22.5), (-22.5, -22.5)))
    assert close(state.snapshot().targets, expected(eyeLookInLeft=0.5, eyeLookOutRight=0.5, eyeLookDownLeft=0.5,
                                                    eyeLookDownRight=0.5))
    # The packet's own eyeLook coefficients win in "auto": the rotations are not read then.
    ctrl.handle_packet(eyes_packet((45.0, 0.0), (45.0, 0.0), eyeLookInLeft=0.2, eyeLookOutRight=0.2))
    assert close(state.snapshot().targets, expected(eyeLookInLeft=0.2, eyeLookOutRight=0.2))
    assert ctrl.stats()["gaze_from_rotations"] == 2


@pytest.mark.parametrize(("gaze", "x"), [("coefficients", -0.32), ("rotations", 1.6)])
def test_live_link_gaze_option_picks_the_coefficients_or_the_rotations(gaze, x):
    ctrl, state = make(LiveLinkController, gaze=gaze)
    ctrl.handle_packet(eyes_packet((45.0, 0.0), (45.0, 0.0), eyeLookInLeft=0.2, eyeLookOutRight=0.2))
    assert state.snapshot().targets["eyes"][0] == pytest.approx(x)


def test_live_link_gaze_option_is_checked():
    with pytest.raises(ValueError, match="gaze"):
        make(LiveLinkController, gaze="eyes")


def test_bad_live_link_packets_are_counted_by_reason():
    ctrl, state = make(LiveLinkController, subject="iPhone")
    good = packet(jawOpen=1.0)
    nan = np.zeros(61, np.float32)
    nan[3] = np.nan
    for data in (good[:-1], good + b"\0\0\0\0", b"\x05\0\0\0" + good[4:], livelink.encode(nan, subject="iPhone"),
                 packet(subject="other", jawOpen=1.0)):
        ctrl.handle_packet(data)
    assert state.snapshot().applied == 0
    assert ctrl.stats()["bad_by_reason"] == {"wrong_length": 2, "wrong_version": 1, "not_finite": 1,
                                             "other_subject": 1}


@pytest.mark.skipif(__import__("facerig.control.source", fromlist=["x"]).SO_RXQ_OVFL is None,
                    reason="SO_RXQ_OVFL is Linux's")
@pytest.mark.parametrize("cls", [VMCController, LiveLinkController])
def test_datagrams_the_kernel_dropped_are_counted_by_the_receive_loop(cls):
    """Its own loop reads the kernel's drop count (it read none before: ``kernel_dropped`` said 0 however
    many a flood cost): received + kernel_dropped = sent."""
    import threading

    ctrl, _ = make(cls, rcvbuf=4096)
    ctrl._open()
    packet = livelink.encode(np.zeros(61, np.float32), subject="x") if cls is LiveLinkController else m("/VMC/Ext/OK", 1)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    loop = threading.Thread(target=ctrl._run, daemon=True)
    try:
        for _ in range(500):  # far more than a 4 KiB buffer holds: nobody reads yet
            tx.sendto(packet, ctrl.address)
        loop.start()
        assert wait_for(lambda: ctrl.stats().get("received", 0) > 0)
        # A datagram read carries the count of those dropped before it.  One sent while the buffer is still
        # full would be dropped too (on a loaded machine the loop may not have drained it yet), so the carrier
        # goes once the socket's queue is empty (FIONREAD: the next datagram's size, 0 when there is none).
        import fcntl
        import struct
        import termios

        def queued() -> int:
            return struct.unpack("i", fcntl.ioctl(ctrl._sock.fileno(), termios.FIONREAD, b"\0\0\0\0"))[0]

        assert wait_for(lambda: queued() == 0)
        tx.sendto(packet, ctrl.address)
        assert wait_for(lambda: ctrl.stats().get("received", 0) + ctrl.stats()["kernel_dropped"] == 501), ctrl.stats()
        assert ctrl.stats()["kernel_dropped"] > 0
    finally:
        ctrl.stopping.set()
        ctrl._wake()
        loop.join(5)
        ctrl._close()
        tx.close()
