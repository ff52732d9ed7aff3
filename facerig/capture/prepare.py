"""``facerig prepare``: videos of one performer -> a tracked, textured head and region datasets.

:class:`PrepareRun` holds one run; one method per stage, each cached under ``DATASET/work`` so an
interrupted run resumes where it stopped:

1. clips and landmarks (:meth:`~PrepareRun.read_clips`, :meth:`~PrepareRun.detect_landmarks`,
   :meth:`~PrepareRun.choose_clips`): FaceMesh per frame of every clip (frames without a face are
   flagged, not dropped silently);
2. registration (:meth:`~PrepareRun.register`, paper §4.2): the template is fitted to the first clip's
   first face (similarity, the template's basis, Laplacian-regularised offsets), then to key frames
   chosen for diversity (rigid + offsets); a 20-mode PCA deformation model is built from those shapes;
3. tracking (:meth:`~PrepareRun.track`, paper §4.4): per frame pose and deformation coefficients from
   landmarks and intensity, warm-started; frames that fail are flagged and left out;
4. textures (paper §4.3), one camera (:meth:`~PrepareRun.static_texture`,
   :meth:`~PrepareRun.region_patches`): a static texture from many frames, and per tracked frame the
   region patches unwrapped through that frame's tracked mesh; or, with a rig, every camera
   (:meth:`~PrepareRun.multiview_textures`): graph-cut camera choice per triangle and Poisson seams,
   resumable window by window;
5. the dataset (:meth:`~PrepareRun.write_dataset`, then :func:`write_figures`): manifest, report.json and
   figures, the same writer for both texture paths.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from facerig.capture import dataset as ds
from facerig.capture.camera import PinholeCamera
from facerig.capture.template import SEMANTIC_LANDMARKS, Template
from facerig.capture.texture import TextureAccumulator, UVMap, depth_buffer, unwrap
from facerig.capture.video import ClipInfo, frames, probe
from facerig.config import default_config, from_table, read_toml
from facerig.errors import FacerigError
from facerig.head import CameraSpec, HeadSpec, MeshSpec, TextureSpec, save_head, vertices_in_roi

log = logging.getLogger(__name__)

DEFAULT_REGIONS = default_config("regions.toml")


@dataclass(frozen=True)
class RegionConfig:
    name: str
    roi: tuple[int, int, int, int]


@dataclass(frozen=True)
class RegionsConfig:
    reference_size: int = 1024
    regions: tuple[RegionConfig, ...] = ()

    def validate(self) -> None:
        if self.reference_size < 16:
            raise ValueError("reference_size: must be at least 16")
        for i, r in enumerate(self.regions):
            x, y, w, h = r.roi
            if w <= 0 or h <= 0 or x < 0 or y < 0 or x + w > self.reference_size or y + h > self.reference_size:
                raise ValueError(f"regions: regions[{i}] ({r.name}) roi {list(r.roi)} lies outside the "
                                 f"{self.reference_size}x{self.reference_size} texture")


@dataclass(frozen=True)
class PrepareOptions:
    texture_size: int = 512
    fov_y_deg: float = 30.0  # assumed vertical field of view of a camera with unknown intrinsics
    key_frames: int = 32  # registered expression shapes (+ the neutral: the paper's 33 meshes)
    deformation_modes: int = 20
    val_fraction: float = 0.15
    static_frames: int = 60  # frames averaged into the static texture
    max_rmse_fraction: float = 0.04  # tracking fails above this landmark RMSE, as a share of face size
    max_frames: int | None = None  # per clip, for quick runs
    texture_window: int = 25  # multi-view: tracked frames per graph cut (the temporal term acts within one)


def load_regions(path: Path | None) -> RegionsConfig:
    path = path or DEFAULT_REGIONS
    cfg = from_table(RegionsConfig, read_toml(path), str(path))
    if not cfg.regions:
        raise FacerigError(f"{path}: defines no [[regions]]")
    return cfg


def scaled_rois(cfg: RegionsConfig, size: int) -> dict[str, tuple[int, int, int, int]]:
    s = size / cfg.reference_size
    return {r.name: tuple(int(round(v * s)) for v in r.roi) for r in cfg.regions}


# -- stage helpers --------------------------------------------------------------------------------------
class _Work:
    """The cache folder: a file per stage output plus the settings it was made with."""

    def __init__(self, root: Path) -> None:
        self.root = root / "work"
        self.root.mkdir(parents=True, exist_ok=True)
        self.state_path = self.root / "state.json"
        self.state = json.loads(self.state_path.read_text()) if self.state_path.exists() else {}

    def fresh(self, key: str, signature: str, *files: Path) -> bool:
        return self.state.get(key) == signature and all(f.exists() for f in files)

    def done(self, key: str, signature: str) -> None:
        self.state[key] = signature
        ds.atomic_write_text(self.state_path, json.dumps(self.state, indent=1))

    @staticmethod
    def save_npz(path: Path, **arrays: np.ndarray) -> None:
        """An .npz written atomically: an interrupted write never leaves a cache that loads truncated."""
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)


def _signature(*parts) -> str:
    return hashlib.sha1(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _clip_signature(info: ClipInfo) -> list:
    st = info.path.stat()
    return [str(info.path.resolve()), st.st_size, int(st.st_mtime)]


def _camera_signature(camera: PinholeCamera) -> list:
    c = camera
    return [c.width, c.height, c.fx, c.fy, c.cx, c.cy, c.extrinsics.tolist()]


def clip_name(path: Path, taken: set[str]) -> str:
    base = "".join(c if c.isalnum() or c in "-_" else "_" for c in path.stem) or "clip"
    name, i = base, 2
    while name in taken:
        name, i = f"{base}_{i}", i + 1
    taken.add(name)
    return name


def detect_landmarks(info: ClipInfo, max_frames: int | None, progress) -> tuple[np.ndarray, np.ndarray]:
    """(N, 478, 3) landmarks (NaN where no face) and (N,) found flags."""
    from facerig.capture.facemesh import FaceMeshVideo

    out, found = [], []
    with FaceMeshVideo() as fm:
        for i, rgb in enumerate(progress(frames(info.path), info.frames or None, f"landmarks {info.path.name}")):
            if max_frames is not None and i >= max_frames:
                break
            lm = fm(rgb)
            found.append(lm is not None)
            out.append(lm if lm is not None else np.full((478, 3), np.nan))
    if not out:
        raise FacerigError(f"{info.path}: no frames could be decoded")
    return np.stack(out), np.array(found)


def landmarks_to_head_space(lm: np.ndarray) -> np.ndarray:
    """FaceMesh pixels (x right, y down, z away, scaled like x) -> head axes (x right, y up, z to viewer)."""
    return lm * np.array([1.0, -1.0, -1.0])


def procrustes_normalised(points: np.ndarray) -> np.ndarray:
    """Remove translation, scale and rotation (to the first axes) so shapes compare by expression only."""
    c = points - points.mean(0)
    return c / max(np.linalg.norm(c), 1e-12)


def choose_key_frames(shapes: np.ndarray, count: int) -> list[int]:
    """Farthest-point sampling over expression shapes (each Procrustes-aligned to the first)."""
    ref = procrustes_normalised(shapes[0])
    aligned = []
    for s in shapes:
        c = procrustes_normalised(s)
        u, _, vt = np.linalg.svd(c.T @ ref)
        aligned.append((c @ (u @ vt)).ravel())
    aligned = np.asarray(aligned)
    chosen = [0]
    dist = np.linalg.norm(aligned - aligned[0], axis=1)
    while len(chosen) < min(count, len(shapes)):
        nxt = int(np.argmax(dist))
        if dist[nxt] <= 1e-9:
            break
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(aligned - aligned[nxt], axis=1))
    return chosen


def _no_progress(it, total=None, desc=""):
    return it


def _tqdm_progress(it, total=None, desc=""):
    from tqdm import tqdm

    return tqdm(it, total=total, desc=desc, unit="frame", leave=False)


# -- the pipeline ----------------------------------------------------------------------------------------
class PrepareRun:
    """One run (or resumption) of the capture pipeline into one dataset folder.

    The constructor resolves and checks the inputs (rig, regions, template, texture layout) before any
    work; :meth:`run` calls the stages in order.  Each stage reads what the earlier ones left on the run
    and caches its own output under ``work/`` with a signature of its inputs, so a stage whose signature
    and files are current is loaded instead of redone.  The single- and multi-view paths differ only in
    their texture stages; :meth:`write_dataset` writes the manifest and report for both.
    """

    def __init__(
        self,
        videos: Sequence[str | Path],
        out: str | Path,
        regions_file: Path | None = None,
        rig_file: Path | None = None,
        options: PrepareOptions = PrepareOptions(),
        template: Template | None = None,
        progress: bool = True,
    ) -> None:
        self.started = time.time()
        self.videos = list(videos)
        self.options = options
        if options.texture_window < 1:
            raise FacerigError(f"texture_window: must be at least 1, got {options.texture_window}")
        self.rig: list[PinholeCamera] | None = None
        if rig_file is not None:
            from facerig.capture.rig import load_rig

            self.rig = load_rig(rig_file)
            if len(self.rig) != len(self.videos):
                raise FacerigError(f"--rig {rig_file}: {len(self.rig)} cameras but {len(self.videos)} "
                                   f"videos; a multi-view take is one video per camera, in the rig's order")
        self.bar = _tqdm_progress if progress else _no_progress
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.head_dir = self.out / "head"
        self.work = _Work(self.out)
        self.template = template or Template.default()
        regions_cfg = load_regions(regions_file)
        self.size = options.texture_size
        self.rois = scaled_rois(regions_cfg, self.size)
        self.uvmap = UVMap.build(self.template.triangles, self.template.uvs, self.size)
        self.region_vertices: dict[str, np.ndarray] = {}
        for name, roi in self.rois.items():
            idx = vertices_in_roi(self.template.uvs, roi, self.size, self.size)
            if len(idx) == 0:
                raise FacerigError(f"{regions_file or DEFAULT_REGIONS}: region {name!r} roi {list(roi)} "
                                   f"holds no vertex")
            self.region_vertices[name] = idx
        # Filled in by the stages, in this order.
        self.infos: list[ClipInfo] = []  # readable clips
        self.names: list[str] = []  # their dataset names
        self.problems: list[str] = []  # one line per clip left out, for the report
        self.landmarks: dict[str, np.ndarray] = {}
        self.found: dict[str, np.ndarray] = {}
        self.usable: list[tuple[ClipInfo, str]] = []  # the clips the dataset is made of
        self.views: list[ClipInfo] = []  # multi-view: every camera's clip, in the rig's order
        self.deformation = None
        self.neutral: np.ndarray | None = None
        self.tracks: dict[str, dict[str, np.ndarray]] = {}
        self.static: np.ndarray | None = None  # single view: the static texture
        self.camera_switches = 0  # multi-view: the temporal term summed over the take
        self.manifest: ds.Manifest | None = None

    def run(self) -> dict:
        """Every stage in order; returns the report written to ``out/report.json``."""
        self.read_clips()
        self.detect_landmarks()
        self.choose_clips()
        self.register()
        self.track()
        if self.rig is None:
            self.static_texture()
            self.region_patches()
        else:
            self.multiview_textures()
        report = self.write_dataset()
        write_figures(self.out, self.manifest, self.tracks, self.usable)
        return report

    def tracking_camera(self, info: ClipInfo) -> PinholeCamera:
        """The camera tracking works in: the rig's reference camera without its extrinsics, else one with
        the assumed field of view."""
        if self.rig is None:
            return PinholeCamera.from_fov(info.width, info.height, self.options.fov_y_deg)
        c = self.rig[0]
        return PinholeCamera(c.width, c.height, c.fx, c.fy, c.cx, c.cy)

    def region_files(self, clip: str) -> list[Path]:
        return [self.out / "regions" / r / f"{clip}.safetensors" for r in self.rois]

    # 1. clips and landmarks ------------------------------------------------------------------------------
    def read_clips(self) -> None:
        """Probe every video; unreadable ones become problems (and an error when none is left)."""
        taken: set[str] = set()
        for v in self.videos:
            try:
                self.infos.append(probe(v))
                self.names.append(clip_name(Path(v), taken))
            except FacerigError as exc:
                self.problems.append(str(exc))
                log.error("%s (skipped)", exc)
        if not self.infos:
            raise FacerigError("no readable video: " + "; ".join(self.problems))

    def detect_landmarks(self) -> None:
        """FaceMesh on every frame of every clip, cached per clip."""
        for info, name in zip(self.infos, self.names, strict=True):
            cache = self.work.root / f"landmarks_{name}.npz"
            sig = _signature(_clip_signature(info), self.options.max_frames)
            if self.work.fresh(f"landmarks/{name}", sig, cache):
                with np.load(cache, allow_pickle=False) as z:
                    self.landmarks[name], self.found[name] = z["landmarks"], z["found"]
            else:
                lm, ok = detect_landmarks(info, self.options.max_frames, self.bar)
                self.work.save_npz(cache, landmarks=lm, found=ok)
                self.work.done(f"landmarks/{name}", sig)
                self.landmarks[name], self.found[name] = lm, ok

    def choose_clips(self) -> None:
        """The clips with a face; with a rig, the reference view (every view must be readable and sized
        as its camera says)."""
        for info, name in zip(self.infos, self.names, strict=True):
            if not self.found[name].any():
                self.problems.append(f"{info.path}: no face found in any frame")
                log.error("%s: no face found in any frame (skipped)", info.path)
            else:
                gaps = int((~self.found[name]).sum())
                if gaps:
                    log.warning("%s: no face in %d of %d frames (flagged, left out)", info.path, gaps,
                                len(self.found[name]))
        self.usable = [(i, n) for i, n in zip(self.infos, self.names, strict=True) if self.found[n].any()]
        if self.rig is not None:
            # A synchronised take: the first camera's video is tracked, every camera contributes texture.
            if len(self.infos) != len(self.rig):
                raise FacerigError("--rig: every video of the take must be readable: "
                                   + "; ".join(self.problems))
            for info, cam in zip(self.infos, self.rig, strict=True):
                if (info.width, info.height) != (cam.width, cam.height):
                    raise FacerigError(f"--rig: {info.path} is {info.width}x{info.height}, its camera says "
                                       f"{cam.width}x{cam.height}")
            self.views = self.infos
            self.usable = [(i, n) for i, n in self.usable if i is self.infos[0]]
            if not self.usable:
                raise FacerigError(f"no face found in the reference view {self.infos[0].path}")
        if not self.usable:
            raise FacerigError("no face found in any video: " + "; ".join(self.problems))

    # 2. registration and the deformation model ------------------------------------------------------------
    def register(self) -> None:
        """Fit the template to the first face, register key frames, build the PCA deformation model."""
        from facerig.capture.geometry import EXPRESSION_WEIGHTS, DeformationModel, register
        from facerig.geom.mesh import vertex_normals

        template, found, landmarks = self.template, self.found, self.landmarks
        model_path = self.work.root / "deformation.safetensors"
        neutral_path = self.work.root / "neutral.npz"
        sig = _signature([self.work.state.get(f"landmarks/{n}") for _, n in self.usable],
                         self.options.key_frames, self.options.deformation_modes)
        if self.work.fresh("registration", sig, model_path, neutral_path):
            self.deformation = DeformationModel.load(model_path)
            with np.load(neutral_path, allow_pickle=False) as z:
                self.neutral = z["neutral"]
            return
        first_clip = self.usable[0][1]
        first = int(np.flatnonzero(found[first_clip])[0])
        target = template.landmarks_to_vertices(landmarks_to_head_space(landmarks[first_clip][first]))
        normals = vertex_normals(target, template.triangles)
        sem = template.semantic
        neutral_fit = register(template.vertices, template.triangles, template.basis, target, normals,
                               (sem, target[sem]), fit_scale=True, fit_basis=True, fit_offsets=True)
        neutral = neutral_fit.shape  # the performer's neutral shape in template space (mm)
        # Key frames across all clips, registered with rigid motion (and scale: a monocular capture's
        # landmarks are in pixels, so a head nearer the camera looks larger) + Laplacian-regularised
        # offsets.  Every template vertex is a FaceMesh landmark, so all of them are landmark
        # correspondences: they see motion along the surface that point-to-plane distances cannot.
        pool = [(n, int(i)) for _, n in self.usable for i in np.flatnonzero(found[n])]
        pool_shapes = np.stack([template.landmarks_to_vertices(landmarks[n][i]) for n, i in pool])
        keys = choose_key_frames(pool_shapes, self.options.key_frames)
        every = np.arange(len(neutral))
        shapes = [neutral]
        for k in self.bar(keys, len(keys), "registration"):
            n, i = pool[k]
            tgt = template.landmarks_to_vertices(landmarks_to_head_space(landmarks[n][i]))
            fit = register(neutral, template.triangles, np.zeros((0, *neutral.shape)), tgt,
                           vertex_normals(tgt, template.triangles), (every, tgt), fit_scale=True,
                           fit_basis=False, fit_offsets=True, weights=EXPRESSION_WEIGHTS,
                           init=neutral_fit.pose)
            shapes.append(fit.shape)
        deformation = DeformationModel.fit(np.stack(shapes), n_components=self.options.deformation_modes)
        deformation = replace(deformation, mean=neutral) if hasattr(deformation, "mean") else deformation
        deformation.save(model_path)
        self.work.save_npz(neutral_path, neutral=neutral)
        self.work.done("registration", sig)
        self.deformation, self.neutral = deformation, neutral

    # 3. tracking -----------------------------------------------------------------------------------------
    def track(self) -> None:
        """Per frame pose and deformation coefficients of every usable clip, cached per clip."""
        from facerig.capture.tracking import FaceTracker

        deformation, neutral, template = self.deformation, self.neutral, self.template
        face_size = float(np.linalg.norm(neutral.max(0) - neutral.min(0)))
        for info, name in self.usable:
            path = self.out / "tracking" / f"{name}.safetensors"
            camera = self.tracking_camera(info)
            # The rig's intrinsics are part of the signature: the same clip tracked without the rig is
            # tracked through another camera.
            rig_part = () if self.rig is None else (_camera_signature(camera),)
            sig = _signature(self.work.state.get("registration"), self.work.state.get(f"landmarks/{name}"),
                             self.options.fov_y_deg, self.options.max_rmse_fraction, *rig_part)
            if self.work.fresh(f"tracking/{name}", sig, path):
                self.tracks[name] = ds.load_arrays(path)
                continue
            tracker = FaceTracker(deformation.mean, deformation.basis, deformation.stddev, template.triangles,
                                  camera)
            found, landmarks = self.found[name], self.landmarks[name]
            n_frames = len(found)
            k = deformation.basis.shape[0]
            pose = np.full((n_frames, 7), np.nan)
            coeffs = np.full((n_frames, k), np.nan)
            verts = np.full((n_frames, len(neutral), 3), np.nan, np.float32)
            rmse = np.full(n_frames, np.nan)
            ok = np.zeros(n_frames, bool)
            reasons: list[str] = [""] * n_frames
            for i, rgb in enumerate(self.bar(frames(info.path), n_frames, f"tracking {name}")):
                if i >= n_frames:
                    break
                lm2d = template.landmarks_to_vertices(landmarks[i][:, :2]) if found[i] else None
                res = tracker.track(rgb.astype(np.float64) / 255.0, lm2d)
                # A face-size-relative threshold on top of the tracker's own check.
                if res.ok:
                    px_face = face_size * camera.fy / max(float(np.median(res.vertices[:, 2])), 1e-6)
                    if res.landmark_rmse_px > self.options.max_rmse_fraction * px_face:
                        reason = f"landmark RMSE {res.landmark_rmse_px:.1f} px too high"
                        res = replace(res, ok=False, reason=reason)
                ok[i] = res.ok
                reasons[i] = res.reason or ("" if res.ok else "tracking failed")
                if res.ok:
                    pose[i] = res.pose.as_vector()
                    coeffs[i] = res.coeffs
                    verts[i] = res.vertices
                    rmse[i] = res.landmark_rmse_px
            self.tracks[name] = {"pose": pose, "coeffs": coeffs, "vertices_cam": verts, "rmse": rmse,
                                 "ok": ok, "landmarks": landmarks.astype(np.float32)}
            ds.save_arrays(path, self.tracks[name], metadata={"reasons": json.dumps(reasons)})
            self.work.done(f"tracking/{name}", sig)

    def tracked_shapes(self, clip: str, index: np.ndarray) -> np.ndarray:
        """(N, V, 3) head-space shapes of the given tracked frames: mean + basis x coefficients."""
        d = self.deformation
        coeffs = np.nan_to_num(self.tracks[clip]["coeffs"][index])
        return d.mean[None] + np.einsum("nk,kvd->nvd", coeffs, d.basis)

    def _save_region_arrays(self, clip: str, patches: dict[str, np.ndarray], index: np.ndarray) -> None:
        shapes = self.tracked_shapes(clip, index)
        for r, arr in patches.items():
            ds.save_arrays(self.out / "regions" / r / f"{clip}.safetensors", {
                "patches": arr,
                "vertices": shapes[:, self.region_vertices[r]].astype(np.float32),
                "frame": index.astype(np.int32),
            })

    # 4a. textures from one camera (paper §4.3) -----------------------------------------------------------
    def _static_signature(self) -> str:
        return _signature([self.work.state.get(f"tracking/{n}") for _, n in self.usable], self.size,
                          self.options.static_frames)

    def static_texture(self) -> None:
        """The head's texture: a weighted mean of ``static_frames`` tracked frames unwrapped; writes head/."""
        static_path = self.head_dir / "texture.png"
        sig = self._static_signature()
        if self.work.fresh("static_texture", sig, static_path, self.head_dir / "head.toml"):
            from PIL import Image

            self.static = np.asarray(Image.open(static_path).convert("RGB"), np.float64) / 255.0
            return
        acc = TextureAccumulator(self.size)
        picks = [(n, int(i)) for _, n in self.usable for i in np.flatnonzero(self.tracks[n]["ok"])]
        step = max(1, len(picks) // self.options.static_frames)
        wanted: dict[str, set[int]] = {}
        for n, i in picks[::step]:
            wanted.setdefault(n, set()).add(i)
        for info, name in self.usable:
            camera = self.tracking_camera(info)
            for i, rgb in enumerate(frames(info.path)):
                if i in wanted.get(name, ()):
                    tex, w = unwrap(rgb / 255.0, self.tracks[name]["vertices_cam"][i].astype(np.float64),
                                    self.template.triangles, camera, self.uvmap)
                    acc.add(tex, w)
        self.static = acc.result(self.uvmap.covered)
        write_head(self.head_dir, self.static, self.neutral, self.deformation.basis, self.template)
        self.work.done("static_texture", sig)

    def region_patches(self) -> None:
        """Per tracked frame the region patches unwrapped through its tracked mesh, cached per clip."""
        template = self.template
        for info, name in self.usable:
            sig = _signature(self._static_signature(), self.rois, self.work.state.get(f"tracking/{name}"))
            if self.work.fresh(f"regions/{name}", sig, *self.region_files(name)):
                continue
            tr = self.tracks[name]
            camera = self.tracking_camera(info)
            keep = np.flatnonzero(tr["ok"])
            per_region: dict[str, list[np.ndarray]] = {r: [] for r in self.rois}
            for i, rgb in enumerate(self.bar(frames(info.path), len(tr["ok"]), f"textures {name}")):
                if i >= len(tr["ok"]):
                    break
                if not tr["ok"][i]:
                    continue
                vc = tr["vertices_cam"][i].astype(np.float64)
                zbuf = depth_buffer(vc, template.triangles, camera)
                for r, roi in self.rois.items():
                    tex, w = unwrap(rgb / 255.0, vc, template.triangles, camera, self.uvmap, roi=roi,
                                    zbuf=zbuf)
                    x, y, rw, rh = roi
                    base = self.static[y : y + rh, x : x + rw]
                    # Grazing or hidden texels fall back to the static texture.
                    a = np.clip(w / 0.25, 0.0, 1.0)[..., None]
                    per_region[r].append(np.clip(a * tex + (1 - a) * base, 0, 1))
            patches = {r: _quantise(p, self.rois[r]) for r, p in per_region.items()}
            self._save_region_arrays(name, patches, keep)
            self.work.done(f"regions/{name}", sig)

    # 4b. textures from every camera of a take ------------------------------------------------------------
    def multiview_textures(self) -> None:
        """Textures from every camera of a take: per-triangle camera choice (graph cut with the temporal term,
        over windows of ``texture_window`` tracked frames), assembled with Poisson seams; their mean is the
        head's texture, their crops the region patches (texels no camera saw take the head's texture).

        Resumable by window: each finished window is a file in ``work/multiview_CLIP/`` (its frames, labels
        and quantised crops) and the running texture sums are checkpointed after it, so an interrupted run
        continues with the next window and ends with exactly the files an uninterrupted one writes.
        """
        info, name = self.usable[0]
        folder = self.work.root / f"multiview_{name}"
        checkpoint = folder / "accumulator.npz"
        sig = _signature(self.work.state.get(f"tracking/{name}"), [_clip_signature(v) for v in self.views],
                         [_camera_signature(c) for c in self.rig], self.size, self.options.texture_window,
                         self.rois)
        outputs = [*self.region_files(name), self.head_dir / "texture.png", self.head_dir / "head.toml"]
        acc, windows = self._multiview_checkpoint(checkpoint, sig)
        if self.work.fresh(f"multiview/{name}", sig, checkpoint, *outputs) and acc is not None:
            self.camera_switches = _camera_switches(windows)
            return
        if acc is None:
            # Nothing to resume: start the stage over (windows of an older signature are stale).
            for f in folder.glob("window_*.npz"):
                f.unlink()
            acc, windows = TextureAccumulator(self.size), []
        else:
            log.info("multi-view textures: %d window(s) done, continuing", len(windows))
        self._texture_windows(name, folder, checkpoint, sig, acc, windows)
        self.static = acc.result(self.uvmap.covered)
        write_head(self.head_dir, self.static, self.neutral, self.deformation.basis, self.template)
        index = np.concatenate([w["frames"] for w in windows]) if windows else np.zeros(0, np.int64)
        patches = {}
        for r, (x, y, w, h) in self.rois.items():
            base = _quantise([self.static[y : y + h, x : x + w]], (x, y, w, h))[0]
            if windows:
                seen = np.concatenate([win[f"seen_{r}"] for win in windows])[..., None]
                patches[r] = np.where(seen, np.concatenate([win[f"patches_{r}"] for win in windows]), base)
            else:
                patches[r] = _quantise([], (x, y, w, h))
        self._save_region_arrays(name, patches, index)
        self.camera_switches = _camera_switches(windows)
        self.work.done(f"multiview/{name}", sig)

    def _multiview_checkpoint(self, checkpoint: Path, sig: str) -> tuple[TextureAccumulator | None, list]:
        """The texture sums and finished windows of an earlier run with this signature, else (None, [])."""
        if not checkpoint.exists():
            return None, []
        with np.load(checkpoint, allow_pickle=False) as z:
            if str(z["signature"]) != sig:
                return None, []
            count = int(z["windows"])
            acc = TextureAccumulator(self.size)
            acc.sum, acc.weight = z["sum"], z["weight"]
        files = [checkpoint.parent / f"window_{w:04d}.npz" for w in range(count)]
        if not all(f.exists() for f in files):
            return None, []
        windows = []
        for f in files:
            with np.load(f, allow_pickle=False) as z:
                windows.append({k: z[k] for k in z.files})
        return acc, windows

    def _texture_windows(self, name: str, folder: Path, checkpoint: Path, sig: str, acc: TextureAccumulator,
                         windows: list[dict[str, np.ndarray]]) -> None:
        """Select cameras and assemble textures for the tracked frames after the finished ``windows``."""
        from facerig.capture import multiview as mv

        template, rig, size = self.template, self.rig, self.size
        tr = self.tracks[name]
        to_world = np.linalg.inv(rig[0].extrinsics)
        layout = mv.uv_layout(template.triangles, template.uvs, size)
        start = int(windows[-1]["frames"][-1]) + 1 if windows else 0
        buffer: list[tuple[int, np.ndarray, list[np.ndarray]]] = []

        def flush() -> None:
            if not buffer:
                return
            labels = mv.select_cameras([(v, imgs) for _, v, imgs in buffer], template.triangles, rig)
            crops: dict[str, list[np.ndarray]] = {r: [] for r in self.rois}
            for (_, v, imgs), lab in zip(buffer, labels, strict=True):
                tex, mask = mv.assemble_texture(v, template.triangles, template.uvs, rig, imgs, lab, size,
                                                layout=layout)
                acc.add(tex, mask.astype(float))
                for r, (x, y, w, h) in self.rois.items():
                    crops[r].append(tex[y : y + h, x : x + w])
            win = {"frames": np.array([i for i, _, _ in buffer], np.int64), "labels": labels.astype(np.int16)}
            for r, ps in crops.items():
                win[f"patches_{r}"] = _quantise(ps, self.rois[r])
                win[f"seen_{r}"] = np.stack(ps).sum(-1) > 0
            # The window's file first, then the checkpoint that counts it: a crash in between redoes it.
            self.work.save_npz(folder / f"window_{len(windows):04d}.npz", **win)
            windows.append(win)
            self._save_checkpoint(checkpoint, sig, len(windows), acc)
            buffer.clear()

        n = len(tr["ok"])
        for i, batch in enumerate(self.bar(_frames_of_take(self.views), n, "multi-view textures")):
            if i >= n:
                break
            if i < start or not tr["ok"][i]:
                continue
            vc = tr["vertices_cam"][i].astype(np.float64)
            world = vc @ to_world[:3, :3].T + to_world[:3, 3]
            buffer.append((i, world, [b.astype(np.float64) / 255.0 for b in batch]))
            if len(buffer) >= self.options.texture_window:
                flush()
        flush()
        if not windows:  # no tracked frame: still checkpoint, so the finished stage is recognised
            self._save_checkpoint(checkpoint, sig, 0, acc)

    def _save_checkpoint(self, checkpoint: Path, sig: str, windows: int, acc: TextureAccumulator) -> None:
        self.work.save_npz(checkpoint, signature=np.array(sig), windows=np.array(windows), sum=acc.sum,
                           weight=acc.weight)

    # 5. manifest, report ---------------------------------------------------------------------------------
    def write_dataset(self) -> dict:
        """manifest.json and report.json, for the single- and the multi-view path alike."""
        usable, found, tracks, rois = self.usable, self.found, self.tracks, self.rois
        manifest = ds.Manifest(
            texture_size=self.size,
            regions=[ds.RegionEntry(n, list(rois[n]), self.region_vertices[n].tolist()) for n in rois],
            clips=[ds.ClipEntry(n, str(i.path), i.fps, i.width, i.height, len(found[n])) for i, n in usable],
        )
        for info, name in usable:
            tr = tracks[name]
            for i in range(len(tr["ok"])):
                ok = bool(tr["ok"][i])
                reason = None if ok else ("no face found" if not found[name][i] else "tracking failed")
                manifest.frames.append(ds.FrameEntry(
                    clip=name, index=i, t=i / info.fps, tracked=ok, split="",
                    landmark_rmse_px=round(float(tr["rmse"][i]), 4) if ok else None, reason=reason))
        ds.split_frames(manifest.frames, [n for _, n in usable], self.options.val_fraction)
        manifest.save(self.out)
        self.manifest = manifest

        drifts = [crop_drift(tracks[n], self.template, self.tracking_camera(i), rois, self.size)
                  for i, n in usable]
        drift = np.concatenate(drifts) if drifts else np.zeros(0)
        # Clips left out still count their frames; a take's other views are not clips of the dataset.
        kept = {id(i) for i, _ in usable} | {id(v) for v in self.views}
        total = sum(len(found[n]) for _, n in usable) + sum(i.frames for i in self.infos if id(i) not in kept)
        all_rmse = np.concatenate([tracks[n]["rmse"][tracks[n]["ok"]] for _, n in usable])
        report: dict = {
            "frames_total": int(total),
            "frames_tracked": sum(int(tracks[n]["ok"].sum()) for _, n in usable),
            "landmark_rmse_px": round(float(np.sqrt(np.mean(all_rmse**2))), 4) if len(all_rmse) else None,
            "regions": [{"name": n, "width": rois[n][2], "height": rois[n][3],
                         "vertex_count": int(len(self.region_vertices[n]))} for n in rois],
            "train_frames": sum(1 for f in manifest.frames if f.split == "train"),
            "val_frames": sum(1 for f in manifest.frames if f.split == "val"),
        }
        if self.rig is not None:
            report["cameras"] = len(self.rig)
            report["camera_switches"] = int(self.camera_switches)
        report.update({
            "clips": [{"name": n, "path": str(i.path), "frames": int(len(found[n])),
                       "faces_found": int(found[n].sum()), "tracked": int(tracks[n]["ok"].sum())}
                      for i, n in usable],
            "problems": self.problems,
            "texture_size": self.size,
            "deformation_modes": int(self.deformation.basis.shape[0]),
            "crop_drift_texels": {
                "mean": round(float(drift.mean()), 4) if len(drift) else None,
                "p95": round(float(np.percentile(drift, 95)), 4) if len(drift) else None,
                "max": round(float(drift.max()), 4) if len(drift) else None,
            },
            "seconds": round(time.time() - self.started, 1),
        })
        ds.atomic_write_text(self.out / "report.json", json.dumps(report, indent=1) + "\n")
        return report


def _quantise(patches: Sequence[np.ndarray], roi: tuple[int, int, int, int]) -> np.ndarray:
    """Patches in [0, 1] -> (N, h, w, 3) uint8, as the region datasets store them."""
    if not len(patches):
        return np.zeros((0, roi[3], roi[2], 3), np.uint8)
    return (np.clip(np.stack(patches), 0, 1) * 255 + 0.5).astype(np.uint8)


def _camera_switches(windows: list[dict[str, np.ndarray]]) -> int:
    """Triangles changing camera between consecutive frames: within each window (the graph cut's temporal
    term) and between a window's last frame and the next one's first."""
    from facerig.capture.multiview import camera_switches

    total, prev = 0, None
    for w in windows:
        labels = w["labels"]
        total += camera_switches(labels) + (0 if prev is None else int((labels[0] != prev).sum()))
        prev = labels[-1]
    return total


def _frames_of_take(views: list[ClipInfo]):
    """Frames of all views in lockstep (a synchronised take ends with its shortest video)."""
    iters = [frames(v.path) for v in views]
    while True:
        batch = []
        for it in iters:
            try:
                batch.append(next(it))
            except StopIteration:
                return
        yield batch


def write_head(head_dir: Path, texture: np.ndarray, neutral: np.ndarray, basis: np.ndarray, template: Template) -> None:
    """The performer's head: fitted neutral shape, PCA deformation basis, static texture, frontal camera."""
    size = texture.shape[0]
    extent = neutral.max(0) - neutral.min(0)
    fov = 25.0
    distance = 0.5 * float(extent[1]) / 0.85 / math.tan(math.radians(fov) / 2) + float(neutral[:, 2].max())
    camera = CameraSpec(fov_y_deg=fov, position=(0.0, 0.0, round(distance, 1)), target=(0.0, 0.0, 0.0),
                        up=(0.0, 1.0, 0.0), near=round(distance / 10, 1), far=round(distance * 4, 1))
    spec = HeadSpec(name="performer", texture=TextureSpec("texture.png", size, size), mesh=MeshSpec("mesh.safetensors"),
                    metres_per_unit=0.001, camera=camera, regions=())
    save_head(head_dir, spec, (np.clip(texture, 0, 1) * 255 + 0.5).astype(np.uint8), neutral.astype(np.float32),
              template.triangles, template.uvs, basis.astype(np.float32))


def crop_drift(track: dict[str, np.ndarray], template: Template, camera: PinholeCamera,
               rois: dict[str, tuple[int, int, int, int]], size: int) -> np.ndarray:
    """Frame-to-frame motion, in texels, of FaceMesh landmarks seen through the tracked mesh's UV layout.

    For each semantic landmark inside a region, its detected image position is located on the tracked
    mesh's projection; its UV there, in texels, should stay put while tracking holds.  Returns the
    per-step displacements of all such landmarks between consecutive tracked frames.
    """
    from facerig.geom.raster import locate

    ids = [v for v in SEMANTIC_LANDMARKS.values()
           if any(len(vertices_in_roi(template.uvs[[v]], roi, size, size)) for roi in rois.values())]
    if not ids:
        return np.zeros(0)
    lm_index = template.landmark_index[ids]
    uv_px = np.stack([template.uvs[:, 0] * size, (1 - template.uvs[:, 1]) * size], 1)
    prev = None
    out = []
    for i in range(len(track["ok"])):
        if not track["ok"][i]:
            prev = None
            continue
        vc = track["vertices_cam"][i].astype(np.float64)
        px = camera.project_camera(vc)
        pts = track["landmarks"][i][lm_index, :2].astype(np.float64)
        t, lam = locate(pts, px[template.triangles], depth=-vc[template.triangles, 2], cell=1.0)
        good = t >= 0
        texel = np.full((len(ids), 2), np.nan)
        texel[good] = np.einsum("nk,nkd->nd", lam[good], uv_px[template.triangles[t[good]]])
        if prev is not None:
            d = np.linalg.norm(texel - prev, axis=1)
            out.append(d[np.isfinite(d)])
        prev = texel
    return np.concatenate(out) if out else np.zeros(0)


def write_figures(out: Path, manifest: ds.Manifest, tracks: dict, usable: list) -> None:
    """A contact sheet of region crops over time per region, and the tracking error per frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    fig_dir = out / "figures"
    fig_dir.mkdir(exist_ok=True)
    for region in manifest.regions:
        tiles = []
        for _, name in usable:
            path = out / "regions" / region.name / f"{name}.safetensors"
            if path.exists():
                p = ds.load_arrays(path)["patches"]
                if len(p):
                    tiles.append(p[np.linspace(0, len(p) - 1, min(8, len(p))).astype(int)])
        if not tiles:
            continue
        rows = [np.concatenate(list(t) + [np.zeros_like(t[0])] * (8 - len(t)), axis=1) for t in tiles]
        Image.fromarray(np.concatenate(rows, axis=0)).save(fig_dir / f"contact_{region.name}.png")
    fig, ax = plt.subplots(figsize=(10, 3.5))
    for _, name in usable:
        tr = tracks[name]
        x = np.arange(len(tr["ok"]))
        ax.plot(x, tr["rmse"], lw=1, label=name)
        bad = ~tr["ok"]
        if bad.any():
            ax.scatter(x[bad], np.zeros(bad.sum()), marker="x", color="red", s=12)
    ax.set_xlabel("frame")
    ax.set_ylabel("landmark RMSE (px)")
    ax.set_title("tracking error per frame (red x: frame left out)")
    ax.legend(fontsize=7, ncol=4)
    fig.tight_layout()
    fig.savefig(fig_dir / "tracking_error.png", dpi=100)
    plt.close(fig)


def run_cli(videos: Sequence[str], out: str, rig: str | None, regions: str | None, texture_size: int,
            max_frames: int | None, report: Callable[[str], None] = print) -> int:
    options = PrepareOptions(texture_size=texture_size, max_frames=max_frames)
    res = PrepareRun(videos, out, Path(regions) if regions else None, Path(rig) if rig else None,
                     options).run()
    share = res["frames_tracked"] / max(res["frames_total"], 1)
    report(f"prepare: {res['frames_tracked']}/{res['frames_total']} frames tracked ({share:.1%}), landmark RMSE "
           f"{res['landmark_rmse_px']} px, train {res['train_frames']} / val {res['val_frames']}; {out}/report.json")
    for p in res["problems"]:
        report(f"prepare: warning: {p}")
    return 0
