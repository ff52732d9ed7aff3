"""The runtime behind ``facerig serve``: a fixed-rate frame loop that owns the clock.

Per frame: snapshot the control state, get the moved regions' blended patches and vertices (from a
pre-decoded latent grid, or by decoding), blend the geometry (facerig.compose.pipeline: the *prepare* stage),
then upload, render, read back and hand the frame to every sink's bounded queue (the *finish* stage, in
the thread that owns the GL context).  With ``pipeline_depth = 2`` a worker thread prepares frame n+1
while frame n renders.  Controllers and sinks run in their own threads; nothing here waits on them.
One status line a second goes to the log.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import queue
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from facerig.compose.compositor import Compositor
from facerig.compose.pipeline import (
    STAGES,
    ExactSource,
    GridCancelled,
    GridSource,
    GuardedSource,
    Prepared,
    Preparer,
    grid_for,
)
from facerig.control.calibration import CalibrationHub
from facerig.control.midimap import LearnHub
from facerig.control.source import Controller, ControllerContext
from facerig.control.state import ControlSnapshot, ControlState
from facerig.errors import ConfigError, FacerigError
from facerig.head import Head
from facerig.registry import CONTROLLERS, SINKS, Registry, load_region_models
from facerig.render.renderer import head_pivot, pose_matrix
from facerig.runtime.config import ENDPOINTS, EndpointsConfig, ServeConfig, exposed_endpoints
from facerig.runtime.view import ServerView
from facerig.show.show import Show
from facerig.sinks.base import Frame, Sink, SinkUnavailable, Topology
from facerig.wire.arkit_map import mapping_for_head

log = logging.getLogger(__name__)

PIPELINE_MARGIN_S = 0.002  # pipelined loop: a prepared frame should wait about this long for the GL stage
STATUS_REFRESH_S = 0.1  # the status (OSC /facerig/status, the status line) is at most this old

class _Stats:
    """Rolling numbers for the status line and /facerig/status."""

    def __init__(self) -> None:
        self.frame_ms: deque[float] = deque(maxlen=300)
        self.latency_ms: deque[float] = deque(maxlen=300)
        self.frame_times: deque[float] = deque(maxlen=300)
        self.stages: dict[str, deque[float]] = {k: deque(maxlen=300) for k in STAGES}
        self.late = 0

    def fps(self, now: float, window: float = 1.0) -> float:
        recent = [t for t in self.frame_times if now - t <= window]
        if len(recent) < 2:
            return float(len(recent)) / window
        return (len(recent) - 1) / max(recent[-1] - recent[0], 1e-9)


@contextlib.contextmanager
def _plugin_options(table: str, index: int, inst: Any) -> Iterator[None]:
    """A plugin whose options do not convert (``max_packet = "big"``) fails with one line naming the
    config entry, not a traceback from inside the plugin."""
    try:
        yield
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"serve config: [[{table}]] entry {index + 1} ({inst.plugin} on {inst.endpoint}): "
                          f"bad option ({exc})") from None


class Server:
    """Loads the head and its plugins, then renders at a fixed rate until stopped."""

    def __init__(self, config: ServeConfig, head: Head, registry: Registry,
                 capture_worker: Callable[..., None] | None = None) -> None:
        """``capture_worker``: the capture process's entry point (``facerig.capture.live.run_worker``, which
        the command passes: the runtime may not import the capture layer) for a ``--capture`` source."""
        self.config = config
        self.head = head
        self.registry = registry
        # The plate first: a missing, unreadable or huge file is one line before anything slow loads.
        self.plate_source, self._plate_image = plate_for(config.plate, head)
        self.plate_info: dict[str, Any] | None = None
        self.models = load_region_models(head, registry)
        bounds = {name: m.latent_bounds for name, m in self.models.items()}
        # ARKit coefficients <-> latents (VMC, Live Link in and out): the head's mapping file or the default.
        self.arkit = mapping_for_head(head.root, {name: m.latent_dim for name, m in self.models.items()})
        self.pivot = head_pivot(head.vertices)  # the head pose rotates about this point
        self.control = ControlState(bounds, config.smoothing, mixer=config.mixer)
        self.compositor = Compositor.for_head(head, config.blend)
        self.preparer = Preparer(self.compositor, {n: self._exact_source(n, m) for n, m in self.models.items()})
        self.controllers: list[Controller] = []
        self.sinks: list[Sink] = []
        self.outputs_off: dict[str, str] = {}  # optional outputs left off at start (no runtime): why
        self.renderer = None
        # The show folder (presets, clips, cues, takes); a show.toml with errors stops the start here.
        self.show: Show | None = None if config.show == "none" else Show(
            config.show, self.control, meta={"head": head.spec.name, "fps": config.fps})
        self.stats = _Stats()
        self.seq = 0
        self.stop_event = threading.Event()
        self.grid_info: dict[str, dict[str, Any]] = {}
        self._grid_thread: threading.Thread | None = None
        self._grids_pending: set[str] = set()
        # What a control page reads (frames, manifolds) and MIDI learn asked for from it.
        self.view = ServerView(self.models, self._grid, lambda name: name in self._grids_pending)
        self.learn = LearnHub()
        self.calibration = CalibrationHub()  # /facerig/calibrate -> the capture source
        self.capture_worker = capture_worker
        self._last_applied = 0
        self._next_update = 0.0
        self._next_log: float | None = None
        self._status_lock = threading.Lock()
        self._status: dict[str, Any] = {}
        self.head_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)  # the newest frame's

    # -- set-up -----------------------------------------------------------------------------------
    def start(self, wait_for_grids: bool = False) -> None:
        """Open the GL context, the sinks and the controllers; a failure closes what was opened.

        Latent grids are built (or read from the disk cache) in a background thread; until a region's
        grid is ready it is decoded exactly.  ``wait_for_grids`` blocks until they are (the benchmark).
        """
        from facerig.render.renderer import Renderer

        cfg = self.config
        try:
            self._configure_compute()
            self.renderer = Renderer(
                self.head.triangles, self.head.uvs, self.head.spec.camera, (cfg.width, cfg.height),
                samples=cfg.render.samples, background=cfg.render.background,
            )
            self.renderer.set_texture(self.compositor.texture)
            if self._plate_image is not None:
                self._set_plate()
            shading = cfg.render.shading
            if shading == "auto":  # over its plate, the texture's own light; on a plain background, lit
                shading = "relative" if self._plate_image is not None else "lambert"
            self.renderer.set_shading(shading, self.head.vertices)
            self._finish(self.preparer.prepare(self.control.snapshot()), publish=False)
            self._start_grids(wait_for_grids)
            topology = Topology(self.head.triangles, self.head.uvs)
            # Every [sinks] key (each sink reads its own) and the frame rate, which an encoder needs.
            sink_opts = {**dataclasses.asdict(cfg.sinks), "fps": cfg.fps, "vmc_in": cfg.endpoints.vmc,
                         "width": cfg.width, "height": cfg.height, **dataclasses.asdict(cfg.zmq)}
            target = self.control if self.show is None else self.show.tap(self.control)
            context = ControllerContext(target, self.status, show=self.show, view=self.view, learn=self.learn,
                                        calibration=self.calibration)
            if self.show is not None:
                self.show.start()
            # A status with every key before any controller can be asked for it (a client that asks as soon
            # as the port answers gets the show and its sources, not {}); refreshed once they are all up.
            self._update_status()
            for key, (group, plugin) in ENDPOINTS.items():
                value = getattr(cfg.endpoints, key)
                if value == "none" or plugin is None:
                    continue
                cls = self.registry.get(group, plugin)
                if group == SINKS:
                    self._start_sink(cls(value, topology, cfg.sinks.queue_size, self._arkit_opts(cls, sink_opts)))
                elif key == "vmc" and value == EndpointsConfig.vmc:
                    try:  # on by default (SPEC §4): another VMC receiver holding the port is not fatal
                        self._start_controller(cls(value, context, self._arkit_opts(cls, {})))
                    except FacerigError as exc:
                        log.warning("%s; VMC in stays off (its default port is taken: another VMC receiver?)", exc)
                elif key == "web" and value == EndpointsConfig.web:
                    try:  # on by default (SPEC §4): a port 8000 held by something else leaves the page off, not facerig
                        self._start_controller(cls(value, context, self._arkit_opts(cls, self._controller_options(key))))
                    except FacerigError as exc:
                        log.warning("%s; the web page stays off (its default port is taken)", exc)
                else:
                    opts = self._arkit_opts(cls, self._controller_options(key))
                    self._start_controller(cls(value, context, opts))
            for i, inst in enumerate(cfg.controllers):
                cls = self.registry.get(CONTROLLERS, inst.plugin)
                with _plugin_options("controllers", i, inst):
                    controller = cls(inst.endpoint, context, self._arkit_opts(cls, inst.options))
                self._start_controller(controller)
            for i, inst in enumerate(cfg.outputs):
                cls = self.registry.get(SINKS, inst.plugin)
                with _plugin_options("outputs", i, inst):
                    sink = cls(inst.endpoint, topology, cfg.sinks.queue_size,
                               self._arkit_opts(cls, {**sink_opts, **inst.options}))
                self._start_sink(sink)
            self._update_status()
            exposed = exposed_endpoints(cfg.endpoints)
            if exposed:
                log.warning("listening beyond loopback: %s: other machines can drive the face or read its "
                            "frames (SPEC §4 binds every endpoint to 127.0.0.1)",
                            ", ".join(f"{k} {v}" for k, v in exposed.items()))
        except BaseException:
            self.close()
            raise

    def _set_plate(self) -> None:
        """Fit the plate to the output once and hand it to the renderer with the face's border distances."""
        from facerig.render.plate import border_distance, feather_width, fit_plate

        cfg = self.config
        image = self._plate_image
        plate = fit_plate(image, cfg.width, cfg.height, f"plate {self.plate_source}")
        cam = self.head.spec.camera
        border = border_distance(self.head.vertices, self.head.triangles, np.subtract(cam.target, cam.position))
        feather = feather_width(self.head.vertices, cfg.render.plate_feather)
        self.renderer.set_plate(plate, border, feather)
        self.plate_info = {"file": str(self.plate_source), "size": [int(image.shape[1]), int(image.shape[0])],
                           "feather": round(feather, 3), "feathered": bool(np.isfinite(border).any()),
                           "shading": cfg.render.shading}
        log.info("plate %s (%dx%d) behind the face, its border feathered over %.3g mesh units", self.plate_source,
                 image.shape[1], image.shape[0], feather)

    def _arkit_opts(self, cls: type, options: dict[str, Any]) -> dict[str, Any]:
        """``options`` plus the head's ARKit mapping for a plugin that asks for it (VMC, Live Link, capture),
        and the capture process's entry point and the head folder for one that asks for those (capture)."""
        if getattr(cls, "needs_capture_worker", False):
            options = {**options, "capture_worker": self.capture_worker, "head_dir": str(self.head.root)}
        return {**options, "arkit_mapping": self.arkit} if getattr(cls, "needs_arkit_mapping", False) else options

    def _controller_options(self, key: str) -> dict[str, Any]:
        """The serve config's table for a built-in endpoint's controller."""
        cfg = self.config
        if key == "osc":
            return {"bundle_timetags": cfg.osc.bundle_timetags, "allow": list(cfg.osc.allow)}
        if key == "midi":
            # The show folder may hold its own midi.toml, which replaces the shipped mapping.
            return {**dataclasses.asdict(cfg.midi), "show_dir": "" if cfg.show == "none" else cfg.show}
        if key == "web":
            return dataclasses.asdict(cfg.web)
        if key in ("zmq_in", "zmq_pull"):  # CURVE, when [zmq] turns it on
            return dataclasses.asdict(cfg.zmq)
        if key == "capture":  # the calibration file defaults to the show folder's
            return {**dataclasses.asdict(cfg.capture), "show_dir": "" if cfg.show == "none" else cfg.show}
        return {}

    def _configure_compute(self) -> None:
        """Thread counts for llvmpipe and torch (they share the cores and fight otherwise), and the decode device."""
        cfg = self.config
        if cfg.render.gl_threads > 0:
            os.environ["LP_NUM_THREADS"] = str(cfg.render.gl_threads)  # read when the GL context is made
        if "torch" in sys.modules:  # a torch model is loaded; numpy-only heads never import torch
            import torch

            torch.set_num_threads(cfg.decode.torch_threads)
        for model in self.models.values():
            if cfg.decode.device != "cpu":
                model.to(cfg.decode.device)

    def _start_grids(self, wait: bool) -> None:
        """Swap each 2-D region's exact decoder for a latent grid once the grid is ready."""
        opts = self.config.decode
        todo = [n for n, m in self.models.items() if opts.cache == "grid" and m.latent_dim == 2]
        if not todo:
            return
        self._grids_pending = set(todo)

        def build() -> None:
            for name in todo:
                if self.stop_event.is_set():
                    return
                try:
                    grid, secs, cached = grid_for(self.models[name], self.head.region_path(name), self.compositor,
                                                  name, opts, cancelled=self.stop_event.is_set)
                except GridCancelled:
                    return  # shutting down: a half-built grid is dropped, nothing was cached
                except Exception as exc:  # a grid is an optimisation: keep decoding exactly
                    log.warning("region %s: no latent grid (%s); decoding every change instead", name, exc)
                    self._grids_pending.discard(name)
                    continue
                with self.preparer.lock:
                    old, self.preparer.sources[name] = self.preparer.sources.get(name), GridSource(grid)
                if isinstance(old, GuardedSource):
                    old.close()
                self._grids_pending.discard(name)
                self.grid_info[name] = {"cells": grid.shape[0], "seconds": round(secs, 2), "from_cache": cached}
                log.info("region %s: latent grid %dx%d %s in %.1f s", name, *grid.shape,
                         "read from the cache" if cached else "built", secs)

        if wait:
            build()
        else:
            self._grid_thread = threading.Thread(target=build, name="facerig-grids", daemon=True)
            self._grid_thread.start()

    def _exact_source(self, name: str, model: Any) -> Any:
        """The model's own decoder, guarded by a deadline (``[decode] hang_s``) against a plugin that hangs."""
        exact = ExactSource(model, self.compositor, name)
        hang_s = self.config.decode.hang_s
        return GuardedSource(exact, hang_s, name) if hang_s > 0 else exact

    def _grid(self, name: str) -> Any | None:
        """The region's latent grid once it is in use (for the page's manifold), else None."""
        source = self.preparer.sources.get(name)
        return source.grid if isinstance(source, GridSource) else None

    def _start_sink(self, sink: Sink) -> None:
        try:
            sink.start()
        except SinkUnavailable as exc:  # an optional output whose runtime is absent: one line, serve on
            log.warning("%s", exc)
            self.outputs_off[sink.name] = str(exc)
            return
        self.sinks.append(sink)
        log.info("sink %s on %s", sink.name, getattr(sink, "bound_endpoint", sink.endpoint))

    def _start_controller(self, controller: Controller) -> None:
        """Start it, and put it in the status at once: a client that reaches it while the controllers after
        it are still starting finds its own source there (it used to wait for the last one)."""
        controller.start()
        self.controllers.append(controller)
        self._update_status()
        log.info("controller %s on %s", controller.name, getattr(controller, "address", controller.endpoint))

    def close(self) -> None:
        self.stop_event.set()
        for c in self.controllers:
            c.stop()
        if self.show is not None:
            self.show.close()  # after the controllers: no command arrives while the take is closed
        for s in self.sinks:
            s.stop()
        self.controllers.clear()
        self.sinks.clear()
        if self._grid_thread is not None:
            self._grid_thread.join(timeout=30)
            self._grid_thread = None
        for source in self.preparer.sources.values():
            if isinstance(source, GuardedSource):
                source.close()
        if self.renderer is not None:
            self.renderer.release()
            self.renderer = None

    # -- per frame ----------------------------------------------------------------------------------
    def _finish(self, prepared: Prepared, publish: bool = True) -> Frame:
        """The GL stage: upload the changed ROIs, render, read back, hand the frame to the sinks."""
        r = self.renderer
        t0 = time.perf_counter()
        for roi, texels in prepared.texels.values():
            r.set_texture_patch(texels, roi[0], roi[1])
        if prepared.texels:
            r.finish_texture()
        snap = prepared.snapshot
        r.draw(prepared.vertices, pose_matrix(snap.head, self.pivot))
        t1 = time.perf_counter()
        # A fresh array per frame: sinks read it from their own threads while the next frame renders.
        pixels = np.empty((self.config.height, self.config.width, 3), np.uint8)
        r.read(out=pixels)
        t2 = time.perf_counter()
        now = time.time()
        frame = Frame(
            seq=self.seq, t=now, pixels=pixels, vertices=prepared.vertices,
            latents=snap.latents, control_seq=snap.control_seq, control_t=snap.control_t, head=snap.head,
        )
        self.head_pose = snap.head
        if not publish:
            return frame
        self.seq += 1
        for sink in self.sinks:
            sink.put(frame)
        self.view.offer(frame)  # a reference for a page's preview, encoded (if watched) on its own thread
        if self.show is not None:
            self.show.frame_rendered(frame)  # a take's row, queued for its writer
        t3 = time.perf_counter()
        s = self.stats
        for k, v in prepared.stages.items():
            s.stages[k].append(v)
        s.stages["render_ms"].append((t1 - t0) * 1e3)
        s.stages["readback_ms"].append((t2 - t1) * 1e3)
        s.stages["publish_ms"].append((t3 - t2) * 1e3)
        s.frame_ms.append((t3 - prepared.started) * 1e3)
        s.frame_times.append(time.monotonic())
        if snap.applied != self._last_applied:
            self._last_applied = snap.applied
            s.latency_ms.append(max(0.0, now - snap.control_t) * 1e3)
        return frame

    def render_once(self) -> Frame:
        """One frame, start to finish: control snapshot -> prepare -> render -> sinks."""
        return self.render_snapshot(self._snapshot())

    def render_snapshot(self, snapshot: ControlSnapshot, publish: bool = True) -> Frame:
        """One frame from a given control snapshot: what a runtime without a clock (``facerig render``)
        calls, with ``publish=False`` so that no sink, show or status sees it."""
        return self._finish(self.preparer.prepare(snapshot), publish=publish)

    def _snapshot(self):
        """The control snapshot a frame renders from, after the show's clips and fades moved on to now."""
        if self.show is None:
            return self.control.snapshot()
        now = time.time()
        self.show.advance(now)
        snap = self.control.snapshot(now)
        self.show.observe(snap)
        return snap

    def run(self, frames: int | None = None) -> int:
        """Render at ``config.fps`` until ``stop_event`` is set or ``frames`` frames were rendered."""
        try:
            if self.config.pipeline_depth == 2:
                return self._run_pipelined(frames)
            rendered = 0
            for _ in self._ticks(frames):
                self.render_once()
                rendered += 1
                self._after_frame()
            return rendered
        finally:
            self._update_status()

    def _ticks(self, frames: int | None):
        """Yield once per frame slot at ``config.fps``; an overrun skips the missed slots (counted late)."""
        period = 1.0 / self.config.fps
        next_t = time.monotonic()
        n = 0
        while not self.stop_event.is_set() and (frames is None or n < frames):
            yield n
            n += 1
            now = time.monotonic()
            next_t += period
            if next_t < now:  # overran: skip the missed slots instead of bursting to catch up
                self.stats.late += int((now - next_t) / period) + 1
                next_t = now
            self.stop_event.wait(max(0.0, next_t - time.monotonic()))

    def _run_pipelined(self, frames: int | None) -> int:
        """A worker prepares frames on the clock; this thread (which owns GL) finishes them in order.

        At most two frames are in flight: the worker takes the next control snapshot only once this
        thread has taken the previous frame (the slot is free), and then waits a little longer when
        preparing is quicker than finishing, so that the snapshot is as fresh as it can be when the GL
        stage picks the frame up (latency is then about one prepare plus one finish, not two finishes).
        """
        handoff: queue.Queue[Prepared | None] = queue.Queue(maxsize=1)
        slot_free = threading.Event()
        slot_free.set()
        failure: list[BaseException] = []
        # Moving averages (s) and when the GL stage expects to be free; plain floats, GIL-atomic updates.
        timing = {"prepare": 0.0, "finish": 0.0, "busy_until": 0.0}

        def work() -> None:
            try:
                for _ in self._ticks(frames):
                    while not slot_free.wait(0.1):
                        if self.stop_event.is_set():
                            return
                    # While the GL stage is busy with the previous frame, start only so early that this
                    # one is ready just as it is free; when it is idle (a paced loop), start at once.
                    lead = timing["busy_until"] - time.perf_counter() - timing["prepare"] - PIPELINE_MARGIN_S
                    if lead > 0 and self.stop_event.wait(lead):
                        return
                    slot_free.clear()
                    t0 = time.perf_counter()
                    prepared = self.preparer.prepare(self._snapshot())
                    timing["prepare"] += 0.2 * (time.perf_counter() - t0 - timing["prepare"])
                    handoff.put(prepared)  # never blocks: the slot was free
            except BaseException as exc:  # surfaced in the GL thread below
                failure.append(exc)
            finally:
                slot_free.wait(1.0)
                try:
                    handoff.put_nowait(None)
                except queue.Full:
                    pass

        worker = threading.Thread(target=work, name="facerig-prepare", daemon=True)
        worker.start()
        rendered = 0
        try:
            while True:
                try:
                    prepared = handoff.get(timeout=0.1)
                except queue.Empty:
                    if not worker.is_alive() and handoff.empty():
                        break
                    continue
                t0 = time.perf_counter()
                timing["busy_until"] = t0 + timing["finish"] if prepared is not None else 0.0
                slot_free.set()  # after busy_until: the worker reads it as soon as the slot is free
                if prepared is None:
                    break
                self._finish(prepared)
                timing["finish"] += 0.2 * (time.perf_counter() - t0 - timing["finish"])
                timing["busy_until"] = 0.0
                rendered += 1
                self._after_frame()
        finally:
            if worker.is_alive():
                self.stop_event.set()
                slot_free.set()
            worker.join(timeout=5)
        if failure:
            raise failure[0]
        return rendered

    def _after_frame(self) -> None:
        """Refresh the status at most 10 times a second (percentiles are not free), log it once per interval."""
        now = time.monotonic()
        if now >= self._next_update:
            self._next_update = now + STATUS_REFRESH_S
            self._update_status()
        if self._next_log is None:
            self._next_log = now + self.config.status_interval_s
        elif now >= self._next_log:
            self._next_log = now + self.config.status_interval_s
            log.info("%s", self.status_line())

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
            "decodes": self.preparer.decodes,
            "smoothing": self.control.time_constant,
            "latents": {k: [float(x) for x in v] for k, v in self.preparer.decoded.items()},
            "head": [round(float(x), 3) for x in self.head_pose],
            "arkit_mapping": self.arkit.source,
            "stages_ms_p50": {k: round(float(np.percentile(v, 50)), 2) for k, v in s.stages.items() if v},
            "decode": {n: src.kind for n, src in self.preparer.sources.items()},
            "pipeline_depth": self.config.pipeline_depth,
            "sinks": {x.name: x.stats() for x in self.sinks},
            "sources": {c.name: c.stats() for c in self.controllers},
            "mixer": self.control.mixer_status(),
            "show": self.show.status() if self.show is not None else None,
            "plate": self.plate_info,
            "outputs_off": dict(self.outputs_off),
            "beyond_loopback": exposed_endpoints(self.config.endpoints),
            "region_faults": {r: dict(c) for r, c in list(self.preparer.faults.items())},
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
                f"| dropped {drops} | bad {bad}{_holders(st.get('mixer'))}{_show_line(st.get('show'))}"
                f"{_web_line(st.get('sources', {}).get('web'))}{_faults_line(st.get('region_faults'))}"
                f"{_exposed_line(st.get('beyond_loopback'))}")


def plate_for(value: str, head: Head) -> tuple[str | None, np.ndarray | None]:
    """``plate`` (serve config, ``--plate``): "none", "head" (the head's own, head.toml ``plate``) or an
    image file -> (where it came from, the image); ConfigError, one line, when it cannot be had."""
    from facerig.errors import ConfigError
    from facerig.render.plate import read_plate

    if value == "none":
        return None, None
    if value == "head":
        path = head.plate_path
        if path is None:
            raise ConfigError(f"--plate head: head {head.spec.name!r} ({head.root}) has no plate (head.toml "
                              f"'plate'); name an image file")
        return str(path), read_plate(path, "--plate head:")
    return value, read_plate(value)


def _faults_line(faults: dict[str, dict[str, int]] | None) -> str:
    """`` | region faults eyes=3`` when a region plugin raised or gave NaN (its last good output stays)."""
    if not faults:
        return ""
    return " | region faults " + " ".join(f"{r}={sum(c.values())}" for r, c in faults.items())


def _exposed_line(exposed: dict[str, str] | None) -> str:
    """`` | WARNING beyond loopback: osc=0.0.0.0:9000`` for every listening endpoint another machine can
    reach (each line, not only at start: a show runs for hours and the first lines scroll away)."""
    if not exposed:
        return ""
    return " | WARNING beyond loopback: " + " ".join(f"{k}={v}" for k, v in exposed.items())


def _web_line(web: dict[str, Any] | None) -> str:
    """`` | web 2 pages, token required`` when the page is served (the token is asked for beyond loopback)."""
    if not web:
        return ""
    pages = web.get("pages", 0)
    return (f" | web {pages} page{'s' if pages != 1 else ''}"
            f"{', token required' if web.get('token_required') else ''}")


def _holders(mixer: dict[str, Any] | None) -> str:
    """`` | held eyes=osc mouth=midi`` when the mixer's priority rule is on (else every source writes)."""
    if not mixer or mixer.get("mode") != "priority":
        return ""
    return " | held " + " ".join(f"{r}={h or '-'}" for r, h in mixer.get("holders", {}).items())


def _show_line(show: dict[str, Any] | None) -> str:
    """`` | show clip=blink rec=take-2`` while the show plays a clip, records or has a reload error."""
    if not show:
        return ""
    parts = [f"clip={show['clip']}"] if show.get("clip") else []
    if show.get("recording"):
        parts.append(f"rec={show['recording']['take']}")
    if show.get("reload_error"):
        parts.append("show.toml-error")
    return " | show " + " ".join(parts) if parts else ""
