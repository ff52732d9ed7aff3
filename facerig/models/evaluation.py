"""``facerig eval``: reconstruction metrics of a head's region models on a dataset (SPEC §6), and figures.

Every train and val frame of the dataset is passed through its region's model (encode, then decode),
and the reconstruction is compared with the frame:

- ``geometry_mad``: mean absolute difference over the region's vertices and their x, y, z coordinates,
  in metres (mesh units times the head's ``metres_per_unit``);
- ``texture_mae``: mean absolute error of RGB in [0, 1] over all texels and channels;
- ``psnr``: per frame ``10 log10(1 / MSE)`` (data range 1), averaged over the frames; a frame whose
  MSE is below 1e-10 counts as ``PSNR_CAP`` = 100 dB, so a perfect model gives 100, not infinity (the
  JSON stays valid);
- ``ssim``: per frame the SSIM of Wang et al. 2004 (Gaussian window sigma 1.5 truncated at 3.5 sigma,
  K1 = 0.01, K2 = 0.03, data range 1, population statistics), computed per channel and averaged over
  the channels, then averaged over the frames; the same numbers as
  ``skimage.metrics.structural_similarity(..., gaussian_weights=True, use_sample_covariance=False,
  data_range=1, channel_axis=-1)``, but it also accepts patches smaller than the 11-texel window.

and beside the texture MAE what the compositor shows of it:

- ``blended_mae``: the texture MAE after the Poisson blend the compositor applies (§5.2), into the
  frame's own surroundings: the reconstruction's gradients inside, the true patch's outermost ring as the
  border, compared over the texels inside the ring (:func:`blended_mae`).  A model that misses only the
  smooth shading of a held-out frame (the head turned in the room's light) scores near 0 here, since the
  blend takes the shading from the border; ``mean_patch_blended_mae`` is the same for the mean training
  patch;
- ``nearest_training_mae`` (val only; ``null`` on the training split, where it is 0): each val frame's texture
  MAE to the training patch nearest to it, averaged.  It is what a model that reproduced every training
  frame exactly, and nothing between them, would score on the held-out frames: a 2-D model can beat it
  only by interpolating between training frames, while PCA-20D can also add up components.  It tells
  apart a clip whose held-out frames show what the training frames show from one where they do not
  (:func:`nearest_training_mae`);

and two measures of what the paper claims for its VAE (sharper than PCA and the GPLVM; no ghosting when
interpolating):

- ``sharpness``: per split the ratio of the reconstructions' mean gradient magnitude to the ground
  truth's.  The gradient is taken on the grey image (Rec. 601 luma, ``0.299 R + 0.587 G + 0.114 B``) with
  forward differences, ``sqrt(dx^2 + dy^2)`` on the (H-1) x (W-1) texels where both exist; its mean over
  the texels and over the split's frames, of the reconstructions, divided by the same of the frames.
  1.0 is as sharp as the truth, below 1 blurred, above 1 noisier.  ``sharpness_score`` is
  ``|ratio - 1|`` (lower is better);
- ``interpolation_score``: along closed-to-open paths between real training frames (the
  ``INTERP_PAIRS`` most closed frames along the patches' first principal component, paired in order with
  the as many most open ones; see :func:`interpolation_pairs`), both ends are encoded and
  ``INTERP_POINTS`` points on the straight line between their latents (ends included) decoded; for each
  intermediate decode (ends excluded) the texture MAE to its nearest training patch; the score is the mean
  over the intermediates (lower is better).  A cross-fade (PCA) invents patches no frame shows (a half-open
  mouth with ghosted teeth) and scores worse than a model whose path passes through real expressions; a
  model that blurs scores badly too, since a blurred patch is near no real one.  For a latent space of more
  than two axes (PCA-20D) the path is the same straight line between the two codes.
  ``interpolation`` says which frames were paired (dataset frame indices), the points, and ``ends``: the
  same distance for the decodes of the two ends, the part of the score that is reconstruction error.

The dataset's patches are stored as 8-bit values; they are compared as ``value / 255``.  A split
without frames gets ``null`` for each metric.  :func:`evaluate` also reports ``"frames"`` per split.

The dataset must be the one the head's models were trained for: the same regions (ROI size and vertex
set) and the same performer (its ``head/`` neutral mesh equals the head's).  Anything else is refused
with one line that says what differs.

:func:`figures` draws the paper's latent preview (the latent plane sampled on a grid from -4 to +4,
texture decodes tiled) per head and region, and the closed-to-open interpolation per region: the two
training frames at the ends of the region's main axis of variation (the first principal component of
its patches; the "open" end is the one darker where the patches vary most, i.e. in the eye or mouth
opening), encoded by each head's model, and the decodes along the straight line between the two
latents, one head per row; :func:`figures` also draws, per region, the interpolation behind the score
(the first pair's decodes and below each its nearest training patch, with the distance; one pair of rows
per head) and a bar chart of the sharpness ratios of every head and region.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from facerig.errors import FacerigError

log = logging.getLogger(__name__)

SPLITS = ("train", "val")
METRICS = ("geometry_mad", "texture_mae", "psnr", "ssim")
PSNR_CAP = 100.0  # dB, for frames reconstructed (nearly) exactly
_MSE_FLOOR = 10.0 ** (-PSNR_CAP / 10.0)
SSIM_SIGMA = 1.5
SSIM_TRUNCATE = 3.5
_BATCH = 64  # frames reconstructed at once
LUMA = (0.299, 0.587, 0.114)  # Rec. 601 weights of the grey image the sharpness is measured on
INTERP_PAIRS = 4  # closed-to-open paths per region for the interpolation score
INTERP_POINTS = 9  # points on each path, ends included (the score uses the 7 between)
_NEAREST_CHUNK = 128  # training patches compared at once in the nearest-patch searches

# SPEC §6 / the paper's Table 1 (the VAE after 100 epochs): (train, val).
PAPER_REFERENCE: dict[str, dict[str, tuple[float, float]]] = {
    "eyes": {"geometry_mad": (0.000274, 0.000280), "texture_mae": (0.0150, 0.0163)},
    "mouth": {"geometry_mad": (0.000676, 0.000759), "texture_mae": (0.0116, 0.0125)},
}


# -- metrics ---------------------------------------------------------------------------------------------
def texture_mae(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per frame mean absolute error of (N, H, W, 3) images in [0, 1] -> (N,)."""
    a, b = _pair(a, b)
    return np.abs(a - b).reshape(len(a), -1).mean(1)


def psnr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per frame PSNR in dB of (N, H, W, 3) images with data range 1, capped at ``PSNR_CAP`` -> (N,)."""
    a, b = _pair(a, b)
    mse = ((a - b) ** 2).reshape(len(a), -1).mean(1)
    return np.minimum(10.0 * np.log10(1.0 / np.maximum(mse, _MSE_FLOOR)), PSNR_CAP)


def ssim(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per frame SSIM of (N, H, W, C) images with data range 1 (mean over pixels and channels) -> (N,)."""
    from scipy.ndimage import gaussian_filter

    a, b = _pair(a, b)
    c1, c2 = (0.01 * 1.0) ** 2, (0.03 * 1.0) ** 2
    sigma = (0.0, SSIM_SIGMA, SSIM_SIGMA, 0.0)

    def blur(x: np.ndarray) -> np.ndarray:
        return gaussian_filter(x, sigma=sigma, truncate=SSIM_TRUNCATE, mode="reflect")

    mu_a, mu_b = blur(a), blur(b)
    var_a = blur(a * a) - mu_a**2
    var_b = blur(b * b) - mu_b**2
    cov = blur(a * b) - mu_a * mu_b
    s = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a**2 + mu_b**2 + c1) * (var_a + var_b + c2))
    pad = int(SSIM_TRUNCATE * SSIM_SIGMA + 0.5)  # skimage leaves out the border the window overhangs
    h, w = a.shape[1:3]
    if h > 2 * pad and w > 2 * pad:
        s = s[:, pad : h - pad, pad : w - pad]
    return s.reshape(len(a), -1, a.shape[-1]).mean(1).mean(1)


def geometry_mad(a: np.ndarray, b: np.ndarray, metres_per_unit: float = 1.0) -> np.ndarray:
    """Per frame mean absolute difference of (N, V, 3) vertices over vertices and x, y, z, in metres."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape or a.ndim != 3:
        raise ValueError(f"vertices: shapes {a.shape} and {b.shape} differ or are not (N, V, 3)")
    return np.abs(a - b).reshape(len(a), -1).mean(1) * float(metres_per_unit)


def gradient_magnitude(images: np.ndarray) -> np.ndarray:
    """Per frame mean gradient magnitude of the grey image of (N, H, W, 3) images in [0, 1] -> (N,).

    Forward differences on Rec. 601 luma; a patch narrower or lower than 2 texels gives 0.
    """
    x = np.asarray(images, np.float32)
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"images: expected (N, H, W, 3), got {x.shape}")
    grey = x @ np.float32(LUMA)
    if grey.shape[1] < 2 or grey.shape[2] < 2:
        return np.zeros(len(grey))
    dx = grey[:, :-1, 1:] - grey[:, :-1, :-1]
    dy = grey[:, 1:, :-1] - grey[:, :-1, :-1]
    return np.sqrt(dx * dx + dy * dy).reshape(len(grey), -1).mean(1, dtype=np.float64)


def sharpness_ratio(reconstructions: np.ndarray, truths: np.ndarray) -> float | None:
    """Mean gradient magnitude of the reconstructions over that of the truths (1.0: as sharp); None
    when the truths are flat (no gradient to compare with)."""
    rec, gt = gradient_magnitude(reconstructions).sum(), gradient_magnitude(truths).sum()
    return finite_or_none(float(rec / gt)) if gt > 0 else None


def blended_mae(reconstructions: np.ndarray, truths: np.ndarray) -> np.ndarray:
    """Per frame texture MAE of the reconstruction after the compositor's Poisson blend into the frame's
    own surroundings -> (N,): the reconstruction's gradients inside, the true patch's outermost ring as
    the border (:class:`facerig.compose.texblend.TextureBlender`, its exact ``dst`` solve), compared with
    the truth over the texels inside the ring.  What a viewer sees of the model's error where the head
    around the region matched the frame: shading the blend takes from the border counts for nothing."""
    from facerig.compose.texblend import TextureBlender

    rec, gt = _pair(reconstructions, truths)
    n, h, w, _ = gt.shape
    if h < 3 or w < 3:
        return np.zeros(n)
    out = np.empty(n)
    for i in range(n):
        blended = TextureBlender(gt[i], (0, 0, w, h)).blend(rec[i].astype(np.float32))
        out[i] = np.abs(blended[1:-1, 1:-1] - gt[i, 1:-1, 1:-1]).mean()
    return out


def nearest_patches(queries: np.ndarray, references_u8: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each (M, H, W, 3) query in [0, 1] the index of the nearest (N, H, W, 3) 8-bit reference patch
    by texture MAE, and that MAE -> ((M,) int, (M,) float).

    Exact (every reference is compared, ``torch.cdist`` with p=1: float32 sums, ~1e-6 relative), in chunks
    of ``_NEAREST_CHUNK`` references so that they are never all in float.
    """
    import torch

    q = torch.from_numpy(np.ascontiguousarray(np.asarray(queries, np.float32).reshape(len(queries), -1)))
    refs = np.asarray(references_u8)
    if len(refs) == 0:
        raise ValueError("nearest_patches: no reference patches")
    if refs.shape[1:] != np.shape(queries)[1:]:
        raise ValueError(f"nearest_patches: queries {np.shape(queries)[1:]} and references {refs.shape[1:]} differ")
    best = torch.full((len(q),), float("inf"))
    index = torch.zeros(len(q), dtype=torch.int64)
    for s in range(0, len(refs), _NEAREST_CHUNK):
        r = torch.from_numpy(refs[s : s + _NEAREST_CHUNK].reshape(-1, q.shape[1]).astype(np.float32) / np.float32(255.0))
        d, j = torch.cdist(q, r, p=1).min(1)
        closer = d < best
        best = torch.where(closer, d, best)
        index = torch.where(closer, j + s, index)
    return index.numpy(), best.double().numpy() / q.shape[1]


def _pair(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape or a.ndim != 4:
        raise ValueError(f"images: shapes {a.shape} and {b.shape} differ or are not (N, H, W, C)")
    return a, b


# -- reconstruction ------------------------------------------------------------------------------------
def reconstruct(model, patches: np.ndarray, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Encode then decode frames through ``model``: (latents, patches, vertices).  Patches in [0, 1]."""
    patches = np.asarray(patches, np.float32)
    vertices = np.asarray(vertices, np.float32)
    z = np.asarray(model.encode_batch(patches, vertices), np.float32)
    rec_p, rec_v = model.decode_batch(z.reshape(len(patches), model.latent_dim))
    return z, np.asarray(rec_p), np.asarray(rec_v)


def split_metrics(model, patches_u8: np.ndarray, vertices: np.ndarray, metres_per_unit: float) -> dict[str, Any]:
    """The four metrics and the sharpness ratio of one split (None each when it has no frames) and its
    frame count."""
    n = len(patches_u8)
    if n == 0:
        return {"frames": 0, **{m: None for m in METRICS}, "sharpness": None, "blended_mae": None}
    sums = dict.fromkeys(METRICS, 0.0)
    blended = 0.0
    grad_rec = grad_gt = 0.0
    for s in range(0, n, _BATCH):
        gt_p = np.asarray(patches_u8[s : s + _BATCH], np.float32) / 255.0
        gt_v = np.asarray(vertices[s : s + _BATCH], np.float32)
        _, rec_p, rec_v = reconstruct(model, gt_p, gt_v)
        sums["geometry_mad"] += float(geometry_mad(rec_v, gt_v, metres_per_unit).sum())
        sums["texture_mae"] += float(texture_mae(rec_p, gt_p).sum())
        sums["psnr"] += float(psnr(rec_p, gt_p).sum())
        sums["ssim"] += float(ssim(rec_p, gt_p).sum())
        blended += float(blended_mae(rec_p, gt_p).sum())
        grad_rec += float(gradient_magnitude(rec_p).sum())
        grad_gt += float(gradient_magnitude(gt_p).sum())
    sharp = finite_or_none(grad_rec / grad_gt) if grad_gt > 0 else None
    return {"frames": n, **{m: finite_or_none(sums[m] / n) for m in METRICS}, "sharpness": sharp,
            "blended_mae": finite_or_none(blended / n)}


def interpolation_pairs(patches_u8: np.ndarray, pairs: int = INTERP_PAIRS) -> list[tuple[int, int]]:
    """(closed, open) frame indices: the ``pairs`` most closed frames along the patches' first principal
    component paired in order with the as many most open ones (the most closed with the most open
    first); at most half the frames each."""
    score = _openness(patches_u8)
    k = max(1, min(int(pairs), len(score) // 2))
    order = np.argsort(score, kind="stable")
    return [(int(order[i]), int(order[-1 - i])) for i in range(k)]


def interpolation_paths(model, patches_u8: np.ndarray, vertices: np.ndarray, pairs: int = INTERP_PAIRS,
                        points: int = INTERP_POINTS) -> dict[str, Any]:
    """Decodes along the straight latent line between each closed/open pair of training frames, with each
    decode's nearest training patch: ``pairs`` [(closed, open)] indices, ``t`` (points,), ``decoded``
    (P, points, H, W, 3), ``nearest`` (P, points) indices and ``distance`` (P, points) texture MAEs."""
    if points < 3:
        raise ValueError(f"points: at least 3 (two ends and one between), got {points}")
    ends = interpolation_pairs(patches_u8, pairs)
    idx = np.array(ends, np.int64).reshape(-1)  # closed0, open0, closed1, open1, ...
    z, _, _ = reconstruct(model, np.asarray(patches_u8[idx], np.float32) / 255.0, np.asarray(vertices[idx]))
    z = z.reshape(len(ends), 2, -1).astype(np.float64)
    t = np.linspace(0.0, 1.0, points)
    line = (1.0 - t)[None, :, None] * z[:, :1] + t[None, :, None] * z[:, 1:]  # (P, points, D)
    dec, _ = model.decode_batch(line.reshape(-1, z.shape[-1]).astype(np.float32))
    dec = np.asarray(dec, np.float32)
    nearest, distance = nearest_patches(dec, patches_u8)
    shape = (len(ends), points)
    return {"pairs": ends, "t": t, "decoded": dec.reshape(*shape, *dec.shape[1:]),
            "nearest": nearest.reshape(shape), "distance": distance.reshape(shape)}


def interpolation_score(model, patches_u8: np.ndarray, vertices: np.ndarray, pairs: int = INTERP_PAIRS,
                        points: int = INTERP_POINTS) -> dict[str, Any]:
    """``{"score", "ends", "pairs", "points"}``: the mean distance of the intermediate decodes to their
    nearest training patch, the same of the ends' decodes, and the paths' frame pairs (indices into
    ``patches_u8``); None scores with fewer than two frames."""
    if len(patches_u8) < 2:
        return {"score": None, "ends": None, "pairs": [], "points": int(points)}
    paths = interpolation_paths(model, patches_u8, vertices, pairs, points)
    d = paths["distance"]
    return {"score": finite_or_none(float(d[:, 1:-1].mean())), "ends": finite_or_none(float(d[:, [0, -1]].mean())),
            "pairs": [list(p) for p in paths["pairs"]], "points": int(points)}


# -- head / dataset ------------------------------------------------------------------------------------
def _load(head_dir: str | Path, registry=None):
    from facerig.head import load_head
    from facerig.registry import Registry, load_region_models

    head = load_head(head_dir)
    if not head.regions:
        raise FacerigError(f"{head.root}: the head has no regions to evaluate (train one with facerig train)")
    return head, load_region_models(head, registry or Registry())


def check_dataset(head, dataset_dir: str | Path, allow_other_head: bool = False):
    """The dataset's manifest, after checking it belongs to ``head``; FacerigError says what differs."""
    from facerig.capture.dataset import Manifest

    root = Path(dataset_dir)
    manifest = Manifest.load(root)
    names = [r.name for r in manifest.regions]
    for spec in head.regions:
        if spec.name not in names:
            raise FacerigError(f"{root}: dataset has no region {spec.name!r} (it has {', '.join(names) or 'none'}); "
                               f"it was prepared for another head")
        entry = manifest.region(spec.name)
        if (entry.width, entry.height) != (spec.roi[2], spec.roi[3]):
            raise FacerigError(
                f"{root}: region {spec.name!r} patches are {entry.width}x{entry.height}, the head's roi is "
                f"{spec.roi[2]}x{spec.roi[3]}: the dataset was prepared for another head or texture size")
        if not np.array_equal(np.asarray(entry.vertex_indices), head.region_vertices[spec.name]):
            raise FacerigError(f"{root}: region {spec.name!r} has other vertices than the head's roi selects: "
                               f"the dataset was prepared for another head")
    mesh = root / "head" / "mesh.safetensors"
    if mesh.is_file() and not allow_other_head:
        from facerig.capture.dataset import load_arrays

        neutral = np.asarray(load_arrays(mesh).get("vertices"), np.float64)
        if neutral.shape != head.vertices.shape:
            raise FacerigError(f"{root}: the dataset's head has {len(neutral)} vertices, {head.root} has "
                               f"{len(head.vertices)}: the dataset was prepared for another head")
        diff = float(np.abs(neutral - head.vertices).max())
        extent = float(np.ptp(head.vertices, axis=0).max())
        if diff > 1e-3 * extent:
            raise FacerigError(f"{root}: the dataset's neutral mesh differs from {head.root}'s by up to {diff:.3g} "
                               f"mesh units: the dataset was prepared for another head (evaluate a head on the "
                               f"dataset its models were trained on)")
    return manifest


def evaluate(head_dir: str | Path, dataset_dir: str | Path, registry=None, allow_other_head: bool = False,
             data_figures: dict[tuple[str, str], dict[str, Any]] | None = None) -> dict[str, dict[str, Any]]:
    """SPEC §1 ``facerig eval --json``: ``{REGION: {"model", "geometry_mad": {"train", "val"}, ...}}``, with
    ``frames``, ``mean_patch_mae``, ``blended_mae``, ``mean_patch_blended_mae``, ``nearest_training_mae``,
    ``sharpness`` and ``sharpness_score`` per split, ``interpolation_score`` and ``interpolation`` (see the
    module's docstring) beside.

    ``data_figures``: the figures that depend on the dataset alone (the mean patch's MAE, raw and blended,
    and the nearest training patch's), per dataset folder and region, filled on first use.  Pass one dict
    to the calls on a dataset (the model campaign evaluates three heads on each clip) and they are computed
    once."""
    from facerig.capture.dataset import load_region_frames

    head, models = _load(head_dir, registry)
    manifest = check_dataset(head, dataset_dir, allow_other_head)
    splits_present = {f.split for f in manifest.frames if f.tracked}
    results: dict[str, dict[str, Any]] = {}
    for spec in head.regions:
        model = models[spec.name]
        per_split = {}
        split_patches: dict[str, np.ndarray] = {}
        split_vertices: dict[str, np.ndarray] = {}
        split_frames: dict[str, np.ndarray] = {}
        for split in SPLITS:
            patches, verts = np.zeros((0, 1, 1, 3), np.uint8), np.zeros((0, 1, 3), np.float32)
            frame_ids = np.zeros(0, np.int64)
            if split in splits_present:
                try:
                    data = load_region_frames(Path(dataset_dir), spec.name, split)
                    patches, verts, frame_ids = data["patches"], data["vertices"], data["frame"]
                except FacerigError:  # no frame of this split has region data
                    pass
            split_patches[split], split_vertices[split], split_frames[split] = patches, verts, frame_ids
            per_split[split] = split_metrics(model, patches, verts, head.spec.metres_per_unit)
            log.info("eval %s (%s) %s: %d frames", spec.name, spec.plugin, split, per_split[split]["frames"])
        entry: dict[str, Any] = {"model": spec.plugin}
        for m in METRICS:
            entry[m] = {s: per_split[s][m] for s in SPLITS}
        entry["frames"] = {s: per_split[s]["frames"] for s in SPLITS}
        entry["blended_mae"] = {s: per_split[s]["blended_mae"] for s in SPLITS}
        key = (str(Path(dataset_dir).resolve()), spec.name)
        entry.update(_data_figures(key, split_patches, {} if data_figures is None else data_figures))
        entry["sharpness"] = {s: per_split[s]["sharpness"] for s in SPLITS}
        entry["sharpness_score"] = {s: None if entry["sharpness"][s] is None else abs(entry["sharpness"][s] - 1.0)
                                    for s in SPLITS}
        interp = interpolation_score(model, split_patches["train"], split_vertices["train"])
        frame_ids = split_frames["train"]
        interp["pairs"] = [[int(frame_ids[a]), int(frame_ids[b])] for a, b in interp["pairs"]]
        entry["interpolation_score"] = interp.pop("score")
        entry["interpolation"] = interp
        results[spec.name] = entry
    return results


def _data_figures(key: tuple[str, str], patches: dict[str, np.ndarray],
                  known: dict[tuple[str, str], dict[str, Any]]) -> dict[str, Any]:
    """A region's figures that need no model, from ``known`` when they are there for these frames (same
    dataset folder and region, same counts and patch shape per split), else computed and stored in it."""
    frames = {s: [len(p), *p.shape[1:]] for s, p in patches.items()}
    got = known.get(key)
    if got is None or got["frames"] != frames:
        got = {"frames": frames, "figures": {
            "mean_patch_mae": mean_patch_mae(patches),
            "mean_patch_blended_mae": mean_patch_mae(patches, blended=True),
            "nearest_training_mae": nearest_training_mae(patches)}}
        known[key] = got
    return {k: dict(v) for k, v in got["figures"].items()}


def mean_patch_mae(patches: dict[str, np.ndarray], blended: bool = False) -> dict[str, float | None]:
    """Texture MAE of always answering the mean training patch: the floor a model has to beat.

    A model whose ``texture_mae`` is near this has not learnt the region's variation, however close its
    number looks to the paper's.  ``blended``: the same after the Poisson blend into each frame's own
    surroundings (:func:`blended_mae`).
    """
    train = patches.get("train")
    if train is None or not len(train):
        return {s: None for s in SPLITS}
    mean = train.astype(np.float64).mean(0) / 255.0
    out: dict[str, float | None] = {}
    for split in SPLITS:
        p = patches.get(split)
        if p is None or not len(p) or p.shape[1:] != train.shape[1:]:
            out[split] = None
            continue
        total = 0.0
        for i in range(0, len(p), 64):
            gt = p[i : i + 64].astype(np.float64) / 255.0
            if blended:
                total += float(blended_mae(np.broadcast_to(mean, gt.shape), gt).sum())
            else:
                total += float(np.abs(gt - mean).sum()) / gt[0].size
        out[split] = total / len(p)
    return out


def nearest_training_mae(patches: dict[str, np.ndarray]) -> dict[str, float | None]:
    """Mean over the val frames of the texture MAE to their nearest training patch (``train``: None).

    The floor of a model that can only give back training frames: the held-out error that is left when
    the val frames show something no training frame does.  Exact (:func:`nearest_patches`: d6's 857 x 151
    eye patches of 320 x 102 texels in about 20 s here).
    """
    train, val = patches.get("train"), patches.get("val")
    out: dict[str, float | None] = {"train": None, "val": None}
    if train is None or val is None or not len(train) or not len(val) or val.shape[1:] != train.shape[1:]:
        return out
    queries = np.asarray(val, np.float32) / (255.0 if np.asarray(val).dtype == np.uint8 else 1.0)
    out["val"] = float(nearest_patches(queries, np.asarray(train))[1].mean())
    return out


# -- the table -------------------------------------------------------------------------------------------
def _fmt(x: float | None, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def format_table(results: dict[str, dict[str, Any]] | Sequence[tuple[str, dict[str, dict[str, Any]]]]) -> str:
    """A markdown table of one head's results, or of several ``(label, results)``, with the paper's
    VAE values (SPEC §6) beside.  The interpolation score (of training frames) is on the train row."""
    if isinstance(results, dict):
        results = [("", results)]
    header = ["region", "model", "split", "geometry MAD (m)", "texture MAE", "PSNR (dB)", "SSIM",
              "mean-patch MAE", "blended MAE", "mean-patch blended", "nearest training", "sharpness", "sharpness score", "interpolation score",
              "paper VAE geometry (m)", "paper VAE texture"]
    rows = []
    for label, res in results:
        for region, entry in res.items():
            paper = PAPER_REFERENCE.get(region, {})
            model = entry.get("model", "?") + (f" ({label})" if label and label != entry.get("model") else "")
            for i, split in enumerate(SPLITS):
                ref_g = paper.get("geometry_mad", (None, None))[i]
                ref_t = paper.get("texture_mae", (None, None))[i]
                rows.append([region, model, split, _fmt(entry["geometry_mad"][split], ".6f"),
                             _fmt(entry["texture_mae"][split], ".4f"), _fmt(entry["psnr"][split], ".2f"),
                             _fmt(entry["ssim"][split], ".4f"),
                             _fmt(entry.get("mean_patch_mae", {}).get(split), ".4f"),
                             _fmt(entry.get("blended_mae", {}).get(split), ".4f"),
                             _fmt(entry.get("mean_patch_blended_mae", {}).get(split), ".4f"),
                             _fmt(entry.get("nearest_training_mae", {}).get(split), ".4f"),
                             _fmt(entry.get("sharpness", {}).get(split), ".3f"),
                             _fmt(entry.get("sharpness_score", {}).get(split), ".3f"),
                             _fmt(entry.get("interpolation_score") if split == "train" else None, ".4f"),
                             _fmt(ref_g, ".6f"), _fmt(ref_t, ".4f")])
    widths = [max(len(header[c]), *(len(r[c]) for r in rows)) if rows else len(header[c]) for c in range(len(header))]

    def line(cells: list[str]) -> str:
        return "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)) + " |"

    out = [line(header), "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
    out += [line(r) for r in rows]
    return "\n".join(out)


# -- figures ---------------------------------------------------------------------------------------------
def _tile(images: np.ndarray, max_width: int) -> np.ndarray:
    """(N, H, W, 3) floats -> uint8 tiles scaled (down) to at most ``max_width`` wide."""
    from PIL import Image

    images = (np.clip(np.asarray(images, np.float32), 0, 1) * 255 + 0.5).astype(np.uint8)
    h, w = images.shape[1:3]
    if w <= max_width:
        return images
    size = (max_width, max(1, round(h * max_width / w)))
    return np.stack([np.asarray(Image.fromarray(im).resize(size, Image.BILINEAR)) for im in images])


def _grid_image(tiles: np.ndarray, rows: int, cols: int, gap: int = 2) -> np.ndarray:
    h, w = tiles.shape[1:3]
    out = np.full((rows * h + (rows - 1) * gap, cols * w + (cols - 1) * gap, 3), 255, np.uint8)
    for i in range(rows):
        for j in range(cols):
            out[i * (h + gap) : i * (h + gap) + h, j * (w + gap) : j * (w + gap) + w] = tiles[i * cols + j]
    return out


def manifold_grid(model, size: int = 9, bound: float = 4.0) -> np.ndarray:
    """(size*size, H, W, 3) texture decodes of the latent plane (axes 0, 1; others 0) from -bound to
    +bound: row 0 is axis 1 = +bound (top), column 0 is axis 0 = -bound (left)."""
    ticks = np.linspace(-bound, bound, size)
    z = np.zeros((size * size, model.latent_dim), np.float32)
    yy, xx = np.meshgrid(ticks[::-1], ticks, indexing="ij")
    z[:, 0] = xx.ravel()
    if model.latent_dim > 1:
        z[:, 1] = yy.ravel()
    patches, _ = model.decode_batch(z)
    return np.asarray(patches)


def closed_open_frames(patches_u8: np.ndarray) -> tuple[int, int]:
    """Indices of the (closed, open) frames: the ends of the patches' first principal component, the
    open one darker where the patches vary most."""
    score = _openness(patches_u8)
    return int(np.argmin(score)), int(np.argmax(score))


def _openness(patches_u8: np.ndarray) -> np.ndarray:
    """Per frame its position along the patches' first principal component, signed so that larger is
    more open (darker where the patches vary most: the eye or mouth opening)."""
    n = len(patches_u8)
    if n < 2:
        raise FacerigError("an interpolation needs at least two training frames")
    gray = np.asarray(patches_u8, np.float32).mean(-1).reshape(n, -1) / np.float32(255.0)
    centred = gray - gray.mean(0)
    _, vecs = np.linalg.eigh((centred @ centred.T).astype(np.float64))
    score = vecs[:, -1]
    a, b = int(np.argmin(score)), int(np.argmax(score))
    var = centred.var(0)
    hot = var >= np.quantile(var, 0.9)
    if gray[a, hot].mean() < gray[b, hot].mean():  # a is darker in the opening: a is open
        score = -score
    return score


def figures(heads: Sequence[str | Path], dataset: str | Path, out_dir: str | Path, registry=None,
            grid: int = 9, steps: int = 8, tile_width: int = 128,
            results: Sequence[dict[str, dict[str, Any]]] | None = None) -> list[Path]:
    """Write manifold grids (one per head and region), closed-to-open interpolations (one per region, the
    heads in rows), the interpolation score's paths with their nearest training patches (one per region)
    and the sharpness ratios (one chart) as PNG into ``out_dir``; returns the files written.

    ``results``: each head's :func:`evaluate` results, in the order of ``heads``, for the sharpness chart
    and the scores in the labels (evaluated here when left out)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from facerig.capture.dataset import load_region_frames

    if not heads:
        raise FacerigError("figures: no head given")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    loaded = []
    for h in heads:
        head, models = _load(h, registry)
        check_dataset(head, dataset)
        loaded.append((head, models))
    labels = [_label(head, models) for head, models in loaded]
    labels = [lab if labels.count(lab) == 1 else f"{lab}-{i}" for i, lab in enumerate(labels)]
    written: list[Path] = []

    def save(fig, path: Path) -> None:
        fig.tight_layout()
        fig.savefig(path, dpi=80)
        plt.close(fig)
        written.append(path)

    # The latent preview, one per head and region.
    ticks = np.linspace(-4, 4, grid)
    for (head, models), label in zip(loaded, labels, strict=True):
        for name, model in models.items():
            tiles = _tile(manifold_grid(model, grid), tile_width)
            img = _grid_image(tiles, grid, grid)
            th, tw = tiles.shape[1:3]
            fig, ax = plt.subplots(figsize=(min(img.shape[1] / 80 + 1.5, 30), min(img.shape[0] / 80 + 1.2, 30)))
            ax.imshow(img)
            ax.set_xticks([(tw + 2) * j + tw / 2 for j in range(grid)], [f"{t:g}" for t in ticks])
            ax.set_yticks([(th + 2) * i + th / 2 for i in range(grid)], [f"{t:g}" for t in ticks[::-1]])
            ax.set_xlabel("z[0]")
            ax.set_ylabel("z[1]" if model.latent_dim > 1 else "")
            ax.set_title(f"{name}: {head.region(name).plugin} latent space, -4..+4 ({label})")
            save(fig, out_dir / f"manifold_{name}_{label}.png")

    # Closed -> open, the heads in rows.
    regions = [r.name for r in loaded[0][0].regions]
    for name in regions:
        try:
            data = load_region_frames(Path(dataset), name, "train")
        except FacerigError:
            data = load_region_frames(Path(dataset), name)
        i0, i1 = closed_open_frames(data["patches"])
        ends_p = data["patches"][[i0, i1]].astype(np.float32) / 255.0
        ends_v = data["vertices"][[i0, i1]].astype(np.float32)
        rows, row_labels = [], []
        for (_, models), label in zip(loaded, labels, strict=True):
            if name not in models:
                continue
            model = models[name]
            z, _, _ = reconstruct(model, ends_p, ends_v)
            t = np.linspace(0.0, 1.0, steps)[:, None]
            line = ((1 - t) * z[0] + t * z[1]).astype(np.float32)
            dec, _ = model.decode_batch(line)
            rows.append(np.concatenate([ends_p[:1], np.asarray(dec), ends_p[1:]]))
            row_labels.append(label)
        if not rows:
            continue
        cols = steps + 2
        tiles = _tile(np.concatenate(rows), tile_width)
        img = _grid_image(tiles, len(rows), cols)
        th, tw = tiles.shape[1:3]
        fig, ax = plt.subplots(figsize=(min(img.shape[1] / 80 + 1.5, 30), img.shape[0] / 80 + 1.2))
        ax.imshow(img)
        ax.set_xticks([(tw + 2) * j + tw / 2 for j in range(cols)],
                      ["data"] + [f"{x:.2f}" for x in np.linspace(0, 1, steps)] + ["data"])
        ax.set_yticks([(th + 2) * i + th / 2 for i in range(len(rows))], row_labels)
        ax.set_title(f"{name}: closed (frame {int(data['frame'][i0])}) to open (frame {int(data['frame'][i1])})")
        save(fig, out_dir / f"interpolation_{name}.png")

    if results is None:
        results = [evaluate(h, dataset, registry=registry) for h in heads]
    for name in regions:
        _nearest_figure(name, dataset, loaded, labels, results, tile_width, plt, save, out_dir)
    _sharpness_figure(regions, labels, results, plt, save, out_dir)
    return written


def _nearest_figure(name: str, dataset: str | Path, loaded, labels, results, tile_width: int, plt, save,
                    out_dir: Path) -> None:
    """The interpolation score's first path per head (decodes) with each decode's nearest training patch
    below it and their distance: a ghosted intermediate has a far nearest patch."""
    from facerig.capture.dataset import load_region_frames

    try:
        data = load_region_frames(Path(dataset), name, "train")
    except FacerigError:
        return
    if len(data["patches"]) < 2:
        return
    rows, row_labels, dists = [], [], []
    for (_, models), label, res in zip(loaded, labels, results, strict=True):
        if name not in models:
            continue
        paths = interpolation_paths(models[name], data["patches"], data["vertices"], pairs=1)
        rows.append(paths["decoded"][0])
        rows.append(data["patches"][paths["nearest"][0]].astype(np.float32) / 255.0)
        score = res.get(name, {}).get("interpolation_score")
        row_labels += [f"{label}: decoded\n(score {_fmt(score, '.4f')})", f"{label}: nearest\ntraining patch"]
        dists.append(paths["distance"][0])
    if not rows:
        return
    cols = INTERP_POINTS
    tiles = _tile(np.concatenate(rows), tile_width)
    img = _grid_image(tiles, len(rows), cols)
    th, tw = tiles.shape[1:3]
    fig, ax = plt.subplots(figsize=(min(img.shape[1] / 80 + 2.0, 30), img.shape[0] / 80 + 1.2))
    ax.imshow(img)
    for r, dist in enumerate(dists):
        for j, d in enumerate(dist):
            ax.text((tw + 2) * j + 3, (th + 2) * (2 * r + 1) + th - 4, f"{d:.3f}", color="yellow", fontsize=7,
                    bbox={"facecolor": "black", "alpha": 0.5, "pad": 1, "linewidth": 0})
    ax.set_xticks([(tw + 2) * j + tw / 2 for j in range(cols)], [f"{x:.2f}" for x in np.linspace(0, 1, cols)])
    ax.set_yticks([(th + 2) * i + th / 2 for i in range(len(rows))], row_labels, fontsize=8)
    ax.set_title(f"{name}: decodes from the most closed to the most open training frame and their nearest "
                 f"training patches (MAE); the score: the mean MAE of the points between the ends, over "
                 f"{INTERP_PAIRS} such paths", fontsize=9)
    save(fig, out_dir / f"interpolation_nearest_{name}.png")


def _sharpness_figure(regions: Sequence[str], labels, results, plt, save, out_dir: Path) -> None:
    """Bars of the sharpness ratio per region and head, train and val (1.0: as sharp as the frames)."""
    if not regions or not results:
        return
    fig, ax = plt.subplots(figsize=(max(4.0, 1.6 * len(regions) * len(labels) / 2 + 2), 3.6))
    width = 0.8 / (2 * len(labels))
    x = np.arange(len(regions))
    for k, (label, res) in enumerate(zip(labels, results, strict=True)):
        for j, split in enumerate(SPLITS):
            vals = [res.get(r, {}).get("sharpness", {}).get(split) for r in regions]
            pos = x - 0.4 + width * (2 * k + j + 0.5)
            bars = ax.bar(pos, [np.nan if v is None else v for v in vals], width, color=f"C{k}",
                          hatch="//" if split == "val" else None, edgecolor="white",
                          label=f"{label} {split}")
            for b, v in zip(bars, vals, strict=True):
                if v is not None:
                    ax.text(b.get_x() + b.get_width() / 2, v, f"{v:.2f}", ha="center", va="bottom", fontsize=7)
    ax.axhline(1.0, color="black", ls="--", lw=1)
    ax.set_xticks(x, regions)
    ax.set_ylabel("gradient magnitude: reconstruction / truth")
    ax.set_title("sharpness (1.0 = as sharp as the frames; score = |ratio - 1|)", fontsize=9)
    top = max([v for res in results for r in regions for v in res.get(r, {}).get("sharpness", {}).values()
               if v is not None], default=1.0)
    ax.set_ylim(0, max(1.0, top) * 1.3)
    ax.legend(fontsize=7, ncol=len(labels), loc="upper center")
    save(fig, out_dir / "sharpness.png")


def _label(head, models) -> str:
    plugins = sorted({head.region(n).plugin for n in models})
    return "+".join(plugins) if plugins else head.root.name


def finite_or_none(x: float | None) -> float | None:
    """JSON-safe number (NaN and infinities become None)."""
    return None if x is None or not math.isfinite(x) else float(x)
