"""The face on its plate (``facerig serve --plate FILE``): the background image the head is rendered over.

A plate is a still image *at the head's camera*: its height is the camera's vertical field of view, so
it is scaled to the output height and centred; a wider plate is cropped at the sides, a narrower one
has its edge columns repeated (said once at start).  It is fitted to the output size once, on the CPU,
and then drawn by the renderer under the resolved face (one full-screen textured triangle per frame,
blended under the face's premultiplied alpha).

The face's border is blended into it with a feathered alpha in *mesh* space: each vertex carries its
distance along the mesh (as the camera sees the neutral face) from the mesh's outer border
(:func:`border_distance`), interpolated per pixel, and the fragment shader's alpha is
``smoothstep(0, feather, distance)``.  So the blend costs
nothing beyond that triangle (no mask pass, no extra read back, no CPU work per frame), moves with the face (a
jaw that drops or a head that turns keeps its soft edge), and is as wide on a coarse mesh as on a
dense one.  A screen-space alternative (a Poisson or Laplacian-pyramid blend of the read-back frame)
would also match colours at the seam, but costs a solve per frame on the CPU; the demo head's plate is
the portrait its texture was taken from, so the colours already match where the alpha ramps.

Only the *outer* border is feathered: vertices that share a position are welded first (a UV seam is
not a border), and of the welded mesh's border loops the longest is the outer one (the others are eye
or mouth openings, which stay hard).  A closed mesh has no border: its edge is MSAA's.
"""

from __future__ import annotations

import logging
import math
import warnings
from pathlib import Path

import numpy as np

from facerig.errors import ConfigError
from facerig.geom.laplacian import edge_distance

log = logging.getLogger(__name__)

MAX_PLATE_SIDE = 16384  # pixels; a plate beyond this (or beyond MAX_PLATE_PIXELS) is refused at start
MAX_PLATE_PIXELS = 64_000_000
DEFAULT_FEATHER = 0.06  # the blend's width as a share of the mesh's width (about 8 mm on the demo head)


def read_plate(path: str | Path, flag: str = "--plate") -> np.ndarray:
    """The plate image as (H, W, 3) uint8; ConfigError (one line) for a file that is missing, not an
    image, or huge (its size is read from the header before anything is decoded)."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path).expanduser()
    where = f"{flag} {path}"
    if not path.exists():
        raise ConfigError(f"{where}: no such file")
    if not path.is_file():
        raise ConfigError(f"{where}: not a file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # the size is checked below
            im = Image.open(path)
        with im:
            w, h = im.size
            if w > MAX_PLATE_SIDE or h > MAX_PLATE_SIDE or w * h > MAX_PLATE_PIXELS:
                raise ConfigError(f"{where}: {w}x{h} is too large for a plate (at most {MAX_PLATE_SIDE} a side "
                                  f"and {MAX_PLATE_PIXELS // 1_000_000} megapixels); scale it to the output size")
            rgb = np.asarray(im.convert("RGB"), dtype=np.uint8).copy()
    except ConfigError:
        raise
    except Image.DecompressionBombError as exc:  # Pillow's own limit, from the header as well
        raise ConfigError(f"{where}: too large for a plate ({exc}); scale it to the output size") from None
    except UnidentifiedImageError as exc:
        raise ConfigError(f"{where}: not a readable image ({exc})") from None
    except (OSError, ValueError, SyntaxError) as exc:  # truncated or corrupt files raise any of these
        raise ConfigError(f"{where}: cannot read it ({exc})") from None
    if rgb.ndim != 3 or rgb.shape[0] < 1 or rgb.shape[1] < 1:
        raise ConfigError(f"{where}: not a readable image (shape {rgb.shape})")
    return rgb


def fit_plate(image: np.ndarray, width: int, height: int, where: str = "plate") -> np.ndarray:
    """The plate at the output size (height, width, 3) uint8: scaled to the output height (the camera's
    vertical field), centred, cropped at the sides when wider; a narrower plate repeats its edge columns
    (logged once)."""
    from PIL import Image

    h, w = image.shape[:2]
    scaled_w = max(1, round(w * height / h))
    im = Image.fromarray(np.ascontiguousarray(image[..., :3], dtype=np.uint8))
    if (scaled_w, height) != (w, h):
        im = im.resize((scaled_w, height), Image.Resampling.LANCZOS)
    scaled = np.asarray(im, dtype=np.uint8)
    if scaled_w >= width:
        x0 = (scaled_w - width) // 2
        return np.ascontiguousarray(scaled[:, x0 : x0 + width])
    log.warning("%s: %dx%d is narrower than the output's %dx%d at the head's camera; its edge columns are "
                "repeated at the sides", where, w, h, width, height)
    left = (width - scaled_w) // 2
    cols = np.clip(np.arange(width) - left, 0, scaled_w - 1)
    return np.ascontiguousarray(scaled[:, cols])


def weld(vertices: np.ndarray, tolerance: float = 1e-6) -> np.ndarray:
    """(V,) int64: for each vertex, the id of the first vertex at the same position (within
    ``tolerance`` of the mesh's size): the copies a UV seam splits a vertex into share one id."""
    v = np.asarray(vertices, dtype=np.float64)
    scale = max(float(np.ptp(v, axis=0).max(initial=0.0)), 1e-12)
    keys = np.round(v / (scale * tolerance)).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    return first[inverse.ravel()].astype(np.int64)


def outer_border(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Vertex ids (welded ids, see :func:`weld`) of the mesh's outer border: the longest loop of edges
    that only one triangle uses.  Empty for a closed mesh."""
    v = np.asarray(vertices, dtype=np.float64)
    ids = weld(v)
    t = ids[np.asarray(triangles, dtype=np.int64)]
    t = t[(t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 2] != t[:, 0])]
    edges = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    border = unique[counts == 1]
    if not len(border):
        return np.zeros(0, np.int64)
    # Connected pieces of the border edges (loops), each with its length; the longest is the outer one.
    import scipy.sparse as sp
    from scipy.sparse import csgraph

    n = len(v)
    graph = sp.csr_matrix((np.ones(len(border)), (border[:, 0], border[:, 1])), shape=(n, n))
    _, label = csgraph.connected_components(graph, directed=False)
    edge_label = label[border[:, 0]]
    length = np.linalg.norm(v[border[:, 0]] - v[border[:, 1]], axis=1)
    totals = np.bincount(edge_label, weights=length)
    outer = int(np.argmax(totals))
    return np.unique(border[edge_label == outer])


def border_distance(vertices: np.ndarray, triangles: np.ndarray, view_dir: np.ndarray | None = None) -> np.ndarray:
    """(V,) float32: each vertex's distance along the mesh's edges from its outer border, in mesh units
    (0 on the border; +inf everywhere for a closed mesh, which then has no feather).

    With ``view_dir`` (the camera's looking direction) the distance is measured on the mesh as the
    camera sees it, flattened along that direction: the sides of a face, which turn away from the
    camera, would otherwise get a feather a few pixels wide on screen while the forehead's is wide."""
    v = np.asarray(vertices, dtype=np.float64)
    ids = weld(v)
    sources = outer_border(v, triangles)
    if not len(sources):
        return np.full(len(v), np.inf, np.float32)
    welded = ids[np.asarray(triangles, dtype=np.int64)]
    measured = v
    if view_dir is not None:
        d = np.asarray(view_dir, dtype=np.float64)
        d = d / max(float(np.linalg.norm(d)), 1e-300)
        measured = v - np.outer(v @ d, d)
    dist = edge_distance(measured, welded, sources)  # welded triangles: a seam does not stop the distance
    return dist[ids].astype(np.float32)


def feather_width(vertices: np.ndarray, share: float = DEFAULT_FEATHER) -> float:
    """The blend's width in mesh units: ``share`` of the mesh's width (its x extent)."""
    v = np.asarray(vertices, dtype=np.float64)
    width = float(np.ptp(v[:, 0])) if len(v) else 0.0
    return share * width if math.isfinite(width) else 0.0
