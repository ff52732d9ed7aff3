"""Renderer on a real headless EGL context: the textured head appears, top row first."""

import numpy as np

from facerig.geom.projection import look_at, perspective
from facerig.head import CameraSpec, demo_head_path, load_head
from facerig.render.renderer import Renderer


def test_matrices_project_the_target_to_the_centre():
    view = look_at(np.array([0.0, 0, 10]), np.zeros(3), np.array([0.0, 1, 0]))
    proj = perspective(30, 1.0, 1, 100)
    p = proj @ view @ np.array([0, 0, 0, 1.0])
    assert np.allclose(p[:2] / p[3], 0)
    top = proj @ view @ np.array([0, 1, 0, 1.0])
    assert top[1] / top[3] > 0  # +y is up


def test_renders_the_synthetic_head(synthetic_head, gl_context):
    head = load_head(synthetic_head)
    r = Renderer(head.triangles, head.uvs, head.spec.camera, (128, 96), samples=4, ctx=gl_context)
    assert gl_context.error == "GL_NO_ERROR"
    r.set_texture(head.texture)
    img = r.render(head.vertices)
    assert img.shape == (96, 128, 3) and img.dtype == np.uint8
    bg = np.array(r.background) * 255
    covered = np.abs(img.astype(float) - bg).sum(-1) > 10
    assert 0.2 < covered.mean() < 0.95  # the head fills a good part of the frame, not all of it
    # The texture is redder at the top (v=1) than the bottom: the first row of the image is the top.
    rows = np.flatnonzero(covered.any(1))
    top, bottom = img[rows[2], 64].astype(int), img[rows[-3], 64].astype(int)
    assert top[0] > bottom[0]  # red = 0.8 - 0.2 * row/128: the top rows of the PNG are redder
    assert gl_context.error == "GL_NO_ERROR"
    r.release()


def test_moving_vertices_moves_pixels(synthetic_head, gl_context):
    head = load_head(synthetic_head)
    r = Renderer(head.triangles, head.uvs, CameraSpec(**vars(head.spec.camera)), (64, 64), samples=0,
                 ctx=gl_context)
    r.set_texture(head.texture)
    a = r.render(head.vertices).copy()
    shifted = head.vertices + np.array([15.0, 0, 0], np.float32)
    b = r.render(shifted)
    assert np.abs(a.astype(int) - b).sum() > 1000
    r.release()


def test_renderers_can_come_and_go_on_one_context(synthetic_head, gl_context):
    head = load_head(synthetic_head)
    for samples in (0, 4, 0, 4):
        r = Renderer(head.triangles, head.uvs, head.spec.camera, (32, 32), samples=samples, ctx=gl_context)
        r.set_texture(head.texture)
        r.render(head.vertices)
        r.release()
        assert gl_context.error == "GL_NO_ERROR"


def test_two_renderers_in_one_thread_keep_to_their_own_context():
    """GL calls go to the thread's current context: each renderer must make its own current."""
    head = load_head(demo_head_path())
    v = head.vertices.astype(np.float32)
    r1 = Renderer(head.triangles, head.uvs, head.spec.camera, (64, 64), background=(1, 0, 0))
    r1.set_texture(head.texture)
    first = r1.render(v).copy()
    r2 = Renderer(head.triangles, head.uvs, head.spec.camera, (64, 64), background=(0, 0, 1))
    r2.set_texture(head.texture)
    second = r2.render(v).copy()
    r1.set_texture(np.zeros_like(head.texture))  # r2's context was current until now
    assert not np.array_equal(r1.render(v), first)  # r1's own texture changed ...
    assert np.array_equal(r2.render(v), second)  # ... and r2's did not
    assert tuple(r1.render(v)[0, 0]) == (255, 0, 0) and tuple(r2.read()[0, 0]) == (0, 0, 255)
    r1.release()
    r2.release()
