"""The CPU half of a frame: region latents -> blended patches and the head mesh.

The frame loop (facerig.runtime.server) splits every frame into two stages so both cores stay busy:

1. *prepare* (this module, any thread): take the control snapshot, get each moved region's blended patch
   and vertices from its :class:`RegionSource`, store them in the compositor, blend the geometry;
2. *finish* (the GL thread): upload the changed ROIs, render, read back, hand the frame to the sinks.

With ``pipeline_depth = 2`` frame n+1 is prepared while frame n renders.  Each :class:`Prepared` holds
fresh arrays (the texels of each changed ROI, the mesh), so the two stages never share a buffer that
one of them is still writing.

Region sources: :class:`ExactSource` decodes with the model and blends the patch (what the naive pipeline
does every frame); :class:`GridSource` looks the latent up in a pre-decoded, pre-blended
:class:`facerig.compose.decodecache.LatentGrid`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from facerig.compose.compositor import Compositor
from facerig.compose.decodecache import DEFAULT_CELLS, LatentGrid, build_grid, cache_key, default_cache_dir
from facerig.control.state import ControlSnapshot
from facerig.region_model import RegionModel

log = logging.getLogger(__name__)

STAGES = ("decode_ms", "texture_blend_ms", "geometry_blend_ms", "render_ms", "readback_ms", "publish_ms")


class RegionSource(Protocol):
    """Latent -> (blended (H, W, 3) patch, float32 in [0, 1] or uint8; (V_r, 3) vertices), with timings."""

    kind: str

    def get(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
        """-> (blended patch, vertices, decode ms, blend ms)."""


class ExactSource:
    """Decode with the model, then blend: exact, and as slow as the model."""

    kind = "exact"

    def __init__(self, model: RegionModel, compositor: Compositor, name: str) -> None:
        self.model, self.compositor, self.name = model, compositor, name

    def get(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
        t0 = time.perf_counter()
        patches, verts = self.model.decode_batch(np.asarray(z, np.float32).reshape(1, -1))
        t1 = time.perf_counter()
        blended = self.compositor.blend_patches(self.name, patches)[0]
        t2 = time.perf_counter()
        return blended, verts[0], (t1 - t0) * 1e3, (t2 - t1) * 1e3


class DecodeHung(Exception):
    """A region source did not answer within its deadline (or is still in a call that did not)."""

    def __init__(self, detail: str, first: bool) -> None:
        super().__init__(detail)
        self.first = first  # the call that just timed out, rather than one refused while it runs on


class GuardedSource:
    """A region source whose calls run on a worker thread of their own, with a deadline.

    A region plugin is code facerig does not control.  One that raises or returns NaN is caught by the
    :class:`Preparer`; one that *hangs* would stall the frame loop for ever, as a thread cannot be
    stopped.  So each call waits at most ``hang_s``: past that it raises :class:`DecodeHung`, the region
    keeps its last good output, and until the hung call returns every later call is refused at once
    (the loop runs on).  When it does return, its late result is dropped and the region decodes again.
    """

    def __init__(self, inner: RegionSource, hang_s: float, name: str) -> None:
        self.inner, self.hang_s, self.name = inner, hang_s, name
        self.kind = inner.kind
        self._cv = threading.Condition()
        self._request: np.ndarray | None = None
        self._result: tuple[bool, object] | None = None  # (ok, value or exception)
        self._busy_since: float | None = None
        self._abandoned = False  # the running call timed out: drop its result
        self._closed = False
        self._thread: threading.Thread | None = None

    @property
    def hung(self) -> bool:
        """Whether a call that timed out is still running."""
        with self._cv:
            return self._abandoned

    def get(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
        with self._cv:
            if self._busy_since is not None:
                raise DecodeHung(f"still in a call that began {time.monotonic() - self._busy_since:.1f} s ago",
                                 first=False)
            if self._thread is None:
                self._thread = threading.Thread(target=self._work, name=f"facerig-decode-{self.name}", daemon=True)
                self._thread.start()
            self._request, self._result, self._busy_since = z, None, time.monotonic()
            self._cv.notify_all()
            if not self._cv.wait_for(lambda: self._result is not None, timeout=self.hang_s):
                self._abandoned = True
                raise DecodeHung(f"no answer within {self.hang_s:g} s", first=True)
            (ok, value), self._result = self._result, None
        if not ok:
            raise value  # type: ignore[misc]
        return value  # type: ignore[return-value]

    def _work(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._request is not None or self._closed)
                if self._closed:
                    return
                z, self._request = self._request, None
            try:
                result: tuple[bool, object] = (True, self.inner.get(z))
            except Exception as exc:  # noqa: BLE001 - handed to the caller, which contains it
                result = (False, exc)
            with self._cv:
                if self._abandoned:
                    log.warning("region %s: the decode that hung returned after %.1f s; decoding again", self.name,
                                time.monotonic() - (self._busy_since or time.monotonic()))
                    self._abandoned = False
                else:
                    self._result = result
                self._busy_since = None
                self._cv.notify_all()

    def close(self) -> None:
        """End the worker (a hung one ends when its call returns; it is a daemon either way)."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()


class GridSource:
    """Bilinear lookup in a pre-decoded, pre-blended grid; the blend cost was paid when it was built."""

    kind = "grid"

    def __init__(self, grid: LatentGrid) -> None:
        self.grid = grid
        self._buffers = [np.empty((*grid.patch_shape, 3), np.float32) for _ in range(3)]
        self._next = 0

    def get(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
        t0 = time.perf_counter()
        # Rotate through a few buffers: the compositor converts the patch to texels before the next call,
        # but a caller may still hold the previous one.
        buf = self._buffers[self._next]
        self._next = (self._next + 1) % len(self._buffers)
        patch, verts = self.grid.lookup(z, out=buf)
        return patch, verts, (time.perf_counter() - t0) * 1e3, 0.0


@dataclass(frozen=True)
class DecodeOptions:
    """How region latents become patches (``[decode]`` in the serve config)."""

    cache: str = "grid"  # "grid": pre-decoded latent grid for 2-D models; "none": decode every change
    grid_cells: int = DEFAULT_CELLS  # grid points per latent axis
    cache_dir: str = ""  # "" = $FACERIG_CACHE or ~/.cache/facerig
    torch_threads: int = 1  # torch's intra-op threads (decoding shares two cores with llvmpipe)
    device: str = "cpu"  # where torch models decode ("cpu" or "cuda")
    hang_s: float = 2.0  # a region plugin's decode that takes longer is treated as hung (0: no guard)

    def validate(self) -> None:
        if self.cache not in ("grid", "none"):
            raise ValueError(f"cache: expected 'grid' or 'none', got {self.cache!r}")
        if not 2 <= self.grid_cells <= MAX_CELLS:  # a grid is cells^2 decoded patches in memory
            raise ValueError(f"grid_cells: must be between 2 and {MAX_CELLS}")
        if self.torch_threads < 1:
            raise ValueError("torch_threads: must be at least 1")
        if self.device not in ("cpu", "cuda"):
            raise ValueError(f"device: expected 'cpu' or 'cuda', got {self.device!r}")
        if not 0 <= self.hang_s <= 600:
            raise ValueError(f"hang_s: must be 0 (no guard) to 600 seconds, got {self.hang_s!r}")


GRID_BATCH = 2  # latents decoded per call while building a grid
MAX_CELLS = 129  # 16,641 decoded patches per region (1.6 GB of 8-bit 320 x 102 eyes): more is a mistake


class GridCancelled(Exception):
    """Raised inside a grid build when its ``cancelled`` callable says to stop (the server is closing)."""


def grid_for(model: RegionModel, model_dir: Path | None, compositor: Compositor, name: str,
             options: DecodeOptions, progress: bool = False,
             cancelled: Callable[[], bool] | None = None) -> tuple[LatentGrid, float, bool]:
    """The region's grid from the disk cache, or built (and cached) now -> (grid, seconds, from_cache).

    The key covers the model's files, the grid size and the blend settings, so changing any of them
    rebuilds the grid instead of showing stale patches.
    """
    t0 = time.perf_counter()
    lows, highs = model.latent_bounds[:, 0].astype(np.float64), model.latent_bounds[:, 1].astype(np.float64)
    key = None
    path = None
    if model_dir is not None:
        extra = {"cells": options.grid_cells, "blend": compositor.options.__dict__, "roi": compositor.regions[name].roi,
                 "lows": lows.tolist(), "highs": highs.tolist(), "base": _texture_digest(compositor, name)}
        key = cache_key(model_dir, extra)
        root = Path(options.cache_dir) if options.cache_dir else default_cache_dir()
        path = root / "grids" / f"{key[:32]}.safetensors"
        grid = LatentGrid.load(path, key)
        if grid is not None:
            return grid, time.perf_counter() - t0, True
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=options.grid_cells**2, desc=f"decode grid {name}", unit="latent", leave=False)

    def tick(done: int, total: int) -> None:
        if bar is not None:
            bar.n = done
            bar.refresh()
        if cancelled is not None and cancelled():
            log.info("region %s: latent grid build cancelled after %d of %d latents (shutting down; nothing "
                     "cached)", name, done, total)
            raise GridCancelled(name)

    try:
        # Small batches: ``cancelled`` is polled after each, so a shutdown waits for one batch at most
        # (a batch of 8 paper-sized decodes is over a second on two busy cores).
        grid = build_grid(model.decode_batch, lows, highs, options.grid_cells,
                          blend_batch=lambda p: compositor.blend_patches(name, p), progress=tick,
                          batch=GRID_BATCH)
    finally:
        if bar is not None:
            bar.close()
    if path is not None and key is not None:
        from safetensors import SafetensorError  # how safetensors reports a failed write (a full disk)

        try:
            grid.save(path, key)
        except (OSError, SafetensorError) as exc:  # a read-only or full home still serves, it rebuilds next time
            log.warning("could not cache the %s grid at %s (%s)", name, path, exc)
    return grid, time.perf_counter() - t0, False


def _texture_digest(compositor: Compositor, name: str) -> str:
    import hashlib

    x, y, w, h = compositor.regions[name].roi
    return hashlib.sha256(np.ascontiguousarray(compositor.base_texture[y : y + h, x : x + w]).tobytes()).hexdigest()


@dataclass
class Prepared:
    """One frame's CPU-side result, handed from the prepare stage to the GL stage."""

    snapshot: ControlSnapshot
    texels: dict[str, tuple[tuple[int, int, int, int], np.ndarray]]  # changed ROIs: roi, (h, w, 3) uint8
    vertices: np.ndarray  # (V, 3) float32 head mesh (a fresh array whenever it changed)
    started: float  # perf_counter() when the prepare began
    stages: dict[str, float] = field(default_factory=dict)


class Preparer:
    """Decode what moved, blend it in, blend the geometry.  One instance per loop; not re-entrant."""

    def __init__(self, compositor: Compositor, sources: Mapping[str, RegionSource], always: bool = False) -> None:
        self.compositor = compositor
        self.sources = dict(sources)
        self.always = always  # decode every region every frame (the naive reference pipeline)
        self.decoded: dict[str, np.ndarray] = {}
        self.decodes = 0
        self.faults: dict[str, dict[str, int]] = {}  # region -> reason -> count (raised, hung, NaN out)
        self.lock = threading.Lock()  # held while the compositor is written; status reads take it

    def _fault(self, name: str, reason: str, detail: str) -> None:
        """A region's decode failed: its last good output stays on the face; counted, logged once per reason."""
        counts = self.faults.setdefault(name, {})
        counts[reason] = counts.get(reason, 0) + 1
        if counts[reason] == 1:
            log.warning("region %s: %s (%s); its last good output stays, later ones are counted in the status",
                        name, reason, detail)

    def prepare(self, snapshot: ControlSnapshot) -> Prepared:
        t0 = time.perf_counter()
        decode = blend = 0.0
        texels: dict[str, tuple[tuple[int, int, int, int], np.ndarray]] = {}
        with self.lock:
            for name, latent in snapshot.latents.items():
                source = self.sources.get(name)
                if source is None:
                    continue
                z = np.asarray(latent, dtype=np.float32)
                last = self.decoded.get(name)
                if not self.always and last is not None and np.array_equal(last, z):
                    continue
                # A region plugin must not stop the show: an exception or a non-finite output keeps the
                # region's last good patch and vertices (this latent is not tried again until it changes).
                try:
                    patch, verts, d_ms, b_ms = source.get(z)
                except DecodeHung as exc:  # tried again next frame: the region recovers once the call returns
                    if exc.first:
                        self._fault(name, "decode_hung", str(exc))
                    continue
                except Exception as exc:  # noqa: BLE001 - any plugin failure is contained and reported
                    self.decoded[name] = z
                    self._fault(name, "decode_raised", f"{type(exc).__name__}: {exc}")
                    continue
                if (patch is not None and not np.isfinite(patch).all()) or (
                        verts is not None and not np.isfinite(verts).all()):
                    self.decoded[name] = z
                    self._fault(name, "not_finite", "NaN or infinity in the decoded patch or vertices")
                    continue
                t1 = time.perf_counter()
                out = self.compositor.store(name, patch, verts)
                blend += b_ms + (time.perf_counter() - t1) * 1e3
                decode += d_ms
                texels[name] = (self.compositor.regions[name].roi, out)
                self.decoded[name] = z
                self.decodes += 1
            t2 = time.perf_counter()
            vertices = self.compositor.vertices
            geometry = (time.perf_counter() - t2) * 1e3
        return Prepared(snapshot, texels, vertices, t0,
                        {"decode_ms": decode, "texture_blend_ms": blend, "geometry_blend_ms": geometry})
