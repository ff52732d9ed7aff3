"""``facerig distill DATASET --head HEAD``: train the head's live encoders (:mod:`facerig.models.distill`)
for ``facerig serve --capture --capture-mode encoder``.  Importing this module is light (argparse only)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from facerig.cli.argtypes import positive_int

STEPS = 3000  # facerig.models.distill.DEFAULT_STEPS (that module imports torch; tests keep the two equal)


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "distill", help="train small live encoders that imitate a head's region encoders (fast live capture)",
        description="For each region of HEAD, train a small network that maps every STRIDE-th texel of the "
                    "region's patch and its vertices to the latents the region model's own encoder gives the "
                    "full patch, on DATASET (the head's own, as facerig prepare wrote it). Writes "
                    "HEAD/live/REGION/; the live capture's encoder mode uses it (capture.encoder = auto). The "
                    "error against the full encoder on the dataset's validation frames is printed and stored.")
    p.add_argument("dataset", type=Path, metavar="DATASET", help="the head's dataset folder")
    p.add_argument("--head", required=True, type=Path, help="head folder with trained region models")
    p.add_argument("--region", action="append", help="region to distil (repeatable; default all)")
    p.add_argument("--stride", type=positive_int, default=4,
                   help="sample every STRIDE-th texel in rows and columns (default 4: 1/16 of the texels)")
    p.add_argument("--steps", type=positive_int, default=STEPS,
                   help=f"training steps per region (default {STEPS})")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the fit reports as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def run(args: argparse.Namespace, registry=None) -> int:
    from facerig.models.distill import distill_head

    reports = distill_head(args.dataset, args.head, regions=args.region, stride=args.stride, steps=args.steps,
                           seed=args.seed, registry=registry, progress=not args.quiet)
    if args.json:
        print(json.dumps(reports, indent=1))
        return 0
    for region, fit in reports.items():
        val = fit["val"]
        print(f"{region}: {fit['texels'][1]} of {fit['texels'][0]} texels; against the full encoder on "
              f"{fit['val_frames']} val frames: r {', '.join(f'{r:.3f}' for r in val['correlation'][:6])}, "
              f"RMSE/std {', '.join(f'{r:.3f}' for r in val['rmse_over_std'][:6])} ({fit['seconds']:.0f} s)")
    print(f"wrote {Path(args.head) / 'live'}")
    return 0
