"""ARKit coefficients <-> a head's region latents: the mapping file in the head folder and its fit.

Per region two affine maps (SPEC §5c, issue 12 item 3):

- ``to_latents``: latents = ``matrix @ c[inputs] + offset`` (``matrix`` D x len(inputs)), for VMC, Live
  Link and capture input;
- ``to_coefficients``: c[outputs] = clip(``matrix @ latents + offset``, 0, 1) (``matrix`` len(outputs) x
  D), for VMC and Live Link output.  The clip is what lets one affine row per coefficient say "blink
  below the neutral lid, wide above it".

File: ``HEAD/arkit_mapping.json`` (JSON, no pickles)::

    {"format": "facerig-arkit-mapping", "version": 1,
     "regions": {"eyes": {"latent_dim": 2,
                          "to_latents": {"inputs": ["eyeBlinkLeft", ...], "matrix": [[...], [...]],
                                         "offset": [0.0, 0.5]},
                          "to_coefficients": {"outputs": ["eyeBlinkLeft", ...], "matrix": [[...], ...],
                                              "offset": [...]}}},
     "fit": {...}}

``to_latents`` may carry a ``kernel`` as well (what :func:`fit_mapping` fits with ``kernel=True``): a
Gaussian radial-basis correction added to the affine map, ``sum_k weights[k] * exp(-|(c[inputs] -
centres[k]) / scale|^2 / width)``, for the parts of a latent that are not linear in the coefficients (a
VAE's axes often are not).  It is built from the fitting samples, so far from every sample it fades to
0 and the map is affine again::

    "kernel": {"centres": [[...], ...], "scale": [...], "width": 12.5, "weights": [[...], ...]}

(``centres`` K x len(inputs), ``scale`` len(inputs), ``weights`` K x D.)

Names may be in any of the three spellings (stored lowerCamel).  A region may have either map or
both; a coefficient may be an output of one region only.  ``fit`` is free-form provenance
(:func:`fit_mapping` writes its sample count, ridge and per-axis R^2).

Heads without the file get :func:`default_mapping`: hand-made maps for the built-in ``eyes`` and
``mouth`` regions (2-D latents), oriented as the demo head's latents are (README, "ARKit mapping").
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from facerig.errors import FacerigError
from facerig.wire import arkit
from facerig.wire.jsonfile import write_json_atomic

FILE_NAME = "arkit_mapping.json"
FORMAT = "facerig-arkit-mapping"
VERSION = 1

__all__ = [
    "FILE_NAME",
    "ArkitMapping",
    "Kernel",
    "RegionMap",
    "default_mapping",
    "fit_kernel",
    "fit_mapping",
    "load_mapping",
    "mapping_for_head",
    "save_mapping",
]


@dataclass(frozen=True, eq=False)
class Kernel:
    """A radial-basis correction of a to_latents map (module docstring)."""

    centres: np.ndarray  # (K, len(inputs))
    scale: np.ndarray  # (len(inputs),)
    width: float
    weights: np.ndarray  # (K, D)

    def __call__(self, c: np.ndarray) -> np.ndarray:
        """(..., len(inputs)) coefficients -> (..., D) the correction."""
        d = (((np.asarray(c, np.float64)[..., None, :] - self.centres) / self.scale) ** 2).sum(-1)
        return np.exp(-d / self.width) @ self.weights


@dataclass(frozen=True, eq=False)
class RegionMap:
    """One region's two affine maps; either may be absent (``None``)."""

    latent_dim: int
    inputs: tuple[int, ...] = ()  # coefficient indices read by to_latents
    to_latents: np.ndarray | None = None  # (D, len(inputs))
    latent_offset: np.ndarray | None = None  # (D,)
    outputs: tuple[int, ...] = ()  # coefficient indices written by to_coefficients
    to_coefficients: np.ndarray | None = None  # (len(outputs), D)
    coefficient_offset: np.ndarray | None = None  # (len(outputs),)
    kernel: Kernel | None = None  # a radial-basis correction added to to_latents


class ArkitMapping:
    """Coefficients (52, canonical order) <-> latents per region, for the regions the mapping covers."""

    def __init__(self, regions: Mapping[str, RegionMap], source: str = "", fit: Mapping[str, Any] | None = None):
        self.regions = dict(regions)
        self.source = source  # where it came from, for the log and the status ("default", a path)
        self.fit = dict(fit or {})
        seen: dict[int, str] = {}
        for name, r in self.regions.items():
            for i in r.outputs:
                if i in seen:
                    raise ValueError(f"{arkit.NAMES[i]} is an output of both {seen[i]!r} and {name!r}")
                seen[i] = name

    @property
    def input_regions(self) -> list[str]:
        return [n for n, r in self.regions.items() if r.to_latents is not None]

    def to_latents(self, coefficients: np.ndarray) -> dict[str, np.ndarray]:
        """(52,) coefficients in 0..1 -> {region: (D,) latents} for every region with a to_latents map."""
        c = np.clip(np.asarray(coefficients, np.float64).reshape(arkit.COUNT), 0.0, 1.0)
        out = {}
        for n, r in self.regions.items():
            if r.to_latents is None:
                continue
            x = c[list(r.inputs)]
            z = r.to_latents @ x + r.latent_offset
            out[n] = z + r.kernel(x) if r.kernel is not None else z
        return out

    def to_coefficients(self, latents: Mapping[str, Sequence[float]]) -> np.ndarray:
        """{region: latents} -> (52,) coefficients in 0..1; those no map writes stay 0."""
        out = np.zeros(arkit.COUNT)
        for n, r in self.regions.items():
            if r.to_coefficients is None or n not in latents:
                continue
            z = np.asarray(latents[n], np.float64)
            if z.shape != (r.latent_dim,):
                continue
            out[list(r.outputs)] = np.clip(r.to_coefficients @ z + r.coefficient_offset, 0.0, 1.0)
        return out

    def to_json(self) -> dict[str, Any]:
        regions: dict[str, Any] = {}
        for n, r in self.regions.items():
            entry: dict[str, Any] = {"latent_dim": r.latent_dim}
            if r.to_latents is not None:
                entry["to_latents"] = {"inputs": [arkit.NAMES[i] for i in r.inputs],
                                       "matrix": r.to_latents.tolist(), "offset": r.latent_offset.tolist()}
                if r.kernel is not None:
                    k = r.kernel
                    entry["to_latents"]["kernel"] = {"centres": k.centres.tolist(), "scale": k.scale.tolist(),
                                                     "width": k.width, "weights": k.weights.tolist()}
            if r.to_coefficients is not None:
                entry["to_coefficients"] = {"outputs": [arkit.NAMES[i] for i in r.outputs],
                                            "matrix": r.to_coefficients.tolist(),
                                            "offset": r.coefficient_offset.tolist()}
            regions[n] = entry
        out: dict[str, Any] = {"format": FORMAT, "version": VERSION, "regions": regions}
        if self.fit:
            out["fit"] = self.fit
        return out


# -- the hand-made default ------------------------------------------------------------------------------
# Derived from decoding the demo head (facerig/data/demo_head; python -m facerig.tools.arkit_probe prints
# the figures): eyes y = openness, the photo's lids at +0.5, shut at -2.2 (the lid texture closes there),
# widest capture +1.5; x = gaze, + irises to the image's right (the subject's left), extremes +-1.6.
# Mouth x = smile, y = opening; the relaxed, closed ARKit neutral decodes near (-1.0, -1.8): lips
# together, corners relaxed (the photo's own smile shows its teeth from y = -1.5 up); widest capture
# y = +1.9, broadest smile x = +1.6.
EYES_NEUTRAL = (0.0, 0.5)
EYES_SHUT_Y, EYES_WIDE_Y, GAZE_X = -2.2, 1.5, 1.6
MOUTH_NEUTRAL = (-1.0, -1.8)
MOUTH_OPEN_Y, MOUTH_SMILE_X = 1.9, 1.6

# (coefficient, latent shift at value 1) per axis; two-sided shapes (Left/Right) share the shift.
_EYES_X = {"eyeLookOutLeft": GAZE_X / 2, "eyeLookInRight": GAZE_X / 2,
           "eyeLookInLeft": -GAZE_X / 2, "eyeLookOutRight": -GAZE_X / 2}
_BLINK, _WIDE = EYES_SHUT_Y - EYES_NEUTRAL[1], EYES_WIDE_Y - EYES_NEUTRAL[1]
_EYES_Y = {"eyeBlinkLeft": _BLINK / 2, "eyeBlinkRight": _BLINK / 2, "eyeWideLeft": _WIDE / 2,
           "eyeWideRight": _WIDE / 2, "eyeSquintLeft": -0.4, "eyeSquintRight": -0.4}
_SMILE = MOUTH_SMILE_X - MOUTH_NEUTRAL[0]
_OPEN = MOUTH_OPEN_Y - MOUTH_NEUTRAL[1]
_PUCKER = -1.5
_PRESS = -1.0
_MOUTH_X = {"mouthSmileLeft": _SMILE / 2, "mouthSmileRight": _SMILE / 2, "mouthStretchLeft": _SMILE / 4,
            "mouthStretchRight": _SMILE / 4, "mouthPucker": _PUCKER, "mouthFunnel": -1.0,
            "mouthFrownLeft": -0.5, "mouthFrownRight": -0.5}
_MOUTH_Y = {"jawOpen": _OPEN, "mouthClose": -_OPEN, "mouthFunnel": 1.2,
            "mouthPressLeft": _PRESS / 2, "mouthPressRight": _PRESS / 2}


def _forward(axes: Sequence[Mapping[str, float]], neutral: Sequence[float]) -> tuple[tuple[int, ...], np.ndarray, np.ndarray]:
    names = sorted({n for a in axes for n in a}, key=arkit.NAMES.index)
    m = np.array([[a.get(n, 0.0) for n in names] for a in axes])
    return tuple(arkit.NAMES.index(n) for n in names), m, np.array(neutral, np.float64)


def _inverse(rows: Sequence[tuple[str, int, float]], neutral: Sequence[float]) -> tuple[tuple[int, ...], np.ndarray, np.ndarray]:
    """Rows (coefficient, axis, latent shift at value 1): c = (z[axis] - neutral[axis]) / shift."""
    m = np.zeros((len(rows), len(neutral)))
    b = np.zeros(len(rows))
    for k, (_, axis, shift) in enumerate(rows):
        m[k, axis] = 1.0 / shift
        b[k] = -neutral[axis] / shift
    return tuple(arkit.NAMES.index(n) for n, _, _ in rows), m, b


def _default_region(name: str) -> RegionMap | None:
    if name == "eyes":
        inputs, fwd, off = _forward((_EYES_X, _EYES_Y), EYES_NEUTRAL)
        outputs, inv, inv_off = _inverse((
            ("eyeBlinkLeft", 1, _BLINK), ("eyeLookInLeft", 0, -GAZE_X), ("eyeLookOutLeft", 0, GAZE_X),
            ("eyeWideLeft", 1, _WIDE), ("eyeBlinkRight", 1, _BLINK), ("eyeLookInRight", 0, GAZE_X),
            ("eyeLookOutRight", 0, -GAZE_X), ("eyeWideRight", 1, _WIDE)), EYES_NEUTRAL)
    elif name == "mouth":
        inputs, fwd, off = _forward((_MOUTH_X, _MOUTH_Y), MOUTH_NEUTRAL)
        outputs, inv, inv_off = _inverse((
            ("jawOpen", 1, _OPEN), ("mouthPucker", 0, _PUCKER), ("mouthSmileLeft", 0, _SMILE),
            ("mouthSmileRight", 0, _SMILE), ("mouthPressLeft", 1, _PRESS), ("mouthPressRight", 1, _PRESS)),
            MOUTH_NEUTRAL)
    else:
        return None
    return RegionMap(2, inputs, fwd, off, outputs, inv, inv_off)


def default_mapping(region_dims: Mapping[str, int]) -> ArkitMapping:
    """The hand-made maps for the head's ``eyes`` and ``mouth`` regions when their latents are 2-D."""
    regions = {}
    for name, dim in region_dims.items():
        r = _default_region(name) if dim == 2 else None
        if r is not None:
            regions[name] = r
    return ArkitMapping(regions, source="default")


# -- the file -------------------------------------------------------------------------------------------
def _err(path: Path, where: str, what: str) -> FacerigError:
    return FacerigError(f"{path}: {where}: {what}")


def _matrix(path: Path, where: str, value: Any, rows: int, cols: int) -> np.ndarray:
    try:
        m = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise _err(path, where, "must be a list of lists of numbers") from None
    if m.shape != (rows, cols):
        raise _err(path, where, f"must be {rows} x {cols}, got {'x'.join(map(str, m.shape)) or 'a number'}")
    if not np.isfinite(m).all():
        raise _err(path, where, "must hold finite numbers")
    return m


def _names(path: Path, where: str, value: Any) -> tuple[int, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise _err(path, where, "must be a list of ARKit names")
    out = []
    for v in value:
        i = arkit.index(v)
        if i is None:
            raise _err(path, where, f"{v!r} is not an ARKit coefficient name")
        if i in out:
            raise _err(path, where, f"{v!r} is listed twice")
        out.append(i)
    return tuple(out)


def _affine(path: Path, where: str, value: Any, names_key: str, dim: int,
            names_are_rows: bool) -> tuple[tuple[int, ...], np.ndarray, np.ndarray]:
    """One direction of a region's map (``to_latents``: dim x names, ``to_coefficients``: names x dim):
    its ARKit names, its matrix and its offset (one per matrix row), each checked where it stands."""
    if not isinstance(value, dict):
        raise _err(path, where, "must be a table")
    names = _names(path, f"{where}.{names_key}", value.get(names_key))
    rows, cols = (len(names), dim) if names_are_rows else (dim, len(names))
    return (names, _matrix(path, f"{where}.matrix", value.get("matrix"), rows, cols),
            _matrix(path, f"{where}.offset", [value.get("offset")], 1, rows)[0])


def _kernel(path: Path, where: str, value: Any, inputs: int, dim: int) -> Kernel:
    if not isinstance(value, dict):
        raise _err(path, where, "must be a table")
    unknown = sorted(set(value) - {"centres", "scale", "width", "weights"})
    if unknown:
        raise _err(path, f"{where}.{unknown[0]}", "unknown key")
    centres = value.get("centres")
    count = len(centres) if isinstance(centres, list) else -1
    if count < 1:
        raise _err(path, f"{where}.centres", "must be a non-empty list of lists of numbers")
    scale = _matrix(path, f"{where}.scale", [value.get("scale")], 1, inputs)[0]
    if (scale <= 0).any():
        raise _err(path, f"{where}.scale", "must be positive")
    width = value.get("width")
    if not isinstance(width, int | float) or isinstance(width, bool) or not (math.isfinite(width) and width > 0):
        raise _err(path, f"{where}.width", "must be a positive number")
    return Kernel(_matrix(path, f"{where}.centres", centres, count, inputs), scale, float(width),
                  _matrix(path, f"{where}.weights", value.get("weights"), count, dim))


def load_mapping(path: str | Path, region_dims: Mapping[str, int] | None = None) -> ArkitMapping:
    """Read and check a mapping file; errors name the file and the field.  ``region_dims`` (the head's
    regions and latent sizes) also checks that every region exists with that size."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise FacerigError(f"{path}: cannot read: {e.strerror or e}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise FacerigError(f"{path}: not JSON: {e}") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise _err(path, "format", f"must be {FORMAT!r}")
    if data.get("version") != VERSION:
        raise _err(path, "version", f"must be {VERSION}, got {data.get('version')!r}")
    unknown = sorted(set(data) - {"format", "version", "regions", "fit"})
    if unknown:
        raise _err(path, unknown[0], "unknown key")
    regions_in = data.get("regions")
    if not isinstance(regions_in, dict) or not regions_in:
        raise _err(path, "regions", "must be a table of regions")
    regions: dict[str, RegionMap] = {}
    for name, entry in regions_in.items():
        at = f"regions.{name}"
        if not isinstance(entry, dict):
            raise _err(path, at, "must be a table")
        unknown = sorted(set(entry) - {"latent_dim", "to_latents", "to_coefficients"})
        if unknown:
            raise _err(path, f"{at}.{unknown[0]}", "unknown key")
        dim = entry.get("latent_dim")
        if not isinstance(dim, int) or isinstance(dim, bool) or dim < 1:
            raise _err(path, f"{at}.latent_dim", "must be a positive integer")
        if region_dims is not None:
            if name not in region_dims:
                raise _err(path, at, f"the head has no region {name!r} (it has {', '.join(region_dims)})")
            if region_dims[name] != dim:
                raise _err(path, f"{at}.latent_dim", f"is {dim}, the head's model has {region_dims[name]}")
        kw: dict[str, Any] = {}
        fwd = entry.get("to_latents")
        if fwd is not None:
            kw["inputs"], kw["to_latents"], kw["latent_offset"] = _affine(
                path, f"{at}.to_latents", fwd, "inputs", dim, names_are_rows=False)
            if fwd.get("kernel") is not None:
                kw["kernel"] = _kernel(path, f"{at}.to_latents.kernel", fwd["kernel"], len(kw["inputs"]), dim)
        inv = entry.get("to_coefficients")
        if inv is not None:
            kw["outputs"], kw["to_coefficients"], kw["coefficient_offset"] = _affine(
                path, f"{at}.to_coefficients", inv, "outputs", dim, names_are_rows=True)
        regions[name] = RegionMap(dim, **kw)
    fit = data.get("fit", {})
    try:
        return ArkitMapping(regions, source=str(path), fit=fit if isinstance(fit, dict) else {})
    except ValueError as e:
        raise _err(path, "regions", str(e)) from None


def save_mapping(mapping: ArkitMapping, path: str | Path) -> Path:
    """Write the file atomically (a temporary file beside it, then a rename)."""
    return write_json_atomic(path, mapping.to_json())


def mapping_for_head(head_root: str | Path, region_dims: Mapping[str, int]) -> ArkitMapping:
    """The head folder's ``arkit_mapping.json`` when it has one, else :func:`default_mapping`."""
    path = Path(head_root) / FILE_NAME
    if path.exists():
        return load_mapping(path, region_dims)
    return default_mapping(region_dims)


# -- fitting --------------------------------------------------------------------------------------------
#: The ARKit coefficients (by name prefix) of the parts of the face a built-in region's patch shows: what
#: its latents are fitted on by default (:func:`region_inputs`).  The eye region shows the brows, and the
#: cheeks a smile raises under the eyes (landmarks give no cheek coefficient; the smile's corners stand in);
#: the mouth region shows none of the eyes.  A fit on every coefficient learns what the dataset's performer
#: happened to do together (d10 looks down as they open their mouth) and then moves a puppeteer's mouth
#: when they blink.
REGION_AREAS: dict[str, tuple[str, ...]] = {
    "eyes": ("eye", "brow", "cheekSquint", "mouthSmile"),
    "mouth": ("jaw", "mouth", "cheekPuff", "tongue"),
}


def region_inputs(region: str, names: Sequence[str],
                  areas: Mapping[str, tuple[str, ...]] = REGION_AREAS) -> list[str]:
    """The coefficients of ``names`` that region ``region`` is fitted on: those of its own part of the face
    (``areas``, by name prefix); every one of them for a region ``areas`` does not name."""
    prefixes = areas.get(region)
    return [n for n in names if prefixes is None or n.startswith(prefixes)]


def _ridge(x: np.ndarray, y: np.ndarray, ridge: float) -> tuple[np.ndarray, np.ndarray]:
    """y ~ x @ w.T + b by ridge regression on centred data (the offset is not penalised)."""
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    w = np.linalg.solve(xc.T @ xc + ridge * len(x) * np.eye(x.shape[1]), xc.T @ yc).T
    return w, my - w @ mx


def _r2(y: np.ndarray, pred: np.ndarray) -> np.ndarray:
    ss = ((y - y.mean(0)) ** 2).sum(0)
    return np.where(ss > 0, 1.0 - ((y - pred) ** 2).sum(0) / np.where(ss > 0, ss, 1.0), 0.0)


#: The kernel's settings :func:`fit_kernel` chooses from: the ridge on its weights, and its width as a
#: multiple of the median squared distance between the samples.
KERNEL_RIDGES = (0.03, 0.1, 0.3, 1.0)
KERNEL_WIDTHS = (0.5, 1.0, 2.0)
KERNEL_FOLDS = 5
KERNEL_MIN_GAIN = 0.01  # the cross-validated R^2 it must add to the affine map's to be kept


class _KernelBasis:
    """What a kernel fit on samples ``x`` shares across its ridges and widths: the affine ridge fit of
    ``y``, what it leaves, the inputs' scale and the samples' squared distances."""

    def __init__(self, x: np.ndarray, y: np.ndarray, ridge: float) -> None:
        self.x = x
        self.affine = _ridge(x, y, ridge)
        w, b = self.affine
        self.residual = y - (x @ w.T + b)
        self.scale = np.maximum(x.std(0), 1e-6)
        xs = x / self.scale
        self.d = ((xs[:, None] - xs[None]) ** 2).sum(-1)
        self.median = max(float(np.median(self.d)), 1e-9)

    def kernel(self, lam: float, width: float) -> Kernel:
        """The Gaussian kernel ridge fit of the residual (``width`` times the median squared distance)."""
        h = width * self.median
        alpha = np.linalg.solve(np.exp(-self.d / h) + lam * np.eye(len(self.x)), self.residual)
        return Kernel(self.x.copy(), self.scale, h, alpha)


def fit_kernel(x: np.ndarray, y: np.ndarray, ridge: float = 1e-3) -> tuple[Kernel | None, dict[str, Any]]:
    """The affine map's radial-basis correction for samples ``x`` (N, inputs) -> ``y`` (N, D), or None where
    it does not help: its ridge and width chosen by cross-validation over :data:`KERNEL_FOLDS` contiguous
    blocks of the samples (in time order, so that a block is a stretch of the clip the fit did not see, not
    frames interleaved with its neighbours), and kept where it adds :data:`KERNEL_MIN_GAIN` to the
    affine map's cross-validated R^2.  Returns it and the report."""
    n = len(x)
    if n < 4 * KERNEL_FOLDS:
        return None, {"kernel": "too few samples"}
    settings = [(lam, width) for lam in KERNEL_RIDGES for width in KERNEL_WIDTHS]
    affine = 0.0
    scores = dict.fromkeys(settings, 0.0)
    for held in np.array_split(np.arange(n), KERNEL_FOLDS):
        keep = np.setdiff1d(np.arange(n), held)
        basis = _KernelBasis(x[keep], y[keep], ridge)
        w, b = basis.affine
        pred = x[held] @ w.T + b
        affine += float(((pred - y[held]) ** 2).sum())
        for lam, width in settings:
            scores[lam, width] += float(((pred + basis.kernel(lam, width)(x[held]) - y[held]) ** 2).sum())
    lam, width = min(scores, key=scores.get)
    total = float(((y - y.mean(0)) ** 2).sum()) or 1.0
    report = {"cv_r2_affine": round(1.0 - affine / total, 4), "cv_r2_kernel": round(1.0 - scores[lam, width] / total, 4),
              "kernel_ridge": lam, "kernel_width": width}
    if (affine - scores[lam, width]) / total < KERNEL_MIN_GAIN:
        return None, {**report, "kernel": "no better than the affine map"}
    return _KernelBasis(x, y, ridge).kernel(lam, width), report


def fit_mapping(coefficients: np.ndarray, latents: Mapping[str, np.ndarray], ridge: float = 1e-3,
                inputs: Mapping[str, Sequence[str]] | None = None,
                outputs: Mapping[str, Sequence[str]] | None = None, min_r2: float = 0.1,
                kernel: bool = False) -> ArkitMapping:
    """Fit both maps of every region from paired samples: ``coefficients`` (N, 52) in canonical order and
    ``latents`` {region: (N, D)} of the same N frames (e.g. a head's training frames, where both its
    tracked landmarks' coefficients and its latents are known).

    ``inputs`` (per region, ARKit names): the coefficients its latents are fitted on; default every
    coefficient that varies in the samples.  ``outputs``: the coefficients fitted on its latents;
    default each varying coefficient goes to the region whose latents explain it best (R^2 at least
    ``min_r2``).  ``ridge`` is relative to the sample count (scale-free for the 0..1 coefficients).
    ``kernel``: add a radial-basis correction to each coefficient -> latent map where cross-validation
    says it helps (:func:`fit_kernel`; the samples must then be in time order)."""
    c = np.asarray(coefficients, np.float64)
    if c.ndim != 2 or c.shape[1] != arkit.COUNT:
        raise ValueError(f"coefficients must be (N, {arkit.COUNT}), got {c.shape}")
    n = len(c)
    if n < 2:
        raise ValueError("fitting needs at least 2 samples")
    if not np.isfinite(c).all():
        raise ValueError("coefficients hold NaN or infinity")
    zs = {}
    for name, z in latents.items():
        z = np.asarray(z, np.float64)
        if z.ndim != 2 or len(z) != n or not np.isfinite(z).all():
            raise ValueError(f"latents[{name!r}] must be finite (N={n}, D), got {z.shape}")
        zs[name] = z
    varying = [i for i in range(arkit.COUNT) if c[:, i].std() > 1e-6]

    def idx(spec: Mapping[str, Sequence[str]] | None, name: str, default: Sequence[int]) -> list[int]:
        if spec is None or name not in spec:
            return list(default)
        out = []
        for s in spec[name]:
            i = arkit.index(s)
            if i is None:
                raise ValueError(f"{s!r} is not an ARKit coefficient name")
            out.append(i)
        return out

    # Which region explains each coefficient best (for the default outputs).
    r2_by_region = {}
    for name, z in zs.items():
        w, b = _ridge(z, c[:, varying], ridge) if varying else (None, None)
        r2_by_region[name] = _r2(c[:, varying], z @ w.T + b) if varying else np.zeros(0)
    best: dict[str, list[int]] = {name: [] for name in zs}
    for k, i in enumerate(varying):
        scores = {name: r2[k] for name, r2 in r2_by_region.items()}
        if scores:
            top = max(scores, key=scores.get)
            if scores[top] >= min_r2:
                best[top].append(i)

    regions: dict[str, RegionMap] = {}
    report: dict[str, Any] = {"samples": n, "ridge": ridge, "regions": {}}
    for name, z in zs.items():
        ins = idx(inputs, name, varying)
        outs = idx(outputs, name, best[name])
        kw: dict[str, Any] = {}
        rep: dict[str, Any] = {}
        if ins:
            w, b = _ridge(c[:, ins], z, ridge)
            kw.update(inputs=tuple(ins), to_latents=w, latent_offset=b)
            pred = c[:, ins] @ w.T + b
            if kernel:
                k, rep["kernel"] = fit_kernel(c[:, ins], z, ridge)
                if k is not None:
                    kw["kernel"] = k
                    pred = pred + k(c[:, ins])
            rep["to_latents_r2"] = [round(float(v), 4) for v in _r2(z, pred)]
        if outs:
            w, b = _ridge(z, c[:, outs], ridge)
            kw.update(outputs=tuple(outs), to_coefficients=w, coefficient_offset=b)
            pred = np.clip(z @ w.T + b, 0.0, 1.0)
            rep["to_coefficients_r2"] = {arkit.NAMES[i]: round(float(v), 4)
                                         for i, v in zip(outs, _r2(c[:, outs], pred), strict=True)}
        if kw:
            regions[name] = RegionMap(z.shape[1], **kw)
            report["regions"][name] = rep
    if not all(math.isfinite(v) for r in report["regions"].values() for v in r.get("to_latents_r2", [])):
        raise ValueError("the fit did not converge (non-finite R^2)")
    return ArkitMapping(regions, source="fit", fit=report)
