"""Build the built-in demo head from material that installed packages ship, nothing downloaded.

The portrait is ``skimage.data.astronaut()`` (public domain); MediaPipe's offline FaceMesh gives its 478
landmarks, and the topology is derived from FaceMesh's tessellation edge set.  Everything else (the UV
layout, the texture, the two regions and their PCA models) is computed here.

How the region models get their training data -- a "virtual capture", standing in for the paper's
multi-view capture (§4):

1. Each expression moves landmarks with smooth displacement fields (harmonic on the mesh graph): the
   upper lids come down onto the lower lids, the jaw drops, the mouth corners move.
2. The photo is warped with the moved mesh, and what a warp cannot show is painted in: the eyeballs
   (sclera, and the iris shifted for gaze) show through the moved lid opening, the mouth cavity (dark,
   a hint of the lower teeth) through the moved inner lips.
3. That frame's texture is extracted through a coarser proxy geometry -- the neutral mesh plus a damped,
   smoothed share of the displacement -- so the rest of the motion lands in the texture, as the paper's
   dynamic textures do.  The region's vertices are the proxy's.

The head ships its plate (``plate.png``, ``facerig serve --plate head``): the portrait as the head's
camera sees it (``facerig.demo.plate``).

Latent meaning (axes aligned with the capture's parameters by an orthogonal rotation, which keeps the
latents whitened):

- ``eyes``: x is gaze, + the irises move towards the image's right (the viewer's right), the captured
  extremes at about +-1.6; y is openness, + wider (about +1 at the widest capture), - closing (the
  photo's eyes sit near +0.5, shut near -2.2).
- ``mouth``: x is smile, + broader smile with the corners up, - relaxed and narrower (captured extremes
  near +-1.6); y is opening, + jaw open showing the dark mouth cavity (widest capture near +1.9),
  - lips closing over the teeth (the photo's smile sits near -0.6, closed lips near -1).

Latent 0 is the average of the captured expressions, close to the photo's own smiling face.  Beyond
about +-2 a linear model extrapolates: expressions exaggerate and blend (ghosting), as the paper's
Fig. 13 shows for PCA.

The mesh's deformation basis holds the leading PCA modes of all synthesised whole-mesh (proxy)
deformations, each scaled to one standard deviation over the synthesised frames.

Rebuild with ``python -m facerig.demo.build --out DIR [--size N] [--grid N]``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from facerig.capture.facemesh import (
    EYE_CHAINS,
    INNER_LOWER,
    INNER_UPPER,
    IRIS,
    MESH_LANDMARKS,
    MESH_VERTICES,
    OUTER_LOWER,
    OUTER_UPPER,
    facemesh_landmarks,
)
from facerig.demo.plate import PLATE_FILE, render_plate, write_plate
from facerig.geom.raster import image_sampler, locate, rasterize
from facerig.head import CameraSpec, HeadSpec, MeshSpec, RegionSpec, TextureSpec, save_head, vertices_in_roi

INTER_PUPIL_MM = 63.0  # an adult's typical pupil distance sets the scale of the photo
UV_MARGIN = 0.03
SKIN_FALLBACK = np.array([0.80, 0.62, 0.52])
CAVITY_RIM, CAVITY_DEEP = np.array([0.42, 0.17, 0.16]), np.array([0.13, 0.04, 0.04])
TONGUE, GUMS, LOWER_TEETH = np.array([0.58, 0.28, 0.27]), np.array([0.74, 0.42, 0.42]), np.array([0.68, 0.64, 0.58])

# -- the virtual capture's settings (image pixels of the 512 x 512 photo unless noted) -----------------
EYE_MEET = 0.25  # closed lids meet a quarter of the way up from the lower lid
EYE_WIDEN = 0.30  # "wide open" raises the lids by this share of the closing travel
GAZE_SHARE = 0.5  # the iris moves this share of its free play between the eye corners
JAW_DROP_PX = 9.0  # lower lip travel at full opening (~13 mm)
LIPS_MEET = 0.65  # closing lips meet this far down the inner-lip gap
SMILE_PX = (4.8, -2.6)  # corner travel (outwards, up) at full smile
RELAX_PX = (-3.6, 1.8)  # corner travel (outwards, down) at full relax
PROXY_SHARE = {"eyes": 0.75, "mouth": 0.75}  # share of the skin motion the proxy geometry carries
EXACT_PROXY_SHARE = {"eyes": 0.85, "mouth": 1.0}  # and of the iris's shift / the lips closing
SAMPLE_POWER = 1.5  # grid values |u|^p: more frames near the neutral face, as in real footage
BASIS_MODES = 6


@dataclass(frozen=True)
class Face:
    """The photo and its face: mesh points in pixels (x right, y down, z FaceMesh's: away from camera)."""

    photo: np.ndarray  # (H, W, 3) float64 in [0, 1]
    points: np.ndarray  # (V, 3) float64, the landmarks in MESH_LANDMARKS
    triangles: np.ndarray  # (T, 3) int32, counter-clockwise seen from the camera
    mm_per_px: float
    centre: np.ndarray  # (3,) pixel-space point that becomes the mesh origin

    @property
    def xy(self) -> np.ndarray:
        return self.points[:, :2]

    def to_mesh(self, points_px: np.ndarray) -> np.ndarray:
        """Pixel-space points -> mesh millimetres: x right, y up, z towards the camera."""
        return self.delta_to_mesh(np.asarray(points_px, dtype=np.float64) - self.centre)

    def delta_to_mesh(self, delta_px: np.ndarray) -> np.ndarray:
        return np.asarray(delta_px, dtype=np.float64) * np.array([1.0, -1.0, -1.0]) * self.mm_per_px


# =======================================================================================================
# Public API
# =======================================================================================================
def build_demo_head(out: Path, size: int = 512, grid: int = 9, progress: bool = True,
                    dataset: Path | None = None, dataset_grid: int = 15) -> Path:
    """Build the demo head into ``out`` (its files and region models rewritten): a ``size`` square
    texture and a ``grid`` x ``grid`` virtual capture per region.  Returns ``out``.

    ``dataset``: also write a training dataset in ``facerig prepare``'s format from a denser
    ``dataset_grid`` x ``dataset_grid`` virtual capture (every 7th frame held out for validation), so the
    neural region models can be trained for the demo head with ``facerig train`` like any captured head.
    """
    from tqdm import tqdm

    from facerig.registry import REGIONS, Registry

    PCARegionModel = Registry().get(REGIONS, "pca")  # through its entry point, like any plugin
    if size < 64 or grid < 2:
        raise ValueError("size must be at least 64 and grid at least 2")
    out = Path(out)
    shutil.rmtree(out / "regions", ignore_errors=True)  # no stale region models from an older build
    face = detect_face()
    uvs = uv_layout(face)
    sample = image_sampler(face.photo)
    texmap = TextureMap(face, uvs, size)
    texture = texmap.unwrap(sample)
    rois = region_rois(face, uvs, size)
    capture = VirtualCapture(face, Rig(face), sample)

    values = grid_values(grid)
    jobs = [(name, a, b) for name in ("eyes", "mouth") for a in values for b in values]
    frames: dict[str, list[tuple[float, float, np.ndarray, np.ndarray]]] = {"eyes": [], "mouth": []}
    deformations = []
    for name, a, b in tqdm(jobs, desc="virtual capture", disable=not progress, unit="frame"):
        params = _params(name, a, b)
        proxy = capture.proxy(name, params)
        patch = texmap.extract(rois[name], proxy[:, :2], lambda q, n=name, p=params: capture.look(n, p, q))
        deformations.append(face.delta_to_mesh(proxy - face.points))
        frames[name].append((a, b, patch, proxy))

    vertices = face.to_mesh(face.points).astype(np.float32)
    regions = []
    for name in ("eyes", "mouth"):
        idx = vertices_in_roi(uvs, rois[name], size, size)
        patches = np.stack([f[2] for f in frames[name]]).astype(np.float32)
        region_verts = np.stack([face.to_mesh(f[3])[idx] for f in frames[name]]).astype(np.float32)
        params = np.array([(f[0], f[1]) for f in frames[name]])
        model = PCARegionModel.fit(patches, region_verts, latent_dim=2)
        model = orient_latents(model, patches, region_verts, _axis_targets(name, params))
        model.save(out / "regions" / name)
        regions.append(RegionSpec(name=name, roi=rois[name], plugin="pca", path=f"regions/{name}"))

    spec = HeadSpec(
        name="astronaut",
        texture=TextureSpec(file="texture.png", width=size, height=size),
        mesh=MeshSpec(file="mesh.safetensors"),
        metres_per_unit=0.001,
        camera=demo_camera(vertices),
        regions=tuple(regions),
        plate=PLATE_FILE,
    )
    basis = deformation_basis(np.stack(deformations), BASIS_MODES)
    tex8 = np.clip(np.round(texture * 255.0), 0, 255).astype(np.uint8)
    # The plate (serve --plate head): the portrait itself, through the head's camera.
    write_plate(out / PLATE_FILE, render_plate(face.photo, face.xy, vertices, face.triangles, spec.camera))
    save_head(out, spec, tex8, vertices, face.triangles, uvs, basis)
    if dataset is not None:
        write_dataset(Path(dataset), out, face, uvs, texmap, rois, capture, dataset_grid, progress)
    return out


VAL_EVERY = 7  # dataset: every 7th virtual frame is a validation frame


def write_dataset(root: Path, head_dir: Path, face: Face, uvs: np.ndarray, texmap: TextureMap,
                  rois: dict[str, tuple[int, int, int, int]], capture: VirtualCapture, grid: int,
                  progress: bool) -> Path:
    """The virtual capture on a ``grid`` x ``grid`` expression grid, in the dataset format of facerig prepare.

    One "clip" per region's sweep would mix the regions' frames; instead frame k of the clip ``virtual``
    is the k-th grid point for both regions (their sweeps are independent, as in the paper's separate
    takes per region).  ``params.json`` keeps each frame's expression parameters.
    """
    import json

    from tqdm import tqdm

    from facerig.capture.dataset import ClipEntry, FrameEntry, Manifest, RegionEntry, save_arrays

    root = Path(root)
    shutil.rmtree(root, ignore_errors=True)
    values = grid_values(grid)
    points = [(a, b) for a in values for b in values]
    regions, params = [], {}
    size = texmap.size
    for name in ("eyes", "mouth"):
        idx = vertices_in_roi(uvs, rois[name], size, size)
        patches, verts = [], []
        for a, b in tqdm(points, desc=f"virtual capture {name}", disable=not progress, unit="frame"):
            prm = _params(name, a, b)
            proxy = capture.proxy(name, prm)
            patch = texmap.extract(rois[name], proxy[:, :2], lambda q, n=name, p=prm: capture.look(n, p, q))
            patches.append(np.clip(np.round(patch * 255.0), 0, 255).astype(np.uint8))
            verts.append(face.to_mesh(proxy)[idx].astype(np.float32))
        save_arrays(root / "regions" / name / "virtual.safetensors",
                    {"patches": np.stack(patches), "vertices": np.stack(verts),
                     "frame": np.arange(len(points), dtype=np.int64)})
        regions.append(RegionEntry(name, list(rois[name]), idx.tolist()))
        params[name] = [list(_axis_targets(name, np.array([pt]))[0]) for pt in points]
    frames = [FrameEntry("virtual", k, k / 30.0, True, "val" if k % VAL_EVERY == VAL_EVERY - 1 else "train")
              for k in range(len(points))]
    Manifest(texture_size=size, regions=regions, clips=[ClipEntry("virtual", "", 30.0, size, size, len(points))],
             frames=frames).save(root)
    (root / "params.json").write_text(json.dumps({"axes": {"eyes": ["gaze", "openness"], "mouth": ["smile", "opening"]},
                                                  "targets": params}) + "\n")
    shutil.copytree(head_dir, root / "head", ignore=shutil.ignore_patterns("regions"))
    head_toml = root / "head" / "head.toml"
    from facerig.config import dump_toml, read_toml

    table = read_toml(head_toml)
    table.pop("regions", None)
    head_toml.write_text(dump_toml(table))
    return root


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m facerig.demo.build --out DIR [--size N] [--grid N]``."""
    parser = argparse.ArgumentParser(
        prog="python -m facerig.demo.build",
        description="Rebuild the built-in demo head from skimage's astronaut photo and MediaPipe FaceMesh.",
    )
    parser.add_argument("--out", type=Path, required=True, help="head folder to write (replaced)")
    parser.add_argument("--size", type=int, default=512, help="texture size in pixels (default 512)")
    parser.add_argument("--grid", type=int, default=9, help="expression grid per region (default 9)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--dataset", type=Path, help="also write a training dataset (facerig prepare's format) here")
    parser.add_argument("--dataset-grid", type=int, default=15, help="expression grid of the dataset (default 15)")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    try:
        build_demo_head(args.out, size=args.size, grid=args.grid, progress=not args.quiet, dataset=args.dataset,
                        dataset_grid=args.dataset_grid)
    except (ValueError, ImportError, RuntimeError) as exc:
        print(f"facerig.demo.build: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {args.out} in {time.perf_counter() - start:.1f} s")
    return 0


# =======================================================================================================
# The face: landmarks, topology, scale
# =======================================================================================================
def detect_face() -> Face:
    """FaceMesh on the astronaut photo -> landmarks, triangles and the pixel-to-millimetre scale."""
    from skimage import data

    rgb = data.astronaut()
    points = facemesh_landmarks(rgb)[list(MESH_LANDMARKS)]
    photo = rgb.astype(np.float64) / 255.0
    triangles = facemesh_triangles(points[:, :2])
    ipd = np.linalg.norm(points[IRIS[0][0], :2] - points[IRIS[1][0], :2])
    lo, hi = points.min(0), points.max(0)
    return Face(photo, points, triangles, INTER_PUPIL_MM / ipd, (lo + hi) / 2.0)


def facemesh_triangles(xy: np.ndarray) -> np.ndarray:
    """Triangles of FaceMesh's tessellation, plus fills for the eye and mouth openings, oriented.

    FaceMesh ships its tessellation as an edge set.  A 3-clique is a face unless another vertex lies
    inside it in 2D (such cliques wrap around a vertex); a few genuine faces fail that test where the
    photo's projection folds, and are put back because they fill a hole of exactly their three edges.
    The eye and mouth openings are holes in the tessellation.  The mouth gets a strip between the
    inner lips; each eye is zipped from both lids to the line through its iris points, so the eyeball
    can be textured and the iris moved.
    """
    from mediapipe.python.solutions.face_mesh_connections import FACEMESH_TESSELATION

    edges = {tuple(sorted(e)) for e in FACEMESH_TESSELATION}
    neighbours: dict[int, set[int]] = {}
    for a, b in edges:
        neighbours.setdefault(a, set()).add(b)
        neighbours.setdefault(b, set()).add(a)
    cliques = sorted({tuple(sorted((a, b, c))) for a, b in edges for c in neighbours[a] & neighbours[b]})
    faces, doubtful = [], []
    face_xy = xy[:468]
    for tri in cliques:
        (faces if not _encloses_vertex(face_xy, tri) else doubtful).append(tri)
    use = _edge_use(faces)
    for tri in doubtful:
        tri_edges = [tuple(sorted(e)) for e in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[0], tri[2]))]
        if all(use.get(e, 0) == 1 for e in tri_edges):
            faces.append(tri)
            for e in tri_edges:
                use[e] += 1
    faces.extend(zip_triangles(INNER_UPPER, INNER_LOWER, xy))
    for (upper, lower), (centre, edges) in zip(EYE_CHAINS, IRIS, strict=True):
        a, b = sorted(edges, key=lambda v: abs(xy[v, 0] - xy[upper[0], 0]))  # a: nearer upper[0]
        middle = (upper[0], a, centre, b, upper[-1])
        faces.extend(zip_triangles(upper, middle, xy) + zip_triangles(middle, lower, xy))
    return orient_triangles(np.array(faces, dtype=np.int32), xy * np.array([1.0, -1.0]))


def _encloses_vertex(xy: np.ndarray, tri: tuple[int, int, int]) -> bool:
    a, b, c = xy[list(tri)]
    m = np.array([b - a, c - a]).T
    if abs(np.linalg.det(m)) < 1e-12:
        return True
    lam = np.linalg.solve(m, (xy - a).T).T
    inside = (lam[:, 0] > 1e-9) & (lam[:, 1] > 1e-9) & (lam.sum(1) < 1 - 1e-9)
    inside[list(tri)] = False
    return bool(inside.any())


def _edge_use(faces: list[tuple[int, int, int]]) -> dict[tuple[int, int], int]:
    use: dict[tuple[int, int], int] = {}
    for tri in faces:
        for e in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[0], tri[2])):
            key = tuple(sorted(e))
            use[key] = use.get(key, 0) + 1
    return use


def zip_triangles(first: Sequence[int], second: Sequence[int], xy: np.ndarray) -> list[tuple[int, int, int]]:
    """Triangles between two polylines with the same end points, advancing along whichever is behind
    (measured along the line between the end points)."""
    axis = xy[first[-1]] - xy[first[0]]

    def along(v: int) -> float:
        return float((xy[v] - xy[first[0]]) @ axis / (axis @ axis))

    i = j = 0
    tris = []
    while i < len(first) - 1 or j < len(second) - 1:
        step_first = j == len(second) - 1 or (i < len(first) - 1 and along(first[i + 1]) <= along(second[j + 1]))
        if step_first:
            tri = (first[i], second[j], first[i + 1])
            i += 1
        else:
            tri = (first[i], second[j], second[j + 1])
            j += 1
        if len(set(tri)) == 3:
            tris.append(tri)
    return tris


def orient_triangles(triangles: np.ndarray, xy_up: np.ndarray) -> np.ndarray:
    """Consistent winding by walking the mesh, then counter-clockwise (in x right, y up) overall."""
    tris = triangles.copy()
    by_edge: dict[tuple[int, int], list[int]] = {}
    for t, tri in enumerate(tris):
        for k in range(3):
            by_edge.setdefault(tuple(sorted((tri[k], tri[(k + 1) % 3]))), []).append(t)
    done = np.zeros(len(tris), bool)
    for seed in range(len(tris)):
        if done[seed]:
            continue
        done[seed] = True
        stack = [seed]
        while stack:
            t = stack.pop()
            tri = tris[t]
            for k in range(3):
                a, b = tri[k], tri[(k + 1) % 3]
                for u in by_edge[tuple(sorted((a, b)))]:
                    if done[u]:
                        continue
                    other = list(tris[u])
                    # A consistent neighbour runs the shared edge the other way (b -> a).
                    if any(other[j] == a and other[(j + 1) % 3] == b for j in range(3)):
                        tris[u] = tris[u][::-1]
                    done[u] = True
                    stack.append(u)
    if signed_areas(xy_up, tris).sum() < 0:
        tris = tris[:, ::-1]
    return np.ascontiguousarray(tris, dtype=np.int32)


def signed_areas(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    a, b, c = points[triangles[:, 0]], points[triangles[:, 1]], points[triangles[:, 2]]
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))


def vertex_adjacency(triangles: np.ndarray, n: int):
    """Symmetric 0/1 sparse adjacency of the mesh graph."""
    from scipy import sparse

    i = np.concatenate([triangles[:, 0], triangles[:, 1], triangles[:, 2]])
    j = np.concatenate([triangles[:, 1], triangles[:, 2], triangles[:, 0]])
    adj = sparse.coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)).tocsr()
    adj = ((adj + adj.T) > 0).astype(np.float64)
    return adj.tocsr()


# =======================================================================================================
# UV layout and texture space
# =======================================================================================================
def uv_layout(face: Face) -> np.ndarray:
    """Planar projection of the frontal face into [0.03, 0.97]^2, keeping the aspect ratio.

    The inner lips are pushed apart first (harmonically, fading out towards the outer lip contour),
    so the mouth opening keeps texture area for a mouth interior; then any triangle the projection
    folds over (beside the nose, at the face outline) is relaxed until none is flipped.
    """
    adj = vertex_adjacency(face.triangles, MESH_VERTICES)
    driven = {v: np.array([0.0, -1.2, 0.0]) for v in INNER_UPPER[1:-1]}
    driven.update({v: np.array([0.0, 1.2, 0.0]) for v in INNER_LOWER[1:-1]})
    outer = set(OUTER_UPPER) | set(OUTER_LOWER) | {INNER_UPPER[0], INNER_UPPER[-1]}
    push = harmonic_field(adj, driven, outer | _far_from(adj, set(driven), 3))
    up = unfold((face.xy + push[:, :2]) * np.array([1.0, -1.0]), face.triangles, adj)
    lo, hi = up.min(0), up.max(0)
    scale = (1.0 - 2.0 * UV_MARGIN) / (hi - lo).max()
    uv = (up - (lo + hi) / 2.0) * scale + 0.5
    return np.clip(uv, 0.0, 1.0).astype(np.float32)


def unfold(points: np.ndarray, triangles: np.ndarray, adj, iterations: int = 200) -> np.ndarray:
    """Move the vertices of flipped (clockwise) triangles towards their neighbours' mean until none is."""
    pts = points.copy()
    degree = np.asarray(adj.sum(1)).ravel()
    for _ in range(iterations):
        flipped = signed_areas(pts, triangles) <= 1e-9
        if not flipped.any():
            return pts
        verts = np.unique(triangles[flipped])
        ring = np.unique(np.concatenate([verts, adj[verts].indices]))
        mean = (adj @ pts) / degree[:, None]
        pts[ring] = 0.5 * pts[ring] + 0.5 * mean[ring]
    raise RuntimeError("could not unfold the UV layout")


def region_rois(face: Face, uvs: np.ndarray, size: int) -> dict[str, tuple[int, int, int, int]]:
    """Texture rectangles for ``eyes`` (both eyes and lids) and ``mouth`` (lips, corners, some chin)."""
    px = np.stack([uvs[:, 0] * size, (1.0 - uvs[:, 1]) * size], 1)
    eye_ids = sorted({v for chains in EYE_CHAINS for chain in chains for v in chain})
    lo, hi = px[eye_ids].min(0), px[eye_ids].max(0)
    height = hi[1] - lo[1]
    eyes = _rect(lo - [0.08 * (hi - lo)[0], 0.9 * height], hi + [0.08 * (hi - lo)[0], 0.55 * height], size)
    lip_ids = sorted(set(OUTER_UPPER) | set(OUTER_LOWER))
    lo, hi = px[lip_ids].min(0), px[lip_ids].max(0)
    width, height = hi - lo
    mouth = _rect(lo - [0.14 * width, 0.45 * height], hi + [0.14 * width, 1.3 * height], size)
    if eyes[1] + eyes[3] > mouth[1]:
        raise RuntimeError(f"eye and mouth regions overlap: {eyes} / {mouth}")
    return {"eyes": eyes, "mouth": mouth}


def _rect(lo: np.ndarray, hi: np.ndarray, size: int) -> tuple[int, int, int, int]:
    x0, y0 = np.maximum(np.floor(lo), 0).astype(int)
    x1, y1 = np.minimum(np.ceil(hi), size).astype(int)
    return int(x0), int(y0), int(x1 - x0), int(y1 - y0)


class TextureMap:
    """Which triangle and barycentric weights each texel has, to fill texels from any image function."""

    def __init__(self, face: Face, uvs: np.ndarray, size: int) -> None:
        self.face = face
        self.size = size
        tex_px = np.stack([uvs[:, 0] * size, (1.0 - uvs[:, 1]) * size], 1).astype(np.float64)
        self.tri_id, self.bary = rasterize(tex_px[face.triangles], size, size)
        self.covered = self.tri_id >= 0
        self.static: np.ndarray | None = None  # the neutral unwrap, once made

    def image_points(self, tri_id: np.ndarray, bary: np.ndarray, vertex_xy: np.ndarray) -> np.ndarray:
        """Image positions of texels (their triangles and weights) through vertices at ``vertex_xy``."""
        return np.einsum("nk,nkd->nd", bary, vertex_xy[self.face.triangles[tri_id]])

    def unwrap(self, look: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """The full texture through the neutral mesh; texels off the mesh get the nearest edge colour."""
        tex = np.zeros((self.size, self.size, 3))
        tex[self.covered] = look(self.image_points(self.tri_id[self.covered], self.bary[self.covered], self.face.xy))
        self.static = fill_outside(tex, self.covered)
        return self.static

    def extract(self, roi: tuple[int, int, int, int], vertex_xy: np.ndarray, look) -> np.ndarray:
        """One ROI patch of a frame: every texel looks at the image through the given proxy vertices."""
        if self.static is None:
            raise RuntimeError("unwrap the static texture before extracting frames")
        x, y, w, h = roi
        window = np.s_[y : y + h, x : x + w]
        covered = self.covered[window]
        patch = self.static[window].copy()  # texels off the mesh keep the static texture's fill
        patch[covered] = look(self.image_points(self.tri_id[window][covered], self.bary[window][covered], vertex_xy))
        return np.clip(patch, 0.0, 1.0)


def fill_outside(texture: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """Texels off the mesh: the nearest covered texel's colour, blurred with distance, never black."""
    from scipy import ndimage

    if covered.all():
        return texture
    if not covered.any():
        return np.broadcast_to(SKIN_FALLBACK, texture.shape).copy()
    dist, (iy, ix) = ndimage.distance_transform_edt(~covered, return_indices=True)
    nearest = texture[iy, ix]
    blurred = np.stack([ndimage.gaussian_filter(nearest[..., c], 10.0) for c in range(3)], -1)
    t = np.clip(dist / 6.0, 0.0, 1.0)[..., None]
    out = np.where(covered[..., None], texture, (1 - t) * nearest + t * blurred)
    return out


def polygon_sdf(points: np.ndarray, polygon: np.ndarray, reach: float = 4.0) -> np.ndarray:
    """Signed distance from points to a closed polygon, negative inside; exact up to ``reach`` outside
    (farther points read ``reach``), which is all the soft masks here need and keeps it cheap."""
    sd = np.full(len(points), reach)
    lo, hi = polygon.min(0) - reach, polygon.max(0) + reach
    near = np.flatnonzero(np.all((points >= lo) & (points <= hi), axis=1))
    if len(near) == 0:
        return sd
    p = points[near]
    a = polygon[None, :, :]
    ab = np.roll(polygon, -1, axis=0)[None] - a
    ap = p[:, None, :] - a
    t = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    off = ap - t[..., None] * ab
    dist = np.sqrt((off * off).sum(-1).min(1))
    ay, by = a[..., 1], a[..., 1] + ab[..., 1]
    py = p[:, None, 1]
    crosses = (ay > py) != (by > py)
    x_at = a[..., 0] + ab[..., 0] * (py - ay) / np.where(np.abs(ab[..., 1]) > 1e-12, ab[..., 1], 1e-12)
    inside = (crosses & (p[:, None, 0] < x_at)).sum(1) % 2 == 1
    sd[near] = np.minimum(np.where(inside, -dist, dist), reach)
    return sd


# =======================================================================================================
# Expressions: displacement fields and the virtual capture
# =======================================================================================================
def harmonic_field(adj, driven: dict[int, np.ndarray], zero: set[int]) -> np.ndarray:
    """(V, 3) field: given values at ``driven`` vertices, 0 at ``zero``, harmonic (smooth) elsewhere."""
    from scipy.sparse.linalg import spsolve

    n = adj.shape[0]
    field = np.zeros((n, 3))
    fixed = np.zeros(n, bool)
    for v, value in driven.items():
        field[v] = value
        fixed[v] = True
    fixed[list(zero - set(driven))] = True
    free = np.flatnonzero(~fixed)
    if len(free):
        degree = np.asarray(adj.sum(1)).ravel()
        lap = (-adj).tolil()
        lap.setdiag(degree)
        lap = lap.tocsr()
        rhs = -(lap[free][:, np.flatnonzero(fixed)] @ field[fixed])
        sol = spsolve(lap[free][:, free].tocsc(), rhs)
        field[free] = np.asarray(sol).reshape(len(free), 3)
    return field


def _far_from(adj, sources: set[int], rings: int) -> set[int]:
    """Vertices more than ``rings`` graph steps away from ``sources``."""
    reach = np.zeros(adj.shape[0], bool)
    reach[list(sources)] = True
    for _ in range(rings):
        reach = reach | (adj @ reach.astype(float) > 0)
    return set(np.flatnonzero(~reach).tolist())


def smooth_field(adj, field: np.ndarray, iterations: int = 2) -> np.ndarray:
    """A few passes of neighbour averaging: the proxy geometry follows motion coarsely."""
    degree = np.asarray(adj.sum(1)).ravel()[:, None]
    for _ in range(iterations):
        field = 0.5 * field + 0.5 * (adj @ field) / degree
    return field


class Rig:
    """Unit displacement fields (pixel space, z as FaceMesh's) for the synthesised expressions."""

    def __init__(self, face: Face) -> None:
        self.face = face
        self.adj = vertex_adjacency(face.triangles, MESH_VERTICES)
        lm = face.points
        # Eyes: lids close onto a line a quarter up from the lower lid; corners stay.
        driven: dict[int, np.ndarray] = {}
        contour: set[int] = set()
        for upper, lower in EYE_CHAINS:
            contour |= set(upper) | set(lower)
            for u, v in zip(upper[1:-1], lower[1:-1], strict=True):
                meet = lm[v] + EYE_MEET * (lm[u] - lm[v])
                driven[u] = _xy(meet - lm[u])
                driven[v] = _xy(meet - lm[v])
            driven[upper[0]] = driven[upper[-1]] = np.zeros(3)
        self.eye_close = harmonic_field(self.adj, driven, _far_from(self.adj, contour, 3))
        # Gaze: the iris slides sideways, by a share of its free play between the eye corners.
        self.gaze = np.zeros((MESH_VERTICES, 3))
        self.gaze_px = []
        for (upper, _), (centre, edges) in zip(EYE_CHAINS, IRIS, strict=True):
            radius = np.mean([np.linalg.norm(lm[e, :2] - lm[centre, :2]) for e in edges])
            half_width = 0.5 * np.linalg.norm(lm[upper[0], :2] - lm[upper[-1], :2])
            self.gaze_px.append(GAZE_SHARE * max(half_width - radius, 0.0))
            self.gaze[[centre, *edges], 0] = self.gaze_px[-1]

        # Mouth: the jaw drops (lower lip and chin down, a little back), corners a third of it.
        mouth_y = lm[list(INNER_UPPER + INNER_LOWER), 1].mean()
        top_y = lm[list(OUTER_UPPER), 1].min()
        oval = _face_oval()
        chin_y = lm[oval, 1].max()
        corners = (INNER_UPPER[0], INNER_UPPER[-1], OUTER_UPPER[0], OUTER_UPPER[-1])
        drop = np.array([0.0, JAW_DROP_PX, 0.25 * JAW_DROP_PX])
        driven = {v: drop for v in INNER_LOWER[1:-1] + OUTER_LOWER[1:-1]}
        driven.update({v: np.zeros(3) for v in INNER_UPPER[1:-1] + OUTER_UPPER[1:-1]})
        driven.update({v: 0.35 * drop for v in corners})
        for v in oval:
            driven[v] = drop * np.clip((lm[v, 1] - mouth_y) / (chin_y - mouth_y), 0.0, 1.0)
        above = {v for v in range(MESH_VERTICES) if lm[v, 1] < top_y - 1.0}
        self.jaw_open = harmonic_field(self.adj, driven, above)

        # Closing: inner lips meet, the upper lip coming down further; the jaw rises with the lower lip.
        gap = lm[list(INNER_LOWER)] - lm[list(INNER_UPPER)]
        driven = {}
        for k in range(1, len(INNER_UPPER) - 1):
            driven[INNER_UPPER[k]] = _xy(LIPS_MEET * gap[k])
            driven[INNER_LOWER[k]] = _xy((LIPS_MEET - 1.0) * gap[k])
            driven[OUTER_UPPER[k]] = _xy(0.3 * LIPS_MEET * gap[k])
            driven[OUTER_LOWER[k]] = _xy((LIPS_MEET - 1.0) * gap[k])
        rise = _xy((LIPS_MEET - 1.0) * gap[len(gap) // 2])
        driven.update({v: np.zeros(3) for v in corners})
        for v in oval:
            driven[v] = rise * np.clip((lm[v, 1] - mouth_y) / (chin_y - mouth_y), 0.0, 1.0)
        self.lips_close = harmonic_field(self.adj, driven, above - set(driven))

        # Smile / relax: the corners move outwards and up, or inwards and down.
        lips = set(INNER_UPPER + INNER_LOWER + OUTER_UPPER + OUTER_LOWER)
        far = _far_from(self.adj, lips, 3)
        self.smile = self._corners(corners, SMILE_PX, far)
        self.relax = self._corners(corners, RELAX_PX, far)

    def _corners(self, corners: Sequence[int], move: tuple[float, float], far: set[int]) -> np.ndarray:
        cx = self.face.points[list(corners), 0].mean()
        driven = {}
        for v in corners:
            side = np.sign(self.face.points[v, 0] - cx)
            driven[v] = np.array([side * move[0], move[1], 0.0])
        return harmonic_field(self.adj, driven, far)

    def displacement(self, region: str, params: dict[str, float]) -> tuple[np.ndarray, np.ndarray]:
        """(V, 3) pixel-space displacement of the expression ``params`` of ``region``, in two parts:
        skin motion, which the proxy follows smoothed and damped, and motion it follows as is (the
        iris's shift; the lips closing, so a closed mouth leaves no sliver of mouth strip open)."""
        if region == "eyes":
            c = params["closure"]
            return (c if c >= 0 else EYE_WIDEN * c) * self.eye_close, params["gaze"] * self.gaze
        o, s = params["open"], params["smile"]
        skin = max(o, 0.0) * self.jaw_open + max(s, 0.0) * self.smile + max(-s, 0.0) * self.relax
        return skin, max(-o, 0.0) * self.lips_close


def opening_polygon(points: np.ndarray, upper: Sequence[int], lower: Sequence[int]) -> np.ndarray:
    """The closed outline between two contours sharing their corners, smoothed (Catmull-Rom) so the
    painted masks follow a curve rather than the landmarks' straight segments."""
    return np.concatenate([catmull_rom(points[list(upper), :2]), catmull_rom(points[list(lower), :2])[-2:0:-1]])


def catmull_rom(chain: np.ndarray, steps: int = 4) -> np.ndarray:
    """An open chain of points resampled ``steps`` times per segment along a Catmull-Rom spline."""
    p = np.concatenate([chain[:1], chain, chain[-1:]])
    t = (np.arange(steps) / steps)[:, None]
    out = []
    for i in range(1, len(p) - 2):
        p0, p1, p2, p3 = p[i - 1], p[i], p[i + 1], p[i + 2]
        out.append(0.5 * (2 * p1 + (p2 - p0) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2
                          + (3 * p1 - p0 - 3 * p2 + p3) * t**3))
    out.append(chain[-1:])
    return np.concatenate(out)


def sorted_xy(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A polyline's x and y, ordered by x, for ``np.interp``."""
    order = np.argsort(points[:, 0])
    return points[order, 0], points[order, 1]


def _xy(v: np.ndarray) -> np.ndarray:
    return np.array([v[0], v[1], 0.0])


def _face_oval() -> list[int]:
    from mediapipe.python.solutions.face_mesh_connections import FACEMESH_FACE_OVAL

    return sorted({v for e in FACEMESH_FACE_OVAL for v in e})


class VirtualCapture:
    """The photo as a face in a given expression: warped skin plus painted eyeballs and mouth cavity."""

    def __init__(self, face: Face, rig: Rig, sample: Callable[[np.ndarray], np.ndarray]) -> None:
        self.face = face
        self.rig = rig
        self.sample = sample
        lm = face.points
        self.eyes = [self._eye(upper, lower, iris) for (upper, lower), iris in zip(EYE_CHAINS, IRIS, strict=True)]
        for eye, gaze_px in zip(self.eyes, rig.gaze_px, strict=True):
            eye["gaze_px"] = gaze_px
        self.inner_neutral = opening_polygon(lm, INNER_UPPER, INNER_LOWER)

    def _eye(self, upper, lower, iris) -> dict:
        lm = self.face.points
        centre = lm[iris[0], :2]
        radius = float(np.mean([np.linalg.norm(lm[i, :2] - centre) for i in iris[1]]))
        opening = opening_polygon(lm, upper, lower)
        # Sclera and iris colours from the photo's own pixels inside the opening.
        lo, hi = np.floor(opening.min(0)).astype(int), np.ceil(opening.max(0)).astype(int)
        rows, cols = np.mgrid[lo[1] : hi[1], lo[0] : hi[0]]
        pix = np.stack([cols.ravel(), rows.ravel()], 1) + 0.5
        colours = self.face.photo[rows.ravel(), cols.ravel()]
        inside = polygon_sdf(pix, opening) < -0.5
        r = np.linalg.norm(pix - centre, axis=1)
        white = colours[inside & (r > radius + 0.8)]
        if len(white) < 3:
            sclera = np.array([0.85, 0.80, 0.78])
        else:
            bright = white[white.sum(1) >= np.median(white.sum(1))]
            sclera = bright.mean(0)
        iris_px = colours[inside & (r < radius * 0.8)]
        iris_colour = iris_px.mean(0) if len(iris_px) else np.array([0.3, 0.2, 0.15])
        return {
            "upper": upper, "lower": lower, "centre": centre, "radius": radius, "opening": opening,
            "sclera": sclera, "iris": iris_colour,
        }

    def proxy(self, region: str, params: dict[str, float]) -> np.ndarray:
        """(V, 3) pixel-space proxy vertices: neutral plus a damped, smoothed share of the motion."""
        skin, exact = self.rig.displacement(region, params)
        smooth = PROXY_SHARE[region] * smooth_field(self.rig.adj, skin)
        return self.face.points + smooth + EXACT_PROXY_SHARE[region] * exact

    def look(self, region: str, params: dict[str, float], q: np.ndarray) -> np.ndarray:
        """Colours of the expression's image at pixel positions ``q`` (N, 2)."""
        lm = self.face.points
        moved = lm + sum(self.rig.displacement(region, params))
        tri = self.face.triangles
        t, lam = locate(q, moved[tri, :2], depth=-moved[tri, 2])
        src = np.einsum("nk,nkd->nd", lam, lm[tri[np.maximum(t, 0)], :2])
        src = np.where((t >= 0)[:, None], src, q)
        colour = self.sample(src)
        # What shows through the moved lid / lip openings is painted, only where it shows.
        if region == "eyes":
            for eye in self.eyes:
                opening = opening_polygon(moved, eye["upper"], eye["lower"])
                alpha = np.clip(-polygon_sdf(q, opening, reach=0.5) / 0.6, 0.0, 1.0)
                sel = np.flatnonzero(alpha > 0)
                ball = self._eyeball(eye, q[sel], params["gaze"], moved[list(eye["upper"]), :2])
                colour[sel] += alpha[sel, None] * (ball - colour[sel])
        else:
            inner = opening_polygon(moved, INNER_UPPER, INNER_LOWER)
            alpha = np.clip(-polygon_sdf(q, inner, reach=0.5) / 0.6, 0.0, 1.0)
            sel = np.flatnonzero(alpha > 0)
            colour[sel] += alpha[sel, None] * (self._mouth_interior(q[sel], moved, inner) - colour[sel])
        return colour

    def _eyeball(self, eye: dict, q: np.ndarray, gaze: float, lid: np.ndarray) -> np.ndarray:
        """The eyeball, fixed in the image: the photo's inside the neutral opening, sclera beyond, and
        the iris moved by ``gaze`` (its old place painted over with sclera).  Painted sclera is shaded
        under the (moved) upper lid and towards the corners, as a real eyeball is."""
        shift = np.array([gaze * eye["gaze_px"], 0.0])
        r = eye["radius"]
        below_lid = q[:, 1] - np.interp(q[:, 0], *sorted_xy(lid))
        across = (q[:, 0] - eye["centre"][0]) / max(eye["gaze_px"] / GAZE_SHARE + r, 1.0)
        shade = (1.0 - 0.45 * np.exp(-np.maximum(below_lid, 0.0) / 1.2)) * (1.0 - 0.25 * np.minimum(across**2, 1.0))
        sclera = shade[:, None] * eye["sclera"]
        inside = np.clip(1.0 - polygon_sdf(q, eye["opening"]) / 0.5, 0.0, 1.0)[:, None]
        base = inside * self.sample(q) + (1 - inside) * sclera
        cover = np.clip((r + 0.7 - np.linalg.norm(q - eye["centre"], axis=1)) / 1.0, 0.0, 1.0)
        cover = (cover * min(1.0, abs(shift[0]) / 0.75))[:, None]
        base = (1 - cover) * base + cover * sclera
        src = q - shift
        seen = np.clip(1.0 - polygon_sdf(src, eye["opening"]) / 0.5, 0.0, 1.0)[:, None]
        iris = seen * self.sample(src) + (1 - seen) * eye["iris"]
        disc = np.clip((r + 0.5 - np.linalg.norm(src - eye["centre"], axis=1)) / 1.0, 0.0, 1.0)[:, None]
        return (1 - disc) * base + disc * iris

    def _mouth_interior(self, q: np.ndarray, moved: np.ndarray, inner: np.ndarray) -> np.ndarray:
        """The mouth behind the moved lips, fixed to the skull: the photo's upper teeth inside the
        neutral opening, gums above them, below them a dark cavity (darker deeper in, a tongue at the
        bottom) and a hint of the lower teeth riding on the lower lip."""
        lm = self.face.points
        x, y = q[:, 0], q[:, 1]
        y_up0 = np.interp(x, lm[list(INNER_UPPER), 0], lm[list(INNER_UPPER), 1])
        y_low0 = np.interp(x, lm[list(INNER_LOWER), 0], lm[list(INNER_LOWER), 1])
        y_low = np.interp(x, moved[list(INNER_LOWER), 0], moved[list(INNER_LOWER), 1])

        depth = np.clip(-polygon_sdf(q, inner) / 3.0, 0.0, 1.0)[:, None]
        cavity = (1 - depth) * CAVITY_RIM + depth * CAVITY_DEEP
        above_low = y_low - y  # distance above the moved lower lip
        tongue = np.clip((1.0 - above_low / 2.5) * (y_low - y_low0 - 2.0) / 3.0, 0.0, 0.7)[:, None]
        cavity = (1 - tongue) * cavity + tongue * TONGUE
        band = np.clip(0.25 * (y_low - y_low0), 0.0, 1.4)
        teeth_low = np.clip(np.minimum(above_low / 0.4, (band - above_low) / 0.5), 0.0, 1.0)[:, None]
        cavity = (1 - teeth_low) * cavity + teeth_low * LOWER_TEETH
        gum = np.clip((y_up0 - y) / 0.6, 0.0, 1.0)[:, None]
        behind = (1 - gum) * cavity + gum * GUMS

        # The photo's teeth, inside the neutral opening but clear of the lower lip's edge.
        keep = np.clip(1.0 - polygon_sdf(q, self.inner_neutral) / 0.5, 0.0, 1.0)
        clear = np.minimum(0.6, 0.3 * np.maximum(y_low - y_low0, 0.0))  # none in the neutral frame
        keep = (keep * np.clip((y_low0 - clear - y) / 0.5 + (clear == 0), 0.0, 1.0))[:, None]
        return keep * self.sample(q) + (1 - keep) * behind


# =======================================================================================================
# Sampling the expressions, orienting the latents, the basis and the camera
# =======================================================================================================
def grid_values(grid: int) -> np.ndarray:
    """``grid`` values in [-1, 1], denser near 0 (most frames of real footage are near neutral)."""
    u = np.linspace(-1.0, 1.0, grid)
    return np.sign(u) * np.abs(u) ** SAMPLE_POWER


def _params(region: str, a: float, b: float) -> dict[str, float]:
    """Grid values -> expression parameters.  eyes: a closure (+ shut, - wide), b gaze; mouth: a
    opening (+ jaw open, - lips closed), b smile."""
    if region == "eyes":
        return {"closure": float(a), "gaze": float(b)}
    return {"open": float(a), "smile": float(b)}


def _axis_targets(region: str, params: np.ndarray) -> np.ndarray:
    """What latent x and y should follow: eyes (gaze, openness = -closure); mouth (smile, opening)."""
    a, b = params[:, 0], params[:, 1]
    return np.stack([b, -a], 1) if region == "eyes" else np.stack([b, a], 1)


def orient_latents(model, patches: np.ndarray, vertices: np.ndarray, targets: np.ndarray):
    """Rotate (orthogonally, so latents stay whitened) so latent axis k follows ``targets[:, k]``."""
    z = model.encode_batch(patches, vertices).astype(np.float64)
    t = targets - targets.mean(0)
    t = t / np.maximum(t.std(0), 1e-12)
    u, _, vt = np.linalg.svd(t.T @ z)  # orthogonal Procrustes: rotation @ z ~ targets
    return model.rotated(u @ vt, training_latents=z)


def deformation_basis(deformations: np.ndarray, modes: int) -> np.ndarray:
    """(K, V, 3) leading modes of the whole-mesh deformations from neutral, each one std in size."""
    n = len(deformations)
    flat = deformations.reshape(n, -1)
    _, s, vt = np.linalg.svd(flat, full_matrices=False)
    keep = int(min(modes, np.sum(s > 1e-6 * max(s[0], 1e-12))))
    basis = vt[:keep] * (s[:keep] / np.sqrt(n))[:, None]
    return basis.reshape(keep, *deformations.shape[1:]).astype(np.float32)


def demo_camera(vertices: np.ndarray, fov_y_deg: float = 25.0, fill: float = 0.85) -> CameraSpec:
    """A perspective camera in front of the face (+z), far enough that the face fills ``fill`` of it."""
    lo, hi = vertices.min(0), vertices.max(0)
    centre = (lo + hi) / 2.0
    extent = float(max(hi[0] - lo[0], hi[1] - lo[1]))
    distance = extent / fill / (2.0 * np.tan(np.radians(fov_y_deg) / 2.0)) + float(hi[2] - centre[2])
    target = tuple(round(float(c), 2) for c in centre)
    position = (target[0], target[1], round(target[2] + float(distance), 1))
    return CameraSpec(fov_y_deg=fov_y_deg, position=position, target=target, up=(0.0, 1.0, 0.0),
                      near=round(float(distance) / 10.0, 1), far=round(float(distance) * 4.0, 1))


if __name__ == "__main__":
    sys.exit(main())
