"""Model-based face tracking on a synthetic sequence rendered by the project's own rasteriser.

Ground truth: the default template's mean shape and (normalised) deformation basis, the demo head's
texture, a 20-frame pose and coefficient sequence (yaw up to 15 deg, pitch 10, roll 5, a few cm of
translation around 500 mm), rendered with a z-buffer, perspective-correct texture lookup and 2x2
supersampling over a structured background.  Landmarks are the projected vertices plus Gaussian noise.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from facerig.capture.camera import FRONTAL, PinholeCamera, Pose, axis_angle, rodrigues
from facerig.capture.template import Template
from facerig.capture.tracking import (
    DeformableModel,
    FaceTracker,
    TrackingWeights,
    TrackResult,
    _pose_jacobian,
    _projection_jacobian,
    initial_pose,
)
from facerig.geom.raster import rasterize
from facerig.head import demo_head_path, load_head

N_FRAMES = 20


def render(verts_cam, triangles, uvs, texture, camera, background, ss=2):
    """Textured mesh (camera coordinates) -> (H, W, 3) image in [0, 1]."""
    w, h = camera.width * ss, camera.height * ss
    uv = camera.project_camera(verts_cam) * ss
    p = verts_cam[triangles]
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    front = np.flatnonzero(np.einsum("ij,ij->i", normal, p.mean(1)) < 0)
    ids, bary = rasterize(uv[triangles[front]], w, h, depth=-verts_cam[triangles[front], 2])
    covered = ids >= 0
    tri = triangles[front[ids[covered]]]
    b = bary[covered] / verts_cam[tri, 2]  # perspective-correct weights
    b /= b.sum(1, keepdims=True)
    tc = np.einsum("nj,njd->nd", b, uvs[tri].astype(np.float64))
    th, tw = texture.shape[:2]
    x, y = tc[:, 0] * tw - 0.5, (1.0 - tc[:, 1]) * th - 0.5  # v up
    x0 = np.clip(np.floor(x).astype(int), 0, tw - 2)
    y0 = np.clip(np.floor(y).astype(int), 0, th - 2)
    ax, ay = np.clip(x - x0, 0, 1)[:, None], np.clip(y - y0, 0, 1)[:, None]
    t = texture
    colour = (t[y0, x0] * (1 - ax) + t[y0, x0 + 1] * ax) * (1 - ay) + (t[y0 + 1, x0] * (1 - ax) + t[y0 + 1, x0 + 1] * ax) * ay
    img = np.repeat(np.repeat(background, ss, 0), ss, 1)
    img[covered] = colour
    return img.reshape(camera.height, ss, camera.width, ss, 3).mean((1, 3))


@pytest.fixture(scope="module")
def scene():
    tpl = Template.default()
    norms = np.linalg.norm(tpl.basis, axis=(1, 2))
    basis = tpl.basis / norms[:, None, None]  # unit modes; stddev carries their size
    stddev = norms
    texture = load_head(demo_head_path()).texture.astype(np.float64) / 255.0
    camera = PinholeCamera.from_fov(256, 256, 30)
    f = np.linspace(0.0, 1.0, N_FRAMES)
    yaw, pitch, roll = np.radians(15) * np.sin(2 * np.pi * f), np.radians(10) * np.sin(1.5 * np.pi * f), np.radians(5) * np.sin(np.pi * f)
    trans = np.stack([30 * np.sin(np.pi * f), -15 * np.sin(2 * np.pi * f), 500 + 40 * np.sin(np.pi * f)], 1)
    poses = [Pose(axis_angle(FRONTAL @ rodrigues([pitch[i], yaw[i], roll[i]])), trans[i]) for i in range(N_FRAMES)]
    amp = np.array([1.5, 1.5, 1.2, 1.2, 1.0, 0.0])
    coeffs = np.stack([stddev[k] * amp[k] * np.sin(np.pi * f * (1 + 0.5 * k) + k) for k in range(len(basis))], 1)
    coeffs[0] = 0.0  # the first frame is neutral
    yy, xx = np.mgrid[0:256, 0:256] / 256.0
    background = np.stack([0.4 + 0.2 * np.sin(9 * xx + 3 * yy), 0.45 + 0.15 * np.cos(7 * yy),
                           0.5 + 0.1 * np.sin(5 * (xx + yy))], 2)
    verts = [p.apply(tpl.vertices + np.tensordot(c, basis, axes=1)) for p, c in zip(poses, coeffs, strict=True)]
    frames = [render(v, tpl.triangles, tpl.uvs, texture, camera, background) for v in verts]
    return dict(tpl=tpl, basis=basis, stddev=stddev, camera=camera, poses=poses, coeffs=coeffs,
                verts=verts, frames=frames)


def rotation_error_deg(a: Pose, b: Pose) -> float:
    return math.degrees(float(np.linalg.norm(axis_angle(a.matrix @ b.matrix.T))))


def landmarks(scene, i, noise, rng):
    v = scene["verts"][i]
    return scene["camera"].project_camera(v) + rng.normal(0.0, noise, (len(v), 2))


def make_tracker(scene, **weights) -> FaceTracker:
    tpl = scene["tpl"]
    return FaceTracker(tpl.vertices, scene["basis"], scene["stddev"], tpl.triangles, scene["camera"],
                       TrackingWeights(**weights))


def run_sequence(scene, noise, seed=1, **weights):
    rng = np.random.default_rng(seed)
    tracker = make_tracker(scene, **weights)
    results = [tracker.track(fr, landmarks(scene, i, noise, rng)) for i, fr in enumerate(scene["frames"])]
    assert all(r.ok for r in results), [r.reason for r in results if not r.ok]
    rot = np.array([rotation_error_deg(r.pose, p) for r, p in zip(results, scene["poses"], strict=True)])
    trans = np.array([np.linalg.norm(r.pose.translation - p.translation) for r, p in zip(results, scene["poses"], strict=True)])
    vert = np.array([np.sqrt(np.mean(np.sum((r.vertices - v) ** 2, 1))) for r, v in zip(results, scene["verts"], strict=True)])
    coeffs = np.array([r.coeffs for r in results])
    dshape = np.tensordot(coeffs - scene["coeffs"], scene["basis"], axes=1)  # (F, V, 3) deformation error
    return dict(results=results, rot=rot, trans=trans, vert=vert, coeffs=coeffs,
                shape=float(np.sqrt(np.mean(np.sum(dshape**2, axis=2)))),
                coeff_rms=float(np.sqrt(np.mean((coeffs[:, :5] - scene["coeffs"][:, :5]) ** 2))))


# =======================================================================================================
def test_rendered_frames_show_the_moving_face(scene):
    first, later = scene["frames"][0], scene["frames"][5]
    assert first.shape == (256, 256, 3) and 0.0 <= first.min() and first.max() <= 1.0
    # The face (skin: red above blue) covers a head-sized region, and it moves.
    skin = (first[..., 0] - first[..., 2]) > 0.15
    assert 0.15 < skin.mean() < 0.45
    assert np.abs(first - later).mean() > 0.02


def test_analytic_jacobians_match_finite_differences():
    cam = PinholeCamera.from_fov(256, 256, 30)
    rng = np.random.default_rng(0)
    a = rng.normal(0, 60, (5, 3))
    t = np.array([10.0, -5.0, 500.0])
    _, g = _projection_jacobian(cam, a + t)
    j = _pose_jacobian(g, a)
    eps = 1e-6
    for p in range(6):
        d = np.zeros(6)
        d[p] = eps
        moved = a @ rodrigues(d[:3]).T + t + d[3:]
        numeric = (cam.project_camera(moved) - cam.project_camera(a + t)) / eps
        np.testing.assert_allclose(j[:, :, p], numeric, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("yaw, pitch, distance", [(0, 0, 500), (35, -20, 450), (-40, 15, 800), (10, 30, 300)])
def test_initial_pose_recovers_a_rigid_pose(scene, yaw, pitch, distance):
    tpl, cam = scene["tpl"], scene["camera"]
    truth = Pose(axis_angle(FRONTAL @ rodrigues(np.radians([pitch, yaw, 5]))), np.array([20.0, -10.0, distance]))
    lm = cam.project_camera(truth.apply(tpl.vertices)) + np.random.default_rng(3).normal(0, 1, (len(tpl.vertices), 2))
    pose = initial_pose(tpl.vertices, lm, cam)
    assert rotation_error_deg(pose, truth) < 0.5
    assert np.linalg.norm(pose.translation - truth.translation) < 0.005 * distance
    assert pose.scale == 1.0
    # A subset of vertices, given either as one row per id or one row per vertex with gaps.
    ids = np.r_[tpl.semantic, np.arange(0, len(tpl.vertices), 7)]
    sub = initial_pose(tpl.vertices, lm[ids], cam, vertex_ids=ids)
    assert rotation_error_deg(sub, truth) < 1.0
    gappy = lm.copy()
    gappy[::2] = np.nan
    assert rotation_error_deg(initial_pose(tpl.vertices, gappy, cam), truth) < 1.0


def test_tracking_recovers_pose_and_coefficients(scene):
    run = run_sequence(scene, noise=1.0)
    print(f"\n1 px landmarks: rotation max {run['rot'].max():.2f} deg, translation max {run['trans'].max():.2f} mm, "
          f"vertex RMS {run['vert'].mean():.2f} mm, coefficient RMS {run['coeff_rms']:.2f}")
    assert run["rot"].max() < 1.0
    assert run["trans"].max() < 5.0
    assert run["vert"].mean() < 1.0
    for k in range(5):  # the sixth mode is almost zero (norm 0.09 mm) and not animated
        assert np.corrcoef(run["coeffs"][1:, k], scene["coeffs"][1:, k])[0, 1] > 0.97
    r = run["results"][-1]
    assert isinstance(r, TrackResult) and r.vertices.shape == (474, 3) and r.coeffs.shape == (6,)
    assert r.landmark_rmse_px < 2.0 and 0.0 < r.intensity_rms < 0.05 and r.iterations >= 1
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.ok = False


def test_intensity_term_helps_with_noisy_landmarks(scene):
    with_img = run_sequence(scene, noise=3.0)
    without = run_sequence(scene, noise=3.0, intensity=0.0)
    print(f"\n3 px landmarks, with / without intensity: rotation mean {with_img['rot'].mean():.3f} / "
          f"{without['rot'].mean():.3f} deg, translation mean {with_img['trans'].mean():.2f} / "
          f"{without['trans'].mean():.2f} mm, vertex RMS {with_img['vert'].mean():.2f} / {without['vert'].mean():.2f} mm, "
          f"deformation RMS {with_img['shape']:.3f} / {without['shape']:.3f} mm, "
          f"coefficient RMS {with_img['coeff_rms']:.2f} / {without['coeff_rms']:.2f}")
    assert with_img["rot"].max() < 1.5 and with_img["trans"].max() < 5.0 and with_img["vert"].mean() < 2.0
    # Rotation and deformation gain consistently (over seeds).  Camera-space vertex error is dominated by
    # the distance, which the intensity term ties to the first frame's landmark-only estimate: no gain.
    assert with_img["rot"].mean() < 0.9 * without["rot"].mean()
    assert with_img["shape"] < 0.7 * without["shape"]
    assert with_img["coeff_rms"] < 0.7 * without["coeff_rms"]


def test_bad_frames_are_flagged_and_tracking_recovers(scene):
    rng = np.random.default_rng(5)
    tracker = make_tracker(scene)
    outcome = {}
    for i, frame in enumerate(scene["frames"]):
        lm = landmarks(scene, i, 1.0, rng)
        if i == 4:
            lm = None
        elif i == 8:
            lm = rng.uniform(0, 256, lm.shape)  # garbage
        elif i == 9:
            lm = lm[rng.permutation(len(lm))]  # right points, wrong vertices
        elif i == 12:
            lm[rng.random(len(lm)) < 0.8] = np.nan  # mostly undetected
        elif i == 15:
            lm[rng.random(len(lm)) < 0.2] = np.nan  # a few undetected: fine
        outcome[i] = tracker.track(frame, lm)
    for i in (4, 8, 9, 12):
        assert not outcome[i].ok and outcome[i].reason, i
    assert "no landmarks" in outcome[4].reason and "RMSE" in outcome[8].reason
    for i in set(range(N_FRAMES)) - {4, 8, 9, 12}:
        r = outcome[i]
        assert r.ok, (i, r.reason)
        assert rotation_error_deg(r.pose, scene["poses"][i]) < 1.0
        assert np.linalg.norm(r.pose.translation - scene["poses"][i].translation) < 5.0


def test_first_frame_with_garbage_is_flagged_and_the_next_initialises(scene):
    rng = np.random.default_rng(6)
    tracker = make_tracker(scene)
    bad = tracker.track(scene["frames"][0], rng.uniform(0, 256, (474, 2)))
    assert not bad.ok and not tracker.has_appearance
    good = tracker.track(scene["frames"][0], landmarks(scene, 0, 1.0, rng))
    assert good.ok and tracker.has_appearance and np.all(good.coeffs == 0)
    assert rotation_error_deg(good.pose, scene["poses"][0]) < 1.0


def test_twenty_modes_warm_started_converge_before_the_iteration_budget(scene):
    """What bounds the per-frame cost with K=20: every warm-started frame converges before the Gauss-Newton
    budget, over at most ``max_samples`` points.  How long that takes is a figure of the capture campaign
    (its seconds per clip), not of a unit test (SPEC §8)."""
    tpl = scene["tpl"]
    rng = np.random.default_rng(7)
    v0 = tpl.vertices
    extra = []
    for _ in range(14):  # smooth random modes on top of the template's six
        centre = v0[rng.integers(len(v0))]
        extra.append(np.exp(-np.sum((v0 - centre) ** 2, 1) / (2 * 30.0**2))[:, None] * rng.normal(0, 1, 3))
    extra = np.array(extra) / np.linalg.norm(extra, axis=(1, 2))[:, None, None]
    basis = np.concatenate([scene["basis"], extra])
    stddev = np.r_[scene["stddev"], np.full(14, 3.0)]
    tracker = FaceTracker(tpl.vertices, basis, stddev, tpl.triangles, scene["camera"])
    iterations = []
    for i, frame in enumerate(scene["frames"]):
        lm = landmarks(scene, i, 1.0, rng)
        r = tracker.track(frame, lm)
        iterations.append(r.iterations)
        assert r.ok and r.coeffs.shape == (20,)
        assert rotation_error_deg(r.pose, scene["poses"][i]) < 1.0
    assert iterations[0] == 0  # the first frame initialises from landmarks and becomes the appearance
    assert all(0 < n < tracker.iterations for n in iterations[1:]), iterations
    assert 0 < len(tracker._samples[0]) <= tracker.max_samples


def test_model_and_argument_checks(scene):
    tpl = scene["tpl"]
    model = DeformableModel.create(tpl.vertices, scene["basis"], scene["stddev"])
    c = np.arange(6, dtype=np.float64)
    np.testing.assert_allclose(model.shape(c), tpl.vertices + np.einsum("k,kvd->vd", c, scene["basis"]))
    flat = DeformableModel.create(tpl.vertices, scene["basis"].reshape(6, -1), None)
    assert flat.basis.shape == (6, 474, 3) and np.all(flat.stddev == 1)
    assert DeformableModel.create(tpl.vertices).shape(None).shape == (474, 3)
    with pytest.raises(ValueError):
        DeformableModel.create(tpl.vertices, scene["basis"], np.ones(5))
    with pytest.raises(ValueError):
        initial_pose(tpl.vertices, np.zeros((10, 2)), scene["camera"])
    tracker = make_tracker(scene)
    with pytest.raises(ValueError):
        tracker.track(scene["frames"][0], np.zeros((10, 2)))
    with pytest.raises(ValueError):
        tracker.track(scene["frames"][0][:100], np.zeros((474, 2)))
    # Without a basis the tracker is a rigid tracker.
    rigid = FaceTracker(tpl.vertices, None, None, tpl.triangles, scene["camera"])
    r = rigid.track(scene["frames"][0], landmarks(scene, 0, 1.0, np.random.default_rng(8)))
    assert r.ok and r.coeffs.shape == (0,)
