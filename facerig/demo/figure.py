"""A picture of what the demo head's latents do, rendered through the real server (compositor + renderer).

    python -m facerig.demo.figure --out docs/figures/demo_latents.png [--head DIR]

Columns: eyes and mouth at a few latents; the first row the whole face, the second a close-up.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

POSES = [  # (title, eyes xy, mouth xy)
    ("neutral (0, 0)", (0.0, 0.0), (0.0, 0.0)),
    ("eyes (0, -3) shut\nmouth (0, 3) open", (0.0, -3.0), (0.0, 3.0)),
    ("eyes (3, 1) gaze right\nmouth (3, -1) broad", (3.0, 1.0), (3.0, -1.0)),
    ("eyes (-3, 1) gaze left\nmouth (-3, 1) relaxed", (-3.0, 1.0), (-3.0, 1.0)),
]


def render_poses(head_dir: Path, size: int = 384) -> list[np.ndarray]:
    """One frame per entry of :data:`POSES`, exact decodes (no grid), Poisson + Laplacian blending."""
    from facerig.compose.pipeline import DecodeOptions
    from facerig.control.state import ControlEvent, SmoothingConfig
    from facerig.head import load_head
    from facerig.registry import Registry
    from facerig.runtime.config import EndpointsConfig, ServeConfig
    from facerig.runtime.server import Server

    off = EndpointsConfig(osc="none", zmq_in="none", zmq_pull="none", zmq_out="none", web="none", vmc="none")
    cfg = ServeConfig(endpoints=off, width=size, height=size, smoothing=SmoothingConfig(time_constant=0),
                      decode=DecodeOptions(cache="none"), show="none")
    server = Server(cfg, load_head(head_dir), Registry())
    server.start()
    frames = []
    try:
        for _, eyes, mouth in POSES:
            server.control.apply(ControlEvent("figure", (("eyes", 0, eyes[0]), ("eyes", 1, eyes[1]),
                                                         ("mouth", 0, mouth[0]), ("mouth", 1, mouth[1]))))
            frames.append(server.render_once().pixels.copy())
    finally:
        server.close()
    return frames


def main(argv: Sequence[str] | None = None) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from facerig.head import demo_head_path, load_head

    p = argparse.ArgumentParser(prog="python -m facerig.demo.figure", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True, help="PNG to write")
    p.add_argument("--head", type=Path, default=demo_head_path(), help="head folder (default: the demo head)")
    args = p.parse_args(argv)
    frames = render_poses(args.head)
    plugins = ", ".join(f"{r.name} {r.plugin}" for r in load_head(args.head).regions)
    n = len(frames)
    fig, axes = plt.subplots(2, n, figsize=(3.2 * n, 6.6))
    for k, (frame, (title, _, _)) in enumerate(zip(frames, POSES, strict=True)):
        axes[0, k].imshow(frame)
        axes[0, k].set_title(title, fontsize=9)
        h, w = frame.shape[:2]
        axes[1, k].imshow(frame[int(h * 0.3) : int(h * 0.85), int(w * 0.2) : int(w * 0.8)])
        for ax in axes[:, k]:
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(f"demo head ({plugins}): latents through the compositor and renderer", fontsize=10)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=80)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
