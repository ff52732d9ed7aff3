"""Shared fixtures: a small synthetic head the project makes itself, with known ground truth.

The head is a curved grid with a procedural texture and two regions ("eyes", "mouth") whose PCA models
are fitted on synthetic variations (a dark bar that grows, and vertices that move), so a latent change
has a known, local effect.  Real data from ../shared is used only by tests marked ``shared``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from helpers import free_port


def make_synthetic_head(root: Path, tex: int = 128, grid: int = 24) -> Path:
    """Write a synthetic head folder; returns it.  Regions: eyes (upper band), mouth (lower box)."""
    from facerig.head import (
        CameraSpec,
        HeadSpec,
        MeshSpec,
        RegionSpec,
        TextureSpec,
        save_head,
        vertices_in_roi,
    )
    from facerig_plugins.pca import PCARegionModel

    u, v = np.meshgrid(np.linspace(0, 1, grid), np.linspace(0, 1, grid))
    uvs = np.stack([u.ravel(), v.ravel()], 1).astype(np.float32)
    x = (uvs[:, 0] - 0.5) * 100.0
    y = (uvs[:, 1] - 0.5) * 100.0
    z = 20.0 * np.cos(uvs[:, 0] * np.pi - np.pi / 2)  # a gentle cylinder, like a face's front
    vertices = np.stack([x, y, z], 1).astype(np.float32)
    tris = []
    for r in range(grid - 1):
        for c in range(grid - 1):
            a = r * grid + c
            tris += [(a, a + 1, a + grid), (a + 1, a + grid + 1, a + grid)]
    triangles = np.array(tris, np.int32)
    yy, xx = np.mgrid[0:tex, 0:tex] / tex
    texture = np.stack([0.8 - 0.2 * yy, 0.6 + 0.1 * np.sin(12 * xx), 0.5 + 0.1 * np.cos(9 * yy)], -1)
    texture = (np.clip(texture, 0, 1) * 255).astype(np.uint8)
    s = tex / 128
    rois = {"eyes": (int(24 * s), int(30 * s), int(80 * s), int(22 * s)),
            "mouth": (int(40 * s), int(76 * s), int(48 * s), int(34 * s))}
    regions = []
    for name, roi in rois.items():
        rx, ry, rw, rh = roi
        idx = vertices_in_roi(uvs, roi, tex, tex)
        base_patch = texture[ry : ry + rh, rx : rx + rw].astype(np.float32) / 255
        patches, verts = [], []
        for a in np.linspace(0, 1, 5):
            for b in np.linspace(-1, 1, 5):
                p = base_patch.copy()
                bar = int(round(a * (rh - 4))) + 2
                c0 = int((0.5 + 0.3 * b) * rw)
                p[(rh - bar) // 2 : (rh + bar) // 2, max(0, c0 - rw // 3) : c0 + rw // 3] = 0.1
                patches.append(p)
                vv = vertices[idx].copy()
                vv[:, 1] -= 4.0 * a
                vv[:, 0] += 2.0 * b
                verts.append(vv)
        model = PCARegionModel.fit(np.stack(patches), np.stack(verts), latent_dim=2)
        model.save(root / "regions" / name)
        regions.append(RegionSpec(name=name, roi=roi, plugin="pca", path=f"regions/{name}"))
    spec = HeadSpec(
        name="synthetic",
        texture=TextureSpec(file="texture.png", width=tex, height=tex),
        mesh=MeshSpec(file="mesh.safetensors"),
        metres_per_unit=0.001,
        camera=CameraSpec(fov_y_deg=30.0, position=(0.0, 0.0, 240.0), target=(0.0, 0.0, 0.0),
                          up=(0.0, 1.0, 0.0), near=10.0, far=1000.0),
        regions=tuple(regions),
    )
    save_head(root, spec, texture, vertices, triangles, uvs)
    return root


@pytest.fixture(scope="session", autouse=True)
def _private_grid_cache(tmp_path_factory):
    """Latent grids that tests build go to a temporary folder, never the user's ~/.cache/facerig.

    Set in the environment so that subprocesses (``facerig serve`` in the CLI tests) inherit it.
    """
    import os

    old = os.environ.get("FACERIG_CACHE")
    os.environ["FACERIG_CACHE"] = str(tmp_path_factory.mktemp("facerig-cache"))
    yield
    if old is None:
        os.environ.pop("FACERIG_CACHE", None)
    else:
        os.environ["FACERIG_CACHE"] = old


@pytest.fixture(name="free_port")
def free_port_fixture():
    """The :func:`free_port` function (importlib import mode: tests cannot import conftest)."""
    return free_port


@pytest.fixture(scope="session")
def synthetic_head(tmp_path_factory) -> Path:
    return make_synthetic_head(tmp_path_factory.mktemp("head") / "synthetic")


@pytest.fixture(scope="session")
def gl_context():
    from facerig.errors import GLUnavailableError
    from facerig.render.gl import create_context

    try:
        ctx = create_context()
    except GLUnavailableError as exc:
        pytest.fail(f"headless GL is required for these tests: {exc}")
    yield ctx
    ctx.release()
