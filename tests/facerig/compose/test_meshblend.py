"""Geometry integration (paper §5.2): basis fit to the regions, then Laplacian blending of the rest.

Synthetic meshes with known ground truth (a curved grid, regions = discs, a smooth random basis) and the
demo head for the jaw drop the old compositor could not propagate to the chin.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from facerig.compose.meshblend import DEFAULT_BAND_FRACTION, GeometryBlender
from facerig.geom.laplacian import cotangent_laplacian, uniform_laplacian
from facerig.head import demo_head_path, load_head


def _grid(n: int = 31, size: float = 100.0) -> tuple[np.ndarray, np.ndarray]:
    """An n x n curved grid (a shallow dome, irregular triangle shapes), coordinates in [-size/2, size/2]."""
    rng = np.random.default_rng(0)
    u, v = np.meshgrid(np.linspace(-size / 2, size / 2, n), np.linspace(-size / 2, size / 2, n))
    h = size / (n - 1)
    xy = np.stack([u.ravel(), v.ravel()], 1) + rng.uniform(-0.2 * h, 0.2 * h, (n * n, 2))
    z = 20.0 * np.exp(-(xy**2).sum(1) / (0.6 * size) ** 2)
    ids = np.arange(n * n).reshape(n, n)
    a, b, c, d = ids[:-1, :-1].ravel(), ids[:-1, 1:].ravel(), ids[1:, :-1].ravel(), ids[1:, 1:].ravel()
    tris = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return np.c_[xy, z].astype(np.float32), tris.astype(np.int32)


def _disc(v: np.ndarray, centre: tuple[float, float], radius: float) -> np.ndarray:
    return np.flatnonzero(np.hypot(v[:, 0] - centre[0], v[:, 1] - centre[1]) < radius).astype(np.int64)


def _basis(v: np.ndarray, k: int, seed: int = 1) -> np.ndarray:
    """(k, V, 3) smooth, random, well-conditioned fields (low-order polynomials of the position)."""
    rng = np.random.default_rng(seed)
    x = v[:, :2].astype(np.float64) / np.abs(v[:, :2]).max()
    feats = np.stack([np.ones(len(v)), x[:, 0], x[:, 1], x[:, 0] * x[:, 1], x[:, 0] ** 2, x[:, 1] ** 2], 1)
    return np.einsum("vf,kfd->kvd", feats, rng.normal(0, 2.0, (k, feats.shape[1], 3))).astype(np.float32)


@pytest.fixture(scope="module")
def grid():
    v, t = _grid()
    regions = {"left": _disc(v, (-22, 0), 12), "right": _disc(v, (22, 5), 10)}
    return v, t, regions


@pytest.fixture(scope="module")
def demo():
    return load_head(demo_head_path())


def _decoded(v: np.ndarray, regions: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {name: np.asarray(v, np.float64)[idx] for name, idx in regions.items()}


# --------------------------------------------------------------------------------- (a) ground truth


def test_a_mesh_deformed_by_known_weights_is_recovered(grid):
    v, t, regions = grid
    basis = _basis(v, 6)
    w_true = np.array([1.0, -0.5, 0.8, 0.3, -1.2, 0.6])
    truth = v + np.tensordot(w_true, basis.astype(np.float64), 1)
    blender = GeometryBlender(v, t, basis, regions, ridge=0.0)
    decoded = _decoded(truth, regions)
    np.testing.assert_allclose(blender.fit_weights(decoded), w_true, atol=1e-6)
    out = blender.blend(decoded)
    assert out.dtype == np.float32 and out.shape == v.shape
    np.testing.assert_allclose(out, truth, atol=1e-5 * 100)  # float32 of ~100-unit coordinates
    # The default ridge biases a weight by ~ridge * (mean / own eigenvalue of the normal matrix): the
    # weakest direction here has 5% of the mean, so ~2e-3; the regions themselves stay exact.
    blender = GeometryBlender(v, t, basis, regions)
    w = blender.fit_weights(decoded)
    assert 1e-6 < np.abs(w - w_true).max() < 5e-3 * np.abs(w_true).max()
    out = blender.blend(decoded)
    assert np.abs(out - truth).max() < 5e-3 * np.abs(truth - v).max()
    np.testing.assert_allclose(out[regions["left"]], truth[regions["left"]], atol=1e-5 * 100)


def test_a_demo_head_deformed_by_its_own_basis_is_recovered(demo):
    w_true = np.array([1.5, -1.0, 0.7, -0.4, 0.9, 2.0])
    truth = demo.vertices + np.tensordot(w_true, demo.basis.astype(np.float64), 1)
    blender = GeometryBlender.from_head(demo, ridge=0.0)
    decoded = _decoded(truth, demo.region_vertices)
    np.testing.assert_allclose(blender.fit_weights(decoded), w_true, atol=1e-4)
    np.testing.assert_allclose(blender.blend(decoded), truth, atol=1e-4)  # mm; float32 of ~80 mm


# ------------------------------------------------------------------ (b) a displacement off the basis


def test_b_off_basis_bump_is_exact_on_the_region_local_and_harmonic_across_the_band(grid):
    v, t, regions = grid
    basis = _basis(v, 4)
    blender = GeometryBlender(v, t, basis, regions, band=25.0)
    decoded = _decoded(v, regions)
    left = v[regions["left"]].astype(np.float64)
    r2 = (left[:, 0] + 22) ** 2 + left[:, 1] ** 2
    decoded["left"] = left + np.c_[0.0 * r2, 0.0 * r2, 2.0 + 3.0 * np.exp(-r2 / 30.0)]  # raised bump
    w = blender.fit_weights(decoded)
    fit = blender.shape(w)
    out = blender.blend(decoded)

    # Hard constraints land exactly; beyond the band the mesh is the basis fit, bit for bit.
    np.testing.assert_array_equal(out[regions["left"]], decoded["left"].astype(np.float32))
    np.testing.assert_array_equal(out[regions["right"]], decoded["right"].astype(np.float32))
    assert len(blender.anchored) > 0.3 * len(v) and len(blender.free) > 50
    np.testing.assert_array_equal(out[blender.anchored], fit[blender.anchored].astype(np.float32))
    dist = blender.distance
    assert np.all(dist[blender.anchored] >= 25.0) and np.all(dist[blender.free] < 25.0)

    # The displacement over the fit is harmonic on the band (L d = 0 there), unlike a hard cut ...
    d = out.astype(np.float64) - fit
    lap = cotangent_laplacian(v, t)
    free = blender.free
    hard = np.zeros_like(d)
    hard[blender.constrained] = d[blender.constrained]
    smooth_norm = np.abs((lap @ d)[free]).max()
    hard_norm = np.abs((lap @ hard)[free]).max()
    assert hard_norm > 0.3 and smooth_norm < 1e-3 * hard_norm  # float32 output rounding only
    # ... so (maximum principle) nothing overshoots the residuals, and it fades with the distance.
    residual = d[blender.constrained]
    assert np.all(np.abs(d[free]) <= np.abs(residual).max(0) + 1e-4)
    near_left = free[np.hypot(v[free, 0] + 22, v[free, 1]) < np.hypot(v[free, 0] - 22, v[free, 1] - 5)]
    edges = np.linspace(0, 25.0, 6)
    means = [np.abs(d[near_left, 2])[(dist[near_left] >= lo) & (dist[near_left] < hi)].mean()
             for lo, hi in zip(edges[:-1], edges[1:], strict=True)]
    assert np.all(np.diff(means) < 0), means
    assert means[0] > 0.5 and means[-1] < 0.3 * means[0]


def test_b_uniform_laplacian_option_is_harmonic_in_its_own_weights(grid):
    v, t, regions = grid
    blender = GeometryBlender(v, t, None, regions, band=20.0, laplacian="uniform")
    decoded = _decoded(v, regions)
    decoded["right"] = decoded["right"] + [1.0, -2.0, 3.0]
    d = blender.blend(decoded).astype(np.float64) - v
    np.testing.assert_allclose(d[regions["right"]] - [1.0, -2.0, 3.0], 0.0, atol=1e-5)
    assert np.abs((uniform_laplacian(v, t) @ d)[blender.free]).max() < 1e-4
    assert np.abs(d[blender.free]).max() > 0.5


# --------------------------------------------------------------------------------------- (c) K = 0


@pytest.mark.parametrize("basis", [None, "empty"])
def test_c_without_a_basis_the_fit_is_the_neutral_mesh(grid, basis):
    v, t, regions = grid
    b = np.zeros((0, len(v), 3), np.float32) if basis == "empty" else None
    blender = GeometryBlender(v, t, b, regions)
    decoded = _decoded(v, regions)
    decoded["left"] = decoded["left"] + [0.0, 0.0, 4.0]
    assert blender.fit_weights(decoded).shape == (0,)
    assert blender.n_components == 0
    out = blender.blend(decoded)
    np.testing.assert_array_equal(out[blender.anchored], v[blender.anchored])
    np.testing.assert_allclose(out[regions["left"], 2], v[regions["left"], 2] + 4.0, atol=1e-5)
    assert np.all(out[blender.free, 2] - v[blender.free, 2] > -1e-5)
    # Nothing given but the neutral regions: the neutral mesh back, exactly.
    np.testing.assert_array_equal(blender.blend(_decoded(v, regions)), v)


# ------------------------------------------------------------------------------- overlapping regions


def test_a_vertex_two_regions_share_gets_the_average(grid):
    v, t, _ = grid
    a, b = _disc(v, (-8, 0), 12), _disc(v, (8, 0), 12)
    shared = np.intersect1d(a, b)
    assert len(shared) > 5
    basis = _basis(v, 3)
    blender = GeometryBlender(v, t, basis, {"a": a, "b": b})
    decoded = {"a": v[a] + [0.0, 0.0, 2.0], "b": v[b] + [0.0, 0.0, -1.0]}
    out = blender.blend(decoded)
    np.testing.assert_allclose(out[shared, 2], v[shared, 2] + 0.5, atol=1e-5)
    np.testing.assert_allclose(out[np.setdiff1d(a, b), 2], v[np.setdiff1d(a, b), 2] + 2.0, atol=1e-5)
    np.testing.assert_allclose(out[np.setdiff1d(b, a), 2], v[np.setdiff1d(b, a), 2] - 1.0, atol=1e-5)
    # The fit counts a shared vertex once per region (the cost's sum over regions): least squares on the
    # stacked rows of both regions.
    union = np.concatenate([a, b])
    rows = np.concatenate([decoded["a"], decoded["b"]]).astype(np.float64) - v[union]
    design = basis[:, union].reshape(3, -1).T.astype(np.float64)
    lam = blender.ridge_lambda
    expect = np.linalg.solve(design.T @ design + lam * np.eye(3), design.T @ rows.ravel())
    np.testing.assert_allclose(blender.fit_weights(decoded), expect, rtol=1e-9, atol=1e-12)
    # Without a basis to fit (which weighs a shared vertex twice), agreeing regions act as their union.
    pair = GeometryBlender(v, t, None, {"a": a, "b": b})
    single = GeometryBlender(v, t, None, {"u": np.union1d(a, b)})
    moved = v.astype(np.float64) + [1.0, 0.0, 0.0]
    np.testing.assert_allclose(pair.blend(_decoded(moved, {"a": a, "b": b})),
                               single.blend(_decoded(moved, {"u": np.union1d(a, b)})), atol=1e-4)


# ------------------------------------------------------------------------------ (d) demo head: jaw drop


def test_d_demo_jaw_drop_moves_the_chin_below_the_mouth(demo):
    blender = GeometryBlender.from_head(demo)
    assert blender.band == pytest.approx(DEFAULT_BAND_FRACTION * np.linalg.norm(np.ptp(demo.vertices, 0)))
    drop = 0.008 / demo.spec.metres_per_unit  # 8 mm in mesh units
    mouth = demo.region_vertices["mouth"]
    v0 = demo.vertices.astype(np.float64)
    decoded = _decoded(v0, demo.region_vertices)
    decoded["mouth"] = decoded["mouth"] - [0.0, drop, 0.0]
    out = blender.blend(decoded).astype(np.float64)
    moved = out - v0

    chin = np.setdiff1d(np.flatnonzero(v0[:, 1] < v0[mouth, 1].min()), blender.constrained)
    assert len(chin) >= 2
    assert np.all(moved[chin, 1] < -0.5 * drop) and np.all(moved[chin, 1] > -1.1 * drop)
    np.testing.assert_allclose(moved[mouth], decoded["mouth"] - v0[mouth], atol=1e-4)
    np.testing.assert_allclose(out[demo.region_vertices["eyes"]], v0[demo.region_vertices["eyes"]], atol=1e-4)
    # Smoothly: on the band the displacement over the basis fit is harmonic and bounded by the residual.
    fit = blender.shape(blender.fit_weights(decoded))
    d = out - fit
    assert np.abs((cotangent_laplacian(v0, demo.triangles) @ d)[blender.free]).max() < 1e-3
    assert np.abs(d[blender.free]).max() <= np.abs(d[blender.constrained]).max() + 1e-4
    # The top of the head, far from the mouth, barely moves.
    top = v0[:, 1] > v0[demo.region_vertices["eyes"], 1].max()
    assert np.abs(moved[top]).max() < 0.05 * drop


def test_blend_factorises_once_and_only_back_substitutes_per_frame(demo, monkeypatch):
    """What keeps blend() cheap (~50 us on the demo head): the Laplacian, the band and the LU factorisation
    are built once, in the constructor; a frame is one back-substitution.  Counted, not timed (SPEC §8)."""
    import scipy.sparse.linalg as spla

    import facerig.compose.meshblend as meshblend

    calls: Counter[str] = Counter()

    def counted(name, fn):
        def wrapper(*args, **kwargs):
            calls[name] += 1
            return fn(*args, **kwargs)
        return wrapper

    for name in ("splu", "spilu", "factorized", "spsolve"):  # every way to factorise a sparse matrix
        monkeypatch.setattr(spla, name, counted(name, getattr(spla, name)))
    for name in ("solve", "pinv", "lstsq", "inv"):
        monkeypatch.setattr(np.linalg, name, counted(name, getattr(np.linalg, name)))
    for name in ("cotangent_laplacian", "uniform_laplacian", "edge_distance"):
        monkeypatch.setattr(meshblend, name, counted(name, getattr(meshblend, name)))

    blender = GeometryBlender.from_head(demo)
    assert calls["splu"] == 1 and calls["cotangent_laplacian"] == 1  # the spies see the constructor's work
    built = dict(calls)

    class CountingLU:  # the per-frame solve, counted
        def __init__(self, lu):
            self.lu, self.solves = lu, 0

        def solve(self, rhs):
            self.solves += 1
            return self.lu.solve(rhs)

    lu = blender._lu = CountingLU(blender._lu)
    rng = np.random.default_rng(3)
    for _ in range(30):
        decoded = _decoded(demo.vertices + rng.normal(0, 0.5, demo.vertices.shape), demo.region_vertices)
        blender.blend(decoded)
    assert dict(calls) == built, "blend() factorised, solved densely or rebuilt the Laplacian per frame"
    assert lu.solves == 30


# ------------------------------------------------------------------------------------ (e) bad input


def test_blend_names_what_is_wrong(grid):
    v, t, regions = grid
    blender = GeometryBlender(v, t, None, regions)
    good = _decoded(v, regions)
    with pytest.raises(ValueError, match="region 'right' is missing"):
        blender.blend({"left": good["left"]})
    with pytest.raises(ValueError, match="unknown region 'nose'.*left, right"):
        blender.blend({**good, "nose": good["left"]})
    with pytest.raises(ValueError, match=rf"region 'left' vertices must be \({len(regions['left'])}, 3\)"):
        blender.blend({**good, "left": good["left"][:-1]})
    bad = good["right"].copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="region 'right' vertices contain NaN"):
        blender.blend({**good, "right": bad})
    with pytest.raises(ValueError, match="fit_weights: expected a dict"):
        blender.fit_weights(list(good.values()))
    with pytest.raises(ValueError, match=r"weights must be \(0,\)"):
        blender.shape(np.zeros(2))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"basis": np.zeros((2, 5, 3))}, r"basis must be \(K, 961, 3\), got \(2, 5, 3\)"),
        ({"regions": {"left": np.array([0, 1, 961])}}, "region 'left': vertex indices must lie in 0..960"),
        ({"regions": {"left": np.array([], np.int64)}}, "region 'left' has no vertices"),
        ({"regions": {"left": np.array([4, 5, 4])}}, "region 'left': a vertex index appears twice"),
        ({"regions": {"left": np.array([0.5, 1.0])}}, "region 'left': vertex indices must be a 1-D integer"),
        ({"band": 0.0}, "band must be a positive distance"),
        ({"ridge": -1.0}, "ridge must be a finite number >= 0"),
        ({"laplacian": "mean"}, "laplacian must be one of cotangent, uniform"),
        ({"triangles": np.array([[0, 1, 5000]])}, "triangles must hold vertex ids in 0..960"),
    ],
)
def test_constructor_names_what_is_wrong(grid, change, message):
    v, t, regions = grid
    kwargs = {"vertices": v, "triangles": t, "basis": None, "regions": regions, **change}
    with pytest.raises(ValueError, match=message):
        GeometryBlender(**kwargs)
