"""``facerig render [--head DIR] --track FILE --out PATH``: a parameter track to a video, PNG frames, an
OBJ sequence or an animated glTF binary (SPEC §1), through :mod:`facerig.runtime.offline`."""

from __future__ import annotations

import argparse
from pathlib import Path

from facerig.cli.argtypes import positive_float, positive_int, size

DESCRIPTION = (
    "Render a parameter track (JSON Lines or CSV as SPEC §1 says; a take from a show folder is one) with a "
    "head, offline, as fast as it goes. The output kind follows --out: a .mp4, .mkv or .ts file is H.264 "
    "video (frames resampled to --fps, latents interpolated between the track's frames); a folder (an "
    "existing one or a path ending in /) gets PNG frames frame_00000.png, ... (a pattern such as "
    "shot_%%04d.png names them); a pattern such as mesh_%%04d.obj writes an OBJ sequence with UVs, an MTL and "
    "the texture; a .glb is glTF 2.0 binary with the head mesh, its texture and the animation at the "
    "track's own times as morph targets. Frame numbers count from 0.")


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("render", help="render a parameter track to video, PNG frames, OBJ meshes or .glb",
                              description=DESCRIPTION)
    p.add_argument("--head", type=Path, metavar="DIR", help="head folder (default: the built-in demo head)")
    p.add_argument("--track", required=True, type=Path, metavar="FILE", help="parameter track (.jsonl or .csv)")
    # A str, not a Path: a trailing / (a folder of PNG frames) must survive.
    p.add_argument("--out", required=True, metavar="PATH",
                   help="out.mp4 | out.mkv | out.ts | out.glb | FOLDER/ | mesh_%%04d.obj | frame_%%05d.png")
    p.add_argument("--size", type=size, default=(512, 512), metavar="WxH", help="frame size (default 512x512)")
    p.add_argument("--fps", type=positive_float,
                   help="output frame rate, and the spacing of a track without t (default: a take's own fps, else 30)")
    p.add_argument("--smoothing", type=float, default=0.0, metavar="SECONDS",
                   help="One Euro smoothing time constant as serve's (default 0: the track's values as they are)")
    p.add_argument("--decode", choices=("grid", "exact"), default="grid",
                   help="grid: the latent-grid cache as serve uses (built once per head, then read from the "
                        "cache); exact: decode every frame with the model (default grid)")
    p.add_argument("--crf", type=int, default=18, help="video: x264 quality, 0 (lossless) .. 51 (default 18)")
    p.add_argument("--preset", default="medium", help="video: x264 preset, ultrafast .. veryslow (default medium)")
    p.add_argument("--obj-textures", choices=("static", "per-frame"), default="static",
                   help="OBJ: one texture of the neutral face (default), or each frame's own texture and MTL")
    p.add_argument("--morph-error", type=positive_float, default=0.1, metavar="MM",
                   help=".glb: the largest vertex error the morph targets may leave, in millimetres (default 0.1)")
    p.add_argument("--max-targets", type=positive_int, default=32, metavar="K",
                   help=".glb: at most K morph targets (default 32)")
    p.add_argument("--plate", default="none", metavar="FILE",
                   help="video and PNG frames: render over this background plate at the head's camera, the face's "
                        "border feathered into it; 'head' for the head's own plate (default none)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def run(args: argparse.Namespace) -> int:
    import logging

    from facerig.runtime.offline import OfflineOptions, render

    options = OfflineOptions(
        size=args.size, fps=args.fps, smoothing=args.smoothing, decode=args.decode, crf=args.crf,
        preset=args.preset, obj_textures=args.obj_textures, morph_tolerance_m=args.morph_error * 1e-3,
        max_targets=args.max_targets, progress=not args.no_progress, plate=args.plate)
    result = render(args.track, args.out, args.head, options,
                    on_start=lambda rt: logging.getLogger("facerig").info(
                        "rendering %s with head %r at %dx%d; GL: %s", args.track, rt.head.spec.name,
                        *args.size, rt.gl_renderer))
    print(f"render: {result.summary()}")
    return 0
