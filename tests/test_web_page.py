"""The control page in a real browser (issue 14's "done when"): a real ``facerig serve`` of the demo head, Debian's
headless Chromium driven by Playwright (no downloaded browser), and a ZeroMQ subscriber on the frame stream.

The test loads the page, clicks two points of the mouth manifold, and checks that the preview changes and
that the frame stream's mouth latents settle within 0.05 of the clicked points.  It skips, saying why,
where Playwright or Chromium is absent (CI installs both: .ci/run, the ``test`` extra).

The server runs with ``[decode] cache = "none"``, so the page's manifolds are decoded on a coarse grid of
their own (seconds) rather than waiting for a cold latent-grid cache (most of a minute on 2 cores); and with
smoothing off, so the latents land on the clicked point at once.  Every wait is a hang guard.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from facerig.head import demo_head_path
from helpers import free_port
from serving import answers, start_server, stop_server
from waiting import HANG_GUARD_S, wait_for

CHROMIUM = Path("/usr/bin/chromium")
TOL = 0.05

pytestmark = pytest.mark.gl

CHECKSUM = """() => {
  const c = document.querySelector('#preview');
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  let s = 0;
  for (let i = 0; i < d.length; i += 4) s = (s * 31 + d[i] + 3 * d[i + 1] + 7 * d[i + 2]) % 1000000007;
  return s;
}"""


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api", reason="the Python package playwright is not installed "
                                                                  "(pip install playwright; no browser download)")
    if not CHROMIUM.exists():
        pytest.skip(f"Debian's chromium is not installed at {CHROMIUM} (apt-get install chromium chromium-driver)")
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=str(CHROMIUM), args=["--no-sandbox"])
        yield b
        b.close()


@pytest.fixture(scope="module")
def web_server(tmp_path_factory):
    config = tmp_path_factory.mktemp("web") / "serve.toml"
    config.write_text('[decode]\ncache = "none"\n[smoothing]\ntime_constant = 0.0\n')
    web = f"127.0.0.1:{free_port()}"
    proc, osc, pub = start_server(demo_head_path(), "--config", str(config), "--midi", "none", "--show", "none",
                                  web=web)
    try:
        assert wait_for(lambda: answers(osc) and page_answers(web) or proc.poll() is not None), "no server came up"
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else "exited"
        yield f"http://{web}/", pub
    finally:
        code, err = stop_server(proc)
        assert code == 0 and "Traceback" not in err, err


def page_answers(web: str) -> bool:
    import urllib.request

    try:
        with urllib.request.urlopen(f"http://{web}/status", timeout=1.0) as res:
            return res.status == 200
    except OSError:  # not listening yet
        return False


class MouthStream:
    """A ZeroMQ SUB on the frame stream: the newest frame's mouth latents."""

    def __init__(self, endpoint: str) -> None:
        import zmq

        self.sock = zmq.Context.instance().socket(zmq.SUB)
        self.sock.setsockopt(zmq.SUBSCRIBE, b"frame")
        self.sock.setsockopt(zmq.RCVHWM, 2)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.connect(endpoint)

    def settles_at(self, want: list[float]) -> bool:
        """Frames until one whose mouth latents are within TOL of ``want`` (under the hang guard)."""
        import zmq

        from facerig.wire import stream

        hang_guard_deadline = time.monotonic() + HANG_GUARD_S
        while time.monotonic() < hang_guard_deadline:
            if not self.sock.poll(200):
                continue
            mouth = stream.decode(self.sock.recv_multipart(zmq.NOBLOCK)).header["latents"]["mouth"]
            if all(abs(a - b) <= TOL for a, b in zip(mouth, want, strict=True)):
                return True
        return False

    def close(self) -> None:
        self.sock.close(0)


def clicked_value(fx: float, fy: float, view=(-4.0, 4.0), cells: int = 9) -> list[float]:
    """The latent the page maps a click at fractions (fx, fy) of the manifold image to (tiles centred on latents)."""
    step = (view[1] - view[0]) / (cells - 1)
    e0, e1 = view[0] - step / 2, view[1] + step / 2
    return [min(view[1], max(view[0], e0 + f * (e1 - e0))) for f in (fx, 1 - fy)]


def test_clicking_the_mouth_manifold_moves_the_mouth(browser, web_server):
    url, pub = web_server
    stream = MouthStream(pub)
    context = browser.new_context(viewport={"width": 1400, "height": 900}, bypass_csp=True)  # CSP forbids eval
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    try:
        page.goto(url)
        page.wait_for_function("() => window.facerigPage.ready && window.facerigPage.previewFrames > 2",
                               timeout=HANG_GUARD_S * 1000)
        img = page.locator('.manifold[data-region="mouth"] img')
        box = img.bounding_box()
        assert box and box["width"] > 100, box
        checksums = [page.evaluate(CHECKSUM)]
        for fx, fy in ((0.25, 0.7), (0.8, 0.2)):
            page.evaluate("() => { delete window.facerigPage.lastSet.mouth; }")
            page.mouse.click(box["x"] + fx * box["width"], box["y"] + fy * box["height"])
            page.wait_for_function("() => window.facerigPage.lastSet.mouth !== undefined", timeout=HANG_GUARD_S * 1000)
            sent = page.evaluate("() => window.facerigPage.lastSet.mouth")
            want = clicked_value(fx, fy)
            assert all(abs(a - b) <= TOL for a, b in zip(sent, want, strict=True)), (sent, want)
            assert stream.settles_at(sent), f"the frame stream's mouth latents never reached {sent}"
            # The preview drawn in the page shows a frame rendered from those latents, and it changed.
            page.wait_for_function(
                f"() => {{ const m = window.facerigPage.latents.mouth; return m && Math.abs(m[0] - {sent[0]}) <= {TOL}"
                f" && Math.abs(m[1] - {sent[1]}) <= {TOL} && window.facerigPage.previewSeq >= 0; }}",
                timeout=HANG_GUARD_S * 1000)
            drawn = page.evaluate("() => window.facerigPage.previewFrames")
            page.wait_for_function(f"() => window.facerigPage.previewFrames > {drawn + 1}", timeout=HANG_GUARD_S * 1000)
            checksums.append(page.evaluate(CHECKSUM))
            assert checksums[-1] != checksums[-2], "the preview did not change"
        holder = page.locator('#region-mouth .holder b').inner_text()
        assert holder == "web"
        assert not errors, errors
    finally:
        context.close()
        stream.close()
