"""The model campaign: prepare -> train (pca, gplvm, vae) -> eval on every clip of a folder, and one table.

    python -m facerig.models.campaign FOLDER --out OUT [--texture-size 512] [--clips d3,d10]
        [--datasets DIR] [--models pca,gplvm,vae] [--epochs N] [--preset NAME] [--min-vae-gain F]

FOLDER holds the clips (``*.mp4``, one performer each); a folder with no clip but dataset folders
(``facerig prepare``'s, with a manifest) is taken as the datasets themselves.  ``--clips`` picks clips by
stem or by the part after its last underscore (``d18`` for ``liveportrait_d18``).  Per clip, in OUT/CLIP/:

    dataset/                 facerig prepare's dataset (PrepareRun, as the capture campaign runs it), unless
                             --datasets DIR has a finished one at DIR/CLIP or DIR/SHORT at the same texture
                             size (read, never written)
    heads/MODEL/             one head per model, every region of the dataset trained into it
                             (facerig.models.training.train_region; --epochs/--preset go to the VAE only)
    train/MODEL_REGION.json  the training run's summary and options: the mark of a finished model
    eval/MODEL.json          facerig eval's results (the VAE head compared with the PCA and GPLVM heads)
    figures/                 facerig eval --figures for the three heads

and OUT/campaign.md (the tables), OUT/campaign.json (the same, and the settings), OUT/campaign.log (every
step, and the VAE's per-epoch losses).

Resumable: a step whose output is current is skipped.  A dataset is done when its report.json exists; a
model when its summary exists with the same options and its model folder is there (changing --epochs or
--preset retrains it); an interrupted training with a checkpoint started by the campaign with the same
preset is continued (``--resume``), and one that cannot be resumed is started afresh; an eval JSON is
current when it is newer than the head's models.  A clip that fails is logged and reported, and the
others go on; the exit status is 1 when any step failed, or when ``--min-vae-gain F`` is given and a
region's VAE val texture MAE is above ``(1 - F)`` times its mean patch's.

Judged (issue 10): a region is judged when its mean-patch val MAE is at least 0.015 (the region moves) and
its dataset has at least 150 tracked frames.  For every region the verdicts are computed: the VAE's val
texture MAE at most 1.25x PCA-20D's and at most 0.8x the mean patch's, its val sharpness score better
(lower) than PCA's and GPLVM's, its interpolation score better than PCA's; only judged regions count.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from facerig.errors import FacerigError
from facerig.models import training  # first: it sets OMP_WAIT_POLICY before anything imports torch

log = logging.getLogger("facerig.models.campaign")  # the same name when run with -m

MODELS = ("pca", "gplvm", "vae")
JUDGE_MIN_MEAN_PATCH = 0.015  # a region whose mean-patch val MAE is below this hardly moves
JUDGE_MIN_FRAMES = 150  # a clip shorter than this is too short to learn from
VAE_VS_PCA = 1.25  # the VAE's val texture MAE at most this times PCA-20D's
VAE_VS_MEAN = 0.8  # ... and at most this times the mean patch's
STEP_SPIKE = 10.0  # ... and no training step's loss above this times its epoch's median
_TRAIN_DIR, _EVAL_DIR, _FIG_DIR, _HEADS_DIR = "train", "eval", "figures", "heads"
VERDICTS_FIGURE = "campaign.png"  # OUT/: the checks per region (verdicts_figure)


@dataclass(frozen=True)
class Settings:
    """One campaign's options (the command line)."""

    out: Path
    texture_size: int = 512
    models: tuple[str, ...] = MODELS
    epochs: int | None = None  # the VAE's (None: its preset's)
    preset: str | None = None  # the VAE's (None: its default for the device)
    datasets: Path | None = None  # finished datasets to reuse, DIR/CLIP or DIR/SHORT
    min_vae_gain: float | None = None

    def options(self, model: str) -> dict[str, Any]:
        """What a trained model depends on beyond the dataset: the VAE's preset and epochs."""
        return {"preset": self.preset, "epochs": self.epochs} if model == "vae" else {}


@dataclass
class Clip:
    """A clip to run: its name (the folder under OUT), its video (None: a dataset given as is)."""

    name: str
    video: Path | None
    dataset: Path | None = None  # set once prepared or found


# -- clips and datasets -------------------------------------------------------------------------------------
def short_name(name: str) -> str:
    """``liveportrait_d18`` -> ``d18``: the part after the last underscore."""
    return name.rsplit("_", 1)[-1]


def find_clips(folder: Path, only: list[str] | None = None) -> list[Clip]:
    """The folder's clips (*.mp4), or its dataset folders when it has no clip; ``only`` picks by name or
    short name.  FacerigError when nothing is left."""
    videos = sorted(folder.glob("*.mp4"))
    if videos:
        clips = [Clip(v.stem, v) for v in videos]
    else:
        clips = [Clip(d.name, None, d) for d in sorted(folder.iterdir()) if (d / "manifest.json").is_file()] \
            if folder.is_dir() else []
    if not clips:
        raise FacerigError(f"{folder}: no .mp4 clips and no prepared datasets")
    if only:
        missing = [n for n in only if not any(n in (c.name, short_name(c.name)) for c in clips)]
        if missing:
            raise FacerigError(f"--clips: no clip {', '.join(missing)} in {folder} "
                               f"(there: {', '.join(c.name for c in clips)})")
        clips = [c for c in clips if c.name in only or short_name(c.name) in only]
    return clips


def _finished_dataset(path: Path, texture_size: int) -> str | None:
    """None when ``path`` is a finished dataset at ``texture_size``, else why not."""
    from facerig.capture.dataset import Manifest

    if not (path / "report.json").is_file():
        return "no report.json (not finished)"
    try:
        manifest = Manifest.load(path)
    except FacerigError as exc:
        return str(exc)
    if manifest.texture_size != texture_size:
        return f"texture {manifest.texture_size}, not {texture_size}"
    return None


def prepare(clip: Clip, st: Settings) -> Path:
    """The clip's dataset: given, reused from --datasets, already prepared, or prepared now."""
    if clip.video is None:  # FOLDER held the datasets
        why = _finished_dataset(clip.dataset, st.texture_size)
        if why:
            raise FacerigError(f"{clip.dataset}: cannot use this dataset: {why}")
        log.info("%s: dataset %s (given)", clip.name, clip.dataset)
        return clip.dataset
    if st.datasets is not None:
        for cand in dict.fromkeys([st.datasets / clip.name, st.datasets / short_name(clip.name)]):
            if cand.is_dir():
                why = _finished_dataset(cand, st.texture_size)
                if why is None:
                    log.info("%s: dataset %s (reused)", clip.name, cand)
                    return cand
                log.info("%s: not reusing %s: %s", clip.name, cand, why)
    out = st.out / clip.name / "dataset"
    if _finished_dataset(out, st.texture_size) is None:
        log.info("%s: dataset %s (done)", clip.name, out)
        return out
    from facerig.capture.prepare import PrepareOptions, PrepareRun

    log.info("%s: prepare %s -> %s (texture %d)", clip.name, clip.video, out, st.texture_size)
    t0 = time.perf_counter()
    report = PrepareRun([clip.video], out, options=PrepareOptions(texture_size=st.texture_size), progress=False).run()
    log.info("%s: prepared: %d/%d frames tracked, train %d / val %d, %.0f s", clip.name, report["frames_tracked"],
             report["frames_total"], report["train_frames"], report["val_frames"], time.perf_counter() - t0)
    return out


# -- training -----------------------------------------------------------------------------------------------
def train(clip: Clip, dataset: Path, model: str, region: str, st: Settings) -> dict[str, Any]:
    """Train ``model`` on ``region`` into OUT/CLIP/heads/MODEL unless it is done; returns its record
    (``options``, ``summary``)."""
    head = st.out / clip.name / _HEADS_DIR / model
    mark = st.out / clip.name / _TRAIN_DIR / f"{model}_{region}.json"
    started = mark.with_name(f"{mark.stem}.started.json")
    options = st.options(model)
    done = _read_json(mark)
    if done is not None and done.get("options") == options and (head / "regions" / region / "config.json").is_file():
        log.info("%s %s: %s done (%.0f s)", clip.name, region, model, done["summary"].get("seconds") or 0)
        return done
    checkpoint = head / training.TRAIN_DIR / region / training.CHECKPOINT_FILE
    before = _read_json(started)
    resume = checkpoint.is_file() and before is not None and before.get("options", {}).get("preset") == options.get(
        "preset")
    _write_json(started, {"options": options, "started": time.time()})
    log.info("%s %s: train %s%s%s", clip.name, region, model, f" {options}" if options else "",
             " (resuming its checkpoint)" if resume else "")
    kwargs = {"preset": options.get("preset"), "epochs": options.get("epochs"), "progress": False}
    try:
        summary = training.train_region(dataset, region, model, head, resume=resume, **kwargs)
    except FacerigError as exc:
        if not resume:
            raise
        log.warning("%s %s: %s: cannot resume (%s); starting afresh", clip.name, region, model, exc)
        summary = training.train_region(dataset, region, model, head, resume=False, **kwargs)
    summary.pop("history", None)  # per-epoch losses: in the log and the model's loss.png
    record = {"options": options, "summary": summary}
    _write_json(mark, record)
    started.unlink(missing_ok=True)
    m = summary.get("metrics", {})
    log.info("%s %s: %s trained in %.0f s: texture MAE train %s / val %s", clip.name, region, model,
             summary.get("seconds") or 0, _num((m.get("train") or {}).get("texture_mae")),
             _num((m.get("val") or {}).get("texture_mae")))
    return record


# -- evaluation ---------------------------------------------------------------------------------------------
def evaluate_heads(clip: Clip, dataset: Path, models: list[str], st: Settings) -> dict[str, dict[str, Any]]:
    """facerig eval of each head (OUT/CLIP/eval/MODEL.json, redone when older than the head's models),
    and the figures of all of them (the VAE first) when any was redone or they are missing."""
    from facerig.models.evaluation import evaluate, figures

    root = st.out / clip.name
    results: dict[str, dict[str, Any]] = {}
    redone = False
    data_figures: dict[tuple[str, str], dict[str, Any]] = {}  # computed once per clip, not once per head
    for model in models:
        head = root / _HEADS_DIR / model
        path = root / _EVAL_DIR / f"{model}.json"
        newest = max((p.stat().st_mtime for p in (head / "regions").rglob("*") if p.is_file()), default=0.0)
        cached = _read_json(path) if path.is_file() and path.stat().st_mtime >= newest else None
        if cached is not None:
            log.info("%s: eval %s done", clip.name, model)
            results[model] = cached
            continue
        log.info("%s: eval %s", clip.name, model)
        t0 = time.perf_counter()
        results[model] = evaluate(head, dataset, data_figures=data_figures)
        _write_json(path, results[model])
        redone = True
        log.info("%s: eval %s: %.0f s", clip.name, model, time.perf_counter() - t0)
    fig_dir = root / _FIG_DIR
    order = sorted(results, key=lambda m: (m != "vae", models.index(m)))
    if order and (redone or not (fig_dir / "sharpness.png").is_file()):
        log.info("%s: figures -> %s", clip.name, fig_dir)
        figures([root / _HEADS_DIR / m for m in order], dataset, fig_dir, results=[results[m] for m in order])
    return results


# -- the table ----------------------------------------------------------------------------------------------
def clip_rows(clip: Clip, dataset: Path, trained: dict[tuple[str, str], dict[str, Any]],
              results: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Per region: each model's metrics and training time, whether it is judged, and the verdicts."""
    from facerig.capture.dataset import Manifest

    manifest = Manifest.load(dataset)
    frames = sum(1 for f in manifest.frames if f.tracked)
    regions: dict[str, Any] = {}
    for entry in manifest.regions:
        region = entry.name
        per_model: dict[str, Any] = {}
        for model, res in results.items():
            if region not in res:
                continue
            r = res[region]
            summary = trained.get((model, region), {}).get("summary", {})
            per_model[model] = {
                "texture_mae": r["texture_mae"], "psnr": r["psnr"], "ssim": r["ssim"],
                "geometry_mad": r["geometry_mad"], "mean_patch_mae": r.get("mean_patch_mae", {}),
                "blended_mae": r.get("blended_mae", {}), "mean_patch_blended_mae": r.get("mean_patch_blended_mae", {}),
                "nearest_training_mae": r.get("nearest_training_mae", {}),
                "sharpness": r.get("sharpness", {}), "sharpness_score": r.get("sharpness_score", {}),
                "interpolation_score": r.get("interpolation_score"), "latent_dim": summary.get("latent_dim"),
                "training_seconds": summary.get("seconds"), "resumed_from_epoch": summary.get("resumed_from_epoch"),
                "epochs": summary.get("epochs"), "preset": summary.get("preset"),
                "max_step_over_median": summary.get("max_step_over_median"),
            }
        mean_val = next((m["mean_patch_mae"].get("val") for m in per_model.values()), None)
        judged, why = True, ""
        if mean_val is None or mean_val < JUDGE_MIN_MEAN_PATCH:
            judged, why = False, f"mean-patch val MAE {_num(mean_val)} < {JUDGE_MIN_MEAN_PATCH}"
        elif frames < JUDGE_MIN_FRAMES:
            judged, why = False, f"{frames} frames < {JUDGE_MIN_FRAMES}"
        regions[region] = {"judged": judged, "not_judged_because": why, "models": per_model,
                           "checks": verdicts(per_model, mean_val), "reported": reported(per_model)}
    return {"clip": clip.name, "dataset": str(dataset), "frames": frames, "texture_size": manifest.texture_size,
            "regions": regions}


def _ratio(a: float | None, b: float | None) -> float | None:
    """a / b, or None where either is missing or b is not positive."""
    return None if a is None or b is None or b <= 0 else a / b


def verdicts(models: dict[str, Any], mean_val: float | None) -> dict[str, dict[str, Any]]:
    """Issue 10's checks of the VAE against PCA-20D, GPLVM and the mean patch: value, limit, pass (None
    when a number is missing)."""
    def get(model: str, key: str, split: str | None = "val") -> float | None:
        m = models.get(model)
        if m is None:
            return None
        v = m.get(key)
        return v.get(split) if isinstance(v, dict) else v

    vae = get("vae", "texture_mae")
    vs_pca, vs_mean = _ratio(vae, get("pca", "texture_mae")), _ratio(vae, mean_val)
    s_vae, s_pca, s_gp = get("vae", "sharpness_score"), get("pca", "sharpness_score"), get("gplvm", "sharpness_score")
    i_vae, i_pca = get("vae", "interpolation_score", None), get("pca", "interpolation_score", None)
    sharper = None if None in (s_vae, s_pca, s_gp) else bool(s_vae < s_pca and s_vae < s_gp)
    spike = get("vae", "max_step_over_median", None)
    return {
        "vae_vs_pca": _at_most(vs_pca, VAE_VS_PCA),
        "vae_vs_mean_patch": _at_most(vs_mean, VAE_VS_MEAN),
        "sharper_than_pca_and_gplvm": {"value": [s_vae, s_pca, s_gp], "pass": sharper},
        "interpolates_better_than_pca": {"value": [i_vae, i_pca],
                                         "pass": None if None in (i_vae, i_pca) else bool(i_vae < i_pca)},
        "no_step_spike": _at_most(spike, STEP_SPIKE),
    }


def _at_most(value: float | None, limit: float) -> dict[str, Any]:
    """A check that passes when ``value`` is at most ``limit`` (pass None when the value is missing)."""
    return {"value": value, "limit": limit, "pass": None if value is None else value <= limit}


def reported(models: dict[str, Any]) -> dict[str, float | None]:
    """Beside the verdicts, not judged, over PCA-20D's val MAE: the VAE's after the compositor's Poisson blend
    into each frame's own surroundings (:func:`facerig.models.evaluation.blended_mae`), and the nearest
    training patch's (:func:`facerig.models.evaluation.nearest_training_mae`): above the 1.25 limit, a model
    that gave back every training frame exactly would still fail there."""
    def val(model: str, key: str) -> float | None:
        return models.get(model, {}).get(key, {}).get("val")

    pca = val("pca", "texture_mae")
    nearest = next((m["nearest_training_mae"].get("val") for m in models.values()
                    if m.get("nearest_training_mae", {}).get("val") is not None), None)
    return {"vae_vs_pca_blended": _ratio(val("vae", "blended_mae"), val("pca", "blended_mae")),
            "nearest_training_vs_pca": _ratio(nearest, pca)}


def markdown(rows: list[dict[str, Any]], st: Settings, argv: list[str]) -> str:
    """OUT/campaign.md: the metrics table, the verdicts table, the figures."""
    def pair(d: dict | None, spec: str, scale: float = 1.0) -> str:
        d = d or {}
        return " / ".join(_num(None if d.get(s) is None else d[s] * scale, spec) for s in ("train", "val"))

    out = ["# Model campaign", "",
           f"`python -m facerig.models.campaign {' '.join(argv)}`", "",
           f"Texture {st.texture_size}; VAE preset {st.preset or 'default'}, epochs {st.epochs or 'preset'}. "
           f"Values are train / val. Sharpness: reconstruction / truth mean gradient magnitude (1.0 is as sharp; "
           f"the score |ratio - 1|, lower is better); interpolation score: mean MAE of decodes between closed and "
           f"open training frames to their nearest training patch (lower is better). Definitions: docs/models.md.",
           "", "## Metrics", "",
           "| clip | frames | region | model | texture MAE | blended MAE | PSNR (dB) | SSIM | geometry MAD (mm) "
           "| mean-patch MAE | mean-patch blended | nearest training | sharpness | sharpness score | interpolation score | training (s) |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        if "error" in row:
            out.append(f"| {row['clip']} | - | - | - | failed: {row['error']} | | | | | | | | | | | |")
            continue
        for region, reg in row["regions"].items():
            for model, m in reg["models"].items():
                secs = m.get("training_seconds")
                resumed = " (resumed)" if m.get("resumed_from_epoch") else ""
                name = f"{model}-{m['latent_dim']}D" if m.get("latent_dim") else model
                out.append(f"| {row['clip']} | {row['frames']} | {region} | {name} | {pair(m['texture_mae'], '.4f')} | "
                           f"{pair(m.get('blended_mae'), '.4f')} | {pair(m['psnr'], '.2f')} | {pair(m['ssim'], '.4f')} | "
                           f"{pair(m['geometry_mad'], '.4f', 1000.0)} | {pair(m['mean_patch_mae'], '.4f')} | "
                           f"{pair(m.get('mean_patch_blended_mae'), '.4f')} | "
                           f"{_num(m.get('nearest_training_mae', {}).get('val'), '.4f')} | "
                           f"{pair(m['sharpness'], '.3f')} | {pair(m['sharpness_score'], '.3f')} | "
                           f"{_num(m['interpolation_score'], '.4f')} | {_num(secs, '.0f')}{resumed} |")
    out += ["", "## Verdicts", "",
            f"Judged: mean-patch val MAE >= {JUDGE_MIN_MEAN_PATCH} and >= {JUDGE_MIN_FRAMES} frames. Checks (val "
            f"split): VAE texture MAE <= {VAE_VS_PCA}x PCA-20D's and <= {VAE_VS_MEAN}x the mean patch's; VAE "
            f"sharpness score lower than PCA's and GPLVM's; VAE interpolation score lower than PCA's; no VAE training "
            f"step's loss above {STEP_SPIKE:g}x its epoch's median (worst step / median). Reported "
            f"beside, not judged: VAE / PCA val MAE after the compositor's Poisson blend into each frame's own "
            f"surroundings (blended MAE), and the nearest training patch's val MAE over PCA-20D's (above "
            f"{VAE_VS_PCA}, a model that gave back every training frame exactly would still fail the first check).", "",
            "| clip | region | judged | VAE / PCA MAE | VAE / mean-patch MAE | sharpness score VAE, PCA, GPLVM "
            "| interpolation score VAE, PCA | worst step / median | VAE / PCA blended MAE | nearest training / PCA MAE |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        if "error" in row:
            continue
        for region, reg in row["regions"].items():
            c = reg["checks"]
            judged = "yes" if reg["judged"] else f"no ({reg['not_judged_because']})"
            out.append(f"| {row['clip']} | {region} | {judged} | {_check(c['vae_vs_pca'], '.2f')} | "
                       f"{_check(c['vae_vs_mean_patch'], '.2f')} | {_check(c['sharper_than_pca_and_gplvm'], '.3f')} | "
                       f"{_check(c['interpolates_better_than_pca'], '.4f')} | "
                       f"{_check(c['no_step_spike'], '.1f')} | "
                       f"{_num(reg.get('reported', {}).get('vae_vs_pca_blended'), '.2f')} | "
                       f"{_num(reg.get('reported', {}).get('nearest_training_vs_pca'), '.2f')} |")
    figs = {row["clip"]: sorted((st.out / row["clip"] / _FIG_DIR).glob("*.png"), key=_figure_order)
            for row in rows if "error" not in row}
    if (st.out / VERDICTS_FIGURE).is_file():
        out += ["", f"![the checks, per region]({VERDICTS_FIGURE})"]
    if any(figs.values()):
        out += ["", "## Figures", ""]
        out += [f"- {clip}: " + ", ".join(f"[{p.stem}]({p.relative_to(st.out).as_posix()})" for p in pngs)
                for clip, pngs in figs.items() if pngs]
    return "\n".join(out) + "\n"


def verdicts_figure(rows: list[dict[str, Any]], path: Path) -> Path | None:
    """OUT/campaign.png: the checks per region in three panels (VAE / PCA-20D val MAE against its limit,
    with the nearest training patch's ratio beside it; VAE / mean-patch val MAE against its limit; the
    sharpness scores of the three models).  Numbers only, no patch of the data, so it can travel where the
    data may not.  None (and nothing written) when no clip has a region yet."""
    regions = [(f"{row['clip'].rsplit('_', 1)[-1]} {name}", reg) for row in rows if "error" not in row
               for name, reg in row["regions"].items()]
    if not regions:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    def gap(v: float | None) -> float:
        return np.nan if v is None else float(v)  # a missing number draws no bar

    def value(reg: dict[str, Any], check: str, i: int | None = None) -> float:
        v = reg["checks"][check]["value"]
        return gap(v if i is None else v[i])

    labels = [label if reg["judged"] else f"{label} (not judged)" for label, reg in regions]
    x = np.arange(len(regions))
    fig, axes = plt.subplots(3, 1, figsize=(max(6.0, 0.55 * len(regions) + 2), 8.5), sharex=True)
    ax = axes[0]
    ax.bar(x - 0.2, [value(r, "vae_vs_pca") for _, r in regions], 0.4, label="VAE", color="tab:blue")
    ax.bar(x + 0.2, [gap(r["reported"].get("nearest_training_vs_pca")) for _, r in regions], 0.4,
           label="nearest training patch", color="tab:gray")
    ax.axhline(VAE_VS_PCA, color="tab:red", ls="--", label=f"limit {VAE_VS_PCA}")
    ax.set_ylabel("val MAE / PCA-20D's")
    ax.legend(fontsize=8, loc="lower left", bbox_to_anchor=(0, 1), ncol=3, frameon=False)
    ax = axes[1]
    ax.bar(x, [value(r, "vae_vs_mean_patch") for _, r in regions], 0.5, color="tab:blue")
    ax.axhline(VAE_VS_MEAN, color="tab:red", ls="--", label=f"limit {VAE_VS_MEAN}")
    ax.set_ylabel("VAE val MAE / mean patch's")
    ax.legend(fontsize=8, loc="lower left", bbox_to_anchor=(0, 1), ncol=3, frameon=False)
    ax = axes[2]
    for i, (model, colour) in enumerate((("VAE", "tab:blue"), ("PCA-20D", "tab:orange"), ("GPLVM", "tab:green"))):
        ax.bar(x + (i - 1) * 0.27, [value(r, "sharper_than_pca_and_gplvm", i) for _, r in regions], 0.27,
               label=model, color=colour)
    ax.set_ylabel("val sharpness score |ratio - 1|\n(lower is sharper)")
    ax.legend(fontsize=8, loc="lower left", bbox_to_anchor=(0, 1), ncol=3, frameon=False)
    ax.set_xticks(x)
    ax.set_xticklabels(labels, rotation=45, ha="right", fontsize=8)
    for a in axes:
        a.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def _figure_order(p: Path) -> tuple[int, str]:
    """The figures behind the verdicts first: sharpness, the interpolations' nearest patches, the rest."""
    first = ("sharpness", "interpolation_nearest_", "interpolation_", "manifold_")
    return next((i for i, f in enumerate(first) if p.stem.startswith(f)), len(first)), p.name


def _check(c: dict[str, Any], spec: str) -> str:
    v = c["value"]
    text = ", ".join(_num(x, spec) for x in v) if isinstance(v, list) else _num(v, spec)
    return f"{text} {'-' if c['pass'] is None else 'pass' if c['pass'] else 'FAIL'}"


def _num(x: float | None, spec: str = ".4f") -> str:
    return "-" if x is None else format(x, spec)


# -- files --------------------------------------------------------------------------------------------------
def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=1, allow_nan=False, default=str) + "\n")
    os.replace(tmp, path)


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


# -- the run ------------------------------------------------------------------------------------------------
def run_clip(clip: Clip, st: Settings) -> dict[str, Any]:
    """Prepare, train every model on every region, evaluate; the clip's table rows.  A model that fails
    to train is logged and left out of the eval (the row says so)."""
    from facerig.capture.dataset import Manifest

    dataset = prepare(clip, st)
    regions = [r.name for r in Manifest.load(dataset).regions]
    trained: dict[tuple[str, str], dict[str, Any]] = {}
    failed: list[str] = []
    for model in st.models:
        for region in regions:
            try:
                trained[(model, region)] = train(clip, dataset, model, region, st)
            except FacerigError as exc:
                log.error("%s %s: %s failed: %s", clip.name, region, model, exc)
                failed.append(f"{model} {region}: {exc}")
    ready = [m for m in st.models if all((m, r) in trained for r in regions)]
    results = evaluate_heads(clip, dataset, ready, st) if ready else {}
    row = clip_rows(clip, dataset, trained, results)
    if failed:
        row["failed"] = failed
    return row


def run(clips: list[Clip], st: Settings, argv: list[str]) -> tuple[list[dict[str, Any]], list[str]]:
    """Every clip in turn (a failed one is reported, the others go on); writes campaign.md and .json
    after each clip.  Returns the rows and the problems that make the exit status 1."""
    rows: list[dict[str, Any]] = []
    problems: list[str] = []
    for clip in clips:
        t0 = time.perf_counter()
        try:
            row = run_clip(clip, st)
        except FacerigError as exc:
            log.error("%s: failed: %s", clip.name, exc)
            row = {"clip": clip.name, "error": str(exc)}
        rows.append(row)
        problems += [f"{clip.name}: {p}" for p in row.get("failed", [])]
        if "error" in row:
            problems.append(f"{clip.name}: {row['error']}")
        elif st.min_vae_gain is not None:
            for region, reg in row["regions"].items():
                m = reg["models"].get("vae")
                vae = m and m["texture_mae"].get("val")
                mean = m and m["mean_patch_mae"].get("val")
                if vae is None or mean is None or vae > (1.0 - st.min_vae_gain) * mean:
                    problems.append(f"{clip.name} {region}: VAE val texture MAE {_num(vae)} does not beat the mean "
                                    f"patch's {_num(mean)} by {st.min_vae_gain:.0%}")
                else:
                    log.info("%s %s: VAE val texture MAE %.4f beats the mean patch's %.4f by %.0f%%", clip.name,
                             region, vae, mean, 100 * (1 - vae / mean))
        log.info("%s: finished in %.0f s", clip.name, time.perf_counter() - t0)
        _write_json(st.out / "campaign.json", {"argv": argv, "settings": _settings_json(st), "clips": rows})
        verdicts_figure(rows, st.out / VERDICTS_FIGURE)
        _write_text(st.out / "campaign.md", markdown(rows, st, argv))
    return rows, problems


def _settings_json(st: Settings) -> dict[str, Any]:
    return {"texture_size": st.texture_size, "models": list(st.models), "epochs": st.epochs, "preset": st.preset,
            "datasets": None if st.datasets is None else str(st.datasets), "min_vae_gain": st.min_vae_gain,
            "judge_min_mean_patch": JUDGE_MIN_MEAN_PATCH, "judge_min_frames": JUDGE_MIN_FRAMES,
            "vae_vs_pca": VAE_VS_PCA, "vae_vs_mean": VAE_VS_MEAN}


def _setup_logging(out: Path) -> list[logging.Handler]:
    """Steps to stderr; steps and the training's debug lines (the VAE's per-epoch losses) to OUT/campaign.log.
    Returns the handlers, for :func:`main` to take off again."""
    out.mkdir(parents=True, exist_ok=True)
    root = logging.getLogger()
    root.setLevel(logging.DEBUG)
    fmt = logging.Formatter("%(asctime)s %(name)s: %(message)s", "%H:%M:%S")
    err = logging.StreamHandler(sys.stderr)
    err.setLevel(logging.INFO)
    err.setFormatter(fmt)
    file = logging.FileHandler(out / "campaign.log")
    file.setLevel(logging.DEBUG)
    file.addFilter(lambda r: r.levelno >= logging.INFO or r.name.startswith("facerig.models"))
    file.setFormatter(fmt)
    for h in (err, file):
        root.addHandler(h)
    for noisy in ("matplotlib", "PIL"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    return [err, file]


def _list(value: str) -> list[str]:
    items = [v.strip() for v in value.split(",") if v.strip()]
    if not items:
        raise argparse.ArgumentTypeError("expected a comma-separated list")
    return items


def _models(value: str) -> tuple[str, ...]:
    items = _list(value)
    bad = [m for m in items if m not in MODELS]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown model {', '.join(bad)} (models: {', '.join(MODELS)})")
    return tuple(m for m in MODELS if m in items)


def _gain(value: str) -> float:
    try:
        f = float(value)
    except ValueError:
        f = -1.0
    if not 0.0 <= f < 1.0:
        raise argparse.ArgumentTypeError(f"expected a share in [0, 1), got {value!r}")
    return f


def _positive(value: str) -> int:
    try:
        n = int(value)
    except ValueError:
        n = 0
    if n <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value!r}")
    return n


def main(argv: list[str] | None = None) -> int:
    """The command line; the exit status (0, or 1 when a step failed or --min-vae-gain is not met)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog="python -m facerig.models.campaign", description=__doc__.splitlines()[0])
    p.add_argument("folder", type=Path, metavar="FOLDER", help="clips (*.mp4), or prepared dataset folders")
    p.add_argument("--out", type=Path, required=True, metavar="OUT")
    p.add_argument("--texture-size", type=_positive, default=512, metavar="N")
    p.add_argument("--clips", type=_list, metavar="A,B", help="only these clips (stem or short name: d3,d10)")
    p.add_argument("--datasets", type=Path, metavar="DIR", help="reuse finished datasets at DIR/CLIP or DIR/SHORT")
    p.add_argument("--models", type=_models, default=MODELS, metavar="M,N", help="default pca,gplvm,vae")
    p.add_argument("--epochs", type=_positive, metavar="N", help="the VAE's epochs (default: its preset's)")
    p.add_argument("--preset", metavar="NAME", help="the VAE's preset (default: cpu on the CPU)")
    p.add_argument("--min-vae-gain", type=_gain, metavar="F",
                   help="exit 1 unless every region's VAE val texture MAE is at most (1 - F) x its mean patch's")
    args = p.parse_args(argv)
    root, level = logging.getLogger(), logging.getLogger().level
    handlers = _setup_logging(args.out)
    try:
        return _main(args, argv)
    finally:
        for h in handlers:
            root.removeHandler(h)
            h.close()
        root.setLevel(level)


def _main(args: argparse.Namespace, argv: list[str]) -> int:
    st = Settings(out=args.out, texture_size=args.texture_size, models=args.models, epochs=args.epochs,
                  preset=args.preset, datasets=args.datasets, min_vae_gain=args.min_vae_gain)
    try:
        clips = find_clips(args.folder, args.clips)
    except FacerigError as exc:
        log.error("%s", exc)
        return 1
    log.info("campaign: %d clip(s) (%s) -> %s", len(clips), ", ".join(c.name for c in clips), args.out)
    rows, problems = run(clips, st, argv)
    log.info("campaign: %s and %s", args.out / "campaign.md", args.out / "campaign.json")
    for line in problems:
        log.error("campaign: %s", line)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
