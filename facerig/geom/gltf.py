"""glTF 2.0 binary (.glb) of one animated, textured mesh, and the morph targets that animate it.

glTF animates geometry with morph targets: ``base + sum_k w_k(t) * target_k``.  A sequence of meshes
(one per frame, same topology) becomes that form through :func:`fit_morph_targets`: a truncated SVD of
the per-frame vertex offsets, the fewest components that reproduce every frame within a tolerance
(Eckart-Young: no K-term linear model does better in the least-squares sense).  The weights are then
mapped to 0..1 (the range Blender's shape-key sliders and Unity's blend shapes expect), moving the
constant part into the base mesh.

The writer knows meshes, textures, cameras and times, nothing of faces or regions.  What is written:
one mesh primitive (POSITION, NORMAL, TEXCOORD_0, indices, morph targets with POSITION and NORMAL
deltas), one unlit material (``KHR_materials_unlit``, optional: the texture is a photograph with its
lighting baked in) with a PNG base colour texture embedded in the binary chunk, an optional perspective
camera, and one animation of the mesh node's ``weights`` (LINEAR between the given times).
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

GLB_MAGIC = 0x46546C67  # b"glTF"
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942
FLOAT, UINT16, UINT32 = 5126, 5123, 5125
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963


@dataclass
class MorphFit:
    """``frames[i] ~= base + weights[i] @ targets`` (per vertex and axis)."""

    base: np.ndarray  # (V, 3) float32: the mesh at all weights 0
    targets: np.ndarray  # (K, V, 3) float32
    weights: np.ndarray  # (N, K) float32 in [0, 1]
    max_error: float  # largest vertex distance between a frame and its reconstruction (input units)
    rms_error: float  # root mean square of those distances over every vertex of every frame

    @property
    def count(self) -> int:
        return int(self.targets.shape[0])

    def reconstruct(self) -> np.ndarray:
        """(N, V, 3) float32 frames as a glTF viewer computes them from the stored float32 arrays."""
        n, k = self.weights.shape
        flat = self.targets.reshape(k, self.base.size)
        return (self.base.reshape(1, -1) + self.weights @ flat).reshape(n, *self.base.shape).astype(np.float32)


def _errors(frames: np.ndarray, fit: MorphFit) -> tuple[float, float]:
    d = np.linalg.norm(fit.reconstruct().astype(np.float64) - frames, axis=2)
    return float(d.max()), float(np.sqrt(np.mean(d**2)))


def fit_morph_targets(frames: np.ndarray, rest: np.ndarray, tolerance: float, max_targets: int = 32) -> MorphFit:
    """The fewest morph targets (at most ``max_targets``) that reproduce every frame within ``tolerance``.

    ``frames`` is (N, V, 3), ``rest`` (V, 3), ``tolerance`` a vertex distance in their units.  When
    ``max_targets`` components are not enough the fit keeps them and reports the larger error.
    """
    frames = np.asarray(frames, dtype=np.float64)
    rest = np.asarray(rest, dtype=np.float64)
    n, v, _ = frames.shape
    offsets = (frames - rest[None]).reshape(n, -1)
    u, s, vt = np.linalg.svd(offsets, full_matrices=False)
    limit = min(max_targets, int(np.sum(s > s[0] * 1e-9)) if s.size and s[0] > 0 else 0)
    residual = offsets.copy()
    k = 0
    while k < limit:
        err = np.sqrt((residual.reshape(n, v, 3) ** 2).sum(axis=2)).max()
        if err <= tolerance:
            break
        residual -= np.outer(u[:, k] * s[k], vt[k])
        k += 1
    w = u[:, :k] * s[:k]  # (N, K)
    basis = vt[:k]  # (K, 3V)
    lo, hi = (w.min(axis=0), w.max(axis=0)) if n else (np.zeros(k), np.zeros(k))
    span = hi - lo
    base = rest.reshape(-1) + lo @ basis
    keep = span > 1e-12 * max(1.0, float(np.abs(w).max(initial=0.0)))  # a constant component is all base
    weights = (w[:, keep] - lo[keep]) / span[keep]
    targets = basis[keep] * span[keep, None]
    fit = MorphFit(base.reshape(v, 3).astype(np.float32), targets.reshape(-1, v, 3).astype(np.float32),
                   np.clip(weights, 0.0, 1.0).astype(np.float32), 0.0, 0.0)
    fit.max_error, fit.rms_error = _errors(frames, fit)
    return fit


@dataclass
class GlbCamera:
    """A perspective camera at ``position`` looking at ``target`` (glTF cameras look down their -Z)."""

    yfov_rad: float
    aspect: float
    znear: float
    zfar: float
    position: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)

    def rotation(self) -> list[float]:
        """The node's rotation quaternion [x, y, z, w]: camera-to-world axes right, up, back."""
        eye, tgt, up = (np.asarray(a, dtype=np.float64) for a in (self.position, self.target, self.up))
        f = (tgt - eye) / np.linalg.norm(tgt - eye)
        r = np.cross(f, up)
        r /= np.linalg.norm(r)
        u = np.cross(r, f)
        return _quaternion(np.stack([r, u, -f], axis=1))


def _quaternion(m: np.ndarray) -> list[float]:
    """Unit quaternion [x, y, z, w] of a 3x3 rotation matrix (Shepperd's method, stable for any angle)."""
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    norm = math.sqrt(sum(x * x for x in q))
    return [float(x / norm) for x in q]


@dataclass
class GlbMesh:
    """What :func:`write_glb` writes.  Positions in metres (glTF's unit), UVs with glTF's origin top-left."""

    positions: np.ndarray  # (V, 3) base mesh
    normals: np.ndarray  # (V, 3) unit normals of the base mesh
    uvs: np.ndarray  # (V, 2), v down (glTF), i.e. 1 - v of an OpenGL-style UV
    triangles: np.ndarray  # (T, 3)
    texture_png: bytes
    targets: np.ndarray | None = None  # (K, V, 3) position deltas
    target_normals: np.ndarray | None = None  # (K, V, 3) normal deltas
    target_names: list[str] = field(default_factory=list)
    times: np.ndarray | None = None  # (N,) seconds, strictly increasing
    weights: np.ndarray | None = None  # (N, K)
    initial_weights: np.ndarray | None = None  # (K,) the pose a viewer shows without the animation
    camera: GlbCamera | None = None
    name: str = "head"
    extras: dict[str, Any] = field(default_factory=dict)


class _Buffer:
    """The BIN chunk: buffer views appended at 4-byte boundaries, accessors over them."""

    def __init__(self, gltf: dict[str, Any]) -> None:
        self.gltf = gltf
        self.data = bytearray()

    def view(self, data: bytes, target: int | None = None) -> int:
        self.data += b"\0" * (-len(self.data) % 4)
        view: dict[str, Any] = {"buffer": 0, "byteOffset": len(self.data), "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        self.data += data
        self.gltf["bufferViews"].append(view)
        return len(self.gltf["bufferViews"]) - 1

    def accessor(self, array: np.ndarray, kind: str, target: int | None = None, bounds: bool = False) -> int:
        """An accessor over a fresh view of ``array`` (float32, or uint16/uint32 indices)."""
        comp = {np.dtype(np.float32): FLOAT, np.dtype(np.uint16): UINT16, np.dtype(np.uint32): UINT32}[array.dtype]
        width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3}[kind]
        flat = np.ascontiguousarray(array).reshape(-1, width)
        acc: dict[str, Any] = {"bufferView": self.view(flat.tobytes(), target), "componentType": comp,
                               "count": int(flat.shape[0]), "type": kind}
        if bounds:  # exactly the stored values' extremes (the validator compares them)
            acc["min"] = [float(x) for x in flat.min(axis=0)]
            acc["max"] = [float(x) for x in flat.max(axis=0)]
        self.gltf["accessors"].append(acc)
        return len(self.gltf["accessors"]) - 1


def build_glb(mesh: GlbMesh, generator: str = "facerig") -> bytes:
    """The .glb file's bytes."""
    f32 = np.float32
    gltf: dict[str, Any] = {"asset": {"version": "2.0", "generator": generator}, "bufferViews": [],
                            "accessors": [], "scene": 0}
    if mesh.extras:
        gltf["asset"]["extras"] = mesh.extras
    buf = _Buffer(gltf)
    n_vertices = len(mesh.positions)
    index_type = np.uint16 if n_vertices < 65535 else np.uint32
    attributes = {
        "POSITION": buf.accessor(np.asarray(mesh.positions, f32), "VEC3", ARRAY_BUFFER, bounds=True),
        "NORMAL": buf.accessor(np.asarray(mesh.normals, f32), "VEC3", ARRAY_BUFFER),
        "TEXCOORD_0": buf.accessor(np.asarray(mesh.uvs, f32), "VEC2", ARRAY_BUFFER),
    }
    indices = buf.accessor(np.asarray(mesh.triangles).astype(index_type).reshape(-1), "SCALAR",
                           ELEMENT_ARRAY_BUFFER)
    primitive: dict[str, Any] = {"attributes": attributes, "indices": indices, "material": 0, "mode": 4}
    gltf_mesh: dict[str, Any] = {"name": mesh.name, "primitives": [primitive]}
    k = 0 if mesh.targets is None else len(mesh.targets)
    if k:
        targets = []
        for i in range(k):
            t = {"POSITION": buf.accessor(np.asarray(mesh.targets[i], f32), "VEC3", ARRAY_BUFFER, bounds=True)}
            if mesh.target_normals is not None:
                t["NORMAL"] = buf.accessor(np.asarray(mesh.target_normals[i], f32), "VEC3", ARRAY_BUFFER)
            targets.append(t)
        primitive["targets"] = targets
        initial = np.zeros(k) if mesh.initial_weights is None else mesh.initial_weights
        gltf_mesh["weights"] = [float(x) for x in np.asarray(initial, f32)]
        names = mesh.target_names or [f"morph_{i:02d}" for i in range(k)]
        gltf_mesh["extras"] = {"targetNames": names}  # the convention three.js and Blender read
    image_view = buf.view(mesh.texture_png)
    gltf["meshes"] = [gltf_mesh]
    gltf["images"] = [{"bufferView": image_view, "mimeType": "image/png", "name": "texture"}]
    gltf["samplers"] = [{"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071}]
    gltf["textures"] = [{"sampler": 0, "source": 0}]
    gltf["materials"] = [{
        "name": "face", "doubleSided": True,  # the face mask has no back
        "pbrMetallicRoughness": {"baseColorTexture": {"index": 0}, "metallicFactor": 0.0, "roughnessFactor": 1.0},
        "extensions": {"KHR_materials_unlit": {}},
    }]
    gltf["extensionsUsed"] = ["KHR_materials_unlit"]
    nodes: list[dict[str, Any]] = [{"name": mesh.name, "mesh": 0}]
    if mesh.camera is not None:
        c = mesh.camera
        gltf["cameras"] = [{"type": "perspective", "perspective": {
            "yfov": float(c.yfov_rad), "aspectRatio": float(c.aspect), "znear": float(c.znear), "zfar": float(c.zfar)}}]
        nodes.append({"name": "camera", "camera": 0, "translation": [float(x) for x in c.position],
                      "rotation": c.rotation()})
    gltf["nodes"] = nodes
    gltf["scenes"] = [{"nodes": list(range(len(nodes)))}]
    if k and mesh.times is not None and mesh.weights is not None and len(mesh.times):
        times = np.asarray(mesh.times, f32)
        if np.any(np.diff(times) <= 0):
            raise ValueError("animation times must increase strictly (as float32)")
        weights = np.asarray(mesh.weights, f32)
        if weights.shape != (len(times), k):
            raise ValueError(f"weights: expected shape ({len(times)}, {k}), got {weights.shape}")
        t_acc = buf.accessor(times, "SCALAR", bounds=True)
        w_acc = buf.accessor(weights.reshape(-1), "SCALAR")
        gltf["animations"] = [{"name": "track", "samplers": [{"input": t_acc, "output": w_acc,
                                                               "interpolation": "LINEAR"}],
                               "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}]}]
    buf.data += b"\0" * (-len(buf.data) % 4)
    gltf["buffers"] = [{"byteLength": len(buf.data)}]
    text = json.dumps(gltf, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    total = 12 + 8 + len(text) + 8 + len(buf.data)
    return b"".join([struct.pack("<III", GLB_MAGIC, 2, total), struct.pack("<II", len(text), CHUNK_JSON), text,
                     struct.pack("<II", len(buf.data), CHUNK_BIN), bytes(buf.data)])


def write_glb(path: str | Path, mesh: GlbMesh, generator: str = "facerig") -> int:
    """Write the .glb (through a temporary file and a rename: never half a file); returns its size."""
    import os

    path = Path(path)
    data = build_glb(mesh, generator)
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return len(data)
