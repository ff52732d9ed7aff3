"""Pinhole cameras and rigid poses in the capture pipeline's one convention.

Head coordinates are the head asset's: millimetres (``metres_per_unit`` 0.001), x right, y up, z towards
the viewer.  Camera coordinates are OpenCV's: x right, y down, z forward, so a frontal head has rotation
``diag(1, -1, -1)``.  Pixel (row i, column j) has its centre at (j + 0.5, i + 0.5), as in
``facerig.geom.raster``.  A pose maps head points into camera coordinates: ``X_cam = s * R @ X + t``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

FRONTAL = np.diag([1.0, -1.0, -1.0])


def rodrigues(w: np.ndarray) -> np.ndarray:
    """Axis-angle (3,) -> rotation matrix (3, 3)."""
    w = np.asarray(w, dtype=np.float64)
    theta = float(np.linalg.norm(w))
    k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if theta < 1e-12:
        return np.eye(3) + k
    k /= theta
    return np.eye(3) + math.sin(theta) * k + (1 - math.cos(theta)) * (k @ k)


def axis_angle(r: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> axis-angle (3,)."""
    r = np.asarray(r, dtype=np.float64)
    cos = np.clip((np.trace(r) - 1) / 2, -1.0, 1.0)
    theta = math.acos(cos)
    if theta < 1e-9:
        return np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / 2
    if theta > math.pi - 1e-6:
        # Near 180 degrees: the axis is the eigenvector of eigenvalue 1.
        vals, vecs = np.linalg.eigh((r + r.T) / 2)
        axis = vecs[:, np.argmax(vals)]
        return axis * theta
    return theta / (2 * math.sin(theta)) * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])


@dataclass(frozen=True)
class Pose:
    """Head -> camera: ``X_cam = scale * R(rotation) @ X + translation``."""

    rotation: np.ndarray  # (3,) axis-angle
    translation: np.ndarray  # (3,) camera units (mm)
    scale: float = 1.0

    @property
    def matrix(self) -> np.ndarray:
        return rodrigues(self.rotation)

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(points, dtype=np.float64) @ self.matrix.T + self.translation

    def as_vector(self) -> np.ndarray:
        """(7,) rotation, translation, log scale: what the trackers optimise."""
        return np.r_[self.rotation, self.translation, math.log(self.scale)]

    @classmethod
    def from_vector(cls, v: np.ndarray) -> Pose:
        v = np.asarray(v, dtype=np.float64)
        return cls(v[:3].copy(), v[3:6].copy(), float(math.exp(v[6])))


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics and the camera's own pose in the world (identity for a single-camera capture)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    world_to_camera: np.ndarray = None  # (4, 4); None = identity

    @classmethod
    def from_fov(cls, width: int, height: int, fov_y_deg: float = 30.0) -> PinholeCamera:
        """A camera with unknown intrinsics: the given vertical field of view, centred principal point."""
        f = (height / 2) / math.tan(math.radians(fov_y_deg) / 2)
        return cls(width, height, f, f, width / 2, height / 2)

    @property
    def extrinsics(self) -> np.ndarray:
        return np.eye(4) if self.world_to_camera is None else np.asarray(self.world_to_camera, dtype=np.float64)

    def to_camera(self, world: np.ndarray) -> np.ndarray:
        e = self.extrinsics
        return np.asarray(world, dtype=np.float64) @ e[:3, :3].T + e[:3, 3]

    def project_camera(self, cam: np.ndarray) -> np.ndarray:
        """(N, 3) camera-space points -> (N, 2) pixel positions."""
        z = np.maximum(cam[:, 2], 1e-9)
        return np.stack([self.fx * cam[:, 0] / z + self.cx, self.fy * cam[:, 1] / z + self.cy], 1)

    def project(self, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) world points -> ((N, 2) pixels, (N,) depth along the optical axis)."""
        cam = self.to_camera(world)
        return self.project_camera(cam), cam[:, 2]

    @property
    def centre(self) -> np.ndarray:
        """The camera's centre in world coordinates."""
        e = self.extrinsics
        return -e[:3, :3].T @ e[:3, 3]


def pinhole_from_spec(spec, width: int, height: int) -> PinholeCamera:
    """The OpenCV-convention camera equal to the renderer's view of a head ``CameraSpec``.

    The renderer looks down -z with y up (OpenGL); OpenCV looks down +z with y down, hence the flip of y
    and z after the look-at.  Both put pixel j's centre at j + 0.5, so the intrinsics follow directly.
    """
    from facerig.geom.projection import look_at

    view = look_at(np.array(spec.position, float), np.array(spec.target, float), np.array(spec.up, float))
    w2c = np.diag([1.0, -1.0, -1.0, 1.0]) @ view
    f = (height / 2) / math.tan(math.radians(spec.fov_y_deg) / 2)
    return PinholeCamera(width, height, f, f, width / 2, height / 2, world_to_camera=w2c)
