"""What a control page shows besides the status: the newest rendered frame, and each region's manifold.

The server hands a :class:`ServerView` to the controllers (``ControllerContext.view``); the web
controller reads it from its own threads.  The render loop only stores a reference to each finished
frame and sets an event (:meth:`ServerView.offer`, a microsecond): whoever wants the pixels encodes
them on their own thread, at their own rate, and only while someone watches.

A manifold is the paper's interface: a region's decoded patches on a grid of latents over -4..+4.  It
comes from the region's latent grid (facerig.compose.decodecache, the blended patches the frame loop
looks up) when the region has one; while that grid is still being built the answer is None (ask again);
a region without a grid (more than 2 latent axes, ``[decode] cache = "none"``, a failed build) is
decoded once on a coarse grid of its own, raw patches, outside any lock the frame loop takes.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from facerig.region_model import RegionModel
from facerig.sinks.base import Frame

MAX_CELLS = 17  # a manifold bigger than this per axis is refused (a request could otherwise cost minutes)


class ServerView:
    """Frames and manifolds for a page; thread-safe, never blocking the frame loop."""

    def __init__(self, models: Mapping[str, RegionModel], grid: Callable[[str], Any | None],
                 grid_pending: Callable[[str], bool]) -> None:
        """``grid(name)`` is the region's LatentGrid or None; ``grid_pending(name)`` whether one is on its way."""
        self._models = dict(models)
        self._grid = grid
        self._grid_pending = grid_pending
        self._frame: Frame | None = None
        self._cond = threading.Condition()
        self._decoded: dict[tuple[str, tuple[int, int], int, tuple[float, float]], np.ndarray] = {}
        self._decode_lock = threading.Lock()

    # -- frames -------------------------------------------------------------------------------------------
    def offer(self, frame: Frame) -> None:
        """The frame loop's side: the newest frame (a reference; pixels are a fresh array per frame)."""
        with self._cond:
            self._frame = frame
            self._cond.notify_all()

    def latest_frame(self) -> Frame | None:
        return self._frame

    def wait_frame(self, after_seq: int, timeout: float) -> Frame | None:
        """The newest frame whose ``seq`` is above ``after_seq``, waiting up to ``timeout`` on the caller's thread."""
        with self._cond:
            self._cond.wait_for(lambda: self._frame is not None and self._frame.seq > after_seq, timeout)
            f = self._frame
        return f if f is not None and f.seq > after_seq else None

    # -- regions and manifolds --------------------------------------------------------------------------------
    def regions(self) -> dict[str, dict[str, Any]]:
        return {name: {"dims": int(m.latent_dim), "bounds": np.asarray(m.latent_bounds, float).tolist()}
                for name, m in self._models.items()}

    def manifold(self, region: str, axes: tuple[int, int] = (0, 1), cells: int = 9,
                 view: tuple[float, float] = (-4.0, 4.0)) -> np.ndarray | None:
        """(cells, cells, h, w, 3) uint8: patch [i, j] at axis ``axes[0]`` = the i-th and ``axes[1]`` = the j-th of
        ``linspace(*view, cells)``, other axes at 0.  None while the region's grid is being built.
        KeyError for an unknown region, ValueError for bad axes or sizes."""
        model = self._models[region]
        dims = int(model.latent_dim)
        a0, a1 = (int(a) for a in axes)
        if not (0 <= a0 < dims and 0 <= a1 < dims and a0 != a1):
            raise ValueError(f"axes {axes}: need two different axes of 0..{dims - 1}")
        if not 2 <= cells <= MAX_CELLS:
            raise ValueError(f"cells: 2..{MAX_CELLS}, got {cells}")
        lo, hi = float(view[0]), float(view[1])
        if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
            raise ValueError(f"view {view}: need low < high")
        values = np.linspace(lo, hi, cells)
        grid = self._grid(region) if dims == 2 else None
        if grid is not None:
            return _from_grid(grid, values, (a0, a1))
        if dims == 2 and self._grid_pending(region):
            return None
        key = (region, (a0, a1), cells, (lo, hi))
        with self._decode_lock:  # one coarse decode at a time: they share the cores with the frame loop
            if key not in self._decoded:
                z = np.zeros((cells, cells, dims), np.float32)
                z[..., a0] = values[:, None]
                z[..., a1] = values[None, :]
                bounds = np.asarray(model.latent_bounds, np.float32)
                z = np.clip(z, bounds[:, 0], bounds[:, 1]).reshape(-1, dims)
                patches = [np.asarray(model.decode_batch(z[s:s + 9])[0]) for s in range(0, len(z), 9)]
                p = np.concatenate(patches)
                self._decoded[key] = np.clip(p * 255.0 + 0.5, 0, 255).astype(np.uint8).reshape(
                    cells, cells, *p.shape[1:])
            return self._decoded[key]


def _from_grid(grid: Any, values: np.ndarray, axes: tuple[int, int]) -> np.ndarray:
    """The grid's (blended) patches at ``values`` x ``values`` (bilinear where they fall between grid points)."""
    n = len(values)
    h, w = grid.patch_shape
    out = np.empty((n, n, h, w, 3), np.uint8)
    buf = np.empty((h, w, 3), np.float32)
    for i, u in enumerate(values):
        for j, v in enumerate(values):
            z = np.zeros(2)
            z[axes[0]], z[axes[1]] = u, v
            patch, _ = grid.lookup(z, out=buf)
            out[i, j] = np.clip(patch * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return out
