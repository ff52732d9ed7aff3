"""``facerig distill``: train a head's live encoders (:mod:`facerig.capture.live_encoder`) on its dataset.

Per region, the teacher is the head's region model: its ``encode_batch`` of each dataset frame's full
patch and vertices is the target.  The student sees every ``stride``-th texel of the same patch, from a
random phase per sample (so it never depends on one sampling grid: live, the texels fall where the
tracked mesh puts them), with small per-channel gain and offset changes, 8-bit-sized noise and a little
vertex noise: the differences between a live frame and a prepared one.  The loss is the squared error
in the teacher's latent units, each axis scaled by its spread over the training frames.  What is
reported and stored in the encoder's config is measured on the dataset's validation frames (the last
part of the clip, which the region model did not see either), sampled at the live phase: per axis the
RMSE in latent units, the same relative to the axis's spread, and the correlation with the teacher.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from facerig.errors import FacerigError

log = logging.getLogger(__name__)

DEFAULT_STRIDE = 4
# 1500 left the student of liveportrait_d10's mouth at r 0.969 against its teacher on the held-out frames
# (0.9997 on the training frames); 3000 reached 0.977 (docs/capture.md), at twice the minute or so
DEFAULT_STEPS = 3000
BATCH = 32
LR = 2e-3
GAIN_JITTER = 0.08  # per channel, multiplicative
OFFSET_JITTER = 0.03
NOISE = 0.01
VERTEX_NOISE = 0.02  # of the vertices' scale
VAL_FRACTION = 0.15  # held out when the dataset has no validation split


def _frames(dataset: Path, region: str) -> tuple[dict[str, Any], dict[str, Any]]:
    from facerig.capture.dataset import load_region_frames

    train = load_region_frames(dataset, region, "train")
    try:
        val = load_region_frames(dataset, region, "val")
    except FacerigError:
        val = None
    if val is None or not len(val["patches"]):
        n = len(train["patches"])
        cut = max(1, int(round(n * (1 - VAL_FRACTION))))
        if cut >= n:
            raise FacerigError(f"{dataset}: region {region!r} has {n} frame(s): too few to distil from and check")
        val = {k: v[cut:] for k, v in train.items()}
        train = {k: v[:cut] for k, v in train.items()}
    return train, val


def _stats(pred: np.ndarray, target: np.ndarray, std: np.ndarray) -> dict[str, list[float]]:
    err = pred - target
    rmse = np.sqrt((err ** 2).mean(0))
    corr = []
    for k in range(target.shape[1]):
        a, b = pred[:, k], target[:, k]
        corr.append(float(np.corrcoef(a, b)[0, 1]) if a.std() > 1e-9 and b.std() > 1e-9 else float("nan"))
    return {"rmse": [round(float(x), 4) for x in rmse],
            "rmse_over_std": [round(float(x), 4) for x in rmse / np.maximum(std, 1e-9)],
            "correlation": [round(x, 4) for x in corr]}


def distill_region(dataset: str | Path, head: Any, model: Any, region: str, stride: int = DEFAULT_STRIDE,
                   steps: int = DEFAULT_STEPS, seed: int = 0, threads: int | None = None,
                   progress: bool = True) -> Any:
    """Train one region's live encoder; returns the :class:`facerig.capture.live_encoder.LiveEncoder`."""
    import torch
    from tqdm import tqdm

    from facerig.capture.live_encoder import (
        LiveEncoder,
        LiveEncoderConfig,
        build_network,
        subsample,
        teacher_digest,
    )

    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    start = time.perf_counter()
    train, val = _frames(Path(dataset), region)
    spec = head.region(region)
    h, w = spec.roi[3], spec.roi[2]
    if train["patches"].shape[1:3] != (h, w):
        raise FacerigError(f"{dataset}: region {region!r} patches are {train['patches'].shape[1:3]}, the head's ROI "
                           f"is {(h, w)}: the dataset is not this head's")
    if stride > min(h, w):
        raise FacerigError(f"--stride {stride}: larger than region {region!r}'s patch ({w}x{h})")
    p_tr = train["patches"].astype(np.float32) / 255.0
    p_va = val["patches"].astype(np.float32) / 255.0
    v_tr, v_va = train["vertices"].astype(np.float32), val["vertices"].astype(np.float32)
    z_tr = np.asarray(model.encode_batch(p_tr, v_tr), np.float32)
    z_va = np.asarray(model.encode_batch(p_va, v_va), np.float32)
    teach_s = time.perf_counter() - start
    phase = stride // 2
    cfg = LiveEncoderConfig(region=region, patch_shape=(h, w), stride=stride, phase=phase,
                            vertex_count=int(v_tr.shape[1]), latent_dim=int(z_tr.shape[1]),
                            teacher=teacher_digest(head.region_path(region)), teacher_plugin=spec.plugin)
    cfg.validate()
    z_std = np.maximum(z_tr.std(0), 1e-3)
    norm = {"patch_mean": subsample(p_tr, stride, (phase, phase)).mean(0),
            "vertex_mean": v_tr.mean(0), "vertex_scale": np.array(max(float(v_tr.std()), 1e-6), np.float32),
            "latent_mean": z_tr.mean(0), "latent_std": z_std}
    enc = LiveEncoder(cfg, build_network(cfg), norm)
    net = enc.net.train()
    opt = torch.optim.AdamW(net.parameters(), lr=LR, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s / steps, 1.0))))
    pt, vt = torch.from_numpy(p_tr), torch.from_numpy(v_tr)
    zt = (torch.from_numpy(z_tr) - enc._t["latent_mean"]) / enc._t["latent_std"]
    vscale = float(norm["vertex_scale"])
    n = len(p_tr)
    losses: list[float] = []
    bar = tqdm(range(steps), desc=f"distil {region}", disable=not progress, unit="step")
    for _ in bar:
        idx = torch.from_numpy(rng.integers(0, n, min(BATCH, n)))
        py, px = (int(x) for x in rng.integers(0, stride, 2))
        x = subsample(pt[idx], stride, (py, px))
        b = len(idx)
        gain = 1 + GAIN_JITTER * (2 * torch.rand(b, 1, 1, 3) - 1)
        off = OFFSET_JITTER * (2 * torch.rand(b, 1, 1, 3) - 1)
        x = (x * gain + off + NOISE * torch.randn_like(x)).clamp(0, 1)
        v = vt[idx] + VERTEX_NOISE * vscale * torch.randn_like(vt[idx])
        xi, vi = enc.inputs(x, v)
        loss = torch.nn.functional.mse_loss(net(xi, vi), zt[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if len(losses) % 50 == 0:
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}")
    net.eval()
    with torch.no_grad():  # the weights as stored (float16), so that the figures below are the saved model's
        for t in net.state_dict().values():
            t.copy_(t.half().float())
    live = (phase, phase)
    pred_va = enc.encode_batch(subsample(p_va, stride, live), v_va)
    pred_tr = enc.encode_batch(subsample(p_tr, stride, live), v_tr)
    fit = {"train_frames": int(n), "val_frames": int(len(p_va)), "steps": steps, "seed": seed,
           "texels": [int(h * w), int(np.prod(cfg.small_shape))],
           "val": _stats(pred_va, z_va, z_std), "train": _stats(pred_tr, z_tr, z_std),
           "teacher_s": round(teach_s, 1), "seconds": round(time.perf_counter() - start, 1),
           "final_loss": round(float(np.mean(losses[-50:])), 5)}
    enc.cfg = dataclasses.replace(enc.cfg, fit=fit)
    return enc


def distill_head(dataset: str | Path, head_dir: str | Path, regions: Sequence[str] | None = None,
                 stride: int = DEFAULT_STRIDE, steps: int = DEFAULT_STEPS, seed: int = 0,
                 registry: Any = None, progress: bool = True) -> dict[str, Any]:
    """Distil and save ``regions`` (default all) of the head; returns {region: fit report}."""
    from facerig.capture.live_encoder import live_encoder_dir
    from facerig.head import load_head
    from facerig.registry import Registry, load_region_models

    head = load_head(head_dir)
    names = [r.name for r in head.regions]
    if not names:
        raise FacerigError(f"{head.root}: the head has no regions")
    chosen = list(regions or names)
    unknown = [r for r in chosen if r not in names]
    if unknown:
        raise FacerigError(f"--region {', '.join(unknown)}: the head has {', '.join(names)}")
    models = load_region_models(head, registry or Registry())
    out = {}
    for name in chosen:
        enc = distill_region(dataset, head, models[name], name, stride=stride, steps=steps, seed=seed,
                             progress=progress)
        enc.save(live_encoder_dir(head.root, name))
        out[name] = enc.cfg.fit
    return out
