"""Expression features from FaceMesh landmarks (:data:`facerig.control.calibration.FEATURES`).

The landmarks of a frame (478 points: pixels, y down, FaceMesh's z) are first frontalised: a similarity
transform (rotation, scale, translation; Umeyama's least squares) onto the head template's neutral
vertices, fitted on points that expressions barely move (forehead, nose bridge, temples, cheekbones).
The features are then lengths on the frontalised face in units of the template's inter-ocular distance,
so head turns and the distance to the camera leave them alone; what they mean is in
:mod:`facerig.control.calibration`, which turns them into ARKit coefficients.  Costs about 0.1 ms.
"""

from __future__ import annotations

import numpy as np

from facerig.capture.facemesh import EYE_CHAINS
from facerig.control.calibration import FEATURES

# FaceMesh landmark indices (the template's vertex i is landmark MESH_LANDMARKS[i]; for i < 468 they agree).
STABLE = (10, 151, 9, 8, 168, 6, 197, 195, 5, 4, 127, 356, 234, 454, 116, 345, 123, 352, 21, 251, 54, 284)
IRIS_R, IRIS_L = 468, 473  # iris centres: the subject's right eye (around 33..133) and left (263..362)
BROW_R = (107, 66, 105, 63, 70)  # inner to outer
BROW_L = (336, 296, 334, 293, 300)
NOSE_BASE, CHIN = 2, 152
LIP_IN_UP, LIP_IN_LOW = 13, 14
LIP_OUT_UP, LIP_OUT_LOW = 0, 17
CORNER_R, CORNER_L = 61, 291


def frontalise(points: np.ndarray, reference: np.ndarray, ids: tuple[int, ...] = STABLE) -> np.ndarray:
    """``points`` (N, 3) mapped by the similarity transform that best takes ``points[ids]`` onto
    ``reference[ids]`` (Umeyama 1991)."""
    src, dst = points[list(ids)], reference[list(ids)]
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    u, s, vt = np.linalg.svd(b.T @ a)
    d = np.eye(3)
    if np.linalg.det(u @ vt) < 0:
        d[2, 2] = -1.0
    rot = u @ d @ vt
    scale = float(np.trace(np.diag(s) @ d) / max(float((a * a).sum()), 1e-12))
    return (points - ms) @ rot.T * scale + md


def facemesh_to_up(landmarks: np.ndarray) -> np.ndarray:
    """FaceMesh's pixels (x right, y down, z away from the camera) -> x right, y up, z towards the camera."""
    lm = np.asarray(landmarks, np.float64)
    return np.stack([lm[:, 0], -lm[:, 1], -lm[:, 2]], 1)


def _eye(p: np.ndarray, chains: tuple[tuple[int, ...], tuple[int, ...]], iris: int) -> tuple[float, float, float, float]:
    """(opening / width, iris x offset / width, iris y offset / width, eye centre y) of one eye."""
    upper, lower = chains
    a, b = p[upper[0]], p[upper[-1]]
    width = max(float(np.linalg.norm(a[:2] - b[:2])), 1e-6)
    inner_u, inner_l = p[list(upper[2:-2])], p[list(lower[2:-2])]
    opening = float(np.mean(inner_u[:, 1] - inner_l[:, 1])) / width
    lids = p[list(upper) + list(lower)]
    cx, cy = (a[0] + b[0]) / 2.0, float(lids[:, 1].mean())
    return opening, float(p[iris, 0] - cx) / width, float(p[iris, 1] - cy) / width, cy


def landmark_features(landmarks: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(478, 3) FaceMesh landmarks (pixels) -> (F,) features on the face frontalised onto ``reference``
    (the template's (>= 474, 3) neutral vertices, y up); the template's own features are its neutral."""
    lm = np.asarray(landmarks, np.float64)
    ref = np.asarray(reference, np.float64)
    p = frontalise(facemesh_to_up(lm), ref) if lm.shape[0] >= 478 else ref
    return _features(p, ref)


def template_features(reference: np.ndarray) -> np.ndarray:
    """The features of the template itself (its neutral): the default calibration's neutral."""
    ref = np.asarray(reference, np.float64)
    return _features(_as_landmarks(ref), ref)


def _as_landmarks(ref: np.ndarray) -> np.ndarray:
    """Template vertices (468 face points then the iris centres at 468 and 471) -> landmark indexing."""
    out = np.zeros((478, 3))
    out[:468] = ref[:468]
    out[IRIS_R] = ref[468]
    out[IRIS_L] = ref[471]
    return out


def _features(p: np.ndarray, ref: np.ndarray) -> np.ndarray:
    if p.shape[0] < 478:
        p = _as_landmarks(p)
    r = _as_landmarks(ref) if ref.shape[0] < 478 else ref
    iod = max(float(np.linalg.norm(r[IRIS_L] - r[IRIS_R])), 1e-6)
    open_r, gx_r, gy_r, ey_r = _eye(p, EYE_CHAINS[0], IRIS_R)
    open_l, gx_l, gy_l, ey_l = _eye(p, EYE_CHAINS[1], IRIS_L)
    brow_r = (p[list(BROW_R), 1] - ey_r) / iod
    brow_l = (p[list(BROW_L), 1] - ey_l) / iod
    mid = (p[LIP_OUT_UP] + p[LIP_OUT_LOW]) / 2.0
    f = {
        "eye_open_l": open_l, "eye_open_r": open_r,
        "gaze_x_l": gx_l, "gaze_x_r": gx_r, "gaze_y_l": gy_l, "gaze_y_r": gy_r,
        "brow_inner": float(brow_r[0] + brow_l[0]) / 2.0,
        "brow_outer_l": float(brow_l[-1]), "brow_outer_r": float(brow_r[-1]),
        "brow_l": float(brow_l.mean()), "brow_r": float(brow_r.mean()),
        "jaw": float(p[NOSE_BASE, 1] - p[CHIN, 1]) / iod,
        "lip_gap": float(p[LIP_IN_UP, 1] - p[LIP_IN_LOW, 1]) / iod,
        "mouth_width": float(np.linalg.norm(p[CORNER_L, :2] - p[CORNER_R, :2])) / iod,
        "corner_up_l": float(p[CORNER_L, 1] - mid[1]) / iod, "corner_up_r": float(p[CORNER_R, 1] - mid[1]) / iod,
        "corner_out_l": float(p[CORNER_L, 0] - mid[0]) / iod, "corner_out_r": float(mid[0] - p[CORNER_R, 0]) / iod,
    }
    return np.array([f[name] for name in FEATURES])
