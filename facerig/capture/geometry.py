"""Mesh geometry for the capture pipeline: Laplacians, normals, deformable registration, the PCA model.

Paper §4.2.  A template mesh with a fixed topology is deformed onto each reconstructed face scan so that
all scans share one topology, and a linear deformation model is then fitted to the registered shapes.

The registration model is the paper's eq. 1, ``x = S(X0 + B b + o)``: a similarity ``S`` (axis-angle
rotation, translation, uniform scale) applied last to the template's mean shape ``X0`` deformed by the
blendshape basis ``B`` (weights ``b``) and free per-vertex offsets ``o``.  The cost is

* eq. 2, the squared point-to-plane distance from every transformed vertex to its closest target point
  (found with a kd-tree and re-found every iteration; pairs that are too far apart or whose normals
  disagree are rejected, since the scan and the template do not cover exactly the same surface);
* eq. 4, here in 3-D: squared distances between landmark vertices and their target positions;
* the squared cotangent Laplacian (eqs. 5-7) of the offsets, which keeps the offset field smooth, and
  optionally of the positions themselves (the paper's expression phase), which smooths the surface;
* small ridge priors on ``b`` and on ``o``; the latter fixes the gauge (a constant offset field has zero
  Laplacian and would otherwise trade freely against the translation) and makes the split between
  similarity, basis and offsets unique.

It is solved by Gauss-Newton, jointly over all enabled parameters, with sparse normal equations.  The
optical-flow term (eq. 3) needs images and belongs to the tracker, not here.  Without it, motion along
the surface (the sides of a dropping jaw) is seen only through landmarks and the smoothness prior.

Conventions: arrays of points are (N, 3) float64; the template's units (millimetres) carry through.
Triangles are counter-clockwise seen from outside, so normals point out of the head.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from facerig.capture.camera import Pose, axis_angle, rodrigues
from facerig.geom.laplacian import cotangent_laplacian
from facerig.geom.mesh import vertex_normals


def sample_surface(
    vertices: np.ndarray, triangles: np.ndarray, count: int, rng: np.random.Generator,
    smooth_normals: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """``count`` points uniformly distributed over the surface by area, with their normals.

    Turns a mesh into the kind of dense point cloud a scan gives (and makes the tests' targets).  The
    normal is the triangle's own by default, the true normal of the piecewise-flat surface there, so a
    point's tangent plane contains the whole triangle; ``smooth_normals`` interpolates the vertex
    normals instead, which looks nicer but tilts the plane off the surface by the facet angle.
    """
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64)
    area = 0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)
    tri = rng.choice(len(t), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], 1)
    points = np.einsum("nk,nkd->nd", bary, v[t[tri]])
    if smooth_normals:
        normals = np.einsum("nk,nkd->nd", bary, vertex_normals(v, t)[t[tri]])
    else:
        normals = np.cross(v[t[tri, 1]] - v[t[tri, 0]], v[t[tri, 2]] - v[t[tri, 0]])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return points, normals


# ---------------------------------------------------------------------------------------------------
# Registration
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RegistrationWeights:
    """Weights of the registration cost's terms; every residual is in the template's units (mm).

    geo: eq. 2, per matched vertex.  landmark: eq. 4 (in 3-D), per landmark.  laplacian_offsets: the
    squared cotangent Laplacian of the offsets ``o`` (larger: smoother, stiffer offset field).
    laplacian_positions: the same of the deformed shape ``X0 + B b + o`` itself, a membrane energy that
    pulls towards a flatter surface, so it must stay small; the paper adds it in the expression phase
    against artefacts.  basis_prior: ridge on ``b`` (in the basis' standard deviations).  offset_prior:
    ridge on ``o``.  It must be positive when offsets are fitted: a constant offset field has zero
    Laplacian and would otherwise trade freely against the translation, and a slightly positive one
    makes the split unique (what the similarity and the basis can explain, they explain).  It also
    shrinks offsets that the data cannot see (sliding along the surface), so keep it small.
    """

    geo: float = 1.0
    landmark: float = 1.0
    laplacian_offsets: float = 10.0
    laplacian_positions: float = 0.0
    basis_prior: float = 0.01
    offset_prior: float = 1e-2


NEUTRAL_WEIGHTS = RegistrationWeights()
# The expression phase deforms an already adapted template by large offsets (a dropped jaw): a smaller
# ridge shrinks them less, and a weak Laplacian on the positions suppresses artefacts, as in the paper.
EXPRESSION_WEIGHTS = RegistrationWeights(laplacian_positions=0.01, offset_prior=1e-4)


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """A registered template.

    ``pose`` maps template space to target space and ``vertices == pose.apply(shape)``, where
    ``shape = X0 + B coeffs + offsets`` is the deformed template in template space: what a deformation
    model is fitted to, and what the expression phase starts from.  ``history`` is the cost at every
    iterate (with that iterate's closest points), the last entry the result's.  ``point_to_plane_rms``
    is over the accepted pairs at the result (``matched`` of them); ``landmark_rms`` is the 3-D
    distance of the landmark vertices (None without landmarks).
    """

    pose: Pose
    coeffs: np.ndarray  # (K,)
    offsets: np.ndarray  # (V, 3), template space
    vertices: np.ndarray  # (V, 3), target space
    shape: np.ndarray  # (V, 3), template space
    history: tuple[float, ...]
    point_to_plane_rms: float
    landmark_rms: float | None
    matched: int
    iterations: int


def similarity_from_points(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> Pose:
    """The least-squares similarity mapping ``src`` onto ``dst`` (Umeyama 1991), both (N >= 3, 3).

    Registration starts from it, fitted to the landmarks; without ``with_scale`` it is rigid (Kabsch).
    """
    src, dst = np.asarray(src, dtype=np.float64), np.asarray(dst, dtype=np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    u, sig, vt = np.linalg.svd(b.T @ a)
    d = np.diag([1.0, 1.0, -1.0 if np.linalg.det(u @ vt) < 0 else 1.0])  # a rotation, never a mirror
    r = u @ d @ vt
    s = float(np.sum(sig * np.diag(d)) / max(float((a**2).sum()), 1e-300)) if with_scale else 1.0
    return Pose(axis_angle(r), mu_d - s * r @ mu_s, s)


def _skew(z: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 3, 3) cross-product matrices: ``_skew(z)[n] @ w == cross(z[n], w)``."""
    k = np.zeros((len(z), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -z[:, 2], z[:, 1], -z[:, 0]
    k[:, 1, 0], k[:, 2, 0], k[:, 2, 1] = z[:, 2], -z[:, 1], z[:, 0]
    return k


@dataclass(frozen=True)
class _Params:
    """One iterate: rotation matrix, translation, scale, basis weights, offsets (template space)."""

    r: np.ndarray
    t: np.ndarray
    s: float
    b: np.ndarray
    o: np.ndarray


class _Problem:
    """The cost of one registration stage: its residuals, their Jacobian, the parameter layout.

    The Gauss-Newton vector holds, in this order and each only when enabled: a rotation increment (3),
    the translation (3), the log scale (1), the basis weights (K) and the offsets (3V, vertex-major).
    The rotation is updated on the left, ``R <- rodrigues(dw) R``, so its Jacobian at dw = 0 is a
    cross product and the parametrisation has no singularity; the log scale keeps the scale positive.
    """

    def __init__(
        self, template: np.ndarray, basis: np.ndarray, laplacian: sp.csr_matrix, weights: RegistrationWeights,
        *, fit_scale: bool, fit_basis: bool, fit_offsets: bool,
        landmarks: tuple[np.ndarray, np.ndarray] | None, data_weights: np.ndarray,
    ) -> None:
        self.template, self.basis, self.weights = template, basis, weights
        self.lap = laplacian
        self.lap3 = sp.kron(laplacian, sp.identity(3), format="csr")  # acts on vertex-major offsets
        self.fit_scale, self.fit_offsets = fit_scale, fit_offsets
        self.fit_basis = fit_basis and len(basis) > 0
        self.landmarks = landmarks if landmarks is not None and len(landmarks[0]) else None
        self.data_weights = data_weights
        sizes = [("rot", 3), ("trans", 3), ("scale", int(fit_scale)), ("basis", len(basis) * self.fit_basis),
                 ("offsets", 3 * len(template) * fit_offsets)]
        self.cols: dict[str, slice] = {}
        start = 0
        for name, size in sizes:
            self.cols[name] = slice(start, start + size)
            start += size
        self.n_params = start

    def shape(self, p: _Params) -> np.ndarray:
        """Template-space shape ``X0 + B b + o``."""
        return self.template + np.tensordot(p.b, self.basis, 1) + p.o if len(p.b) else self.template + p.o

    def step(self, p: _Params, delta: np.ndarray, alpha: float) -> _Params:
        """The iterate ``alpha`` of the way along the Gauss-Newton step ``delta``."""
        c = self.cols
        return _Params(
            r=rodrigues(alpha * delta[c["rot"]]) @ p.r,
            t=p.t + alpha * delta[c["trans"]],
            s=p.s * math.exp(alpha * delta[c["scale"]][0]) if self.fit_scale else p.s,
            b=p.b + alpha * delta[c["basis"]] if self.fit_basis else p.b,
            o=p.o + alpha * delta[c["offsets"]].reshape(-1, 3) if self.fit_offsets else p.o,
        )

    def residuals(
        self, p: _Params, pairs: tuple[np.ndarray, np.ndarray, np.ndarray], jacobian: bool = True
    ) -> tuple[np.ndarray, sp.csr_matrix | None]:
        """All weighted residuals stacked (the cost is their squared norm), and their sparse Jacobian."""
        w = self.weights
        y = self.shape(p)
        z = p.s * y @ p.r.T  # the similarity without its translation
        x = z + p.t
        res: list[np.ndarray] = []
        jac: list[sp.csr_matrix] = []

        # eq. 2: point-to-plane distance of each matched vertex to its closest target point.
        ids, targets, normals = pairs
        sqrt_w = np.sqrt(w.geo * self.data_weights[ids])
        res.append(sqrt_w * np.einsum("ij,ij->i", x[ids] - targets, normals))
        if jacobian:
            jac.append(self._vertex_rows(p, z, ids, normals[:, None, :], sqrt_w))

        # eq. 4, in 3-D: landmark vertices onto their target positions.
        if self.landmarks is not None and w.landmark > 0:
            lm_ids, lm_pos = self.landmarks
            sqrt_w = np.full(len(lm_ids), math.sqrt(w.landmark))
            res.append((sqrt_w[:, None] * (x[lm_ids] - lm_pos)).ravel())
            if jacobian:
                jac.append(self._vertex_rows(p, z, lm_ids, np.broadcast_to(np.eye(3), (len(lm_ids), 3, 3)), sqrt_w))

        # Smoothness (eqs. 5-7), in template space so the similarity does not change it.
        if self.fit_offsets and w.laplacian_offsets > 0:
            k = math.sqrt(w.laplacian_offsets)
            res.append(k * (self.lap @ p.o).ravel())
            if jacobian:
                jac.append(self._embed({"offsets": k * self.lap3}))
        if w.laplacian_positions > 0 and (self.fit_offsets or self.fit_basis):
            k = math.sqrt(w.laplacian_positions)
            res.append(k * (self.lap @ y).ravel())
            if jacobian:
                blocks = {}
                if self.fit_basis:
                    blocks["basis"] = k * np.stack([(self.lap @ bk).ravel() for bk in self.basis], 1)
                if self.fit_offsets:
                    blocks["offsets"] = k * self.lap3
                jac.append(self._embed(blocks))

        # Priors.
        if self.fit_basis and w.basis_prior > 0:
            k = math.sqrt(w.basis_prior)
            res.append(k * p.b)
            if jacobian:
                jac.append(self._embed({"basis": k * sp.identity(len(p.b), format="csr")}))
        if self.fit_offsets and w.offset_prior > 0:
            k = math.sqrt(w.offset_prior)
            res.append(k * p.o.ravel())
            if jacobian:
                jac.append(self._embed({"offsets": k * sp.identity(p.o.size, format="csr")}))
        return np.concatenate(res), (sp.vstack(jac, format="csr") if jacobian else None)

    def _vertex_rows(
        self, p: _Params, z: np.ndarray, ids: np.ndarray, proj: np.ndarray, sqrt_w: np.ndarray
    ) -> sp.csr_matrix:
        """Jacobian of the residuals ``sqrt_w[m] * proj[m] @ (x[ids[m]] - target)``, proj (M, D, 3).

        With x = z + t and z = s R y:  dx/dw = -[z]x (left rotation increment), dx/dt = I,
        dx/dlog s = z, dx/dy = s R, and y = X0 + B b + o gives dy/db_k = B_k, dy/do = I.
        """
        m, d = proj.shape[:2]
        proj = sqrt_w[:, None, None] * proj
        dy = p.s * proj @ p.r  # (M, D, 3): residual derivatives wrt the template-space vertex
        blocks = [("rot", np.einsum("mdj,mjk->mdk", proj, -_skew(z[ids]))), ("trans", proj)]
        if self.fit_scale:
            blocks.append(("scale", proj @ z[ids][:, :, None]))
        if self.fit_basis:
            blocks.append(("basis", np.einsum("mdj,kmj->mdk", dy, self.basis[:, ids])))
        rows_all, cols_all, vals_all = [], [], []
        row = np.arange(m * d).reshape(m, d, 1)
        for name, vals in blocks:  # dense blocks over the global parameters
            c = np.arange(self.cols[name].start, self.cols[name].stop)
            rows_all.append(np.broadcast_to(row, vals.shape).ravel())
            cols_all.append(np.broadcast_to(c, vals.shape).ravel())
            vals_all.append(vals.ravel())
        if self.fit_offsets:  # each residual touches only its own vertex's three offsets
            c = self.cols["offsets"].start + 3 * ids[:, None, None] + np.arange(3)
            rows_all.append(np.broadcast_to(row, dy.shape).ravel())
            cols_all.append(np.broadcast_to(c, dy.shape).ravel())
            vals_all.append(dy.ravel())
        return sp.csr_matrix((np.concatenate(vals_all), (np.concatenate(rows_all), np.concatenate(cols_all))),
                             shape=(m * d, self.n_params))

    def _embed(self, blocks: dict[str, np.ndarray | sp.spmatrix]) -> sp.csr_matrix:
        """Jacobian rows given per parameter group, placed in the full parameter vector's columns."""
        parts, at = [], 0
        n_rows = next(iter(blocks.values())).shape[0]
        for name in self.cols:
            if name in blocks:
                sl = self.cols[name]
                if sl.start > at:
                    parts.append(sp.csr_matrix((n_rows, sl.start - at)))
                parts.append(sp.csr_matrix(blocks[name]))
                at = sl.stop
        if at < self.n_params:
            parts.append(sp.csr_matrix((n_rows, self.n_params - at)))
        return sp.hstack(parts, format="csr")


def _solve_normal_equations(jac: sp.csr_matrix, res: np.ndarray, offsets: slice) -> np.ndarray:
    """The Gauss-Newton step: solve ``(J^T J) delta = -J^T r``.

    The few global parameters (similarity, b) couple every vertex; in one sparse factorisation their
    dense rows and columns fill the factors in.  So the offsets' block, sparse because a vertex couples
    only with its Laplacian two-ring, is factorised alone, and the globals come from its Schur
    complement, a dense (G, G) system with G <= 7 + K.
    """
    jt = jac.T.tocsr()
    h = sp.csc_matrix(jt @ jac)
    g = -(jt @ res)
    n_glob = offsets.start
    if offsets.stop == offsets.start:
        return np.linalg.solve(h.toarray(), g)
    # The block is symmetric positive definite: a symmetric ordering and no pivoting (a third less fill
    # than the default column ordering).
    lu = spla.splu(h[n_glob:, n_glob:].tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                   options={"SymmetricMode": True})
    h_og = h[n_glob:, :n_glob].toarray()
    y = lu.solve(np.column_stack([h_og, g[n_glob:]]))
    schur = h[:n_glob, :n_glob].toarray() - h_og.T @ y[:, :-1]
    d_glob = np.linalg.solve(schur, g[:n_glob] - h_og.T @ y[:, -1])
    return np.r_[d_glob, y[:, -1] - y[:, :-1] @ d_glob]


class _Correspondences:
    """Closest target points for the transformed vertices, with the paper's kd-tree and two rejections.

    A pair is dropped when its points are farther apart than ``max_distance`` (default: median + 3
    robust standard deviations (1.4826 MAD) of this iteration's distances, but never tighter than twice
    the target's point spacing, so a converged fit keeps its pairs), or when the vertex normal and the
    target normal differ by more than ``max_normal_angle_deg`` (the far side of a thin part, the other
    lip).  Both keep parts of the template that the scan does not cover from being dragged onto
    whatever is nearest.
    """

    def __init__(self, points: np.ndarray, normals: np.ndarray, triangles: np.ndarray, data_weights: np.ndarray,
                 max_distance: float | None, max_normal_angle_deg: float) -> None:
        self.points, self.normals, self.triangles = points, normals, triangles
        self.data_weights = data_weights
        self.tree = cKDTree(points)
        sample = points[:: max(1, len(points) // 500)]
        self.spacing = float(np.median(self.tree.query(sample, k=2)[0][:, 1]))
        self.max_distance = max_distance
        self.min_cos = math.cos(math.radians(max_normal_angle_deg))

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(V, 3) transformed vertices -> (accepted vertex ids, their target points, target normals)."""
        dist, idx = self.tree.query(x)
        limit = self.max_distance
        if limit is None:
            med = float(np.median(dist))
            limit = max(med + 3 * 1.4826 * float(np.median(np.abs(dist - med))), 2 * self.spacing)
        agree = np.einsum("ij,ij->i", vertex_normals(x, self.triangles), self.normals[idx]) >= self.min_cos
        ids = np.flatnonzero((dist <= limit) & agree & (self.data_weights > 0))
        return ids, self.points[idx[ids]], self.normals[idx[ids]]


def register(
    template: np.ndarray,
    triangles: np.ndarray,
    basis: np.ndarray,
    target_points: np.ndarray,
    target_normals: np.ndarray,
    landmarks: tuple[np.ndarray, np.ndarray] | None = None,
    *,
    fit_scale: bool = True,
    fit_basis: bool = True,
    fit_offsets: bool = True,
    weights: RegistrationWeights = NEUTRAL_WEIGHTS,
    iterations: int = 30,
    init: Pose | None = None,
    rigid_iterations: int = 3,
    max_distance: float | None = None,
    max_normal_angle_deg: float = 60.0,
    data_weights: np.ndarray | None = None,
    tolerance: float = 1e-3,
    patience: int = 2,
) -> RegistrationResult:
    """Deform ``template`` (V, 3) onto a target point cloud with normals (paper §4.2, eq. 1).

    Neutral phase: ``fit_scale``, ``fit_basis``, ``fit_offsets`` all on (similarity + b + o).
    Expression phase: ``template`` = the neutral result's ``shape``, ``basis`` empty or ignored,
    ``init`` = the neutral result's ``pose``, ``fit_scale=fit_basis=False`` and ``EXPRESSION_WEIGHTS``
    (rigid motion + o, Laplacian on offsets and positions).  ``landmarks`` = (vertex ids (L,), target
    positions (L, 3)).  ``data_weights`` (V,) scales each vertex's eq. 2 term (0: a part of the template
    the scan never covers).

    Each iteration finds the closest target point of every transformed vertex again and takes one
    Gauss-Newton step on the whole cost with those pairs, halved while the cost rises (so no iterate is
    worse than the last for its own pairs).  The first ``rigid_iterations`` move only the similarity:
    offsets fitted to the pairs of a poor initial pose would lock the wrong pairs in.  It stops after
    ``iterations``, or once the cost has not improved by a relative ``tolerance`` for ``patience``
    iterations (closest-point iterations can end in a short cycle between neighbouring target points).
    The initial pose is ``init``, else the similarity that maps the landmark vertices best onto their
    targets (>= 3 landmarks; rigid when ``fit_scale`` is off), else the translation that aligns the
    centroids.  Without ``fit_scale`` the scale stays the initial pose's.
    """
    x0 = np.asarray(template, dtype=np.float64)
    if x0.ndim != 2 or x0.shape[1] != 3:
        raise ValueError(f"template must be (V, 3), got {x0.shape}")
    n_v = len(x0)
    tris = np.asarray(triangles, dtype=np.int64)
    if tris.ndim != 2 or tris.shape[1] != 3 or (tris.size and (tris.min() < 0 or tris.max() >= n_v)):
        raise ValueError(f"triangles must be (T, 3) vertex ids < {n_v}, got {tris.shape}")
    bas = np.asarray(basis, dtype=np.float64)
    bas = np.zeros((0, n_v, 3)) if bas.size == 0 else bas
    if bas.ndim != 3 or bas.shape[1:] != x0.shape:
        raise ValueError(f"basis must be (K, {n_v}, 3), got {bas.shape}")
    pts = np.asarray(target_points, dtype=np.float64)
    nrm = np.asarray(target_normals, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or nrm.shape != pts.shape or len(pts) < 3:
        raise ValueError(f"target points and normals must both be (N >= 3, 3), got {pts.shape} and {nrm.shape}")
    nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    if landmarks is not None:
        lm_ids = np.asarray(landmarks[0], dtype=np.int64).ravel()
        lm_pos = np.asarray(landmarks[1], dtype=np.float64)
        if lm_pos.shape != (len(lm_ids), 3) or (len(lm_ids) and (lm_ids.min() < 0 or lm_ids.max() >= n_v)):
            raise ValueError(f"landmarks must be ((L,) vertex ids < {n_v}, (L, 3) positions), "
                             f"got {lm_ids.shape} and {lm_pos.shape}")
        landmarks = (lm_ids, lm_pos)
    dw = np.ones(n_v) if data_weights is None else np.asarray(data_weights, dtype=np.float64)
    if dw.shape != (n_v,):
        raise ValueError(f"data_weights must be ({n_v},), got {dw.shape}")
    if fit_offsets and weights.offset_prior <= 0:
        raise ValueError("weights.offset_prior must be > 0 when offsets are fitted (it fixes the translation gauge)")

    lap = cotangent_laplacian(x0, tris)
    common = dict(landmarks=landmarks, data_weights=dw)
    full = _Problem(x0, bas, lap, weights, fit_scale=fit_scale, fit_basis=fit_basis, fit_offsets=fit_offsets,
                    **common)
    rigid = _Problem(x0, bas, lap, weights, fit_scale=fit_scale, fit_basis=False, fit_offsets=False, **common)
    correspond = _Correspondences(pts, nrm, tris, dw, max_distance, max_normal_angle_deg)

    if init is None:
        if landmarks is not None and len(landmarks[0]) >= 3:
            init = similarity_from_points(x0[landmarks[0]], landmarks[1], with_scale=fit_scale)
        else:
            init = Pose(np.zeros(3), pts.mean(0) - x0.mean(0), 1.0)
    p = _Params(init.matrix, np.asarray(init.translation, dtype=np.float64).copy(), float(init.scale),
                np.zeros(len(bas)), np.zeros((n_v, 3)))

    def transformed(problem: _Problem, q: _Params) -> np.ndarray:
        return q.s * problem.shape(q) @ q.r.T + q.t

    history: list[float] = []
    done = 0
    for it in range(iterations):
        problem = rigid if it < rigid_iterations else full
        pairs = correspond(transformed(problem, p))
        res, jac = problem.residuals(p, pairs)
        cost = float(res @ res)
        history.append(cost)
        delta = _solve_normal_equations(jac, res, problem.cols["offsets"])
        for alpha in 0.5 ** np.arange(8):
            candidate = problem.step(p, delta, float(alpha))
            new_res, _ = problem.residuals(candidate, pairs, jacobian=False)
            if float(new_res @ new_res) <= cost:
                p = candidate
                break
        done = it + 1
        stage = history[rigid_iterations:]
        if len(stage) > patience and min(stage[-patience:]) >= (1 - tolerance) * min(stage[:-patience]):
            break

    pairs = correspond(transformed(full, p))
    res, _ = full.residuals(p, pairs, jacobian=False)
    history.append(float(res @ res))
    shape = full.shape(p)
    pose = Pose(axis_angle(p.r), p.t, p.s)
    vertices = pose.apply(shape)
    ids, targets, normals = pairs
    plane = np.einsum("ij,ij->i", vertices[ids] - targets, normals)
    landmark_rms = None
    if landmarks is not None and len(landmarks[0]):
        landmark_rms = float(np.sqrt(np.mean(np.sum((vertices[landmarks[0]] - landmarks[1]) ** 2, axis=1))))
    return RegistrationResult(
        pose=pose, coeffs=p.b, offsets=p.o, vertices=vertices, shape=shape, history=tuple(history),
        point_to_plane_rms=float(np.sqrt(np.mean(plane**2))) if len(ids) else float("nan"),
        landmark_rms=landmark_rms, matched=len(ids), iterations=done,
    )


def register_expression(
    neutral: RegistrationResult,
    triangles: np.ndarray,
    target_points: np.ndarray,
    target_normals: np.ndarray,
    landmarks: tuple[np.ndarray, np.ndarray] | None = None,
    **kwargs,
) -> RegistrationResult:
    """The paper's second phase: the adapted neutral template onto an expression scan.

    Rigid motion and offsets only (no blendshape can express an expression), starting from the
    neutral's pose and keeping its scale, with ``EXPRESSION_WEIGHTS`` unless ``weights`` is given.
    The result's offsets are relative to ``neutral.shape`` and its ``shape`` is in the same template
    space as the neutral's, so the shapes of both phases can go into one deformation model.
    """
    kwargs.setdefault("weights", EXPRESSION_WEIGHTS)
    kwargs.setdefault("init", neutral.pose)
    empty = np.zeros((0, *neutral.shape.shape))
    return register(neutral.shape, triangles, empty, target_points, target_normals, landmarks,
                    fit_scale=False, fit_basis=False, fit_offsets=True, **kwargs)


# ---------------------------------------------------------------------------------------------------
# The linear deformation model
# ---------------------------------------------------------------------------------------------------

_MODEL_FORMAT = "facerig.capture.DeformationModel"


@dataclass(frozen=True, eq=False)
class DeformationModel:
    """PCA model of registered shapes (paper §4.2: 20 components from the 33 registered meshes).

    ``shape = mean + sum_k coeffs[k] * basis[k]``; each basis vector is a unit principal direction
    scaled by its standard deviation, so coefficients are in standard deviations (a N(0, 1) prior is
    natural).  ``n_requested`` is what ``fit`` was asked for; ``n_components < n_requested`` means
    there were too few shapes (S shapes span at most S - 1 directions around their mean).
    """

    mean: np.ndarray  # (V, 3)
    basis: np.ndarray  # (K, V, 3)
    stddev: np.ndarray  # (K,)
    explained_variance_ratio: np.ndarray  # (K,)
    n_requested: int

    def __post_init__(self) -> None:
        mean, basis = np.asarray(self.mean), np.asarray(self.basis)
        if mean.ndim != 2 or mean.shape[1] != 3:
            raise ValueError(f"DeformationModel.mean must be (V, 3), got {mean.shape}")
        if basis.ndim != 3 or basis.shape[1:] != mean.shape:
            raise ValueError(f"DeformationModel.basis must be (K, {mean.shape[0]}, 3), got {basis.shape}")
        k = len(basis)
        for name in ("stddev", "explained_variance_ratio"):
            if np.shape(getattr(self, name)) != (k,):
                raise ValueError(f"DeformationModel.{name} must be ({k},), got {np.shape(getattr(self, name))}")

    @property
    def n_components(self) -> int:
        return len(self.basis)

    @property
    def capped(self) -> bool:
        """True when fewer components than requested were available."""
        return self.n_components < self.n_requested

    @classmethod
    def fit(cls, shapes: np.ndarray, n_components: int = 20) -> DeformationModel:
        """PCA (by SVD of the centred data) of (S, V, 3) shapes, keeping min(n_components, S - 1)."""
        x = np.asarray(shapes, dtype=np.float64)
        if x.ndim != 3 or x.shape[2] != 3 or len(x) < 2:
            raise ValueError(f"shapes must be (S >= 2, V, 3), got {x.shape}")
        if n_components < 1:
            raise ValueError(f"n_components must be >= 1, got {n_components}")
        s, v = x.shape[:2]
        mean = x.mean(0)
        data = (x - mean).reshape(s, -1)
        _, sig, vt = np.linalg.svd(data, full_matrices=False)
        k = min(n_components, s - 1, 3 * v)
        std = sig[:k] / math.sqrt(s - 1)
        total = float((sig**2).sum())
        evr = sig[:k] ** 2 / total if total > 0 else np.zeros(k)
        basis = (vt[:k] * std[:, None]).reshape(k, v, 3)
        return cls(mean, basis, std, evr, int(n_components))

    def reconstruct(self, coeffs: np.ndarray) -> np.ndarray:
        """(K,) coefficients -> (V, 3) shape."""
        c = np.asarray(coeffs, dtype=np.float64)
        if c.shape != (self.n_components,):
            raise ValueError(f"coeffs must be ({self.n_components},), got {c.shape}")
        return self.mean + np.tensordot(c, self.basis, 1)

    def project(self, shape: np.ndarray) -> np.ndarray:
        """(V, 3) shape -> (K,) least-squares coefficients (minimum-norm where components vanish)."""
        y = np.asarray(shape, dtype=np.float64)
        if y.shape != self.mean.shape:
            raise ValueError(f"shape must be {self.mean.shape}, got {y.shape}")
        if self.n_components == 0:
            return np.zeros(0)
        a = self.basis.reshape(self.n_components, -1).T
        return np.linalg.lstsq(a, (y - self.mean).ravel(), rcond=None)[0]

    def save(self, path: str | Path) -> None:
        """Write a safetensors file (never pickle: model files may come from elsewhere)."""
        from safetensors.numpy import save_file

        tensors = {
            "mean": np.ascontiguousarray(self.mean, dtype=np.float64),
            "basis": np.ascontiguousarray(self.basis, dtype=np.float64),
            "stddev": np.ascontiguousarray(self.stddev, dtype=np.float64),
            "explained_variance_ratio": np.ascontiguousarray(self.explained_variance_ratio, dtype=np.float64),
        }
        meta = {"format": _MODEL_FORMAT, "version": "1", "n_requested": json.dumps(int(self.n_requested))}
        save_file(tensors, str(path), metadata=meta)

    @classmethod
    def load(cls, path: str | Path) -> DeformationModel:
        """Read a file written by ``save``; ValueError when it is not one or its shapes disagree."""
        from safetensors import safe_open

        with safe_open(str(path), framework="numpy") as f:
            meta = f.metadata() or {}
            if meta.get("format") != _MODEL_FORMAT:
                raise ValueError(f"{path}: not a facerig deformation model (format {meta.get('format')!r})")
            keys = set(f.keys())
            need = {"mean", "basis", "stddev", "explained_variance_ratio"}
            if not need <= keys:
                raise ValueError(f"{path}: missing tensors {sorted(need - keys)}")
            t = {k: f.get_tensor(k).astype(np.float64) for k in need}
        return cls(t["mean"], t["basis"], t["stddev"], t["explained_variance_ratio"],
                   int(json.loads(meta.get("n_requested", str(len(t["basis"]))))))
