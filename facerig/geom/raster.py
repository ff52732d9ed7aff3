"""Vectorised numpy rasterisation and sampling, shared by the demo-head builder and the capture pipeline.

``rasterize`` gives, per pixel, the covering triangle and barycentric weights (a z-buffer when a depth
is given); ``locate`` does the same for arbitrary points; ``image_sampler`` samples an image at
continuous pixel positions.  Pixel (row i, column j) has its centre at (j + 0.5, i + 0.5).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def rasterize(
    tri_xy: np.ndarray, width: int, height: int, depth: np.ndarray | None = None, chunk: int = 4_000_000
) -> tuple[np.ndarray, np.ndarray]:
    """(T, 3, 2) triangles in pixel units -> per pixel the covering triangle (-1: none) and weights.

    Pixel (row i, column j) has its centre at (j + 0.5, i + 0.5).  Where triangles overlap, the one
    with the largest interpolated ``depth`` wins (the most interior one when no depth is given).
    """
    tri_xy = np.asarray(tri_xy, dtype=np.float64)
    a, b, c = tri_xy[:, 0], tri_xy[:, 1], tri_xy[:, 2]
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    lo, hi = tri_xy.min(1), tri_xy.max(1)
    x0 = np.clip(np.ceil(lo[:, 0] - 0.5), 0, width).astype(np.int64)
    x1 = np.clip(np.floor(hi[:, 0] - 0.5), -1, width - 1).astype(np.int64)
    y0 = np.clip(np.ceil(lo[:, 1] - 0.5), 0, height).astype(np.int64)
    y1 = np.clip(np.floor(hi[:, 1] - 0.5), -1, height - 1).astype(np.int64)
    nx, ny = np.maximum(x1 - x0 + 1, 0), np.maximum(y1 - y0 + 1, 0)
    counts = np.where(np.abs(det) > 1e-12, nx * ny, 0)

    pix_all, tri_all, lam_all, key_all = [], [], [], []
    order = np.flatnonzero(counts)
    group = (np.cumsum(counts[order]) - 1) // chunk  # bounded memory: a few million candidates at a time
    for g in np.unique(group):
        ids = order[group == g]
        t = np.repeat(ids, counts[ids])
        first = np.repeat(np.cumsum(counts[ids]) - counts[ids], counts[ids])
        local = np.arange(len(t)) - first
        px = x0[t] + local % nx[t]
        py = y0[t] + local // nx[t]
        dx, dy = px + 0.5 - a[t, 0], py + 0.5 - a[t, 1]
        l1 = (dx * (c[t, 1] - a[t, 1]) - dy * (c[t, 0] - a[t, 0])) / det[t]
        l2 = ((b[t, 0] - a[t, 0]) * dy - (b[t, 1] - a[t, 1]) * dx) / det[t]
        lam = np.stack([1.0 - l1 - l2, l1, l2], 1)
        inside = lam.min(1) >= -1e-9
        t, lam = t[inside], lam[inside]
        pix_all.append(py[inside] * width + px[inside])
        tri_all.append(t)
        lam_all.append(lam)
        key_all.append(np.einsum("nk,nk->n", lam, depth[t]) if depth is not None else lam.min(1))

    tri_id = np.full(width * height, -1, np.int32)
    bary = np.zeros((width * height, 3), np.float64)
    if pix_all:
        pix, tri, lam, key = (np.concatenate(v) for v in (pix_all, tri_all, lam_all, key_all))
        best = np.lexsort((-key, pix))  # per pixel, the largest key first
        first = best[np.r_[True, pix[best][1:] != pix[best][:-1]]]
        tri_id[pix[first]] = tri[first]
        bary[pix[first]] = lam[first]
    return tri_id.reshape(height, width), bary.reshape(height, width, 3)


def locate(points: np.ndarray, tri_xy: np.ndarray, depth: np.ndarray | None = None, cell: float = 0.25):
    """For arbitrary 2D points: the covering triangle (-1: none) and exact barycentric weights.

    The triangles are rasterised on a grid around the points to find candidates.  A point that its
    cell's triangle does not contain (it sits near an edge) is tested against the triangles of the
    neighbouring cells, so the answer is exact, not quantised to the grid.
    """
    lo = np.floor(points.min(0)) - 1.0
    hi = np.ceil(points.max(0)) + 1.0
    w, h = (int(v) for v in np.ceil((hi - lo) / cell))
    ids, _ = rasterize((tri_xy - lo) / cell, w, h, depth)
    col, row = np.floor((points - lo) / cell).astype(int).T
    t = ids[np.clip(row, 0, h - 1), np.clip(col, 0, w - 1)]
    lam = barycentric(points, tri_xy[np.maximum(t, 0)])
    doubtful = np.flatnonzero((t < 0) | (lam.min(1) < -1e-9))
    if len(doubtful):
        dr, dc = np.meshgrid([-1, 0, 1], [-1, 0, 1], indexing="ij")
        cand = ids[np.clip(row[doubtful, None] + dr.ravel(), 0, h - 1), np.clip(col[doubtful, None] + dc.ravel(), 0, w - 1)]
        pts = np.repeat(points[doubtful], cand.shape[1], axis=0)
        lam_c = barycentric(pts, tri_xy[np.maximum(cand.ravel(), 0)]).reshape(len(doubtful), -1, 3)
        ok = (cand >= 0) & (lam_c.min(2) >= -1e-9)
        key = np.einsum("nck,nck->nc", lam_c, depth[np.maximum(cand, 0)]) if depth is not None else lam_c.min(2)
        best = np.where(ok, key, -np.inf).argmax(1)
        found = ok[np.arange(len(doubtful)), best]
        t[doubtful[found]] = cand[found, best[found]]
        lam[doubtful[found]] = lam_c[found, best[found]]
    return t, lam


def barycentric(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(N, 2) points in (N, 3, 2) triangles -> (N, 3) weights (degenerate triangles give garbage, finite)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    det = np.where(np.abs(det) > 1e-12, det, 1e-12)
    dx, dy = points[:, 0] - a[:, 0], points[:, 1] - a[:, 1]
    l1 = (dx * (c[:, 1] - a[:, 1]) - dy * (c[:, 0] - a[:, 0])) / det
    l2 = ((b[:, 0] - a[:, 0]) * dy - (b[:, 1] - a[:, 1]) * dx) / det
    return np.stack([1.0 - l1 - l2, l1, l2], 1)


def image_sampler(image: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """A cubic-spline sampler of ``image`` at continuous pixel positions (x, y): the photo is upsampled
    about 4.5 times into the texture, and a cubic keeps that smoother than bilinear would."""
    from scipy import ndimage

    coeffs = [ndimage.spline_filter(image[..., c], order=3, mode="nearest") for c in range(3)]

    def sample(xy: np.ndarray) -> np.ndarray:
        coords = [xy[:, 1] - 0.5, xy[:, 0] - 0.5]
        rgb = [ndimage.map_coordinates(k, coords, order=3, mode="nearest", prefilter=False) for k in coeffs]
        return np.clip(np.stack(rgb, 1), 0.0, 1.0)

    return sample
