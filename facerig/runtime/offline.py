"""``facerig render``: the runtime without a clock.  A parameter track in, a video, frames or meshes out.

The same parts as ``facerig serve`` (:class:`facerig.runtime.server.Server`: the head's models through
the registry, the compositor, the latent-grid cache or exact decoding, the renderer), driven by the
track's own times instead of the wall clock: for each frame the track's latents are applied to a
control state whose clock is the track time (so they are clamped to the model bounds, and smoothed
only when asked), and the frame is rendered from that snapshot.

Output kinds, by ``--out`` (SPEC §1):

- ``.mp4`` / ``.mkv`` / ``.ts``: H.264 (libx264 through PyAV, yuv420p), frames resampled to the output
  fps (latents interpolated linearly between track frames: the paper's latent-space interpolation);
- a folder (an existing one, or a path ending in ``/``): PNG frames ``frame_%05d.png``, the same frames
  as the video; a pattern such as ``shot_%04d.png`` names them itself;
- a pattern such as ``mesh_%04d.obj``: an OBJ sequence (the video's frames), with UVs, one MTL and the
  texture (the neutral face's, or each frame's own with ``obj_textures = "per-frame"``);
- ``.glb``: glTF 2.0 binary, the track's own frames at their own times, as morph targets
  (:func:`facerig.geom.gltf.fit_morph_targets`) with a static texture (glTF has no animated textures).

Everything a user can get wrong about ``--out`` is checked before any work (:func:`check_output`).
"""

from __future__ import annotations

import dataclasses
import io
import logging
import math
import os
import re
import tempfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from facerig.control.state import ControlEvent, ControlSnapshot, ControlState, SmoothingConfig
from facerig.errors import FacerigError
from facerig.head import Head
from facerig.registry import Registry
from facerig.sinks.base import Frame
from facerig.wire.track import Track

log = logging.getLogger(__name__)

VIDEO_FORMATS = {".mp4": "mp4", ".mkv": "matroska", ".ts": "mpegts"}
DEFAULT_FPS = 30.0
PATTERN = re.compile(r"%(0?\d*)d")
KINDS_HELP = ("a .mp4, .mkv or .ts video, a .glb, a folder (ending in /) for PNG frames, or a pattern such as "
              "mesh_%04d.obj (OBJ sequence) or frame_%05d.png")


class RenderError(FacerigError):
    """A render that cannot be done as asked; the message names the file or flag at fault."""


# -- the output ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class OutputSpec:
    """What ``--out`` asks for: ``kind`` is ``video``, ``png``, ``obj`` or ``glb``."""

    kind: str
    path: Path  # the file (video, glb), or the pattern of the sequence's files (png, obj)
    container: str = ""  # PyAV's format name for a video

    def frame_path(self, index: int) -> Path:
        """The sequence's file for frame ``index`` (counted from 0)."""
        return self.path.with_name(self.path.name % index)

    @property
    def folder(self) -> Path:
        return self.path.parent

    @property
    def stem(self) -> str:
        """The sequence's name without its frame number: ``mesh_%04d.obj`` -> ``mesh``."""
        name = PATTERN.sub("", Path(self.path.name).stem).strip("_-. ")
        return name or "frames"


def _pattern(name: str, where: str) -> bool:
    """Whether a file name holds one frame-number field (``%d``, ``%04d``); errors for a broken one."""
    fields = PATTERN.findall(name)
    if not fields:
        return False
    if len(fields) > 1 or "%" in PATTERN.sub("", name.replace("%%", "")):
        raise RenderError(f"--out {where}: a sequence pattern holds exactly one frame number such as %04d")
    return True


def parse_output(out: str | os.PathLike[str]) -> OutputSpec:
    """The output kind from ``--out``, or a RenderError naming what was not understood."""
    text = os.fspath(out)
    if not text:
        raise RenderError(f"--out: empty; expected {KINDS_HELP}")
    path = Path(text)
    suffix = path.suffix.lower()
    if text.endswith(("/", os.sep)):
        return OutputSpec("png", path / "frame_%05d.png")
    if path.is_dir():
        if suffix in VIDEO_FORMATS or suffix in (".glb", ".obj", ".png", ".gltf"):
            raise RenderError(f"--out {text}: is a folder; name a file, or end it with / for PNG frames in it")
        return OutputSpec("png", path / "frame_%05d.png")
    if suffix in VIDEO_FORMATS:
        return OutputSpec("video", path, VIDEO_FORMATS[suffix])
    if suffix == ".glb":
        return OutputSpec("glb", path)
    if suffix in (".obj", ".png"):
        if _pattern(path.name, text):
            return OutputSpec(suffix[1:], path)
        kind = "an OBJ" if suffix == ".obj" else "a PNG"
        raise RenderError(f"--out {text}: {kind} sequence needs a frame-number pattern in the name, such as "
                          f"{path.stem}_%04d{suffix}" + (" (or a folder ending in / for frame_%05d.png)"
                                                         if suffix == ".png" else ""))
    if suffix == ".gltf":
        raise RenderError(f"--out {text}: facerig writes glTF as one binary file; use {path.stem}.glb")
    raise RenderError(f"--out {text}: unknown output kind {suffix or '(no extension)'!r}; expected {KINDS_HELP}")


def _nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_output(spec: OutputSpec) -> None:
    """RenderError now, before any work, when the output's folder cannot be made or written.

    Nothing is left behind: the folder is only made when the first file is written, and the check
    writes and removes a probe file in the nearest folder that exists (``os.access`` says yes to root
    even on a read-only file system).
    """
    folder = spec.folder
    if spec.kind in ("video", "glb") and spec.path.is_dir():
        raise RenderError(f"--out {spec.path}: is a folder; name a file such as {spec.path / ('out.' + spec.kind)}")
    base = _nearest_existing(folder)
    if not base.is_dir():
        raise RenderError(f"--out {spec.path}: cannot make the folder {folder}: {base} is not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".facerig-probe-", dir=base)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise RenderError(f"--out {spec.path}: folder {base} is not writable ({exc.strerror or exc})") from None


# -- the track ----------------------------------------------------------------------------------------
def track_fps(track: Track, fps: float | None) -> float:
    """The output frame rate: ``fps`` when given, else the take header's, else 30."""
    if fps is not None:
        return float(fps)
    header_fps = (track.header or {}).get("fps")
    if isinstance(header_fps, int | float) and not isinstance(header_fps, bool) and 0 < header_fps <= 1000:
        return float(header_fps)
    return DEFAULT_FPS


def check_regions(track: Track, head: Head, dims: Mapping[str, int], where: str) -> None:
    """Every track region must be one of the head's, with its model's number of axes."""
    for name, column in track.latents.items():
        if name not in dims:
            raise RenderError(f"{where}: region {name!r} is not in head {head.spec.name!r} "
                              f"(regions: {', '.join(dims)})")
        if len(column[0]) != dims[name]:
            raise RenderError(f"{where}: region {name!r} has {len(column[0])} latent axes, the head's model "
                              f"has {dims[name]}")
    missing = [n for n in dims if n not in track.latents]
    if missing:
        log.info("the track does not move %s: held at the neutral latent (0)", ", ".join(missing))


def resample(track: Track, fps: float) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Frames at ``fps`` over the track's time span -> (times, {region: (n, D) latents}).

    Latents are interpolated linearly between the track's frames (a track without ``t`` at the same
    fps comes back unchanged).  The first output frame is at the track's first time.
    """
    times = np.asarray(track.times, dtype=np.float64)
    count = int(math.floor((times[-1] - times[0]) * fps + 1e-6)) + 1
    out_t = times[0] + np.arange(count, dtype=np.float64) / fps
    latents = {}
    for name, column in track.latents.items():
        values = np.asarray(column, dtype=np.float64)
        latents[name] = np.stack([np.interp(out_t, times, values[:, k]) for k in range(values.shape[1])], axis=1)
    return out_t, latents


def distinct_times(track: Track) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The track's own frames, keeping the last of frames that share a time (as float32: glTF's
    animation times must increase strictly), times from the first frame's."""
    times = np.asarray(track.times, dtype=np.float64) - track.times[0]
    t32 = times.astype(np.float32)
    keep = np.append(t32[1:] > t32[:-1], True)
    if not keep.all():
        log.info("%d track frames share a time with the next frame; the last of each kept", int((~keep).sum()))
    return times[keep], {n: np.asarray(c, dtype=np.float64)[keep] for n, c in track.latents.items()}


# -- the runtime without a clock ---------------------------------------------------------------------------
class OfflineRuntime:
    """The server's pieces, stepped by the caller: one frame per call, at a time the caller gives.

    ``decode = "grid"`` reads (or builds, once, and caches) the latent grids as ``facerig serve`` does;
    ``"exact"`` decodes every frame with the model.
    """

    def __init__(self, head: Head, size: tuple[int, int] = (512, 512), decode: str = "grid",
                 smoothing: float = 0.0, registry: Registry | None = None, plate: str = "none") -> None:
        from facerig.compose.pipeline import DecodeOptions
        from facerig.runtime.config import EndpointsConfig, ServeConfig
        from facerig.runtime.server import Server

        if decode not in ("grid", "exact"):
            raise RenderError(f"--decode {decode}: expected 'grid' or 'exact'")
        if not (math.isfinite(smoothing) and smoothing >= 0):
            raise RenderError(f"--smoothing {smoothing}: expected a time constant in seconds >= 0")
        off = EndpointsConfig(**{f.name: "none" for f in dataclasses.fields(EndpointsConfig)})
        threads = max(1, min(4, os.cpu_count() or 1))  # one frame at a time: decoding may take every core
        cfg = ServeConfig(show="none", endpoints=off, width=size[0], height=size[1], pipeline_depth=1, plate=plate,
                          decode=DecodeOptions(cache="grid" if decode == "grid" else "none", torch_threads=threads),
                          smoothing=SmoothingConfig(time_constant=smoothing))
        self.decode = decode
        self.server = Server(cfg, head, registry or Registry())
        self._now = 0.0
        bounds = {name: m.latent_bounds for name, m in self.server.models.items()}
        self.control = ControlState(bounds, SmoothingConfig(time_constant=smoothing), clock=lambda: self._now)
        self.neutral_texture: np.ndarray | None = None
        self._seq = 0

    @property
    def head(self) -> Head:
        return self.server.head

    @property
    def region_dims(self) -> dict[str, int]:
        return self.control.region_dims

    @property
    def texture(self) -> np.ndarray:
        """The composited texture of the frame prepared last (H, W, 3) uint8."""
        return self.server.compositor.texture

    def start(self) -> None:
        """Open GL and, with ``decode = "grid"``, wait for the latent grids (built once, then cached)."""
        self.server.start(wait_for_grids=self.decode == "grid")
        self.neutral_texture = self.server.compositor.texture.copy()  # start rendered the neutral face
        self.gl_renderer = self.server.renderer.gl_renderer

    def close(self) -> None:
        self.server.close()

    def __enter__(self) -> OfflineRuntime:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def snapshot(self, latents: Mapping[str, Sequence[float]], t: float) -> ControlSnapshot:
        """Apply one frame's latents at track time ``t`` (clamped, smoothed if asked) -> its snapshot."""
        self._now = float(t)
        axes = tuple((name, k, float(v)) for name, values in latents.items() for k, v in enumerate(values))
        self.control.apply(ControlEvent("track", axes, seq=self._seq, t=float(t), received=float(t)))
        self._seq += 1
        return self.control.snapshot(float(t))

    def render(self, latents: Mapping[str, Sequence[float]], t: float) -> Frame:
        """One rendered frame (pixels and mesh)."""
        return self.server.render_snapshot(self.snapshot(latents, t), publish=False)

    def geometry(self, latents: Mapping[str, Sequence[float]], t: float) -> np.ndarray:
        """One frame's (V, 3) mesh without rendering (the prepare stage only)."""
        return np.array(self.server.preparer.prepare(self.snapshot(latents, t)).vertices, dtype=np.float32)


# -- writers --------------------------------------------------------------------------------------------
class VideoWriter:
    """H.264 in an MP4, Matroska or MPEG-TS file, one frame per call, time base 1/fps.

    Written to a hidden file beside the target and renamed at the end, so a failed render leaves no
    half video under the asked name.
    """

    def __init__(self, path: Path, container: str, size: tuple[int, int], fps: float, crf: int = 18,
                 preset: str = "medium") -> None:
        import av

        self.path = path
        self.tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
        rate = Fraction(fps).limit_denominator(1001)
        options = {"movflags": "+faststart"} if container == "mp4" else {}
        self.container = av.open(str(self.tmp), "w", format=container, options=options)
        try:
            self.stream = self.container.add_stream("libx264", rate=rate)
            self.stream.width, self.stream.height = size
            self.stream.pix_fmt = "yuv420p"
            self.stream.time_base = Fraction(1, 1) / rate
            self.stream.options = {"crf": str(crf), "preset": preset}
        except BaseException:
            self.abort()
            raise
        self.time_base = Fraction(1, 1) / rate
        self.frames = 0

    def write(self, pixels: np.ndarray) -> None:
        import av

        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(pixels), format="rgb24")
        frame.pts = self.frames
        frame.time_base = self.time_base
        for packet in self.stream.encode(frame):
            self.container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        for packet in self.stream.encode(None):
            self.container.mux(packet)
        self.container.close()
        os.replace(self.tmp, self.path)

    def abort(self) -> None:
        try:
            self.container.close()
        except Exception:  # noqa: BLE001 - already failing; the partial file goes either way
            pass
        self.tmp.unlink(missing_ok=True)


def png_bytes(pixels: np.ndarray, compress_level: int = 4) -> bytes:
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(pixels, dtype=np.uint8)).save(out, format="PNG",
                                                                       compress_level=compress_level)
    return out.getvalue()


# -- the command's work ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class OfflineOptions:
    """``facerig render``'s settings (each a flag of the command)."""

    size: tuple[int, int] = (512, 512)
    fps: float | None = None  # output fps, and the spacing of a track without t; None: the take's, else 30
    smoothing: float = 0.0  # One Euro time constant in seconds; 0: the track's values as they are
    decode: str = "grid"  # "grid" (the latent-grid cache, as serve) or "exact"
    crf: int = 18  # x264 quality (0 lossless .. 51); 18 is visually lossless for most content
    preset: str = "medium"  # x264 speed/size trade-off
    obj_textures: str = "static"  # OBJ sequences: "static" (the neutral face's texture) or "per-frame"
    morph_tolerance_m: float = 1e-4  # .glb: the largest vertex error the morph targets may leave (metres)
    max_targets: int = 32  # .glb: at most this many morph targets
    progress: bool = False
    plate: str = "none"  # video and PNG frames over a background plate: an image file, "head" or "none"


@dataclass
class RenderResult:
    kind: str
    path: Path
    frames: int
    fps: float
    duration_s: float
    files: list[Path] = field(default_factory=list)
    morph: dict[str, Any] | None = None

    def summary(self) -> str:
        what = {"video": "video", "png": "PNG frames", "obj": "OBJ meshes", "glb": "glTF binary"}[self.kind]
        text = f"{self.frames} frames ({self.duration_s:.2f} s"
        text += f" at {self.fps:g} fps)" if self.kind != "glb" else ", the track's own times)"
        text += f" -> {what} {self.path}"
        if self.morph:
            m = self.morph
            text += (f"; {m['targets']} morph targets, max vertex error {m['max_error_m'] * 1e3:.3f} mm "
                     f"(rms {m['rms_error_m'] * 1e3:.4f} mm)")
        return text


X264_PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower", "veryslow")


def check_options(spec: OutputSpec, options: OfflineOptions) -> None:
    """Flag combinations that cannot work, as one line, before any work."""
    w, h = options.size
    if spec.kind == "video" and (w % 2 or h % 2):
        raise RenderError(f"--size {w}x{h}: H.264 in yuv420p needs an even width and height")
    if not 0 <= options.crf <= 51:
        raise RenderError(f"--crf {options.crf}: expected 0..51")
    if options.preset not in X264_PRESETS:
        raise RenderError(f"--preset {options.preset}: expected one of {', '.join(X264_PRESETS)}")
    if options.obj_textures not in ("static", "per-frame"):
        raise RenderError(f"--obj-textures {options.obj_textures}: expected 'static' or 'per-frame'")
    if not (options.morph_tolerance_m > 0 and math.isfinite(options.morph_tolerance_m)):
        raise RenderError("--morph-error: expected a positive distance in millimetres")
    if options.max_targets < 1:
        raise RenderError("--max-targets: expected at least 1")
    if not (math.isfinite(options.smoothing) and options.smoothing >= 0):
        raise RenderError(f"--smoothing {options.smoothing}: expected a time constant in seconds >= 0")
    if options.decode not in ("grid", "exact"):
        raise RenderError(f"--decode {options.decode}: expected 'grid' or 'exact'")


def _bar(total: int, desc: str, enabled: bool) -> Any:
    from tqdm import tqdm

    # disable=None: tqdm shows the bar only on a terminal, so logs and pipes get no bar lines
    return tqdm(total=total, desc=desc, unit="frame", disable=None if enabled else True, leave=False)


def _frames(times: np.ndarray, latents: Mapping[str, np.ndarray]) -> Iterator[tuple[float, dict[str, np.ndarray]]]:
    for i, t in enumerate(times):
        yield float(t), {name: values[i] for name, values in latents.items()}


def render(track_path: str | os.PathLike[str], out: str | os.PathLike[str], head_dir: str | os.PathLike[str] | None = None,
           options: OfflineOptions | None = None, registry: Registry | None = None,
           on_start: Callable[[OfflineRuntime], None] | None = None) -> RenderResult:
    """Render a parameter track to ``out`` (its kind by name, see the module docstring)."""
    from facerig.head import demo_head_path, load_head
    from facerig.wire.track import read_track

    options = options or OfflineOptions()
    spec = parse_output(out)
    check_output(spec)
    check_options(spec, options)
    track = read_track(track_path, fps=options.fps or DEFAULT_FPS)
    fps = track_fps(track, options.fps)
    head = load_head(head_dir if head_dir is not None else demo_head_path())
    if options.plate != "none" and spec.kind not in ("video", "png"):
        log.warning("--plate: a %s holds meshes, not frames; the plate is not used", spec.kind)
        options = dataclasses.replace(options, plate="none")
    with OfflineRuntime(head, options.size, options.decode, options.smoothing, registry, options.plate) as rt:
        check_regions(track, head, rt.region_dims, str(track_path))
        if on_start is not None:
            on_start(rt)
        spec.folder.mkdir(parents=True, exist_ok=True)
        if spec.kind == "glb":
            return _render_glb(rt, track, spec, options, fps)
        times, latents = resample(track, fps)
        result = RenderResult(spec.kind, spec.path if spec.kind in ("video", "glb") else spec.folder,
                              len(times), fps, float(times[-1] - times[0]))
        writers = {"video": _render_video, "png": _render_png, "obj": _render_obj}
        writers[spec.kind](rt, times, latents, spec, options, fps, result)
        return result


def _render_video(rt: OfflineRuntime, times: np.ndarray, latents: Mapping[str, np.ndarray], spec: OutputSpec,
                  options: OfflineOptions, fps: float, result: RenderResult) -> None:
    writer = VideoWriter(spec.path, spec.container, options.size, fps, options.crf, options.preset)
    try:
        with _bar(len(times), "render", options.progress) as bar:
            for t, z in _frames(times, latents):
                writer.write(rt.render(z, t).pixels)
                bar.update()
        writer.close()
    except BaseException:
        writer.abort()
        raise
    result.files.append(spec.path)


def _render_png(rt: OfflineRuntime, times: np.ndarray, latents: Mapping[str, np.ndarray], spec: OutputSpec,
                options: OfflineOptions, fps: float, result: RenderResult) -> None:
    with _bar(len(times), "render", options.progress) as bar:
        for i, (t, z) in enumerate(_frames(times, latents)):
            path = spec.frame_path(i)
            path.write_bytes(png_bytes(rt.render(z, t).pixels))
            result.files.append(path)
            bar.update()


def _render_obj(rt: OfflineRuntime, times: np.ndarray, latents: Mapping[str, np.ndarray], spec: OutputSpec,
                options: OfflineOptions, fps: float, result: RenderResult) -> None:
    from facerig.geom.objfile import write_mtl, write_obj

    head = rt.head
    per_frame = options.obj_textures == "per-frame"
    shared_mtl = f"{spec.stem}.mtl"
    if not per_frame:
        texture = f"{spec.stem}_texture.png"
        (spec.folder / texture).write_bytes(png_bytes(rt.neutral_texture))
        write_mtl(spec.folder / shared_mtl, texture)
        result.files += [spec.folder / texture, spec.folder / shared_mtl]
    with _bar(len(times), "render", options.progress) as bar:
        for i, (t, z) in enumerate(_frames(times, latents)):
            path = spec.frame_path(i)
            vertices = rt.geometry(z, t)
            mtl = shared_mtl
            if per_frame:  # this frame's composited texture, beside its OBJ
                texture, mtl = path.with_suffix(".png").name, path.with_suffix(".mtl").name
                (spec.folder / texture).write_bytes(png_bytes(rt.texture))
                write_mtl(spec.folder / mtl, texture)
                result.files += [spec.folder / texture, spec.folder / mtl]
            write_obj(path, vertices, head.triangles, head.uvs, mtllib=mtl)
            result.files.append(path)
            bar.update()


def _render_glb(rt: OfflineRuntime, track: Track, spec: OutputSpec, options: OfflineOptions,
                fps: float) -> RenderResult:
    """The track's own frames -> morph targets and weights at the track's times, one static texture."""
    from facerig import __version__
    from facerig.geom.gltf import GlbCamera, GlbMesh, fit_morph_targets, write_glb
    from facerig.geom.mesh import vertex_normals

    head = rt.head
    scale = float(head.spec.metres_per_unit)
    times, latents = distinct_times(track)
    frames = np.empty((len(times), len(head.vertices), 3), np.float32)
    with _bar(len(times), "meshes", options.progress) as bar:
        for i, (t, z) in enumerate(_frames(times + track.times[0], latents)):
            frames[i] = rt.geometry(z, t)
            bar.update()
    metres = frames.astype(np.float64) * scale
    fit = fit_morph_targets(metres, np.asarray(head.vertices, np.float64) * scale, options.morph_tolerance_m,
                            options.max_targets)
    if fit.max_error > options.morph_tolerance_m:
        log.warning("%d morph targets (--max-targets) leave a vertex error of %.3f mm, above --morph-error "
                    "%.3f mm", fit.count, fit.max_error * 1e3, options.morph_tolerance_m * 1e3)
    normals = _unit_normals(vertex_normals(fit.base, head.triangles))
    target_normals = None
    if fit.count:
        # Normal deltas in the same weights: the least-squares fit of each frame's own normals.
        per_frame = np.stack([_unit_normals(vertex_normals(f, head.triangles)) for f in metres])
        delta = (per_frame - normals[None]).reshape(len(metres), -1)
        solved, *_ = np.linalg.lstsq(fit.weights.astype(np.float64), delta, rcond=None)
        target_normals = solved.reshape(fit.count, -1, 3).astype(np.float32)
    cam = head.spec.camera
    w, h = options.size
    morph = {"targets": fit.count, "max_error_m": fit.max_error, "rms_error_m": fit.rms_error,
             "tolerance_m": options.morph_tolerance_m, "method": "truncated SVD of the per-frame vertex offsets"}
    mesh = GlbMesh(
        positions=fit.base, normals=normals, uvs=np.stack([head.uvs[:, 0], 1.0 - head.uvs[:, 1]], axis=1),
        triangles=head.triangles, texture_png=png_bytes(rt.neutral_texture, compress_level=6),
        targets=fit.targets if fit.count else None, target_normals=target_normals,
        target_names=[f"pc{i:02d}" for i in range(fit.count)], times=times, weights=fit.weights,
        initial_weights=fit.weights[0] if fit.count else None,
        camera=GlbCamera(math.radians(cam.fov_y_deg), w / h, cam.near * scale, cam.far * scale,
                         tuple(float(x) * scale for x in cam.position), tuple(float(x) * scale for x in cam.target),
                         tuple(float(x) for x in cam.up)),
        name=head.spec.name,
        extras={"facerig": {"head": head.spec.name, "frames": len(times), "morph": morph,
                            "texture": "static: the neutral face (every latent 0); the regions' textures do not "
                                       "animate in glTF"}},
    )
    write_glb(spec.path, mesh, generator=f"facerig {__version__}")
    if not fit.count:
        log.info("the track does not move the mesh: the .glb holds one static mesh, no animation")
    return RenderResult("glb", spec.path, len(times), fps, float(times[-1] - times[0]), [spec.path], morph)


def _unit_normals(n: np.ndarray) -> np.ndarray:
    """Unit normals; a vertex without a triangle gets +Z (glTF requires unit length)."""
    n = np.asarray(n, dtype=np.float64).copy()
    norm = np.linalg.norm(n, axis=1)
    n[norm < 1e-12] = (0.0, 0.0, 1.0)
    return (n / np.linalg.norm(n, axis=1, keepdims=True)).astype(np.float32)
