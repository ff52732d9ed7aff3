"""The ``pca`` region model: one linear model of a region's texture patch and its vertices together.

This is the paper's linear baseline (§6).  A single PCA runs over the concatenation
``[flattened patch, flattened vertices * w]``.  Texture values lie in [0, 1] and vertices are in mesh
units (millimetres, say), so without a weight one of the two would decide every component; ``w``
(``geometry_weight``) is chosen by default so that both parts carry the same total variance.

Latents are whitened, i.e. every axis has unit variance over the training frames, so the preview range
-4..+4 means the same here as on every other built-in model (SPEC §2).

What is stored is the decoder itself: ``basis`` rows give the change of the patch and of the vertices
for one unit step along each latent axis.  Encoding is a least-squares fit in the same weighted space
and does not assume orthogonal rows, so the axes can be rotated (:meth:`PCARegionModel.rotated`) to give
them a meaning without losing the whitening.

A linear model extrapolates without limit: far outside the training frames' latents it produces
garbage (over-bright eyes, lips through each other).  The model therefore keeps the training latents'
extent and, unless ``extrapolate`` is set, decodes a latent outside it as the nearest point of that box
widened by ``EXTENT_MARGIN``: pushing a slider further saturates instead of breaking the face.

This module imports numpy only: no torch, no GL.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from facerig.region_model import (
    RegionModel,
    TrainingContext,
    TrainingData,
    check_rotation,
    check_training_data,
)

LATENT_BOUND = 4.0  # the paper's preview range; SPEC §2 asks for at least -4..+4
TRAIN_LATENT_DIM = 20  # `facerig train`: the paper's linear baseline (§6) has 20 components
EXTENT_MARGIN = 0.15  # fraction of the training latents' range a decode may go beyond it
_RANK_TOLERANCE = 1e-10  # eigenvalues this small, relative to the largest, are treated as zero


class PCARegionModel(RegionModel):
    """Joint texture + geometry PCA with whitened latents.

    ``decode_batch(z)`` returns ``mean + z @ basis`` (patches clipped to [0, 1]); ``encode`` returns
    the least-squares latent of a patch and its vertices.
    """

    plugin_name = "pca"
    whitened = True

    def __init__(
        self,
        mean_patch: np.ndarray,
        mean_vertices: np.ndarray,
        basis_patch: np.ndarray,
        basis_vertices: np.ndarray,
        geometry_weight: float,
        latent_extent: np.ndarray | None = None,
        extrapolate: bool = False,
    ) -> None:
        """Build from the arrays :meth:`fit` computes; raises ValueError naming the array at fault.

        ``latent_extent`` is the (D, 2) low/high of the training latents; None means unbounded.
        """
        mean_patch = np.asarray(mean_patch, dtype=np.float32)
        mean_vertices = np.asarray(mean_vertices, dtype=np.float32)
        basis_patch = np.asarray(basis_patch, dtype=np.float32)
        basis_vertices = np.asarray(basis_vertices, dtype=np.float32)
        _check_shapes(mean_patch, mean_vertices, basis_patch, basis_vertices)
        if not (np.isfinite(geometry_weight) and geometry_weight > 0):
            raise ValueError(f"geometry_weight: must be a positive finite number, got {geometry_weight!r}")

        k = basis_patch.shape[0]
        self.latent_dim = k
        self.latent_bounds = np.tile(np.float32([-LATENT_BOUND, LATENT_BOUND]), (k, 1))
        self.patch_shape = (int(mean_patch.shape[0]), int(mean_patch.shape[1]))
        self.vertex_count = int(mean_vertices.shape[0])
        self.geometry_weight = float(geometry_weight)
        self.extrapolate = bool(extrapolate)
        if latent_extent is None:
            latent_extent = np.tile(np.float32([-np.inf, np.inf]), (k, 1))
        latent_extent = np.asarray(latent_extent, dtype=np.float32)
        if latent_extent.shape != (k, 2) or np.any(latent_extent[:, 0] > latent_extent[:, 1]):
            raise ValueError(f"latent_extent: expected ({k}, 2) low <= high, got {latent_extent.shape}")
        self.latent_extent = latent_extent
        margin = EXTENT_MARGIN * np.where(np.isfinite(latent_extent).all(1), latent_extent[:, 1] - latent_extent[:, 0], 0)
        self._decode_lo = latent_extent[:, 0] - margin
        self._decode_hi = latent_extent[:, 1] + margin

        self.mean_patch = mean_patch
        self.mean_vertices = mean_vertices
        self.basis_patch = basis_patch
        self.basis_vertices = basis_vertices
        # Flat views for the arithmetic; the decoder's Gram matrix in the weighted space for encoding.
        self._bp = basis_patch.reshape(k, -1).astype(np.float64)
        self._bv = basis_vertices.reshape(k, -1).astype(np.float64)
        gram = self._bp @ self._bp.T + self.geometry_weight**2 * (self._bv @ self._bv.T)
        if np.linalg.cond(gram) > 1e12:
            raise ValueError("basis_patch: the latent axes are linearly dependent, so encode is undefined")
        self._gram_inv = np.linalg.inv(gram)

    # -- fitting ------------------------------------------------------------------------------------
    @classmethod
    def fit(
        cls,
        patches: np.ndarray,
        vertices: np.ndarray,
        latent_dim: int = 2,
        geometry_weight: float | None = None,
    ) -> PCARegionModel:
        """Fit on ``(N, H, W, 3)`` patches in [0, 1] and their ``(N, V, 3)`` region vertices.

        ``geometry_weight`` scales the vertices before the PCA; by default it makes the total variance
        of the scaled vertices equal to that of the patches, so both shape the components.
        """
        patches = np.asarray(patches, dtype=np.float64)
        vertices = np.asarray(vertices, dtype=np.float64)
        n = check_training_data(patches, vertices)
        if not 1 <= latent_dim < n:
            raise ValueError(f"latent_dim: must be between 1 and N - 1 = {n - 1}, got {latent_dim}")
        if not (np.all(np.isfinite(patches)) and np.all(np.isfinite(vertices))):
            raise ValueError("patches/vertices: contain NaN or infinity")

        tex = patches.reshape(n, -1)
        geo = vertices.reshape(n, -1)
        mean_tex, mean_geo = tex.mean(0), geo.mean(0)
        tex_c, geo_c = tex - mean_tex, geo - mean_geo
        w = _balancing_weight(tex_c, geo_c) if geometry_weight is None else float(geometry_weight)
        if not (np.isfinite(w) and w > 0):
            raise ValueError(f"geometry_weight: must be a positive finite number, got {geometry_weight!r}")
        data = np.concatenate([tex_c, geo_c * w], axis=1)

        # N is small and the dimension large: diagonalise the N x N Gram matrix instead of the D x D
        # covariance.  Its eigenvectors give the scores; the components follow by one projection.
        gram = data @ data.T
        eigvals, eigvecs = np.linalg.eigh(gram)
        order = np.argsort(eigvals)[::-1][:latent_dim]
        eigvals, eigvecs = eigvals[order], eigvecs[:, order]
        if eigvals[-1] <= _RANK_TOLERANCE * max(eigvals[0], np.finfo(float).tiny):
            rank = int(np.sum(eigvals > _RANK_TOLERANCE * max(eigvals[0], np.finfo(float).tiny)))
            raise ValueError(f"patches/vertices: the training data has rank {rank} < latent_dim {latent_dim}")
        components = (eigvecs.T @ data) / np.sqrt(eigvals)[:, None]  # orthonormal rows
        # A deterministic sign: the largest loading of every component is positive.
        peak = np.abs(components).argmax(axis=1)
        signs = np.sign(components[np.arange(latent_dim), peak])
        components *= signs[:, None]

        # Whitening: the population std of the scores along component k is sqrt(eigval_k / N), so a
        # decoder row of that length makes the latents unit-variance over the training frames.
        basis = components * np.sqrt(eigvals / n)[:, None]
        scores = eigvecs * signs * np.sqrt(n)  # the training latents, (N, D), unit variance per axis
        split = tex.shape[1]
        return cls(
            mean_patch=mean_tex.reshape(patches.shape[1:]),
            mean_vertices=mean_geo.reshape(vertices.shape[1:]),
            basis_patch=basis[:, :split].reshape((latent_dim, *patches.shape[1:])),
            basis_vertices=(basis[:, split:] / w).reshape((latent_dim, *vertices.shape[1:])),
            geometry_weight=w,
            latent_extent=_extent(scores),
        )

    @classmethod
    def from_training(cls, data: TrainingData, ctx: TrainingContext) -> PCARegionModel:
        """``facerig train``: the paper's baseline, :data:`TRAIN_LATENT_DIM` components (at most N - 1, the
        rank of N centred frames), fitted in one step."""
        return cls.fit(data.float_patches(), data.vertices, latent_dim=min(TRAIN_LATENT_DIM, len(data) - 1))

    def rotated(self, rotation: np.ndarray, training_latents: np.ndarray | None = None) -> PCARegionModel:
        """The same model with latents ``z' = rotation @ z``; an orthogonal rotation keeps them whitened.

        Used to give the axes a meaning (permute, flip, or align them with known expression parameters).
        ``training_latents`` (N, D), in the unrotated axes, gives the rotated model its latent extent
        (a rotated box is not a box, so the extent is recomputed from the latents themselves).
        """
        rotation = check_rotation(rotation, self.latent_dim)
        return type(self)(
            mean_patch=self.mean_patch,
            mean_vertices=self.mean_vertices,
            basis_patch=np.tensordot(rotation, self.basis_patch.astype(np.float64), axes=1),
            basis_vertices=np.tensordot(rotation, self.basis_vertices.astype(np.float64), axes=1),
            geometry_weight=self.geometry_weight,
            latent_extent=None if training_latents is None else _extent(training_latents @ rotation.T),
            extrapolate=self.extrapolate,
        )

    # -- the RegionModel interface --------------------------------------------------------------------
    def decode_batch(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, D) latents -> ((N, H, W, 3) float32 patches in [0, 1], (N, V, 3) float32 vertices)."""
        z = np.asarray(z, dtype=np.float32)
        if z.ndim != 2 or z.shape[1] != self.latent_dim:
            raise ValueError(f"z: expected shape (N, {self.latent_dim}), got {z.shape}")
        if not self.extrapolate:
            z = np.clip(z, self._decode_lo, self._decode_hi)
        # An explicit sum over the few axes, not a matrix product: every row is computed the same way
        # whatever the batch size, so a batched decode equals single decodes bit for bit.
        patches = np.broadcast_to(self.mean_patch, (len(z), *self.mean_patch.shape)).copy()
        verts = np.broadcast_to(self.mean_vertices, (len(z), *self.mean_vertices.shape)).copy()
        for k in range(self.latent_dim):
            patches += z[:, k, None, None, None] * self.basis_patch[k]
            verts += z[:, k, None, None] * self.basis_vertices[k]
        np.clip(patches, 0.0, 1.0, out=patches)
        return patches, verts

    def encode(self, patch: np.ndarray, vertices: np.ndarray) -> np.ndarray:
        """(H, W, 3) patch and (V, 3) vertices -> (D,) latent, the least-squares fit of the decoder."""
        return self.encode_batch(np.asarray(patch)[None], np.asarray(vertices)[None])[0]

    def encode_batch(self, patches: np.ndarray, vertices: np.ndarray) -> np.ndarray:
        """(N, H, W, 3) patches and (N, V, 3) vertices -> (N, D) latents."""
        patches = np.asarray(patches, dtype=np.float64)
        vertices = np.asarray(vertices, dtype=np.float64)
        h, w = self.patch_shape
        if patches.shape[1:] != (h, w, 3):
            raise ValueError(f"patch: expected shape ({h}, {w}, 3), got {patches.shape[1:]}")
        if vertices.shape[1:] != (self.vertex_count, 3) or len(vertices) != len(patches):
            raise ValueError(f"vertices: expected shape ({self.vertex_count}, 3), got {vertices.shape[1:]}")
        n = len(patches)
        dp = patches.reshape(n, -1) - self.mean_patch.reshape(-1)
        dv = vertices.reshape(n, -1) - self.mean_vertices.reshape(-1)
        rhs = dp @ self._bp.T + self.geometry_weight**2 * (dv @ self._bv.T)
        return (rhs @ self._gram_inv.T).astype(np.float32)

    def _config(self) -> dict[str, Any]:
        return {"geometry_weight": self.geometry_weight, "extrapolate": self.extrapolate}

    def _tensors(self) -> dict[str, np.ndarray]:
        return {
            "mean_patch": self.mean_patch,
            "mean_vertices": self.mean_vertices,
            "basis_patch": self.basis_patch,
            "basis_vertices": self.basis_vertices,
            "latent_extent": self.latent_extent,
        }

    @classmethod
    def _from_saved(cls, config: dict[str, Any], tensors: dict[str, np.ndarray]) -> PCARegionModel:
        for name in ("mean_patch", "mean_vertices", "basis_patch", "basis_vertices"):
            if name not in tensors:
                raise ValueError(f"{name}: missing tensor")
        weight = config.get("geometry_weight")
        if isinstance(weight, bool) or not isinstance(weight, (int, float)):
            raise ValueError(f"geometry_weight: expected a number in config.json, got {weight!r}")
        return cls(
            mean_patch=tensors["mean_patch"],
            mean_vertices=tensors["mean_vertices"],
            basis_patch=tensors["basis_patch"],
            basis_vertices=tensors["basis_vertices"],
            geometry_weight=float(weight),
            latent_extent=tensors.get("latent_extent"),
            extrapolate=bool(config.get("extrapolate", False)),
        )


def _extent(latents: np.ndarray) -> np.ndarray:
    """(N, D) latents -> (D, 2) per-axis low and high."""
    return np.stack([latents.min(0), latents.max(0)], axis=1).astype(np.float32)


def _balancing_weight(tex_centred: np.ndarray, geo_centred: np.ndarray) -> float:
    """The vertex scale that gives geometry the same total variance as texture (1 if either is flat)."""
    tex_var = float(np.sum(tex_centred**2))
    geo_var = float(np.sum(geo_centred**2))
    if tex_var <= 0.0 or geo_var <= 0.0:
        return 1.0
    return float(np.sqrt(tex_var / geo_var))


def _check_shapes(
    mean_patch: np.ndarray, mean_vertices: np.ndarray, basis_patch: np.ndarray, basis_vertices: np.ndarray
) -> None:
    """Raise ValueError naming the first array whose shape disagrees with the others."""
    if mean_patch.ndim != 3 or mean_patch.shape[-1] != 3 or 0 in mean_patch.shape:
        raise ValueError(f"mean_patch: expected shape (H, W, 3), got {mean_patch.shape}")
    if mean_vertices.ndim != 2 or mean_vertices.shape[-1] != 3:
        raise ValueError(f"mean_vertices: expected shape (V, 3), got {mean_vertices.shape}")
    if basis_patch.ndim != 4 or basis_patch.shape[0] < 1 or basis_patch.shape[1:] != mean_patch.shape:
        raise ValueError(
            f"basis_patch: expected shape (K, {', '.join(map(str, mean_patch.shape))}) with K >= 1 "
            f"to match mean_patch, got {basis_patch.shape}"
        )
    k = basis_patch.shape[0]
    if basis_vertices.shape != (k, *mean_vertices.shape):
        raise ValueError(
            f"basis_vertices: expected shape ({k}, {mean_vertices.shape[0]}, 3) to match basis_patch and "
            f"mean_vertices, got {basis_vertices.shape}"
        )
    for name, arr in (("mean_patch", mean_patch), ("mean_vertices", mean_vertices),
                      ("basis_patch", basis_patch), ("basis_vertices", basis_vertices)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name}: contains NaN or infinity")
