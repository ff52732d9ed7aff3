"""A screenshot of the control page (docs/figures/web_page.png): ``facerig serve`` of the demo head with a small
show folder (two presets, a clip, two cues), the page in Debian's headless Chromium through Playwright, the
mouth clicked to a smile and the eyes set by OSC (so one region is held by ``web``, the other by ``osc``).

``python -m facerig.tools.web_shot [--out docs/figures/web_page.png] [--width 1400] [--height 940]``
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

from facerig.runtime.netutil import free_port

CHROMIUM = "/usr/bin/chromium"
SHOW = """\
[presets.smile]
mouth = [3.0, 1.0]

[presets.neutral]
eyes = [0.0, 0.0]
mouth = [0.0, 0.0]

[clips.blink]
file = "blink.jsonl"
regions = ["eyes"]

[[cues]]
number = "1"
preset = "smile"

[[cues]]
number = "2"
clip = "blink"
"""


def _up(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=1.0) as res:
            return res.status == 200
    except OSError:
        return False


def shoot(out: Path, width: int = 1400, height: int = 940) -> Path:
    from playwright.sync_api import sync_playwright

    from facerig.tools.send import send

    show = Path(tempfile.mkdtemp(prefix="facerig-web-shot-"))
    (show / "show.toml").write_text(SHOW)
    (show / "blink.jsonl").write_text("".join(json.dumps({"t": i / 10, "eyes": [0.0, 3.0 - 6.0 * (i in (4, 5))]})
                                              + "\n" for i in range(10)))
    web, osc = f"127.0.0.1:{free_port()}", f"127.0.0.1:{free_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "facerig", "serve", "--web", web, "--osc", osc, "--show", str(show),
                             "--midi", "none", "--zmq-in", "none", "--zmq-pull", "none",
                             "--zmq-out", f"tcp://127.0.0.1:{free_port()}"], stderr=subprocess.DEVNULL)
    try:
        guard = time.monotonic() + 120  # a hang guard
        while not _up(f"http://{web}/status") and time.monotonic() < guard and proc.poll() is None:
            time.sleep(0.2)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
            page = browser.new_context(viewport={"width": width, "height": height}, bypass_csp=True).new_page()
            page.goto(f"http://{web}/")
            page.wait_for_function("() => window.facerigPage.ready && window.facerigPage.previewFrames > 2",
                                   timeout=120_000)
            send("/facerig/eyes/xy", ["1.5", "1.0"], to=osc)
            box = page.locator('.manifold[data-region="mouth"] img').bounding_box()
            page.mouse.click(box["x"] + 0.80 * box["width"], box["y"] + 0.30 * box["height"])
            page.wait_for_timeout(2500)  # the face settles, the ring follows, the figures update
            out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(out), full_page=True)
            browser.close()
    finally:
        proc.terminate()
        proc.wait(30)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m facerig.tools.web_shot", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("docs/figures/web_page.png"))
    p.add_argument("--width", type=int, default=1400)
    p.add_argument("--height", type=int, default=940)
    args = p.parse_args(argv)
    print(shoot(args.out, args.width, args.height))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
