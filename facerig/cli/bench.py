"""``facerig bench [--json FILE] [--device cpu|cuda] [--head DIR] ...`` (SPEC §1, §7).

The work is in :mod:`facerig.runtime.bench`; this module only parses flags and prints.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from facerig.cli.argtypes import positive_float, positive_int
from facerig.errors import FacerigError


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "bench", help="performance benchmark: the full pipeline against the naive one, in one run",
        description="Serve a head through the real server (ZeroMQ control in, ZeroMQ frames out to a "
                    "subscriber), unpaced, first with the full pipeline (latent grids, DST Poisson baked in, "
                    "Laplacian mesh blending, prepare and render overlapped), then with the naive reference "
                    "(full fp32 decode and sparse Poisson solve every frame, no cache, no overlap). Each "
                    "runs a stream (both regions changing every frame: fps as the subscriber received it, "
                    "latency from each message's own send stamp to the first received frame showing it), "
                    "then steps (one change after a quiet period, to the first frame showing it). Prints a "
                    "table; --json writes the SPEC section 7 fields. Without --head the head is the "
                    "paper-sized benchmark head (1024 texture, eyes 360x100, mouth 470x380, VAEs of the "
                    "paper preset with seeded random weights: its error figures say nothing about a face).")
    p.add_argument("--json", type=Path, metavar="FILE", help="write the results as JSON")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="where the region models decode")
    p.add_argument("--head", type=Path, metavar="DIR", help="benchmark this head instead (its own region models)")
    p.add_argument("--frames", type=positive_int, default=300, help="frames of the full pipeline (default 300)")
    p.add_argument("--naive-frames", type=positive_int, default=20,
                   help="frames of the naive pipeline (default 20: it is slow)")
    p.add_argument("--steps", type=positive_int, default=25,
                   help="step changes of the full pipeline, each after --quiet seconds of silence (default 25)")
    p.add_argument("--naive-steps", type=positive_int, default=10, help="step changes of the naive one (default 10)")
    p.add_argument("--quiet", type=positive_float, default=1.0, metavar="SECONDS",
                   help="silence before each step (default 1)")
    p.add_argument("--grid-cells", type=positive_int, default=17, help="latent grid points per axis (default 17)")
    p.add_argument("--torch-threads", type=positive_int, default=1, help="torch threads for decoding (default 1)")
    p.add_argument("--gl-threads", type=int, default=0, help="llvmpipe threads (LP_NUM_THREADS); 0 = Mesa's default")
    p.add_argument("--no-quality", action="store_true", help="skip the section that measures each speed-up's error")
    return p


def run(args: argparse.Namespace) -> int:
    from facerig.runtime import bench

    if args.head is not None and not (args.head / "head.toml").is_file():
        raise FacerigError(f"--head {args.head}: no head.toml there")
    if not 2 <= args.grid_cells <= 129:
        raise FacerigError("--grid-cells: need 2 to 129")
    if args.json is not None:
        from facerig.cli.argtypes import check_writable

        check_writable(args.json, "--json")  # before the run, not after it
    logging.getLogger("facerig.runtime.server").setLevel(logging.WARNING)  # no per-second status lines here
    logging.getLogger("facerig_controllers").setLevel(logging.WARNING)  # nor a "bound" line per pipeline
    try:
        result = bench.bench(args.head, frames=args.frames, naive_frames=args.naive_frames, device=args.device,
                             grid_cells=args.grid_cells, with_quality=not args.no_quality,
                             options={"torch_threads": args.torch_threads, "gl_threads": args.gl_threads},
                             steps=args.steps, naive_steps=args.naive_steps, quiet_s=args.quiet)
    except RuntimeError as exc:
        raise FacerigError(str(exc)) from None
    print(bench.table(result))
    if args.json is not None:
        bench.write_json(result, args.json)
        print(f"wrote {args.json}")
    return 0
