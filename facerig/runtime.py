"""The runtime behind ``facerig serve``: one fixed-rate loop that owns the clock.

Per frame: snapshot the control state, re-decode only the regions whose latent moved, composite,
render, and hand the frame to every sink's bounded queue.  Controllers and sinks run in their own
threads; nothing here waits on them.  One status line a second goes to the log.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from facerig.compositor import Compositor, RegionLayout
from facerig.config import from_table, read_toml
from facerig.control import ControlState, SmoothingConfig
from facerig.controller import Controller, ControllerContext
from facerig.errors import FacerigError
from facerig.head import Head
from facerig.plugins import CONTROLLERS, REGIONS, SINKS, Registry
from facerig.regions import RegionModel, read_model_config
from facerig.sinks.base import Frame, Sink, Topology

log = logging.getLogger(__name__)

#: Endpoint flags of ``facerig serve`` -> (plugin group, plugin name).  Transports that are not built
#: yet have no plugin; a value other than "none" for them is refused with one line.
ENDPOINTS: dict[str, tuple[str, str | None]] = {
    "osc": (CONTROLLERS, "osc"),
    "vmc": (CONTROLLERS, None),
    "zmq_in": (CONTROLLERS, "zmq_sub"),
    "zmq_pull": (CONTROLLERS, "zmq_pull"),
    "zmq_out": (SINKS, "zmq"),
    "web": (SINKS, None),
    "midi": (CONTROLLERS, None),
}


@dataclass(frozen=True)
class EndpointsConfig:
    """SPEC §4 defaults; "none" disables one.  VMC, web and MIDI arrive with later versions."""

    osc: str = "127.0.0.1:9000"
    vmc: str = "none"
    zmq_in: str = "tcp://127.0.0.1:5557"
    zmq_pull: str = "tcp://127.0.0.1:5558"
    zmq_out: str = "tcp://127.0.0.1:5556"
    web: str = "none"
    midi: str = "none"


@dataclass(frozen=True)
class PluginInstance:
    """An extra controller or sink from any installed distribution."""

    plugin: str
    endpoint: str
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class OSCOptions:
    bundle_timetags: bool = False  # apply bundles at their time tag instead of immediately


@dataclass(frozen=True)
class SinkOptions:
    queue_size: int = 2  # frames queued in front of each sink (drop oldest beyond)
    sndhwm: int = 2  # ZeroMQ PUB high-water mark, in messages per subscriber
    topology_every_s: float = 2.0

    def validate(self) -> None:
        if self.queue_size < 1:
            raise ValueError("queue_size: must be at least 1")
        if self.sndhwm < 1:
            raise ValueError("sndhwm: must be at least 1")


@dataclass(frozen=True)
class RenderOptions:
    samples: int = 4  # MSAA samples (0 or 1 turns it off)
    background: tuple[float, float, float] = (0.08, 0.08, 0.09)
    texture_feather_px: float = 6.0
    geometry_feather: float = 0.2  # fraction of the ROI's shorter side over which vertices fade in


@dataclass(frozen=True)
class ServeConfig:
    """``facerig serve`` settings (configs/serve.toml documents every key)."""

    head: str = ""  # head folder; empty = the built-in demo head
    fps: float = 30.0
    width: int = 512
    height: int = 512
    status_interval_s: float = 1.0
    endpoints: EndpointsConfig = field(default_factory=EndpointsConfig)
    smoothing: SmoothingConfig = field(default_factory=SmoothingConfig)
    osc: OSCOptions = field(default_factory=OSCOptions)
    sinks: SinkOptions = field(default_factory=SinkOptions)
    render: RenderOptions = field(default_factory=RenderOptions)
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


def load_serve_config(path: str | Path) -> ServeConfig:
    return from_table(ServeConfig, read_toml(Path(path)), str(path))


def load_region_models(head: Head, registry: Registry) -> dict[str, RegionModel]:
    """Each region's model through its plugin, checked against the head's ROI and vertex set."""
    models = {}
    for spec in head.regions:
        path = head.region_path(spec.name)
        saved = read_model_config(path).get("plugin")
        if saved != spec.plugin:
            raise FacerigError(f"region {spec.name!r}: head.toml says plugin {spec.plugin!r}, {path} holds {saved!r}")
        model = registry.get(REGIONS, spec.plugin).load(path)
        x, y, w, h = spec.roi
        if tuple(model.patch_shape) != (h, w):
            raise FacerigError(f"region {spec.name!r}: model patch {model.patch_shape[1]}x{model.patch_shape[0]} "
                               f"does not match roi {w}x{h} ({path})")
        n = len(head.region_vertices[spec.name])
        if model.vertex_count != n:
            raise FacerigError(f"region {spec.name!r}: model has {model.vertex_count} vertices, the head's roi "
                               f"selects {n} ({path})")
        models[spec.name] = model
    return models


class _Stats:
    """Rolling numbers for the status line and /facerig/status."""

    def __init__(self) -> None:
        self.frame_ms: deque[float] = deque(maxlen=300)
        self.latency_ms: deque[float] = deque(maxlen=300)
        self.frame_times: deque[float] = deque(maxlen=300)
        self.decodes = 0
        self.late = 0

    def fps(self, now: float, window: float = 1.0) -> float:
        recent = [t for t in self.frame_times if now - t <= window]
        if len(recent) < 2:
            return float(len(recent)) / window
        return (len(recent) - 1) / max(recent[-1] - recent[0], 1e-9)


class Server:
    """Loads the head and its plugins, then renders at a fixed rate until stopped."""

    def __init__(self, config: ServeConfig, head: Head, registry: Registry) -> None:
        self.config = config
        self.head = head
        self.registry = registry
        self.models = load_region_models(head, registry)
        bounds = {name: m.latent_bounds for name, m in self.models.items()}
        self.control = ControlState(bounds, config.smoothing)
        self.compositor = Compositor(
            head.texture, head.vertices, head.uvs,
            [RegionLayout(r.name, r.roi, head.region_vertices[r.name]) for r in head.regions],
            texture_feather_px=config.render.texture_feather_px,
            geometry_feather=config.render.geometry_feather,
        )
        self.controllers: list[Controller] = []
        self.sinks: list[Sink] = []
        self.renderer = None
        self.stats = _Stats()
        self.seq = 0
        self.stop_event = threading.Event()
        self._decoded: dict[str, np.ndarray] = {}
        self._last_control_seq = -1
        self._last_applied = 0
        self._status_lock = threading.Lock()
        self._status: dict[str, Any] = {}

    # -- set-up -----------------------------------------------------------------------------------
    def start(self) -> None:
        """Open the GL context, the sinks and the controllers; a failure closes what was opened."""
        from facerig.render import Renderer

        cfg = self.config
        try:
            self.renderer = Renderer(
                self.head.triangles, self.head.uvs, self.head.spec.camera, (cfg.width, cfg.height),
                samples=cfg.render.samples, background=cfg.render.background,
            )
            self.renderer.set_texture(self.compositor.texture)
            for z in self.control.snapshot().latents.items():
                self._decode(*z)
            self._upload_regions(list(self.models))
            topology = Topology(self.head.triangles, self.head.uvs)
            sink_opts = {"sndhwm": cfg.sinks.sndhwm, "topology_every_s": cfg.sinks.topology_every_s}
            context = ControllerContext(self.control, self.status)
            for key, (group, plugin) in ENDPOINTS.items():
                value = getattr(cfg.endpoints, key)
                if value == "none" or plugin is None:
                    continue
                cls = self.registry.get(group, plugin)
                if group == SINKS:
                    self._start_sink(cls(value, topology, cfg.sinks.queue_size, sink_opts))
                else:
                    opts = {"bundle_timetags": cfg.osc.bundle_timetags} if key == "osc" else {}
                    self._start_controller(cls(value, context, opts))
            for inst in cfg.controllers:
                self._start_controller(self.registry.get(CONTROLLERS, inst.plugin)(inst.endpoint, context, inst.options))
            for inst in cfg.outputs:
                cls = self.registry.get(SINKS, inst.plugin)
                self._start_sink(cls(inst.endpoint, topology, cfg.sinks.queue_size, {**sink_opts, **inst.options}))
        except BaseException:
            self.close()
            raise

    def _start_sink(self, sink: Sink) -> None:
        sink.start()
        self.sinks.append(sink)
        log.info("sink %s on %s", sink.name, getattr(sink, "bound_endpoint", sink.endpoint))

    def _start_controller(self, controller: Controller) -> None:
        controller.start()
        self.controllers.append(controller)
        log.info("controller %s on %s", controller.name, getattr(controller, "address", controller.endpoint))

    def close(self) -> None:
        for c in self.controllers:
            c.stop()
        for s in self.sinks:
            s.stop()
        self.controllers.clear()
        self.sinks.clear()
        if self.renderer is not None:
            self.renderer.release()
            self.renderer = None

    # -- per frame ----------------------------------------------------------------------------------
    def _decode(self, name: str, latent: tuple[float, ...]) -> bool:
        """Decode and composite one region if its latent moved since the last decode."""
        z = np.asarray(latent, dtype=np.float32)
        last = self._decoded.get(name)
        if last is not None and np.array_equal(last, z):
            return False
        patch, verts = self.models[name].decode(z)
        self.compositor.set_region(name, patch, verts)
        self._decoded[name] = z
        self.stats.decodes += 1
        return True

    def _upload_regions(self, names: list[str]) -> None:
        for name in names:
            self.renderer.set_texture_region(self.compositor.texture, self.compositor.regions[name].roi)
        if names:
            self.renderer.finish_texture()

    def render_once(self) -> Frame:
        """One frame: control snapshot -> decode what moved -> composite -> render -> sinks."""
        t0 = time.perf_counter()
        snap = self.control.snapshot()
        changed = [name for name, z in snap.latents.items() if self._decode(name, z)]
        self._upload_regions(changed)
        # A fresh array per frame: sinks read it from their own threads while the next frame renders.
        pixels = np.empty((self.config.height, self.config.width, 3), np.uint8)
        self.renderer.render(self.compositor.vertices, out=pixels)
        now = time.time()
        frame = Frame(
            seq=self.seq, t=now, pixels=pixels, vertices=self.compositor.vertices.copy(),
            latents=snap.latents, control_seq=snap.control_seq, control_t=snap.control_t,
        )
        self.seq += 1
        for sink in self.sinks:
            sink.put(frame)
        self.stats.frame_ms.append((time.perf_counter() - t0) * 1e3)
        self.stats.frame_times.append(time.monotonic())
        if snap.applied != self._last_applied:
            self._last_applied = snap.applied
            self.stats.latency_ms.append(max(0.0, now - snap.control_t) * 1e3)
        return frame

    def run(self, frames: int | None = None) -> int:
        """Render at ``config.fps`` until ``stop_event`` is set or ``frames`` frames were rendered."""
        period = 1.0 / self.config.fps
        next_t = time.monotonic()
        next_status = next_t + self.config.status_interval_s
        rendered = 0
        while not self.stop_event.is_set() and (frames is None or rendered < frames):
            self.render_once()
            rendered += 1
            self._update_status()
            now = time.monotonic()
            if now >= next_status:
                log.info("%s", self.status_line())
                next_status = now + self.config.status_interval_s
            next_t += period
            if next_t < now:  # overran: skip the missed slots instead of bursting to catch up
                self.stats.late += int((now - next_t) / period) + 1
                next_t = now
            self.stop_event.wait(max(0.0, next_t - time.monotonic()))
        return rendered

    # -- status -------------------------------------------------------------------------------------
    def _update_status(self) -> None:
        s = self.stats
        fm = np.asarray(s.frame_ms) if s.frame_ms else np.zeros(1)
        lat = np.asarray(s.latency_ms) if s.latency_ms else None
        status = {
            "frames": self.seq,
            "fps": round(s.fps(time.monotonic()), 2),
            "frame_ms_p50": round(float(np.percentile(fm, 50)), 2),
            "frame_ms_p99": round(float(np.percentile(fm, 99)), 2),
            "latency_ms_p50": None if lat is None else round(float(np.percentile(lat, 50)), 2),
            "latency_ms_p99": None if lat is None else round(float(np.percentile(lat, 99)), 2),
            "late_frames": s.late,
            "decodes": s.decodes,
            "smoothing": self.control.time_constant,
            "latents": {k: list(v) for k, v in self._decoded.items()},
            "sinks": {x.name: x.stats() for x in self.sinks},
            "sources": {c.name: c.stats() for c in self.controllers},
        }
        with self._status_lock:
            self._status = status

    def status(self) -> dict[str, Any]:
        """A copy of the newest status (safe to call from controller threads)."""
        with self._status_lock:
            return dict(self._status)

    def status_line(self) -> str:
        st = self.status()
        lat = st.get("latency_ms_p50")
        drops = " ".join(f"{k}={v['dropped']}" for k, v in st.get("sinks", {}).items()) or "-"
        bad = " ".join(f"{k}={v.get('bad', 0)}" for k, v in st.get("sources", {}).items()) or "-"
        return (f"fps {st.get('fps', 0):5.1f} | frame {st.get('frame_ms_p50', 0):5.1f} ms "
                f"(p99 {st.get('frame_ms_p99', 0):5.1f}) | latency {'-' if lat is None else f'{lat:.1f} ms'} "
                f"| dropped {drops} | bad {bad}")
