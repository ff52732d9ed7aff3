"""The neutral template a performer's head is fitted from: topology, UV layout and landmark map.

The project builds its own template: the built-in demo head's mesh (FaceMesh topology with filled eye
and mouth openings, a UV layout the project computes, a small deformation basis).  Vertex ``i`` is
FaceMesh landmark ``MESH_LANDMARKS[i]``, so every tracked frame gives a correspondence per vertex.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from facerig.capture.facemesh import MESH_LANDMARKS
from facerig.head import Head, demo_head_path, load_head

# A few landmarks with a clear meaning (mesh vertex indices), for registration's landmark term and for
# measuring drift: eye corners, mouth corners, nose tip, chin, brow centres.
SEMANTIC_LANDMARKS = {
    "right_eye_outer": 33, "right_eye_inner": 133, "left_eye_inner": 362, "left_eye_outer": 263,
    "mouth_right": 61, "mouth_left": 291, "upper_lip": 0, "lower_lip": 17,
    "nose_tip": 1, "chin": 152, "right_brow": 105, "left_brow": 334,
}


@dataclass(frozen=True, eq=False)
class Template:
    vertices: np.ndarray  # (V, 3) float64 neutral shape, millimetres
    triangles: np.ndarray  # (T, 3) int32
    uvs: np.ndarray  # (V, 2) float32
    basis: np.ndarray  # (K, V, 3) deformation basis (may be K = 0)
    landmark_index: np.ndarray  # (V,) FaceMesh landmark index of each vertex
    texture_size: tuple[int, int]  # (width, height) of the template's texture

    @classmethod
    def from_head(cls, head: Head) -> Template:
        n = len(head.vertices)
        if n != len(MESH_LANDMARKS):
            raise ValueError(f"{head.root}: a capture template needs the FaceMesh topology "
                             f"({len(MESH_LANDMARKS)} vertices), this head has {n}")
        return cls(
            vertices=head.vertices.astype(np.float64),
            triangles=head.triangles.astype(np.int32),
            uvs=head.uvs.astype(np.float32),
            basis=head.basis.astype(np.float64),
            landmark_index=np.asarray(MESH_LANDMARKS, dtype=np.int64),
            texture_size=(head.spec.texture.width, head.spec.texture.height),
        )

    @classmethod
    def default(cls, path: str | Path | None = None) -> Template:
        return cls.from_head(load_head(path or demo_head_path()))

    def landmarks_to_vertices(self, landmarks: np.ndarray) -> np.ndarray:
        """(478, D) FaceMesh landmarks -> (V, D) per template vertex."""
        return np.asarray(landmarks)[self.landmark_index]

    @property
    def semantic(self) -> np.ndarray:
        return np.array(list(SEMANTIC_LANDMARKS.values()), dtype=np.int64)
