"""The head asset (SPEC §3): a folder with ``head.toml``, a texture PNG and a mesh file.

``head.toml`` names the texture, the mesh (``mesh.safetensors``: vertices, triangles, UVs and an optional
deformation basis), the camera, the animated regions and, optionally, a background ``plate`` at the
head's camera (an image the face is rendered over with ``facerig serve --plate head``).  :func:`load_head` validates all of it and
names the file and field at fault; :func:`save_head` writes the same layout back.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from facerig.config import MAX_MESH_BYTES, check_size, dump_toml, from_table, read_toml, to_table
from facerig.errors import ConfigError

HEAD_FILE = "head.toml"
HEAD_FORMAT_VERSION = 1
_REGION_NAME = re.compile(r"^[a-z][a-z0-9_]*$")
# Region names that would collide with the fixed OSC addresses of SPEC §5 (``head``: /facerig/head/ypr,
# and the head pose's place in the control state).
_RESERVED = {"preset", "clip", "record", "cue", "smoothing", "source", "ping", "pong", "status", "head"}


@dataclass(frozen=True)
class TextureSpec:
    file: str
    width: int
    height: int

    def validate(self) -> None:
        for name in ("width", "height"):
            if not 1 <= getattr(self, name) <= 16384:
                raise ValueError(f"{name}: must be between 1 and 16384")


@dataclass(frozen=True)
class MeshSpec:
    file: str


@dataclass(frozen=True)
class CameraSpec:
    fov_y_deg: float = 30.0
    position: tuple[float, float, float] = (0.0, 0.0, 1.0)
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    near: float = 0.01
    far: float = 100.0

    def validate(self) -> None:
        if not 1.0 <= self.fov_y_deg <= 170.0:
            raise ValueError("fov_y_deg: must be between 1 and 170 degrees")
        if not 0.0 < self.near < self.far:
            raise ValueError("near: must be positive and smaller than far")
        if np.linalg.norm(np.subtract(self.position, self.target)) < 1e-9:
            raise ValueError("position: must differ from target")
        if np.linalg.norm(self.up) < 1e-9:
            raise ValueError("up: must not be zero")


@dataclass(frozen=True)
class RegionSpec:
    name: str
    roi: tuple[int, int, int, int]  # x, y, w, h in texture pixels, origin top-left of the PNG
    plugin: str
    path: str

    def validate(self) -> None:
        if not _REGION_NAME.match(self.name):
            raise ValueError("name: must be lower-case letters, digits and '_', starting with a letter")
        if self.name in _RESERVED:
            raise ValueError(f"name: {self.name!r} is reserved by the OSC address space")
        if self.roi[2] <= 0 or self.roi[3] <= 0:
            raise ValueError("roi: width and height must be positive")


@dataclass(frozen=True)
class HeadSpec:
    """What ``head.toml`` says, checked for types and local consistency."""

    name: str
    texture: TextureSpec
    mesh: MeshSpec
    version: int = HEAD_FORMAT_VERSION
    metres_per_unit: float = 1.0
    camera: CameraSpec = field(default_factory=CameraSpec)
    regions: tuple[RegionSpec, ...] = ()
    plate: str = ""  # optional: the head's own background plate at its camera (``facerig serve --plate head``)

    def validate(self) -> None:
        if self.version != HEAD_FORMAT_VERSION:
            raise ValueError(f"version: this facerig reads head format {HEAD_FORMAT_VERSION}, not {self.version}")
        if not self.metres_per_unit > 0:
            raise ValueError("metres_per_unit: must be positive")
        names = [r.name for r in self.regions]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"regions: region name {sorted(dup)[0]!r} appears twice")


@dataclass(frozen=True, eq=False)
class Head:
    """A loaded, validated head: spec plus arrays.  Arrays are read-only; stages copy what they change."""

    spec: HeadSpec
    root: Path
    texture: np.ndarray  # (H, W, 3) uint8, top row first
    vertices: np.ndarray  # (V, 3) float32, mesh units
    triangles: np.ndarray  # (T, 3) int32
    uvs: np.ndarray  # (V, 2) float32, v up (OpenGL convention)
    basis: np.ndarray  # (K, V, 3) float32 deformation basis, K may be 0
    region_vertices: dict[str, np.ndarray]  # region name -> int64 vertex indices inside its ROI

    @property
    def regions(self) -> tuple[RegionSpec, ...]:
        return self.spec.regions

    def region(self, name: str) -> RegionSpec:
        for r in self.spec.regions:
            if r.name == name:
                return r
        raise KeyError(name)

    def region_path(self, name: str) -> Path:
        return self.root / self.region(name).path

    @property
    def plate_path(self) -> Path | None:
        """The head's own plate (head.toml ``plate``), or None when it has none."""
        return self.root / self.spec.plate if self.spec.plate else None


def vertices_in_roi(uvs: np.ndarray, roi: tuple[int, int, int, int], width: int, height: int) -> np.ndarray:
    """Indices of the vertices whose UV falls inside ``roi`` (texture pixels, origin top-left)."""
    x, y, w, h = roi
    col = uvs[:, 0] * width
    row = (1.0 - uvs[:, 1]) * height
    inside = (col >= x) & (col < x + w) & (row >= y) & (row < y + h)
    return np.flatnonzero(inside).astype(np.int64)


MAX_TEXTURE_SIDE = 16384  # a texture or plate larger than this on a side is refused before it is decoded


def inside(root: Path, rel: str, where: str) -> Path:
    """``root / rel`` for a path a head (or model) folder names: relative, without ``..``, and still inside
    ``root`` once symlinks are resolved; else a ConfigError naming ``where``.  A head folder is data a
    user may have downloaded: it must not make facerig read files elsewhere."""
    from pathlib import PurePath

    pure = PurePath(rel)
    drive = len(rel) > 1 and rel[1] == ":"  # C:... names another drive on Windows
    if not rel or pure.is_absolute() or rel.startswith(("/", "\\")) or drive or ".." in pure.parts:
        raise ConfigError(f"{where}: {rel!r} must be a path inside the folder (relative, no '..')")
    path = root / pure
    try:
        real, base = path.resolve(), root.resolve()
    except (OSError, RuntimeError) as exc:
        raise ConfigError(f"{where}: {rel!r} cannot be resolved ({exc})") from None
    if real != base and base not in real.parents:
        raise ConfigError(f"{where}: {rel!r} leads outside the folder (a symlink to {real})")
    return path


def _read_png(path: Path, where: str) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            w, h = im.size
            if max(w, h) > MAX_TEXTURE_SIDE:
                raise ConfigError(f"{where}: {path} claims {w}x{h} pixels; at most {MAX_TEXTURE_SIDE} a side")
            return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()
    except FileNotFoundError:
        raise ConfigError(f"{where}: file {path} does not exist") from None
    except (UnidentifiedImageError, OSError, Image.DecompressionBombError, ValueError) as exc:
        raise ConfigError(f"{where}: {path} is not a readable image ({type(exc).__name__}: {exc})") from None


def _read_mesh(path: Path, where: str) -> dict[str, np.ndarray]:
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    if not path.is_file():
        raise ConfigError(f"{where}: file {path} does not exist")
    check_size(path, MAX_MESH_BYTES, "head mesh")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise ConfigError(f"{where}: {path} is not a readable safetensors file ({exc})") from None


def load_head(root: str | Path) -> Head:
    """Load and validate a head folder (or a path to its ``head.toml``)."""
    root = Path(root)
    toml_path = root if root.suffix == ".toml" else root / HEAD_FILE
    root = toml_path.parent
    spec = from_table(HeadSpec, read_toml(toml_path), str(toml_path))
    src = str(toml_path)

    texture = _read_png(inside(root, spec.texture.file, f"{src}: texture.file"), f"{src}: texture.file")
    if texture.shape[:2] != (spec.texture.height, spec.texture.width):
        raise ConfigError(
            f"{src}: texture: {spec.texture.file} is {texture.shape[1]}x{texture.shape[0]}, "
            f"head.toml says {spec.texture.width}x{spec.texture.height}"
        )

    mesh_path = inside(root, spec.mesh.file, f"{src}: mesh.file")
    arrays = _read_mesh(mesh_path, f"{src}: mesh.file")
    mwhere = f"{mesh_path}"
    for key in ("vertices", "triangles", "uvs"):
        if key not in arrays:
            raise ConfigError(f"{mwhere}: missing tensor {key!r}")
    vertices = np.asarray(arrays["vertices"], dtype=np.float32)
    triangles = np.asarray(arrays["triangles"])
    uvs = np.asarray(arrays["uvs"], dtype=np.float32)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) < 3:
        raise ConfigError(f"{mwhere}: vertices: expected shape (V, 3), got {vertices.shape}")
    n = len(vertices)
    if not np.all(np.isfinite(vertices)):
        raise ConfigError(f"{mwhere}: vertices: contains NaN or infinity")
    if triangles.ndim != 2 or triangles.shape[1] != 3 or not np.issubdtype(triangles.dtype, np.integer):
        raise ConfigError(f"{mwhere}: triangles: expected integer shape (T, 3), got {triangles.dtype} {triangles.shape}")
    if len(triangles) == 0 or triangles.min() < 0 or triangles.max() >= n:
        raise ConfigError(f"{mwhere}: triangles: indices must lie in 0..{n - 1}")
    if uvs.shape != (n, 2):
        raise ConfigError(f"{mwhere}: uvs: expected shape ({n}, 2), got {uvs.shape}")
    if not np.all(np.isfinite(uvs)) or uvs.min() < 0.0 or uvs.max() > 1.0:
        raise ConfigError(f"{mwhere}: uvs: must lie in [0, 1]")
    basis = np.asarray(arrays.get("basis", np.zeros((0, n, 3), np.float32)), dtype=np.float32)
    if basis.ndim != 3 or basis.shape[1:] != (n, 3):
        raise ConfigError(f"{mwhere}: basis: expected shape (K, {n}, 3), got {basis.shape}")

    region_vertices: dict[str, np.ndarray] = {}
    for i, region in enumerate(spec.regions):
        key = f"regions[{i}]"
        x, y, w, h = region.roi
        if x < 0 or y < 0 or x + w > spec.texture.width or y + h > spec.texture.height:
            raise ConfigError(
                f"{src}: {key}.roi: {list(region.roi)} lies outside the "
                f"{spec.texture.width}x{spec.texture.height} texture"
            )
        idx = vertices_in_roi(uvs, region.roi, spec.texture.width, spec.texture.height)
        if len(idx) == 0:
            raise ConfigError(f"{src}: {key}.roi: no mesh vertex has its UV inside region {region.name!r}")
        if not inside(root, region.path, f"{src}: {key}.path").is_dir():
            raise ConfigError(f"{src}: {key}.path: model folder {root / region.path} does not exist")
        region_vertices[region.name] = idx

    if spec.plate and not inside(root, spec.plate, f"{src}: plate").is_file():
        raise ConfigError(f"{src}: plate: file {root / spec.plate} does not exist")

    for arr in (texture, vertices, triangles, uvs, basis):
        arr.setflags(write=False)
    for idx in region_vertices.values():
        idx.setflags(write=False)
    return Head(spec, root, texture, vertices, triangles.astype(np.int32), uvs, basis, region_vertices)


def save_head(
    root: str | Path,
    spec: HeadSpec,
    texture: np.ndarray,
    vertices: np.ndarray,
    triangles: np.ndarray,
    uvs: np.ndarray,
    basis: np.ndarray | None = None,
) -> Path:
    """Write a head folder: ``head.toml``, the texture PNG and ``mesh.safetensors``.  Returns the folder."""
    from PIL import Image
    from safetensors.numpy import save_file

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    h, w = texture.shape[:2]
    spec = dataclasses.replace(spec, texture=dataclasses.replace(spec.texture, width=int(w), height=int(h)))
    Image.fromarray(np.ascontiguousarray(texture[..., :3], dtype=np.uint8)).save(root / spec.texture.file)
    tensors = {
        "vertices": np.ascontiguousarray(vertices, dtype=np.float32),
        "triangles": np.ascontiguousarray(triangles, dtype=np.int32),
        "uvs": np.ascontiguousarray(uvs, dtype=np.float32),
    }
    if basis is not None and len(basis):
        tensors["basis"] = np.ascontiguousarray(basis, dtype=np.float32)
    save_file(tensors, str(root / spec.mesh.file), metadata={"format": "facerig-mesh", "version": "1"})
    (root / HEAD_FILE).write_text(dump_toml(to_table(spec)))
    return root


def demo_head_path() -> Path:
    """The built-in demo head that ships inside the package."""
    return Path(__file__).parent / "data" / "demo_head"
