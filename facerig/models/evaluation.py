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
latents, one head per row.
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
    """The four metrics of one split (None each when it has no frames) and its frame count."""
    n = len(patches_u8)
    if n == 0:
        return {"frames": 0, **{m: None for m in METRICS}}
    sums = dict.fromkeys(METRICS, 0.0)
    for s in range(0, n, _BATCH):
        gt_p = np.asarray(patches_u8[s : s + _BATCH], np.float32) / 255.0
        gt_v = np.asarray(vertices[s : s + _BATCH], np.float32)
        _, rec_p, rec_v = reconstruct(model, gt_p, gt_v)
        sums["geometry_mad"] += float(geometry_mad(rec_v, gt_v, metres_per_unit).sum())
        sums["texture_mae"] += float(texture_mae(rec_p, gt_p).sum())
        sums["psnr"] += float(psnr(rec_p, gt_p).sum())
        sums["ssim"] += float(ssim(rec_p, gt_p).sum())
    return {"frames": n, **{m: finite_or_none(sums[m] / n) for m in METRICS}}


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


def evaluate(head_dir: str | Path, dataset_dir: str | Path, registry=None, allow_other_head: bool = False
             ) -> dict[str, dict[str, Any]]:
    """SPEC §1 ``facerig eval --json``: ``{REGION: {"model", "geometry_mad": {"train", "val"}, ...}}``."""
    from facerig.capture.dataset import load_region_frames

    head, models = _load(head_dir, registry)
    manifest = check_dataset(head, dataset_dir, allow_other_head)
    splits_present = {f.split for f in manifest.frames if f.tracked}
    results: dict[str, dict[str, Any]] = {}
    for spec in head.regions:
        model = models[spec.name]
        per_split = {}
        split_patches: dict[str, np.ndarray] = {}
        for split in SPLITS:
            if split in splits_present:
                try:
                    data = load_region_frames(Path(dataset_dir), spec.name, split)
                    patches, verts = data["patches"], data["vertices"]
                except FacerigError:  # no frame of this split has region data
                    patches, verts = np.zeros((0, 1, 1, 3), np.uint8), np.zeros((0, 1, 3), np.float32)
            else:
                patches, verts = np.zeros((0, 1, 1, 3), np.uint8), np.zeros((0, 1, 3), np.float32)
            split_patches[split] = patches
            per_split[split] = split_metrics(model, patches, verts, head.spec.metres_per_unit)
            log.info("eval %s (%s) %s: %d frames", spec.name, spec.plugin, split, per_split[split]["frames"])
        entry: dict[str, Any] = {"model": spec.plugin}
        for m in METRICS:
            entry[m] = {s: per_split[s][m] for s in SPLITS}
        entry["frames"] = {s: per_split[s]["frames"] for s in SPLITS}
        entry["mean_patch_mae"] = mean_patch_mae(split_patches)
        results[spec.name] = entry
    return results


def mean_patch_mae(patches: dict[str, np.ndarray]) -> dict[str, float | None]:
    """Texture MAE of always answering the mean training patch: the floor a model has to beat.

    A model whose ``texture_mae`` is near this has not learnt the region's variation, however close its
    number looks to the paper's.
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
        total = sum(float(np.abs(p[i : i + 64].astype(np.float64) / 255.0 - mean).sum()) for i in range(0, len(p), 64))
        out[split] = total / p.size
    return out


# -- the table -------------------------------------------------------------------------------------------
def _fmt(x: float | None, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def format_table(results: dict[str, dict[str, Any]] | Sequence[tuple[str, dict[str, dict[str, Any]]]]) -> str:
    """A markdown table of one head's results, or of several ``(label, results)``, with the paper's
    VAE values (SPEC §6) beside."""
    if isinstance(results, dict):
        results = [("", results)]
    header = ["region", "model", "split", "geometry MAD (m)", "texture MAE", "PSNR (dB)", "SSIM",
              "mean-patch MAE", "paper VAE geometry (m)", "paper VAE texture"]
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
    n = len(patches_u8)
    if n < 2:
        raise FacerigError("an interpolation needs at least two training frames")
    gray = np.asarray(patches_u8, np.float64).mean(-1).reshape(n, -1) / 255.0
    centred = gray - gray.mean(0)
    vals, vecs = np.linalg.eigh(centred @ centred.T)
    score = vecs[:, -1]
    a, b = int(np.argmin(score)), int(np.argmax(score))
    var = centred.var(0)
    hot = var >= np.quantile(var, 0.9)
    if gray[a, hot].mean() < gray[b, hot].mean():  # a is darker in the opening: a is open
        a, b = b, a
    return a, b


def figures(heads: Sequence[str | Path], dataset: str | Path, out_dir: str | Path, registry=None,
            grid: int = 9, steps: int = 8, tile_width: int = 128) -> list[Path]:
    """Write manifold grids (one per head and region) and closed-to-open interpolations (one per region,
    the heads in rows) as PNG into ``out_dir``; returns the files written."""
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
    return written


def _label(head, models) -> str:
    plugins = sorted({head.region(n).plugin for n in models})
    return "+".join(plugins) if plugins else head.root.name


def finite_or_none(x: float | None) -> float | None:
    """JSON-safe number (NaN and infinities become None)."""
    return None if x is None or not math.isfinite(x) else float(x)
