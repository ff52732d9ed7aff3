"""The head pose: a control (bounded, smoothed, mixed, never a region) and a model matrix in the renderer
(a rotation about the head's centre: the picture moves the way the pose says, identity changes nothing)."""

import numpy as np
import pytest

from facerig.control.mixer import MixerConfig
from facerig.control.state import HEAD, ControlEvent, ControlState, SmoothingConfig
from facerig.head import demo_head_path, load_head
from facerig.render.renderer import Renderer, head_pivot, pose_matrix

BOUNDS = {"eyes": [[-4, 4], [-4, 4]], "mouth": [[-4, 4], [-4, 4]]}


def yaw_pitch_roll(source, y, p, r):
    return ControlEvent(source, ((HEAD, 0, y), (HEAD, 1, p), (HEAD, 2, r)))


def test_the_head_pose_is_bounded_and_never_a_region():
    cs = ControlState(BOUNDS, SmoothingConfig(time_constant=0), mixer=MixerConfig(gain={"osc": 0.5}))
    assert cs.region_dims == {"eyes": 2, "mouth": 2}
    cs.apply(yaw_pitch_roll("osc", 90.0, -12.5, -31.0))
    snap = cs.snapshot()
    assert snap.head == pytest.approx((45.0, -12.5, -30.0))  # clamped; source gains are for latents only
    assert set(snap.latents) == set(snap.targets) == {"eyes", "mouth"}
    with pytest.raises(ValueError, match="head pose"):
        ControlState({"head": [[-1, 1]]})


def test_the_head_pose_is_smoothed_like_the_latents_and_mixed_by_priority():
    t = [0.0]
    cs = ControlState(BOUNDS, SmoothingConfig(time_constant=0.1), clock=lambda: t[0],
                      mixer=MixerConfig(mode="priority", priority=("vmc", "osc")))
    cs.snapshot()
    cs.apply(yaw_pitch_roll("osc", 30.0, 0.0, 0.0))
    t[0] = 1 / 30
    first = cs.snapshot().head[0]
    assert 0 < first < 30  # on its way, not there at once
    for i in range(2, 200):
        t[0] = i / 30
        cs.snapshot()
    assert cs.snapshot().head[0] == 30.0  # and lands exactly (the filter's snap)
    cs.apply(yaw_pitch_roll("vmc", -10.0, 0.0, 0.0))
    cs.apply(yaw_pitch_roll("osc", 20.0, 0.0, 0.0))  # a lower-priority source speaks too
    cs.set_smoothing(0)
    assert cs.snapshot().head[0] == -10.0 and cs.mixer_status()["holders"][HEAD] == "vmc"


def test_the_renderer_turns_the_head_about_its_centre(gl_context):
    head = load_head(demo_head_path())  # a face with depth: the nose leads the turn
    pivot = head_pivot(head.vertices)
    lo, hi = head.vertices.min(0), head.vertices.max(0)
    assert lo[2] <= pivot[2] < hi[2] and np.allclose(pivot[:2], (lo[:2] + hi[:2]) / 2)
    m = pose_matrix((0.0, 0.0, 0.0), pivot)
    assert np.allclose(m, np.eye(4))
    turned = pose_matrix((30.0, 0.0, 0.0), pivot)
    assert np.allclose(turned @ [*pivot, 1.0], [*pivot, 1.0])  # the pivot stays where it is
    r = Renderer(head.triangles, head.uvs, head.spec.camera, (64, 64), samples=0, ctx=gl_context)
    r.set_texture(head.texture)
    still = r.render(head.vertices).copy()
    assert np.array_equal(r.render(head.vertices, model=m), still)
    bg = np.array(r.background) * 255

    def centre_x(img):
        covered = np.abs(img.astype(float) - bg).sum(-1) > 10
        return np.nonzero(covered)[1].mean()

    right = r.render(head.vertices, model=turned).copy()
    left = r.render(head.vertices, model=pose_matrix((-30.0, 0.0, 0.0), pivot)).copy()
    assert centre_x(right) > centre_x(still) > centre_x(left)  # yaw + turns the face to the image's right
    up = r.render(head.vertices, model=pose_matrix((0.0, 20.0, 0.0), pivot)).copy()
    assert np.abs(up.astype(int) - still).sum() > 1000
    assert np.array_equal(r.render(head.vertices), up)  # None keeps the last pose
    assert gl_context.error == "GL_NO_ERROR"
    r.release()
