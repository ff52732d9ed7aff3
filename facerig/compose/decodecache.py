"""A precomputed grid of decoded (and already blended) region patches, looked up bilinearly per frame.

Why: a region's latent is only 2-D, and a decoder of the paper's shape costs tens to hundreds of ms per
patch on two CPU cores, so decoding every frame cannot keep 30 fps.  Decoding once on an ``n x n`` grid
over the latent box and interpolating between the four neighbours of the current latent costs a few
ms instead.  Poisson blending with a fixed border is affine in the patch (facerig.compose.texblend), so the
grid can hold patches that are blended already: bilinear weights sum to one, and the interpolated
blended patch is exactly the blend of the interpolated raw patch.  The same holds for the vertices.

The price is interpolation error where the decoder bends faster than the grid spacing (and ghosting,
the cross-fade of two shapes, if the grid is far too coarse): :func:`grid_error` measures it against
exact decodes, and ``facerig bench`` reports it beside the speed.

Patches are stored as uint8 (quantisation error at most 0.5/255 per texel, below any model's MAE) to
keep a mouth grid of the paper's size (470x380) at 17x17 near 150 MB; vertices as float32.  Grids are
cached on disk as safetensors, keyed by a hash of the model files and of the blending settings.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DEFAULT_CELLS = 17  # grid points per axis: spacing 0.5 over the paper's -4..+4 preview range
FORMAT_VERSION = 1


@dataclass(frozen=True, eq=False)
class LatentGrid:
    """Decoded outputs on a regular grid over a 2-D latent box.

    ``patches`` (n0, n1, H, W, 3) uint8, ``vertices`` (n0, n1, V, 3) float32; grid point (i, j) is the
    latent ``(lows[0] + i * step[0], lows[1] + j * step[1])``.
    """

    lows: np.ndarray  # (2,) float64
    highs: np.ndarray  # (2,) float64
    patches: np.ndarray
    vertices: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.patches.shape[0]), int(self.patches.shape[1])

    @property
    def patch_shape(self) -> tuple[int, int]:
        return int(self.patches.shape[2]), int(self.patches.shape[3])

    def points(self) -> np.ndarray:
        """(n0, n1, 2) latents of the grid points."""
        a = np.linspace(self.lows[0], self.highs[0], self.shape[0])
        b = np.linspace(self.lows[1], self.highs[1], self.shape[1])
        return np.stack(np.meshgrid(a, b, indexing="ij"), -1)

    def _corner(self, z: np.ndarray) -> tuple[int, int, float, float]:
        """Lower grid cell index and fractional position of ``z`` (clamped into the box)."""
        n0, n1 = self.shape
        u = (np.clip(z, self.lows, self.highs) - self.lows) / (self.highs - self.lows) * np.array([n0 - 1, n1 - 1])
        i, j = min(int(u[0]), n0 - 2), min(int(u[1]), n1 - 2)
        return i, j, float(u[0] - i), float(u[1] - j)

    def lookup(self, z: np.ndarray, out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Bilinear interpolation at latent ``z`` (2,) -> ((H, W, 3) float32 patch in [0, 1], (V, 3) vertices).

        ``out`` (H, W, 3) float32 is reused for the patch when given, to avoid a large allocation per frame.
        """
        z = np.asarray(z, dtype=np.float64).reshape(2)
        i, j, fu, fv = self._corner(z)
        w = ((1 - fu) * (1 - fv), (1 - fu) * fv, fu * (1 - fv), fu * fv)
        cells = ((i, j), (i, j + 1), (i + 1, j), (i + 1, j + 1))
        if out is None:
            out = np.empty((*self.patch_shape, 3), np.float32)
        out.fill(0.0)
        verts = np.zeros(self.vertices.shape[2:], np.float32)
        for wk, (a, b) in zip(w, cells, strict=True):
            if wk <= 0.0:
                continue
            out += self.patches[a, b] * np.float32(wk / 255.0)  # uint8 * float32 scalar -> float32
            verts += self.vertices[a, b] * np.float32(wk)
        return out, verts

    # -- disk cache -------------------------------------------------------------------------------------
    def save(self, path: str | Path, key: str) -> Path:
        """Write atomically (a crash leaves no half file) with ``key`` in the header."""
        from safetensors.numpy import save_file

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
        os.close(fd)
        try:
            save_file({"lows": self.lows, "highs": self.highs, "patches": np.ascontiguousarray(self.patches),
                       "vertices": np.ascontiguousarray(self.vertices)}, tmp,
                      metadata={"key": key, "format_version": str(FORMAT_VERSION)})
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    @classmethod
    def load(cls, path: str | Path, key: str) -> LatentGrid | None:
        """The grid at ``path`` if it exists and was built for ``key``; None otherwise (rebuild it)."""
        from safetensors import SafetensorError, safe_open

        path = Path(path)
        if not path.is_file():
            return None
        try:
            with safe_open(str(path), "np") as f:
                meta = f.metadata() or {}
                if meta.get("key") != key or meta.get("format_version") != str(FORMAT_VERSION):
                    return None
                arrays = {k: f.get_tensor(k) for k in ("lows", "highs", "patches", "vertices")}
        except (SafetensorError, OSError, KeyError, ValueError):
            return None  # corrupt or truncated: a cache, so rebuild rather than fail
        p, v = arrays["patches"], arrays["vertices"]
        if p.dtype != np.uint8 or p.ndim != 5 or v.ndim != 4 or p.shape[:2] != v.shape[:2]:
            return None
        return cls(arrays["lows"].astype(np.float64), arrays["highs"].astype(np.float64), p, v.astype(np.float32))


def build_grid(
    decode_batch: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    lows: np.ndarray,
    highs: np.ndarray,
    cells: int = DEFAULT_CELLS,
    blend_batch: Callable[[np.ndarray], np.ndarray] | None = None,
    batch: int = 8,
    progress: Callable[[int, int], None] | None = None,
) -> LatentGrid:
    """Decode (and blend) every grid point: ``cells`` x ``cells`` points spanning ``lows``..``highs``.

    ``decode_batch`` maps (N, 2) latents to ((N, H, W, 3) patches, (N, V, 3) vertices); ``blend_batch``
    (optional) maps the patches to blended ones.  ``progress(done, total)`` is called after each batch.
    """
    if cells < 2:
        raise ValueError(f"cells: need at least 2 grid points per axis, got {cells}")
    lows = np.asarray(lows, dtype=np.float64).reshape(2)
    highs = np.asarray(highs, dtype=np.float64).reshape(2)
    if not np.all(highs > lows):
        raise ValueError(f"latent box: highs {highs.tolist()} must exceed lows {lows.tolist()}")
    grid = LatentGrid(lows, highs, np.zeros((cells, cells, 1, 1, 3), np.uint8), np.zeros((cells, cells, 1, 3)))
    pts = grid.points().reshape(-1, 2).astype(np.float32)
    patches = vertices = None
    for s in range(0, len(pts), batch):
        p, v = decode_batch(pts[s : s + batch])
        if blend_batch is not None:
            p = blend_batch(p)
        if patches is None:
            patches = np.empty((len(pts), *p.shape[1:]), np.uint8)
            vertices = np.empty((len(pts), *v.shape[1:]), np.float32)
        patches[s : s + len(p)] = np.clip(np.asarray(p) * 255.0 + 0.5, 0, 255).astype(np.uint8)
        vertices[s : s + len(v)] = v
        if progress is not None:
            progress(min(s + batch, len(pts)), len(pts))
    return LatentGrid(lows, highs, patches.reshape(cells, cells, *patches.shape[1:]),
                      vertices.reshape(cells, cells, *vertices.shape[1:]))


def grid_error(
    grid: LatentGrid,
    decode_batch: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    blend_batch: Callable[[np.ndarray], np.ndarray] | None = None,
    samples: int = 32,
    seed: int = 0,
) -> dict[str, float]:
    """Texture MAE (RGB in [0, 1]) and vertex MAD (mesh units) of the grid against exact decodes.

    The latents are drawn uniformly inside the grid's box, avoiding the grid points themselves (where the
    grid is exact up to quantisation), so the number is the interpolation error a user actually sees.
    """
    rng = np.random.default_rng(seed)
    z = rng.uniform(grid.lows, grid.highs, size=(samples, 2)).astype(np.float32)
    tex_err, geo_err = [], []
    for s in range(0, samples, 8):
        p, v = decode_batch(z[s : s + 8])
        if blend_batch is not None:
            p = blend_batch(p)
        for k in range(len(p)):
            gp, gv = grid.lookup(z[s + k])
            tex_err.append(float(np.mean(np.abs(gp - np.clip(p[k], 0.0, 1.0)))))
            geo_err.append(float(np.mean(np.abs(gv - v[k]))))
    return {"texture_mae": float(np.mean(tex_err)), "texture_mae_max": float(np.max(tex_err)),
            "geometry_mad": float(np.mean(geo_err)), "samples": samples}


def cache_key(model_dir: str | Path, extra: dict) -> str:
    """A hash of a region model folder's files and of the settings that change the grid's contents."""
    h = hashlib.sha256()
    root = Path(model_dir)
    for f in sorted(p for p in root.iterdir() if p.is_file()):
        h.update(f.name.encode())
        with f.open("rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    h.update(json.dumps(extra, sort_keys=True).encode())
    return h.hexdigest()


def default_cache_dir() -> Path:
    """``$FACERIG_CACHE`` or ``$XDG_CACHE_HOME/facerig`` (``~/.cache/facerig``): grids live in ``grids/``."""
    env = os.environ.get("FACERIG_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "facerig"
