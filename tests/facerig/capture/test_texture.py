"""Single-view unwrap: a frame rendered by the project's own renderer unwraps back to its texture."""

import numpy as np
import pytest

from facerig.capture.camera import pinhole_from_spec
from facerig.capture.texture import TextureAccumulator, UVMap, unwrap
from facerig.head import demo_head_path, load_head
from facerig.render.renderer import Renderer


@pytest.mark.gl
def test_unwrap_recovers_the_texture_of_a_rendered_frame(gl_context):
    head = load_head(demo_head_path())
    size = 256
    r = Renderer(head.triangles, head.uvs, head.spec.camera, (size, size), samples=0, ctx=gl_context)
    r.program["ambient"].value = 1.0  # unlit: pixels are texture colours
    r.set_texture(head.texture)
    frame = r.render(head.vertices).astype(np.float64) / 255
    r.release()
    cam = pinhole_from_spec(head.spec.camera, size, size)
    verts_cam = cam.to_camera(head.vertices.astype(np.float64))
    uvmap = UVMap.build(head.triangles, head.uvs, 128)
    tex, w = unwrap(frame, verts_cam, head.triangles, cam, uvmap)
    truth = np.asarray(
        __import__("PIL.Image", fromlist=["Image"]).fromarray(head.texture).resize((128, 128), 2), np.float64
    ) / 255
    good = w > 0.5
    assert good.mean() > 0.4  # a frontal view sees most of the face at a steep angle
    mae = np.abs(tex[good] - truth[good]).mean()
    assert mae < 0.03, mae
    # Back-facing or hidden texels get weight 0: turn the head away and the far side disappears.
    turned = verts_cam.copy()
    turned[:, 0] *= -1  # mirror: every triangle now faces away from the camera
    _, w2 = unwrap(frame, turned, head.triangles, cam, uvmap)
    assert (w2 > 0).mean() < 0.01
    acc = TextureAccumulator(128)
    acc.add(tex, w)
    out = acc.result(uvmap.covered)
    assert out.shape == (128, 128, 3) and np.isfinite(out).all()
    assert np.abs(out[good] - tex[good]).max() < 1e-9


def test_unwrap_roi_matches_the_full_unwrap():
    head = load_head(demo_head_path())
    from facerig.capture.camera import PinholeCamera

    cam = PinholeCamera.from_fov(200, 200, 30)
    verts = head.vertices.astype(np.float64) * np.array([1, -1, -1]) + np.array([0, 0, 600.0])
    frame = np.random.default_rng(0).random((200, 200, 3))
    uvmap = UVMap.build(head.triangles, head.uvs, 64)
    full, wf = unwrap(frame, verts, head.triangles, cam, uvmap)
    roi = (10, 12, 30, 20)
    part, wp = unwrap(frame, verts, head.triangles, cam, uvmap, roi=roi)
    np.testing.assert_allclose(part, full[12:32, 10:40])
    np.testing.assert_allclose(wp, wf[12:32, 10:40])
