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

SHADING_MODES = ("lambert", "relative", "none")  # the fragment shader's ``shading`` values, in order
PIVOT_DEPTH_SHARE = 0.7  # the pivot sits this share of the mesh's width behind its front-most point

VERTEX_SHADER = """
#version 330
uniform mat4 mvp;
uniform mat4 model_view;
uniform mat4 view;
in vec3 in_position;
in vec3 in_normal;
in vec3 in_rest_normal;  // the neutral mesh's normal (relative shading)
in vec2 in_uv;
in float in_border;       // distance from the mesh's outer border (mesh units): the plate's feather
out vec3 v_normal;
out vec3 v_rest_normal;
out vec3 v_view_pos;
out vec2 v_uv;
out float v_border;
void main() {
    vec4 p = model_view * vec4(in_position, 1.0);
    v_view_pos = p.xyz;
    v_border = in_border;
    v_normal = mat3(model_view) * in_normal;
    v_rest_normal = mat3(view) * in_rest_normal;  // the head unposed, as it was captured
    v_uv = vec2(in_uv.x, 1.0 - in_uv.y);  // texture rows are uploaded top row first
    gl_Position = mvp * vec4(in_position, 1.0);
}
"""

FRAGMENT_SHADER = """
#version 330
uniform sampler2D albedo;
uniform vec3 light_dir;   // in view space, towards the light
uniform float ambient;
uniform float feather;    // > 0: alpha ramps from 0 at the outer border to 1 this far in (over a plate)
uniform int shading;      // 0: lambert; 1: relative to the neutral mesh's own (the texture's light); 2: none
in vec3 v_normal;
in vec3 v_rest_normal;
in vec3 v_view_pos;
in vec2 v_uv;
in float v_border;
out vec4 f_color;
float lambert(vec3 n) {
    if (dot(n, -v_view_pos) < 0.0) n = -n;  // two-sided: the face mask has no back
    return ambient + (1.0 - ambient) * max(dot(n, normalize(light_dir)), 0.0);
}
void main() {
    float shade = 1.0;
    if (shading == 0) {
        shade = lambert(normalize(v_normal));
    } else if (shading == 1) {
        shade = clamp(lambert(normalize(v_normal)) / max(lambert(normalize(v_rest_normal)), 1e-3), 0.0, 2.0);
    }
    vec3 c = texture(albedo, v_uv).rgb * shade;
    float alpha = feather > 0.0 ? smoothstep(0.0, feather, v_border) : 1.0;
    f_color = vec4(c * alpha, alpha);  // premultiplied: the plate goes under it after the resolve
}
"""

# The plate: one triangle that covers the viewport, the image's top row at the framebuffer's first row
# (as the face's flipped projection puts it).  It is drawn *under* the resolved face (blend: destination
# + (1 - destination alpha) x plate), so it runs once per pixel, not per MSAA sample, and MSAA's partial
# coverage at the face's edge composites as the alpha it is.
PLATE_VERTEX_SHADER = """
#version 330
out vec2 v_uv;
void main() {
    vec2 p = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));  // (0,0) (2,0) (0,2)
    v_uv = p;
    gl_Position = vec4(p * 2.0 - 1.0, 0.0, 1.0);
}
"""

PLATE_FRAGMENT_SHADER = """
#version 330
uniform sampler2D plate;
in vec2 v_uv;
out vec4 f_color;
void main() {
    f_color = vec4(texture(plate, v_uv).rgb, 1.0);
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
        # Per-vertex distance from the outer border: only read while a plate is set (feather > 0); and the
        # neutral mesh's normals, only read by the relative shading (set_shading).
        self.borderbo = ctx.buffer(np.zeros(self.vertex_count, np.float32).tobytes())
        self.restbo = ctx.buffer(np.tile(np.float32([0.0, 0.0, 1.0]), self.vertex_count).tobytes())
        self.vao = ctx.vertex_array(
            self.program,
            [(self.vbo, "3f 3f", "in_position", "in_normal"), (self.uvbo, "2f", "in_uv"),
             (self.borderbo, "1f", "in_border"), (self.restbo, "3f", "in_rest_normal")],
            index_buffer=self.ibo,
            index_element_size=4,
        )
        self.plate = None  # the background texture (set_plate), drawn before the face
        self.plate_program = None
        self.plate_vao = None
        self.program["feather"].value = 0.0
        self._has_border = False
        self.shading = "lambert"
        self.program["shading"].value = 0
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
        self.program["view"].write(self._view.T.astype("f4").tobytes())

    @_current
    def set_shading(self, mode: str, rest_vertices: np.ndarray | None = None) -> None:
        """How the texture is lit.  ``lambert`` (the default): ambient plus diffuse from a light fixed to
        the camera.  ``relative``: the texture is taken to hold the light it was captured in (a captured
        head's does), so a vertex is shaded by how much its lambert term changed from the neutral mesh
        ``rest_vertices`` (the neutral face renders exactly as its texture; a turned head or an opening
        jaw is shaded by the change): what matches the face to its own plate.  ``none``: the texture as it is."""
        if mode not in SHADING_MODES:
            raise ValueError(f"shading: expected one of {', '.join(SHADING_MODES)}, not {mode!r}")
        if mode == "relative":
            if rest_vertices is None:
                raise ValueError("relative shading needs the neutral mesh (rest_vertices)")
            rest = np.asarray(rest_vertices, dtype=np.float32)
            if rest.shape != (self.vertex_count, 3):
                raise ValueError(f"rest_vertices: expected ({self.vertex_count}, 3), got {rest.shape}")
            normals = vertex_normals(rest, self.triangles, np.float32)
            self.restbo.write(np.ascontiguousarray(normals, dtype=np.float32).tobytes())
        self.shading = mode
        self.program["shading"].value = SHADING_MODES.index(mode)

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
    def set_plate(self, plate: np.ndarray | None, border: np.ndarray | None = None, feather: float = 0.0) -> None:
        """Render over ``plate`` ((H, W, 3) uint8 at the output size, top row first; None: the plain
        background again), the face's outer border feathered into it: ``border`` is each vertex's
        distance from the mesh's outer border (:func:`facerig.render.plate.border_distance`), ``feather``
        the width of the ramp in mesh units (0: a hard edge).  Also the way to change the plate per frame
        (a capture frame): the texture is re-used while the size stays."""
        if plate is None:
            if self.plate is not None:
                self.plate.release()
            self.plate = None
            self.program["feather"].value = 0.0
            return
        data = np.ascontiguousarray(plate[..., :3], dtype=np.uint8)
        if data.shape[:2] != (self.height, self.width):
            raise ValueError(f"plate is {data.shape[1]}x{data.shape[0]}, the output {self.width}x{self.height}: "
                             "fit it first (facerig.render.plate.fit_plate)")
        if self.plate_program is None:
            self.plate_program = self.ctx.program(vertex_shader=PLATE_VERTEX_SHADER,
                                                  fragment_shader=PLATE_FRAGMENT_SHADER)
            self.plate_vao = self.ctx.vertex_array(self.plate_program, [])
        if self.plate is None:
            self.plate = self.ctx.texture((self.width, self.height), 3, data)
            self.plate.filter = (self.ctx.NEAREST, self.ctx.NEAREST)  # one texel per pixel
            self.plate.repeat_x = self.plate.repeat_y = False
        else:
            self.plate.write(data)
        if border is not None:
            b = np.asarray(border, dtype=np.float32)
            if b.shape != (self.vertex_count,):
                raise ValueError(f"border: expected ({self.vertex_count},) distances, got {b.shape}")
            b = np.where(np.isfinite(b), b, np.float32(3.0e38))  # a closed mesh: no border, alpha 1
            self.borderbo.write(np.ascontiguousarray(b).tobytes())
            self._has_border = True
        if feather > 0 and not self._has_border:
            raise ValueError("feather needs the vertices' border distances (border=) at least once")
        self.program["feather"].value = max(0.0, float(feather))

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
        ctx = self.ctx
        self.fbo.use()
        if self.plate is None:
            self.fbo.clear(*self.background, 1.0)
        else:
            self.fbo.clear(0.0, 0.0, 0.0, 0.0)  # nothing yet: the face's premultiplied alpha, then the plate
        ctx.enable(ctx.DEPTH_TEST)
        self.texture.use(0)
        self.program["albedo"].value = 0
        self.vao.render()
        if self.plate is not None:  # resolve now, then the plate under the face, once per pixel
            if self.samples:
                ctx.copy_framebuffer(self.resolve, self.fbo)
            self.resolve.use()
            ctx.disable(ctx.DEPTH_TEST)
            ctx.enable(ctx.BLEND)
            ctx.blend_func = ctx.ONE_MINUS_DST_ALPHA, ctx.ONE
            self.plate.use(1)
            self.plate_program["plate"].value = 1
            self.plate_vao.render(vertices=3)
            ctx.disable(ctx.BLEND)
            ctx.enable(ctx.DEPTH_TEST)
        # Wait for the rasteriser here, so a timing of draw() is the rendering and one of read() the
        # resolve and copy (the readback would wait for it anyway: no throughput is lost).
        self.ctx.finish()

    @_current
    def read(self, out: np.ndarray | None = None) -> np.ndarray:
        """Resolve (MSAA) and read the last drawn frame -> (H, W, 3) uint8, top row first.

        The returned array is reused by the next call unless ``out`` is given.
        """
        if self.samples and self.plate is None:  # with a plate draw() resolved already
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
        for obj in (self.vao, self.vbo, self.uvbo, self.borderbo, self.restbo, self.ibo, self.fbo, self.texture, self.plate,
                    self.plate_vao, self.plate_program):
            if obj is not None:
                obj.release()
        if self.resolve is not self.fbo:
            self.resolve.release()
