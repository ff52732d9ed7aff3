"""``facerig prepare VIDEO... --out DATASET``: the capture pipeline (SPEC §1), around
:mod:`facerig.capture.prepare`."""

from __future__ import annotations

import argparse

from facerig.cli.argtypes import positive_int


def add_parser(subparsers) -> argparse.ArgumentParser:
    pr = subparsers.add_parser(
        "prepare", help="capture pipeline: videos of one performer -> head and region datasets",
        description="Track a performer's face in one or more videos (several videos are several takes), fit the "
                    "template, extract textures and write a dataset: DATASET/head/, per-region arrays, "
                    "manifest.json, report.json and figures. Resumable: run it again to continue where it stopped.")
    pr.add_argument("videos", nargs="+", metavar="VIDEO")
    pr.add_argument("--out", required=True, metavar="DATASET", help="dataset folder (created or resumed)")
    pr.add_argument("--rig", metavar="FILE", help="camera calibration (TOML) for synchronised multi-view takes")
    pr.add_argument("--regions", metavar="FILE", help="region rectangles (default configs/regions.toml)")
    pr.add_argument("--texture-size", type=positive_int, default=512, help="texture width = height (default 512)")
    pr.add_argument("--max-frames", type=positive_int, help="use at most N frames per video (quick runs)")
    return pr


def run(args: argparse.Namespace) -> int:
    from facerig.capture.facemesh import require_capture

    require_capture()  # a missing capture dependency is one line before any work
    from facerig.capture.prepare import run_cli

    return run_cli(args.videos, args.out, args.rig, args.regions, args.texture_size, args.max_frames)
