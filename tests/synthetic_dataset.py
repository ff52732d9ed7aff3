"""A tiny region dataset as ``facerig prepare`` writes it, for the training and plugin-contract tests.

One region, ``mouth``: a dark bar that opens (its height is the one factor ``a``) in a 16 x 24 patch of a
64 x 64 texture, and the region's vertices moving down with it, plus a little noise; 16 train frames and
4 val frames in one clip.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

TEX = 64
ROI = (8, 30, 24, 16)  # x, y, w, h: patches are 16 x 24
N_TRAIN, N_VAL = 16, 4


def make_dataset(root: Path, tex: int = TEX, seed: int = 0, shift: float = 0.0, n_val: int = N_VAL) -> Path:
    """A tiny dataset as facerig prepare writes it: head/, manifest.json, regions/mouth/c0.safetensors."""
    from facerig.capture.dataset import ClipEntry, FrameEntry, Manifest, RegionEntry, save_arrays
    from facerig.head import HeadSpec, MeshSpec, TextureSpec, save_head, vertices_in_roi

    grid = 12
    u, v = np.meshgrid(np.linspace(0, 1, grid), np.linspace(0, 1, grid))
    uvs = np.stack([u.ravel(), v.ravel()], 1).astype(np.float32)
    verts = np.stack([(uvs[:, 0] - 0.5) * 100, (uvs[:, 1] - 0.5) * 100, 10 * np.cos(uvs[:, 0] * np.pi)], 1)
    verts = (verts + shift).astype(np.float32)
    tris = np.array([(r * grid + c, r * grid + c + 1, (r + 1) * grid + c)
                     for r in range(grid - 1) for c in range(grid - 1)], np.int32)
    texture = np.full((tex, tex, 3), 150, np.uint8)
    save_head(root / "head", HeadSpec(name="tiny", texture=TextureSpec("texture.png", tex, tex),
                                      mesh=MeshSpec("mesh.safetensors"), metres_per_unit=0.001),
              texture, verts, tris, uvs)
    idx = vertices_in_roi(uvs, ROI, tex, tex)
    rng = np.random.default_rng(seed)
    n = N_TRAIN + n_val
    a = np.linspace(0, 1, n)
    rng.shuffle(a)
    x, y, w, h = ROI
    patches = np.full((n, h, w, 3), 180, np.uint8)
    for i in range(n):
        rows = 2 + int(a[i] * (h - 4))
        patches[i, (h - rows) // 2 : (h + rows) // 2, 4:-4] = 30
    patches = np.clip(patches + rng.integers(-12, 13, patches.shape), 0, 255).astype(np.uint8)
    region_verts = verts[idx][None] + a[:, None, None] * np.float32([0, -3, 0])
    region_verts = region_verts + rng.normal(scale=0.05, size=region_verts.shape)
    save_arrays(root / "regions" / "mouth" / "c0.safetensors", {
        "patches": patches, "vertices": region_verts.astype(np.float32), "frame": np.arange(n, dtype=np.int32)})
    Manifest(texture_size=tex, regions=[RegionEntry("mouth", list(ROI), idx.tolist())],
             clips=[ClipEntry("c0", "c0.mp4", 25.0, 64, 64, n)],
             frames=[FrameEntry("c0", i, i / 25, True, "train" if i < N_TRAIN else "val") for i in range(n)],
             ).save(root)
    return root
