"""The frame pipeline: grids swap in for exact decodes, are cached on disk, and depth 2 keeps order."""

import dataclasses

import numpy as np
import pytest

from facerig.compose.pipeline import DecodeOptions, ExactSource, GridSource
from facerig.control.state import ControlEvent, SmoothingConfig
from facerig.head import load_head
from facerig.registry import Registry
from facerig.runtime.config import EndpointsConfig, ServeConfig
from facerig.runtime.server import Server
from helpers import list_sink

pytestmark = pytest.mark.gl

OFF = EndpointsConfig(osc="none", zmq_in="none", zmq_pull="none", zmq_out="none")


def _server(head_dir, tmp_path, **kw):
    cfg = ServeConfig(endpoints=OFF, width=96, height=96, smoothing=SmoothingConfig(time_constant=0),
                      decode=DecodeOptions(cache_dir=str(tmp_path), grid_cells=kw.pop("cells", 17),
                                           cache=kw.pop("cache", "grid")), **kw)
    return Server(cfg, load_head(head_dir), Registry())


def _frame_at(server, z):
    server.control.apply(ControlEvent("t", (("mouth", 0, z[0]), ("mouth", 1, z[1]))))
    return server.render_once()


def test_grid_swaps_in_and_renders_what_the_exact_decode_renders(synthetic_head, tmp_path):
    exact = _server(synthetic_head, tmp_path, cache="none")
    grid = _server(synthetic_head, tmp_path)
    exact.start()
    grid.start(wait_for_grids=True)
    try:
        assert all(isinstance(s, ExactSource) for s in exact.preparer.sources.values())
        assert all(isinstance(s, GridSource) for s in grid.preparer.sources.values())
        a = _frame_at(exact, (1.3, -0.7)).pixels.astype(int)
        b = _frame_at(grid, (1.3, -0.7)).pixels.astype(int)
        assert np.abs(a - b).mean() < 1.0  # interpolation + uint8 storage: under a grey level on average
        grid.run(frames=1)
        assert grid.status()["decode"] == {"eyes": "grid", "mouth": "grid"}
    finally:
        exact.close()
        grid.close()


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
        import time

        deadline = time.time() + 5
        while sink.sent < 12 and time.time() < deadline:  # the sink's own thread sends the last ones
            time.sleep(0.01)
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


def test_closing_during_a_grid_build_does_not_wait_for_it(synthetic_head, tmp_path):
    import time

    server = _server(synthetic_head, tmp_path, cells=400)  # 160,000 decodes: minutes if not cancelled
    server.start()
    time.sleep(0.3)
    t0 = time.perf_counter()
    server.close()
    assert time.perf_counter() - t0 < 5
    assert not list((tmp_path / "grids").glob("*.safetensors"))  # nothing half-built was cached
    assert all(isinstance(s, ExactSource) for s in server.preparer.sources.values())
