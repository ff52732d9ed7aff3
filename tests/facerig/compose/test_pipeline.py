"""The frame pipeline: grids swap in for exact decodes (within their interpolation error), are cached on
disk, and depth 2 keeps order."""

import dataclasses
import logging
import threading

import numpy as np
import pytest

from facerig.compose.pipeline import DecodeOptions
from facerig.control.state import ControlEvent, SmoothingConfig
from facerig.head import load_head
from facerig.registry import Registry
from facerig.runtime.config import EndpointsConfig, ServeConfig
from facerig.runtime.server import Server
from helpers import list_sink
from waiting import returns, wait_for

pytestmark = pytest.mark.gl

OFF = EndpointsConfig(osc="none", zmq_in="none", zmq_pull="none", zmq_out="none", web="none", vmc="none")


def _server(head_dir, tmp_path, **kw):
    cfg = ServeConfig(endpoints=OFF, width=96, height=96, smoothing=SmoothingConfig(time_constant=0),
                      decode=DecodeOptions(cache_dir=str(tmp_path), grid_cells=kw.pop("cells", 17),
                                           cache=kw.pop("cache", "grid")), **kw)
    return Server(cfg, load_head(head_dir), Registry())


def _frame_at(server, z):
    server.control.apply(ControlEvent("t", (("mouth", 0, z[0]), ("mouth", 1, z[1]))))
    return server.render_once()


def _nonlinear_head(synthetic_head, root):
    """The synthetic head with its mouth decoded by a GPLVM fitted on a soft dark disc that moves with one
    factor and grows with the other: a decode that is not bilinear in z, so a latent grid cannot be exact
    between its points (a PCA decode is affine, which bilinear interpolation reproduces exactly)."""
    import shutil

    from facerig_plugins.gplvm import GPLVMRegionModel

    shutil.copytree(synthetic_head, root)
    head = load_head(root)
    x, y, w, h = head.region("mouth").roi
    base = head.texture[y : y + h, x : x + w].astype(np.float32) / 255
    rows, cols = np.mgrid[0:h, 0:w]
    idx = head.region_vertices["mouth"]
    patches, verts = [], []
    for a in np.linspace(-1, 1, 6):
        for b in np.linspace(-1, 1, 6):
            d = np.hypot(cols - w * (0.5 + 0.3 * a), rows - h * 0.5)
            disc = 1 / (1 + np.exp((d - h * (0.25 + 0.1 * b)) / 1.5))
            patches.append(base * (1 - 0.8 * disc[..., None]))
            v = head.vertices[idx].copy()
            v[:, 1] -= 4.0 * np.sin(2 * a)
            v[:, 0] += 2.0 * b
            verts.append(v)
    model = GPLVMRegionModel.fit(np.stack(patches).astype(np.float32), np.stack(verts), latent_dim=2)
    shutil.rmtree(root / "regions" / "mouth")
    model.save(root / "regions" / "mouth")
    toml = (root / "head.toml").read_text()
    (root / "head.toml").write_text(toml.replace('plugin = "pca"\npath = "regions/mouth"',
                                                 'plugin = "gplvm"\npath = "regions/mouth"'))
    assert load_head(root).region("mouth").plugin == "gplvm"
    return root


def _frames(head_dir, tmp_path, points, **kw):
    """Frames at each latent of ``points`` (mouth) from one server, then closed: one GL context at a
    time, since servers alive side by side in one thread share whichever context is current."""
    server = _server(head_dir, tmp_path, **kw)
    server.start(wait_for_grids=True)
    try:
        pixels = [_frame_at(server, z).pixels.astype(float) for z in points]
        server.run(frames=1)
        return pixels, server.status()["decode"]
    finally:
        server.close()


def test_grid_renders_what_the_exact_decode_renders_within_its_interpolation_error(synthetic_head, tmp_path):
    head = _nonlinear_head(synthetic_head, tmp_path / "head")
    node, mid = (1.0, -1.0), (1.375, -0.625)  # mid: inside a cell of both grids, away from their points
    (exact_node, exact_mid), kinds = _frames(head, tmp_path, (node, mid), cache="none")
    assert kinds == {"eyes": "exact", "mouth": "exact"}
    (coarse_node, coarse_mid), kinds = _frames(head, tmp_path, (node, mid), cells=9)  # points at every integer
    assert kinds == {"eyes": "grid", "mouth": "grid"}
    (fine_mid,), _ = _frames(head, tmp_path, (mid,), cells=33)  # and at every quarter

    def err(a, b):
        return float(np.abs(a - b).mean())

    assert err(coarse_node, exact_node) < 0.05  # on a grid point: exact up to uint8 storage
    assert err(coarse_mid, exact_mid) > 0.05  # the decode is not bilinear: the grid is not exact between points
    assert err(coarse_mid, exact_mid) < 0.8 * err(exact_node, exact_mid)  # better than the nearest grid point
    assert err(fine_mid, exact_mid) < err(coarse_mid, exact_mid) / 4  # error falls with the spacing squared


def test_grid_is_read_back_from_the_disk_cache(synthetic_head, tmp_path):
    first = _server(synthetic_head, tmp_path, cells=5)
    first.start(wait_for_grids=True)
    first.close()
    assert {i["from_cache"] for i in first.grid_info.values()} == {False}
    assert len(list((tmp_path / "grids").glob("*.safetensors"))) == 2
    again = _server(synthetic_head, tmp_path, cells=5)
    again.start(wait_for_grids=True)
    again.close()
    assert {i["from_cache"] for i in again.grid_info.values()} == {True}
    other = _server(synthetic_head, tmp_path, cells=6)  # another setting: a new grid, not a stale one
    other.start(wait_for_grids=True)
    other.close()
    assert {i["from_cache"] for i in other.grid_info.values()} == {False}


@pytest.mark.parametrize("depth", [1, 2])
def test_run_renders_every_frame_in_order_at_either_depth(synthetic_head, tmp_path, depth):
    from facerig.sinks.base import Topology

    server = _server(synthetic_head, tmp_path, pipeline_depth=depth, fps=500.0)
    server.start(wait_for_grids=True)
    head = load_head(synthetic_head)
    sink = list_sink(Topology(head.triangles, head.uvs), queue_size=64)
    server.sinks.append(sink)
    try:
        for k in range(3):
            server.control.apply(ControlEvent("t", (("eyes", 0, float(k)),)))
        assert server.run(frames=12) == 12
        assert wait_for(lambda: sink.sent >= 12)  # the sink's own thread sends the last ones
    finally:
        server.close()
    seqs = [f.seq for f in sink.frames]
    assert seqs == sorted(seqs) and len(seqs) == 12
    st = server.status()
    assert st["frames"] == 12 and st["pipeline_depth"] == depth
    assert set(st["stages_ms_p50"]) >= {"decode_ms", "render_ms", "readback_ms"}


def test_bad_decode_and_pipeline_settings_name_the_key(tmp_path):
    from facerig.errors import ConfigError
    from facerig.runtime.config import load_serve_config

    for text, key in (("pipeline_depth = 3", "pipeline_depth"), ('[decode]\ncache = "lru"', "decode.cache"),
                      ('[blend]\ntexture = "smear"', "blend.texture"), ("[render]\ngl_threads = -1", "gl_threads")):
        f = tmp_path / "serve.toml"
        f.write_text(text + "\n")
        with pytest.raises(ConfigError, match=key.split(".")[-1]):
            load_serve_config(f)
    assert dataclasses.asdict(DecodeOptions())["cache"] == "grid"


def test_closing_during_a_grid_build_cancels_it(synthetic_head, tmp_path, caplog):
    """close() during a first-run grid build cancels the build (polled after every small batch) instead of
    waiting for it: the build thread has ended when close() returns (close waits 30 s at most, the build
    would take minutes), nothing half-built is cached, decoding stays exact, and the cancel is logged."""
    server = _server(synthetic_head, tmp_path, cells=400)  # 160,000 decodes a region: minutes, uncancelled
    in_grid = []
    for model in server.models.values():
        def counting(z, decode=model.decode_batch):
            if threading.current_thread().name == "facerig-grids":
                in_grid.append(len(z))
            return decode(z)

        model.decode_batch = counting
    try:
        server.start()
        assert wait_for(lambda: len(in_grid) >= 2)  # the build is under way
        build = server._grid_thread
        with caplog.at_level(logging.INFO, logger="facerig.compose.pipeline"):
            returns(server.close, what="Server.close during a grid build")
    finally:
        server.close()
    assert not build.is_alive()
    assert server.grid_info == {} and sum(in_grid) < 400 * 400
    assert not list((tmp_path / "grids").glob("*.safetensors"))  # nothing half-built was cached
    assert all(s.kind == "exact" for s in server.preparer.sources.values())  # guarded by [decode] hang_s
    assert any("latent grid build cancelled" in r.getMessage() for r in caplog.records), caplog.text


@pytest.mark.parametrize("cells", [1, 130, 10_000])
def test_grid_cells_are_bounded_both_ways(cells):
    with pytest.raises(ValueError, match="grid_cells: must be between 2 and 129"):
        DecodeOptions(grid_cells=cells).validate()
    DecodeOptions(grid_cells=129).validate()


class _Region:
    roi = (0, 0, 2, 2)


class _Compositor:
    """What Preparer uses of a compositor: store, regions, vertices."""

    def __init__(self) -> None:
        self.regions = {"eyes": _Region(), "mouth": _Region()}
        self.vertices = np.zeros((3, 3), np.float32)
        self.stored: dict[str, np.ndarray] = {}

    def store(self, name, patch, verts):
        self.stored[name] = patch
        return (patch * 255).astype(np.uint8)


class _Source:
    kind = "exact"

    def __init__(self, behaviour: str) -> None:
        self.behaviour, self.calls = behaviour, 0

    def get(self, z):
        self.calls += 1
        if self.behaviour == "raise" and z[0] > 0.5:
            raise RuntimeError("the plugin broke")
        patch = np.full((2, 2, 3), float(z[0]) / 4, np.float32)
        if self.behaviour == "nan" and z[0] > 0.5:
            patch[0, 0, 0] = np.nan
        return patch, np.zeros((1, 3), np.float32), 0.1, 0.1


def _snapshot(eyes: float, mouth: float):
    from facerig.control.state import ControlSnapshot

    return ControlSnapshot(latents={"eyes": (eyes, 0.0), "mouth": (mouth, 0.0)},
                           targets={"eyes": (eyes, 0.0), "mouth": (mouth, 0.0)}, control_seq=0, control_t=0.0, applied=0)


def test_a_region_plugin_that_raises_or_gives_nan_keeps_its_last_good_output():
    from facerig.compose.pipeline import Preparer

    comp = _Compositor()
    raising, nan = _Source("raise"), _Source("nan")
    prep = Preparer(comp, {"eyes": raising, "mouth": nan})
    prep.prepare(_snapshot(0.4, 0.4))  # both fine
    good_eyes, good_mouth = comp.stored["eyes"].copy(), comp.stored["mouth"].copy()
    out = prep.prepare(_snapshot(1.0, 1.0))  # eyes raises, mouth gives NaN: neither is stored
    assert set(out.texels) == set()
    np.testing.assert_array_equal(comp.stored["eyes"], good_eyes)
    np.testing.assert_array_equal(comp.stored["mouth"], good_mouth)
    assert prep.faults == {"eyes": {"decode_raised": 1}, "mouth": {"not_finite": 1}}
    prep.prepare(_snapshot(1.0, 1.0))  # the same failing latents are not tried again every frame
    assert raising.calls == 2 and nan.calls == 2
    out = prep.prepare(_snapshot(0.2, 0.3))  # and the regions recover when the latents move on
    assert set(out.texels) == {"eyes", "mouth"} and comp.stored["eyes"][0, 0, 0] == pytest.approx(0.05)


class _Hanging:
    """A region source that blocks on ``release`` for latents above 0.5 (a plugin that hangs)."""

    kind = "exact"

    def __init__(self) -> None:
        self.release = threading.Event()
        self.calls = 0

    def get(self, z):
        self.calls += 1
        if z[0] > 0.5:
            self.release.wait()
        return np.full((2, 2, 3), float(z[0]) / 4, np.float32), np.zeros((1, 3), np.float32), 0.1, 0.1


def test_a_region_plugin_that_hangs_keeps_its_last_good_output_and_recovers():
    from facerig.compose.pipeline import GuardedSource, Preparer

    comp = _Compositor()
    inner = _Hanging()
    guarded = GuardedSource(inner, hang_s=0.2, name="eyes")
    prep = Preparer(comp, {"eyes": guarded, "mouth": _Source("fine")})
    try:
        prep.prepare(_snapshot(0.4, 0.1))
        good = comp.stored["eyes"].copy()
        out = prep.prepare(_snapshot(1.0, 0.2))  # the eyes' decode hangs: its deadline passes
        assert set(out.texels) == {"mouth"} and guarded.hung
        np.testing.assert_array_equal(comp.stored["eyes"], good)
        assert prep.faults == {"eyes": {"decode_hung": 1}}
        for m in (0.3, 0.4, 0.5):  # while the call hangs, later frames are not held up by it
            out = prep.prepare(_snapshot(0.3, m))
            assert set(out.texels) == {"mouth"}
        assert inner.calls == 2 and prep.faults == {"eyes": {"decode_hung": 1}}  # refused, not queued
        inner.release.set()  # the plugin returns at last: its late result is dropped
        assert wait_for(lambda: not guarded.hung)
        out = prep.prepare(_snapshot(0.3, 0.5))  # the same latents as the last frame: decoded now
        assert set(out.texels) == {"eyes"} and comp.stored["eyes"][0, 0, 0] == pytest.approx(0.075)
    finally:
        inner.release.set()
        guarded.close()


def test_a_guarded_source_passes_results_and_errors_through():
    from facerig.compose.pipeline import GuardedSource

    guarded = GuardedSource(_Source("raise"), hang_s=30.0, name="eyes")
    try:
        patch, verts, _, _ = guarded.get(np.array([0.2, 0.0], np.float32))
        assert patch[0, 0, 0] == pytest.approx(0.05)
        with pytest.raises(RuntimeError, match="the plugin broke"):
            guarded.get(np.array([0.9, 0.0], np.float32))
        assert not guarded.hung
    finally:
        guarded.close()
