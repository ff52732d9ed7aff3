"""The renderer: a textured, lit head mesh drawn offscreen with moderngl, read back as RGB.

It knows the mesh, the texture and the camera, nothing about regions or latents.  The projection is
flipped vertically so the framebuffer's first row is the image's top row: ``read`` then returns pixels
in stream order without a flip copy.

The head pose (yaw, pitch, roll) is a model matrix: a rotation about the head's centre
(:func:`head_pivot`), applied in the vertex shader, so the vertices handed to ``draw`` (and the mesh
stream) stay in the head's own frame.  The light stays fixed to the camera, so a turned head is shaded
as a real one is.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from facerig.geom.mesh import vertex_normals
from facerig.geom.projection import look_at, perspective
from facerig.head import CameraSpec
from facerig.render.gl import create_context, renderer_name
from facerig.wire.pose import head_rotation

T = TypeVar("T")

PIVOT_DEPTH_SHARE = 0.7  # the pivot sits this share of the mesh's width behind its front-most point

VERTEX_SHADER = """
#version 330
uniform mat4 mvp;
uniform mat4 model_view;
in vec3 in_position;
in vec3 in_normal;
in vec2 in_uv;
out vec3 v_normal;
out vec3 v_view_pos;
out vec2 v_uv;
void main() {
    vec4 p = model_view * vec4(in_position, 1.0);
    v_view_pos = p.xyz;
    v_normal = mat3(model_view) * in_normal;
    v_uv = vec2(in_uv.x, 1.0 - in_uv.y);  // texture rows are uploaded top row first
    gl_Position = mvp * vec4(in_position, 1.0);
}
"""

FRAGMENT_SHADER = """
#version 330
uniform sampler2D albedo;
uniform vec3 light_dir;   // in view space, towards the light
uniform float ambient;
in vec3 v_normal;
in vec3 v_view_pos;
in vec2 v_uv;
out vec4 f_color;
void main() {
    vec3 n = normalize(v_normal);
    if (dot(n, -v_view_pos) < 0.0) n = -n;  // two-sided: the face mask has no back
    float diffuse = max(dot(n, normalize(light_dir)), 0.0);
    vec3 c = texture(albedo, v_uv).rgb * (ambient + (1.0 - ambient) * diffuse);
    f_color = vec4(c, 1.0);
}
"""


def head_pivot(vertices: np.ndarray) -> np.ndarray:
    """The head's centre of rotation, in mesh units: the middle of the mesh's bounding box across (x)
    and up (y), and behind its front-most point (z towards the camera) by ``PIVOT_DEPTH_SHARE`` of its
    width, or at its back when the mesh is shallower (a face mask: about where the neck's axis is for a
    face filmed from the front; a whole head: near the middle of the skull)."""
    v = np.asarray(vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    depth = min(hi[2] - lo[2], PIVOT_DEPTH_SHARE * (hi[0] - lo[0]))
    return np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2] - depth])


def pose_matrix(ypr_deg: tuple[float, float, float], pivot: np.ndarray) -> np.ndarray:
    """4x4 model matrix: the head's rotation (:func:`facerig.wire.pose.head_rotation`: yaw + turns the face
    towards the image's right, pitch + up, roll + the top towards the image's right) about ``pivot``."""
    m = np.eye(4)
    rot = head_rotation(*ypr_deg)
    m[:3, :3] = rot
    m[:3, 3] = pivot - rot @ pivot
    return m


def _current(method: Callable[..., T]) -> Callable[..., T]:
    """Run a Renderer method with its own GL context current.  GL calls go to whichever context is
    current in the thread, so without this two renderers in one thread (two servers, a server and a
    figure script) write into each other's textures and framebuffers.

    The context is made current and left so (moderngl's ``with ctx:`` would also restore the previous
    one on exit, which does not nest: an inner exit leaves no context current)."""

    @functools.wraps(method)
    def run(self: Renderer, *args: Any, **kwargs: Any) -> T:
        self.ctx.__enter__()
        return method(self, *args, **kwargs)

    return run


class Renderer:
    """Draws one mesh with one texture from the head's camera into an offscreen framebuffer."""

    def __init__(
        self,
        triangles: np.ndarray,
        uvs: np.ndarray,
        camera: CameraSpec,
        size: tuple[int, int] = (512, 512),
        samples: int = 4,
        background: tuple[float, float, float] = (0.08, 0.08, 0.09),
        ctx=None,
    ) -> None:
        self.ctx = ctx or create_context()
        self.ctx.__enter__()  # current for what follows (a context handed in may not be)
        # The framebuffer bound before us; bound again on release so the context never keeps a deleted
        # framebuffer bound (creating the next framebuffer would then fail with GL_INVALID_OPERATION).
        self._previous_fbo = self.ctx.fbo if self.ctx.fbo is not None else self.ctx.detect_framebuffer(0)
        self.width, self.height = size
        self.triangles = np.ascontiguousarray(triangles, dtype=np.int32)
        self.vertex_count = len(uvs)
        self.background = background
        ctx = self.ctx
        self.program = ctx.program(vertex_shader=VERTEX_SHADER, fragment_shader=FRAGMENT_SHADER)
        self.vbo = ctx.buffer(reserve=self.vertex_count * 24, dynamic=True)
        self.uvbo = ctx.buffer(np.ascontiguousarray(uvs, dtype=np.float32).tobytes())
        self.ibo = ctx.buffer(self.triangles.tobytes())
        self.vao = ctx.vertex_array(
            self.program,
            [(self.vbo, "3f 3f", "in_position", "in_normal"), (self.uvbo, "2f", "in_uv")],
            index_buffer=self.ibo,
            index_element_size=4,
        )
        samples = min(samples, ctx.max_samples) if samples > 1 else 0
        self.samples = samples
        self.fbo = ctx.simple_framebuffer((self.width, self.height), components=4, samples=samples)
        self.resolve = (
            ctx.simple_framebuffer((self.width, self.height), components=4) if samples else self.fbo
        )
        self._pixels = np.empty((self.height, self.width, 3), np.uint8)
        self.texture = None
        self._model = np.eye(4)
        self.set_camera(camera)
        self.program["light_dir"].value = (0.25, 0.45, 1.0)
        self.program["ambient"].value = 0.55

    @property
    def gl_renderer(self) -> str:
        return renderer_name(self.ctx)

    @_current
    def set_camera(self, camera: CameraSpec) -> None:
        self._view = look_at(np.array(camera.position, float), np.array(camera.target, float),
                             np.array(camera.up, float))
        flip = np.diag([1.0, -1.0, 1.0, 1.0])  # first framebuffer row = top of the image
        self._proj = flip @ perspective(camera.fov_y_deg, self.width / self.height, camera.near, camera.far)
        self._write_matrices()

    def _write_matrices(self) -> None:
        model_view = self._view @ self._model
        self.program["mvp"].write((self._proj @ model_view).T.astype("f4").tobytes())
        self.program["model_view"].write(model_view.T.astype("f4").tobytes())

    @_current
    def set_texture(self, texture: np.ndarray) -> None:
        """Upload an (H, W, 3) uint8 texture, top row first; re-uses the GL texture when sizes match."""
        h, w = texture.shape[:2]
        data = np.ascontiguousarray(texture[..., :3], dtype=np.uint8)
        if self.texture is None or self.texture.size != (w, h):
            if self.texture is not None:
                self.texture.release()
            self.texture = self.ctx.texture((w, h), 3, data)
            self.texture.build_mipmaps()
            self.texture.filter = (self.ctx.LINEAR_MIPMAP_LINEAR, self.ctx.LINEAR)
            self.texture.repeat_x = self.texture.repeat_y = False
        else:
            self.texture.write(data)
            self.texture.build_mipmaps()

    def set_texture_region(self, texture: np.ndarray, roi: tuple[int, int, int, int]) -> None:
        """Upload only ``roi`` (x, y, w, h) of the full texture: the regions change, the rest does not."""
        x, y, w, h = roi
        self.set_texture_patch(texture[y : y + h, x : x + w], x, y)

    @_current
    def set_texture_patch(self, texels: np.ndarray, x: int, y: int) -> None:
        """Upload an (h, w, 3) uint8 patch with its top-left corner at texel (x, y); mipmaps wait for
        :meth:`finish_texture`, so several patches share one rebuild."""
        h, w = texels.shape[:2]
        data = np.ascontiguousarray(texels[..., :3], dtype=np.uint8)
        self.texture.write(data, viewport=(x, y, w, h))

    @_current
    def finish_texture(self) -> None:
        self.texture.build_mipmaps()

    @_current
    def draw(self, vertices: np.ndarray, model: np.ndarray | None = None) -> None:
        """Draw ``vertices`` (V, 3) with the current texture into the framebuffer (no readback yet).

        ``model`` (4x4, e.g. :func:`pose_matrix`) places the mesh; None keeps the last one (identity at first).
        """
        if self.texture is None:
            raise RuntimeError("set_texture() must be called before render()")
        if model is not None and not np.array_equal(model, self._model):
            self._model = np.array(model, np.float64)
            self._write_matrices()
        v = np.asarray(vertices, dtype=np.float32)
        interleaved = np.concatenate([v, vertex_normals(v, self.triangles, np.float32)], axis=1)
        self.vbo.write(np.ascontiguousarray(interleaved, dtype=np.float32).tobytes())
        self.fbo.use()
        self.fbo.clear(*self.background, 1.0)
        self.ctx.enable(self.ctx.DEPTH_TEST)
        self.texture.use(0)
        self.program["albedo"].value = 0
        self.vao.render()
        # Wait for the rasteriser here, so a timing of draw() is the rendering and one of read() the
        # resolve and copy (the readback would wait for it anyway: no throughput is lost).
        self.ctx.finish()

    @_current
    def read(self, out: np.ndarray | None = None) -> np.ndarray:
        """Resolve (MSAA) and read the last drawn frame -> (H, W, 3) uint8, top row first.

        The returned array is reused by the next call unless ``out`` is given.
        """
        if self.samples:
            self.ctx.copy_framebuffer(self.resolve, self.fbo)
        target = self._pixels if out is None else out
        self.resolve.read_into(target, components=3, alignment=1)
        return target

    def render(self, vertices: np.ndarray, out: np.ndarray | None = None,
               model: np.ndarray | None = None) -> np.ndarray:
        """:meth:`draw` then :meth:`read`: ``vertices`` (V, 3) -> (H, W, 3) uint8, top row first."""
        self.draw(vertices, model)
        return self.read(out)

    @_current
    def release(self) -> None:
        self._previous_fbo.use()
        for obj in (self.vao, self.vbo, self.uvbo, self.ibo, self.fbo, self.texture):
            if obj is not None:
                obj.release()
        if self.resolve is not self.fbo:
            self.resolve.release()
