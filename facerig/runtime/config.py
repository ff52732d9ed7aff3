"""``facerig serve`` settings: one frozen dataclass per table of the serve config (configs/serve.toml).

Loaded from TOML by :func:`facerig.config.from_table`, which names the file and key at fault.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from facerig.compose.compositor import BlendOptions
from facerig.compose.pipeline import DecodeOptions
from facerig.config import from_table, read_toml
from facerig.control.mixer import MixerConfig
from facerig.control.state import SmoothingConfig
from facerig.registry import CONTROLLERS, SINKS

#: Endpoint flags of ``facerig serve`` -> (plugin group, plugin name).  Transports that are not built
#: yet have no plugin; a value other than "none" for them is refused with one line.
ENDPOINTS: dict[str, tuple[str, str | None]] = {
    "osc": (CONTROLLERS, "osc"),
    "vmc": (CONTROLLERS, "vmc"),
    "livelink": (CONTROLLERS, "livelink"),
    "zmq_in": (CONTROLLERS, "zmq_sub"),
    "zmq_pull": (CONTROLLERS, "zmq_pull"),
    "zmq_out": (SINKS, "zmq"),
    "video_out": (SINKS, "video"),
    "vmc_out": (SINKS, "vmc_out"),
    "livelink_out": (SINKS, "livelink_out"),
    "ndi": (SINKS, "ndi"),
    "vcam": (SINKS, "vcam"),
    "web": (CONTROLLERS, "web"),
    "midi": (CONTROLLERS, "midi"),
    "capture": (CONTROLLERS, "capture"),
}


#: The endpoints facerig listens on (binds); the others connect or send to an address.
LISTENING = ("osc", "vmc", "livelink", "zmq_in", "zmq_pull", "zmq_out", "web")


def beyond_loopback(value: str) -> bool:
    """Whether a listening endpoint (``HOST:PORT`` or ``tcp://HOST:PORT``) accepts more than this machine:
    a wildcard (``*``, ``0.0.0.0``, ``::``), a non-loopback address, or a host name other than localhost."""
    import ipaddress

    v = value.split("://", 1)[1] if "://" in value else value
    host = v.rsplit(":", 1)[0] if ":" in v else v
    host = host.strip("[]").split("%")[0]
    if host in ("localhost", "ip6-localhost"):
        return False
    if host in ("", "*"):
        return True
    try:
        return not ipaddress.ip_address(host).is_loopback
    except ValueError:
        return True  # a host name: it may resolve to anything


def exposed_endpoints(endpoints: EndpointsConfig) -> dict[str, str]:
    """The listening endpoints of ``endpoints`` bound beyond loopback (SPEC §4 binds all to 127.0.0.1)."""
    return {k: getattr(endpoints, k) for k in LISTENING
            if getattr(endpoints, k) != "none" and beyond_loopback(getattr(endpoints, k))}


@dataclass(frozen=True)
class EndpointsConfig:
    """SPEC §4 defaults; "none" disables one."""

    osc: str = "127.0.0.1:9000"
    vmc: str = "127.0.0.1:39539"  # VMC in (OSC over UDP); when this default port is taken, a warning, not an error
    livelink: str = "none"  # Live Link Face in (the iPhone app sends to 11111, Unreal's own port: off by default)
    zmq_in: str = "tcp://127.0.0.1:5557"
    zmq_pull: str = "tcp://127.0.0.1:5558"
    zmq_out: str = "tcp://127.0.0.1:5556"
    web: str = "127.0.0.1:8000"  # the control page, its preview and GET /status (http://HOST:PORT/)
    midi: str = "all"  # every input port (hot-plugged too), a port NAME, "virtual" (a port called facerig)
    video_out: str = "none"  # H.264: udp://HOST:PORT (MPEG-TS) or a .ts/.mp4/.mkv file
    vmc_out: str = "none"  # VMC out to a marionette, HOST:PORT (never facerig's own VMC input)
    livelink_out: str = "none"  # Live Link Face packets out, HOST:PORT (Unreal listens on 11111)
    ndi: str = "none"  # NDI video out: the source NAME receivers list (the ndi extra: cyndilib)
    vcam: str = "none"  # a virtual camera: "auto" (the first v4l2loopback device) or a DEVICE (the vcam extra)
    capture: str = "none"  # live capture in: a camera (/dev/videoN, N), a video file, a ZeroMQ frame stream tcp://...


@dataclass(frozen=True)
class PluginInstance:
    """An extra controller or sink from any installed distribution."""

    plugin: str
    endpoint: str
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ZmqOptions:
    """``[zmq]``: CURVE on every ZeroMQ endpoint facerig binds (control in, the frame stream out)."""

    curve_secret_key: str = ""  # the server's NAME.key_secret (facerig keys DIR); "" = CURVE off
    curve_clients: str = ""  # a folder of allowed clients' NAME.key files; "" = any client with the server key

    def validate(self) -> None:
        if self.curve_clients and not self.curve_secret_key:
            raise ValueError("curve_clients: needs curve_secret_key (the server's own key) too")
        if self.curve_secret_key and not Path(self.curve_secret_key).is_file():
            raise ValueError(f"curve_secret_key: {self.curve_secret_key} is not a file (make one with facerig keys DIR)")
        if self.curve_clients and not Path(self.curve_clients).is_dir():
            raise ValueError(f"curve_clients: {self.curve_clients} is not a folder of client certificates")


@dataclass(frozen=True)
class OSCOptions:
    bundle_timetags: bool = False  # apply bundles at their time tag instead of immediately
    # senders allowed (addresses or networks, e.g. ["192.168.1.0/24"]); () = whoever can reach the port
    allow: tuple[str, ...] = ()

    def validate(self) -> None:
        import ipaddress

        for a in self.allow:
            try:
                ipaddress.ip_network(a, strict=False)
            except ValueError:
                raise ValueError(f"allow: {a!r} is not an address or network (e.g. 192.168.1.0/24)") from None


@dataclass(frozen=True)
class MidiOptions:
    """``[midi]``: how ``--midi`` reaches the ports; what the controls do is the mapping file's business."""

    api: str = "auto"  # rtmidi API: "auto" (the first that works) | "alsa" | "jack" | "coremidi" | "winmm"
    mapping: str = ""  # mapping file; "" = the show folder's midi.toml when it has one, else configs/midi.toml
    output: str = "none"  # feedback out (pad lights, motor faders): a port NAME, "virtual" or "none"
    poll_s: float = 1.0  # how often the port list is checked for ports that appeared or vanished
    virtual_name: str = "facerig"  # the name of the virtual input (--midi virtual) and virtual output

    def validate(self) -> None:
        from facerig.control.midiport import API_CHOICES

        if self.api not in API_CHOICES:
            raise ValueError(f"api: must be one of {', '.join(API_CHOICES)}")
        if not self.poll_s > 0:
            raise ValueError("poll_s: must be positive")
        if not self.virtual_name:
            raise ValueError("virtual_name: must not be empty")


@dataclass(frozen=True)
class WebOptions:
    """``[web]``: the control page (``--web HOST:PORT``).  Beyond loopback every request needs the token."""

    token: str = ""  # "" = a random one at each start when bound beyond loopback (printed in the log)
    require_token: bool = False  # ask for the token on loopback too
    preview_fps: float = 30.0  # the most preview frames a second sent to each page
    preview_quality: int = 80  # JPEG quality of the preview
    preview_width: int = 512  # the preview is scaled down to at most this width (never up)
    max_pages: int = 16  # open WebSockets (tabs) at once; more are refused with 503, counted
    messages_per_s: float = 240.0  # per page; beyond (a burst of twice this) messages are dropped, counted
    origins: tuple[str, ...] = ()  # extra Origins allowed besides the page's own (e.g. "https://desk.example")

    def validate(self) -> None:
        if not 0 < self.preview_fps <= 120:
            raise ValueError("preview_fps: must be in (0, 120]")
        if not 1 <= self.preview_quality <= 95:
            raise ValueError("preview_quality: must be between 1 and 95")
        if not 16 <= self.preview_width <= 8192:
            raise ValueError("preview_width: must be between 16 and 8192")
        if self.max_pages < 1:
            raise ValueError("max_pages: must be at least 1")
        if not self.messages_per_s > 0:
            raise ValueError("messages_per_s: must be positive")
        if self.token and (len(self.token) < 8 or not self.token.isprintable() or " " in self.token):
            raise ValueError("token: at least 8 printable characters, no spaces")


@dataclass(frozen=True)
class SinkOptions:
    queue_size: int = 2  # frames queued in front of each sink (drop oldest beyond)
    sndhwm: int = 2  # ZeroMQ PUB high-water mark, in messages per subscriber
    topology_every_s: float = 2.0
    jpeg_quality: int = 85  # the jpeg topic (encoded only while someone subscribes to it)
    video_crf: int = 23  # --video-out: x264 constant quality (0 lossless .. 51; lower is better)
    video_maxrate_kbps: int = 8000  # --video-out: VBV cap on the bit rate (0 = none)
    video_keyint_s: float = 1.0  # --video-out: at most this long between keyframes (a joining receiver waits)
    video_preset: str = "ultrafast"  # --video-out: x264 preset (slower presets cost render-loop cores)
    video_threads: int = 1  # --video-out: x264 threads (0 = x264's choice; the render loop shares the cores)
    arkit_spelling: str = "lowerCamel"  # --vmc-out blendshape names: "lowerCamel" | "UpperCamel" | "raw" (eyeBlink_L)
    livelink_subject: str = "facerig"  # --livelink-out: the subject name Unreal lists

    def validate(self) -> None:
        from facerig.sinks.video import X264_PRESETS

        if self.queue_size < 1:
            raise ValueError("queue_size: must be at least 1")
        if self.sndhwm < 1:
            raise ValueError("sndhwm: must be at least 1")
        if not 1 <= self.jpeg_quality <= 95:
            raise ValueError("jpeg_quality: must be between 1 and 95")
        if not 0 <= self.video_crf <= 51:
            raise ValueError("video_crf: must be between 0 and 51")
        if self.video_maxrate_kbps < 0:
            raise ValueError("video_maxrate_kbps: must be >= 0")
        if not 0 < self.video_keyint_s <= 60:
            raise ValueError("video_keyint_s: must be in (0, 60]")
        if self.video_preset not in X264_PRESETS:
            raise ValueError(f"video_preset: must be one of {', '.join(X264_PRESETS)}")
        if self.video_threads < 0:
            raise ValueError("video_threads: must be >= 0")
        if self.arkit_spelling not in ("lowerCamel", "UpperCamel", "raw"):
            raise ValueError("arkit_spelling: must be lowerCamel, UpperCamel or raw")
        if not self.livelink_subject or len(self.livelink_subject.encode()) > 255:
            raise ValueError("livelink_subject: must be 1 to 255 bytes")


@dataclass(frozen=True)
class CaptureOptions:
    """``[capture]``: the live capture source (``--capture SOURCE``); README, "Live capture"."""

    mode: str = "encoder"  # "encoder" (the head's region encoders) | "landmarks" (any performer; --capture-mode)
    loop: bool = False  # a video file starts again at its end (--capture-loop)
    calibration: str = ""  # calibration file; "" = the show folder's capture-calibration.json
    calibration_s: float = 3.0  # /facerig/calibrate without an argument records this long
    hold_s: float = 0.5  # no face: the last values hold this long ...
    ease_s: float = 1.0  # ... then ease to the head's neutral over this long
    intensity_every: int = 1  # encoder mode: the tracker's intensity term every N-th frame (0: never)
    iterations: int = 3  # tracker Gauss-Newton iterations per frame
    samples: int = 600  # the tracker's intensity term: surface sample points (the offline tracker: 4000)
    intensity_size: int = 128  # the intensity term's image: scaled so the face is at most this wide (0: full)
    fov_y_deg: float = 30.0  # the camera's assumed vertical field of view
    max_size: int = 640  # frames are scaled down to at most this on their longer side
    torch_threads: int = 1  # the capture process's torch threads
    zbuffer_size: int = 160  # encoder mode: the visibility z-buffer's size across, in pixels
    queue_size: int = 4  # results queued from the capture process (newest wins)
    # encoder mode: "auto" (a region's distilled live encoder from facerig distill where one matches its
    # model, else the full one), "distilled" (required), "full" (the region models' own, as facerig encode)
    encoder: str = "auto"
    nice: int = 5  # the capture process's niceness: when the cores are busy the render loop wins, not the capture
    # A ZeroMQ frame stream as the source (another facerig's --zmq-out) that speaks CURVE: its server's public
    # key (server.key from its facerig keys DIR) and this client's secret key (NAME.key_secret); both or neither.
    curve_server_key: str = ""
    curve_client_key: str = ""

    def validate(self) -> None:
        if self.mode not in ("encoder", "landmarks"):
            raise ValueError("mode: must be encoder or landmarks")
        if bool(self.curve_server_key) != bool(self.curve_client_key):
            raise ValueError("curve_server_key, curve_client_key: give both (the stream's server.key and this "
                             "client's NAME.key_secret) or neither")
        for name in ("curve_server_key", "curve_client_key"):
            if getattr(self, name) and not Path(getattr(self, name)).is_file():
                raise ValueError(f"{name}: {getattr(self, name)} is not a file (make keys with facerig keys DIR)")
        if self.encoder not in ("auto", "distilled", "full"):
            raise ValueError("encoder: must be auto, distilled or full")
        if not 0 <= self.nice <= 19:
            raise ValueError("nice: must be between 0 and 19")
        for name in ("calibration_s", "hold_s", "ease_s"):
            if not (getattr(self, name) >= 0 and math.isfinite(getattr(self, name))):
                raise ValueError(f"{name}: must be a finite number >= 0")
        if self.intensity_every < 0:
            raise ValueError("intensity_every: must be >= 0")
        if not 1 <= self.iterations <= 50:
            raise ValueError("iterations: must be between 1 and 50")
        if not 100 <= self.samples <= 20000:
            raise ValueError("samples: must be between 100 and 20000")
        if self.intensity_size != 0 and not 32 <= self.intensity_size <= 8192:
            raise ValueError("intensity_size: must be 0 (full size) or between 32 and 8192")
        if not 1.0 <= self.fov_y_deg <= 170.0:
            raise ValueError("fov_y_deg: must be between 1 and 170")
        if self.max_size < 64:
            raise ValueError("max_size: must be at least 64")
        if self.torch_threads < 1 or self.zbuffer_size < 16 or self.queue_size < 1:
            raise ValueError("torch_threads and queue_size: at least 1; zbuffer_size: at least 16")


@dataclass(frozen=True)
class RenderOptions:
    samples: int = 4  # MSAA samples (0 or 1 turns it off)
    background: tuple[float, float, float] = (0.08, 0.08, 0.09)
    gl_threads: int = 0  # llvmpipe's rasteriser threads (LP_NUM_THREADS); 0 = Mesa's default (all cores)
    plate_feather: float = 0.06  # --plate: the face's border fades into the plate over this share of its width
    # "lambert" (ambient + diffuse), "relative" (the texture's own light, shaded by the change from the
    # neutral mesh), "none" (unlit), "auto": relative over a plate, lambert without
    shading: str = "auto"

    def validate(self) -> None:
        if self.gl_threads < 0:
            raise ValueError("gl_threads: must be >= 0")
        if self.shading not in ("auto", "lambert", "relative", "none"):
            raise ValueError("shading: must be auto, lambert, relative or none")
        if not 0 <= self.plate_feather <= 0.5:
            raise ValueError("plate_feather: must be between 0 and 0.5 (a share of the face's width)")


@dataclass(frozen=True)
class ServeConfig:
    """``facerig serve`` settings (configs/serve.toml documents every key)."""

    head: str = ""  # head folder; empty = the built-in demo head
    show: str = "facerig-show"  # show folder (presets, clips, cues, takes) from the working directory; "none"
    plate: str = "none"  # background plate at the head's camera: an image FILE, "head" (the head's own), "none"
    fps: float = 30.0
    width: int = 512
    height: int = 512
    status_interval_s: float = 1.0
    endpoints: EndpointsConfig = field(default_factory=EndpointsConfig)
    smoothing: SmoothingConfig = field(default_factory=SmoothingConfig)
    mixer: MixerConfig = field(default_factory=MixerConfig)
    osc: OSCOptions = field(default_factory=OSCOptions)
    zmq: ZmqOptions = field(default_factory=ZmqOptions)
    midi: MidiOptions = field(default_factory=MidiOptions)
    web: WebOptions = field(default_factory=WebOptions)
    capture: CaptureOptions = field(default_factory=CaptureOptions)
    sinks: SinkOptions = field(default_factory=SinkOptions)
    render: RenderOptions = field(default_factory=RenderOptions)
    blend: BlendOptions = field(default_factory=BlendOptions)
    decode: DecodeOptions = field(default_factory=DecodeOptions)
    pipeline_depth: int = 2  # 1: each frame start to finish; 2: prepare frame n+1 while frame n renders
    controllers: tuple[PluginInstance, ...] = ()
    outputs: tuple[PluginInstance, ...] = ()

    def validate(self) -> None:
        if not 0 < self.fps <= 1000:
            raise ValueError("fps: must be in (0, 1000]")
        for name in ("width", "height"):
            if not 16 <= getattr(self, name) <= 8192:
                raise ValueError(f"{name}: must be between 16 and 8192")
        if self.status_interval_s <= 0:
            raise ValueError("status_interval_s: must be positive")
        if self.pipeline_depth not in (1, 2):
            raise ValueError("pipeline_depth: must be 1 or 2")
        if not self.show:
            raise ValueError('show: a folder, or "none"')
        if not self.plate:
            raise ValueError('plate: an image file, "head" or "none"')


def load_serve_config(path: str | Path) -> ServeConfig:
    return from_table(ServeConfig, read_toml(Path(path)), str(path))
