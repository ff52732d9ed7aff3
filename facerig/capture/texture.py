"""Single-view texture extraction (paper §4.3 for one camera): a frame unwrapped into the head's UV space.

Every texel knows its triangle and barycentric weights in UV (:class:`UVMap`, computed once).  Through a
tracked mesh it has a 3D point, hence a pixel in the frame.  It takes that pixel's colour when it is
visible there (its depth agrees with the frame's z-buffer, and its triangle faces the camera), weighted by
the cosine of the view angle, so grazing texels count little.  The multi-view path (per-triangle camera
choice by graph cut) lives in :mod:`facerig.capture.multiview`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from facerig.capture.camera import PinholeCamera
from facerig.geom.raster import rasterize


@dataclass(frozen=True, eq=False)
class UVMap:
    """Per texel of a (size x size) texture: covering triangle (-1 none) and barycentric weights."""

    size: int
    tri_id: np.ndarray  # (S, S) int32
    bary: np.ndarray  # (S, S, 3) float64

    @classmethod
    def build(cls, triangles: np.ndarray, uvs: np.ndarray, size: int) -> UVMap:
        tex_px = np.stack([uvs[:, 0] * size, (1.0 - uvs[:, 1]) * size], 1).astype(np.float64)
        tri_id, bary = rasterize(tex_px[triangles], size, size)
        return cls(size, tri_id, bary)

    @property
    def covered(self) -> np.ndarray:
        return self.tri_id >= 0

    def window(self, roi: tuple[int, int, int, int] | None) -> tuple[np.ndarray, np.ndarray]:
        if roi is None:
            return self.tri_id, self.bary
        x, y, w, h = roi
        return self.tri_id[y : y + h, x : x + w], self.bary[y : y + h, x : x + w]


def face_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    v = vertices[triangles]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def depth_buffer(vertices_cam: np.ndarray, triangles: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    """(H, W) depth of the nearest surface per pixel (inf where there is none)."""
    px = camera.project_camera(vertices_cam)
    depth = vertices_cam[:, 2]
    # rasterize keeps the largest key, so pass -depth to keep the nearest surface.
    tri, bary = rasterize(px[triangles], camera.width, camera.height, depth=-depth[triangles])
    return np.where(tri >= 0, np.einsum("hwk,hwk->hw", bary, depth[triangles[np.maximum(tri, 0)]]), np.inf)


def unwrap(
    frame: np.ndarray,
    vertices_cam: np.ndarray,
    triangles: np.ndarray,
    camera: PinholeCamera,
    uvmap: UVMap,
    roi: tuple[int, int, int, int] | None = None,
    depth_tolerance: float = 3.0,
    zbuf: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Unwrap ``frame`` (H, W, 3) float in [0, 1] through camera-space vertices into UV texels.

    Returns (texture (h, w, 3), weight (h, w)) for the whole texture or only ``roi``; weight is 0 where
    the texel is off the mesh, hidden or back-facing, else the cosine of its view angle.
    ``depth_tolerance`` is in mesh units (mm): how far behind the z-buffer a texel may lie and still count
    as visible (it absorbs the z-buffer's sampling).  Pass ``zbuf`` (:func:`depth_buffer`) to unwrap
    several ROIs of one frame without rasterising it again.
    """
    h_img, w_img = frame.shape[:2]
    if (camera.width, camera.height) != (w_img, h_img):
        raise ValueError(f"camera is {camera.width}x{camera.height}, frame {w_img}x{h_img}")
    if zbuf is None:
        zbuf = depth_buffer(vertices_cam, triangles, camera)

    tri_id, bary = uvmap.window(roi)
    out_shape = tri_id.shape
    texture = np.zeros((*out_shape, 3))
    weight = np.zeros(out_shape)
    sel = tri_id >= 0
    if not sel.any():
        return texture, weight
    t = tri_id[sel]
    b = bary[sel]
    corners = vertices_cam[triangles[t]]  # (n, 3, 3)
    points = np.einsum("nk,nkd->nd", b, corners)
    p = camera.project_camera(points)
    normals = face_normals(vertices_cam, triangles)[t]
    view = points / np.maximum(np.linalg.norm(points, axis=1, keepdims=True), 1e-12)
    cos = -np.einsum("nd,nd->n", normals, view)  # camera looks along +z; a visible face points at it
    col = np.clip(np.floor(p[:, 0]).astype(int), 0, w_img - 1)
    row = np.clip(np.floor(p[:, 1]).astype(int), 0, h_img - 1)
    inside = (p[:, 0] >= 0) & (p[:, 0] < w_img) & (p[:, 1] >= 0) & (p[:, 1] < h_img)
    visible = inside & (cos > 0) & (points[:, 2] <= zbuf[row, col] + depth_tolerance)
    coords = [p[:, 1] - 0.5, p[:, 0] - 0.5]
    rgb = np.stack([ndimage.map_coordinates(frame[..., c], coords, order=1, mode="nearest") for c in range(3)], 1)
    texture[sel] = rgb
    weight[sel] = np.where(visible, cos, 0.0)
    return texture, weight


class TextureAccumulator:
    """A weighted mean of unwrapped frames: the head's static texture."""

    def __init__(self, size: int) -> None:
        self.sum = np.zeros((size, size, 3))
        self.weight = np.zeros((size, size))

    def add(self, texture: np.ndarray, weight: np.ndarray) -> None:
        w = weight**2  # favour frontal views strongly
        self.sum += texture * w[..., None]
        self.weight += w

    def result(self, covered: np.ndarray) -> np.ndarray:
        """The mean; texels never seen (or off the mesh) take the nearest seen texel's colour."""
        seen = self.weight > 1e-6
        tex = np.where(seen[..., None], self.sum / np.maximum(self.weight, 1e-12)[..., None], 0.0)
        if not seen.any():
            return np.full_like(tex, 0.5)
        _, (iy, ix) = ndimage.distance_transform_edt(~seen, return_indices=True)
        return np.clip(np.where(seen[..., None], tex, tex[iy, ix]), 0.0, 1.0)
