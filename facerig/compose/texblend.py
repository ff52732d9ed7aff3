"""Poisson integration of a decoded region patch into the head texture (Paier et al. 2020, §5.2).

A region model decodes a patch for its ROI; pasted as it is, any difference in lighting or colour
between the patch and the static head texture shows as a seam along the ROI's border.  Poisson image
editing (Pérez et al. 2003) keeps the patch's own gradients inside the ROI and takes the values on the
ROI's outermost ring of pixels from the original texture: inside, ``Laplacian(f) = Laplacian(patch)``
(5-point stencil), on the ring ``f = base``.  The texture outside the ROI is never modified and the ring
equals it, so the result has no seam against it.

Methods (``METHODS``):

- ``"jacobi"``: the paper's, a fixed 3x3 convolution iterated ``iterations`` times (25 in the paper) in
  torch, started from the patch; an approximation that only moves pixels near the border much.
- ``"exact"``: the reference, a sparse 5-point system over the interior pixels, factorised once.
- ``"dst"``: the same exact solution in O(n log n): ``f = patch + c``, ``c`` harmonic inside with
  ``c = base - patch`` on the ring, solved with a type-1 discrete sine transform (agrees with
  ``"exact"`` to ~2e-7; the default).
- ``"none"``: the patch, clipped (blending off).

Linearity: with the border fixed, every method maps the patch to ``A @ patch + c(base)``, an affine
function of the patch (before the final clip to [0, 1]).  So a cache of decoded patches may store the
already-blended patches, and blending a weighted mean of patches equals the weighted mean of their
blends when the weights sum to one.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.fft
import scipy.sparse as sp
import scipy.sparse.linalg as spla

METHODS: tuple[str, ...] = ("jacobi", "exact", "dst", "none")

_BATCH_CHUNK = 16  # patches per vectorised solve in blend_batch (bounds the float64 temporaries)


def _check_roi(roi: Any, width: int, height: int) -> tuple[int, int, int, int]:
    try:
        x, y, w, h = (int(v) for v in roi)
    except (TypeError, ValueError):
        raise ValueError(f"roi must be four integers (x, y, w, h), got {roi!r}") from None
    if w <= 0 or h <= 0:
        raise ValueError(f"roi {(x, y, w, h)}: width and height must be positive")
    if x < 0 or y < 0 or x + w > width or y + h > height:
        raise ValueError(f"roi {(x, y, w, h)} lies outside the {width}x{height} texture")
    return x, y, w, h


def _neighbour_sum(a: np.ndarray) -> np.ndarray:
    """Sum of the 4 neighbours of every interior pixel of ``a`` (..., h, w, C) -> (..., h-2, w-2, C)."""
    return a[..., :-2, 1:-1, :] + a[..., 2:, 1:-1, :] + a[..., 1:-1, :-2, :] + a[..., 1:-1, 2:, :]


def _laplacian(a: np.ndarray) -> np.ndarray:
    """5-point Laplacian on the interior pixels of ``a`` (..., h, w, C) -> (..., h-2, w-2, C)."""
    return _neighbour_sum(a) - 4.0 * a[..., 1:-1, 1:-1, :]


def _ring_only(a: np.ndarray) -> np.ndarray:
    """A copy of ``a`` (..., h, w, C) with its interior set to zero."""
    out = a.copy()
    out[..., 1:-1, 1:-1, :] = 0.0
    return out


def _dirichlet_laplacian(m: int, n: int) -> sp.csc_matrix:
    """The 5-point Laplacian on an m x n grid (row-major) with zero Dirichlet values outside."""

    def tri(k: int) -> sp.csr_matrix:
        return sp.diags([np.ones(k - 1), -2.0 * np.ones(k), np.ones(k - 1)], [-1, 0, 1], format="csr")

    return (sp.kron(tri(m), sp.identity(n)) + sp.kron(sp.identity(m), tri(n))).tocsc()


class TextureBlender:
    """Blends decoded patches into one region of a fixed head texture (built once per region).

    ``base_texture`` is (H, W, 3) uint8 (or float in [0, 1]); ``roi`` = (x, y, w, h) in texels, origin
    top-left.  ``iterations`` is used by ``"jacobi"`` only.  A ROI with ``w < 3`` or ``h < 3`` has no
    interior: every pixel is on the ring and every blending method returns the base texture's ROI.
    """

    def __init__(
        self,
        base_texture: np.ndarray,
        roi: tuple[int, int, int, int],
        method: str = "dst",
        iterations: int = 25,
    ) -> None:
        if method not in METHODS:
            raise ValueError(f"method: unknown blending method {method!r}; expected one of {METHODS}")
        base = np.asarray(base_texture)
        if base.ndim != 3 or base.shape[2] != 3:
            raise ValueError(f"base_texture: expected shape (H, W, 3), got {base.shape}")
        if base.dtype == np.uint8:
            base = base.astype(np.float64) / 255.0
        elif np.issubdtype(base.dtype, np.floating):
            base = base.astype(np.float64)
        else:
            raise ValueError(f"base_texture: expected uint8 or float, got {base.dtype}")
        if int(iterations) < 0:
            raise ValueError(f"iterations: must be >= 0, got {iterations}")
        self.roi = _check_roi(roi, base.shape[1], base.shape[0])
        self.method = method
        self.iterations = int(iterations)
        x, y, w, h = self.roi
        self.shape = (h, w, 3)
        self._base = np.ascontiguousarray(base[y : y + h, x : x + w])  # (h, w, 3) float64
        self._degenerate = h < 3 or w < 3
        m, n = h - 2, w - 2
        self._lu: spla.SuperLU | None = None
        if self._degenerate or method == "none":
            return
        if method == "exact":
            # -L is symmetric positive definite; the base ring enters the right-hand side only.
            self._lu = spla.splu(-_dirichlet_laplacian(m, n), permc_spec="MMD_AT_PLUS_A")
            self._base_rhs = _neighbour_sum(_ring_only(self._base)).reshape(m * n, 3)
        elif method == "dst":
            # DST-I basis S_m[k, i] = sqrt(2 / (m + 1)) sin(pi (k + 1) (i + 1) / (m + 1)) (orthonormal,
            # symmetric, its own inverse) diagonalises the Dirichlet 5-point Laplacian with eigenvalues
            # -(4 sin^2(pi k / (2 (m + 1))) + 4 sin^2(pi l / (2 (n + 1)))), k = 1..m, l = 1..n.
            ky = 4.0 * np.sin(np.pi * np.arange(1, m + 1) / (2.0 * (m + 1))) ** 2
            kx = 4.0 * np.sin(np.pi * np.arange(1, n + 1) / (2.0 * (n + 1))) ** 2
            self._neg_inv_eig = 1.0 / (ky[:, None] + kx[None, :])  # -1 / eigenvalue, (m, n), > 0
            # First and last basis rows: the right-hand side lives only next to the ring, so its forward
            # transform is four outer products of these with 1-D transforms of the ring's sides.
            sign = (-1.0) ** np.arange(m)
            self._sm_first = np.sqrt(2.0 / (m + 1)) * np.sin(np.pi * np.arange(1, m + 1) / (m + 1))
            self._sm_last = sign * self._sm_first
            sign = (-1.0) ** np.arange(n)
            self._sn_first = np.sqrt(2.0 / (n + 1)) * np.sin(np.pi * np.arange(1, n + 1) / (n + 1))
            self._sn_last = sign * self._sn_first
        elif method == "jacobi":
            self._torch_setup()

    # -- public ------------------------------------------------------------------------------------

    def blend(self, patch: np.ndarray) -> np.ndarray:
        """The blended (h, w, 3) float32 patch in [0, 1]; its outer ring equals the base texture's."""
        p = np.asarray(patch)
        if p.shape != self.shape:
            raise ValueError(f"patch: expected shape {self.shape} for roi {self.roi}, got {p.shape}")
        if not np.issubdtype(p.dtype, np.floating):
            raise ValueError(f"patch: expected floats in [0, 1], got {p.dtype}")
        return self.blend_batch(p[None])[0]

    def blend_batch(self, patches: np.ndarray) -> np.ndarray:
        """Blend N patches (N, h, w, 3) at once -> (N, h, w, 3) float32 in [0, 1]."""
        p = np.asarray(patches)
        if p.ndim != 4 or p.shape[1:] != self.shape:
            raise ValueError(f"patches: expected shape (N, {', '.join(map(str, self.shape))}), got {p.shape}")
        if not np.issubdtype(p.dtype, np.floating):
            raise ValueError(f"patches: expected floats in [0, 1], got {p.dtype}")
        if self.method == "none":
            return np.clip(p, 0.0, 1.0).astype(np.float32)
        if self._degenerate:
            return np.broadcast_to(self._base.astype(np.float32), p.shape).copy()
        out = np.empty(p.shape, np.float32)
        for s in range(0, len(p), _BATCH_CHUNK):
            out[s : s + _BATCH_CHUNK] = self._solve(p[s : s + _BATCH_CHUNK])
        return np.clip(out, 0.0, 1.0, out=out)

    # -- solvers -----------------------------------------------------------------------------------

    def _solve(self, p: np.ndarray) -> np.ndarray:
        if self.method == "jacobi":
            return self._solve_jacobi(p)
        if self.method == "dst":
            return self._solve_dst(p)
        return self._solve_exact(p)

    def _solve_exact(self, p: np.ndarray) -> np.ndarray:
        nb, (h, w, _) = len(p), self.shape
        m, n = h - 2, w - 2
        p = p.astype(np.float64)
        # -L f_int = (base ring contribution) - Laplacian(patch): one solve for all N*3 columns.
        rhs = self._base_rhs[:, None, :] - _laplacian(p).transpose(1, 2, 0, 3).reshape(m * n, nb, 3)
        sol = self._lu.solve(np.asfortranarray(rhs.reshape(m * n, nb * 3)))  # SuperLU works column-major
        f = np.empty(p.shape, np.float32)
        f[...] = self._base
        f[:, 1:-1, 1:-1] = sol.reshape(m, n, nb, 3).transpose(2, 0, 1, 3)
        return f

    def _solve_dst(self, p: np.ndarray) -> np.ndarray:
        # f = p + c: Laplacian(c) = 0 inside, c = d = base - p on the ring.  With the ring values moved to
        # the right-hand side, L c_int = r, where r = -(ring neighbours of d) is non-zero only in the
        # first/last interior rows and columns; in the DST-I basis L is diagonal: c = S (S r S / eig) S.
        base = self._base

        def side(rows: Any, cols: Any) -> np.ndarray:  # 1-D DST of one side of d, -> (N, 3, length)
            d = base[rows, cols] - p[:, rows, cols].astype(np.float64)
            return scipy.fft.dst(np.moveaxis(d, -1, 1), type=1, norm="ortho")

        inner = slice(1, -1)
        top, bottom = side(0, inner), side(-1, inner)  # (N, 3, n)
        left, right = side(inner, 0), side(inner, -1)  # (N, 3, m)
        # S r S = -(S_m e_0 (S_n top)^T + S_m e_{m-1} (S_n bottom)^T + (S_m left) e_0^T S_n + ...);
        # together with -1/eig the signs cancel.
        coef = self._sm_first[:, None] * top[..., None, :]
        coef += self._sm_last[:, None] * bottom[..., None, :]
        coef += left[..., :, None] * self._sn_first[None, :]
        coef += right[..., :, None] * self._sn_last[None, :]
        coef *= self._neg_inv_eig
        # The inverse transform is orthonormal (no amplification): float32 is accurate and ~2x faster.
        c = scipy.fft.idstn(coef.astype(np.float32), type=1, axes=(2, 3), norm="ortho", overwrite_x=True)
        f = np.empty(p.shape, np.float32)
        f[...] = self._base
        f[:, 1:-1, 1:-1] = p[:, 1:-1, 1:-1] + c.transpose(0, 2, 3, 1)
        return f

    def _torch_setup(self) -> None:
        import torch

        k = torch.tensor([[0.0, 0.25, 0.0], [0.25, 0.0, 0.25], [0.0, 0.25, 0.0]])
        # Depthwise (groups=3) 3x3 kernel: each channel sees only itself.
        self._kernel = k.reshape(1, 1, 3, 3).repeat(3, 1, 1, 1).contiguous(memory_format=torch.channels_last)
        self._base_t = torch.from_numpy(self._base.astype(np.float32)).permute(2, 0, 1)[None]

    def _solve_jacobi(self, p: np.ndarray) -> np.ndarray:
        import torch
        import torch.nn.functional as F

        with torch.inference_mode():
            # NHWC numpy viewed as NCHW: the strides are already channels_last.
            pt = torch.from_numpy(np.ascontiguousarray(p, dtype=np.float32)).permute(0, 3, 1, 2)
            # A size-1 batch axis may carry an odd stride that makes torch miss channels_last (and
            # fall back to the NCHW kernels, ~15x slower here): normalise it (no copy otherwise).
            pt = pt.contiguous(memory_format=torch.channels_last)
            # clone: never write into the stored base (contiguous() may return a view of it).
            f = self._base_t.expand(pt.shape[0], -1, -1, -1).clone(memory_format=torch.channels_last)
            f[..., 1:-1, 1:-1] = pt[..., 1:-1, 1:-1]  # start from the patch, ring from the base
            # Jacobi for Laplacian(f) = Laplacian(p): f_i <- (sum of neighbours of f - Laplacian(p)_i) / 4
            #                                              = conv(f) + (p_i - conv(p)).
            g = pt[..., 1:-1, 1:-1] - F.conv2d(pt, self._kernel, groups=3)
            inner = f[..., 1:-1, 1:-1]
            for _ in range(self.iterations):
                inner.copy_(F.conv2d(f, self._kernel, groups=3).add_(g))
            return f.permute(0, 2, 3, 1).numpy()


def seam_gradient_error(
    texture_with_patch: np.ndarray, reference_texture: np.ndarray, roi: tuple[int, int, int, int]
) -> float:
    """Mean absolute difference of forward-difference gradients along the ROI's border (a seam measure).

    Both textures are (H, W, 3) floats on the same scale.  The average runs over every pair of
    4-neighbour pixels (horizontal ``(y, x)-(y, x+1)`` and vertical ``(y, x)-(y+1, x)``) of which at
    least one pixel lies on the ROI's outermost ring: the pairs that cross the ROI's edge (ring to
    outside), the pairs along the ring, and the pairs from the ring to the first interior pixels.  So it
    sees a seam whether it sits at the ROI's edge (a pasted patch) or one pixel inside (a fixed ring).
    Per pair and channel it takes ``|d composite - d reference|`` and returns the mean over all of them.
    """
    a = np.asarray(texture_with_patch, np.float64)
    b = np.asarray(reference_texture, np.float64)
    if a.shape != b.shape or a.ndim != 3:
        raise ValueError(f"textures: expected two (H, W, C) arrays of one shape, got {a.shape} and {b.shape}")
    x, y, w, h = _check_roi(roi, a.shape[1], a.shape[0])
    ring = np.zeros(a.shape[:2], bool)
    ring[y : y + h, x : x + w] = True
    ring[y + 1 : y + h - 1, x + 1 : x + w - 1] = False
    d = a - b
    errs = []
    for axis in (0, 1):
        g = np.abs(np.diff(d, axis=axis))  # gradient of the difference = difference of the gradients
        r = ring[:-1] | ring[1:] if axis == 0 else ring[:, :-1] | ring[:, 1:]
        errs.append(g[r])
    return float(np.concatenate(errs).mean())
