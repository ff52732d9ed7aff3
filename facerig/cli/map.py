"""``facerig map DATASET --head HEAD``: fit the head's ARKit coefficient <-> latent mapping on its dataset
(:mod:`facerig.models.arkit_fit`).  Importing this module is light (argparse only)."""

from __future__ import annotations

import argparse
from pathlib import Path

from facerig.cli.argtypes import positive_float


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "map", help="fit a head's ARKit mapping on its dataset (for --capture-mode landmarks, VMC, Live Link)",
        description="For every tracked frame of DATASET (as facerig prepare wrote it), estimate the ARKit "
                    "coefficients the landmarks capture mode would from its FaceMesh landmarks, and encode its "
                    "patches with HEAD's region models; fit both directions of the mapping per region and write "
                    "HEAD/arkit_mapping.json (used by --capture-mode landmarks, VMC and Live Link in and out).")
    p.add_argument("dataset", type=Path, metavar="DATASET", help="dataset folder of the head's performer")
    p.add_argument("--head", required=True, type=Path, help="head folder with trained region models")
    p.add_argument("--ridge", type=positive_float, default=1e-3, help="ridge penalty (default 0.001)")
    p.add_argument("--affine", action="store_true",
                   help="affine maps only (default: each coefficient -> latent map gets a radial-basis correction "
                        "where cross-validation over stretches of the clip says it helps)")
    p.add_argument("--all-inputs", action="store_true",
                   help="fit each region's latents on every supported coefficient (default: on its own part of the "
                        "face's only, so a blink does not move the mouth)")
    p.add_argument("--frames", choices=("all", "train"), default="all",
                   help="fit on all tracked frames (default) or the train split only (to measure on the val frames)")
    return p


def run(args: argparse.Namespace, registry=None) -> int:
    from facerig.models.arkit_fit import fit_head_mapping

    mapping = fit_head_mapping(args.dataset, args.head, registry=registry, ridge=args.ridge, frames=args.frames,
                               kernel=not args.affine, all_inputs=args.all_inputs)
    for region, rep in mapping.fit.get("regions", {}).items():
        r2 = rep.get("to_latents_r2", [])
        m = mapping.regions.get(region)
        n_in = len(m.inputs) if m is not None and m.to_latents is not None else 0
        print(f"{region}: {n_in} coefficients -> latents R^2 {', '.join(f'{v:.2f}' for v in r2[:6])}"
              f"{' ...' if len(r2) > 6 else ''}; {len(rep.get('to_coefficients_r2', {}))} coefficients out"
              f"{_kernel_note(rep.get('kernel'))}")
    print(f"{mapping.fit['samples']} frames -> {mapping.source}")
    return 0


def _kernel_note(rep: dict | None) -> str:
    """How the radial-basis correction went: its cross-validated R^2 against the affine map's."""
    if not rep:
        return ""
    if "cv_r2_kernel" not in rep:
        return f"; no kernel ({rep.get('kernel')})"
    used = "kernel" not in rep
    return (f"; {'with' if used else 'no'} kernel (cross-validated R^2 {rep['cv_r2_kernel']:.2f} against the affine "
            f"map's {rep['cv_r2_affine']:.2f})")
