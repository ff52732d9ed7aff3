"""Mesh Laplacians and mesh distances, shared by the capture pipeline and the runtime.

The capture pipeline regularises registration with them (paper §4.2, eqs. 5-7) and the runtime's
geometry blender (``facerig.compose.meshblend``, paper §5.2) deforms the head with them every frame, so they
live in the core rather than in ``facerig.capture`` (which the runtime must not need).  Only numpy
and scipy.

Conventions: vertices (V, 3), triangles (T, 3) vertex ids; a Laplacian is a (V, V) scipy CSR matrix
whose row i gives delta_i = sum_j w_ij (x_j - x_i).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

__all__ = [
    "MIN_COTANGENT_WEIGHT",
    "cotangent_laplacian",
    "edge_distance",
    "edges",
    "ring_distance",
    "uniform_laplacian",
]

# Lower bound on an edge's cotangent weight omega_ij.  Non-Delaunay edges (alpha + beta > pi) have a
# negative cotangent sum, and a negative weight turns the Laplacian from an averaging operator into one
# that can amplify oscillations, so the *sum* is clamped (not each cotangent: clamping each angle would
# break the exact reproduction of linear functions on flat Delaunay meshes, where single angles are
# often obtuse but every sum is non-negative).  If every edge of a vertex is clamped (a vertex whose
# triangles are all degenerate) its normalised weights become uniform, which is a sane fallback.
MIN_COTANGENT_WEIGHT = 1e-6


def _edges(triangles: np.ndarray) -> np.ndarray:
    """(3T, 2) directed edges of the triangles, in the order (0,1), (1,2), (2,0) per triangle."""
    t = np.asarray(triangles, dtype=np.int64)
    return np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])


edges = _edges  # public name; ``_edges`` stays for the modules that import it


def _row_normalise(omega: sp.spmatrix, n: int) -> sp.csr_matrix:
    """Symmetric edge weights omega_ij -> Laplacian L with L_ij = omega_ij / sum_k omega_ik, L_ii = -1.

    ``(L @ X)[i]`` is then eq. 5's delta_i = sum_j w_ij (x_j - x_i); rows sum to zero, so a translation
    has zero Laplacian.  Isolated vertices get an all-zero row.
    """
    omega = sp.csr_matrix(omega)
    total = np.asarray(omega.sum(axis=1)).ravel()
    inv = np.divide(1.0, total, out=np.zeros(n), where=total > 0)
    lap = sp.diags(inv) @ omega - sp.diags((total > 0).astype(np.float64))
    return sp.csr_matrix(lap)


def uniform_laplacian(vertices: np.ndarray, triangles: np.ndarray) -> sp.csr_matrix:
    """(V, V) umbrella Laplacian: delta_i = mean of the one-ring neighbours minus x_i.

    Topology only (``vertices`` gives the count); used by the paper's preprocessing to regularise the
    refinement offsets, and a robust fallback where the geometry is too poor for cotangents.
    """
    n = len(vertices)
    e = _edges(triangles)
    adj = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    adj = ((adj + adj.T) > 0).astype(np.float64)
    return _row_normalise(adj, n)


def cotangent_laplacian(
    vertices: np.ndarray, triangles: np.ndarray, min_weight: float = MIN_COTANGENT_WEIGHT
) -> sp.csr_matrix:
    """(V, V) normalised cotangent Laplacian of eqs. 5-7.

    omega_ij = cot(alpha_ij) + cot(beta_ij), the angles opposite edge ij in its two triangles (one
    angle on a boundary edge), clamped below at ``min_weight`` (see ``MIN_COTANGENT_WEIGHT``);
    w_ij = omega_ij / sum_k omega_ik; ``L @ X`` gives delta_i for every vertex.  Unlike the uniform
    Laplacian it is (nearly) zero for any flat mesh, however irregular, so it penalises bending and not
    the triangulation's own irregularity.  The sparsity pattern is symmetric; the values are not (each
    row is normalised by its own vertex's weights).
    """
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64)
    n = len(v)
    cots = []
    for k in range(3):  # the angle at corner k is opposite the edge (k+1, k+2)
        a, b, c = v[t[:, k]], v[t[:, (k + 1) % 3]], v[t[:, (k + 2) % 3]]
        e1, e2 = b - a, c - a
        cross = np.linalg.norm(np.cross(e1, e2), axis=1)
        scale = np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
        # A degenerate (zero-area) triangle would give an infinite cotangent; bound |sin| away from 0.
        cots.append(np.einsum("ij,ij->i", e1, e2) / np.maximum(cross, 1e-12 * np.maximum(scale, 1e-300)))
    # Edge (1,2) is opposite corner 0, (2,0) opposite 1, (0,1) opposite 2: match _edges' order.
    e = _edges(t)
    w = np.concatenate([cots[2], cots[0], cots[1]])
    # Summing both directions gives cot(alpha) + cot(beta) for interior edges, cot(alpha) on the boundary.
    omega = sp.coo_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))
    omega = omega.tocsr()
    omega.sum_duplicates()
    omega.data = np.maximum(omega.data, min_weight)
    return _row_normalise(omega, n)


# ---------------------------------------------------------------------------------------------------
# Distances on the mesh graph
# ---------------------------------------------------------------------------------------------------


def _unique_edges(triangles: np.ndarray, n_vertices: int) -> np.ndarray:
    """(E, 2) undirected edges, each once (i < j); checks the ids against ``n_vertices``."""
    t = np.asarray(triangles, dtype=np.int64)
    if t.ndim != 2 or t.shape[1] != 3:
        raise ValueError(f"triangles must be (T, 3), got {t.shape}")
    if t.size and (t.min() < 0 or t.max() >= n_vertices):
        raise ValueError(f"triangles must hold vertex ids in 0..{n_vertices - 1}")
    if not t.size:
        return np.zeros((0, 2), np.int64)
    return np.unique(np.sort(_edges(t), axis=1), axis=0)


def _sources(sources: np.ndarray, n_vertices: int) -> np.ndarray:
    s = np.unique(np.asarray(sources, dtype=np.int64).ravel())
    if s.size and (s[0] < 0 or s[-1] >= n_vertices):
        raise ValueError(f"sources must be vertex ids in 0..{n_vertices - 1}")
    return s


def _multi_source(graph: sp.csr_matrix, sources: np.ndarray, unweighted: bool) -> np.ndarray:
    """Distance of every vertex from the nearest source (inf where none is reachable)."""
    if sources.size == 0:
        return np.full(graph.shape[0], np.inf)
    return csgraph.dijkstra(graph, directed=False, indices=sources, min_only=True, unweighted=unweighted)


def ring_distance(triangles: np.ndarray, n_vertices: int, sources: np.ndarray) -> np.ndarray:
    """(V,) int64: the number of edge hops from each vertex to the nearest of ``sources`` (0 on them).

    Breadth-first over the triangles' edges; -1 where no source is reachable (another mesh component,
    or a vertex no triangle uses).  Topology only, so a "ring" is as wide as the local edges: use
    ``edge_distance`` where a width must mean the same on a coarse and on a dense mesh.
    """
    e = _unique_edges(triangles, n_vertices)
    graph = sp.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices))
    d = _multi_source(graph, _sources(sources, n_vertices), unweighted=True)
    out = np.full(n_vertices, -1, np.int64)
    reach = np.isfinite(d)
    out[reach] = np.rint(d[reach]).astype(np.int64)
    return out


def edge_distance(vertices: np.ndarray, triangles: np.ndarray, sources: np.ndarray) -> np.ndarray:
    """(V,) float64: the shortest path along mesh edges from each vertex to the nearest of ``sources``.

    A geodesic-ish distance in mesh units (Dijkstra over the edges' Euclidean lengths): it overestimates
    the true surface geodesic somewhat (paths zig-zag along edges; a few per cent on well-shaped meshes),
    but unlike a ring count it does not depend on how finely the surface is tessellated.  0 on the
    sources, inf where none is reachable.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3), got {v.shape}")
    n = len(v)
    e = _unique_edges(triangles, n)
    length = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    # A zero entry means "no edge" to csgraph once anything prunes explicit zeros: keep coincident
    # vertices connected with a negligible length instead.
    tiny = 1e-12 * max(float(length.max(initial=0.0)), 1e-300)
    length = np.maximum(length, tiny)
    graph = sp.csr_matrix((length, (e[:, 0], e[:, 1])), shape=(n, n))
    return _multi_source(graph, _sources(sources, n), unweighted=False)
