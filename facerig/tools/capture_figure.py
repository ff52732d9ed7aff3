"""``python -m facerig.tools.capture_figure``: performers' frames beside the head they drive live (issue 12).

    python -m facerig.tools.capture_figure --out FIG.png [--head HEAD] [--mode landmarks|encoder]
        --clip CLIP [--frames 40,80,120] [--source pixels|landmarks] [--clip OTHER --frames 30,60,90 ...]

One row per ``--clip`` (each ``--frames`` and ``--source`` belongs to the ``--clip`` before it): for each chosen frame,
the performer (the frame's pixels, or with ``--source landmarks`` only its FaceMesh landmarks drawn on
black: what the landmarks mode sees, and no crop of a person's video) beside the head rendered with the
latents and head pose the live path gave that frame.  Every clip runs through the same
:class:`facerig.capture.live.LivePipeline` as ``facerig serve --capture``, frame by frame from its start
(the tracker warm), and its performer is calibrated on the clip itself: the neutral is the first fifth of
its first ``--calibrate-s`` seconds (as ``facerig calibrate`` takes the first fifth of its window), the
range the whole clip's.  In ``landmarks`` mode the
head's ARKit mapping turns coefficients into latents (``HEAD/arkit_mapping.json``, else the default).
The figure this command wrote for docs/figures/capture_performers.png: the demo head (``--head`` left
out) driven by its own rendered clip and by another one, with the sources as landmarks.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

CAPTION = 22


class _PerClip(argparse.Action):
    """``--frames`` / ``--source``: stored for the ``--clip`` given last before it."""

    def __call__(self, parser, namespace, values, option_string=None):  # type: ignore[override]
        clips = getattr(namespace, "clip", None) or []
        if not clips:
            parser.error(f"{option_string} belongs to a --clip before it")
        table = dict(getattr(namespace, self.dest, None) or {})
        table[len(clips) - 1] = values
        setattr(namespace, self.dest, table)


def drive(head_dir: Path, clip: Path, frames: list[int], mode: str, calibrate_s: float) -> list[dict[str, Any]]:
    """Run ``clip`` through the live path; per chosen frame its pixels, landmarks, latents and head pose."""
    from facerig.capture.live import LiveOptions, LivePipeline
    from facerig.capture.video import frames as video_frames
    from facerig.capture.video import probe
    from facerig.control.calibration import calibrate
    from facerig.errors import FacerigError
    from facerig.head import load_head
    from facerig.registry import Registry, load_region_models
    from facerig.wire import arkit
    from facerig.wire.arkit_map import FILE_NAME, default_mapping, load_mapping

    info = probe(clip)
    pipe = LivePipeline(head_dir, LiveOptions(mode=mode))
    wanted = set(frames)
    results: dict[int, Any] = {}
    feats, poses, lat = [], [], []
    try:
        for i, rgb in enumerate(video_frames(clip)):
            if i > max(wanted):
                break
            res = pipe.process(rgb, i, i / info.fps)
            if res.face:
                feats.append((i, res.features))
                poses.append(res.head)
                if res.latents:
                    lat.append(res.latents)
            if i in wanted:
                results[i] = {"rgb": rgb, "result": res}
    finally:
        pipe.close()
    missing = sorted(wanted - set(results))
    if missing:
        raise FacerigError(f"{clip}: has no frame {missing[0]} (it has {i + 1})")
    if not feats:
        raise FacerigError(f"{clip}: no face was tracked")
    n_cal = max(3, sum(1 for j, _ in feats if j < calibrate_s * info.fps))
    k = max(1, n_cal // 5)  # the neutral hold: the calibration window's first fifth, as facerig calibrate
    x = np.array([f for _, f in feats])
    cal = calibrate(x, np.array(poses), neutral_frames=k,
                    latents={r: np.array([z[r] for z in lat]) for r in lat[0]} if lat else None)
    head = load_head(head_dir)
    dims = {n: m.latent_dim for n, m in load_region_models(head, Registry()).items()}
    path = head.root / FILE_NAME
    mapping = load_mapping(path, dims) if path.exists() else default_mapping(dims)
    head_neutral = {r: v.tolist() for r, v in mapping.to_latents(np.zeros(arkit.COUNT)).items()}
    out = []
    for i in frames:
        item = results[i]
        res = item["result"]
        entry: dict[str, Any] = {"frame": i, "rgb": item["rgb"], "face": res.face, "latents": None, "head": None}
        if res.face:
            if mode == "landmarks":
                z = {r: v.tolist() for r, v in mapping.to_latents(cal.coefficients(res.features)).items()}
            else:
                z = cal.latents(res.latents, head_neutral)
            entry["latents"] = {r: list(v) for r, v in z.items() if r in dims}
            entry["head"] = list(cal.head(res.head))
        out.append(entry)
    return out


def render_row(head_dir: Path, entries: list[dict[str, Any]], size: int) -> list[np.ndarray]:
    """The head rendered for each entry (the neutral face where the frame had none)."""
    from facerig.head import load_head
    from facerig.runtime.offline import OfflineRuntime

    head = load_head(head_dir)
    images = []
    with OfflineRuntime(head, (size, size)) as rt:
        for k, e in enumerate(entries):
            z = dict(e["latents"] or {})
            if e["head"] is not None:
                z["head"] = e["head"]
            images.append(rt.render(z, float(k)).pixels.copy())
    return images


def source_panel(e: dict[str, Any], lm_image: np.ndarray | None, size: int, source: str) -> np.ndarray:
    from PIL import Image

    if source == "pixels":
        return np.asarray(Image.fromarray(e["rgb"]).resize((size, size), Image.BILINEAR))
    return lm_image if lm_image is not None else np.zeros((size, size, 3), np.uint8)


def landmark_drawing(rgb: np.ndarray, size: int) -> np.ndarray:
    """FaceMesh's landmarks of one frame drawn as dots on black (no pixels of the frame)."""
    from PIL import Image, ImageDraw

    from facerig.capture.facemesh import facemesh_landmarks

    try:
        lm = facemesh_landmarks(rgb)
    except RuntimeError:  # no face in this frame: an empty panel
        lm = None
    img = Image.new("RGB", (size, size), "black")
    if lm is not None:
        draw = ImageDraw.Draw(img)
        h, w = rgb.shape[:2]
        for x, y in lm[:, :2] * (size / max(h, w)):
            draw.ellipse((x - 1, y - 1, x + 1, y + 1), fill=(120, 230, 140))
    return np.asarray(img)


def figure(rows: list[tuple[str, list[dict[str, Any]], list[np.ndarray], list[np.ndarray]]], size: int) -> np.ndarray:
    """Rows of (performer | head) pairs with a caption under each pair."""
    from PIL import Image, ImageDraw

    cols = max(len(r[1]) for r in rows)
    gap = 8
    pair_w = 2 * size + 2
    canvas = Image.new("RGB", (cols * pair_w + (cols - 1) * gap, len(rows) * (size + CAPTION) + (len(rows) - 1) * gap),
                       "white")
    draw = ImageDraw.Draw(canvas)
    for r, (label, entries, sources, heads) in enumerate(rows):
        y = r * (size + CAPTION + gap)
        for c, (e, src, hd) in enumerate(zip(entries, sources, heads, strict=True)):
            x = c * (pair_w + gap)
            canvas.paste(Image.fromarray(src), (x, y))
            canvas.paste(Image.fromarray(hd), (x + size + 2, y))
            z = e["latents"] or {}
            text = f"{label} #{e['frame']}: " + ("no face" if not e["face"] else "  ".join(
                f"{k} {', '.join(f'{v:+.1f}' for v in vals[:2])}" for k, vals in z.items()))
            draw.text((x + 4, y + size + 5), text, fill="black")
    return np.asarray(canvas)


def main(argv: list[str] | None = None) -> int:
    from PIL import Image

    from facerig.errors import FacerigError
    from facerig.head import demo_head_path

    p = argparse.ArgumentParser(prog="python -m facerig.tools.capture_figure", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--head", type=Path, help="head folder (default the built-in demo head)")
    p.add_argument("--mode", choices=("landmarks", "encoder"), default="landmarks")
    p.add_argument("--clip", type=Path, action="append", required=True, help="a performer's clip (one row each)")
    p.add_argument("--frames", action=_PerClip, help="comma-separated frame numbers of the --clip before it")
    p.add_argument("--source", choices=("pixels", "landmarks"), action=_PerClip,
                   help="the --clip before it shown as the frame's pixels or only its landmarks (default pixels)")
    p.add_argument("--calibrate-s", type=float, default=2.0, help="each clip's calibration window (default 2 s)")
    p.add_argument("--size", type=int, default=256, help="panel size in pixels (default 256)")
    args = p.parse_args(argv)
    frames = [(args.frames or {}).get(k, "30,60,90") for k in range(len(args.clip))]
    sources = [(args.source or {}).get(k, "pixels") for k in range(len(args.clip))]
    head = args.head or demo_head_path()
    rows = []
    try:
        for clip, fr, source in zip(args.clip, frames, sources, strict=True):
            chosen = [int(x) for x in fr.split(",") if x.strip()]
            entries = drive(head, clip, chosen, args.mode, args.calibrate_s)
            heads = render_row(head, entries, args.size)
            panels = [source_panel(e, landmark_drawing(e["rgb"], args.size) if source == "landmarks" else None,
                                   args.size, source) for e in entries]
            rows.append((clip.stem, entries, panels, heads))
    except (FacerigError, ValueError) as exc:
        print(f"capture_figure: {exc}", file=sys.stderr)
        return 1
    args.out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(figure(rows, args.size)).save(args.out, optimize=True)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
