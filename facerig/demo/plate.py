"""The demo head's plate: the portrait it was built from, seen through the head's camera.

The demo head's mesh is the portrait's FaceMesh landmarks lifted to millimetres (``facerig.demo.build``),
so every vertex has a place in the photo.  The head's camera is a perspective one, the photo is taken as
orthographic: the map from photo pixels to camera pixels is fitted (least squares, affine) on the
vertices near the mesh's outer border, where the face is blended into the plate, and the photo is
resampled through it (the same cubic sampler the texture was unwrapped with).  The plate is 16:9 at the
camera's vertical field of view, so a square output crops its sides and a 16:9 one shows all of it.

Rebuild with ``python -m facerig.demo.plate [--head DIR] [--out FILE]`` (FaceMesh, a few seconds); the
full demo-head build (``python -m facerig.demo.build``) writes it too.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from facerig.geom.projection import look_at, perspective, to_pixels
from facerig.geom.raster import image_sampler
from facerig.head import CameraSpec
from facerig.render.plate import border_distance, feather_width

PLATE_FILE = "plate.png"
PLATE_HEIGHT = 512
PLATE_ASPECT = 16 / 9


def photo_to_camera(photo_xy: np.ndarray, vertices: np.ndarray, triangles: np.ndarray, camera: CameraSpec,
                    width: int, height: int) -> np.ndarray:
    """(2, 3) affine map from photo pixels to the camera's pixels (``width`` x ``height``), fitted on the
    vertices within two feather widths of the mesh's outer border (where the plate shows through)."""
    view = look_at(np.array(camera.position, float), np.array(camera.target, float), np.array(camera.up, float))
    proj = perspective(camera.fov_y_deg, width / height, camera.near, camera.far)
    cam_xy = to_pixels(vertices, view, proj, width, height)
    band = border_distance(vertices, triangles, np.subtract(camera.target, camera.position)) <= \
        2.0 * feather_width(vertices)
    if band.sum() < 3:
        band[:] = True
    src = np.concatenate([photo_xy[band], np.ones((int(band.sum()), 1))], axis=1)
    solution, *_ = np.linalg.lstsq(src, cam_xy[band], rcond=None)
    return solution.T


def render_plate(photo: np.ndarray, photo_xy: np.ndarray, vertices: np.ndarray, triangles: np.ndarray,
                 camera: CameraSpec, height: int = PLATE_HEIGHT, aspect: float = PLATE_ASPECT) -> np.ndarray:
    """The photo ((H, W, 3) float in [0, 1]) as the head's camera sees it -> (height, width, 3) uint8."""
    width = int(round(height * aspect))
    affine = photo_to_camera(photo_xy, vertices, triangles, camera, width, height)
    inverse = np.linalg.inv(np.vstack([affine, [0.0, 0.0, 1.0]]))[:2]
    jj, ii = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    cam = np.stack([jj.ravel(), ii.ravel(), np.ones(jj.size)], axis=1)
    rgb = image_sampler(photo)(cam @ inverse.T)
    return np.clip(np.round(rgb.reshape(height, width, 3) * 255.0), 0, 255).astype(np.uint8)


def write_plate(path: Path, image: np.ndarray) -> Path:
    from PIL import Image

    Image.fromarray(image).save(path, optimize=True)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m facerig.demo.plate [--head DIR] [--out FILE]``: the demo head's plate from its portrait."""
    from facerig.demo.build import detect_face
    from facerig.head import demo_head_path, load_head

    parser = argparse.ArgumentParser(prog="python -m facerig.demo.plate", description=__doc__.split("\n\n")[0])
    parser.add_argument("--head", type=Path, default=None, help="the demo head folder (default: the built-in one)")
    parser.add_argument("--out", type=Path, default=None, help=f"the plate (default: HEAD/{PLATE_FILE})")
    parser.add_argument("--height", type=int, default=PLATE_HEIGHT, help="plate height in pixels (default 512)")
    args = parser.parse_args(argv)
    head = load_head(args.head or demo_head_path())
    try:
        face = detect_face()
    except (ImportError, RuntimeError) as exc:
        print(f"facerig.demo.plate: {exc}", file=sys.stderr)
        return 1
    if len(face.points) != len(head.vertices):
        print(f"facerig.demo.plate: {head.root} is not the demo head ({len(head.vertices)} vertices, the portrait's "
              f"mesh has {len(face.points)})", file=sys.stderr)
        return 1
    image = render_plate(face.photo, face.xy, head.vertices, head.triangles, head.spec.camera, args.height)
    out = write_plate(args.out or head.root / PLATE_FILE, image)
    print(f"wrote {out} ({image.shape[1]}x{image.shape[0]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
