"""``facerig train DATASET --region NAME --model PLUGIN --out HEAD``: the command around
:func:`facerig.models.training.train_region`.  Importing this module is light (argparse only); torch is
imported when the command runs."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from facerig.cli.argtypes import positive_int
from facerig.errors import FacerigError

HELP = "train one region model on a prepared dataset into a head folder"
DESCRIPTION = (
    "Train region NAME of DATASET (written by facerig prepare) with region plugin PLUGIN and write it into "
    "the head folder HEAD (created from DATASET/head/ when missing): HEAD/regions/NAME/ (config.json + "
    "model.safetensors, atomically) and NAME's entry in HEAD/head.toml; other regions are left as they are. "
    "Any installed region plugin that implements the training hook (RegionModel.from_training) can be "
    "trained. pca and gplvm are fitted in one step (pca: 20 components, as the paper's baseline; --preset, "
    "--epochs and --resume do not apply); vae trains the paper's network with a checkpoint after every "
    "epoch in HEAD/.train/NAME/ (--resume continues it) and a loss curve in HEAD/regions/NAME/loss.png. "
    "vae without --preset: 'cpu' on the CPU (about 2,500 steps: 10-15 minutes per region on 2 cores), "
    "'paper' on CUDA (the paper's settings: ~9.6 M parameters, batch 4, 100 epochs, the adversarial term, "
    "bfloat16 autocast). "
    "For several GPUs or nodes, launch it with torchrun: torchrun --nproc_per_node N -m facerig train ..."
)


def _seed(value: str) -> int:
    try:
        n = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {value!r}") from None
    if not 0 <= n < 2**32:
        raise argparse.ArgumentTypeError(f"expected an integer in 0..2^32-1, got {value!r}")
    return n


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``train`` on an argparse subparsers object; returns its parser."""
    p = subparsers.add_parser("train", help=HELP, description=DESCRIPTION)
    p.add_argument("dataset", type=Path, metavar="DATASET", help="dataset folder written by facerig prepare")
    p.add_argument("--region", required=True, metavar="NAME", help="region to train (e.g. eyes, mouth)")
    p.add_argument("--model", required=True, metavar="PLUGIN", help="region model plugin (vae, pca, gplvm, ...)")
    p.add_argument("--out", required=True, type=Path, metavar="HEAD", help="head folder to write into")
    p.add_argument("--preset", metavar="NAME",
                   help="training preset of the plugin (vae: paper, cpu, tiny; default cpu on CPU, paper on CUDA); "
                        "plugins without presets ignore it with a warning")
    p.add_argument("--epochs", type=positive_int, metavar="N",
                   help="override the preset's number of epochs (plugins trained in epochs)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="where to train (default cpu)")
    p.add_argument("--resume", action="store_true", help="continue from HEAD/.train/NAME/checkpoint.safetensors")
    p.add_argument("--seed", type=_seed, metavar="N", help="random seed (vae: default 0, or the checkpoint's)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", type=Path, metavar="FILE", help="also write the run's summary as JSON")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run the command; user errors raise FacerigError with one clear line."""
    from facerig.models.training import train_region

    if not Path(args.dataset).is_dir():
        raise FacerigError(f"{args.dataset}: no such dataset folder")
    summary = train_region(args.dataset, args.region, args.model, args.out, preset=args.preset,
                           epochs=args.epochs, device=args.device, resume=args.resume, seed=args.seed,
                           progress=not getattr(args, "no_progress", False))
    if not summary:  # a non-zero rank under torchrun
        return 0
    for line in describe(summary):
        print(line)
    if getattr(args, "json", None):
        try:
            Path(args.json).write_text(json.dumps(summary, indent=1) + "\n")
        except OSError as exc:
            raise FacerigError(f"--json {args.json}: cannot write ({exc.strerror or exc})") from None
    return 0


def describe(summary: dict) -> list[str]:
    """A few human lines about a finished run."""
    about = []  # what a plugin reported: only some train in epochs, have presets or count parameters
    if summary.get("preset"):
        about.append(f"preset {summary['preset']}")
    if summary.get("parameters"):
        about.append(f"{summary['parameters'] / 1e6:.2f} M parameters")
    lines = [f"trained {summary['region']} with {summary['plugin']}" + (f" ({', '.join(about)})" if about else "")
             + f" -> {summary['model']}"]
    epoch_keys = ("epochs_run", "steps_per_epoch", "seconds_per_step", "seconds_per_epoch", "device")
    if all(summary.get(k) is not None for k in epoch_keys):
        lines.append(f"  {summary['epochs_run']} epochs x {summary['steps_per_epoch']} steps in "
                     f"{summary['seconds']:.1f} s ({summary['seconds_per_step']:.3f} s/step, "
                     f"{summary['seconds_per_epoch']:.1f} s/epoch) on {summary['device']}"
                     + (f" x {summary['world_size']} processes" if summary.get("world_size", 1) > 1 else ""))
    for split, m in (summary.get("metrics") or {}).items():
        if m:
            lines.append(f"  {split}: texture MAE {m['texture_mae']:.4f}, geometry MAD {m['geometry_mad_m']:.6f} m")
    if summary.get("loss_png"):
        lines.append(f"  loss curve: {summary['loss_png']}")
    return lines
