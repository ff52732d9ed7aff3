"""The capture source without a capture process: calibration (features -> coefficients, the file's round
trip), the controller's results -> control events (both modes, the head pose, hold then ease to neutral
when the face is gone, a calibration window), and the frame sources (a real video file, a missing camera
reopened with backoff, a ZeroMQ frame stream in facerig's format)."""

from __future__ import annotations

import json
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from facerig.control.calibration import (
    DEFAULT_NEUTRAL,
    FEATURES,
    Calibration,
    CalibrationHub,
    calibrate,
    load_calibration,
    save_calibration,
)
from facerig.control.source import ControllerContext
from facerig.control.state import ControlState, SmoothingConfig
from facerig.errors import FacerigError
from facerig.wire import arkit
from facerig.wire.arkit_map import default_mapping
from facerig_controllers.capture import CaptureController
from waiting import wait_for

F = {n: i for i, n in enumerate(FEATURES)}
NEUTRAL = np.array([DEFAULT_NEUTRAL[f] for f in FEATURES])
DIMS = {"eyes": 2, "mouth": 2}


def moved(**deltas: float) -> np.ndarray:
    f = NEUTRAL.copy()
    for name, d in deltas.items():
        f[F[name]] += d
    return f


def coefficient(c: np.ndarray, name: str) -> float:
    return float(c[arkit.index(name)])


# -- calibration --------------------------------------------------------------------------------------------
def test_neutral_gives_zero_and_each_feature_drives_its_coefficients():
    cal = Calibration.default()
    assert not cal.coefficients(NEUTRAL).any()
    c = cal.coefficients(moved(eye_open_l=-0.24, jaw=0.1, corner_up_r=0.12))
    assert coefficient(c, "eyeBlinkLeft") == pytest.approx(1.0)
    assert coefficient(c, "eyeBlinkRight") == 0.0
    assert coefficient(c, "jawOpen") == pytest.approx(0.5)
    assert coefficient(c, "mouthSmileRight") == pytest.approx(1.0) and coefficient(c, "mouthSmileLeft") == 0.0
    # jaw open with the lips together is mouthClose; a narrow mouth is a pucker, with the lips apart a funnel
    assert coefficient(c, "mouthClose") == pytest.approx(0.5)
    pucker = cal.coefficients(moved(mouth_width=-0.3))
    assert coefficient(pucker, "mouthPucker") == pytest.approx(1.0) and coefficient(pucker, "mouthFunnel") == 0.0
    funnel = cal.coefficients(moved(mouth_width=-0.3, lip_gap=0.2))
    assert coefficient(funnel, "mouthFunnel") == pytest.approx(1.0)
    gaze = cal.coefficients(moved(gaze_x_l=0.15, gaze_x_r=0.15))  # both irises to the image's right
    assert coefficient(gaze, "eyeLookOutLeft") == pytest.approx(1.0) and coefficient(gaze, "eyeLookInRight") == 1.0
    assert coefficient(gaze, "eyeLookInLeft") == 0.0 and coefficient(gaze, "eyeLookOutRight") == 0.0
    brows = cal.coefficients(moved(brow_inner=0.09, brow_l=-0.05))
    assert coefficient(brows, "browInnerUp") == pytest.approx(1.0) and coefficient(brows, "browDownLeft") == 1.0
    # the other side of the smile and of the lips' gap: a corner below its neutral, the lips pressed
    frown = cal.coefficients(moved(corner_up_l=-0.025, lip_gap=-0.01))
    assert coefficient(frown, "mouthFrownLeft") == pytest.approx(0.5) and coefficient(frown, "mouthFrownRight") == 0.0
    assert coefficient(frown, "mouthSmileLeft") == 0.0
    assert coefficient(frown, "mouthPressLeft") == coefficient(frown, "mouthPressRight") == pytest.approx(1.0)
    assert coefficient(c, "mouthFrownRight") == 0.0 and coefficient(c, "mouthPressLeft") == 0.0
    unsupported = [n for n in arkit.NAMES if n.startswith(("cheek", "nose", "tongue", "mouthRoll", "jawLeft"))]
    assert all(coefficient(c, n) == 0.0 for n in unsupported)


def rom_take(n: int = 60, performer_offset: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """A range of motion of a performer whose jaw sits ``performer_offset`` lower: neutral first, then the
    jaw opening by 0.2 and the left eye shutting by 0.2; the head turned 5 degrees throughout."""
    base = moved(jaw=performer_offset)
    x = np.repeat(base[None], n, 0)
    k = n // 5
    ramp = np.sin(np.linspace(0, np.pi, n - k))
    x[k:, F["jaw"]] += 0.2 * ramp
    x[k:, F["eye_open_l"]] -= 0.2 * ramp
    return x, np.tile([5.0, 0.0, 0.0], (n, 1))


def test_calibration_makes_the_performers_neutral_zero_and_their_range_one(tmp_path):
    feats, head = rom_take()
    cal = calibrate(feats, head, {"mouth": np.tile([0.3, -0.2], (len(feats), 1))}, seconds=2.0)
    assert Calibration.default().coefficients(feats[0]).any()  # uncalibrated, their lower jaw reads as open
    assert not cal.coefficients(feats[0]).any()
    top = feats[np.argmax(feats[:, F["jaw"]])]
    c = cal.coefficients(top)
    assert coefficient(c, "jawOpen") == pytest.approx(1.0, abs=0.03)
    assert coefficient(c, "eyeBlinkLeft") == pytest.approx(1.0, abs=0.03)
    # An axis that did not move keeps the default span (no hypersensitive axis from a short take).
    assert cal.high[F["brow_inner"]] - cal.neutral[F["brow_inner"]] == pytest.approx(0.09)
    assert cal.head((5.0, 0.0, 0.0)) == pytest.approx((0.0, 0.0, 0.0))
    shifted = cal.latents({"mouth": [0.3, -0.2]}, {"mouth": [-1.0, -1.8]})
    assert shifted["mouth"] == pytest.approx([-1.0, -1.8])
    # Stored, reloaded, applied the same.
    path = save_calibration(cal, tmp_path / "show" / "capture-calibration.json")
    back = load_calibration(path)
    assert back.samples == cal.samples and back.head_neutral == pytest.approx(cal.head_neutral)
    for f in (feats[0], top, feats[len(feats) // 2]):
        assert back.coefficients(f) == pytest.approx(cal.coefficients(f), abs=1e-4)
    assert back.latent_neutral["mouth"] == pytest.approx((0.3, -0.2))


def test_calibration_needs_frames_and_a_bad_file_names_its_field(tmp_path):
    with pytest.raises(ValueError, match="at least 3 frames"):
        calibrate(NEUTRAL[None])
    path = save_calibration(Calibration.default(), tmp_path / "c.json")
    data = json.loads(path.read_text())
    data["features"]["jaw"] = [1.0, 2.0, 3.0]
    path.write_text(json.dumps(data))
    with pytest.raises(FacerigError, match=r"c.json: features.jaw: expected low <= neutral <= high"):
        load_calibration(path)
    path.write_text("{}")
    with pytest.raises(FacerigError, match="format"):
        load_calibration(path)


# -- the controller, fed results directly -----------------------------------------------------------------
def result(seq: int, t: float, face: bool = True, features=None, head=(0.0, 0.0, 0.0), latents=None):
    return SimpleNamespace(seq=seq, t=t, face=face, features=NEUTRAL if features is None else features,
                           head=head if face else None, latents=latents, stages={"landmarks": 4.0, "track": 3.0})


def controller(mode: str, tmp_path, **options):
    state = ControlState({r: np.tile([-4.0, 4.0], (d, 1)) for r, d in DIMS.items()}, SmoothingConfig(0.0))
    hub = CalibrationHub()
    ctx = ControllerContext(state, calibration=hub)
    c = CaptureController("clip.mp4", ctx, {"mode": mode, "show_dir": str(tmp_path), **options})
    return c, state, hub


def latents(state: ControlState) -> dict:
    snap = state.snapshot()
    return {**{k: np.array(v) for k, v in snap.targets.items()}, "head": np.array(snap.head)}


def test_landmarks_mode_maps_coefficients_to_latents_and_eases_to_neutral(tmp_path):
    c, state, _ = controller("landmarks", tmp_path, hold_s=0.5, ease_s=1.0)
    mapping = default_mapping(DIMS)
    f = moved(jaw=0.2)  # jawOpen 1
    c.on_result(result(7, 100.0, features=f, head=(10.0, -5.0, 2.0)), now=100.05)
    want = mapping.to_latents(Calibration.default().coefficients(f))
    got = latents(state)
    assert got["mouth"] == pytest.approx(want["mouth"]) and got["eyes"] == pytest.approx(want["eyes"])
    assert state.snapshot().control_seq == 7 and state.snapshot().control_t == 100.0  # the capture stamp
    # A frame without a face: the values hold for hold_s ...
    c.on_result(result(8, 100.1, face=False), now=100.3)
    assert latents(state)["mouth"] == pytest.approx(want["mouth"])
    # ... then ease to the head's neutral (the mapping at zero coefficients) and a straight head.
    c._tick(100.05 + 0.5 + 0.5)
    half = latents(state)
    neutral = mapping.to_latents(np.zeros(arkit.COUNT))
    assert half["mouth"] == pytest.approx((want["mouth"] + neutral["mouth"]) / 2, abs=1e-6)
    c._tick(100.05 + 0.5 + 1.0)
    done = latents(state)
    assert done["mouth"] == pytest.approx(neutral["mouth"]) and done["head"] == pytest.approx(0.0, abs=1e-6)
    assert c.stats()["no_face"] == 1 and c.stats()["eased_to_neutral"] == 1


def test_encoder_mode_sends_the_encoders_latents_and_the_head_pose(tmp_path):
    c, state, _ = controller("encoder", tmp_path)
    c.on_result(result(1, 5.0, latents={"eyes": [0.5, -1.0], "mouth": [2.0, 1.0]}, head=(20.0, 3.0, -4.0)), now=5.1)
    got = latents(state)
    assert got["eyes"] == pytest.approx([0.5, -1.0]) and got["mouth"] == pytest.approx([2.0, 1.0])
    assert state.snapshot().head == pytest.approx((20.0, 3.0, -4.0), abs=1e-6)
    st = c.stats()
    assert st["stages_ms_p50"] == {"landmarks": 4.0, "track": 3.0} and st["capture_to_event_ms_p50"] == 100.0


def test_a_calibration_window_is_recorded_applied_saved_and_read_back(tmp_path):
    c, state, hub = controller("encoder", tmp_path)
    hub.attach(c.request_calibration)
    assert hub.request(2.0)
    c._take_calibration_request()
    feats, head = rom_take(30)
    start = time.time()
    for i, (f, h) in enumerate(zip(feats, head, strict=True)):
        c.on_result(result(i, start, features=f, head=tuple(h), latents={"eyes": [1.0, 1.0], "mouth": [0.5, 0.5]}),
                    now=start + 0.01)
    c.on_result(result(99, start, latents={"eyes": [1.0, 1.0], "mouth": [0.5, 0.5]}), now=start + 10.0)  # ends it
    st = c.stats()["calibration"]
    assert st["state"] == "done" and st["samples"] == 30
    path = tmp_path / "capture-calibration.json"
    assert path.exists()
    # Applied: the performer's neutral latents now land on the head's neutral, their turned head on straight.
    c.on_result(result(100, start, latents={"eyes": [1.0, 1.0], "mouth": [0.5, 0.5]}, head=(5.0, 0.0, 0.0)),
                now=start + 10.1)
    assert latents(state)["eyes"] == pytest.approx(c.neutral["eyes"])
    assert state.snapshot().head == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
    # A new controller (the next start) reads it back.
    c2, _, _ = controller("encoder", tmp_path)
    assert c2.load_calibration_file() and c2.calibration.samples == 30
    assert c2.calibration.latent_neutral["eyes"] == pytest.approx((1.0, 1.0))


def test_no_capture_pipeline_is_one_clear_error(tmp_path):
    c, _, _ = controller("encoder", tmp_path)
    with pytest.raises(FacerigError, match="no capture pipeline"):
        c.start()
    with pytest.raises(FacerigError, match="--capture-mode"):
        controller("pose", tmp_path)


# -- frame sources ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    av = pytest.importorskip("av")
    path = tmp_path_factory.mktemp("src") / "bars.mp4"
    with av.open(str(path), "w") as out:
        s = out.add_stream("libx264", rate=50)
        s.width, s.height, s.pix_fmt = 96, 64, "yuv420p"
        for i in range(10):
            img = np.full((64, 96, 3), 20 * i, np.uint8)
            for packet in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                out.mux(packet)
        for packet in s.encode():
            out.mux(packet)
    return path


def run_source(source):
    stop = threading.Event()
    t = threading.Thread(target=source.run, args=(stop,), daemon=True)
    t.start()
    return stop, t


def test_a_video_file_plays_at_its_rate_loops_and_keeps_the_newest_frame(clip):
    from facerig.capture.sources import open_source

    src = open_source(str(clip), loop=True, max_size=48)
    assert src.kind == "file"
    stop, t = run_source(src)
    try:
        assert wait_for(lambda: src.stats()["frames"] >= 25)  # 10 frames a pass: it looped
        item = src.newest(-1)
        assert item is not None and item.rgb.shape == (32, 48, 3)  # scaled to max_size
        assert src.newest(item.seq, timeout=0.0) is None or src.newest(item.seq, timeout=0.0).seq > item.seq
        assert src.stats()["dropped"] > 0  # nobody took most frames: they were replaced, counted
    finally:
        stop.set()
        t.join(5)
    once = open_source(str(clip), loop=False)
    stop, t = run_source(once)
    t.join(30)
    assert not t.is_alive() and once.stats()["state"] == "ended" and once.stats()["frames"] == 10


def test_a_missing_camera_is_retried_with_backoff_not_fatal(tmp_path):
    from facerig.capture.sources import open_source

    src = open_source(str(tmp_path / "video99"))  # a file path that is not there: retried like a camera
    cam = open_source("/dev/video-facerig-test")
    assert cam.kind == "camera"
    stops = [run_source(s) for s in (src, cam)]
    try:
        assert wait_for(lambda: src.stats()["reopens"] >= 2 and cam.stats()["reopens"] >= 2)
        assert cam.stats()["source_errors"] >= 2 and cam.stats()["frames"] == 0
    finally:
        for stop, t in stops:
            stop.set()
            t.join(5)


def test_a_zeromq_frame_stream_in_facerigs_format_is_read_newest_first():
    import zmq

    from facerig.capture.sources import open_source
    from facerig.wire import stream

    ctx = zmq.Context.instance()
    pub = ctx.socket(zmq.PUB)
    port = pub.bind_to_random_port("tcp://127.0.0.1")
    src = open_source(f"tcp://127.0.0.1:{port}")
    assert src.kind == "zmq"
    stop, t = run_source(src)
    img = np.full((24, 32, 3), 77, np.uint8)
    seq = [0]

    def publish():
        seq[0] += 1
        pub.send_multipart(stream.encode_frame(img, seq[0], time.time(), {"mouth": [0.0, 0.0]}, 0, 0.0))
        pub.send_multipart([b"frame", b"not json", b""])  # counted, not fatal

    try:
        assert wait_for(lambda: src.stats()["frames"] >= 3, action=publish, poll_s=0.02)
        item = src.newest(-1)
        assert item.rgb.shape == (24, 32, 3) and int(item.rgb[0, 0, 0]) == 77
        assert src.stats().get("bad_frames", 0) >= 1
    finally:
        stop.set()
        t.join(5)
        pub.close(0)
