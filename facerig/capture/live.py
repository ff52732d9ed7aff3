"""The live capture path (``facerig serve --capture``, ``facerig calibrate``): frames in, control values out.

Per frame, the path ``facerig encode`` takes offline (:mod:`facerig.models.encode`), made lean enough to
run live beside the render loop:

1. ``landmarks``: FaceMesh in tracking mode (:class:`facerig.capture.facemesh.FaceMeshVideo`);
2. ``track``: the warm-started model-based tracker (:class:`facerig.capture.tracking.FaceTracker`) of the
   head's neutral mesh and deformation basis, with its intensity term every ``intensity_every``-th frame
   (default every frame: a landmark-only frame between two with it moves the eyes' patch enough to cost
   the encoder's track its agreement with ``facerig encode``) on ``samples`` surface points (1000; the
   offline tracker's 4000) and fewer Gauss-Newton iterations; in ``landmarks`` mode the intensity term is
   never used, since only the pose is needed there;
3. ``patches`` (encoder mode): each region's ROI unwrapped through the tracked mesh, as ``prepare``; only
   every ``stride``-th texel where the region has a distilled live encoder
   (:mod:`facerig.capture.live_encoder`, ``facerig distill``);
4. ``encode`` (encoder mode): the distilled encoder, else ``model.encode(patch, vertices)``, per region.

Beside them the expression features of the frame (:mod:`facerig.capture.expressions`; the ``landmarks``
mode's input, and what a calibration records in either mode).  :class:`LivePipeline` is the per-frame
object; :func:`run_worker` is the body of the capture process that ``facerig serve`` spawns (the
controller ``capture`` in facerig_controllers): a reader thread keeps the newest frame of the source
(:mod:`facerig.capture.sources`), a second thread runs FaceMesh on the newest frame (native code that
leaves the GIL, so it overlaps the tracker where a core is free), the loop tracks and encodes whichever
landmarked frame is newest when it is free, and each result goes back through a bounded queue in which
the newest wins.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from facerig.errors import FacerigError

log = logging.getLogger(__name__)

MODES = ("encoder", "landmarks")
ENCODERS = ("auto", "distilled", "full")
STAGES = ("decode", "landmarks", "track", "patches", "encode")
MAX_RMSE_FRACTION = 0.04  # as facerig encode / prepare: a solve whose landmark error is larger is no face
ZBUF_SHIFT = 4  # the coarse z-buffer's polygon fill: vertices to 1/16 of a pixel
DEPTH_TOLERANCE_MM = 3.0  # unwrap's visibility tolerance (as prepare's) per z-buffer pixel of stride


@dataclass(frozen=True)
class LiveOptions:
    """The lean live path's settings (``[capture]`` in the serve config)."""

    mode: str = "encoder"  # "encoder" (the region models' encoders) | "landmarks" (coefficients -> mapping)
    intensity_every: int = 1  # encoder mode: the tracker's intensity term every N-th frame (0: never)
    iterations: int = 3  # Gauss-Newton iterations per frame (the offline tracker uses 10)
    samples: int = 600  # the intensity term's surface sample points (the offline tracker: 4000)
    intensity_size: int = 128  # the intensity term's image: scaled so the face is at most this wide (0: full size)
    fov_y_deg: float = 30.0  # the camera's assumed vertical field of view (as prepare and encode assume)
    max_size: int = 640  # frames larger than this on their longer side are scaled down before anything else
    torch_threads: int = 1  # the encoders' torch threads (the render loop has the other core)
    zbuffer_size: int = 160  # encoder mode: the visibility test's z-buffer is about this many pixels across
    # encoder mode: "auto" (a region's distilled live encoder, HEAD/live/REGION, where one imitates its
    # current model; else the full encoder), "distilled" (required: an error names the regions without),
    # "full" (the region models' own encoders on the full patches, as facerig encode)
    encoder: str = "auto"
    # the capture process's niceness (os.nice): on a machine with as many busy threads as cores the render
    # loop should win, and the capture take what is left (its rate drops first, not the frame rate)
    nice: int = 5
    # a ZeroMQ frame stream that speaks CURVE: its server's public key file and this client's secret key file
    curve_server_key: str = ""
    curve_client_key: str = ""

    def validate(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode: must be one of {', '.join(MODES)}")
        if self.encoder not in ENCODERS:
            raise ValueError(f"encoder: must be one of {', '.join(ENCODERS)}")
        if not 0 <= self.nice <= 19:
            raise ValueError("nice: must be between 0 and 19")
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
        if self.torch_threads < 1:
            raise ValueError("torch_threads: must be at least 1")
        if self.zbuffer_size < 16:
            raise ValueError("zbuffer_size: must be at least 16")


@dataclass(frozen=True, eq=False)
class LiveResult:
    """What one frame gave: with ``face`` False only the stage times and stamps are meaningful."""

    seq: int  # the source's frame number
    t: float  # when the frame was captured (Unix seconds): a camera's read time, a file's presentation time
    face: bool
    features: np.ndarray | None = None  # (F,) expression features
    head: tuple[float, float, float] | None = None  # tracked yaw, pitch, roll (degrees, facerig's convention)
    latents: dict[str, list[float]] | None = None  # encoder mode: region -> latents
    stages: dict[str, float] = field(default_factory=dict)  # milliseconds
    reason: str = ""  # why there is no face


def head_ypr(rotation: np.ndarray) -> tuple[float, float, float]:
    """A tracked rotation (head -> OpenCV camera) -> facerig's yaw, pitch, roll in degrees, as the camera
    sees the performer (not mirrored: a performer turning to the image's right turns the head so)."""
    from facerig.capture.camera import FRONTAL
    from facerig.wire.pose import rotation_to_ypr

    return rotation_to_ypr(FRONTAL @ np.asarray(rotation, np.float64))


def coarse_depth_buffer(vertices_cam: np.ndarray, triangles: np.ndarray, camera: Any, stride: int,
                        expand: bool = True) -> np.ndarray:
    """:func:`facerig.capture.texture.depth_buffer` ``stride`` times coarser: the visibility test of a live
    frame at a fraction of the cost.  ``expand``: repeated up to the frame's size; else the coarse buffer
    itself, which :meth:`RegionUnwrap.patch` reads with its ``zbuf_stride``.

    Where the exact buffer interpolates each pixel's depth, this one paints the triangles that face the
    camera far to near (OpenCV's polygon fill, sub-pixel vertices), each with the depth of its farthest
    corner: 2 ms where the exact rasteriser took 6-7 (the demo head at 512 px, stride 3).  A pixel's value
    is then at most one triangle's depth span behind the surface, so a texel of the visible surface passes
    unwrap's depth test, and what a nearer surface hides by more than that span plus the tolerance stays
    hidden; only on the fill's edge pixels (a nearer triangle's outline, about 1%) can it be in front.
    Against the exact buffer at full size, the demo head's region patches differ on under 1% of their
    texels (0.7% with the head turned 30 degrees; the exact rasteriser at this stride: 0.5%)."""
    import cv2

    if stride <= 1:
        from facerig.capture.texture import depth_buffer

        return depth_buffer(vertices_cam, triangles, camera)
    w, h = -(-camera.width // stride), -(-camera.height // stride)
    # Only the triangles that face the camera: a texel must face it to be sampled at all, and what hides
    # one on a face mesh (the nose, a cheek) faces the camera too.
    v = vertices_cam[triangles]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    front = np.asarray(triangles)[np.einsum("td,td->t", n, v.mean(1)) < 0.0]
    far = vertices_cam[:, 2][front].max(1)
    order = np.argsort(-far, kind="stable")
    # Pixel (row i, column j) has its centre at (j + 0.5, i + 0.5) (facerig.geom.raster); OpenCV's at (j, i).
    pts = np.round((camera.project_camera(vertices_cam) / stride - 0.5) * (1 << ZBUF_SHIFT)).astype(np.int32)
    zc = np.full((h, w), np.inf, np.float32)
    for tri, z in zip(pts[front[order]], far[order].tolist(), strict=True):
        cv2.fillConvexPoly(zc, tri, z, lineType=cv2.LINE_8, shift=ZBUF_SHIFT)
    zc = zc.astype(np.float64)
    if not expand:
        return zc
    return np.repeat(np.repeat(zc, stride, 0), stride, 1)[: camera.height, : camera.width]


class RegionUnwrap:
    """One region's texels unwrapped from a frame through the tracked mesh, as
    :func:`facerig.capture.texture.unwrap` does, with the per-head work done once (which texels the mesh
    covers, their triangles and barycentric weights) and the colours sampled by OpenCV's ``remap`` (all
    three channels in one pass; bilinear with the border repeated, as unwrap's ``map_coordinates``)."""

    def __init__(self, uvmap: Any, roi: tuple[int, int, int, int], triangles: np.ndarray, static: np.ndarray,
                 stride: int = 1, phase: int = 0) -> None:
        from facerig.capture.live_encoder import sample_grid

        tri_id, bary = uvmap.window(roi)
        x, y, w, h = roi
        static = static[y : y + h, x : x + w]
        if stride > 1:  # a distilled encoder's coarse patch: every stride-th texel (live_encoder.subsample)
            rows, cols = sample_grid(h, stride, phase)[:, None], sample_grid(w, stride, phase)[None, :]
            tri_id, bary, static = tri_id[rows, cols], bary[rows, cols], static[rows, cols]
        self.shape = tri_id.shape
        self.sel = np.flatnonzero(tri_id.reshape(-1) >= 0)
        t = tri_id.reshape(-1)[self.sel]
        self.t = t
        self.b = bary.reshape(-1, 3)[self.sel]
        self.corners = np.asarray(triangles, np.int64)[t]  # (n, 3) vertex ids
        self.tris, self.t_local = np.unique(t, return_inverse=True)  # the triangles this ROI uses
        self.tri_corners = np.asarray(triangles, np.int64)[self.tris]
        self.static = np.ascontiguousarray(static, np.float32)

    def patch(self, frame: np.ndarray, vertices_cam: np.ndarray, normals: np.ndarray, camera: Any,
              zbuf: np.ndarray, tolerance: float, zbuf_stride: int = 1) -> np.ndarray:
        """(h, w, 3) float32 patch in [0, 1], quantised to 8 bits like the training patches; texels that
        are hidden, grazing or off the mesh take the head's static texture (as prepare and encode)."""
        import cv2

        b, c = self.b, self.corners
        v = vertices_cam
        # Per vertex once, then per texel a barycentric blend: the texel's pixel (screen-space, exact to
        # well under a pixel for triangles this small), its depth, and its triangle's view cosine.
        uv = camera.project_camera(v)
        uv_t = b[:, 0:1] * uv[c[:, 0]] + b[:, 1:2] * uv[c[:, 1]] + b[:, 2:3] * uv[c[:, 2]]
        z = b[:, 0] * v[c[:, 0], 2] + b[:, 1] * v[c[:, 1], 2] + b[:, 2] * v[c[:, 2], 2]
        centres = v[self.tri_corners].mean(1)
        view = centres / np.maximum(np.linalg.norm(centres, axis=1, keepdims=True), 1e-12)
        cos = -np.einsum("nd,nd->n", normals[self.tris], view)[self.t_local]
        p = uv_t
        h_img, w_img = frame.shape[:2]
        col = np.clip(p[:, 0].astype(np.int64), 0, w_img - 1)
        row = np.clip(p[:, 1].astype(np.int64), 0, h_img - 1)
        inside = (p[:, 0] >= 0) & (p[:, 0] < w_img) & (p[:, 1] >= 0) & (p[:, 1] < h_img)
        if zbuf_stride > 1:
            row, col = row // zbuf_stride, col // zbuf_stride
        visible = inside & (cos > 0) & (z <= zbuf[row, col] + tolerance)
        n = self.shape[0] * self.shape[1]
        mx, my = np.full(n, -1.0, np.float32), np.full(n, -1.0, np.float32)
        mx[self.sel], my[self.sel] = p[:, 0] - 0.5, p[:, 1] - 0.5
        tex = cv2.remap(frame, mx.reshape(self.shape), my.reshape(self.shape), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE).astype(np.float32) / 255.0
        a = np.zeros(n, np.float32)
        a[self.sel] = np.clip(np.where(visible, cos, 0.0) / 0.25, 0.0, 1.0)
        a = a.reshape(*self.shape, 1)
        out = a * tex + (1 - a) * self.static
        return np.floor(np.clip(out, 0.0, 1.0) * 255 + 0.5) / 255.0


class LivePipeline:
    """Landmarks -> tracker -> patches -> encoders for one head; :meth:`process` one frame at a time."""

    def __init__(self, head_dir: str | Path, options: LiveOptions, registry: Any = None) -> None:
        from facerig.capture.facemesh import FaceMeshVideo
        from facerig.capture.template import Template
        from facerig.capture.texture import UVMap
        from facerig.capture.tracking import TrackingWeights
        from facerig.geom.raster import rasterize
        from facerig.head import load_head
        from facerig.registry import Registry, load_region_models

        options.validate()
        self.options = options
        self.head = head = load_head(head_dir)
        try:
            self.template = Template.from_head(head)
        except ValueError as exc:
            raise FacerigError(str(exc)) from None
        self.encoder = options.mode == "encoder"
        self.models: dict[str, Any] = {}
        self.live_encoders: dict[str, Any] = {}
        self.encoders: dict[str, str] = {}  # region -> "distilled" | "full" (encoder mode)
        if self.encoder:
            if not head.regions:
                raise FacerigError(f"{head.root}: the head has no regions to encode")
            self.models = load_region_models(head, registry or Registry())
            self._torch_threads()
            tw, th = head.spec.texture.width, head.spec.texture.height
            tex_px = np.stack([head.uvs[:, 0] * tw, (1.0 - head.uvs[:, 1]) * th], 1).astype(np.float64)
            tri_id, bary = rasterize(tex_px[head.triangles], tw, th)
            self.uvmap = UVMap(tw, tri_id, bary)
            static = head.texture.astype(np.float64) / 255.0
            self.live_encoders = self._live_encoders(options.encoder)
            self.unwrappers = {}
            for r in head.regions:
                enc = self.live_encoders.get(r.name)
                self.unwrappers[r.name] = RegionUnwrap(self.uvmap, r.roi, head.triangles, static,
                                                       *((enc.stride, enc.phase) if enc else (1, 0)))
        self.neutral = head.vertices.astype(np.float64)
        self.basis = head.basis.astype(np.float64)
        self.face_size = float(np.linalg.norm(self.neutral.max(0) - self.neutral.min(0)))
        full = TrackingWeights()
        self._weights_full, self._weights_lean = full, replace(full, intensity=0.0)
        self._tracker = None
        self._size: tuple[int, int] | None = None
        self._tracked = 0
        self.facemesh = FaceMeshVideo()

    def _live_encoders(self, choice: str) -> dict[str, Any]:
        """The distilled encoders this pipeline uses, per region (``encoders`` says which runs where)."""
        from facerig.capture.live_encoder import find_live_encoder

        found: dict[str, Any] = {}
        if choice == "full":
            self.encoders = {r.name: "full" for r in self.head.regions}
            return found
        missing = []
        for r in self.head.regions:
            enc, why = find_live_encoder(self.head, r.name)
            if enc is None:
                missing.append(f"{r.name}: {why}")
                self.encoders[r.name] = "full"
            else:
                found[r.name] = enc
                self.encoders[r.name] = "distilled"
        if missing and choice == "distilled":
            raise FacerigError(f"{self.head.root}: encoder = distilled, but {'; '.join(missing)}")
        for line in missing:
            log.info("capture: full encoder for %s", line)
        return found

    def _torch_threads(self) -> None:
        import sys

        if "torch" in sys.modules:
            import torch

            torch.set_num_threads(self.options.torch_threads)

    def close(self) -> None:
        self.facemesh.close()

    def _tracker_for(self, width: int, height: int):
        from facerig.capture.camera import PinholeCamera
        from facerig.capture.tracking import FaceTracker

        if self._size != (width, height) or self._tracker is None:
            head = self.head
            k = len(head.basis)
            stddev = np.maximum(np.linalg.norm(head.basis.reshape(k, -1), axis=1), 1e-9) if k else np.ones(0)
            self.camera = PinholeCamera.from_fov(width, height, self.options.fov_y_deg)
            self._tracker = FaceTracker(head.vertices, head.basis, stddev, head.triangles, self.camera,
                                        iterations=self.options.iterations, max_samples=self.options.samples,
                                        work_size=self.options.intensity_size or None)
            self._size = (width, height)
            self._tracked = 0
        return self._tracker

    def landmarks(self, rgb: np.ndarray) -> tuple[np.ndarray | None, float]:
        """FaceMesh's landmarks of the next frame (tracking mode: frames in order) and the milliseconds."""
        t0 = time.perf_counter()
        lm = self.facemesh(rgb)
        return lm, (time.perf_counter() - t0) * 1e3

    def process(self, rgb: np.ndarray, seq: int = 0, t: float | None = None,
                stages: dict[str, float] | None = None, landmarks: Any = ...) -> LiveResult:
        """One (H, W, 3) uint8 RGB frame -> its result; stage times in milliseconds.  ``landmarks``: the
        frame's FaceMesh result when another thread found it already (with ``stages["landmarks"]``)."""
        from facerig.capture.expressions import landmark_features

        t = time.time() if t is None else t
        st = dict(stages or {})
        if landmarks is ...:
            lm, st["landmarks"] = self.landmarks(rgb)
        else:
            lm = landmarks
        t1 = time.perf_counter()
        tracker = self._tracker_for(rgb.shape[1], rgb.shape[0])
        if lm is None:
            tracker.reset()
            return LiveResult(seq, t, False, stages=st, reason="no face")
        features = landmark_features(lm, self.neutral)
        every = self.options.intensity_every
        use_img = self.encoder and every > 0 and self._tracked % every == 0
        tracker.weights = self._weights_full if use_img else self._weights_lean
        res = tracker.track(rgb, self.template.landmarks_to_vertices(lm[:, :2]))
        if res.ok:
            px_face = self.face_size * self.camera.fy / max(float(np.median(res.vertices[:, 2])), 1e-6)
            if res.landmark_rmse_px > MAX_RMSE_FRACTION * px_face:
                res = replace(res, ok=False, reason=f"landmark RMSE {res.landmark_rmse_px:.1f} px too high")
                tracker.reset()
        t2 = time.perf_counter()
        st["track"] = (t2 - t1) * 1e3
        if not res.ok:
            return LiveResult(seq, t, False, features=features, stages=st, reason=res.reason or "not tracked")
        self._tracked += 1
        head = head_ypr(res.pose.matrix)
        latents = None
        if self.encoder:
            latents = self._encode(rgb, res, st)
        return LiveResult(seq, t, True, features=features, head=head, latents=latents, stages=st)

    def _encode(self, rgb: np.ndarray, res, st: dict[str, float]) -> dict[str, list[float]]:
        head = self.head
        t0 = time.perf_counter()
        vc = np.asarray(res.vertices, np.float64)
        stride = max(1, round(max(self.camera.width, self.camera.height) / self.options.zbuffer_size))
        zbuf = coarse_depth_buffer(vc, head.triangles, self.camera, stride, expand=False)
        tolerance = DEPTH_TOLERANCE_MM * stride
        k = len(self.basis)
        shape = self.neutral + np.tensordot(np.asarray(res.coeffs, np.float64), self.basis, axes=1) if k else self.neutral
        from facerig.capture.texture import face_normals

        normals = face_normals(vc, head.triangles)
        frame = np.ascontiguousarray(rgb)
        inputs = {}
        for spec in head.regions:
            patch = self.unwrappers[spec.name].patch(frame, vc, normals, self.camera, zbuf, tolerance,
                                                     zbuf_stride=stride if stride > 1 else 1)
            inputs[spec.name] = (patch.astype(np.float32), shape[head.region_vertices[spec.name]].astype(np.float32))
        t1 = time.perf_counter()
        latents = {}
        for name, (p, v) in inputs.items():
            enc = self.live_encoders.get(name)
            z = enc.encode(p, v) if enc is not None else self.models[name].encode(p, v)
            latents[name] = [float(x) for x in np.asarray(z, np.float64).reshape(-1)]
        st["patches"] = (t1 - t0) * 1e3
        st["encode"] = (time.perf_counter() - t1) * 1e3
        return latents


# -- the capture process -------------------------------------------------------------------------------------
def _put_newest(q: Any, item: Any) -> bool:
    """Put without blocking; when the queue is full drop its oldest item first.  False when one was dropped."""
    try:
        q.put_nowait(item)
        return True
    except queue.Full:
        pass
    try:
        q.get_nowait()
    except queue.Empty:
        pass
    try:
        q.put_nowait(item)
    except queue.Full:
        pass
    return False


class _Newest:
    """The one-slot hand-off between the capture process's two stages: the newest item wins (a replaced
    one is counted by the caller), and the first stage can ask when to start its next frame so that it
    is ready just as the second stage is free (:meth:`wait_for_slot`): a frame landmarked earlier would
    only wait, growing older, and FaceMesh on frames that are then replaced costs the render loop CPU."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Any = None
        self._busy_since: float | None = None  # when the second stage took its current item
        self._busy_s: float | None = None  # its recent time per item (an exponential average)

    def put(self, item: Any) -> bool:
        """False when an item nobody took was replaced."""
        with self._cond:
            replaced = self._item is not None
            self._item = item
            self._cond.notify_all()
        return not replaced

    def take(self, timeout: float) -> Any:
        with self._cond:
            if self._item is None:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            if item is not None:
                self._busy_since = time.monotonic()
                self._cond.notify_all()
            return item

    def done(self) -> None:
        """The second stage finished the item it took last."""
        with self._cond:
            if self._busy_since is not None:
                took = time.monotonic() - self._busy_since
                self._busy_s = took if self._busy_s is None else 0.8 * self._busy_s + 0.2 * took
            self._busy_since = None
            self._cond.notify_all()

    def wait_for_slot(self, lead_s: float, timeout: float) -> bool:
        """Wait until an item started now would be ready about when the second stage is free (``lead_s``:
        how long the first stage takes); False after ``timeout`` without that."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                now = time.monotonic()
                wait = deadline - now
                if self._item is None:
                    if self._busy_since is None:
                        return True
                    start_at = self._busy_since + (self._busy_s or 0.0) - lead_s
                    if now >= start_at:
                        return True
                    wait = min(wait, start_at - now)
                if now >= deadline:
                    return False
                self._cond.wait(max(wait, 0.001))


def _landmark_stage(reader: Any, pipeline: LivePipeline, handoff: _Newest, stop: Any, counters: dict[str, int]) -> None:
    """The capture process's first stage: FaceMesh on the newest frame, timed to be ready as the second
    stage is free, and handed to it."""
    last = -1
    cost_s = 0.0
    while not stop.is_set():
        if not handoff.wait_for_slot(cost_s + 0.003, timeout=0.1):
            continue
        item = reader.newest(after=last, timeout=0.1)
        if item is None:
            continue
        last = item.seq
        try:
            lm, ms = pipeline.landmarks(item.rgb)
        except Exception as exc:  # noqa: BLE001 - counted; the frame goes on as one without a face
            counters["errors"] = counters.get("errors", 0) + 1
            log.debug("capture: FaceMesh failed: %s", exc)
            lm, ms = None, 0.0
        cost_s = ms / 1e3 if cost_s == 0.0 else 0.8 * cost_s + 0.2 * ms / 1e3
        if not handoff.put((item, lm, ms)):
            counters["landmarked_dropped"] = counters.get("landmarked_dropped", 0) + 1


def run_worker(source: str, head_dir: str, settings: dict[str, Any], loop: bool, results: Any, stop: Any,
               stats_every_s: float = 0.5) -> None:
    """The capture process: read ``source``'s newest frames and process them until ``stop`` is set.

    ``settings`` are :class:`LiveOptions` fields (plain values: they cross a spawn).  ``results`` (a
    bounded multiprocessing queue) receives ``("hello", info)`` once, ``("result", LiveResult)`` per
    processed frame and ``("stats", counters)`` every ``stats_every_s``; a full queue drops its oldest
    item (counted as ``results_dropped``).  An error that ends the process goes out as ``("error", text)``.
    """
    from facerig.capture.sources import open_source
    from facerig.infra.logoutput import LogOutput

    # never blocked by a stderr nobody reads (it is the server's): lines are dropped and counted instead
    output = LogOutput(level=logging.WARNING, fmt="facerig capture: %(message)s").start()
    try:
        _run_worker(source, head_dir, settings, loop, results, stop, stats_every_s, open_source)
    finally:
        output.stop()


def _run_worker(source: str, head_dir: str, settings: dict[str, Any], loop: bool, results: Any, stop: Any,
                stats_every_s: float, open_source: Any) -> None:
    counters = {"results_dropped": 0, "processed": 0, "no_face": 0}
    try:
        options = LiveOptions(**settings)
        pipeline = LivePipeline(head_dir, options)  # validates the options
        if options.nice and hasattr(os, "nice"):
            os.nice(options.nice)
    except Exception as exc:  # noqa: BLE001 - the parent logs it and keeps the show going
        _put_newest(results, ("error", f"{type(exc).__name__}: {exc}"))
        return
    curve = (options.curve_server_key, options.curve_client_key) if options.curve_server_key else None
    reader = open_source(source, loop=loop, max_size=options.max_size, curve=curve)
    thread = threading.Thread(target=reader.run, args=(stop,), name="facerig-capture-reader", daemon=True)
    thread.start()
    # Two stages, each on the newest input it can get: FaceMesh (native code, without the GIL) on its own
    # thread, the tracker, patches and encoders here, so the two overlap where a core is free.
    handoff = _Newest()
    marker = threading.Thread(target=_landmark_stage, args=(reader, pipeline, handoff, stop, counters),
                              name="facerig-capture-landmarks", daemon=True)
    marker.start()
    _put_newest(results, ("hello", {"mode": options.mode, "source": source, "regions": sorted(pipeline.models),
                                    "encoders": pipeline.encoders}))
    rates: list[float] = []
    next_stats = time.monotonic()
    try:
        while not stop.is_set():
            got = handoff.take(timeout=0.1)
            now = time.monotonic()
            if now >= next_stats:
                next_stats = now + stats_every_s
                recent = [x for x in rates if now - x <= 2.0]
                rates[:] = recent
                rate = (len(recent) - 1) / max(recent[-1] - recent[0], 1e-9) if len(recent) > 1 else 0.0
                _put_newest(results, ("stats", {**counters, **reader.stats(), "rate_hz": round(rate, 2)}))
            if got is None:
                continue
            item, lm, lm_ms = got
            try:
                res = pipeline.process(item.rgb, item.seq, item.t, {"decode": item.decode_ms, "landmarks": lm_ms},
                                       landmarks=lm)
            except Exception as exc:  # noqa: BLE001 - one bad frame is counted, the next one is tried
                counters["errors"] = counters.get("errors", 0) + 1
                if counters["errors"] == 1:
                    log.exception("capture: processing a frame failed")
                res = LiveResult(item.seq, item.t, False, reason=f"error: {exc}")
            handoff.done()
            counters["processed"] += 1
            rates.append(time.monotonic())
            if not res.face:
                counters["no_face"] += 1
            if not _put_newest(results, ("result", res)):
                counters["results_dropped"] += 1
    finally:
        stop.set()
        thread.join(timeout=2.0)
        marker.join(timeout=2.0)
        pipeline.close()

