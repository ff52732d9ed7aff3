"""Live capture in (``facerig serve --capture SOURCE --capture-mode encoder|landmarks``; issue 12).

SOURCE is a camera (``/dev/videoN`` or an index), a video file (played at its own rate; ``[capture]
loop``) or another facerig's ZeroMQ frame stream ``tcp://...`` (facerig connects to it).  The heavy work
(decode, FaceMesh, the tracker, patches, the region encoders) runs in a capture *process* of its own
(multiprocessing, spawn), so it never holds the render loop's GIL; this controller's thread only reads
that process's results from a bounded queue (newest wins, drops counted) and turns them into control
events of the mixer source ``capture``:

- ``encoder`` mode (the paper's path, for the performer the head was trained on): the region models'
  latents, shifted so that the calibrated neutral lands on the head's neutral;
- ``landmarks`` mode (any performer): ARKit coefficients from the landmark features and the performer's
  calibration (:mod:`facerig.control.calibration`), mapped to latents through the head's ARKit mapping
  (``facerig map`` fits one from the head's dataset; else the default).

Each event also carries the tracked head pose (the ``head`` pseudo-region), relative to the calibrated
neutral pose.  A frame without a face holds the last values for ``hold_s``, then eases them to the
head's neutral over ``ease_s`` (as eased values, which are not control messages); so does a source that
delivers nothing (a camera unplugged: the capture process reopens it with backoff).  A capture process
that dies is started again with backoff; the show goes on either way.

Calibration (``/facerig/calibrate [f seconds]``, ``facerig calibrate``): the next ``seconds`` (default
``calibration_s``) of frames with a face are a range of motion, neutral first; the result is applied at
once and written to the calibration file (``[capture] calibration``, default the show folder's
``capture-calibration.json``), which is read again at the next start.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from facerig import ControlEvent, Controller, ControllerContext, FacerigError
from facerig.control.calibration import Calibration, calibrate, load_calibration, save_calibration
from facerig.control.state import HEAD
from facerig.wire import arkit
from facerig.wire.arkit_map import ArkitMapping, default_mapping

log = logging.getLogger(__name__)

MODES = ("encoder", "landmarks")
STAGES = ("decode", "landmarks", "track", "patches", "encode")
CALIBRATION_FILE = "capture-calibration.json"
TICK_S = 1.0 / 30  # how often the hold/ease is looked at while no result comes
RESTART_S = (1.0, 2.0, 5.0, 10.0, 30.0)  # a dead capture process is started again after these delays


class CaptureController(Controller):
    """The capture source; see the module docstring."""

    name: ClassVar[str] = "capture"
    flag: ClassVar[str] = "--capture"
    source: ClassVar[str] = "capture"
    #: facerig serve passes the head's ARKit mapping (``arkit_mapping``) and, for a capture source, the
    #: capture process's entry point (``capture_worker``) with the head folder (``head_dir``).
    needs_arkit_mapping: ClassVar[bool] = True
    needs_capture_worker: ClassVar[bool] = True

    def __init__(self, endpoint: str, context: ControllerContext, options: Mapping[str, Any] | None = None) -> None:
        super().__init__(endpoint, context, options)
        o = self.options
        self.mode = str(o.get("mode", "encoder"))
        if self.mode not in MODES:
            raise FacerigError(f"--capture-mode {self.mode}: expected encoder or landmarks")
        self.worker: Callable[..., None] | None = o.get("capture_worker")
        self.head_dir = str(o.get("head_dir", ""))
        mapping = o.get("arkit_mapping")
        dims = context.target.region_dims
        self.mapping: ArkitMapping = mapping if mapping is not None else default_mapping(dims)
        self.hold_s = float(o.get("hold_s", 0.5))
        self.ease_s = float(o.get("ease_s", 1.0))
        self.calibration_s = float(o.get("calibration_s", 3.0))
        self.queue_size = int(o.get("queue_size", 4))
        cal_file = str(o.get("calibration", "") or "")
        show_dir = str(o.get("show_dir", "") or "")
        self.calibration_file: Path | None = (Path(cal_file) if cal_file else
                                              Path(show_dir) / CALIBRATION_FILE if show_dir else None)
        # The head's neutral: the latents its ARKit mapping gives all-zero coefficients, 0 elsewhere.
        self.neutral: dict[str, np.ndarray] = {r: np.zeros(d) for r, d in dims.items()}
        self.neutral.update({r: np.asarray(z, np.float64) for r, z in self.mapping.to_latents(np.zeros(arkit.COUNT)).items()
                             if r in dims})
        self.calibration = Calibration.default()
        self._settings = {k: o[k] for k in ("intensity_every", "iterations", "samples", "intensity_size", "fov_y_deg", "max_size", "torch_threads",
                                            "zbuffer_size", "encoder", "nice", "curve_server_key", "curve_client_key")
                          if k in o}
        self._settings["mode"] = self.mode
        self._loop_video = bool(o.get("loop", False))
        self._mp = multiprocessing.get_context("spawn")
        self._proc: Any = None
        self._results: Any = None
        self._stop_child: Any = None
        self._restarts = 0
        self._next_start = 0.0
        self._state = "starting"
        self._encoders: dict[str, str] = {}  # region -> "distilled" | "full", as the capture process reports
        self._worker_stats: dict[str, Any] = {}
        self._stages: dict[str, deque[float]] = {k: deque(maxlen=120) for k in STAGES}
        self._latency: deque[float] = deque(maxlen=120)  # capture stamp -> event, ms
        self._emitted: deque[float] = deque(maxlen=120)
        self._last: dict[str, np.ndarray] | None = None  # newest values sent (regions and the head pose)
        self._last_face = 0.0
        self._eased = True
        self._cal_request: float | None = None
        self._cal_lock = threading.Lock()
        self._cal_buffer: dict[str, list[Any]] | None = None
        self._cal_until = 0.0
        self._cal_seconds = 0.0
        self._cal_status: dict[str, Any] = {}

    # -- lifecycle ---------------------------------------------------------------------------------------
    def _open(self) -> None:
        if self.worker is None or not self.head_dir:
            raise FacerigError("--capture: this runtime has no capture pipeline (facerig serve provides it)")
        if self.mode == "landmarks" and not self.mapping.input_regions:
            log.warning("capture: the head's ARKit mapping drives no region; landmarks mode moves the head pose only")
        self.load_calibration_file()
        hub = self.context.calibration
        if hub is not None:
            hub.attach(self.request_calibration)
        self._start_worker()
        log.info("capture: %s in %s mode (its own process); calibration file %s", self.endpoint, self.mode,
                 self.calibration_file or "none (no show folder)")

    def load_calibration_file(self) -> bool:
        """Apply the calibration file when there is one (a bad one is a warning: the defaults apply)."""
        if self.calibration_file is None or not self.calibration_file.exists():
            return False
        try:
            self.calibration = load_calibration(self.calibration_file)
        except FacerigError as exc:
            log.warning("capture: %s; using the default calibration", exc)
            return False
        log.info("capture: calibration read from %s (%d frames)", self.calibration_file, self.calibration.samples)
        return True

    def _start_worker(self) -> None:
        self._results = self._mp.Queue(maxsize=self.queue_size)
        self._stop_child = self._mp.Event()
        self._proc = self._mp.Process(
            target=self.worker, name="facerig-capture", daemon=True,
            args=(self.endpoint, self.head_dir, dict(self._settings), self._loop_video, self._results,
                  self._stop_child))
        self._proc.start()
        self._state = "starting"

    def _stop_worker(self) -> None:
        if self._stop_child is not None:
            self._stop_child.set()
        proc = self._proc
        if proc is not None:
            proc.join(timeout=5.0)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=2.0)
        if self._results is not None:
            self._results.cancel_join_thread()
            self._results.close()
        self._proc = None

    def _close(self) -> None:
        hub = self.context.calibration
        if hub is not None:
            hub.detach()
        self._stop_worker()

    # -- the reader loop ---------------------------------------------------------------------------------
    def _run(self) -> None:
        while not self.stopping.is_set():
            self._supervise()
            self._take_calibration_request()
            try:
                kind, payload = self._results.get(timeout=TICK_S)
            except (queue.Empty, OSError, EOFError, ValueError):
                self._tick(time.time())
                continue
            if kind == "result":
                self.on_result(payload)
            elif kind == "stats":
                self._worker_stats = dict(payload)
                self._state = "running"
            elif kind == "hello":
                self._state = "running"
                self._encoders = dict(payload.get("encoders") or {})
                log.info("capture: process up (%s mode, regions %s%s)", payload.get("mode"), payload.get("regions"),
                         "".join(f"; {r}: {e} encoder" for r, e in sorted(self._encoders.items())))
            elif kind == "error":
                self._state = "failed"
                self.count_bad("capture_process", str(payload))

    def _supervise(self) -> None:
        """Start the capture process again, with backoff, when it has died (never while stopping)."""
        proc = self._proc
        if proc is not None and proc.is_alive():
            return
        now = time.monotonic()
        if proc is not None:
            self._restarts += 1
            self.count("process_restarts")
            delay = RESTART_S[min(self._restarts - 1, len(RESTART_S) - 1)]
            log.warning("capture: the capture process ended (exit %s); starting it again in %.0f s",
                        proc.exitcode, delay)
            self._stop_worker()
            self._next_start = now + delay
            self._state = "restarting"
        if now >= self._next_start and not self.stopping.is_set():
            self._start_worker()

    # -- results -----------------------------------------------------------------------------------------
    def on_result(self, res: Any, now: float | None = None) -> None:
        """One processed frame (a :class:`facerig.capture.live.LiveResult`) -> a control event."""
        now = time.time() if now is None else now
        self.count("results")
        for k, v in (res.stages or {}).items():
            if k in self._stages and math.isfinite(v):
                self._stages[k].append(float(v))
        if not res.face:
            self.count("no_face")
            self._tick(now)
            return
        values = self._values(res)
        if values is None:
            self.count_bad("bad_result", "a result with non-finite values")
            return
        self._record_calibration(res, now)
        axes = [(region, i, float(v)) for region, z in values.items() for i, v in enumerate(z)]
        self.emit(ControlEvent(self.source, tuple(axes), seq=int(res.seq), t=float(res.t), received=now))
        self._latency.append(max(0.0, now - float(res.t)) * 1e3)
        self._emitted.append(time.monotonic())
        self._last = values
        self._last_face = now
        self._eased = False

    def _values(self, res: Any) -> dict[str, np.ndarray] | None:
        dims = self.context.target.region_dims
        cal = self.calibration
        if self.mode == "encoder":
            raw = {r: z for r, z in (res.latents or {}).items() if r in dims and len(z) == dims[r]}
            values = cal.latents(raw, self.neutral)
        else:
            coefficients = cal.coefficients(res.features)
            values = {r: z for r, z in self.mapping.to_latents(coefficients).items() if r in dims}
        if res.head is not None:
            values[HEAD] = np.asarray(cal.head(res.head), np.float64)
        if not all(np.isfinite(z).all() for z in values.values()):
            return None
        return values

    def _tick(self, now: float) -> None:
        """No face (or no frame): hold the last values for ``hold_s``, then ease them to neutral."""
        if self._eased or self._last is None:
            return
        gone = now - self._last_face - self.hold_s
        if gone <= 0:
            return
        a = min(1.0, gone / max(self.ease_s, 1e-6))
        axes = []
        for region, z in self._last.items():
            target = np.zeros(3) if region == HEAD else self.neutral.get(region, np.zeros(len(z)))
            axes.extend((region, i, float(v)) for i, v in enumerate(z + a * (target - z)))
        self.context.target.apply(ControlEvent(self.source, tuple(axes), received=now, playback=True))
        if a >= 1.0:
            self._eased = True
            self.count("eased_to_neutral")

    # -- calibration ---------------------------------------------------------------------------------------
    def request_calibration(self, seconds: float | None = None) -> None:
        """Start a calibration window (thread-safe; called through the hub by /facerig/calibrate)."""
        with self._cal_lock:
            self._cal_request = self.calibration_s if seconds is None or not seconds > 0 else float(seconds)

    def _take_calibration_request(self) -> None:
        with self._cal_lock:
            seconds, self._cal_request = self._cal_request, None
        if seconds is None:
            return
        self._cal_buffer = {"features": [], "head": [], "latents": []}
        self._cal_until = time.time() + seconds
        self._cal_seconds = seconds
        self._cal_status = {"state": "recording", "seconds": seconds}
        log.info("capture: calibrating for %.1f s: hold a neutral face, then move (brows, eyes, jaw, lips, smile)",
                 seconds)

    def _record_calibration(self, res: Any, now: float) -> None:
        buf = self._cal_buffer
        if buf is None:
            return
        if now <= self._cal_until:
            buf["features"].append(np.asarray(res.features, np.float64))
            buf["head"].append(np.asarray(res.head if res.head is not None else (0.0, 0.0, 0.0), np.float64))
            if res.latents:
                buf["latents"].append(res.latents)
            return
        self._cal_buffer = None
        try:
            lat = {}
            if buf["latents"] and self.mode == "encoder":
                lat = {r: np.array([x[r] for x in buf["latents"] if r in x]) for r in buf["latents"][0]}
            cal = calibrate(np.array(buf["features"]), np.array(buf["head"]), lat, seconds=self._cal_seconds)
        except ValueError as exc:
            self._cal_status = {"state": "failed", "detail": str(exc)}
            self.count_bad("calibration_failed", str(exc))
            return
        self.calibration = cal
        self.count("calibrations")
        where = None
        if self.calibration_file is not None:
            try:
                where = str(save_calibration(cal, self.calibration_file))
            except OSError as exc:
                self.count_bad("calibration_not_saved", f"{self.calibration_file}: {exc}")
        self._cal_status = {"state": "done", "samples": cal.samples, "file": where}
        log.info("capture: calibrated from %d frames%s", cal.samples, f"; saved to {where}" if where else "")

    # -- status --------------------------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        now = time.monotonic()
        recent = [t for t in self._emitted if now - t <= 2.0]
        rate = (len(recent) - 1) / max(recent[-1] - recent[0], 1e-9) if len(recent) > 1 else 0.0
        w = self._worker_stats
        return {
            **super().stats(),
            "mode": self.mode, "source": self.endpoint, "state": self._state, "encoders": dict(self._encoders),
            "rate_hz": round(rate, 2),
            "processed_hz": w.get("rate_hz"),
            "frames": w.get("frames", 0), "dropped": w.get("dropped", 0),
            "results_dropped": w.get("results_dropped", 0), "reopens": w.get("reopens", 0),
            "source_errors": w.get("source_errors", 0), "source_state": w.get("state"),
            "stages_ms_p50": {k: round(float(np.median(v)), 2) for k, v in self._stages.items() if v},
            "capture_to_event_ms_p50": round(float(np.median(self._latency)), 2) if self._latency else None,
            "calibration": {"recorded": self.calibration.recorded, "samples": self.calibration.samples,
                            "file": str(self.calibration_file) if self.calibration_file else None,
                            **self._cal_status},
        }
