"""What the coverage-guided fuzz campaign feeds (issue 15 part 5): one target per parser that takes bytes or
files from outside.

A target is a name, what it exercises, a ``make(scratch)`` that builds the one-input function (importing the
parser inside, so that the campaign's child process instruments exactly what it imports), and seeds: real,
well-formed inputs the fuzzer starts from.  The one-input function returns quietly for any input the parser
takes or refuses with its own documented error; anything else (another exception, a value outside the
bounds, an ``internal_error`` counted by a controller, a 5xx from the web page) raises, and that is a finding.

The functions are plain Python: the normal suite runs every target on its seeds without atheris
(tests/facerig/tools/test_fuzz_campaign.py), and ``--replay`` runs one on a saved input.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

OneInput = Callable[[bytes], None]
BOUNDS = {"eyes": [[-4.0, 4.0], [-4.0, 4.0]], "mouth": [[-4.0, 4.0], [-4.0, 4.0]]}
DIMS = {"eyes": 2, "mouth": 2}


class Finding(AssertionError):
    """An input the parser handled wrongly without raising (a bad value, a counted internal error)."""


@dataclass(frozen=True)
class Target:
    name: str
    what: str
    make: Callable[[Path], OneInput]
    seeds: Callable[[], list[bytes]]


def _controller(name: str) -> Any:
    """A built-in controller class, found as serve finds it (an entry point), never imported by name."""
    from facerig.registry import CONTROLLERS, Registry

    return Registry().get(CONTROLLERS, name)


def _state() -> Any:
    from facerig.control.state import ControlState, SmoothingConfig

    return ControlState(BOUNDS, SmoothingConfig(time_constant=0))


def _check_state(state: Any) -> None:
    snap = state.snapshot()
    for region, values in snap.targets.items():
        for v in values:
            if not (math.isfinite(v) and -4.0 <= v <= 4.0):
                raise Finding(f"control state {region} holds {v}")
    if not all(math.isfinite(v) for v in snap.head):
        raise Finding(f"control state head pose holds {snap.head}")


def _check_controller(ctrl: Any) -> None:
    n = ctrl.stats()["bad_by_reason"].get("internal_error", 0)
    if n:
        raise Finding(f"{ctrl.name}: {n} internal_error(s) counted (an exception inside its handler)")


def _osc_seeds() -> list[bytes]:
    from facerig.wire import osc

    msgs = [osc.encode_message("/facerig/eyes/xy", [0.5, -1.0]), osc.encode_message("/facerig/mouth/x", [1]),
            osc.encode_message("/facerig/smoothing", [0.1]), osc.encode_message("/facerig/ping", []),
            osc.encode_message("/facerig/preset/recall", ["smile"]), osc.encode_message("/facerig/head/ypr",
                                                                                          [1.0, 2.0, 3.0]),
            osc.encode_message("/facerig/cue/go", ["1"]), osc.encode_message("/facerig/status", [])]
    return [*msgs, osc.encode_bundle(msgs[:3], None), osc.encode_bundle([osc.encode_bundle(msgs[:1], 1.5)], None)]


# -- OSC -------------------------------------------------------------------------------------------------------
def _osc_packet(scratch: Path) -> OneInput:
    from facerig.wire import osc

    def one(data: bytes) -> None:
        try:
            messages = osc.decode_packet(data)
        except osc.OSCDecodeError:
            return
        for m in messages:
            if not m.address.startswith("/"):
                raise Finding(f"address {m.address!r}")

    return one


def _osc_stream(scratch: Path) -> OneInput:
    from facerig.wire import osc

    def one(data: bytes) -> None:
        if len(data) < 2:
            return
        framing = (osc.SLIP, osc.LENGTH)[data[0] & 1]
        step = data[1] % 16 + 1
        dec = osc.StreamDecoder(framing=framing, max_packet=512)
        body = data[2:]
        try:
            for i in range(0, len(body), step):
                for packet in dec.feed(body[i:i + step]):
                    if not 0 < len(packet) <= 512:
                        raise Finding(f"a {len(packet)}-byte packet from a 512-byte limit")
        except osc.FramingError:
            return

    return one


def _osc_stream_seeds() -> list[bytes]:
    from facerig.wire import osc

    return [b"\x00\x01" + osc.frame(p, f) for p in _osc_seeds()[:4] for f in (osc.SLIP,)] + [
        b"\x01\x03" + osc.frame(p, osc.LENGTH) for p in _osc_seeds()[:4]]


def _osc_controller(scratch: Path) -> OneInput:
    from facerig.control.source import ControllerContext
    OSCController = _controller("osc")  # noqa: N806 - a class
    state = _state()
    ctrl = OSCController("127.0.0.1:0", ControllerContext(state), {})

    def one(data: bytes) -> None:
        ctrl.handle_packet(data, lambda b: None)
        _check_state(state)
        _check_controller(ctrl)

    return one


def _vmc_seeds() -> list[bytes]:
    from facerig.wire import osc

    return [osc.encode_bundle([osc.encode_message("/VMC/Ext/Blend/Val", ["JawOpen", 0.5]),
                               osc.encode_message("/VMC/Ext/Blend/Val", ["EyeBlink_L", 1.0]),
                               osc.encode_message("/VMC/Ext/Blend/Apply", [])], None),
            osc.encode_message("/VMC/Ext/Bone/Pos", ["Head", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
            osc.encode_message("/VMC/Ext/Root/Pos", ["root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
            osc.encode_message("/VMC/Ext/OK", [1]), osc.encode_message("/VMC/Ext/T", [1.5])]


def _avatar_controller(which: str) -> Callable[[Path], OneInput]:
    """The VMC or Live Link controller (entry points ``vmc``, ``livelink``) with the default mapping."""

    def make(scratch: Path) -> OneInput:
        from facerig.control.source import ControllerContext
        from facerig.wire.arkit_map import default_mapping

        cls = _controller(which)
        state = _state()
        ctrl = cls("127.0.0.1:0", ControllerContext(state), {"arkit_mapping": default_mapping(DIMS)})

        def one(data: bytes) -> None:
            ctrl.handle_packet(data)
            _check_state(state)
            _check_controller(ctrl)

        return one

    return make


# -- Live Link Face --------------------------------------------------------------------------------------------
def _livelink_seeds() -> list[bytes]:
    from facerig.wire import livelink

    return [livelink.encode([0.1 * (i % 7) for i in range(61)], subject="iPhone", frame=12),
            livelink.encode([0.0] * 61, subject="", frame=0)]


def _livelink(scratch: Path) -> OneInput:
    from facerig.wire import livelink

    def one(data: bytes) -> None:
        try:
            packet = livelink.decode(data)
        except livelink.LiveLinkDecodeError:
            return
        if packet.values is not None and packet.values.shape != (61,):
            raise Finding(f"values of shape {packet.values.shape}")

    return one


# -- ZeroMQ control, the frame stream ----------------------------------------------------------------------------
def _zmq_control(scratch: Path) -> OneInput:
    from facerig.wire import control

    def one(data: bytes) -> None:
        try:
            m = control.decode_control(data, DIMS)
        except control.ControlDecodeError:
            return
        for region, k, v in m.axes:
            if region not in DIMS or not 0 <= k < DIMS[region] or not math.isfinite(v):
                raise Finding(f"axis {region}[{k}] = {v}")

    return one


def _zmq_control_seeds() -> list[bytes]:
    from facerig.wire import control

    objs = [{"eyes": [0.5, 1.0]}, {"mouth": [1.0, -1.0], "seq": 3, "t": 1.5}, {"smoothing": 0.1},
            {"eyes": {"0": 1.0}}]
    return [control.encode_control(o, fmt) for o in objs for fmt in ("json", "msgpack")]


PART = b"\x00|\x00"  # the stream target splits its input into message parts here


def _stream(scratch: Path) -> OneInput:
    from facerig.wire import stream

    def one(data: bytes) -> None:
        parts = data[1:].split(PART)
        try:
            stream.decode(parts, decode_jpeg=bool(data[:1]) and data[0] & 1 == 1)
        except stream.WireError:
            return

    return one


def _stream_seeds() -> list[bytes]:
    import numpy as np

    from facerig.wire import stream

    frame = stream.encode_frame(np.zeros((4, 4, 3), np.uint8), 1, 0.0, {"eyes": [0.0, 0.0]}, 1, 0.0)
    mesh = stream.encode_mesh(np.zeros((3, 3), np.float32), 2, 0.0, {"mouth": [1.0, 0.0]}, 2, 0.0)
    return [b"\x00" + PART.join(bytes(p) for p in parts) for parts in (frame, mesh)]


# -- MIDI, MIDI Show Control, MIDI Time Code --------------------------------------------------------------------
def _midi(scratch: Path) -> OneInput:
    from facerig.control.source import ControllerContext
    from facerig.wire import midi
    MidiController = _controller("midi")  # noqa: N806 - a class
    state = _state()
    ctrl = MidiController("all", ControllerContext(state), {})
    ctrl.load_mapping()

    def one(data: bytes) -> None:
        for parse in (midi.parse_msc, midi.parse_mtc_full_frame):
            try:
                parse(data)
            except midi.MidiFormatError:
                pass
        ctrl.feed(data)  # a byte stream, split as a MIDI system splits it
        # and as a port delivers it: one message's bytes each, however odd
        ctrl.handle_raw([("fuzz", data[i:i + 3]) for i in range(0, min(len(data), 48), 3)])
        _check_state(state)
        _check_controller(ctrl)

    return one


def _midi_seeds() -> list[bytes]:
    return [bytes([0xB0, 1, 64, 0xB0, 33, 10]), bytes([0x90, 36, 100, 0x80, 36, 0]), bytes([0xE0, 0, 64]),
            bytes([0xF0, 0x7F, 0x7F, 0x02, 0x01, 0x01, 0x31, 0x00, 0xF7]),  # MSC GO cue 1
            bytes([0xF0, 0x7F, 0x7F, 0x01, 0x01, 0x21, 0x02, 0x03, 0x04, 0xF7])]  # MTC full frame


# -- files: show.toml, tracks, head.toml, model folders ----------------------------------------------------------
SHOW = b'''[presets.smile]
mouth = [2.0, 1.0]
[clips.talk]
file = "clips/talk.jsonl"
loop = true
[[cues]]
number = "1"
preset = "smile"
fade = 0.5
'''


def _show(scratch: Path) -> OneInput:
    from facerig.errors import FacerigError
    from facerig.show.showfile import read_show_file

    path = scratch / "show.toml"

    def one(data: bytes) -> None:
        path.write_bytes(data)
        try:
            read_show_file(path, DIMS)
        except FacerigError as exc:
            if str(path) not in str(exc):
                raise Finding(f"an error that does not name the file: {exc}") from None

    return one


def _track(scratch: Path) -> OneInput:
    from facerig.errors import FacerigError
    from facerig.wire.track import read_track

    def one(data: bytes) -> None:
        path = scratch / ("t.csv" if data[:1] == b"c" else "t.jsonl")
        path.write_bytes(data[1:])
        try:
            read_track(path)
        except FacerigError as exc:
            if str(path) not in str(exc):
                raise Finding(f"an error that does not name the file: {exc}") from None

    return one


def _track_seeds() -> list[bytes]:
    return [b'j{"t": 0.0, "eyes": [0.5, 1.0], "mouth": [0.0, 0.0]}\n{"t": 0.04, "eyes": [0.6, 1.1]}\n',
            b"ct,eyes.0,eyes.1,tracked\n0.0,0.5,1.0,1\n0.04,0.6,1.1,1\n"]


def _demo_head() -> Path:
    return Path(__file__).resolve().parents[1] / "data" / "demo_head"


def _head_copy(scratch: Path, with_regions: bool) -> Path:
    """The shipped demo head, copied (region models and live encoders left out unless asked for)."""
    head = scratch / "head"
    if not head.exists():
        skip = shutil.ignore_patterns() if with_regions else shutil.ignore_patterns("regions", "live")
        shutil.copytree(_demo_head(), head, ignore=skip)
    return head


def _head_toml(scratch: Path) -> OneInput:
    from facerig.errors import FacerigError
    from facerig.head import load_head

    head = _head_copy(scratch, with_regions=False)

    def one(data: bytes) -> None:
        (head / "head.toml").write_bytes(data)
        try:
            load_head(head)
        except FacerigError as exc:
            if "head.toml" not in str(exc) and str(head) not in str(exc):
                raise Finding(f"an error that names neither head.toml nor the folder: {exc}") from None

    return one


def _head_seeds() -> list[bytes]:
    return [(_demo_head() / "head.toml").read_bytes()]


MODEL_PLUGINS = {"vae": "regions/mouth", "pca": "regions/mouth_pca"}


def _model_folder(plugin: str) -> Callable[[Path], OneInput]:
    """A region model folder: the input's first byte says which file it replaces (config.json, or the
    safetensors file), the rest is that file's bytes; a model that loads must decode at its origin."""

    def make(scratch: Path) -> OneInput:
        import numpy as np

        from facerig.errors import FacerigError
        from facerig.registry import REGIONS, Registry

        cls = Registry().get(REGIONS, plugin)
        folder = scratch / plugin
        shutil.copytree(_demo_head() / MODEL_PLUGINS[plugin], folder, dirs_exist_ok=True)
        originals = {name: (folder / name).read_bytes() for name in ("config.json", "model.safetensors")}

        def one(data: bytes) -> None:
            name = "config.json" if data[:1] in (b"c", b"{") else "model.safetensors"
            for n, b in originals.items():
                (folder / n).write_bytes(b)
            (folder / name).write_bytes(data[1:] if data[:1] in (b"c", b"m") else data)
            try:
                model = cls.load(folder)
            except FacerigError:
                return
            patch, verts = model.decode(np.zeros(model.latent_dim, np.float32))
            if patch.shape[:2] != tuple(model.patch_shape) or verts.shape != (model.vertex_count, 3):
                raise Finding(f"decoded {patch.shape} / {verts.shape} for {model.patch_shape} / {model.vertex_count}")

        return one

    return make


def _model_seeds(plugin: str) -> Callable[[], list[bytes]]:
    def seeds() -> list[bytes]:
        folder = _demo_head() / MODEL_PLUGINS[plugin]
        return [b"c" + (folder / "config.json").read_bytes(), b"m" + (folder / "model.safetensors").read_bytes()]

    return seeds


# -- the web page: WebSocket messages and HTTP requests ------------------------------------------------------------
def _web_message(scratch: Path) -> OneInput:
    from facerig.control.source import ControllerContext
    WebController = _controller("web")  # noqa: N806 - a class
    state = _state()
    ctrl = WebController("127.0.0.1:0", ControllerContext(state), {})

    def one(data: bytes) -> None:
        reply = ctrl.handle_text(data.decode("utf-8", "replace"), None)
        if not isinstance(reply, dict):
            raise Finding(f"a reply that is not an object: {reply!r}")
        _check_state(state)

    return one


def _web_seeds() -> list[bytes]:
    return [json.dumps(m).encode() for m in (
        {"type": "set", "region": "mouth", "axes": [0, 1], "values": [1, 2]},
        {"type": "smoothing", "time_constant": 0.2}, {"type": "preset", "name": "smile"},
        {"type": "preview", "on": True}, {"type": "learn", "region": "eyes", "axis": 0})]


def _http(scratch: Path) -> OneInput:
    """Raw bytes to the page's real server on loopback (one connection each): never a 5xx, never a hang."""
    import socket

    from facerig.control.source import ControllerContext
    WebController = _controller("web")  # noqa: N806 - a class
    state = _state()
    ctrl = WebController("127.0.0.1:0", ControllerContext(state), {})
    ctrl.start()
    where = ("127.0.0.1", ctrl.port)

    def one(data: bytes) -> None:
        with socket.create_connection(where, timeout=5.0) as s:
            s.sendall(data)
            s.shutdown(socket.SHUT_WR)
            head = b""
            try:
                while len(head) < 16:
                    chunk = s.recv(64)
                    if not chunk:
                        break
                    head += chunk
            except (ConnectionResetError, TimeoutError):
                return
        if head.startswith(b"HTTP/1.") and head[9:10] == b"5":
            raise Finding(f"the page answered {head[:12]!r} to {data[:80]!r}")
        _check_state(state)

    one.close = ctrl.stop  # type: ignore[attr-defined]  # the suite stops the server; a campaign child exits
    return one


def _http_seeds() -> list[bytes]:
    h = b"Host: 127.0.0.1\r\n"
    body = b'{"mouth": [1.0, 2.0]}'
    return [b"GET / HTTP/1.1\r\n" + h + b"\r\n", b"GET /status HTTP/1.1\r\n" + h + b"\r\n",
            b"GET /api/manifold/mouth?size=64 HTTP/1.1\r\n" + h + b"\r\n",
            b"POST /api/control HTTP/1.1\r\n" + h + b"Content-Type: application/json\r\nContent-Length: "
            + str(len(body)).encode() + b"\r\n\r\n" + body,
            b"GET /static/page.js HTTP/1.1\r\n" + h + b"\r\n"]


TARGETS: dict[str, Target] = {t.name: t for t in (
    Target("osc", "OSC packets (facerig.wire.osc.decode_packet)", _osc_packet, _osc_seeds),
    Target("osc_stream", "OSC over TCP: SLIP and length-prefix framing", _osc_stream, _osc_stream_seeds),
    Target("osc_controller", "the OSC controller's handle_packet (routing, replies, state)", _osc_controller,
           _osc_seeds),
    Target("vmc", "the VMC controller's handle_packet", _avatar_controller("vmc"), _vmc_seeds),
    Target("livelink", "Live Link Face packets (facerig.wire.livelink.decode)", _livelink, _livelink_seeds),
    Target("livelink_controller", "the Live Link controller's handle_packet", _avatar_controller("livelink"),
           _livelink_seeds),
    Target("zmq_control", "ZeroMQ control messages, JSON and msgpack", _zmq_control, _zmq_control_seeds),
    Target("stream", "frame-stream messages (facerig.wire.stream.decode)", _stream, _stream_seeds),
    Target("midi", "MIDI bytes, SysEx, MSC and MTC through the MIDI controller", _midi, _midi_seeds),
    Target("show_toml", "show.toml", _show, lambda: [SHOW]),
    Target("track", "parameter tracks (JSON Lines and CSV)", _track, _track_seeds),
    Target("head_toml", "head.toml in a head folder", _head_toml, _head_seeds),
    Target("model_vae", "a vae model folder (config.json, model.safetensors)", _model_folder("vae"),
           _model_seeds("vae")),
    Target("model_pca", "a pca model folder (config.json, model.safetensors)", _model_folder("pca"),
           _model_seeds("pca")),
    Target("web_message", "the page's WebSocket messages", _web_message, _web_seeds),
    Target("http", "HTTP requests to the page's server", _http, _http_seeds),
)}
