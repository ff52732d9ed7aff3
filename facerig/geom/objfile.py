"""Wavefront OBJ with UVs and an optional MTL material, for mesh sequences other tools import.

One UV per vertex, so a face line uses the same index for the position and the UV.  OBJ's ``vt`` has its
origin at the bottom-left, as facerig's UVs do (v up), so they are written as they are.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def obj_text(vertices: np.ndarray, triangles: np.ndarray, uvs: np.ndarray, mtllib: str | None = None,
             material: str = "face") -> str:
    """The OBJ file's text; with ``mtllib`` it names that MTL file and uses ``material`` from it."""
    lines = ["# facerig mesh"]
    if mtllib:
        lines.append(f"mtllib {mtllib}")
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in np.asarray(vertices, dtype=np.float64)]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in np.asarray(uvs, dtype=np.float64)]
    if mtllib:
        lines.append(f"usemtl {material}")
    lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in np.asarray(triangles, dtype=np.int64) + 1]
    return "\n".join(lines) + "\n"


def write_obj(path: str | Path, vertices: np.ndarray, triangles: np.ndarray, uvs: np.ndarray,
              mtllib: str | None = None, material: str = "face") -> None:
    Path(path).write_text(obj_text(vertices, triangles, uvs, mtllib, material))


def write_mtl(path: str | Path, texture_file: str, material: str = "face") -> None:
    """A material that shows ``texture_file`` as it is: a photograph has its lighting baked in, so no
    specular term (``illum 1``, ``Ks 0``)."""
    Path(path).write_text(
        f"# facerig material\nnewmtl {material}\nKa 1.000 1.000 1.000\nKd 1.000 1.000 1.000\n"
        f"Ks 0.000 0.000 0.000\nd 1.0\nillum 1\nmap_Kd {texture_file}\n")
