"""``python -m facerig.demo.mapping [--head DIR]``: fit the demo head's ARKit mapping on its own renders.

``facerig map`` fits a captured head's mapping on its dataset, where every frame's FaceMesh landmarks and
latents are known.  The demo head has no captured frames with landmarks, but the same pairs can be made:
each region's latents over a grid (the other region neutral) are rendered through the head's own camera,
FaceMesh finds the landmarks of each render, and :func:`facerig.capture.expressions.landmark_features`
turns them into the features the ``landmarks`` capture mode reads.  The neutral render (all latents 0)
is the calibration's neutral, the renders' 1st to 99th percentiles its range, as for a performer.  Both
directions are then fitted by :func:`facerig.wire.arkit_map.fit_mapping` and written to
``HEAD/arkit_mapping.json``, which ``--capture-mode landmarks``, VMC and Live Link read.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np


def grid_samples(head_dir: Path, grid: int = 7, size: int = 512, progress: bool = True) -> dict[str, Any]:
    """Render each region's latent grid (the others at 0); the features of each render and its latents."""
    from tqdm import tqdm

    from facerig.capture.expressions import landmark_features
    from facerig.capture.facemesh import facemesh_landmarks
    from facerig.head import load_head
    from facerig.runtime.offline import OfflineRuntime

    head = load_head(head_dir)
    reference = head.vertices.astype(np.float64)
    feats, lat = [], []
    with OfflineRuntime(head, (size, size), decode="exact") as rt:
        dims = rt.region_dims
        zero = {r: [0.0] * d for r, d in dims.items()}
        jobs = [dict(zero)]  # the neutral first: the calibration's neutral
        for region, d in dims.items():
            values = np.linspace(-3.0, 3.0, grid)
            for a in values:
                for b in values if d > 1 else [0.0]:
                    z = dict(zero)
                    z[region] = [float(a), float(b)] + [0.0] * (d - 2) if d > 1 else [float(a)]
                    jobs.append(z)
        for k, z in enumerate(tqdm(jobs, desc="demo mapping renders", disable=not progress, unit="render")):
            pixels = rt.render(z, float(k)).pixels
            try:
                lm = facemesh_landmarks(np.ascontiguousarray(pixels))
            except RuntimeError:
                continue  # FaceMesh found no face in this render: left out
            feats.append(landmark_features(lm, reference))
            lat.append(z)
    if not lat or any(v != 0.0 for vals in lat[0].values() for v in vals):
        raise RuntimeError("FaceMesh found no face in the demo head's neutral render")
    return {"features": np.array(feats), "latents": {r: np.array([z[r] for z in lat]) for r in lat[0]}}


#: The demo's regions by their own part of the face: its eye renders move no brows, and its mouth opening
#: also spreads the corners, which reads as a smile, so a fit on every coefficient turns a performer's smile
#: into the opposite.
DEMO_AREAS = {"eyes": ("eye",), "mouth": ("jaw", "mouth")}


def fit_demo_mapping(head_dir: Path, grid: int = 7, size: int = 512, progress: bool = True) -> Any:
    from facerig.control.calibration import SUPPORTED, calibrate
    from facerig.wire.arkit_map import FILE_NAME, ArkitMapping, fit_mapping, region_inputs, save_mapping

    s = grid_samples(head_dir, grid, size, progress)
    cal = calibrate(s["features"], neutral_frames=1)
    coefficients = np.array([cal.coefficients(f) for f in s["features"]])
    fitted = fit_mapping(coefficients, s["latents"], inputs={r: region_inputs(r, SUPPORTED, DEMO_AREAS) for r in s["latents"]})
    fit = {**fitted.fit, "dataset": f"python -m facerig.demo.mapping: {grid}x{grid} renders per region at {size} px",
           "calibration": cal.to_json(),
           "inputs": "landmark-estimated ARKit coefficients (facerig.control.calibration.SUPPORTED)"}
    mapping = ArkitMapping(fitted.regions, source=str(Path(head_dir) / FILE_NAME), fit=fit)
    save_mapping(mapping, Path(head_dir) / FILE_NAME)
    return mapping


def main(argv: list[str] | None = None) -> int:
    from facerig.head import demo_head_path

    p = argparse.ArgumentParser(prog="python -m facerig.demo.mapping", description=__doc__.split("\n\n")[0])
    p.add_argument("--head", type=Path, help="head folder (default the built-in demo head)")
    p.add_argument("--grid", type=int, default=7, help="latent grid per region and axis (default 7)")
    p.add_argument("--size", type=int, default=512, help="render size (default 512)")
    args = p.parse_args(argv)
    mapping = fit_demo_mapping(args.head or demo_head_path(), args.grid, args.size)
    for region, rep in mapping.fit.get("regions", {}).items():
        print(f"{region}: coefficients -> latents R^2 {', '.join(f'{v:.2f}' for v in rep.get('to_latents_r2', []))}")
    print(f"{mapping.fit['samples']} renders -> {mapping.source}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
