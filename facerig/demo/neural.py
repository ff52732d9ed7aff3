"""Train the demo head's neural region models (the paper's VAE) from its virtual capture.

    python -m facerig.demo.build --out facerig/data/demo_head --dataset /tmp/demo_ds
    python -m facerig.demo.neural --dataset /tmp/demo_ds --head facerig/data/demo_head

The first command rebuilds the demo head (PCA regions) and writes the virtual-capture dataset; this one
trains a VAE per region with ``facerig train``'s machinery in a scratch copy of the head (checkpoints
stay out of the package), rotates each model's latents so that the axes mean what the demo documents
(eyes: x gaze, y openness; mouth: x smile, y opening: the same orthogonal Procrustes fit as the PCA
models'), and installs the model folders and the region entries into the head.  The VAEs' large weight
tensors are stored as float16 (``store_float16``), which keeps the demo head within SPEC §3's 20 MB and
moved no ``facerig eval`` figure by more than 4e-4.  The PCA models stay beside them under
``regions/NAME_pca`` (switch back by editing head.toml).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

REGIONS = ("eyes", "mouth")


def train_demo_vae(dataset: Path, head: Path, preset: str = "cpu-conv", epochs: int | None = None,
                   progress: bool = True) -> dict[str, dict]:
    """Train, orient and install the VAEs; returns each region's training summary."""
    from facerig.capture.dataset import load_region_frames
    from facerig.config import dump_toml, read_toml
    from facerig.demo.build import orient_latents
    from facerig.models.training import train_region
    from facerig.registry import REGIONS as GROUP
    from facerig.registry import Registry

    dataset, head = Path(dataset), Path(head)
    targets = json.loads((dataset / "params.json").read_text())["targets"]
    summaries = {}
    with tempfile.TemporaryDirectory(prefix="facerig-demo-vae-") as tmp:
        scratch = Path(tmp) / "head"
        for region in REGIONS:
            summaries[region] = train_region(dataset, region, "vae", scratch, preset=preset, epochs=epochs,
                                             progress=progress)
        vae = Registry().get(GROUP, "vae")
        for region in REGIONS:
            model = vae.load(scratch / "regions" / region)
            frames = load_region_frames(dataset, region, "train")
            t = np.asarray(targets[region], np.float64)[frames["frame"]]
            orient_latents(model, frames["patches"], frames["vertices"], t)
            model.store_float16 = True  # half the file: the demo head must stay within 20 MB (SPEC §3)
            model.save(scratch / "regions" / region)
        # Install: the PCA models move aside, the VAEs take the regions' names.
        table = read_toml(head / "head.toml")
        for entry in table.get("regions", []):
            name = entry["name"]
            if entry.get("plugin") == "pca" and name in REGIONS:
                dst = head / "regions" / f"{name}_pca"
                shutil.rmtree(dst, ignore_errors=True)
                shutil.move(str(head / "regions" / name), dst)
            if name in REGIONS:
                shutil.rmtree(head / "regions" / name, ignore_errors=True)
                shutil.copytree(scratch / "regions" / name, head / "regions" / name,
                                ignore=shutil.ignore_patterns("loss.png"))
                entry["plugin"] = "vae"
                entry["path"] = f"regions/{name}"
        (head / "head.toml").write_text(dump_toml(table))
    return summaries


def main(argv: Sequence[str] | None = None) -> int:
    import os

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    p = argparse.ArgumentParser(prog="python -m facerig.demo.neural", description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", type=Path, required=True, help="the virtual-capture dataset (facerig.demo.build --dataset)")
    p.add_argument("--head", type=Path, required=True, help="the demo head folder to install the VAEs into")
    p.add_argument("--preset", default="cpu-conv", help="VAE preset (default cpu-conv: the committed demo head's network)")
    p.add_argument("--epochs", type=int, help="override the preset's epochs")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    args = p.parse_args(argv)
    start = time.perf_counter()
    try:
        out = train_demo_vae(args.dataset, args.head, args.preset, args.epochs, progress=not args.quiet)
    except Exception as exc:  # a build tool: say what failed in one line
        print(f"facerig.demo.neural: {exc}", file=sys.stderr)
        return 1
    for region, s in out.items():
        print(f"{region}: {json.dumps({k: v for k, v in s.items() if k in ('train', 'val', 'seconds')})}")
    print(f"installed into {args.head} in {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
