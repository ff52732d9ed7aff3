"""``facerig encode HEAD VIDEO --out FILE``: the command around :func:`facerig.models.encode.encode_video`.

Importing this module is light (argparse only); capture and the models are imported when it runs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from facerig.cli.argtypes import positive_int


def _fov(value: str) -> float:
    try:
        x = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected degrees, got {value!r}") from None
    if not 1.0 <= x <= 170.0:
        raise argparse.ArgumentTypeError(f"expected 1..170 degrees, got {value!r}")
    return x


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "encode", help="encode a captured video into a parameter track (latents per frame)",
        description="Track the face in VIDEO with HEAD's mesh and deformation basis, unwrap each region's "
                    "texture patch, and encode patch and vertices with the region's model. Writes one "
                    "control object per frame: JSON Lines (.jsonl) {\"t\", REGION: [...], \"tracked\"} or CSV "
                    "(.csv) t,REGION.0,...,tracked. Untracked frames repeat the previous latents and are marked "
                    "tracked false.")
    p.add_argument("head", type=Path, metavar="HEAD", help="head folder with trained region models")
    p.add_argument("video", type=Path, metavar="VIDEO", help="video file of the head's performer")
    p.add_argument("--out", required=True, type=Path, metavar="FILE", help="track file (.jsonl or .csv)")
    p.add_argument("--fov", type=_fov, metavar="DEG",
                   help="assumed vertical field of view of the camera (default: what prepare assumes, 30)")
    p.add_argument("--max-frames", type=positive_int, help="encode at most N frames")
    return p


def run(args: argparse.Namespace, registry=None) -> int:
    from facerig.capture.facemesh import require_capture

    require_capture()  # before the models load and a progress bar starts
    from facerig.errors import FacerigError
    from facerig.models.encode import encode_video
    from facerig.wire.track import TrackError, track_format

    try:
        track_format(args.out)  # refuse a bad extension before any work
    except TrackError as exc:
        raise FacerigError(f"--out: {exc}") from None
    fov = {} if args.fov is None else {"fov_y_deg": args.fov}
    summary = encode_video(args.head, args.video, args.out, registry=registry, max_frames=args.max_frames,
                           progress=True, **fov)
    print(f"{summary['frames']} frames ({summary['tracked']} tracked) -> {summary['out']}")
    return 0
