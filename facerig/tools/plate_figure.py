"""``python -m facerig.tools.plate_figure [--out docs/figures/plate.png]``: the demo head's frame on its
plate beside the plain render, for docs (issue 13 item 3).

Both panels are the same expression of the built-in demo head (gaze to the right, a broad open smile)
rendered by ``facerig render``'s runtime: on the left as ``facerig serve`` renders it by default (the
lambert light, the background colour), on the right with ``--plate head`` (the portrait it was built
from, at its camera; the face's border feathered into it; the texture's own light).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

LATENTS = {"eyes": [1.2, 0.3], "mouth": [1.8, 1.6]}


def panels(size: int = 512, latents: dict[str, list[float]] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(plain, on its plate): two (size, size, 3) uint8 frames of the demo head."""
    from facerig.head import demo_head_path, load_head
    from facerig.runtime.offline import OfflineRuntime

    head = load_head(demo_head_path())
    z = latents or LATENTS
    out = []
    for plate in ("none", "head"):
        with OfflineRuntime(head, (size, size), plate=plate) as rt:
            out.append(rt.render(z, 0.0).pixels.copy())
    return out[0], out[1]


def figure(plain: np.ndarray, plated: np.ndarray, gap: int = 8) -> np.ndarray:
    """The two frames side by side with a white gap and a caption strip under each."""
    from PIL import Image, ImageDraw

    h, w = plain.shape[:2]
    caption = 22
    canvas = Image.new("RGB", (2 * w + gap, h + caption), "white")
    canvas.paste(Image.fromarray(plain), (0, 0))
    canvas.paste(Image.fromarray(plated), (w + gap, 0))
    draw = ImageDraw.Draw(canvas)
    draw.text((6, h + 5), "facerig serve (plain render)", fill="black")
    draw.text((w + gap + 6, h + 5), "facerig serve --plate head (the face on its plate)", fill="black")
    return np.asarray(canvas)


def main(argv: list[str] | None = None) -> int:
    from PIL import Image

    p = argparse.ArgumentParser(prog="python -m facerig.tools.plate_figure", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("docs/figures/plate.png"))
    p.add_argument("--size", type=int, default=512)
    args = p.parse_args(argv)
    plain, plated = panels(args.size)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(figure(plain, plated)).save(args.out, optimize=True)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
