"""The runtime in-process on the synthetic head: decode only what moved, echo control seq/t, sinks fed."""

import pytest

from facerig.control.state import ControlEvent, SmoothingConfig
from facerig.errors import FacerigError
from facerig.head import load_head
from facerig.registry import Registry
from facerig.runtime.config import EndpointsConfig, ServeConfig
from facerig.runtime.server import Server
from helpers import list_sink

pytestmark = pytest.mark.gl

OFF = EndpointsConfig(osc="none", zmq_in="none", zmq_pull="none", zmq_out="none", web="none", vmc="none")


@pytest.fixture
def server(synthetic_head):
    cfg = ServeConfig(endpoints=OFF, width=96, height=96, smoothing=SmoothingConfig(time_constant=0))
    s = Server(cfg, load_head(synthetic_head), Registry())
    s.start()
    yield s
    s.close()


def test_regions_are_decoded_only_when_their_latent_moves(server):
    start = server.preparer.decodes  # both regions once at start
    assert start == 2
    for _ in range(5):
        server.render_once()
    assert server.preparer.decodes == start
    server.control.apply(ControlEvent("t", (("eyes", 0, 1.5),)))
    server.render_once()
    server.render_once()
    assert server.preparer.decodes == start + 1  # only the eyes, and only once


def test_frames_echo_the_control_message_and_reach_every_sink(server, synthetic_head):
    from facerig.sinks.base import Topology

    head = load_head(synthetic_head)
    sink = list_sink(Topology(head.triangles, head.uvs), queue_size=8)
    server.sinks.append(sink)
    server.control.apply(ControlEvent("t", (("mouth", 1, 9.0),), seq=41, t=123.0))
    frame = server.render_once()
    assert frame.control_seq == 41 and frame.control_t == 123.0
    assert frame.latents["mouth"] == (0.0, 4.0)  # clamped to the model's bounds
    assert frame.pixels.shape == (96, 96, 3)
    assert frame.vertices.shape == head.vertices.shape
    frame2 = server.render_once()
    assert frame2.seq == frame.seq + 1
    assert frame2.pixels is not frame.pixels  # a fresh array per frame: sinks may still hold the last
    server.sinks.remove(sink)
    import time

    deadline = time.time() + 5
    while sink.sent < 2 and time.time() < deadline:
        time.sleep(0.01)
    sink.stop()
    assert [f.seq for f in sink.frames] == [frame.seq, frame2.seq]


def test_the_status_has_every_key_before_the_first_frame(server):
    # A client may ask as soon as a controller's port answers, before the render loop has run: it gets the
    # whole status (no frames yet), never an empty one.
    st = server.status()
    assert st["frames"] == 0 and st["late_frames"] == 0
    assert {"sources", "sinks", "show", "mixer", "latents", "decode"} <= set(st)
    assert set(st["latents"]) == {"eyes", "mouth"}


def test_a_started_controller_is_in_the_status_before_the_next_one_starts(server):
    # The OSC controller answers status queries as soon as it is up, while later controllers (the web
    # page, VMC) are still starting: its own source must be in the status by then.
    from facerig.control.source import Controller, ControllerContext

    class Idle(Controller):
        def __init__(self, name: str) -> None:
            self.name = name
            super().__init__("x", ControllerContext(target=None))  # type: ignore[arg-type]

        def _open(self) -> None:
            pass

        def _run(self) -> None:
            self.stopping.wait()

    first, second = Idle("first"), Idle("second")
    seen: list[set[str]] = []
    start_second = second.start
    second.start = lambda: (seen.append(set(server.status()["sources"])), start_second())  # type: ignore[method-assign]
    try:
        server._start_controller(first)
        assert "first" in server.status()["sources"]
        server._start_controller(second)
        (before,) = seen  # the status as the second one started: the first in it, the second not yet
        assert "first" in before and "second" not in before
        assert {"first", "second"} <= set(server.status()["sources"])
    finally:
        for c in (first, second):
            c.stop()
            server.controllers.remove(c)


def test_status_reports_counts(server):
    server.run(frames=3)
    st = server.status()
    assert st["frames"] == 3 and st["decodes"] == 2
    assert "fps" in server.status_line()


def test_a_model_that_does_not_fit_its_roi_is_refused(synthetic_head, tmp_path):
    import shutil

    d = tmp_path / "h"
    shutil.copytree(synthetic_head, d)
    text = (d / "head.toml").read_text()
    (d / "head.toml").write_text(text.replace("roi = [24, 30, 80, 22]", "roi = [24, 30, 80, 20]"))
    with pytest.raises(FacerigError, match="region 'eyes': model patch 80x22 does not match roi 80x20"):
        Server(ServeConfig(endpoints=OFF), load_head(d), Registry())
    fits = Server(ServeConfig(endpoints=OFF), load_head(synthetic_head), Registry())  # the unedited roi: accepted
    assert tuple(fits.models["eyes"].patch_shape) == (22, 80)
