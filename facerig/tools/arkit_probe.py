"""Where the default ARKit mapping's numbers come from: decode the demo head along its latent axes.

    python -m facerig.tools.arkit_probe [--head DIR] [--figure docs/figures/arkit_default.png]

Prints, per latent value, what the decoded region does: the eyes' lid opening (upper minus lower lid
vertex, mm, FaceMesh 159/145 and 386/374), how far the left iris centre sits along the eye, and the
share of dark texels in the eye patch (the iris shows); the mouth's inner-lip gap (13/14), its width
(corners 61/291) and the share of dark texels in the mouth patch (the cavity shows).  The region
vertices are the capture's proxy geometry (which carries about 3/4 of the motion; the rest is in the
texture), so the texture shares say when the lids and lips really close.  ``--figure`` saves the
region patches at the default mapping's poses (neutral, blink, wide, look left/right, jawOpen, smile,
pucker, funnel), to check them by eye.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np

POSES: tuple[tuple[str, dict[str, float]], ...] = (
    ("neutral", {}),
    ("blink", {"eyeBlinkLeft": 1.0, "eyeBlinkRight": 1.0}),
    ("wide", {"eyeWideLeft": 1.0, "eyeWideRight": 1.0}),
    ("look to the subject's left", {"eyeLookOutLeft": 1.0, "eyeLookInRight": 1.0}),
    ("look to the subject's right", {"eyeLookInLeft": 1.0, "eyeLookOutRight": 1.0}),
    ("jawOpen", {"jawOpen": 1.0}),
    ("smile", {"mouthSmileLeft": 1.0, "mouthSmileRight": 1.0}),
    ("pucker", {"mouthPucker": 1.0}),
    ("funnel", {"mouthFunnel": 1.0}),
)


def probe(head_dir: Path | None = None, figure: Path | None = None) -> None:
    from facerig.head import demo_head_path, load_head
    from facerig.registry import Registry, load_region_models
    from facerig.wire import arkit
    from facerig.wire.arkit_map import mapping_for_head

    head = load_head(head_dir or demo_head_path())
    models = load_region_models(head, Registry())
    eyes, mouth = models["eyes"], models["mouth"]
    ev, mv = list(head.region_vertices["eyes"]), list(head.region_vertices["mouth"])

    def dec(model, z):
        tex, v = model.decode(np.asarray(z, np.float32))
        return np.asarray(tex), np.asarray(v)

    print("eyes, x = 0: y, lid opening L/R (mm), dark texels")
    for y in (-3.0, -2.6, -2.2, -1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5, 2.0):
        tex, v = dec(eyes, (0.0, y))
        gl = v[ev.index(159), 1] - v[ev.index(145), 1]
        gr = v[ev.index(386), 1] - v[ev.index(374), 1]
        print(f"  y={y:5.1f}  {gl:6.2f} {gr:6.2f}  {(tex.mean(-1) < 0.3).mean():.3f}")
    print("eyes, y = 0.5: x, left iris centre along the eye (0 = outer corner, 1 = inner)")
    for x in (-2.0, -1.6, -1.0, 0.0, 1.0, 1.6, 2.0):
        _, v = dec(eyes, (x, 0.5))
        a, b, c = v[ev.index(33), 0], v[ev.index(133), 0], v[ev.index(468), 0]
        print(f"  x={x:5.1f}  {(c - a) / (b - a):.3f}")
    print("mouth: x, y, inner-lip gap (mm), width (mm), dark texels")
    for x in (-1.6, -1.0, 0.0, 1.6):
        for y in (-2.2, -1.8, -1.5, -1.0, 0.0, 1.0, 1.9):
            tex, v = dec(mouth, (x, y))
            gap = v[mv.index(13), 1] - v[mv.index(14), 1]
            width = v[mv.index(291), 0] - v[mv.index(61), 0]
            print(f"  x={x:5.1f} y={y:5.1f}  {gap:6.2f} {width:6.2f}  {(tex.mean(-1) < 0.25).mean():.3f}")

    mapping = mapping_for_head(head.root, {n: m.latent_dim for n, m in models.items()})
    print(f"the mapping ({mapping.source}) at its poses:")
    rows = []
    for name, shape in POSES:
        c = np.zeros(arkit.COUNT)
        for n, value in shape.items():
            c[arkit.index(n)] = value
        z = mapping.to_latents(c)
        print(f"  {name:28s} " + "  ".join(f"{r}={np.round(v, 2).tolist()}" for r, v in z.items()))
        if figure is not None:
            patches = [np.clip(dec(models[r], v)[0], 0, 1) for r, v in z.items()]
            width = max(p.shape[1] for p in patches)
            rows.append(np.concatenate([np.pad(p, ((0, 0), (0, width - p.shape[1]), (0, 0))) for p in patches], 0))
    if figure is not None:
        from PIL import Image

        figure.parent.mkdir(parents=True, exist_ok=True)
        img = Image.fromarray((np.concatenate(rows, 1) * 255).astype(np.uint8))
        img.resize((img.width // 2, img.height // 2), Image.LANCZOS).save(figure, optimize=True)  # half size
        print(f"saved {figure} (left to right: {', '.join(n for n, _ in POSES)})")


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m facerig.tools.arkit_probe", description=__doc__.split("\n\n")[0])
    p.add_argument("--head", type=Path, help="head folder (default: the demo head)")
    p.add_argument("--figure", type=Path, help="save the region patches at the mapping's poses")
    args = p.parse_args(argv)
    probe(args.head, args.figure)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
