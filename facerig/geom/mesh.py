"""Per-vertex quantities of a triangle mesh, shared by the renderer and the capture pipeline."""

from __future__ import annotations

import numpy as np


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray, dtype: type = np.float64) -> np.ndarray:
    """(V, 3) unit vertex normals: the area-weighted mean of the adjacent triangles' normals.

    Area weighting is what summing unnormalised cross products gives for free, and it keeps slivers
    from dominating.  Vertices without a (non-degenerate) triangle get a zero normal.  ``dtype`` is the
    arithmetic's: float32 where the result goes straight to GL, float64 for fitting.
    """
    v = np.asarray(vertices, dtype=dtype)
    t = np.asarray(triangles, dtype=np.int64)
    face = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    acc = np.zeros_like(v)
    for k in range(3):
        np.add.at(acc, t[:, k], face)
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    return np.divide(acc, norm, out=np.zeros_like(acc), where=norm > 0)
