"""``facerig eval HEAD DATASET --json FILE [--figures DIR] [--compare HEAD2 ...]`` (SPEC §1, §6).

The work is in :mod:`facerig.models.evaluation`.  Errors are :class:`~facerig.errors.FacerigError` (one line).

``--json FILE`` gets HEAD's results in the shape of SPEC §1.  Each ``--compare`` head is evaluated on
the same dataset: its results go to ``FILE`` with ``.compareK`` before the suffix (K = 1, 2, ...), its
rows into the printed table, and its model into the interpolation figures (one row per head).
Beside SPEC §6's four metrics each region gets the sharpness ratio and score per split and the
interpolation score (of training frames), defined in :mod:`facerig.models.evaluation` and docs/models.md.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from facerig.errors import FacerigError


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "eval", help="metrics (geometry MAD, texture MAE, PSNR, SSIM, sharpness, interpolation) of a head's "
                     "region models on a dataset",
        description="Reconstruct every train and val frame of DATASET through HEAD's region models (encode, "
                    "then decode) and report per region the geometry MAD in metres, the texture MAE, PSNR and "
                    "SSIM of RGB in [0, 1], beside the paper's values, and the mean patch's MAE (the floor to "
                    "beat). Sharpness: the reconstructions' mean gradient magnitude over the frames' (1.0 is as "
                    "sharp; the score is |ratio - 1|). Interpolation score: decodes on the straight latent line "
                    "between closed and open training frames (4 pairs, 9 points), the mean MAE of the points "
                    "between the ends to their nearest training patch (lower: fewer invented, ghosted patches). "
                    "--figures draws the latent preview grids (-4..+4), closed-to-open interpolations, the "
                    "interpolations' nearest training patches and a sharpness chart; --compare adds heads (one "
                    "per model) to the table and to the figures.")
    p.add_argument("head", type=Path, metavar="HEAD", help="head folder with trained region models")
    p.add_argument("dataset", type=Path, metavar="DATASET", help="the dataset (facerig prepare) the head was trained on")
    p.add_argument("--json", required=True, type=Path, metavar="FILE", help="write HEAD's metrics here (SPEC §1)")
    p.add_argument("--figures", type=Path, metavar="DIR", help="write PNG figures into DIR")
    p.add_argument("--compare", nargs="+", type=Path, default=[], metavar="HEAD2",
                   help="more heads to evaluate on the same dataset (e.g. one per model)")
    return p


def compare_path(json_file: Path, k: int) -> Path:
    """Where the K-th ``--compare`` head's results go: ``FILE.compareK.json`` style."""
    return json_file.with_name(f"{json_file.stem}.compare{k}{json_file.suffix or '.json'}")


def _write_json(path: Path, data: dict) -> None:
    try:
        text = json.dumps(data, indent=2, allow_nan=False) + "\n"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(text)
        tmp.replace(path)
    except OSError as exc:
        raise FacerigError(f"--json: cannot write {path} ({exc.strerror or exc})") from None


def run(args: argparse.Namespace, registry=None) -> int:
    from facerig.models.evaluation import evaluate, figures, format_table

    heads = [args.head, *args.compare]
    for h in heads:
        if not h.exists():
            raise FacerigError(f"{h}: no such head folder")
    if not args.dataset.is_dir():
        raise FacerigError(f"{args.dataset}: no such dataset folder")
    rows = []
    for k, h in enumerate(heads):
        res = evaluate(h, args.dataset, registry=registry)
        _write_json(args.json if k == 0 else compare_path(args.json, k), res)
        rows.append((h.name if len(heads) > 1 else "", res))
    print(format_table(rows))
    print(f"metrics: {args.json}" + "".join(f", {compare_path(args.json, k)}" for k in range(1, len(heads))))
    if args.figures is not None:
        try:
            written = figures(heads, args.dataset, args.figures, registry=registry, results=[r for _, r in rows])
        except OSError as exc:
            raise FacerigError(f"--figures: cannot write into {args.figures} ({exc.strerror or exc})") from None
        print(f"figures: {len(written)} PNG in {args.figures}")
    return 0
