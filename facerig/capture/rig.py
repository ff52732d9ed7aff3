"""Camera rig calibration files for synchronised multi-view takes (``facerig prepare --rig FILE``).

The file is TOML with one ``[[cameras]]`` table per camera, in the order of the videos on the command
line (camera ``i`` filmed video ``i``)::

    version = 1                       # optional, the format version (1)

    [[cameras]]
    name = "left"                     # unique, used in reports and figures
    width = 1920                      # image size in pixels
    height = 1080
    fx = 2400.0                       # focal lengths in pixels
    fy = 2400.0
    cx = 960.0                        # principal point in pixels, pixel centres at (j + 0.5, i + 0.5)
    cy = 540.0
    rotation = [[0.819, 0.0, 0.574],  # world -> camera rotation: 3 rows of 3 (this camera sits at
                [0.0, -1.0, 0.0],     # x < 0, 35 degrees to the viewer's left, looking at the origin)
                [0.574, 0.0, -0.819]]
    # rotation = [3.1416, 0.0, 0.0]   # ... or an axis-angle vector in radians, as OpenCV's rvec
    #                                 #     (this one is the frontal camera, diag(1, -1, -1))
    translation = [0.0, 0.0, 500.0]   # world -> camera translation, millimetres (OpenCV's tvec)

The extrinsics map world points into the camera: ``X_cam = R @ X_world + t``, OpenCV's convention (x
right, y down, z forward), world units millimetres — the same convention as
:class:`facerig.capture.camera.PinholeCamera`.  A rotation matrix must be orthonormal with determinant
+1 to within 1e-3 (calibration tools print a few decimals); it is re-orthonormalised on loading.  Lens
distortion is not modelled: undistort the videos first (an unknown key such as ``distortion`` is an
error, never silently ignored).  Errors name the file and the key, e.g.
``rig.toml: cameras[1].fx: expected a number``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from facerig.capture.camera import PinholeCamera, axis_angle, rodrigues
from facerig.config import dump_toml, from_table, read_toml, to_table

RIG_FORMAT_VERSION = 1
_ORTHONORMAL_TOLERANCE = 1e-3


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)


def _rotation_matrix(rotation: tuple[Any, ...]) -> np.ndarray:
    """The 3x3 matrix a ``rotation`` entry means (rows or axis-angle); ValueError when it means none."""
    if len(rotation) == 3 and all(_is_number(v) for v in rotation):
        return rodrigues(np.array(rotation, dtype=np.float64))
    if len(rotation) == 3 and all(
        isinstance(r, (list, tuple)) and len(r) == 3 and all(_is_number(v) for v in r) for r in rotation
    ):
        m = np.array(rotation, dtype=np.float64)
        err = float(np.abs(m @ m.T - np.eye(3)).max())
        if err > _ORTHONORMAL_TOLERANCE:
            raise ValueError(f"rotation: the matrix is not orthonormal (|R R^T - I| = {err:.2g})")
        if np.linalg.det(m) < 0:
            raise ValueError("rotation: the matrix is a reflection (determinant -1), not a rotation")
        u, _, vt = np.linalg.svd(m)
        return u @ vt
    raise ValueError("rotation: expected 3 rows of 3 numbers (a matrix) or 3 numbers (axis-angle, radians)")


@dataclass(frozen=True)
class RigCamera:
    """One ``[[cameras]]`` table."""

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    rotation: tuple[Any, ...]  # 3 rows of 3 (world -> camera matrix) or an axis-angle 3-vector
    translation: tuple[float, float, float]  # world -> camera, millimetres

    def validate(self) -> None:
        if not self.name:
            raise ValueError("name: must not be empty")
        for key in ("width", "height"):
            if not 1 <= getattr(self, key) <= 65536:
                raise ValueError(f"{key}: must be between 1 and 65536 pixels")
        for key in ("fx", "fy"):
            if not getattr(self, key) > 0:
                raise ValueError(f"{key}: must be positive (pixels)")
        _rotation_matrix(self.rotation)

    @property
    def matrix(self) -> np.ndarray:
        """The world -> camera rotation (3, 3), orthonormalised."""
        return _rotation_matrix(self.rotation)

    def to_camera(self) -> PinholeCamera:
        e = np.eye(4)
        e[:3, :3] = self.matrix
        e[:3, 3] = self.translation
        return PinholeCamera(self.width, self.height, self.fx, self.fy, self.cx, self.cy, e)

    @classmethod
    def from_camera(cls, name: str, camera: PinholeCamera, axis_angle_rotation: bool = False) -> RigCamera:
        e = camera.extrinsics
        r = e[:3, :3]
        rotation = (
            tuple(float(v) for v in axis_angle(r))
            if axis_angle_rotation
            else tuple(tuple(float(v) for v in row) for row in r)
        )
        return cls(
            name, int(camera.width), int(camera.height), float(camera.fx), float(camera.fy),
            float(camera.cx), float(camera.cy), rotation, tuple(float(v) for v in e[:3, 3]),
        )


@dataclass(frozen=True)
class RigSpec:
    """What a rig file says: the cameras in video order."""

    cameras: tuple[RigCamera, ...]
    version: int = RIG_FORMAT_VERSION

    def validate(self) -> None:
        if self.version != RIG_FORMAT_VERSION:
            raise ValueError(f"version: this facerig reads rig format {RIG_FORMAT_VERSION}, not {self.version}")
        if not self.cameras:
            raise ValueError("cameras: a rig needs at least one [[cameras]] table")
        names = [c.name for c in self.cameras]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"cameras: camera name {dup[0]!r} appears twice")

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def to_cameras(self) -> list[PinholeCamera]:
        return [c.to_camera() for c in self.cameras]


def read_rig(path: str | Path) -> RigSpec:
    """Parse and validate a rig file; errors are :class:`facerig.errors.ConfigError` naming file and key."""
    path = Path(path)
    return from_table(RigSpec, read_toml(path), str(path))


def load_rig(path: str | Path) -> list[PinholeCamera]:
    """The rig file's cameras, in file order (= video order)."""
    return read_rig(path).to_cameras()


def save_rig(
    path: str | Path,
    cameras: list[PinholeCamera],
    names: list[str] | None = None,
    axis_angle_rotation: bool = False,
) -> Path:
    """Write ``cameras`` as a rig file (rotation as 3x3 rows unless ``axis_angle_rotation``).  Returns the path."""
    path = Path(path)
    names = list(names) if names is not None else [f"cam{i}" for i in range(len(cameras))]
    if len(names) != len(cameras):
        raise ValueError(f"{len(names)} names for {len(cameras)} cameras")
    spec = RigSpec(tuple(RigCamera.from_camera(n, c, axis_angle_rotation) for n, c in zip(names, cameras, strict=True)))
    spec.validate()
    table = to_table(spec)
    table = {"version": table.pop("version"), **table}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("# facerig camera rig: world -> camera extrinsics (OpenCV convention), millimetres\n"
                    + dump_toml(table))
    return path
