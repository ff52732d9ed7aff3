"""``facerig prepare``: videos of one performer -> a tracked, textured head and region datasets.

Stages, each cached under ``DATASET/work`` so an interrupted run resumes where it stopped:

1. landmarks: FaceMesh per frame of every clip (frames without a face are flagged, not dropped silently);
2. registration (paper §4.2): the template is fitted to the first clip's first face (similarity, the
   template's basis, Laplacian-regularised offsets), then to key frames chosen for diversity (rigid +
   offsets); a 20-mode PCA deformation model is built from those registered shapes;
3. tracking (paper §4.4): per frame pose and deformation coefficients from landmarks and intensity,
   warm-started; frames that fail are flagged and left out;
4. textures (paper §4.3, one camera): a static texture from many frames, and per tracked frame the
   region patches unwrapped through that frame's tracked mesh;
5. the dataset: manifest, per-region arrays, report.json and figures.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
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


def _signature(*parts) -> str:
    return hashlib.sha1(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _clip_signature(info: ClipInfo) -> list:
    st = info.path.stat()
    return [str(info.path.resolve()), st.st_size, int(st.st_mtime)]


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
def prepare(
    videos: Sequence[str | Path],
    out: str | Path,
    regions_file: Path | None = None,
    rig_file: Path | None = None,
    options: PrepareOptions = PrepareOptions(),
    template: Template | None = None,
    progress: bool = True,
) -> dict:
    """Run (or resume) the capture pipeline; returns the report written to ``out/report.json``."""
    from facerig.capture.geometry import EXPRESSION_WEIGHTS, DeformationModel, register
    from facerig.capture.tracking import FaceTracker
    from facerig.geom.mesh import vertex_normals

    started = time.time()
    rig = None
    if rig_file is not None:
        from facerig.capture.rig import load_rig

        rig = load_rig(rig_file)
        if len(rig) != len(videos):
            raise FacerigError(f"--rig {rig_file}: {len(rig)} cameras but {len(videos)} videos; a multi-view take "
                               f"is one video per camera, in the rig's order")
    bar = _tqdm_progress if progress else _no_progress
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    work = _Work(out)
    template = template or Template.default()
    regions_cfg = load_regions(regions_file)
    size = options.texture_size
    rois = scaled_rois(regions_cfg, size)
    uvmap = UVMap.build(template.triangles, template.uvs, size)
    region_vertices = {}
    for name, roi in rois.items():
        idx = vertices_in_roi(template.uvs, roi, size, size)
        if len(idx) == 0:
            raise FacerigError(f"{regions_file or DEFAULT_REGIONS}: region {name!r} roi {list(roi)} holds no vertex")
        region_vertices[name] = idx

    # 1. clips and landmarks ------------------------------------------------------------------------------
    infos: list[ClipInfo] = []
    names: list[str] = []
    taken: set[str] = set()
    problems: list[str] = []
    for v in videos:
        try:
            infos.append(probe(v))
            names.append(clip_name(Path(v), taken))
        except FacerigError as exc:
            problems.append(str(exc))
            log.error("%s (skipped)", exc)
    if not infos:
        raise FacerigError("no readable video: " + "; ".join(problems))
    landmarks: dict[str, np.ndarray] = {}
    found: dict[str, np.ndarray] = {}
    for info, name in zip(infos, names, strict=True):
        cache = work.root / f"landmarks_{name}.npz"
        sig = _signature(_clip_signature(info), options.max_frames)
        if work.fresh(f"landmarks/{name}", sig, cache):
            with np.load(cache, allow_pickle=False) as z:
                landmarks[name], found[name] = z["landmarks"], z["found"]
        else:
            lm, ok = detect_landmarks(info, options.max_frames, bar)
            np.savez(cache, landmarks=lm, found=ok)
            work.done(f"landmarks/{name}", sig)
            landmarks[name], found[name] = lm, ok
        if not found[name].any():
            problems.append(f"{info.path}: no face found in any frame")
            log.error("%s: no face found in any frame (skipped)", info.path)
        else:
            gaps = int((~found[name]).sum())
            if gaps:
                log.warning("%s: no face in %d of %d frames (flagged, left out)", info.path, gaps, len(found[name]))
    usable = [(i, n) for i, n in zip(infos, names, strict=True) if found[n].any()]
    views: list[ClipInfo] = []
    if rig is not None:
        # A synchronised take: the first camera's video is tracked, every camera contributes texture.
        if len(infos) != len(rig):
            raise FacerigError("--rig: every video of the take must be readable: " + "; ".join(problems))
        for info, cam in zip(infos, rig, strict=True):
            if (info.width, info.height) != (cam.width, cam.height):
                raise FacerigError(f"--rig: {info.path} is {info.width}x{info.height}, its camera says "
                                   f"{cam.width}x{cam.height}")
        views = infos
        usable = [(i, n) for i, n in usable if i is infos[0]]
        if not usable:
            raise FacerigError(f"no face found in the reference view {infos[0].path}")
    if not usable:
        raise FacerigError("no face found in any video: " + "; ".join(problems))

    # 2. registration and the deformation model ------------------------------------------------------------
    head_dir = out / "head"
    model_path = work.root / "deformation.safetensors"
    neutral_path = work.root / "neutral.npz"
    sig = _signature([work.state.get(f"landmarks/{n}") for _, n in usable], options.key_frames,
                     options.deformation_modes)
    if work.fresh("registration", sig, model_path, neutral_path):
        deformation = DeformationModel.load(model_path)
        with np.load(neutral_path, allow_pickle=False) as z:
            neutral = z["neutral"]
    else:
        first_clip = usable[0][1]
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
        pool = [(n, int(i)) for _, n in usable for i in np.flatnonzero(found[n])]
        pool_shapes = np.stack([template.landmarks_to_vertices(landmarks[n][i]) for n, i in pool])
        keys = choose_key_frames(pool_shapes, options.key_frames)
        every = np.arange(len(neutral))
        shapes = [neutral]
        for k in bar(keys, len(keys), "registration"):
            n, i = pool[k]
            tgt = template.landmarks_to_vertices(landmarks_to_head_space(landmarks[n][i]))
            fit = register(neutral, template.triangles, np.zeros((0, *neutral.shape)), tgt,
                           vertex_normals(tgt, template.triangles), (every, tgt), fit_scale=True,
                           fit_basis=False, fit_offsets=True, weights=EXPRESSION_WEIGHTS, init=neutral_fit.pose)
            shapes.append(fit.shape)
        deformation = DeformationModel.fit(np.stack(shapes), n_components=options.deformation_modes)
        deformation = replace(deformation, mean=neutral) if hasattr(deformation, "mean") else deformation
        deformation.save(model_path)
        np.savez(neutral_path, neutral=neutral)
        work.done("registration", sig)

    # 3. tracking -----------------------------------------------------------------------------------------
    tracks: dict[str, dict[str, np.ndarray]] = {}
    face_size = float(np.linalg.norm(neutral.max(0) - neutral.min(0)))
    for info, name in usable:
        path = out / "tracking" / f"{name}.safetensors"
        sig = _signature(work.state.get("registration"), work.state.get(f"landmarks/{name}"), options.fov_y_deg,
                         options.max_rmse_fraction)
        if work.fresh(f"tracking/{name}", sig, path):
            tracks[name] = ds.load_arrays(path)
            continue
        camera = _tracking_camera(info, rig, options)
        tracker = FaceTracker(deformation.mean, deformation.basis, deformation.stddev, template.triangles, camera)
        n_frames = len(found[name])
        k = deformation.basis.shape[0]
        pose = np.full((n_frames, 7), np.nan)
        coeffs = np.full((n_frames, k), np.nan)
        verts = np.full((n_frames, len(neutral), 3), np.nan, np.float32)
        rmse = np.full(n_frames, np.nan)
        ok = np.zeros(n_frames, bool)
        reasons: list[str] = [""] * n_frames
        for i, rgb in enumerate(bar(frames(info.path), n_frames, f"tracking {name}")):
            if i >= n_frames:
                break
            lm2d = template.landmarks_to_vertices(landmarks[name][i][:, :2]) if found[name][i] else None
            res = tracker.track(rgb.astype(np.float64) / 255.0, lm2d)
            # A face-size-relative threshold on top of the tracker's own check.
            px_face = face_size * camera.fy / max(float(np.median(res.vertices[:, 2])), 1e-6) if res.ok else 0
            if res.ok and res.landmark_rmse_px > options.max_rmse_fraction * px_face:
                res = replace(res, ok=False, reason=f"landmark RMSE {res.landmark_rmse_px:.1f} px too high")
            ok[i] = res.ok
            reasons[i] = res.reason or ("" if res.ok else "tracking failed")
            if res.ok:
                pose[i] = res.pose.as_vector()
                coeffs[i] = res.coeffs
                verts[i] = res.vertices
                rmse[i] = res.landmark_rmse_px
        tracks[name] = {"pose": pose, "coeffs": coeffs, "vertices_cam": verts, "rmse": rmse, "ok": ok,
                        "landmarks": landmarks[name].astype(np.float32)}
        ds.save_arrays(path, tracks[name], metadata={"reasons": json.dumps(reasons)})
        work.done(f"tracking/{name}", sig)

    # 4. textures: static texture, then region patches per tracked frame -------------------------------------
    cam_of = {n: _tracking_camera(i, rig, options) for i, n in usable}
    if rig is not None:
        return _finish_multiview(out, work, usable, views, rig, tracks, found, template, deformation, neutral,
                                 rois, region_vertices, uvmap, options, problems, infos, started, bar)
    static_path = head_dir / "texture.png"
    sig_tex = _signature([work.state.get(f"tracking/{n}") for _, n in usable], size, options.static_frames)
    if work.fresh("static_texture", sig_tex, static_path, head_dir / "head.toml"):
        from PIL import Image

        static = np.asarray(Image.open(static_path).convert("RGB"), np.float64) / 255.0
    else:
        acc = TextureAccumulator(size)
        picks = [(n, int(i)) for _, n in usable for i in np.flatnonzero(tracks[n]["ok"])]
        step = max(1, len(picks) // options.static_frames)
        wanted: dict[str, set[int]] = {}
        for n, i in picks[::step]:
            wanted.setdefault(n, set()).add(i)
        for info, name in usable:
            for i, rgb in enumerate(frames(info.path)):
                if i in wanted.get(name, ()):
                    tex, w = unwrap(rgb / 255.0, tracks[name]["vertices_cam"][i].astype(np.float64),
                                    template.triangles, cam_of[name], uvmap)
                    acc.add(tex, w)
        static = acc.result(uvmap.covered)
        write_head(head_dir, static, neutral, deformation.basis, template)
        work.done("static_texture", sig_tex)

    manifest = ds.Manifest(
        texture_size=size,
        regions=[ds.RegionEntry(n, list(rois[n]), region_vertices[n].tolist()) for n in rois],
        clips=[ds.ClipEntry(n, str(i.path), i.fps, i.width, i.height, len(found[n])) for i, n in usable],
    )
    for info, name in usable:
        tr = tracks[name]
        reasons = {}
        for i in range(len(tr["ok"])):
            reason = None
            if not found[name][i]:
                reason = "no face found"
            elif not tr["ok"][i]:
                reason = "tracking failed"
            reasons[i] = reason
            manifest.frames.append(ds.FrameEntry(
                clip=name, index=i, t=i / info.fps, tracked=bool(tr["ok"][i]), split="",
                landmark_rmse_px=None if not tr["ok"][i] else round(float(tr["rmse"][i]), 4), reason=reason))
    ds.split_frames(manifest.frames, [n for _, n in usable], options.val_fraction)

    drift_all = []
    for info, name in usable:
        files = [out / "regions" / r / f"{name}.safetensors" for r in rois]
        sig = _signature(sig_tex, rois, work.state.get(f"tracking/{name}"))
        if work.fresh(f"regions/{name}", sig, *files):
            continue
        tr = tracks[name]
        keep = np.flatnonzero(tr["ok"])
        per_region = {r: [] for r in rois}
        for i, rgb in enumerate(bar(frames(info.path), len(tr["ok"]), f"textures {name}")):
            if i >= len(tr["ok"]):
                break
            if not tr["ok"][i]:
                continue
            vc = tr["vertices_cam"][i].astype(np.float64)
            zbuf = depth_buffer(vc, template.triangles, cam_of[name])
            for r, roi in rois.items():
                tex, w = unwrap(rgb / 255.0, vc, template.triangles, cam_of[name], uvmap, roi=roi, zbuf=zbuf)
                x, y, rw, rh = roi
                base = static[y : y + rh, x : x + rw]
                a = np.clip(w / 0.25, 0.0, 1.0)[..., None]  # grazing or hidden texels fall back to the static
                per_region[r].append(np.clip(a * tex + (1 - a) * base, 0, 1))
        shapes = deformation.mean[None] + np.einsum("nk,kvd->nvd", np.nan_to_num(tr["coeffs"][keep]), deformation.basis)
        for r, patches in per_region.items():
            arr = (np.stack(patches) * 255 + 0.5).astype(np.uint8) if patches else np.zeros((0, rois[r][3], rois[r][2], 3), np.uint8)
            ds.save_arrays(out / "regions" / r / f"{name}.safetensors", {
                "patches": arr,
                "vertices": shapes[:, region_vertices[r]].astype(np.float32),
                "frame": keep.astype(np.int32),
            })
        work.done(f"regions/{name}", sig)

    # 5. drift, report, figures -------------------------------------------------------------------------
    for _, name in usable:
        drift_all.append(crop_drift(tracks[name], template, cam_of[name], rois, size))
    drift = np.concatenate([d for d in drift_all if len(d)]) if any(len(d) for d in drift_all) else np.zeros(0)
    manifest.save(out)
    total = sum(len(found[n]) for _, n in usable) + sum(i.frames for i in infos if i not in [u[0] for u in usable])
    tracked = sum(int(tracks[n]["ok"].sum()) for _, n in usable)
    all_rmse = np.concatenate([tracks[n]["rmse"][tracks[n]["ok"]] for _, n in usable])
    report = {
        "frames_total": int(total),
        "frames_tracked": int(tracked),
        "landmark_rmse_px": round(float(np.sqrt(np.mean(all_rmse**2))), 4) if len(all_rmse) else None,
        "regions": [{"name": n, "width": rois[n][2], "height": rois[n][3], "vertex_count": int(len(region_vertices[n]))}
                    for n in rois],
        "train_frames": sum(1 for f in manifest.frames if f.split == "train"),
        "val_frames": sum(1 for f in manifest.frames if f.split == "val"),
        "clips": [{"name": n, "path": str(i.path), "frames": int(len(found[n])),
                   "faces_found": int(found[n].sum()), "tracked": int(tracks[n]["ok"].sum())} for i, n in usable],
        "problems": problems,
        "texture_size": size,
        "deformation_modes": int(deformation.basis.shape[0]),
        "crop_drift_texels": {
            "mean": round(float(drift.mean()), 4) if len(drift) else None,
            "p95": round(float(np.percentile(drift, 95)), 4) if len(drift) else None,
            "max": round(float(drift.max()), 4) if len(drift) else None,
        },
        "seconds": round(time.time() - started, 1),
    }
    ds.atomic_write_text(out / "report.json", json.dumps(report, indent=1) + "\n")
    write_figures(out, manifest, tracks, usable)
    return report


def _tracking_camera(info: ClipInfo, rig, options: PrepareOptions) -> PinholeCamera:
    """The camera tracking works in: the rig's reference camera without its extrinsics, else an assumed fov."""
    if rig is None:
        return PinholeCamera.from_fov(info.width, info.height, options.fov_y_deg)
    c = rig[0]
    return PinholeCamera(c.width, c.height, c.fx, c.fy, c.cx, c.cy)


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


def _finish_multiview(out, work, usable, views, rig, tracks, found, template, deformation, neutral, rois,
                      region_vertices, uvmap, options, problems, infos, started, bar, window: int = 25) -> dict:
    """Textures from every camera of a take: per-triangle camera choice (graph cut with the temporal term,
    over windows of ``window`` frames), assembled with Poisson seams; then the same dataset and report."""
    from facerig.capture.multiview import assemble_texture, camera_switches, select_cameras, uv_layout

    size = options.texture_size
    _, name = usable[0]
    tr = tracks[name]
    to_world = np.linalg.inv(rig[0].extrinsics)
    ok = np.flatnonzero(tr["ok"])
    layout = uv_layout(template.triangles, template.uvs, size)
    per_region = {r: [] for r in rois}
    acc = TextureAccumulator(size)
    switches = 0
    buffer: list[tuple[int, np.ndarray, np.ndarray]] = []
    prev_labels = None

    def flush() -> None:
        nonlocal switches, prev_labels
        if not buffer:
            return
        labels = select_cameras([(v, imgs) for _, v, imgs in buffer], template.triangles, rig)
        switches += camera_switches(labels) + (0 if prev_labels is None else int((labels[0] != prev_labels).sum()))
        prev_labels = labels[-1]
        for (_, v, imgs), lab in zip(buffer, labels, strict=True):
            tex, mask = assemble_texture(v, template.triangles, template.uvs, rig, imgs, lab, size, layout=layout)
            acc.add(tex, mask.astype(float))
            for r, (x, y, w, h) in rois.items():
                per_region[r].append(tex[y : y + h, x : x + w])
        buffer.clear()

    for i, batch in enumerate(bar(_frames_of_take(views), len(tr["ok"]), "multi-view textures")):
        if i >= len(tr["ok"]):
            break
        if not tr["ok"][i]:
            continue
        vc = tr["vertices_cam"][i].astype(np.float64)
        world = vc @ to_world[:3, :3].T + to_world[:3, 3]
        buffer.append((i, world, [b.astype(np.float64) / 255.0 for b in batch]))
        if len(buffer) >= window:
            flush()
    flush()
    static = acc.result(uvmap.covered)
    head_dir = out / "head"
    write_head(head_dir, static, neutral, deformation.basis, template)
    # Region patches: texels no camera saw take the static texture.
    shapes = deformation.mean[None] + np.einsum("nk,kvd->nvd", np.nan_to_num(tr["coeffs"][ok]), deformation.basis)
    for r, patches in per_region.items():
        x, y, w, h = rois[r]
        base = static[y : y + h, x : x + w]
        arr = np.stack([np.where(p.sum(-1, keepdims=True) > 0, p, base) for p in patches]) if patches else \
            np.zeros((0, h, w, 3))
        ds.save_arrays(out / "regions" / r / f"{name}.safetensors", {
            "patches": (np.clip(arr, 0, 1) * 255 + 0.5).astype(np.uint8),
            "vertices": shapes[:, region_vertices[r]].astype(np.float32),
            "frame": ok[: len(arr)].astype(np.int32),
        })
    manifest = ds.Manifest(
        texture_size=size,
        regions=[ds.RegionEntry(n, list(rois[n]), region_vertices[n].tolist()) for n in rois],
        clips=[ds.ClipEntry(name, str(usable[0][0].path), usable[0][0].fps, usable[0][0].width,
                            usable[0][0].height, len(found[name]))],
    )
    for i in range(len(tr["ok"])):
        reason = None if tr["ok"][i] else ("no face found" if not found[name][i] else "tracking failed")
        manifest.frames.append(ds.FrameEntry(clip=name, index=i, t=i / usable[0][0].fps, tracked=bool(tr["ok"][i]),
                                             split="", landmark_rmse_px=None if not tr["ok"][i] else
                                             round(float(tr["rmse"][i]), 4), reason=reason))
    ds.split_frames(manifest.frames, [name], options.val_fraction)
    manifest.save(out)
    rmse = tr["rmse"][tr["ok"]]
    report = {
        "frames_total": int(len(tr["ok"])),
        "frames_tracked": int(tr["ok"].sum()),
        "landmark_rmse_px": round(float(np.sqrt(np.mean(rmse**2))), 4) if len(rmse) else None,
        "regions": [{"name": n, "width": rois[n][2], "height": rois[n][3], "vertex_count": int(len(region_vertices[n]))}
                    for n in rois],
        "train_frames": sum(1 for f in manifest.frames if f.split == "train"),
        "val_frames": sum(1 for f in manifest.frames if f.split == "val"),
        "cameras": len(rig),
        "camera_switches": int(switches),
        "problems": problems,
        "texture_size": size,
        "deformation_modes": int(deformation.basis.shape[0]),
        "seconds": round(time.time() - started, 1),
    }
    ds.atomic_write_text(out / "report.json", json.dumps(report, indent=1) + "\n")
    write_figures(out, manifest, tracks, usable)
    return report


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
    res = prepare(videos, out, Path(regions) if regions else None, Path(rig) if rig else None, options)
    share = res["frames_tracked"] / max(res["frames_total"], 1)
    report(f"prepare: {res['frames_tracked']}/{res['frames_total']} frames tracked ({share:.1%}), landmark RMSE "
           f"{res['landmark_rmse_px']} px, train {res['train_frames']} / val {res['val_frames']}; {out}/report.json")
    for p in res["problems"]:
        report(f"prepare: warning: {p}")
    return 0
