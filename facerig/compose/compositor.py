"""The compositor: decoded region patches and vertices blended into the head's texture and mesh (paper §5.2).

Texture: each region's patch is Poisson-blended into its ROI (facerig.compose.texblend): the patch keeps its own
gradients and meets the head's texture on the ROI's outer ring, so lighting differences between the
captured patch and the static texture leave no seam.  Geometry: the head's deformation weights are fitted
to all regions' vertices jointly, and a Laplacian deformation carries what the fit cannot explain out
over a band around the regions (facerig.compose.meshblend), so a dropping jaw moves the chin as well.

The older feathered blends (an alpha ramp at the ROI border; vertex motion fading in from the border)
stay available as ``texture = "feather"`` / ``geometry = "feather"``, e.g. for heads without a basis.

Every texture blend here is affine in the patch with a fixed border, which lets a decode cache store
patches that are blended already (:meth:`Compositor.blend_patches` is pure and thread-safe).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TEXTURE_BLENDS = ("poisson", "feather", "none")
GEOMETRY_BLENDS = ("laplacian", "feather")


@dataclass(frozen=True, eq=False)
class RegionLayout:
    """Where a region lives in the head: its texture rectangle and its vertex indices."""

    name: str
    roi: tuple[int, int, int, int]  # x, y, w, h in texture pixels, origin top-left
    vertex_indices: np.ndarray  # (V_r,) int64, the order region models use


@dataclass(frozen=True)
class BlendOptions:
    """How patches and vertices are blended in (``[blend]`` in the serve config)."""

    texture: str = "poisson"  # "poisson" (paper §5.2), "feather" (alpha ramp), "none" (paste)
    poisson_solver: str = "dst"  # "dst" (exact, sine transform), "exact" (sparse LU), "jacobi" (the paper's)
    jacobi_iterations: int = 25  # the paper's iteration count for "jacobi"
    geometry: str = "laplacian"  # "laplacian" (basis fit + Laplacian deformation) or "feather"
    band: float = 0.0  # width of the Laplacian blending band in mesh units; 0 = meshblend's default
    texture_feather_px: float = 6.0  # "feather": width of the alpha ramp at the ROI border
    geometry_feather: float = 0.2  # "feather": share of the ROI's shorter side over which vertices fade in

    def validate(self) -> None:
        if self.texture not in TEXTURE_BLENDS:
            raise ValueError(f"texture: expected one of {', '.join(TEXTURE_BLENDS)}, got {self.texture!r}")
        from facerig.compose.texblend import METHODS

        if self.poisson_solver not in METHODS:
            raise ValueError(f"poisson_solver: expected one of {', '.join(METHODS)}, got {self.poisson_solver!r}")
        if self.geometry not in GEOMETRY_BLENDS:
            raise ValueError(f"geometry: expected one of {', '.join(GEOMETRY_BLENDS)}, got {self.geometry!r}")
        if self.jacobi_iterations < 1:
            raise ValueError("jacobi_iterations: must be at least 1")
        for name in ("band", "texture_feather_px", "geometry_feather"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}: must be >= 0")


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


def to_texels(patch: np.ndarray) -> np.ndarray:
    """(H, W, >=3) float in [0, 1] -> a fresh (H, W, 3) uint8 array, rounded."""
    p = np.asarray(patch[..., :3], dtype=np.float32) * np.float32(255.0)
    p += np.float32(0.5)
    np.clip(p, 0.0, 255.0, out=p)
    return p.astype(np.uint8)


class _Feather:
    """The alpha-ramp texture blend, with the same interface as facerig.compose.texblend.TextureBlender."""

    def __init__(self, base_texture: np.ndarray, roi: tuple[int, int, int, int], feather: float) -> None:
        x, y, w, h = roi
        self.alpha = feather_ramp(h, w, feather)
        self.base = base_texture[y : y + h, x : x + w].astype(np.float32) / 255.0

    def blend_batch(self, patches: np.ndarray) -> np.ndarray:
        p = np.asarray(patches, dtype=np.float32)[..., :3]
        return np.clip(self.base + self.alpha * (p - self.base), 0.0, 1.0)


class Compositor:
    """Holds the current texture and mesh; regions update their part when their latent changed.

    ``set_region`` blends and stores in one call.  The frame pipeline splits it: ``blend_patches`` (pure,
    any thread; a decode cache calls it once per grid point), then ``store`` with the blended patch.
    """

    def __init__(
        self,
        texture: np.ndarray,
        vertices: np.ndarray,
        triangles: np.ndarray,
        uvs: np.ndarray,
        basis: np.ndarray,
        regions: list[RegionLayout],
        options: BlendOptions | None = None,
    ) -> None:
        self.options = options = options or BlendOptions()
        options.validate()
        self.base_texture = np.asarray(texture, dtype=np.uint8)
        self.base_vertices = np.asarray(vertices, dtype=np.float32)
        self.texture = self.base_texture.copy()
        self.regions = {r.name: r for r in regions}
        th, tw = self.base_texture.shape[:2]
        for r in regions:
            x, y, w, h = r.roi
            if x < 0 or y < 0 or x + w > tw or y + h > th:
                raise ValueError(f"region {r.name!r}: ROI {r.roi} is outside the {tw}x{th} texture")
        self._blenders = {r.name: self._texture_blender(r.roi) for r in regions}
        self._region_vertices = {r.name: self.base_vertices[r.vertex_indices].copy() for r in regions}
        self._mesh: np.ndarray | None = self.base_vertices.copy()
        self._geometry = None
        self._vertex_weight: dict[str, np.ndarray] = {}
        if options.geometry == "laplacian" and regions:
            from facerig.compose.meshblend import GeometryBlender

            kw = {"band": options.band} if options.band > 0 else {}
            self._geometry = GeometryBlender(self.base_vertices, triangles, basis,
                                             {r.name: r.vertex_indices for r in regions}, **kw)
        else:
            for r in regions:
                d = border_distance(uvs[r.vertex_indices], r.roi, tw, th)
                ramp = options.geometry_feather * min(r.roi[2], r.roi[3])
                weight = np.clip(d / ramp, 0.0, 1.0) if ramp > 0 else np.ones_like(d)
                self._vertex_weight[r.name] = weight.astype(np.float32)[:, None]

    @classmethod
    def for_head(cls, head, options: BlendOptions | None = None) -> Compositor:
        """A compositor over a loaded :class:`facerig.head.Head`'s texture, mesh, basis and regions."""
        layouts = [RegionLayout(r.name, r.roi, head.region_vertices[r.name]) for r in head.regions]
        return cls(head.texture, head.vertices, head.triangles, head.uvs, head.basis, layouts, options)

    def _texture_blender(self, roi: tuple[int, int, int, int]):
        o = self.options
        if o.texture == "feather":
            return _Feather(self.base_texture, roi, o.texture_feather_px)
        from facerig.compose.texblend import TextureBlender

        method = o.poisson_solver if o.texture == "poisson" else "none"
        return TextureBlender(self.base_texture, roi, method=method, iterations=o.jacobi_iterations)

    # -- blending (pure) --------------------------------------------------------------------------------
    def blend_patches(self, name: str, patches: np.ndarray) -> np.ndarray:
        """(N, H, W, 3) decoded patches in [0, 1] -> the same blended into region ``name``'s ROI."""
        r = self.regions[name]
        x, y, w, h = r.roi
        if patches.ndim != 4 or patches.shape[1:3] != (h, w):
            raise ValueError(f"region {name!r}: patch is {patches.shape[2]}x{patches.shape[1]}, ROI is {w}x{h}")
        return self._blenders[name].blend_batch(patches)

    # -- state ------------------------------------------------------------------------------------------
    def store(self, name: str, blended: np.ndarray | None, vertices: np.ndarray | None) -> np.ndarray | None:
        """Store region ``name``'s blended (H, W, 3) float patch in [0, 1] and/or its (V_r, 3) vertices.

        Returns the patch as a fresh (H, W, 3) uint8 array (also written into :attr:`texture`), which the
        renderer can upload while the next frame is being prepared; None when no patch was given.
        """
        r = self.regions[name]
        texels = None
        if blended is not None:
            x, y, w, h = r.roi
            if blended.shape[:2] != (h, w):
                raise ValueError(f"region {name!r}: patch is {blended.shape[1]}x{blended.shape[0]}, ROI is {w}x{h}")
            texels = to_texels(blended)
            self.texture[y : y + h, x : x + w] = texels
        if vertices is not None:
            if vertices.shape != (len(r.vertex_indices), 3):
                raise ValueError(f"region {name!r}: {vertices.shape[0]} vertices, expected {len(r.vertex_indices)}")
            self._region_vertices[name] = np.asarray(vertices, dtype=np.float32)
            self._mesh = None
        return texels

    def set_region(self, name: str, patch: np.ndarray, vertices: np.ndarray) -> np.ndarray:
        """Blend and store one region's decoded (H, W, 3) patch in [0, 1] and (V_r, 3) vertices."""
        blended = self.blend_patches(name, np.asarray(patch)[None])[0]
        return self.store(name, blended, vertices)

    @property
    def vertices(self) -> np.ndarray:
        """The head's current (V, 3) float32 vertices (recomputed only after a region's vertices changed)."""
        if self._mesh is None:
            self._mesh = self._blend_geometry()
        return self._mesh

    def _blend_geometry(self) -> np.ndarray:
        if self._geometry is not None:
            return np.asarray(self._geometry.blend(self._region_vertices), dtype=np.float32)
        out = self.base_vertices.copy()
        for name, r in self.regions.items():
            b = self.base_vertices[r.vertex_indices]
            out[r.vertex_indices] = b + self._vertex_weight[name] * (self._region_vertices[name] - b)
        return out
