"""Mesh geometry and registration (paper §4.2) on synthetic data with known ground truth.

Targets are made from the project's template: a known similarity, basis weights and a smooth offset
field deform it, and the target is a cloud of points sampled inside its triangles (so a vertex's
closest target point is never the vertex itself) with noise, as a scan would give.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
from scipy.spatial import Delaunay

from facerig.capture.camera import Pose, axis_angle, rodrigues
from facerig.capture.geometry import (
    EXPRESSION_WEIGHTS,
    DeformationModel,
    RegistrationWeights,
    _Params,
    _Problem,
    register,
    register_expression,
    sample_surface,
    similarity_from_points,
)
from facerig.capture.template import Template
from facerig.geom.laplacian import cotangent_laplacian, uniform_laplacian
from facerig.geom.mesh import vertex_normals

POINT_NOISE_MM = 0.1
LANDMARK_NOISE_MM = 0.3
N_POINTS = 5000


@pytest.fixture(scope="module")
def template() -> Template:
    return Template.default()


def _rms(a: np.ndarray) -> float:
    """RMS length of (N, 3) vectors, or RMS of (N,) values."""
    a = np.asarray(a)
    return float(np.sqrt(np.mean(np.sum(a**2, axis=-1) if a.ndim > 1 else a**2)))


def _rotation_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(float(np.linalg.norm(axis_angle(a @ b.T))))


def _boundary_vertices(triangles: np.ndarray) -> np.ndarray:
    e = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), 1)
    edges, count = np.unique(e, axis=0, return_counts=True)
    return np.unique(edges[count == 1])


def _scan(vertices: np.ndarray, triangles: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    points, normals = sample_surface(vertices, triangles, N_POINTS, rng)
    return points + rng.normal(0, POINT_NOISE_MM, points.shape), normals


# ------------------------------------------------------------------------------------------ Laplacians


def _flat_mesh(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """An irregular flat mesh (Delaunay of a jittered grid), tilted out of every coordinate plane."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(0, 100, 12), np.linspace(0, 80, 10))
    uv = np.stack([u.ravel(), v.ravel()], 1) + rng.uniform(-3, 3, (u.size, 2))
    tris = Delaunay(uv).simplices
    pts = np.c_[uv, np.zeros(len(uv))] @ rodrigues(np.array([0.4, -0.3, 0.2])).T + np.array([5.0, -2.0, 30.0])
    return pts, tris


def test_cotangent_laplacian_vanishes_on_flat_mesh_and_uniform_does_not():
    verts, tris = _flat_mesh()
    lap = cotangent_laplacian(verts, tris)
    interior = np.setdiff1d(np.arange(len(verts)), _boundary_vertices(tris))
    delta = lap @ verts
    assert np.abs(delta[interior]).max() < 1e-9  # linear precision: eq. 5 is exactly 0 on a plane
    # The umbrella Laplacian sees the triangulation's irregularity as "curvature" in the plane.
    assert np.abs((uniform_laplacian(verts, tris) @ verts)[interior]).max() > 0.1
    # Boundary vertices are not averages of their neighbours, so their delta is not zero.
    assert np.abs(np.delete(delta, interior, axis=0)).max() > 1.0


@pytest.mark.parametrize("which", ["cotangent", "uniform"])
def test_laplacian_rows_sum_to_zero_with_symmetric_sparsity(template, which):
    fn = cotangent_laplacian if which == "cotangent" else uniform_laplacian
    lap = fn(template.vertices, template.triangles)
    n = len(template.vertices)
    assert lap.shape == (n, n)
    np.testing.assert_allclose(np.asarray(lap.sum(axis=1)).ravel(), 0, atol=1e-12)
    np.testing.assert_allclose(lap.diagonal(), -1)
    pattern = (lap != 0).astype(int)
    assert (pattern - pattern.T).count_nonzero() == 0
    off = lap - lap.multiply(np.eye(n, dtype=bool))
    assert off.data.min() > 0  # clamped: an averaging operator with positive weights
    # One-ring support: exactly the mesh's edges.
    e = np.concatenate([template.triangles[:, [0, 1]], template.triangles[:, [1, 2]], template.triangles[:, [2, 0]]])
    assert off.nnz == len(np.unique(np.sort(e, 1), axis=0)) * 2


def test_cotangent_laplacian_guards_obtuse_and_degenerate_triangles():
    # A non-Delaunay pair (the shared edge faces two obtuse angles: cot sum < 0) and a zero-area sliver.
    verts = np.array([[0, 0, 0], [10, 0, 0], [5, 0.5, 0], [5, -0.5, 0], [20, 0, 0], [30, 0, 0]], float)
    tris = np.array([[0, 1, 2], [1, 0, 3], [1, 4, 5]])  # the last one is degenerate (collinear)
    lap = cotangent_laplacian(verts, tris).toarray()
    assert np.isfinite(lap).all()
    off = lap - np.diag(np.diag(lap))
    assert off.min() >= 0
    np.testing.assert_allclose(lap.sum(1), 0, atol=1e-12)


def test_vertex_normals_point_out_of_the_face(template):
    n = vertex_normals(template.vertices, template.triangles)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1)
    nose = template.vertices[:, 2].argmax()
    assert n[nose, 2] > 0.8  # z points to the viewer, out of the face
    assert (n[:, 2] > 0).mean() > 0.9


# ---------------------------------------------------------------------------------------- registration


def test_gauss_newton_jacobian_matches_finite_differences(template):
    """The step is Gauss-Newton on the stated cost only if the Jacobian is the cost's: check it."""
    rng = np.random.default_rng(3)
    x0, k, n = template.vertices, len(template.basis), len(template.vertices)
    ids = np.arange(0, n, 3)
    pairs = (ids, x0[ids] + rng.normal(0, 1, (len(ids), 3)), vertex_normals(x0, template.triangles)[ids])
    lm = (template.semantic, x0[template.semantic] + 1.0)
    problem = _Problem(x0, template.basis, cotangent_laplacian(x0, template.triangles),
                       RegistrationWeights(laplacian_positions=0.1), fit_scale=True, fit_basis=True,
                       fit_offsets=True, landmarks=lm, data_weights=np.ones(n))
    p = _Params(rodrigues(np.array([0.1, 0.2, -0.1])), np.array([1.0, 2.0, 3.0]), 1.05,
                rng.normal(0, 1, k), rng.normal(0, 0.5, (n, 3)))
    res, jac = problem.residuals(p, pairs)
    for _ in range(3):
        delta = rng.normal(0, 1, problem.n_params)
        h = 1e-6
        plus, _ = problem.residuals(problem.step(p, delta, h), pairs, jacobian=False)
        minus, _ = problem.residuals(problem.step(p, delta, -h), pairs, jacobian=False)
        np.testing.assert_allclose((plus - minus) / (2 * h), jac @ delta, rtol=1e-5, atol=1e-6)


def _neutral_case(template: Template, seed: int = 0):
    """Known similarity, basis weights and smooth offsets; the target scan and landmarks they give.

    The offsets (a 3 mm bump on one cheek) are made orthogonal to what the similarity and the basis can
    express.  Any part of them that the similarity could explain is explained by it in the fit (the
    offset ridge makes the split unique), so only this way is the true pose also the one to expect.
    """
    x0, basis = template.vertices, template.basis
    b_true = np.array([1.0, -0.8, 0.6, 0.5, -0.7, 0.0])[: len(basis)]
    y = x0 + np.tensordot(b_true, basis, 1)
    bump = 3.0 * np.exp(-np.sum((x0 - [20.0, 10.0, 30.0]) ** 2, 1) / (2 * 30.0**2))[:, None] * [0.2, 0.1, 1.0]
    gens = [np.tile(e, (len(x0), 1)) for e in np.eye(3)] + [np.cross(e, y) for e in np.eye(3)] + [y, *basis]
    g = np.stack([v.ravel() for v in gens], 1)
    o_true = (bump.ravel() - g @ np.linalg.lstsq(g, bump.ravel(), rcond=None)[0]).reshape(-1, 3)
    axis = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
    pose = Pose(math.radians(15) * axis, np.array([5.0, -8.0, 20.0]), 1.1)
    truth = pose.apply(y + o_true)
    points, normals = _scan(truth, template.triangles, seed)
    rng = np.random.default_rng(seed + 100)
    ids = template.semantic
    landmarks = (ids, truth[ids] + rng.normal(0, LANDMARK_NOISE_MM, (len(ids), 3)))
    return pose, b_true, o_true, truth, points, normals, landmarks


@pytest.mark.parametrize("seed", [0, 1])
def test_neutral_registration_recovers_similarity_basis_and_offsets(template, seed):
    pose, b_true, o_true, truth, points, normals, landmarks = _neutral_case(template, seed)
    assert np.abs(o_true).max() > 1.0  # the offsets matter: a basis-only fit is off by ~1 mm (below)
    res = register(template.vertices, template.triangles, template.basis, points, normals, landmarks)

    # The mesh: on a ~155 mm tall face.  Along the normals, only the scan noise is left; most of the
    # rest slides along the surface, where point-to-plane distances cannot see it.
    normal_err = np.einsum("ij,ij->i", res.vertices - truth, vertex_normals(truth, template.triangles))
    assert _rms(res.vertices - truth) < 0.45
    assert float(np.sqrt(np.mean(normal_err**2))) < 0.15
    assert np.linalg.norm(res.vertices - truth, axis=1).max() < 2.5
    np.testing.assert_allclose(res.vertices, res.pose.apply(res.shape))
    np.testing.assert_allclose(
        res.shape, template.vertices + np.tensordot(res.coeffs, template.basis, 1) + res.offsets)

    # The similarity: compared where it matters, on the template's own vertices.
    assert _rotation_error_deg(res.pose.matrix, pose.matrix) < 0.5
    assert abs(res.pose.scale / pose.scale - 1) < 0.005
    assert _rms(res.pose.apply(template.vertices) - pose.apply(template.vertices)) < 0.4
    # The basis part of the shape (the weights themselves are not all identifiable: the smallest
    # components barely move a vertex, and some slide along the surface).
    basis_err = np.tensordot(res.coeffs - b_true, template.basis, 1)
    assert _rms(basis_err) < 0.25 * _rms(np.tensordot(b_true, template.basis, 1))

    assert res.point_to_plane_rms < 0.25 and res.landmark_rms < 0.5
    assert res.history[-1] < 0.1 * res.history[0]
    assert res.matched > 0.95 * len(template.vertices)

    without_offsets = register(template.vertices, template.triangles, template.basis, points, normals,
                               landmarks, fit_offsets=False)
    assert _rms(without_offsets.vertices - truth) > 2 * _rms(res.vertices - truth)


def _jaw_drop(template: Template, neutral: np.ndarray, amount: float = 8.0) -> np.ndarray:
    """A smooth offset field: everything below the mouth moves down and back, up to ``amount`` mm."""
    u = np.clip((-10.0 - neutral[:, 1]) / 45.0, 0, 1)
    return (u * u * (3 - 2 * u))[:, None] * np.array([0.0, -amount, -0.4 * amount])


@pytest.mark.parametrize("tracked", [False, True])
def test_expression_registration_recovers_rigid_motion_and_offsets(template, tracked):
    """Rigid motion + offsets from an adapted neutral shape (paper's second phase).

    A jaw drop moves the sides of the jaw along the surface, which point-to-plane distances cannot
    see; the paper adds optical flow for that.  With the 12 semantic landmarks only, the error there
    stays large; with a sparse set of tracked vertices (every template vertex is a FaceMesh landmark,
    so a tracker gives them) it mostly goes.
    """
    x0, tris = template.vertices, template.triangles
    neutral = x0 + np.tensordot(np.array([1.0, -0.8, 0.6, 0.5, -0.7, 0.0])[: len(template.basis)],
                                template.basis, 1)
    o_true = _jaw_drop(template, neutral)
    axis = np.array([1.0, -0.5, 0.3]) / np.linalg.norm([1.0, -0.5, 0.3])
    pose = Pose(math.radians(12) * axis, np.array([-6.0, 4.0, 15.0]))
    truth = pose.apply(neutral + o_true)
    points, normals = _scan(truth, tris, seed=7)
    ids = template.semantic
    if tracked:
        ids = np.unique(np.r_[ids, np.arange(0, len(x0), 5)])
    landmarks = (ids, truth[ids] + np.random.default_rng(8).normal(0, LANDMARK_NOISE_MM, (len(ids), 3)))

    res = register(neutral, tris, np.zeros((0, len(x0), 3)), points, normals, landmarks,
                   fit_scale=False, fit_basis=False, weights=EXPRESSION_WEIGHTS)
    assert res.pose.scale == 1.0 and res.coeffs.shape == (0,)
    err = np.linalg.norm(res.vertices - truth, axis=1)
    moved = np.linalg.norm(o_true, axis=1) > 0
    assert _rms(err) < (0.6 if tracked else 0.95)
    assert _rms(err[~moved]) < 0.6
    assert _rms(pose.apply(neutral) - truth) > 3.0  # what was recovered: the jaw drop, ~4 mm rms

    # The head's rigid motion, judged on the part of the face that did not move (the split between a
    # translation and a constant offset is a gauge, fixed by the offset ridge, not by the data).
    head = similarity_from_points(neutral[~moved], res.vertices[~moved], with_scale=False)
    assert _rotation_error_deg(head.matrix, pose.matrix) < 0.5
    assert np.linalg.norm(head.translation - pose.translation) < 0.6


def test_two_phases_neutral_then_expression(template):
    """The paper's pipeline: adapt the template to the neutral scan, then that to an expression scan."""
    pose, b_true, o_true, truth_n, points, normals, landmarks = _neutral_case(template, seed=4)
    neutral = register(template.vertices, template.triangles, template.basis, points, normals, landmarks)
    shape_n = template.vertices + np.tensordot(b_true, template.basis, 1) + o_true
    jaw = _jaw_drop(template, shape_n)
    pose_e = Pose(axis_angle(rodrigues(np.radians([8.0, -5.0, 2.0])) @ pose.matrix),
                  pose.translation + [3.0, -2.0, 4.0], pose.scale)
    truth_e = pose_e.apply(shape_n + jaw)
    points_e, normals_e = _scan(truth_e, template.triangles, seed=5)
    ids = np.unique(np.r_[template.semantic, np.arange(0, len(template.vertices), 5)])
    lm_e = (ids, truth_e[ids] + np.random.default_rng(6).normal(0, LANDMARK_NOISE_MM, (len(ids), 3)))

    expr = register_expression(neutral, template.triangles, points_e, normals_e, lm_e)
    assert expr.pose.scale == neutral.pose.scale
    np.testing.assert_allclose(expr.vertices, expr.pose.apply(neutral.shape + expr.offsets))
    assert _rms(expr.vertices - truth_e) < 0.7
    moved = np.linalg.norm(jaw, axis=1) > 4.0
    # The expression offsets are the jaw drop, up to the neutral's own error and a rigid gauge.
    assert _rms(expr.offsets[moved] - expr.offsets[~moved].mean(0) - jaw[moved]) < 1.5


def test_register_rigid_only_and_input_checks(template):
    x0, tris = template.vertices, template.triangles
    pose = Pose(np.radians([5.0, -10.0, 3.0]), np.array([2.0, 3.0, -4.0]))
    points, normals = _scan(pose.apply(x0), tris, seed=2)
    res = register(x0, tris, template.basis, points, normals, None, fit_scale=False, fit_basis=False,
                   fit_offsets=False, init=Pose(np.zeros(3), points.mean(0) - x0.mean(0)))
    assert _rotation_error_deg(res.pose.matrix, pose.matrix) < 0.2
    assert _rms(res.vertices - pose.apply(x0)) < 0.15
    assert res.landmark_rms is None
    with pytest.raises(ValueError, match="target points"):
        register(x0, tris, template.basis, points[:, :2], normals[:, :2])
    with pytest.raises(ValueError, match="landmarks"):
        register(x0, tris, template.basis, points, normals, (np.array([0, 1]), np.zeros((3, 3))))
    with pytest.raises(ValueError, match="basis"):
        register(x0, tris, template.basis[:, :10], points, normals)
    with pytest.raises(ValueError, match="offset_prior"):
        register(x0, tris, template.basis, points, normals, weights=RegistrationWeights(offset_prior=0))


# -------------------------------------------------------------------------------------- the PCA model


def _linear_shapes(n_shapes: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Shapes from a known 3-component model: (shapes, mean, orthonormal directions (3, 3V))."""
    rng = np.random.default_rng(seed)
    v = 60
    mean = rng.normal(0, 30, (v, 3))
    directions = np.linalg.qr(rng.normal(size=(3 * v, 3)))[0].T
    coeffs = rng.normal(size=(n_shapes, 3)) * [5.0, 3.0, 1.0]
    return mean + (coeffs @ directions).reshape(n_shapes, v, 3), mean, directions


def test_deformation_model_recovers_the_subspace():
    shapes, mean, directions = _linear_shapes(40)
    model = DeformationModel.fit(shapes, n_components=3)
    assert model.n_components == 3 and not model.capped
    angles = scipy.linalg.subspace_angles(model.basis.reshape(3, -1).T, directions.T)
    assert np.degrees(angles).max() < 1e-6
    np.testing.assert_allclose(model.explained_variance_ratio.sum(), 1, atol=1e-9)
    assert np.all(np.diff(model.stddev) < 0)
    # Components are scaled by their standard deviation: the coefficients of the data are ~N(0, 1).
    coeffs = np.stack([model.project(s) for s in shapes])
    np.testing.assert_allclose(coeffs.std(0, ddof=1), 1, atol=1e-9)
    np.testing.assert_allclose(coeffs.mean(0), 0, atol=1e-9)


def test_deformation_model_round_trips(tmp_path):
    shapes, _, _ = _linear_shapes(40, seed=1)
    model = DeformationModel.fit(shapes, n_components=20)  # 17 more than the data has: ~0 variance
    assert model.n_components == 20
    c = np.r_[np.array([0.5, -1.0, 2.0]), np.zeros(17)]
    np.testing.assert_allclose(model.project(model.reconstruct(c))[:3], c[:3], atol=1e-9)
    np.testing.assert_allclose(model.reconstruct(model.project(shapes[3])), shapes[3], atol=1e-9)

    path = tmp_path / "model.safetensors"
    model.save(path)
    back = DeformationModel.load(path)
    for name in ("mean", "basis", "stddev", "explained_variance_ratio"):
        np.testing.assert_array_equal(getattr(back, name), getattr(model, name))
    assert back.n_requested == 20
    assert path.read_bytes()[8:9] == b"{"  # safetensors: a length, then a JSON header (not a pickle)


def test_deformation_model_caps_components_and_checks_shapes(tmp_path):
    shapes, _, _ = _linear_shapes(5)
    model = DeformationModel.fit(shapes)  # 5 shapes span at most 4 directions about their mean
    assert model.n_components == 4 and model.n_requested == 20 and model.capped
    with pytest.raises(ValueError, match="coeffs"):
        model.reconstruct(np.zeros(5))
    with pytest.raises(ValueError, match="shape"):
        model.project(np.zeros((61, 3)))
    with pytest.raises(ValueError, match="shapes"):
        DeformationModel.fit(shapes.reshape(5, -1))
    with pytest.raises(ValueError, match="basis"):
        DeformationModel(model.mean, model.basis[:, :10], model.stddev, model.explained_variance_ratio, 20)

    from safetensors.numpy import save_file

    bad = tmp_path / "bad.safetensors"
    save_file({"mean": model.mean, "basis": model.basis[:, :10].copy(), "stddev": model.stddev,
               "explained_variance_ratio": model.explained_variance_ratio},
              str(bad), metadata={"format": "facerig.capture.DeformationModel", "version": "1"})
    with pytest.raises(ValueError, match="basis"):
        DeformationModel.load(bad)
    other = tmp_path / "other.safetensors"
    save_file({"x": np.zeros(3)}, str(other))
    with pytest.raises(ValueError, match="not a facerig deformation model"):
        DeformationModel.load(other)
