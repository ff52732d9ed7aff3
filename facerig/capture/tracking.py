"""Model-based face tracking (paper §4.3): rigid pose and deformation coefficients per frame.

The first frame of a sequence is assumed to show a neutral expression: :func:`initial_pose` finds the
rigid pose that best projects the mean shape's vertices onto the detected landmarks, and that frame's
colours become the model's appearance (one colour per surface sample point, a sample being a triangle
and barycentric weights, so it moves with the deforming surface).  Every later frame is warm-started
from the previous result and solved by Gauss-Newton (Levenberg-Marquardt damped) over the rigid pose
(axis-angle rotation, translation) and the coefficients, minimising

    w_l * mean_i huber(|project(v_i) - l_i|)                        landmark reprojection (pixels)
  + w_i * mean_{p,c} huber(I_c(project(p)) - A_c(p))                intensity vs the first frame
  + w_p * sum_k (c_k / stddev_k)^2                                  coefficient prior
  + temporal terms towards the previous frame's rotation, translation and coefficients

over the sample points visible now (facing the camera, passing a z-buffer test).  Images are blurred
slightly; gradients are ``np.gradient`` of the blurred frame, sampled bilinearly.  Jacobians are
analytic (rotation by the left update ``R <- exp([dw]x) R``).

Conventions are ``facerig.capture.camera``'s: a pose maps head millimetres into OpenCV camera
coordinates, ``X_cam = s R X + t``; pixel (row i, column j) has its centre at (j + 0.5, i + 0.5).  The
camera's own extrinsics play no part: tracking works in camera coordinates.

A frame whose landmarks are missing, whose landmark RMSE after the solve exceeds a fraction of the face
size, or whose solve diverges is returned with ``ok=False`` and a reason; the tracker then forgets its
warm start and re-initialises from landmarks on the next frame that has them (the appearance captured
on the first frame is kept).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from facerig.capture.camera import FRONTAL, PinholeCamera, Pose, axis_angle, rodrigues
from facerig.geom.raster import rasterize

__all__ = [
    "DeformableModel", "FaceTracker", "TrackResult", "TrackingWeights", "initial_pose",
]


# =======================================================================================================
# The deformable model
# =======================================================================================================
@dataclass(frozen=True, eq=False)
class DeformableModel:
    """``shape(c) = mean + sum_k c_k basis_k``; ``stddev`` (K,) scales the coefficient prior."""

    mean: np.ndarray  # (V, 3)
    basis: np.ndarray  # (K, V, 3)
    stddev: np.ndarray  # (K,)

    @classmethod
    def create(cls, mean, basis=None, stddev=None) -> DeformableModel:
        mean = np.asarray(mean, dtype=np.float64)
        if mean.ndim != 2 or mean.shape[1] != 3:
            raise ValueError(f"mean: expected shape (V, 3), got {mean.shape}")
        v = len(mean)
        basis = np.zeros((0, v, 3)) if basis is None else np.asarray(basis, dtype=np.float64)
        if basis.ndim == 2 and basis.shape[1] == 3 * v:  # (K, 3V) flattened PCA rows
            basis = basis.reshape(len(basis), v, 3)
        if basis.ndim != 3 or basis.shape[1:] != (v, 3):
            raise ValueError(f"basis: expected shape (K, {v}, 3), got {basis.shape}")
        k = len(basis)
        stddev = np.ones(k) if stddev is None else np.asarray(stddev, dtype=np.float64).reshape(-1)
        if stddev.shape != (k,):
            raise ValueError(f"stddev: expected shape ({k},), got {stddev.shape}")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(basis)) and np.all(stddev > 0)):
            raise ValueError("mean and basis must be finite and stddev positive")
        return cls(mean, basis, stddev)

    @property
    def n_coeffs(self) -> int:
        return len(self.basis)

    def shape(self, coeffs: np.ndarray | None = None) -> np.ndarray:
        if coeffs is None or self.n_coeffs == 0:
            return self.mean.copy()
        return self.mean + np.tensordot(np.asarray(coeffs, dtype=np.float64), self.basis, axes=1)


@dataclass(frozen=True)
class TrackingWeights:
    """Weights of the tracking energy.  The landmark and intensity terms are means (per landmark, per
    sample point and channel), so their weights do not depend on how many points are visible."""

    landmark: float = 1.0  # per mean squared landmark residual, px^2
    intensity: float = 2000.0  # per mean squared intensity residual (images in [0, 1])
    coeff_prior: float = 0.01  # per sum_k (c_k / stddev_k)^2
    temporal_rotation: float = 0.0  # per rad^2 of rotation change from the previous frame
    temporal_translation: float = 0.0  # per mm^2 of translation change
    temporal_coeffs: float = 0.0  # per sum_k ((c_k - c_prev_k) / stddev_k)^2
    intensity_huber: float = 0.1  # Huber threshold of intensity residuals; None: least squares
    landmark_huber: float | None = 10.0  # Huber threshold of landmark residual norms, px


@dataclass(frozen=True, eq=False)
class TrackResult:
    pose: Pose
    coeffs: np.ndarray  # (K,)
    vertices: np.ndarray  # (V, 3) camera coordinates
    landmark_rmse_px: float  # sqrt(mean |residual|^2) over the frame's landmarks; nan without any
    intensity_rms: float  # RMS intensity residual over visible sample points; nan when not evaluated
    ok: bool
    reason: str | None
    iterations: int


# =======================================================================================================
# Geometry helpers
# =======================================================================================================
def _skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _projection_jacobian(cam: PinholeCamera, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) camera points -> ((N, 2) pixels, (N, 2, 3) d pixel / d point)."""
    z = np.maximum(y[:, 2], 1e-6)
    iz = 1.0 / z
    uv = np.stack([cam.fx * y[:, 0] * iz + cam.cx, cam.fy * y[:, 1] * iz + cam.cy], 1)
    g = np.zeros((len(y), 2, 3))
    g[:, 0, 0] = cam.fx * iz
    g[:, 0, 2] = -cam.fx * y[:, 0] * iz * iz
    g[:, 1, 1] = cam.fy * iz
    g[:, 1, 2] = -cam.fy * y[:, 1] * iz * iz
    return uv, g


def _pose_jacobian(g: np.ndarray, a: np.ndarray) -> np.ndarray:
    """d pixel / d (dw, dt) for points ``y = a + t`` (``a = s R X``) under ``R <- exp([dw]x) R``."""
    return np.concatenate([np.cross(a[:, None, :], g), g], axis=2)  # (N, 2, 6)


_CHUNK = 384  # rows per product: below OpenBLAS's threading threshold for these narrow matrices


def _gram(a: np.ndarray, b: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(a.T @ b, a.T @ r)`` for tall (N, P) ``a``, ``b`` and (N,) ``r``, in row chunks.

    Tall-skinny products are what Gauss-Newton spends its time on; a threaded BLAS spends more time
    waking threads than computing them (twice the frame time on a busy 2-core machine), so they are
    summed in chunks small enough to stay on the calling thread.
    """
    p = a.shape[1]
    h, g = np.zeros((p, b.shape[1])), np.zeros(p)
    for i in range(0, len(a), _CHUNK):
        ai = a[i:i + _CHUNK]
        h += ai.T @ b[i:i + _CHUNK]
        g += r[i:i + _CHUNK] @ ai
    return h, g


def _huber_weights(e: np.ndarray, delta: float | None) -> np.ndarray:
    if delta is None:
        return np.ones_like(e)
    return np.where(e <= delta, 1.0, delta / np.maximum(e, 1e-300))


def _huber(e2: np.ndarray, delta: float | None) -> np.ndarray:
    """Huber loss of residual magnitudes given their squares (equals e^2 below ``delta``)."""
    if delta is None:
        return e2
    e = np.sqrt(e2)
    return np.where(e <= delta, e2, 2.0 * delta * e - delta * delta)


def _face_size(points: np.ndarray) -> float:
    return float(np.linalg.norm(points.max(0) - points.min(0)))


def _landmark_pairs(landmarks: np.ndarray, n_vertices: int, vertex_ids) -> tuple[np.ndarray, np.ndarray]:
    """Landmarks (V, 2) or (len(vertex_ids), 2) -> (vertex ids, their landmarks), non-finite rows dropped."""
    lm = np.asarray(landmarks, dtype=np.float64)
    if lm.ndim != 2 or lm.shape[1] != 2:
        raise ValueError(f"landmarks: expected shape (N, 2), got {lm.shape}")
    if vertex_ids is None:
        if len(lm) != n_vertices:
            raise ValueError(f"landmarks: expected one per vertex ({n_vertices}), got {len(lm)}")
        ids = np.arange(n_vertices)
    else:
        ids = np.asarray(vertex_ids, dtype=np.int64).reshape(-1)
        if len(lm) == len(ids):
            pass
        elif len(lm) == n_vertices:
            lm = lm[ids]
        else:
            raise ValueError(f"landmarks: expected {len(ids)} (one per vertex id) or {n_vertices} rows, "
                             f"got {len(lm)}")
    keep = np.all(np.isfinite(lm), axis=1)
    return ids[keep], lm[keep]


# =======================================================================================================
# Rigid initialisation
# =======================================================================================================
def initial_pose(
    model_vertices: np.ndarray,
    landmarks_2d: np.ndarray,
    camera: PinholeCamera,
    vertex_ids: np.ndarray | None = None,
    *,
    iterations: int = 30,
    estimate_scale: bool = False,
    huber_px: float | None = 10.0,
) -> Pose:
    """The rigid pose projecting ``model_vertices`` (the neutral shape) onto ``landmarks_2d``.

    ``landmarks_2d`` has a row per model vertex, or a row per entry of ``vertex_ids`` when given;
    non-finite rows are ignored.  A scaled-orthographic least-squares fit gives the starting rotation
    and distance; Gauss-Newton on the perspective reprojection error (Huber-weighted beyond ``huber_px``)
    refines rotation and translation, and the scale too with ``estimate_scale`` (scale and distance are
    only weakly separable from one view, so by default the model keeps its size).
    """
    x_all = np.asarray(model_vertices, dtype=np.float64)
    ids, lm = _landmark_pairs(landmarks_2d, len(x_all), vertex_ids)
    if len(ids) < 6:
        raise ValueError(f"initial_pose needs at least 6 finite landmarks, got {len(ids)}")
    x = x_all[ids]

    # Scaled orthographic fit: xn ~ k * R[:2] @ (X - Xc) + o.
    xn = np.stack([(lm[:, 0] - camera.cx) / camera.fx, (lm[:, 1] - camera.cy) / camera.fy], 1)
    xc = x.mean(0)
    a = np.c_[x - xc, np.ones(len(x))]
    m, *_ = np.linalg.lstsq(a, xn, rcond=None)
    u, sv, vt = np.linalg.svd(m[:3].T, full_matrices=False)
    r2 = u @ vt
    k = float(sv.mean())
    if not np.isfinite(k) or k <= 0:
        rot, depth = FRONTAL.copy(), 10.0 * _face_size(x)
        centre = np.r_[0.0, 0.0, depth]
    else:
        rot = np.vstack([r2, np.cross(r2[0], r2[1])])
        depth = 1.0 / k
        centre = depth * np.r_[m[3, 0], m[3, 1], 1.0]
    t = centre - rot @ xc
    log_s = 0.0

    n_par = 7 if estimate_scale else 6
    lam = 1e-3
    cost = None
    for _ in range(iterations):
        s = math.exp(log_s)
        aa = s * x @ rot.T
        y = aa + t
        uv, g = _projection_jacobian(camera, y)
        r = uv - lm
        e = np.linalg.norm(r, axis=1)
        w = _huber_weights(e, huber_px)
        cur = float(np.sum(_huber(e * e, huber_px)))
        j = _pose_jacobian(g, aa)
        if estimate_scale:
            j = np.concatenate([j, np.einsum("nij,nj->ni", g, aa)[:, :, None]], axis=2)
        jw = j * w[:, None, None]
        h = np.einsum("nip,niq->pq", jw, j)
        b = np.einsum("nip,ni->p", jw, r)
        # Levenberg-Marquardt: accept a step only if it lowers the cost.
        for _try in range(8):
            step = -np.linalg.solve(h + lam * np.diag(np.diag(h) + 1e-9), b)
            rot_n = rodrigues(step[:3]) @ rot
            t_n = t + step[3:6]
            ls_n = log_s + (step[6] if n_par == 7 else 0.0)
            y_n = math.exp(ls_n) * x @ rot_n.T + t_n
            e_n = np.linalg.norm(y_n[:, :2] / np.maximum(y_n[:, 2:], 1e-6) * [camera.fx, camera.fy]
                                 + [camera.cx, camera.cy] - lm, axis=1)
            new = float(np.sum(_huber(e_n * e_n, huber_px))) if np.all(y_n[:, 2] > 0) else np.inf
            if new <= cur:
                rot, t, log_s = rot_n, t_n, ls_n
                lam = max(lam / 3, 1e-7)
                break
            lam *= 10
        else:
            break
        if cost is not None and cost - new < 1e-10 * max(cost, 1.0):
            break
        cost = new
    return Pose(axis_angle(rot), t, math.exp(log_s))


# =======================================================================================================
# The tracker
# =======================================================================================================
def _blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur per channel with the border repeated (scipy's ``gaussian_filter`` with ``mode="nearest"``
    and its kernel radius ``int(4 * sigma + 0.5)``), by OpenCV where it is installed."""
    radius = int(4.0 * sigma + 0.5)
    try:
        import cv2
    except ImportError:
        from scipy import ndimage

        return ndimage.gaussian_filter(img, sigma=(sigma, sigma, 0), mode="nearest", truncate=radius / sigma)
    out = cv2.GaussianBlur(img, (2 * radius + 1, 2 * radius + 1), sigmaX=sigma, sigmaY=sigma,
                           borderType=cv2.BORDER_REPLICATE)
    return out.reshape(img.shape)


def _downscale(img: np.ndarray, scale: float) -> tuple[np.ndarray, float, float]:
    """Area-average ``img`` by about ``scale``; returns it and the exact x and y factors (1, 1 without OpenCV)."""
    try:
        import cv2
    except ImportError:
        return img, 1.0, 1.0
    h, w = img.shape[:2]
    nw, nh = max(2, int(round(w * scale))), max(2, int(round(h * scale)))
    out = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA).reshape(nh, nw, -1)
    return out, nw / w, nh / h


class _Frame:
    """A preprocessed frame: blurred RGB and its gradients, sampled together bilinearly."""

    def __init__(self, rgb: np.ndarray, sigma: float, box: tuple[int, int, int, int] | None = None,
                 scale: float = 1.0):
        # ``box`` (x0, y0, x1, y1): only that part of the frame is prepared (the face's, from the previous
        # frame); a point outside it counts as outside the image.  float32 (samples are blended in float64): the blur and gradients of a 512 x 512 frame took
        # ~65 ms in float64 with scipy, ~15 ms so, and differ by < 3e-7.
        img = np.asarray(rgb)
        if img.ndim == 2:
            img = img[..., None]
        self.ox = self.oy = 0
        if box is not None:
            x0, y0, x1, y1 = box
            img = img[y0:y1, x0:x1]
            self.ox, self.oy = x0, y0
        img = img[..., :3]
        img = img.astype(np.float32) * np.float32(1 / 255) if img.dtype == np.uint8 else img.astype(np.float32)
        img = np.ascontiguousarray(img)
        # ``scale`` < 1: the image area-averaged to that size (positions in, and gradients out, stay in
        # the frame's pixels).
        self.sx = self.sy = 1.0
        if scale < 1.0:
            img, self.sx, self.sy = _downscale(img, scale)
        if sigma > 0:
            img = _blur(img, sigma)
        h, w, c = img.shape
        self.channels = c
        self.height, self.width = h, w
        gy, gx = np.gradient(img, axis=(0, 1))
        if self.sx != 1.0:
            gx *= np.float32(self.sx)
            gy *= np.float32(self.sy)
        self.stack = np.concatenate([img, gx, gy], axis=2).reshape(-1, 3 * c)

    def sample(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) pixel positions -> ((N, 3C) colour, d/dx, d/dy; (N,) inside the image)."""
        fx, fy = (xy[:, 0] - self.ox) * self.sx - 0.5, (xy[:, 1] - self.oy) * self.sy - 0.5
        inside = (fx >= 0) & (fy >= 0) & (fx <= self.width - 1) & (fy <= self.height - 1)
        fx = np.clip(fx, 0, self.width - 1.000001)
        fy = np.clip(fy, 0, self.height - 1.000001)
        x0, y0 = fx.astype(np.int64), fy.astype(np.int64)
        ax, ay = (fx - x0)[:, None], (fy - y0)[:, None]
        i = y0 * self.width + x0
        s = self.stack
        out = (s[i] * (1 - ax) + s[i + 1] * ax) * (1 - ay) + (s[i + self.width] * (1 - ax) + s[i + self.width + 1] * ax) * ay
        return out, inside


class FaceTracker:
    """Tracks pose and deformation coefficients of a deformable face model through a video.

    ``mean`` (V, 3), ``basis`` (K, V, 3) and ``stddev`` (K,) define the model, ``triangles`` (T, 3) its
    surface (counter-clockwise seen from outside).  ``landmark_ids`` names the vertices the landmarks
    passed to :meth:`track` belong to (default: one landmark per vertex).
    """

    def __init__(
        self,
        mean: np.ndarray,
        basis: np.ndarray | None,
        stddev: np.ndarray | None,
        triangles: np.ndarray,
        camera: PinholeCamera,
        weights: TrackingWeights | None = None,
        iterations: int = 10,
        *,
        landmark_ids: np.ndarray | None = None,
        max_landmark_rmse: float = 0.03,
        min_landmark_fraction: float = 0.5,
        max_samples: int = 4000,
        blur_sigma: float = 1.0,
        min_facing: float = 0.2,
        min_visible_fraction: float = 0.2,
        work_size: float | None = None,
    ):
        self.model = DeformableModel.create(mean, basis, stddev)
        self.triangles = np.asarray(triangles, dtype=np.int64)
        if self.triangles.ndim != 2 or self.triangles.shape[1] != 3:
            raise ValueError(f"triangles: expected shape (T, 3), got {self.triangles.shape}")
        self.camera = camera
        self.weights = weights or TrackingWeights()
        self.iterations = int(iterations)
        v = len(self.model.mean)
        self.landmark_ids = np.arange(v) if landmark_ids is None else np.asarray(landmark_ids, np.int64)
        self.max_landmark_rmse = float(max_landmark_rmse)
        self.min_landmark_fraction = float(min_landmark_fraction)
        self.max_samples = int(max_samples)
        self.blur_sigma = float(blur_sigma)
        self.min_facing = float(min_facing)
        self.min_visible_fraction = float(min_visible_fraction)
        self._inv_std2 = 1.0 / self.model.stddev**2
        self._previous: TrackResult | None = None
        self._samples = None  # (tri (S,), bary (S, 3), appearance (S, C), mean (S, 3), basis (S, 3, K))
        self._stride = 1.0
        # The intensity term's image: the frame scaled so that the face is at most ``work_size`` pixels
        # across (None: the frame's own resolution, as prepare and encode track).  Chosen with the
        # appearance on the first frame and kept with it, so appearance and frames are sampled alike.
        self.work_size = None if work_size is None else float(work_size)
        self._scale = 1.0

    # --------------------------------------------------------------------------------------------------
    @property
    def has_appearance(self) -> bool:
        return self._samples is not None

    def reset(self, appearance: bool = False) -> None:
        """Forget the warm start (and, with ``appearance``, the first frame's colours too)."""
        self._previous = None
        if appearance:
            self._samples = None

    def track(self, frame_rgb: np.ndarray, landmarks_2d: np.ndarray | None) -> TrackResult:
        """Track one frame: ``frame_rgb`` (H, W, 3) in [0, 1] (uint8 accepted), ``landmarks_2d`` one row
        per landmark vertex (non-finite rows: not detected) or None."""
        shape = np.shape(frame_rgb)
        if len(shape) < 2 or shape[:2] != (self.camera.height, self.camera.width):
            raise ValueError(f"frame_rgb: expected {self.camera.height}x{self.camera.width} (the camera's size), "
                             f"got shape {shape}")
        prev = self._previous
        k = self.model.n_coeffs
        ids, lm = (None, None)
        if landmarks_2d is not None:
            ids, lm = _landmark_pairs(landmarks_2d, len(self.model.mean), self.landmark_ids)
        if lm is None or len(ids) < max(6, self.min_landmark_fraction * len(self.landmark_ids)):
            why = "no landmarks" if lm is None else f"too few landmarks ({len(ids)} of {len(self.landmark_ids)})"
            return self._fail(why, prev)

        # The blurred frame and its gradients serve the intensity term and the first frame's appearance
        # only; a landmark-only solve (intensity weight 0, the live path's lean frames) skips them.
        frame = None
        if self.weights.intensity > 0 and self._samples is not None:
            frame = _Frame(frame_rgb, self.blur_sigma, self._face_box(prev, shape), self._scale)
        if prev is None:
            try:
                pose = initial_pose(self.model.mean, lm, self.camera, ids)
            except (ValueError, np.linalg.LinAlgError) as exc:
                return self._fail(f"initialisation failed: {exc}", None)
            coeffs = np.zeros(k)
            if self._samples is None:  # the first frame: assumed neutral, it becomes the appearance
                result = self._evaluate(pose, coeffs, ids, lm, 0, float("nan"))
                if result.ok:
                    self._scale = self._work_scale(result)
                    frame = _Frame(frame_rgb, self.blur_sigma, None, self._scale)
                    self._capture_appearance(frame, pose)
                    result = TrackResult(result.pose, result.coeffs, result.vertices, result.landmark_rmse_px,
                                         0.0, True, None, 0)
                self._previous = result if result.ok else None
                return result
            temporal = None
        else:
            pose, coeffs = prev.pose, prev.coeffs
            temporal = (prev.pose.matrix, prev.pose.translation, prev.coeffs)

        try:
            rot, t, coeffs, its, irms, why = self._solve(frame, ids, lm, pose, coeffs, temporal)
        except np.linalg.LinAlgError as exc:
            return self._fail(f"solve failed: {exc}", prev)
        if not (np.all(np.isfinite(rot)) and np.all(np.isfinite(t)) and np.all(np.isfinite(coeffs))):
            return self._fail("solve diverged (non-finite parameters)", prev)
        if why is not None:
            return self._fail(why, prev)
        result = self._evaluate(Pose(axis_angle(rot), t, pose.scale), coeffs, ids, lm, its, irms)
        self._previous = result if result.ok else None
        return result

    # --------------------------------------------------------------------------------------------------
    def _work_scale(self, result: TrackResult) -> float:
        if self.work_size is None:
            return 1.0
        px = self.camera.project_camera(np.asarray(result.vertices, np.float64))
        size = float((px.max(0) - px.min(0)).max()) if np.isfinite(px).all() else 0.0
        return min(1.0, self.work_size / size) if size > 0 else 1.0

    def _face_box(self, prev: TrackResult | None, shape: tuple[int, ...]) -> tuple[int, int, int, int] | None:
        """The part of the frame the intensity term can reach: the previous frame's projected mesh with a
        margin for the motion since and the blur (None: the whole frame)."""
        if prev is None or prev.vertices is None:
            return None
        px = self.camera.project_camera(np.asarray(prev.vertices, np.float64))
        if not np.isfinite(px).all():
            return None
        lo, hi = px.min(0), px.max(0)
        margin = max(24.0, 0.15 * float((hi - lo).max())) + 4.0 * self.blur_sigma + 2.0
        h, w = shape[:2]
        x0, y0 = int(max(0, np.floor(lo[0] - margin))), int(max(0, np.floor(lo[1] - margin)))
        x1, y1 = int(min(w, np.ceil(hi[0] + margin))), int(min(h, np.ceil(hi[1] + margin)))
        return None if x1 - x0 < 8 or y1 - y0 < 8 else (x0, y0, x1, y1)

    def _fail(self, reason: str, prev: TrackResult | None) -> TrackResult:
        self._previous = None
        k = self.model.n_coeffs
        if prev is not None:
            pose, coeffs, verts = prev.pose, prev.coeffs, prev.vertices
        else:
            pose, coeffs = Pose(np.full(3, np.nan), np.full(3, np.nan), 1.0), np.full(k, np.nan)
            verts = np.full(self.model.mean.shape, np.nan)
        return TrackResult(pose, coeffs.copy(), verts.copy(), float("nan"), float("nan"), False, reason, 0)

    def _evaluate(self, pose, coeffs, ids, lm, iterations, intensity_rms) -> TrackResult:
        verts = pose.apply(self.model.shape(coeffs))
        reason = None
        rmse = float("nan")
        if not np.all(np.isfinite(verts)):
            reason = "solve diverged (non-finite vertices)"
        elif np.any(verts[:, 2] <= 0):
            reason = "solve diverged (model behind the camera)"
        else:
            uv = self.camera.project_camera(verts[ids])
            rmse = float(np.sqrt(np.mean(np.sum((uv - lm) ** 2, axis=1))))
            limit = self.max_landmark_rmse * _face_size(lm)
            if not np.isfinite(rmse) or rmse > limit:
                reason = f"landmark RMSE {rmse:.2f} px above {limit:.2f} px"
        return TrackResult(pose, np.asarray(coeffs, dtype=np.float64).copy(), verts, rmse,
                           float(intensity_rms), reason is None, reason, int(iterations))

    # --------------------------------------------------------------------------------------------------
    def _facing(self, verts_cam: np.ndarray) -> np.ndarray:
        """Per triangle: the cosine between its outward normal and the direction to the camera."""
        p = verts_cam[self.triangles]
        n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        c = p.mean(1)
        return -np.einsum("ij,ij->i", n, c) / np.maximum(np.linalg.norm(n, axis=1) * np.linalg.norm(c, axis=1), 1e-12)

    def _raster(self, verts_cam: np.ndarray, stride: float):
        """Front-facing triangles rasterised with a z-buffer on a grid of ``stride`` pixels."""
        uv = self.camera.project_camera(verts_cam)
        front = np.flatnonzero(self._facing(verts_cam) > 0.0)
        w = int(math.ceil(self.camera.width / stride))
        h = int(math.ceil(self.camera.height / stride))
        tris = self.triangles[front]
        ids, bary = rasterize(uv[tris] / stride, w, h, depth=-verts_cam[tris, 2])
        tri = np.where(ids >= 0, front[np.maximum(ids, 0)], -1)
        return tri, bary

    def _capture_appearance(self, frame: _Frame, pose: Pose) -> None:
        verts = pose.apply(self.model.mean)
        uv = self.camera.project_camera(verts)
        facing = self._facing(verts)
        front = facing > 0
        tri_uv = uv[self.triangles[front]]
        e1, e2 = tri_uv[:, 1] - tri_uv[:, 0], tri_uv[:, 2] - tri_uv[:, 0]
        area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
        self._stride = stride = max(1.0, math.sqrt(area / max(self.max_samples, 1)))
        tri, bary = self._raster(verts, stride)
        rows, cols = np.nonzero(tri >= 0)
        tri, bary = tri[rows, cols], bary[rows, cols]
        keep = facing[tri] >= self.min_facing
        tri, bary, rows, cols = tri[keep], bary[keep], rows[keep], cols[keep]
        # Screen-space weights -> surface (perspective-correct) barycentric weights.
        z = verts[self.triangles[tri], 2]
        b3 = bary / z
        b3 /= b3.sum(1, keepdims=True)
        xy = np.stack([(cols + 0.5) * stride, (rows + 0.5) * stride], 1)
        colour, inside = frame.sample(xy)
        tri, b3, colour = tri[inside], b3[inside], colour[inside, : frame.channels]
        corners = self.triangles[tri]
        s_mean = np.einsum("sj,sjd->sd", b3, self.model.mean[corners])
        s_basis = np.einsum("sj,ksjd->sdk", b3, self.model.basis[:, corners])  # (S, 3, K)
        self._samples = (tri, b3, colour, s_mean, s_basis)

    def _visible_samples(self, verts_cam: np.ndarray) -> np.ndarray:
        tri, b3, _, _, _ = self._samples
        facing = self._facing(verts_cam)
        stride = self._stride
        zbuf_tri, zbuf_bary = self._raster(verts_cam, stride)
        corners = self.triangles[tri]
        p = np.einsum("sj,sjd->sd", b3, verts_cam[corners])
        uv = self.camera.project_camera(p)
        h, w = zbuf_tri.shape
        col = np.floor(uv[:, 0] / stride).astype(np.int64)
        row = np.floor(uv[:, 1] / stride).astype(np.int64)
        inb = (col >= 0) & (row >= 0) & (col < w) & (row < h)
        col, row = np.clip(col, 0, w - 1), np.clip(row, 0, h - 1)
        t_hit = zbuf_tri[row, col]
        z_hit = np.einsum("sj,sj->s", zbuf_bary[row, col], verts_cam[self.triangles[np.maximum(t_hit, 0)], 2])
        tol = 0.02 * float(np.median(verts_cam[:, 2])) if len(verts_cam) else 0.0
        vis = inb & (t_hit >= 0) & (p[:, 2] <= z_hit + tol) & (facing[tri] >= self.min_facing)
        return np.flatnonzero(vis)

    # --------------------------------------------------------------------------------------------------
    def _solve(self, frame: _Frame, ids, lm, pose: Pose, coeffs, temporal):
        """Levenberg-Marquardt damped Gauss-Newton over (dw, dt, dc).  Returns the rotation matrix,
        translation, coefficients, iterations, intensity RMS and a failure reason (None)."""
        wts = self.weights
        model = self.model
        k = model.n_coeffs
        npar = 6 + k
        scale = pose.scale
        rot, t, c = pose.matrix, pose.translation.copy(), np.asarray(coeffs, dtype=np.float64).copy()
        lm_mean = model.mean[ids]
        lm_basis = np.ascontiguousarray(np.moveaxis(model.basis[:, ids], 0, -1))  # (L, 3, K)
        w_lm = wts.landmark / max(len(ids), 1)

        use_img = wts.intensity > 0 and self._samples is not None and frame is not None
        nch = frame.channels if frame is not None else 3
        if use_img:
            vis = self._visible_samples(pose.apply(model.shape(c)))
            n_all = len(self._samples[0])
            if len(vis) < self.min_visible_fraction * n_all:
                return rot, t, c, 0, float("nan"), f"too few visible sample points ({len(vis)} of {n_all})"
            _, _, app, s_mean, s_basis = self._samples
            app, s_mean, s_basis = app[vis], s_mean[vis], s_basis[vis]
            w_img = wts.intensity / max(len(vis) * nch, 1)

        def state(rot_, t_, c_):
            """Everything the cost and the linearisation need at (rot_, t_, c_), and the cost."""
            st = {}
            xl = lm_mean + lm_basis @ c_ if k else lm_mean
            a = scale * xl @ rot_.T
            y = a + t_
            if np.any(y[:, 2] <= 0):
                return np.inf, None
            uv = self.camera.project_camera(y)
            r = uv - lm
            e2 = np.sum(r * r, axis=1)
            cost = w_lm * float(np.sum(_huber(e2, wts.landmark_huber)))
            st["lm"] = (a, y, r, np.sqrt(e2))
            if use_img:
                xs = s_mean + s_basis @ c_ if k else s_mean
                a_s = scale * xs @ rot_.T
                y_s = a_s + t_
                if np.any(y_s[:, 2] <= 0):
                    return np.inf, None
                smp, inside = frame.sample(self.camera.project_camera(y_s))
                ri = np.where(inside[:, None], smp[:, :nch] - app, 0.0)
                cost += w_img * float(np.sum(_huber(ri * ri, wts.intensity_huber)))
                st["img"] = (a_s, y_s, smp, inside, ri)
            cost += wts.coeff_prior * float(np.sum(c_ * c_ * self._inv_std2))
            if temporal is not None:
                r0, t0, c0 = temporal
                st["dw"] = axis_angle(rot_ @ r0.T)
                cost += wts.temporal_rotation * float(np.sum(st["dw"] ** 2))
                cost += wts.temporal_translation * float(np.sum((t_ - t0) ** 2))
                cost += wts.temporal_coeffs * float(np.sum((c_ - c0) ** 2 * self._inv_std2))
            return cost, st

        def jacobian(rot_, a, y, basis_pts):
            """d pixel / d (dw, dt, dc): (N, 2, P)."""
            _, g = _projection_jacobian(self.camera, y)
            jp = _pose_jacobian(g, a)
            if not k:
                return jp
            return np.concatenate([jp, (scale * g @ rot_) @ basis_pts], axis=2)

        cost, st = state(rot, t, c)
        if st is None:
            return rot, t, c, 0, float("nan"), "solve diverged (model behind the camera)"
        lam = 1e-4
        its = 0
        while its < self.iterations:
            its += 1
            # Landmarks: IRLS-weighted normal equations.
            a, y, r, e = st["lm"]
            j = jacobian(rot, a, y, lm_basis)
            jw = j * (_huber_weights(e, wts.landmark_huber) * w_lm)[:, None, None]
            hess, grad = _gram(jw.reshape(-1, npar), j.reshape(-1, npar), r.reshape(-1))
            # Intensity: per sample, the channels' gradients fold into a 2x2 structure tensor.
            if use_img:
                a_s, y_s, smp, inside, ri = st["img"]
                juv = jacobian(rot, a_s, y_s, s_basis)  # (S, 2, P)
                gxy = np.stack([smp[:, nch:2 * nch], smp[:, 2 * nch:]], axis=1)  # (S, 2, C)
                wi = _huber_weights(np.abs(ri), wts.intensity_huber) * inside[:, None] * w_img  # (S, C)
                gw = gxy * wi[:, None, :]
                tensor = gw @ np.swapaxes(gxy, 1, 2)  # (S, 2, 2)
                rhs = np.einsum("src,sc->sr", gw, ri)  # (S, 2)
                h_img, g_img = _gram(juv.reshape(-1, npar), (tensor @ juv).reshape(-1, npar), rhs.reshape(-1))
                hess += h_img
                grad += g_img
            # Prior and temporal terms.
            if k:
                hess[6:, 6:] += np.diag(wts.coeff_prior * self._inv_std2)
                grad[6:] += wts.coeff_prior * self._inv_std2 * c
            if temporal is not None:
                r0, t0, c0 = temporal
                hess[:3, :3] += wts.temporal_rotation * np.eye(3)
                grad[:3] += wts.temporal_rotation * st["dw"]
                hess[3:6, 3:6] += wts.temporal_translation * np.eye(3)
                grad[3:6] += wts.temporal_translation * (t - t0)
                if k:
                    hess[6:, 6:] += np.diag(wts.temporal_coeffs * self._inv_std2)
                    grad[6:] += wts.temporal_coeffs * self._inv_std2 * (c - c0)
            if not (np.all(np.isfinite(hess)) and np.all(np.isfinite(grad))):
                raise np.linalg.LinAlgError("non-finite normal equations")
            diag = np.diag(hess).copy()
            floor = 1e-9 * max(float(diag.max()), 1e-12)
            accepted = done = False
            for _try in range(6):
                step = -np.linalg.solve(hess + np.diag(lam * (diag + floor)), grad)
                rot_n = rodrigues(step[:3]) @ rot
                t_n, c_n = t + step[3:6], c + step[6:]
                new, st_n = state(rot_n, t_n, c_n)
                if new <= cost:
                    accepted = True
                    done = cost - new <= 1e-6 * cost or (
                        np.linalg.norm(step[:3]) < 1e-6 and np.linalg.norm(step[3:6]) < 1e-3)
                    rot, t, c, cost, st = rot_n, t_n, c_n, new, st_n
                    lam = max(lam / 3, 1e-8)
                    break
                lam *= 10
            if not accepted or done:
                break
        irms = float("nan")
        if use_img:
            ri, inside = st["img"][4], st["img"][3]
            irms = float(np.sqrt(np.mean(ri[inside] ** 2))) if inside.any() else float("nan")
        return rot, t, c, its, irms, None
