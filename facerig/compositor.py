"""The compositor: decoded region patches and vertices blended into the head's texture and mesh.

This first version blends each patch into its ROI with a feathered alpha ramp and moves the region's
vertices with a weight that fades towards the ROI border, so neither the texture nor the surface shows
a hard seam.  (Poisson image blending and Laplacian mesh blending, as in the paper's §5.2, replace the
two blends later behind the same interface.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class RegionLayout:
    """Where a region lives in the head: its texture rectangle and its vertex indices."""

    name: str
    roi: tuple[int, int, int, int]  # x, y, w, h in texture pixels, origin top-left
    vertex_indices: np.ndarray  # (V_r,) int64, the order region models use


def feather_ramp(h: int, w: int, feather: float) -> np.ndarray:
    """(h, w, 1) alpha: 0 on the ROI's outer ring, rising linearly to 1 at ``feather`` pixels inside."""
    if feather <= 0:
        return np.ones((h, w, 1), np.float32)
    ys = np.minimum(np.arange(h) + 0.5, h - np.arange(h) - 0.5)
    xs = np.minimum(np.arange(w) + 0.5, w - np.arange(w) - 0.5)
    d = np.minimum(ys[:, None], xs[None, :])
    return np.clip((d - 0.5) / feather, 0.0, 1.0).astype(np.float32)[..., None]


def border_distance(uvs: np.ndarray, roi: tuple[int, int, int, int], width: int, height: int) -> np.ndarray:
    """Distance in texels from each UV to the nearest ROI edge (positive inside)."""
    x, y, w, h = roi
    col = uvs[:, 0] * width
    row = (1.0 - uvs[:, 1]) * height
    return np.minimum.reduce([col - x, x + w - col, row - y, y + h - row])


class Compositor:
    """Holds the current texture and vertices; regions update their part when their latent changed."""

    def __init__(
        self,
        texture: np.ndarray,
        vertices: np.ndarray,
        uvs: np.ndarray,
        regions: list[RegionLayout],
        texture_feather_px: float = 6.0,
        geometry_feather: float = 0.2,
    ) -> None:
        self.base_texture = np.asarray(texture, dtype=np.uint8)
        self.base_vertices = np.asarray(vertices, dtype=np.float32)
        self.texture = self.base_texture.copy()
        self.vertices = self.base_vertices.copy()
        self.regions = {r.name: r for r in regions}
        th, tw = self.base_texture.shape[:2]
        self._alpha: dict[str, np.ndarray] = {}
        self._base_patch: dict[str, np.ndarray] = {}
        self._vertex_weight: dict[str, np.ndarray] = {}
        for r in regions:
            x, y, w, h = r.roi
            self._alpha[r.name] = feather_ramp(h, w, texture_feather_px)
            self._base_patch[r.name] = self.base_texture[y : y + h, x : x + w].astype(np.float32) / 255.0
            d = border_distance(uvs[r.vertex_indices], r.roi, tw, th)
            ramp = geometry_feather * min(w, h)
            weight = np.clip(d / ramp, 0.0, 1.0) if ramp > 0 else np.ones_like(d)
            self._vertex_weight[r.name] = weight.astype(np.float32)[:, None]

    def set_region(self, name: str, patch: np.ndarray, vertices: np.ndarray) -> None:
        """Blend one region's decoded (H, W, 3) patch in [0, 1] and (V_r, 3) vertices into the head."""
        r = self.regions[name]
        x, y, w, h = r.roi
        if patch.shape[:2] != (h, w):
            raise ValueError(f"region {name!r}: patch is {patch.shape[1]}x{patch.shape[0]}, ROI is {w}x{h}")
        if vertices.shape != (len(r.vertex_indices), 3):
            raise ValueError(f"region {name!r}: {vertices.shape[0]} vertices, expected {len(r.vertex_indices)}")
        a = self._alpha[name]
        base = self._base_patch[name]
        blended = base + a * (np.asarray(patch[..., :3], dtype=np.float32) - base)
        self.texture[y : y + h, x : x + w] = np.clip(blended * 255.0 + 0.5, 0, 255).astype(np.uint8)
        wv = self._vertex_weight[name]
        b = self.base_vertices[r.vertex_indices]
        self.vertices[r.vertex_indices] = b + wv * (np.asarray(vertices, dtype=np.float32) - b)
