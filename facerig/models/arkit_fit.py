"""``facerig map DATASET --head HEAD``: fit the head's ARKit mapping (``HEAD/arkit_mapping.json``) on its
own training data, where both sides are known for every tracked frame:

- the ARKit coefficients the ``landmarks`` capture mode would estimate: the expression features of the
  frame's FaceMesh landmarks (``DATASET/tracking/CLIP.safetensors``), through the calibration of the
  dataset's own performer (its first :data:`NEUTRAL_FRAMES` tracked frames are the neutral, as
  ``prepare`` assumes the first frame is; the range is the 1st to 99th percentile over the dataset);
- the latents the head's region models' encoders give the frame's patches and vertices
  (``DATASET/regions/NAME/CLIP.safetensors``).

:func:`facerig.wire.arkit_map.fit_mapping` then fits both directions per region (ridge regression), the
coefficient -> latent map reading only the coefficients landmarks support
(:data:`facerig.control.calibration.SUPPORTED`) of the region's own part of the face
(:data:`facerig.wire.arkit_map.REGION_AREAS`), with a radial-basis correction where cross-validation
says it helps (:func:`facerig.wire.arkit_map.fit_kernel`).  The file's ``fit`` keeps the sample count, the R^2
per axis and the dataset performer's calibration.  Why a command of its own and not a step of ``facerig
train``: the mapping needs every region's trained model at once, and a region retrained later is
re-mapped with one command.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from facerig.errors import FacerigError

log = logging.getLogger(__name__)

NEUTRAL_FRAMES = 5


def dataset_samples(dataset: str | Path, head_dir: str | Path, registry: Any = None,
                    frames: str = "all") -> dict[str, Any]:
    """Per tracked frame of ``dataset`` (``frames``: "all", "train" or "val"): its features (N, F), the
    head's encoder latents {region: (N, D)} and the dataset performer's calibration."""
    from facerig.capture.dataset import Manifest, load_arrays
    from facerig.capture.expressions import landmark_features
    from facerig.control.calibration import calibrate
    from facerig.head import load_head
    from facerig.registry import Registry, load_region_models

    root = Path(dataset)
    manifest = Manifest.load(root)
    head = load_head(head_dir)
    models = load_region_models(head, registry or Registry())
    reference = head.vertices.astype(np.float64)
    split = {(f.clip, f.index): f.split for f in manifest.frames if f.tracked}
    feats: list[np.ndarray] = []
    lat: dict[str, list[np.ndarray]] = {r: [] for r in models}
    for clip in manifest.clips:
        tpath = root / "tracking" / f"{clip.name}.safetensors"
        if not tpath.exists():
            continue
        track = load_arrays(tpath)
        per_region = {}
        for r in models:
            path = root / "regions" / r / f"{clip.name}.safetensors"
            if not path.exists():
                raise FacerigError(f"{path}: missing: the dataset has no {r!r} frames for clip {clip.name}")
            per_region[r] = load_arrays(path)
        index = per_region[next(iter(models))]["frame"]
        keep = np.array([frames == "all" or split.get((clip.name, int(i))) == frames for i in index], bool)
        for r, arrays in per_region.items():
            if not np.array_equal(arrays["frame"], index):
                raise FacerigError(f"{root}: regions disagree on the frames of clip {clip.name}")
            z = models[r].encode_batch(arrays["patches"][keep].astype(np.float32) / 255.0, arrays["vertices"][keep])
            lat[r].append(np.asarray(z, np.float64))
        for i in index[keep]:
            feats.append(landmark_features(track["landmarks"][int(i)].astype(np.float64), reference))
    if not feats:
        raise FacerigError(f"{root}: no tracked frames with landmarks")
    x = np.array(feats)
    cal = calibrate(x, neutral_frames=NEUTRAL_FRAMES)
    return {"features": x, "latents": {r: np.concatenate(v) for r, v in lat.items()}, "calibration": cal}


def fit_head_mapping(dataset: str | Path, head_dir: str | Path, registry: Any = None, ridge: float = 1e-3,
                     write: bool = True, frames: str = "all", kernel: bool = True, all_inputs: bool = False) -> Any:
    """Fit ``head_dir``'s ARKit mapping on ``dataset`` (module docstring) and write it into the head folder.
    ``frames``: "all" tracked frames (the most data: a head's mapping for the show), or "train" only (so
    that the validation frames can measure it: the capture campaign's quality run).  ``kernel``: the
    coefficient -> latent maps get their radial-basis correction where cross-validation over stretches
    of the clip says it helps (a VAE's latent axes are seldom linear in the coefficients); False: affine
    only.  ``all_inputs``: each region's latents are fitted on every supported coefficient, not only its
    own part of the face's (:data:`facerig.wire.arkit_map.REGION_AREAS`)."""
    from facerig.control.calibration import SUPPORTED
    from facerig.wire.arkit_map import FILE_NAME, ArkitMapping, fit_mapping, region_inputs, save_mapping

    s = dataset_samples(dataset, head_dir, registry, frames=frames)
    cal = s["calibration"]
    coefficients = np.array([cal.coefficients(f) for f in s["features"]])
    inputs = {r: list(SUPPORTED) if all_inputs else region_inputs(r, SUPPORTED) for r in s["latents"]}
    try:
        fitted = fit_mapping(coefficients, s["latents"], ridge=ridge, inputs=inputs, kernel=kernel)
    except ValueError as exc:
        raise FacerigError(f"{dataset}: the mapping cannot be fitted ({exc})") from None
    fit = {**fitted.fit, "dataset": str(dataset), "frames": frames, "calibration": cal.to_json(),
           "inputs": "landmark-estimated ARKit coefficients (facerig.control.calibration.SUPPORTED)"
                     + ("" if all_inputs else ", each region on its own part of the face's (REGION_AREAS)")}
    mapping = ArkitMapping(fitted.regions, source=str(Path(head_dir) / FILE_NAME), fit=fit)
    if write:
        save_mapping(mapping, Path(head_dir) / FILE_NAME)
    return mapping
