"""Multi-view texture extraction (paper §4.3, eqs. 8-13): per-triangle source cameras by alpha expansion
over all frames jointly, texel sampling from the chosen cameras, Poisson image editing across seams.

Energy (8) over the labels ``c[t, i]`` (camera of triangle ``i`` in frame ``t``)::

    E = sum_t sum_i D(f_i^t, c_i^t) + lam * sum_{i~j} V_ij(c_i^t, c_j^t) + eta * sum_i T(c_i^t, c_i^{t-1})

* Data term (9)-(10): ``D = 1 - area(f, c) / sum_c' area(f, c')`` with the sum over the cameras that see
  ``f``; infinite when ``c`` does not see it.  A camera sees a triangle when the triangle faces it, lies
  in front of it and at least ``min_visible`` of a fixed set of interior sample points survive the
  z-buffer (:func:`visibility`).
* Smoothness (11)-(12): for triangles sharing an edge textured from different cameras ``a != b``, the
  colour difference ``|I_a(x) - I_b(x)|`` (RGB Euclidean norm, colours in [0, 1]) integrated along the
  shared 3D edge: ``edge_samples`` points, the mean times the edge length, the length measured in units
  of the frame's mean edge length (so ``lam`` does not depend on the mesh's size or resolution).
* Temporal term (13): 1 when a triangle's camera changes from one frame to the next.

The graph holds every triangle of every frame: spatial edges between triangles sharing a mesh edge in
one frame, temporal edges between a triangle and itself in the next frame.  It is solved with gco's
alpha expansion on integers: costs times :data:`COST_SCALE`, rounded; "infinite" is :data:`INFINITE`
(pairwise terms are capped at ``INFINITE / 8``, so no neighbourhood can make an occluded camera pay).
With ``pairwise="exact"`` (the default) every spatial edge carries its own label-pair costs through a
gco smooth-cost callback (per-edge weights 1); after rounding the costs are replaced by their metric
closure (shortest paths between labels, changing a cost by at most the rounding), because expansion
needs a metric and gco aborts the process otherwise.  Nothing else is approximated.  ``pairwise="potts"``
is the faster approximation gco's weighted general graph takes directly: one Potts matrix, each spatial
edge weighted by the mean of its colour integrals over the camera pairs (exact for two cameras).
Approximations in the terms themselves: a camera "sees" a triangle when >= ``min_visible`` of its
sample points are unoccluded (partly hidden triangles count as occluded, the area is not weighted by the
fraction); the edge colours are sampled wherever the edge projects, occluded there or not.

:func:`assemble_texture` samples each texel from its triangle's camera (UV barycentrics -> 3D point ->
projection -> cubic spline sample) and then solves a Poisson problem (least squares on texel
differences, Pérez et al. 2003) over the texture's UV layout: inside a camera's patch the guidance
gradient is that camera's own, across a seam it is the mean of both cameras' gradients (each camera
sampled on both sides), and texels next to the layout's border are held at their sampled colour, which
anchors the absolute level.  The matrix depends on the layout only and its factorisation is cached, so a
sequence factorises once per texture size.
"""

from __future__ import annotations

import array
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from facerig.capture.camera import PinholeCamera
from facerig.geom.raster import image_sampler, rasterize

COST_SCALE = 1000  # integer cost units per unit of energy (the data term lies in [0, 1])
INFINITE = 1_000_000  # stands for an infinite data cost; gco refuses terms above 1e7
_PAIRWISE_CAP = INFINITE // 8  # a site has at most 3 spatial + 2 temporal edges: never worth an occluded camera

# Interior barycentric sample points for the visibility test: the order-6 grid without its border.
_VIS_SAMPLES = np.array(
    [(i, j, 6 - i - j) for i in range(1, 5) for j in range(1, 6 - i)], dtype=np.float64
) / 6.0

_LABEL_COLOURS = np.array(
    [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
     (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)], dtype=np.uint8,
)


@dataclass(frozen=True, eq=False)
class MultiviewFrame:
    """One synchronised frame: the tracked mesh in world coordinates and every camera's image."""

    vertices: np.ndarray  # (V, 3) world millimetres
    images: np.ndarray | Sequence[np.ndarray]  # per camera (H, W, 3) float in [0, 1]


# --------------------------------------------------------------------------------------------------
# Geometry helpers


def triangle_adjacency(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of triangles sharing an edge -> ((E, 2) triangle ids, first < second; (E, 2) vertex ids).

    A non-manifold edge (more than two triangles) links each of its triangles to the next one.
    """
    tri = np.asarray(triangles, dtype=np.int64)
    n = len(tri)
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    owner = np.tile(np.arange(n), 3)
    e = np.sort(e, axis=1)
    order = np.lexsort((owner, e[:, 1], e[:, 0]))
    e, owner = e[order], owner[order]
    same = np.all(e[1:] == e[:-1], axis=1) & (owner[1:] != owner[:-1])
    a, b = owner[:-1][same], owner[1:][same]
    verts = e[1:][same]
    pairs = np.stack([np.minimum(a, b), np.maximum(a, b)], 1)
    pairs, keep = np.unique(pairs, axis=0, return_index=True)
    return pairs, verts[keep]


def _as_images(images: np.ndarray | Sequence[np.ndarray], cameras: Sequence[PinholeCamera]) -> list[np.ndarray]:
    imgs = [np.asarray(im, dtype=np.float64) for im in images]
    if len(imgs) != len(cameras):
        raise ValueError(f"{len(imgs)} images for {len(cameras)} cameras")
    for k, (im, cam) in enumerate(zip(imgs, cameras, strict=True)):
        if im.shape != (cam.height, cam.width, 3):
            raise ValueError(f"image {k}: shape {im.shape}, camera {k} is {cam.width}x{cam.height} (expected "
                             f"({cam.height}, {cam.width}, 3))")
    return imgs


def bilinear(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Sample an (H, W, C) image at continuous pixel positions (N, 2) (pixel centres at +0.5), clamped."""
    h, w = image.shape[:2]
    x = np.clip(xy[:, 0] - 0.5, 0.0, w - 1.0)
    y = np.clip(xy[:, 1] - 0.5, 0.0, h - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), w - 2 if w > 1 else 0)
    y0 = np.minimum(np.floor(y).astype(np.int64), h - 2 if h > 1 else 0)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def visibility(
    vertices_world: np.ndarray,
    triangles: np.ndarray,
    camera: PinholeCamera,
    max_size: int | None = 512,
    depth_tolerance: float = 0.005,
    near: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Per triangle: the visible fraction in ``camera`` and the projected area (full-resolution pixels^2).

    The mesh is z-buffered with :func:`facerig.geom.raster.rasterize` (key 1/z, which is affine in screen space,
    so the test is perspective-correct) at the camera's resolution scaled down to at most ``max_size``
    pixels on the longer side.  The fraction is taken over 10 fixed interior sample points: a point counts
    where its pixel is won by the triangle itself, by nothing, or by a surface no nearer than the point by
    more than ``depth_tolerance`` (relative depth; it absorbs neighbours winning pixels near an edge).
    Back-facing triangles, triangles with a vertex closer than ``near`` mm and points outside the image
    have fraction 0.  The area is reported for every triangle, visible or not.
    """
    v = np.asarray(vertices_world, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.int64)
    cam = camera.to_camera(v)
    xy = camera.project_camera(cam)
    z = cam[:, 2]
    txy = xy[tri]
    d1, d2 = txy[:, 1] - txy[:, 0], txy[:, 2] - txy[:, 0]
    area = 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])

    ct = cam[tri]
    normal = np.cross(ct[:, 1] - ct[:, 0], ct[:, 2] - ct[:, 0])
    front = np.einsum("tk,tk->t", normal, -ct.mean(1)) > 0
    ahead = (z[tri] > near).all(1)

    s = 1.0 if max_size is None else min(1.0, max_size / max(camera.width, camera.height))
    rw, rh = max(1, int(round(camera.width * s))), max(1, int(round(camera.height * s)))
    sx, sy = rw / camera.width, rh / camera.height
    rxy = txy * [sx, sy]
    inv_z = 1.0 / np.maximum(z, 1e-9)
    ids, bary = rasterize(np.where(ahead[:, None, None], rxy, 0.0), rw, rh, inv_z[tri])
    buf = np.einsum("hwk,hwk->hw", bary, inv_z[tri[np.maximum(ids, 0)]])

    pts = np.einsum("kj,tjd->tkd", _VIS_SAMPLES, rxy)  # (T, K, 2) reduced pixels
    own = inv_z[tri] @ _VIS_SAMPLES.T  # (T, K) the points' own 1/z
    col, row = np.floor(pts[..., 0]).astype(np.int64), np.floor(pts[..., 1]).astype(np.int64)
    inside = (col >= 0) & (col < rw) & (row >= 0) & (row < rh)
    r, c = np.clip(row, 0, rh - 1), np.clip(col, 0, rw - 1)
    winner = ids[r, c]
    tid = np.arange(len(tri))[:, None]
    ok = inside & ((winner == tid) | (winner < 0) | (buf[r, c] <= own * (1.0 + depth_tolerance)))
    fraction = np.where(front & ahead, ok.mean(1), 0.0)
    return fraction, area


# --------------------------------------------------------------------------------------------------
# Source camera selection


def _frame_terms(
    frame: MultiviewFrame,
    triangles: np.ndarray,
    cameras: Sequence[PinholeCamera],
    edge_verts: np.ndarray,
    min_visible: float,
    edge_samples: int,
    max_size: int | None,
) -> tuple[np.ndarray, np.ndarray]:
    """(N, C) data costs (inf = occluded; nan = seen by no camera) and (E, C, C) edge colour integrals."""
    v = np.asarray(frame.vertices, dtype=np.float64)
    images = _as_images(frame.images, cameras)
    n_cam = len(cameras)
    vis = np.zeros((len(triangles), n_cam))
    area = np.zeros((len(triangles), n_cam))
    for k, cam in enumerate(cameras):
        vis[:, k], area[:, k] = visibility(v, triangles, cam, max_size=max_size)
    seen = vis >= min_visible
    visible_area = np.where(seen, area, 0.0)
    total = visible_area.sum(1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        share = visible_area / total
    data = np.where(seen, 1.0 - share, np.inf)
    data[~seen.any(1)] = np.nan

    a, b = v[edge_verts[:, 0]], v[edge_verts[:, 1]]
    length = np.linalg.norm(b - a, axis=1)
    length = length / max(float(length.mean()), 1e-12) if len(length) else length
    s = (np.arange(edge_samples) + 0.5) / edge_samples
    pts = (a[:, None] + s[None, :, None] * (b - a)[:, None]).reshape(-1, 3)
    colours = np.stack([bilinear(images[k], cameras[k].project(pts)[0]) for k in range(n_cam)])
    colours = colours.reshape(n_cam, len(a), edge_samples, 3)
    diff = np.linalg.norm(colours[:, None] - colours[None, :], axis=-1).mean(-1)  # (C, C, E)
    smooth = np.moveaxis(diff, -1, 0) * length[:, None, None]
    return data, smooth


def _metric_closure(costs: np.ndarray) -> np.ndarray:
    """(E, C, C) integer pair costs -> the largest metric below them (shortest paths between labels).

    Rounding can break the triangle inequality by one unit, and gco's expansion aborts the process on a
    non-metric term; the closure repairs that and leaves a metric unchanged.
    """
    out = np.minimum(costs, np.swapaxes(costs, 1, 2))
    idx = np.arange(out.shape[1])
    out[:, idx, idx] = 0
    for k in range(out.shape[1]):
        out = np.minimum(out, out[:, :, k : k + 1] + out[:, k : k + 1, :])
    return out


@dataclass(frozen=True, eq=False)
class SelectionTerms:
    """The terms of energy (8) for a sequence, before weighting: what :func:`select_cameras` minimises."""

    data: np.ndarray  # (F, N, C) data term (9); inf where the camera does not see the triangle, nan rows
    # where no camera does
    smooth: np.ndarray  # (F, E, C, C) colour difference integrated along each shared edge (12)
    pairs: np.ndarray  # (E, 2) triangles sharing an edge, first < second

    def energy(self, labels: np.ndarray, lam: float = 1.0, eta: float = 1.0) -> dict[str, float]:
        """Energy (8) of ``labels`` (F, N): {"data", "smooth", "temporal", "total"} (data may be inf).
        Labels -1 (triangle seen by no camera) contribute nothing."""
        labels = np.asarray(labels)
        n_frames, n = labels.shape
        f_idx = np.repeat(np.arange(n_frames), n).reshape(n_frames, n)
        ok = labels >= 0
        d = self.data[f_idx[ok], np.nonzero(ok)[1], labels[ok]]
        data = float(np.where(np.isnan(d), 0.0, d).sum())
        la, lb = labels[:, self.pairs[:, 0]], labels[:, self.pairs[:, 1]]
        both = (la >= 0) & (lb >= 0)
        fe = np.nonzero(both)
        smooth = float(self.smooth[fe[0], fe[1], la[both], lb[both]].sum())
        temporal = float(camera_switches(labels))
        return {"data": data, "smooth": lam * smooth, "temporal": eta * temporal,
                "total": data + lam * smooth + eta * temporal}


def selection_terms(
    frames: Sequence[MultiviewFrame | tuple[np.ndarray, np.ndarray]],
    triangles: np.ndarray,
    cameras: Sequence[PinholeCamera],
    *,
    min_visible: float = 0.9,
    edge_samples: int = 5,
    max_size: int | None = 512,
) -> SelectionTerms:
    """Data and smoothness terms of every frame (module docstring); see :func:`select_cameras`."""
    frames = [f if isinstance(f, MultiviewFrame) else MultiviewFrame(*f) for f in frames]
    tri = np.asarray(triangles, dtype=np.int64)
    pairs, edge_verts = triangle_adjacency(tri)
    c = len(cameras)
    data = np.zeros((len(frames), len(tri), c))
    smooth = np.zeros((len(frames), len(pairs), c, c))
    for t, f in enumerate(frames):
        data[t], smooth[t] = _frame_terms(f, tri, cameras, edge_verts, min_visible, edge_samples, max_size)
    return SelectionTerms(data, smooth, pairs)


def select_cameras(
    frames: Sequence[MultiviewFrame | tuple[np.ndarray, np.ndarray]],
    triangles: np.ndarray,
    cameras: Sequence[PinholeCamera],
    lam: float = 1.0,
    eta: float = 1.0,
    *,
    min_visible: float = 0.9,
    edge_samples: int = 5,
    max_size: int | None = 512,
    pairwise: str = "exact",
    n_iter: int = -1,
    terms: SelectionTerms | None = None,
) -> np.ndarray:
    """The source camera of every triangle in every frame: (T_frames, n_triangles) int32 labels.

    Minimises energy (8) over all frames jointly with gco's alpha expansion (see the module docstring).
    ``frames`` holds :class:`MultiviewFrame` or ``(vertices_world, images)`` pairs, ``images`` being
    (C, H, W, 3) floats in [0, 1] (or a list of C images of each camera's size).  A triangle that no
    camera sees in a frame gets label -1 there (the solver still labels it through its neighbours, but
    the label would sample an occluder).  ``pairwise``: "exact" or "potts" (approximate, faster).
    ``terms``: precomputed :func:`selection_terms` (then ``frames`` is not read) to try several weights.
    """
    if pairwise not in ("exact", "potts"):
        raise ValueError(f"pairwise: expected 'exact' or 'potts', got {pairwise!r}")
    if lam < 0 or eta < 0:
        raise ValueError("lam and eta must be >= 0")
    tri = np.asarray(triangles, dtype=np.int64)
    if terms is None:
        terms = selection_terms(frames, tri, cameras, min_visible=min_visible, edge_samples=edge_samples,
                                max_size=max_size)
    n_frames, n, n_cam = terms.data.shape
    if n_cam == 0:
        raise ValueError("select_cameras needs at least one camera")
    if n != len(tri) or n_cam != len(cameras):
        raise ValueError(f"terms are for {n} triangles and {n_cam} cameras, not {len(tri)} and {len(cameras)}")
    if n_frames == 0:
        return np.zeros((0, n), np.int32)
    pairs = terms.pairs
    data = terms.data.reshape(-1, n_cam)  # (F*N, C)
    unseen = np.isnan(data).all(1)
    if n_cam == 1:
        labels = np.zeros(n_frames * n, np.int32)
        labels[unseen | np.isinf(data[:, 0])] = -1
        return labels.reshape(n_frames, n)

    unary = np.where(np.isinf(data), INFINITE, np.rint(np.where(np.isfinite(data), data, 0.0) * COST_SCALE))
    unary[unseen] = 0
    unary = unary.astype(np.intc)
    spatial = np.rint(terms.smooth * (lam * COST_SCALE)).astype(np.int64)  # (F, E, C, C)
    spatial = np.minimum(spatial, _PAIRWISE_CAP)
    temporal = int(min(round(eta * COST_SCALE), _PAIRWISE_CAP))

    offsets = np.arange(n_frames)[:, None, None] * n
    s_edges = (pairs[None] + offsets).reshape(-1, 2)
    t_idx = (np.arange(n_frames - 1)[:, None] * n + np.arange(n)[None]).ravel()
    t_edges = np.stack([t_idx, t_idx + n], 1)
    edges = np.concatenate([s_edges, t_edges]).astype(np.intc)

    import gco

    g = gco.GCO()
    g.create_general_graph(n_frames * n, n_cam, False)
    try:
        g.set_data_cost(unary)
        if pairwise == "exact":
            spatial = _metric_closure(spatial.reshape(-1, n_cam, n_cam)).reshape(spatial.shape)
            if len(edges):
                g.set_all_neighbors(edges[:, 0], edges[:, 1], np.ones(len(edges), np.intc))
            # The callback runs ~10^5 times per frame: a flat int32 array.array (4 bytes a cost, Python
            # ints on indexing) and a dict from a frame's triangle pair to its edge's offset in it.
            table = array.array("i", spatial.astype(np.int32).ravel().tobytes())
            cc = n_cam * n_cam
            index = {}
            for e, (i, j) in enumerate(pairs.tolist()):
                index[(i, j)] = index[(j, i)] = e * cc
            frame_stride = len(pairs) * cc

            def cost(s1: int, s2: int, l1: int, l2: int) -> int:
                if l1 == l2:
                    return 0
                d = s2 - s1
                if d == n or d == -n:
                    return temporal
                f, i = divmod(s1, n)
                return table[f * frame_stride + index[(i, s2 - f * n)] + l1 * n_cam + l2]

            g.set_smooth_cost_function(cost)
        else:
            off = ~np.eye(n_cam, dtype=bool)
            w = np.rint(spatial[:, :, off].mean(-1)).astype(np.int64).ravel()
            weights = np.concatenate([w, np.full(len(t_edges), temporal)]).astype(np.intc)
            if len(edges):
                g.set_all_neighbors(edges[:, 0], edges[:, 1], weights)
            g.set_smooth_cost((1 - np.eye(n_cam)).astype(np.intc))
        init = np.argmin(unary, axis=1)
        for site in np.flatnonzero(init):
            g.init_label_at_site(int(site), int(init[site]))
        g.expansion(n_iter)
        labels = g.get_labels().astype(np.int32)
    finally:
        g.destroy_graph()
    labels[unseen] = -1
    return labels.reshape(n_frames, n)


def camera_switches(labels: np.ndarray) -> int:
    """How many triangles change camera from one frame to the next (labels -1 on either side not counted):
    the temporal term (13) summed over the sequence."""
    labels = np.asarray(labels)
    if len(labels) < 2:
        return 0
    prev, nxt = labels[:-1], labels[1:]
    return int(np.count_nonzero((prev >= 0) & (nxt >= 0) & (prev != nxt)))


def selection_energy(
    frames: Sequence[MultiviewFrame | tuple[np.ndarray, np.ndarray]],
    triangles: np.ndarray,
    cameras: Sequence[PinholeCamera],
    labels: np.ndarray,
    lam: float = 1.0,
    eta: float = 1.0,
    *,
    min_visible: float = 0.9,
    edge_samples: int = 5,
    max_size: int | None = 512,
) -> dict[str, float]:
    """Energy (8) of ``labels`` in floating point: :meth:`SelectionTerms.energy` of the frames' terms."""
    terms = selection_terms(frames, triangles, cameras, min_visible=min_visible, edge_samples=edge_samples,
                            max_size=max_size)
    return terms.energy(labels, lam, eta)


# --------------------------------------------------------------------------------------------------
# Texture assembly


def uv_layout(triangles: np.ndarray, uvs: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Per texel of a ``size`` x ``size`` texture (row 0 = top = v 1): the covering triangle (-1: none)
    and its barycentric weights."""
    uv = np.asarray(uvs, dtype=np.float64)
    xy = np.stack([uv[:, 0] * size, (1.0 - uv[:, 1]) * size], 1)
    return rasterize(xy[np.asarray(triangles, dtype=np.int64)], size, size)


def _neighbour_pairs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """4-neighbour texel pairs inside ``mask`` (flat indices p, q) and per texel the count of its
    4-neighbours off the mask or off the image (the Dirichlet border)."""
    h, w = mask.shape
    grid = np.arange(h * w).reshape(h, w)
    flat = mask.ravel()
    ps, qs = [], []
    for a, b in ((grid[:, :-1], grid[:, 1:]), (grid[:-1, :], grid[1:, :])):
        a, b = a.ravel(), b.ravel()
        both = flat[a] & flat[b]
        ps.append(a[both])
        qs.append(b[both])
    p, q = np.concatenate(ps), np.concatenate(qs)
    inside_neighbours = np.bincount(p, minlength=h * w) + np.bincount(q, minlength=h * w)
    border = np.where(flat, 4 - inside_neighbours, 0)
    return p, q, border


_FACTOR_CACHE: dict[bytes, object] = {}  # mask digest -> sparse LU of its Poisson matrix
_FACTOR_CACHE_SIZE = 2  # a 1024^2 layout's factors take ~630 MB


def _poisson_factor(mask: np.ndarray, p: np.ndarray, q: np.ndarray, border: np.ndarray):
    """The LU factors of the Poisson matrix, which depends on the mask only: a sequence whose covered
    texels do not change factorises once.  Factorising takes ~0.7 s and 120 MB at 512^2, ~7 s and 630 MB
    at 1024^2; a solve then takes 0.04 s / 0.2 s."""
    import hashlib

    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    key = hashlib.sha1(np.packbits(mask).tobytes() + repr(mask.shape).encode()).digest()
    if key in _FACTOR_CACHE:
        return _FACTOR_CACHE[key]
    h, w = mask.shape
    flat = mask.ravel()
    m = int(flat.sum())
    unknown = np.full(h * w, -1, np.int64)
    unknown[flat] = np.arange(m)
    up, uq = unknown[p], unknown[q]
    # 1e-8: a component with no border at all (impossible on a bounded grid) would still be solvable.
    diag = np.bincount(up, minlength=m) + np.bincount(uq, minlength=m) + border[flat] + 1e-8
    off = -np.ones(len(up))
    a = sp.coo_matrix(
        (np.concatenate([off, off, diag]), (np.concatenate([up, uq, np.arange(m)]), np.concatenate([uq, up, np.arange(m)]))),
        shape=(m, m),
    ).tocsc()
    # Symmetric positive definite: minimum degree on A + A^T, no pivoting (half COLAMD's fill).
    lu = splu(a, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    while len(_FACTOR_CACHE) >= _FACTOR_CACHE_SIZE:
        _FACTOR_CACHE.pop(next(iter(_FACTOR_CACHE)))
    _FACTOR_CACHE[key] = lu
    return lu


def poisson_blend(
    colours: np.ndarray, mask: np.ndarray, p: np.ndarray, q: np.ndarray, guidance: np.ndarray, border: np.ndarray
) -> np.ndarray:
    """Least squares over the texels in ``mask``: sum over pairs (f_p - f_q - guidance)^2 plus, per missing
    neighbour, (f_p - colours_p)^2 (the border held at its samples).  Returns the (H, W, 3) solution.
    ``p, q, border`` come from :func:`_neighbour_pairs` of ``mask``."""
    h, w = mask.shape
    flat = mask.ravel()
    m = int(flat.sum())
    unknown = np.full(h * w, -1, np.int64)
    unknown[flat] = np.arange(m)
    up, uq = unknown[p], unknown[q]
    col = colours.reshape(-1, 3)
    rhs = col[flat] * border[flat][:, None]
    for k in range(3):
        rhs[:, k] += np.bincount(up, guidance[:, k], minlength=m) - np.bincount(uq, guidance[:, k], minlength=m)
    out = np.zeros((h * w, 3))
    out[flat] = _poisson_factor(mask, p, q, border).solve(rhs)
    return out.reshape(h, w, 3)


def assemble_texture(
    vertices_world: np.ndarray,
    triangles: np.ndarray,
    uvs: np.ndarray,
    cameras: Sequence[PinholeCamera],
    images: np.ndarray | Sequence[np.ndarray],
    labels: np.ndarray,
    size: int,
    *,
    poisson: bool = True,
    layout: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One frame's texture from its per-triangle cameras -> ((size, size, 3) float in [0, 1], (size, size) mask).

    Each texel whose triangle has a camera (label >= 0) maps through its UV barycentrics to the 3D point,
    is projected into that camera and sampled with :func:`facerig.geom.raster.image_sampler` (cubic spline).
    With ``poisson``, seams between differently labelled triangles are blended (module docstring).
    Texels off the mesh (or on unlabelled triangles) are 0 and False in the mask.  Works for one camera
    too (then there are no seams).  ``layout``: a precomputed :func:`uv_layout` for this size.
    """
    v = np.asarray(vertices_world, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.int64)
    labels = np.asarray(labels, dtype=np.int64).ravel()
    if len(labels) != len(tri):
        raise ValueError(f"{len(labels)} labels for {len(tri)} triangles")
    if labels.max(initial=-1) >= len(cameras):
        raise ValueError(f"label {labels.max()} but only {len(cameras)} cameras")
    imgs = _as_images(images, cameras)
    tri_id, bary = layout if layout is not None else uv_layout(tri, uvs, size)
    tri_id, bary = tri_id.reshape(-1), bary.reshape(-1, 3)
    texel_label = np.where(tri_id >= 0, labels[np.maximum(tri_id, 0)], -1)
    mask = texel_label >= 0
    texels = np.flatnonzero(mask)
    points = np.einsum("nk,nkd->nd", bary[texels], v[tri[tri_id[texels]]])
    colours = np.zeros((size * size, 3))
    samplers: dict[int, object] = {}

    def sample(cam: int, pts: np.ndarray) -> np.ndarray:
        if cam not in samplers:
            samplers[cam] = image_sampler(imgs[cam])
        return samplers[cam](cameras[cam].project(pts)[0])

    for cam in np.unique(texel_label[texels]):
        sel = texel_label[texels] == cam
        colours[texels[sel]] = sample(int(cam), points[sel])
    colours = colours.reshape(size, size, 3)
    mask = mask.reshape(size, size)
    if not poisson or len(np.unique(texel_label[texels])) < 2:
        return colours, mask

    # The Poisson domain is the whole UV layout, so its matrix (and factorisation) is the same in every
    # frame.  Texels of unlabelled triangles take their nearest labelled colour and that fill's own
    # gradients as guidance: integrable, so a hole neither pulls on its surroundings nor is blended
    # (a seam running through a hole keeps its step there); holes are masked out of the result.
    domain = (tri_id >= 0).reshape(size, size)
    if not np.array_equal(domain, mask):
        from scipy import ndimage

        _, (iy, ix) = ndimage.distance_transform_edt(~mask, return_indices=True)
        hole = domain & ~mask
        colours[hole] = colours[iy[hole], ix[hole]]
    p, q, border = _neighbour_pairs(domain)
    flat_col = colours.reshape(-1, 3)
    guidance = flat_col[p] - flat_col[q]
    lp, lq = texel_label[p], texel_label[q]
    seam = np.flatnonzero((lp >= 0) & (lq >= 0) & (lp != lq))
    if len(seam):
        # Across a seam the guidance is the mean of both cameras' gradients between p and q.
        pos = np.full(size * size, -1, np.int64)
        pos[texels] = np.arange(len(texels))
        ps, qs = p[seam], q[seam]
        a_at_q = np.zeros((len(seam), 3))
        b_at_p = np.zeros((len(seam), 3))
        for cam in np.unique(texel_label[texels]):
            sel = texel_label[ps] == cam
            if sel.any():
                a_at_q[sel] = sample(int(cam), points[pos[qs[sel]]])
            sel = texel_label[qs] == cam
            if sel.any():
                b_at_p[sel] = sample(int(cam), points[pos[ps[sel]]])
        guidance[seam] = 0.5 * ((flat_col[ps] - a_at_q) + (b_at_p - flat_col[qs]))
    blended = poisson_blend(colours, domain, p, q, guidance, border)
    return np.clip(blended, 0.0, 1.0) * mask[..., None], mask


# --------------------------------------------------------------------------------------------------
# Synthetic views and figures


def render_view(
    vertices_world: np.ndarray,
    triangles: np.ndarray,
    uvs: np.ndarray,
    texture: np.ndarray,
    camera: PinholeCamera,
    background: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """A textured mesh (texture uint8 or float in [0, 1]) as ``camera`` sees it, unlit and two-sided, with
    facerig.geom.raster -> ((H, W, 3) float, (H, W) coverage).  Perspective-correct UVs, bilinear texture lookup (row 0 = v 1): exactly the
    projection :func:`assemble_texture` inverts, for synthetic ground truth."""
    v = np.asarray(vertices_world, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.int64)
    tex = np.asarray(texture)
    tex = tex / 255.0 if tex.dtype == np.uint8 else tex.astype(np.float64)
    xy, z = camera.project(v)
    ahead = (z[tri] > 1.0).all(1)
    inv_z = 1.0 / np.maximum(z, 1e-9)
    ids, bary = rasterize(np.where(ahead[:, None, None], xy[tri], 0.0), camera.width, camera.height, inv_z[tri])
    covered = ids >= 0
    t = tri[ids[covered]]
    wgt = bary[covered] * inv_z[t]
    wgt /= wgt.sum(1, keepdims=True)
    uv = np.einsum("nk,nkd->nd", wgt, np.asarray(uvs, dtype=np.float64)[t])
    th, tw = tex.shape[:2]
    out = np.full((camera.height, camera.width, 3), float(background))
    out[covered] = bilinear(tex, np.stack([uv[:, 0] * tw, (1.0 - uv[:, 1]) * th], 1))
    return out, covered


def label_texture(triangles: np.ndarray, uvs: np.ndarray, labels: np.ndarray, size: int = 256) -> np.ndarray:
    """Per-triangle camera labels drawn in UV space: (size, size, 3) uint8, one colour per camera, grey
    for -1 (seen by no camera), black off the mesh."""
    tri_id, _ = uv_layout(triangles, uvs, size)
    labels = np.asarray(labels).ravel()
    lab = np.where(tri_id >= 0, labels[np.maximum(tri_id, 0)], -2)
    out = np.zeros((size, size, 3), np.uint8)
    out[lab == -1] = 90
    ok = lab >= 0
    out[ok] = _LABEL_COLOURS[lab[ok] % len(_LABEL_COLOURS)]
    return out


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def save_label_figure(
    path: str | Path,
    triangles: np.ndarray,
    uvs: np.ndarray,
    labels: np.ndarray,
    size: int = 256,
    camera_names: Sequence[str] | None = None,
    title: str = "source camera per triangle (UV)",
) -> Path:
    """Labels of each frame ((T, N) or (N,)) side by side in UV space, with a legend.  Returns the path."""
    from matplotlib.patches import Patch

    labels = np.atleast_2d(np.asarray(labels))
    n = len(labels)
    fig = _figure(2.2 * n + 0.4, 2.9)
    for t in range(n):
        ax = fig.add_subplot(1, n, t + 1)
        ax.imshow(label_texture(triangles, uvs, labels[t], size))
        ax.set_title(f"frame {t}", fontsize=9)
        ax.axis("off")
    n_cam = int(labels.max(initial=0)) + 1
    names = list(camera_names) if camera_names is not None else [f"camera {k}" for k in range(n_cam)]
    handles = [Patch(color=_LABEL_COLOURS[k % len(_LABEL_COLOURS)] / 255, label=names[k]) for k in range(n_cam)]
    fig.legend(handles=handles, loc="lower center", ncol=max(n_cam, 1), fontsize=8, frameon=False)
    fig.suptitle(title, fontsize=10)
    return _write_figure(fig, path)


def save_texture_figure(
    path: str | Path,
    textures: dict[str, np.ndarray],
    ground_truth: np.ndarray,
    mask: np.ndarray,
    error_gain: float = 10.0,
) -> Path:
    """Each named texture next to the ground truth, with |error| x ``error_gain`` on the covered texels
    and the MAE in the title.  Returns the path."""
    gt = np.asarray(ground_truth, dtype=np.float64)
    n = len(textures)
    fig = _figure(2.6 * (n + 1), 5.4)
    ax = fig.add_subplot(2, n + 1, 1)
    ax.imshow(np.clip(gt * mask[..., None], 0, 1))
    ax.set_title("ground truth", fontsize=9)
    ax.axis("off")
    for k, (name, tex) in enumerate(textures.items()):
        err = np.abs(tex - gt) * mask[..., None]
        mae = float(err[mask].mean()) if mask.any() else float("nan")
        ax = fig.add_subplot(2, n + 1, k + 2)
        ax.imshow(np.clip(tex, 0, 1))
        ax.set_title(name, fontsize=9)
        ax.axis("off")
        ax = fig.add_subplot(2, n + 1, n + 1 + k + 2)
        ax.imshow(np.clip(err.mean(-1) * error_gain, 0, 1), cmap="magma", vmin=0, vmax=1)
        ax.set_title(f"|error| x{error_gain:g}, MAE {mae:.4f}", fontsize=8)
        ax.axis("off")
    return _write_figure(fig, path)


def save_switches_figure(
    path: str | Path, etas: Sequence[float], switches: Sequence[int], errors: Sequence[float] | None = None
) -> Path:
    """Camera switches between consecutive frames (and optionally texture MAE) against eta."""
    fig = _figure(4.8, 3.4)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(list(etas), list(switches), "o-", color="tab:blue")
    ax.set_xlabel("eta (temporal weight)")
    ax.set_ylabel("camera switches", color="tab:blue")
    ax.set_ylim(bottom=0)
    if errors is not None:
        ax2 = ax.twinx()
        ax2.plot(list(etas), list(errors), "s--", color="tab:red")
        ax2.set_ylabel("texture MAE", color="tab:red")
        ax2.set_ylim(0.0, max(max(errors) * 1.5, 1e-3))
    ax.set_title("temporal term: switches vs eta", fontsize=10)
    fig.tight_layout()
    return _write_figure(fig, path)


def save_figures(
    figures_dir: str | Path,
    triangles: np.ndarray,
    uvs: np.ndarray,
    labels: np.ndarray,
    textures: dict[str, np.ndarray] | None = None,
    ground_truth: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    etas: Sequence[float] | None = None,
    switches: Sequence[int] | None = None,
    errors: Sequence[float] | None = None,
    camera_names: Sequence[str] | None = None,
) -> list[Path]:
    """Write the figures whose inputs are given into ``figures_dir``: ``labels_uv.png``,
    ``texture_vs_gt.png`` and ``switches_vs_eta.png``.  Returns their paths."""
    out = Path(figures_dir)
    paths = [save_label_figure(out / "labels_uv.png", triangles, uvs, labels, camera_names=camera_names)]
    if textures is not None and ground_truth is not None and mask is not None:
        paths.append(save_texture_figure(out / "texture_vs_gt.png", textures, ground_truth, mask))
    if etas is not None and switches is not None:
        paths.append(save_switches_figure(out / "switches_vs_eta.png", etas, switches, errors))
    return paths


def _write_figure(fig, path: str | Path) -> Path:
    """Save a figure, creating its folder; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path
