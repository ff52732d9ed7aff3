"""facerig.geom.laplacian: mesh distances (the Laplacians' own properties are tested with the registration
that uses them, in tests/facerig/capture/test_geometry.py)."""

from __future__ import annotations

import numpy as np
import pytest

import facerig.geom.laplacian as laplacian


def _strip(n: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """A 2 x n strip of unit squares along x, two triangles each; vertex 2i at (i, 0), 2i + 1 at (i, 1)."""
    v = np.array([[i, j, 0.0] for i in range(n) for j in (0, 1)])
    tris = []
    for i in range(n - 1):
        a, b, c, d = 2 * i, 2 * i + 1, 2 * i + 2, 2 * i + 3
        tris += [[a, c, d], [a, d, b]]
    return v, np.array(tris)


def test_ring_distance_counts_edge_hops_from_the_nearest_source():
    v, t = _strip()
    d = laplacian.ring_distance(t, len(v) + 1, [0, 1])  # one extra, unused vertex
    assert d.dtype == np.int64
    np.testing.assert_array_equal(d[:-1:2], np.arange(6))  # bottom row: one hop per square
    np.testing.assert_array_equal(d[1:-1:2], [0, 1, 2, 3, 4, 5])  # top: the diagonals do not shortcut rows
    assert d[-1] == -1  # unreachable
    both_ends = laplacian.ring_distance(t, len(v), [0, 11])
    np.testing.assert_array_equal(both_ends, [0, 1, 1, 1, 2, 2, 2, 2, 1, 1, 1, 0])  # a diagonal is one hop
    assert np.all(laplacian.ring_distance(t, len(v), []) == -1)


def test_edge_distance_is_the_shortest_path_length_along_edges():
    v, t = _strip()
    d = laplacian.edge_distance(v, t, [0])
    np.testing.assert_allclose(d[::2], np.arange(6.0))
    np.testing.assert_allclose(d[1], 1.0)
    np.testing.assert_allclose(d[3], np.sqrt(2.0))  # the diagonal (0 -> 3)
    np.testing.assert_allclose(d[5], 1.0 + np.sqrt(2.0))
    # Scaling the mesh scales the distance; a ring count would not change.
    np.testing.assert_allclose(laplacian.edge_distance(10 * v, t, [0]), 10 * d)
    assert np.isinf(laplacian.edge_distance(np.r_[v, [[9.0, 9, 9]]], t, [0])[-1])


def test_distances_reject_bad_ids():
    v, t = _strip()
    with pytest.raises(ValueError, match="sources must be vertex ids in 0..11"):
        laplacian.edge_distance(v, t, [12])
    with pytest.raises(ValueError, match="triangles must hold vertex ids in 0..4"):
        laplacian.ring_distance(t, 5, [0])
