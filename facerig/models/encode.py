"""``facerig encode HEAD VIDEO --out FILE``: a captured sequence -> a parameter track (SPEC §1).

Per frame of the video, the same path as ``facerig prepare`` took for the head's training frames:

1. FaceMesh landmarks (:class:`facerig.capture.facemesh.FaceMeshVideo`, tracking mode);
2. model-based tracking (:class:`facerig.capture.tracking.FaceTracker`) of the HEAD's neutral mesh and
   deformation basis, with the coefficient prior ``prepare`` used (its ``stddev`` was the deformation
   model's, which equals the norm of each basis row), a pinhole camera of ``fov_y_deg`` (30 degrees, as
   ``prepare``) and ``prepare``'s face-size-relative landmark error limit;
3. per region, the ROI of the frame unwrapped through the tracked mesh into texture space, hidden or
   grazing texels blended with the head's static texture as in ``prepare``, quantised to 8 bits like
   the training patches; the region's vertices from the tracked shape (neutral + basis . coeffs) in head
   space;
4. ``model.encode(patch, vertices)`` per region.

A frame that is not tracked (no face, or tracking failed) carries the previous frame's latents and is
marked ``"tracked": false``; frames before the first tracked one take its latents.  A video in which no
frame is tracked is an error.

Output by extension: ``.jsonl`` / ``.ndjson`` / ``.json`` JSON Lines, one object per frame
``{"t": s, "eyes": [x, y], "mouth": [x, y], "tracked": true}``; ``.csv`` a header
``t,eyes.0,eyes.1,mouth.0,mouth.1,tracked`` (one ``REGION.k`` column per latent axis; ``tracked`` 1/0
last).  The file is written atomically.

The command around it is :mod:`facerig.cli.encode`.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from facerig.errors import FacerigError
from facerig.wire.track import track_format, write_track

log = logging.getLogger(__name__)

DEFAULT_FOV_Y_DEG = 30.0  # PrepareOptions.fov_y_deg
MAX_RMSE_FRACTION = 0.04  # PrepareOptions.max_rmse_fraction
DECIMALS = 5


def encode_video(
    head_dir: str | Path,
    video: str | Path,
    out_file: str | Path,
    registry=None,
    fov_y_deg: float = DEFAULT_FOV_Y_DEG,
    max_frames: int | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Encode ``video`` through ``head_dir``'s region models into the track ``out_file``.

    Returns a summary: ``frames``, ``tracked``, ``regions`` and ``out``.
    """
    from facerig.capture.camera import PinholeCamera
    from facerig.capture.facemesh import FaceMeshVideo
    from facerig.capture.template import Template
    from facerig.capture.texture import UVMap, depth_buffer, unwrap
    from facerig.capture.tracking import FaceTracker
    from facerig.capture.video import frames, probe
    from facerig.geom.raster import rasterize
    from facerig.head import load_head
    from facerig.registry import Registry, load_region_models

    out_file = Path(out_file)
    track_format(out_file)  # a bad extension fails before any work
    head = load_head(head_dir)
    if not head.regions:
        raise FacerigError(f"{head.root}: the head has no regions to encode")
    models = load_region_models(head, registry or Registry())
    try:
        template = Template.from_head(head)
    except ValueError as exc:
        raise FacerigError(str(exc)) from None
    info = probe(video)
    camera = PinholeCamera.from_fov(info.width, info.height, fov_y_deg)
    k = len(head.basis)
    # The prior's scale as prepare tracked the training frames: there the tracker got the deformation
    # model's stddev (mm), and a basis row is its unit direction times that stddev, i.e. its norm.
    stddev = np.maximum(np.linalg.norm(head.basis.reshape(k, -1), axis=1), 1e-9) if k else np.ones(0)
    tracker = FaceTracker(head.vertices, head.basis, stddev, head.triangles, camera)
    tw, th = head.spec.texture.width, head.spec.texture.height
    tex_px = np.stack([head.uvs[:, 0] * tw, (1.0 - head.uvs[:, 1]) * th], 1).astype(np.float64)
    tri_id, bary = rasterize(tex_px[head.triangles], tw, th)
    uvmap = UVMap(tw, tri_id, bary)
    static = head.texture.astype(np.float64) / 255.0
    neutral = head.vertices.astype(np.float64)
    basis = head.basis.astype(np.float64)
    face_size = float(np.linalg.norm(neutral.max(0) - neutral.min(0)))
    names = [r.name for r in head.regions]

    it = frames(info.path)
    if progress:
        try:
            from tqdm import tqdm

            it = tqdm(it, total=info.frames or None, desc=f"encode {info.path.name}", unit="frame", leave=False)
        except ImportError:
            pass
    rows: list[dict[str, Any]] = []
    last: dict[str, list[float]] | None = None
    pending = 0  # frames before the first tracked one, filled in once it comes
    n_tracked = 0
    with FaceMeshVideo() as fm:
        for i, rgb in enumerate(it):
            if max_frames is not None and i >= max_frames:
                break
            lm = fm(rgb)
            lm2d = template.landmarks_to_vertices(lm[:, :2]) if lm is not None else None
            res = tracker.track(rgb.astype(np.float64) / 255.0, lm2d)
            if res.ok:
                px_face = face_size * camera.fy / max(float(np.median(res.vertices[:, 2])), 1e-6)
                if res.landmark_rmse_px > MAX_RMSE_FRACTION * px_face:
                    res = replace(res, ok=False, reason=f"landmark RMSE {res.landmark_rmse_px:.1f} px too high")
                    tracker.reset()
            t = round(i / info.fps, 4)
            if not res.ok:
                log.debug("frame %d not tracked: %s", i, res.reason)
                if last is None:
                    pending += 1
                    rows.append({"t": t})
                else:
                    rows.append({"t": t, **last, "tracked": False})
                continue
            vc = np.asarray(res.vertices, np.float64)
            zbuf = depth_buffer(vc, head.triangles, camera)
            shape = neutral + np.tensordot(np.asarray(res.coeffs, np.float64), basis, axes=1) if k else neutral
            latents = {}
            frame = rgb / 255.0
            for spec in head.regions:
                x, y, w, h = spec.roi
                tex, wt = unwrap(frame, vc, head.triangles, camera, uvmap, roi=spec.roi, zbuf=zbuf)
                a = np.clip(wt / 0.25, 0.0, 1.0)[..., None]  # as prepare: grazing/hidden texels -> static
                patch = np.clip(a * tex + (1 - a) * static[y : y + h, x : x + w], 0.0, 1.0)
                patch = (np.floor(patch * 255 + 0.5) / 255.0).astype(np.float32)
                verts = shape[head.region_vertices[spec.name]].astype(np.float32)
                z = np.asarray(models[spec.name].encode(patch, verts), np.float64).reshape(-1)
                latents[spec.name] = [round(float(v), DECIMALS) for v in z]
            if last is None:
                for row in rows[:pending]:
                    row.update({**latents, "tracked": False})
            last = latents
            n_tracked += 1
            rows.append({"t": t, **latents, "tracked": True})
    if not rows:
        raise FacerigError(f"{info.path}: no frames could be decoded")
    if last is None:
        raise FacerigError(f"{info.path}: no face could be tracked in any of its {len(rows)} frames")
    write_track(out_file, rows, names)
    log.info("encode: %d frames, %d tracked -> %s", len(rows), n_tracked, out_file)
    return {"frames": len(rows), "tracked": n_tracked, "regions": names, "out": str(out_file)}
