"""The ``vae`` plugin's training loop (paper §5.1), behind :meth:`VAERegionModel.from_training`.

Loss: texture L1 (or L2) + geometry MSE + beta * KL, plus an adversarial loss from a PatchGAN
discriminator when the preset has one (from ``adversarial_start`` of the epochs on); Adam at the
preset's learning rate, the preset's batch.  The steps, in order: resume or start (:func:`_plan`), build
the model, the discriminator and the optimisers (:func:`_build`), the frames (:func:`_batches`), then per
epoch the steps (:func:`_discriminator_step`, :func:`_generator_step`), the validation losses
(:func:`_val_losses`) and a checkpoint (:func:`_checkpoint`); at the end the latents are whitened
and the run summarised (:func:`_finish`).

Randomness: torch, numpy and ``random`` are seeded from ``seed`` before the network is built, and again
at the start of every epoch from (seed, epoch, rank); the shuffle order is a function of (seed, epoch).
A resumed run therefore continues exactly as the uninterrupted one would.

Checkpoints (``ctx.save_checkpoint``, after every epoch): the network, discriminator and optimiser
tensors (``net.*``, ``disc.*``, ``opt_g.*``, ``opt_d.*``, ``norm.vertex_mean``), with the preset, the
network settings, epoch, steps, seed and loss history as JSON.

Distributed (the class declares ``distributed_training``): under torchrun every process trains on its
share of the frames (DistributedSampler) with the networks wrapped in DistributedDataParallel; only
rank 0 writes.

Imports torch; imported only when training starts.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import random
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from facerig.region_model import TrainingContext, TrainingData, TrainingError

if TYPE_CHECKING:
    from facerig_plugins.vae import VAEConfig, VAERegionModel

log = logging.getLogger(__name__)

LOSS_PNG = "loss.png"
_LOSS_KEYS = ("total", "texture", "geometry", "kl", "adversarial", "discriminator")


def train(cls: type[VAERegionModel], data: TrainingData, ctx: TrainingContext) -> VAERegionModel | None:
    """Train (or resume) a VAE on ``data``; the whitened model on rank 0, None on the other processes."""
    import torch

    plan = _plan(cls, data, ctx, torch.device(ctx.device))
    _check_enough_frames(data, ctx, plan.cfg)
    nets = _build(cls, data, ctx, plan)
    batches = _batches(data, ctx, plan, nets)
    _resolve_epochs(ctx, plan, batches)
    cfg, dist = plan.cfg, ctx.dist
    n_params = sum(p.numel() for p in nets.net.parameters())
    if dist.is_main:
        ctx.log.info("training %s/%s: plugin %s, preset %s, %d parameters, %d frames (%d val), %d epochs of %d "
                     "steps, batch %d x %d process(es), %s", ctx.model_dir.parent.parent, ctx.region, ctx.plugin,
                     plan.preset, n_params, len(data), data.val_frames, cfg.epochs, batches.n_batches,
                     batches.batch, dist.world, plan.device)
    from tqdm import tqdm

    bar = tqdm(total=cfg.epochs * batches.n_batches, initial=plan.start_epoch * batches.n_batches,
               desc=f"train {ctx.region}", unit="step", disable=not (ctx.progress and dist.is_main),
               dynamic_ncols=True, leave=True)
    t_start = time.perf_counter()
    last_checkpoint = t_start
    steps_run = 0
    try:
        for epoch in range(plan.start_epoch, cfg.epochs):
            record = _epoch(ctx, plan, nets, batches, epoch, bar)
            steps_run += batches.n_batches
            nets.steps_done += batches.n_batches
            if dist.is_main:
                if batches.val_x is not None:
                    record.update(_val_losses(cfg, nets.net, batches.val_x, batches.val_v, plan.device,
                                              batches.val_rest))
                nets.history.append(record)
                now = time.perf_counter()
                if epoch + 1 == cfg.epochs or now - last_checkpoint >= cfg.checkpoint_seconds:
                    _checkpoint(ctx, plan, nets, epoch)
                    last_checkpoint = now
                ctx.log.debug("epoch %d: %s", epoch + 1, record)
            dist.barrier()
    finally:
        bar.close()
    seconds = time.perf_counter() - t_start
    if not dist.is_main:
        return None
    return _finish(data, ctx, plan, nets, batches, n_params, seconds, steps_run)




def _check_enough_frames(data: TrainingData, ctx: TrainingContext, cfg: VAEConfig) -> None:
    """The preset's ``min_frames`` (48 for cpu and paper: under 2 s of video cannot teach a 2-D manifold)."""
    if len(data) < cfg.min_frames:
        raise TrainingError(f"region {ctx.region!r}: {len(data)} training frames; the vae needs at least "
                            f"{cfg.min_frames} (about 2 s of video with the region moving): prepare a longer "
                            f"clip, or train pca, which fits any number of frames")


def _resolve_epochs(ctx: TrainingContext, plan: _Plan, b: _Batches) -> None:
    """``target_steps``: a fresh run without ``--epochs`` gets as many epochs as make about that many steps
    (stored in the checkpoint's settings, so ``--resume`` keeps them)."""
    cfg = plan.cfg
    if cfg.target_steps and ctx.epochs is None and plan.start_epoch == 0:
        epochs = max(1, round(cfg.target_steps / b.n_batches))
        plan.cfg = dataclasses.replace(cfg, epochs=epochs)


def lr_factor(cfg: VAEConfig, step: int, total: int) -> float:
    """The learning rate's multiplier at ``step`` of ``total``: linear warm-up, then constant or cosine down
    to 3%.  Without warm-up and decay, a 2-D bottleneck at 1e-3 threw single steps of 10-60x the epoch's
    loss (KL 2,189, geometry 54 and 67 on a 512 texture)."""
    f = min(1.0, (step + 1) / cfg.warmup_steps) if cfg.warmup_steps else 1.0
    if cfg.lr_schedule == "cosine":
        t = min(max(step - cfg.warmup_steps, 0) / max(total - cfg.warmup_steps, 1), 1.0)
        f *= 0.03 + 0.97 * 0.5 * (1.0 + math.cos(math.pi * t))
    return f


def kl_weight(cfg: VAEConfig, patch_shape: tuple[int, int]) -> float:
    """The KL term's full weight: ``kl_weight_per_texel`` over the patch's 3 H W values where that is set."""
    if cfg.kl_weight_per_texel:
        return cfg.kl_weight_per_texel / (3 * patch_shape[0] * patch_shape[1])
    return cfg.kl_weight


def kl_factor(cfg: VAEConfig, step: int, total: int) -> float:
    """The KL weight's multiplier: 0 -> 1 over the first ``kl_warmup`` of the steps."""
    if not cfg.kl_warmup:
        return 1.0
    return min(1.0, step / max(cfg.kl_warmup * total, 1.0))


# -- resume or start ----------------------------------------------------------------------------------------
@dataclasses.dataclass
class _Plan:
    """The run's settings: the preset and network settings, seed, first epoch, and the checkpoint to resume."""

    device: Any  # torch.device
    preset: str | None
    cfg: VAEConfig
    seed: int
    start_epoch: int
    checkpoint: tuple[dict[str, np.ndarray], dict[str, Any]] | None


def _plan(cls: type[VAERegionModel], data: TrainingData, ctx: TrainingContext, dev) -> _Plan:
    """Settings from the checkpoint (``--resume``) or the preset; ``--epochs`` overrides either's."""
    ck_path = ctx.checkpoint_path
    ck = None
    if ctx.resume:
        ck = ctx.load_checkpoint()
        meta = ck[1]
        for key, want in (("patch_shape", list(data.patch_shape)), ("vertex_count", data.vertex_count)):
            if meta.get(key) != want:
                raise TrainingError(f"{ck_path}: the checkpoint's {key} is {meta.get(key)!r}, this run's {want!r}; "
                                    f"train without --resume to start over")
        if ctx.preset is not None and ctx.preset != meta.get("preset"):
            raise TrainingError(f"{ck_path}: the checkpoint was trained with preset {meta.get('preset')!r}, "
                                f"not {ctx.preset!r}; leave --preset out to resume it")
        preset = meta.get("preset")
        try:
            cfg = cls.config_from_dict(meta["config"])
        except (ValueError, KeyError, TypeError) as exc:
            raise TrainingError(f"{ck_path}: bad settings in the checkpoint ({exc})") from None
        seed = int(meta.get("seed", 0)) if ctx.seed is None else int(ctx.seed)
    else:
        preset = ctx.preset or ("cpu" if dev.type == "cpu" else "paper")
        cfg = cls.preset_config(preset)
        seed = 0 if ctx.seed is None else int(ctx.seed)
        if ck_path.exists() and ctx.dist.is_main:
            ctx.log.info("starting afresh: %s will be replaced after the first epoch (--resume continues it)",
                         ck_path)
    if ctx.epochs is not None:
        cfg = dataclasses.replace(cfg, epochs=int(ctx.epochs))
    start_epoch = int(ck[1]["epoch"]) if ck else 0
    if start_epoch > cfg.epochs:
        raise TrainingError(f"{ck_path}: the checkpoint has {start_epoch} epochs already, more than "
                            f"--epochs {cfg.epochs}")
    return _Plan(dev, preset, cfg, seed, start_epoch, ck)


# -- model, discriminator, optimisers -----------------------------------------------------------------------
@dataclasses.dataclass
class _Nets:
    """The model and what trains it; ``net_t`` / ``disc_t`` are the DDP-wrapped modules (or the same)."""

    model: VAERegionModel
    net: Any
    disc: Any
    opt_g: Any
    opt_d: Any
    net_t: Any
    disc_t: Any
    history: list[dict[str, float]]
    steps_done: int

    @property
    def gan(self) -> bool:
        return self.disc is not None


def _build(cls: type[VAERegionModel], data: TrainingData, ctx: TrainingContext, plan: _Plan) -> _Nets:
    """A fresh model (normalisation from the training frames) or the checkpoint's, with the discriminator
    (when the preset has an adversarial term) and the optimisers, their state restored on --resume."""
    import torch

    cfg, dev, ck_path = plan.cfg, plan.device, ctx.checkpoint_path
    _seed_all(plan.seed)
    if plan.checkpoint:
        tensors, meta = plan.checkpoint
        try:
            model = cls(cfg, tuple(meta["patch_shape"]), int(meta["vertex_count"]), tensors["norm.vertex_mean"],
                        float(meta["vertex_std"]), preset=plan.preset)
        except (KeyError, ValueError) as exc:
            raise TrainingError(f"{ck_path}: cannot rebuild the model ({exc})") from None
    else:
        model = cls.create(cfg, data.patches, data.vertices, preset=plan.preset)
        plan.cfg = cfg = model.config  # the basis network sizes itself to the frames: the checkpoint says how
    net = model.net.to(dev)
    gan = cfg.adversarial_weight > 0
    disc = model.make_discriminator().to(dev) if gan else None
    opt_g = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    opt_d = torch.optim.Adam(disc.parameters(), lr=cfg.lr) if gan else None
    history: list[dict[str, float]] = []
    steps_done = 0
    if plan.checkpoint:
        tensors, meta = plan.checkpoint
        _load_module(net, tensors, "net.", ck_path)
        _load_optimizer(opt_g, tensors, "opt_g.", meta["opt_g"], ck_path)
        if gan:
            if "opt_d" not in meta:
                raise TrainingError(f"{ck_path}: the checkpoint has no discriminator")
            _load_module(disc, tensors, "disc.", ck_path)
            _load_optimizer(opt_d, tensors, "opt_d.", meta["opt_d"], ck_path)
        history = list(meta.get("history", []))
        steps_done = int(meta.get("steps", 0))
        plan.checkpoint = None  # the tensors are loaded; let them go

    net_t, disc_t = net, disc
    if ctx.dist.world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        ids = [dev.index] if dev.type == "cuda" else None
        net_t = DDP(net, device_ids=ids)
        disc_t = DDP(disc, device_ids=ids) if gan else None
    return _Nets(model, net, disc, opt_g, opt_d, net_t, disc_t, history, steps_done)


# -- the frames ---------------------------------------------------------------------------------------------
@dataclasses.dataclass
class _Batches:
    """This process's share of the frames per epoch, and the training and validation tensors."""

    sampler: Any
    batch: int
    n_batches: int
    x_all: Any  # (N, 3, H, W) uint8
    v_all: Any  # (N, 3V) float32, normalised
    val_x: Any
    val_v: Any
    val_rest: Any = None  # basis network: (N, 2) what the basis misses of each val frame (texture, geometry)


def _batches(data: TrainingData, ctx: TrainingContext, plan: _Plan, nets: _Nets) -> _Batches:
    import torch
    from torch.utils.data import DistributedSampler

    dist, n_train = ctx.dist, len(data)
    sampler = DistributedSampler(range(n_train), num_replicas=dist.world, rank=dist.rank, shuffle=True,
                                 seed=plan.seed)
    per_rank = len(sampler)
    if per_rank < 2:
        raise TrainingError(f"region {ctx.region!r}: {n_train} training frames over {dist.world} processes "
                            f"leave {per_rank} per process; batch norm needs 2")
    batch = min(plan.cfg.batch_size, per_rank)
    n_batches = per_rank // batch + (1 if per_rank % batch >= 2 else 0)  # a last batch of 1 breaks batch norm
    x_all = torch.from_numpy(np.ascontiguousarray(data.patches)).permute(0, 3, 1, 2)
    v_all = torch.from_numpy(nets.model.normalise_vertices(data.vertices))
    coefficients = _coefficient_space(nets.net)
    if coefficients:  # the basis network trains on the frames' coefficients alone
        x_all = _coefficients(nets.net, x_all, v_all, plan.device)
    val_x = val_v = val_rest = None
    if data.val_patches is not None and dist.is_main:
        val_x = torch.from_numpy(np.ascontiguousarray(data.val_patches)).permute(0, 3, 1, 2)
        val_v = torch.from_numpy(nets.model.normalise_vertices(data.val_vertices))
        if coefficients:  # the val losses from coefficients too
            val_x, val_rest = _coefficients(nets.net, val_x, val_v, plan.device, residual=True)
    return _Batches(sampler, batch, n_batches, x_all, v_all, val_x, val_v, val_rest)


def _coefficient_space(net) -> bool:
    return bool(getattr(getattr(net, "module", net), "coefficient_space", False))


def _coefficients(net, x_u8, v, dev, chunk: int = 64, residual: bool = False):
    """(N, 3, H, W) uint8 patches and (N, 3V) normalised vertices -> (N, basis_size) float32 coefficients;
    with ``residual``, also (N, 2): what the basis misses of each frame (texture, geometry; per texel value)."""
    import torch

    out, rest = [], []
    with torch.no_grad():
        for i in range(0, len(x_u8), chunk):
            x, vc = x_u8[i : i + chunk].to(dev).float() / 255.0, v[i : i + chunk].to(dev)
            if not residual:  # the training frames: their coefficients, without expanding what the basis misses
                out.append(net.coefficients(x, vc).float().cpu())
                continue
            c, tex, geo = net.residual(x, vc)
            out.append(c.float().cpu())
            rest.append(torch.stack([tex, geo], 1).float().cpu())
    return (torch.cat(out), torch.cat(rest)) if residual else torch.cat(out)


# -- one epoch ----------------------------------------------------------------------------------------------
def _epoch(ctx: TrainingContext, plan: _Plan, nets: _Nets, b: _Batches, epoch: int, bar) -> dict[str, float]:
    """One pass over this process's frames; the epoch's mean losses over all processes."""
    import torch

    cfg, dev, dist = plan.cfg, plan.device, ctx.dist
    _seed_all(epoch_seed(plan.seed, epoch, dist.rank))
    b.sampler.set_epoch(epoch)
    order = list(b.sampler)
    nets.net.train()
    # The adversarial term may start later (VAEConfig.adversarial_start): reconstruction first.
    adversarial = nets.gan and epoch >= int(round(cfg.adversarial_start * cfg.epochs))
    if nets.gan:
        nets.disc.train()
    sums = dict.fromkeys(_LOSS_KEYS, 0.0)
    totals: list[float] = []
    total = cfg.epochs * b.n_batches
    for step in range(b.n_batches):
        idx = torch.as_tensor(order[step * b.batch : (step + 1) * b.batch])
        x = b.x_all[idx].to(dev)
        x = x.float() if x.dtype != torch.uint8 else (x.float() / 255.0).contiguous()  # coefficients, or patches
        v = b.v_all[idx].to(dev)
        global_step = epoch * b.n_batches + step
        for opt in (nets.opt_g, nets.opt_d):
            for group in (opt.param_groups if opt is not None else ()):
                group["lr"] = cfg.lr * lr_factor(cfg, global_step, total)
        with _autocast(cfg, dev):
            tex, terms = vae_losses(cfg, nets.net_t, x, v)
        tex, terms = tex.float(), {k: t.float() for k, t in terms.items()}
        kl_w = kl_weight(cfg, nets.model.patch_shape) * kl_factor(cfg, global_step, total)
        loss_d = _discriminator_step(ctx, cfg, nets, x, tex, terms, epoch, step) if adversarial else None
        loss_g = _generator_step(ctx, cfg, nets, tex, terms, loss_d, adversarial, epoch, step, kl_w)
        now = {"total": loss_g, "discriminator": loss_d, **terms}
        vals = {k: float(now[k].detach()) if now.get(k) is not None else 0.0 for k in _LOSS_KEYS}
        for k in _LOSS_KEYS:
            sums[k] += vals[k]
        totals.append(vals["total"])
        bar.update(1)
        bar.set_postfix(ep=f"{epoch + 1}/{cfg.epochs}", tex=f"{vals['texture']:.4f}", geo=f"{vals['geometry']:.4f}",
                        kl=f"{vals['kl']:.2f}", adv=f"{vals['adversarial']:.3f}", d=f"{vals['discriminator']:.3f}",
                        refresh=False)
    means = dist.mean([sums[k] / b.n_batches for k in _LOSS_KEYS])
    # The worst single step against the epoch's median (issue 10: a sound recipe stays below 10).
    spike = float(np.max(totals) / max(np.median(totals), 1e-12))
    return {"epoch": epoch + 1, **{k: m for k, m in zip(_LOSS_KEYS, means, strict=True)}, "max_step_over_median": spike}


def vae_losses(cfg: VAEConfig, net, x, v) -> tuple[Any, dict[str, Any]]:
    """One forward pass: (what the discriminator judges as fake, reconstruction and KL terms); kept apart so
    tests can poison it.

    ``x`` (B, 3, H, W) in [0, 1], ``v`` (B, 3V) normalised vertices; for the basis network ``x`` is the
    frames' (B, basis_size) coefficients, and the terms are its :meth:`coefficient_terms`.  The fakes are the
    reconstructions, or for the basis network with an adversarial term its decodes between the batch's
    latents (``BasisVAENet.between``): its reconstructions of training frames are near exact already, and
    where it blurs is between them.
    """
    import torch
    import torch.nn.functional as F

    tex, geo, mu, logvar = net(x, v)
    if geo is None:  # the basis network's coefficients
        inner = getattr(net, "module", net)
        terms = inner.coefficient_terms(tex, x)
        if cfg.adversarial_weight > 0:
            tex = inner.between(mu)
    else:
        terms = {"texture": F.l1_loss(tex, x) if cfg.texture_loss == "l1" else F.mse_loss(tex, x),
                 "geometry": F.mse_loss(geo, v)}
    kl = (-0.5 * torch.sum(1 + logvar - mu.pow(2) - logvar.exp(), dim=1)).mean()
    return tex, {**terms, "kl": kl}


def _discriminator_step(ctx: TrainingContext, cfg: VAEConfig, nets: _Nets, x, tex, terms: dict[str, Any],
                        epoch: int, step: int):
    """One optimiser step of the discriminator on real ``x`` and the generator's ``tex``; its loss."""
    # Real and fake in separate passes, so batch norm sees the same statistics here as in the
    # generator's pass (a mixed batch lets D tell them apart by that).
    loss_d = 0.5 * (_gan_loss(cfg.gan_loss, nets.disc_t(x), True)
                    + _gan_loss(cfg.gan_loss, nets.disc_t(tex.detach()), False))
    _check_finite(ctx, epoch, step, terms, loss_d, None)
    nets.opt_d.zero_grad(set_to_none=True)
    loss_d.backward()
    nets.opt_d.step()
    return loss_d


def _generator_step(ctx: TrainingContext, cfg: VAEConfig, nets: _Nets, tex, terms: dict[str, Any], loss_d,
                    adversarial: bool, epoch: int, step: int, kl_weight: float | None = None):
    """One optimiser step of the VAE: weighted reconstruction + KL (+ the adversarial term); its loss.
    Adds ``adversarial`` to ``terms`` when the discriminator is on."""
    kl_w = cfg.kl_weight if kl_weight is None else kl_weight
    loss_g = (cfg.texture_weight * terms["texture"] + cfg.geometry_weight * terms["geometry"] + kl_w * terms["kl"])
    if adversarial:
        adv = _gan_loss(cfg.gan_loss, nets.disc_t(tex), True)
        terms["adversarial"] = adv
        loss_g = loss_g + cfg.adversarial_weight * adv
    _check_finite(ctx, epoch, step, terms, loss_d, loss_g)
    nets.opt_g.zero_grad(set_to_none=True)
    loss_g.backward()
    if cfg.grad_clip:
        import torch

        torch.nn.utils.clip_grad_norm_(nets.net.parameters(), cfg.grad_clip)
    nets.opt_g.step()
    if adversarial:
        nets.opt_d.zero_grad(set_to_none=True)  # the generator's pass left gradients in D
    return loss_g


def _autocast(cfg: VAEConfig, dev):
    """bfloat16 autocast on CUDA where the preset asks (``amp``); a no-op elsewhere."""
    import contextlib

    import torch

    if cfg.amp and dev.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def epoch_seed(seed: int, epoch: int, rank: int) -> int:
    """The seed of one epoch on one process: (seed, epoch, rank) hashed (numpy's SeedSequence), so that no
    epoch's random stream is the one that initialised the network.  The earlier ``seed * 1_000_003 +
    epoch * 1_009 + rank`` gave epoch 0 of seed 0 the initialisation's own stream, and the reparameterisation
    noise of the first epoch was the numbers the weights were drawn from: on d14's mouth the basis VAE's
    held-out MAE came out at 0.0205-0.0221 in each run that replayed it, and at 0.0159-0.0166 in ten runs
    that did not (docs/models.md, "The basis VAE")."""
    state = np.random.SeedSequence([int(seed), int(epoch), int(rank)]).generate_state(1, np.uint64)[0]
    return int(state >> np.uint64(1))


def _seed_all(seed: int) -> None:
    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _gan_loss(kind: str, logits, real: bool):
    import torch.nn.functional as F

    target = logits.new_full(logits.shape, 1.0 if real else 0.0)
    if kind == "lsgan":
        return F.mse_loss(logits, target)
    return F.binary_cross_entropy_with_logits(logits, target)


def _check_finite(ctx: TrainingContext, epoch: int, step: int, terms: dict[str, Any], loss_d, loss_g) -> None:
    """Raise TrainingError (on every process at once) when a loss is NaN or infinite."""
    import torch

    values = [t for t in (*terms.values(), loss_d, loss_g) if t is not None]
    ok = bool(torch.isfinite(torch.stack([t.detach().float().reshape(()) for t in values])).all())
    if ctx.dist.world > 1:
        ok = ctx.dist.all_ok(ok)
    if ok:
        return
    parts = ", ".join(f"{k} {float(t.detach()):.4g}" for k, t in terms.items())
    if loss_d is not None:
        parts += f", discriminator {float(loss_d.detach()):.4g}"
    last = ctx.checkpoint_path
    kept = (f"the checkpoint of epoch {epoch} at {last} is kept" if epoch > 0 and last.exists()
            else "no checkpoint was written")
    raise TrainingError(f"region {ctx.region!r}: the loss is not finite at epoch {epoch + 1}, step {step + 1} "
                        f"({parts}); stopped: {ctx.model_dir} is untouched and {kept}; try a lower learning "
                        f"rate or another --seed")


# -- the epoch's validation ---------------------------------------------------------------------------------
def _val_losses(cfg: VAEConfig, net, val_x, val_v, dev, val_rest=None) -> dict[str, float]:
    """Validation reconstruction losses through the posterior means (eval mode).  For the basis network
    ``val_x`` holds the frames' coefficients and ``val_rest`` what the basis misses of them: its losses
    are on the scale it trains on, without expanding a patch."""
    import torch
    import torch.nn.functional as F

    net.eval()
    tex_sum, geo_sum, n = 0.0, 0.0, 0
    with torch.no_grad():
        for i in range(0, len(val_x), 16):
            x, v = val_x[i : i + 16].to(dev), val_v[i : i + 16].to(dev)
            if val_rest is not None:
                out, _, _, _ = net(x, v, sample=False)
                terms = net.coefficient_terms(out, x)
                rest = val_rest[i : i + 16].to(dev).mean(0)
                tex_sum += (float(terms["texture"]) + float(rest[0])) * len(x)
                geo_sum += (float(terms["geometry"]) + float(rest[1])) * len(x)
            else:
                x = x.float() / 255.0
                tex, geo, _, _ = net(x, v, sample=False)
                rec = F.l1_loss(tex, x) if cfg.texture_loss == "l1" else F.mse_loss(tex, x)
                tex_sum += float(rec) * len(x)
                geo_sum += float(F.mse_loss(geo, v)) * len(x)
            n += len(x)
    net.train()
    return {"val_texture": tex_sum / n, "val_geometry": geo_sum / n}


def _learned(data: TrainingData, net, b: _Batches, dev, limit: int = 256) -> dict[str, float]:
    """Texture MAE of the posterior-mean reconstruction on (up to ``limit``) training frames, beside the error
    of their mean patch: what tells a model that learned from one that did not."""
    import torch

    pick = torch.as_tensor(np.linspace(0, len(data) - 1, min(limit, len(data))).round().astype(np.int64))
    mean = torch.from_numpy(data.patches.reshape(len(data), -1).mean(0, dtype=np.float64)).float() / 255.0
    mean = mean.reshape(data.patches.shape[1:]).permute(2, 0, 1).to(dev)
    rec_sum = base_sum = 0.0
    with torch.no_grad():
        for i in range(0, len(pick), 16):
            sel = pick[i : i + 16].numpy()
            x = torch.from_numpy(np.ascontiguousarray(data.patches[sel])).permute(0, 3, 1, 2).to(dev).float() / 255.0
            tex, _, _, _ = net(x, b.v_all[sel].to(dev), sample=False)
            rec_sum += float((tex.float() - x).abs().mean()) * len(x)
            base_sum += float((mean - x).abs().mean()) * len(x)
    return {"texture": rec_sum / len(pick), "mean_patch_texture": base_sum / len(pick)}


# -- checkpoint ---------------------------------------------------------------------------------------------
def _checkpoint(ctx: TrainingContext, plan: _Plan, nets: _Nets, epoch: int) -> None:
    """The state after ``epoch``: enough to continue exactly where this run is."""
    model, cfg = nets.model, plan.cfg
    ctx.save_checkpoint(_checkpoint_tensors(model, nets.net, nets.disc, nets.opt_g, nets.opt_d), {
        "preset": plan.preset, "config": cfg.to_dict(), "patch_shape": list(model.patch_shape),
        "vertex_count": model.vertex_count, "vertex_std": model.vertex_std, "seed": plan.seed,
        "epoch": epoch + 1, "steps": nets.steps_done, "world_size": ctx.dist.world, "history": nets.history,
        "opt_g": _optimizer_groups(nets.opt_g), **({"opt_d": _optimizer_groups(nets.opt_d)} if nets.gan else {}),
    })


def _np(t) -> np.ndarray:
    a = t.detach().cpu().numpy()
    return a.reshape(a.shape or (1,))


def _checkpoint_tensors(model, net, disc, opt_g, opt_d) -> dict[str, np.ndarray]:
    out = {f"net.{k}": _np(v) for k, v in net.state_dict().items()}
    out["norm.vertex_mean"] = model.vertex_mean
    for prefix, opt in (("opt_g.", opt_g), ("opt_d.", opt_d)):
        if opt is None:
            continue
        for idx, state in opt.state_dict()["state"].items():
            for key, value in state.items():
                out[f"{prefix}{idx}.{key}"] = _np(value)
    if disc is not None:
        out.update({f"disc.{k}": _np(v) for k, v in disc.state_dict().items()})
    return out


def _optimizer_groups(opt) -> list[dict[str, Any]]:
    groups = opt.state_dict()["param_groups"]
    return json.loads(json.dumps(groups, default=lambda o: list(o) if isinstance(o, tuple) else str(o)))


def _load_module(module, tensors: dict[str, np.ndarray], prefix: str, path: Path) -> None:
    import torch

    state = module.state_dict()
    new = {}
    for key, ref in state.items():
        name = prefix + key
        if name not in tensors:
            raise TrainingError(f"{path}: tensor {name} is missing; the checkpoint is from another network")
        arr = tensors[name]
        if ref.ndim == 0 and arr.shape == (1,):
            arr = arr.reshape(())
        if tuple(arr.shape) != tuple(ref.shape):
            raise TrainingError(f"{path}: tensor {name} has shape {tuple(arr.shape)}, the network expects "
                                f"{tuple(ref.shape)}; the checkpoint is from another network")
        new[key] = torch.from_numpy(np.array(arr)).to(ref.dtype)
    module.load_state_dict(new)


def _load_optimizer(opt, tensors: dict[str, np.ndarray], prefix: str, groups: list[dict[str, Any]],
                    path: Path) -> None:
    import torch

    params = [p for g in opt.param_groups for p in g["params"]]
    state: dict[int, dict[str, Any]] = {}
    for name, arr in tensors.items():
        if not name.startswith(prefix):
            continue
        idx, key = name[len(prefix) :].split(".", 1)
        i = int(idx)
        if i >= len(params):
            raise TrainingError(f"{path}: tensor {name} refers to parameter {i} of {len(params)}")
        t = torch.from_numpy(np.array(arr))
        if key == "step":
            t = t.reshape(())
        elif tuple(t.shape) != tuple(params[i].shape):
            raise TrainingError(f"{path}: tensor {name} has shape {tuple(t.shape)}, the parameter "
                                f"{tuple(params[i].shape)}; the checkpoint is from another network")
        state.setdefault(i, {})[key] = t
    try:
        fixed = [{**g, "betas": tuple(g["betas"])} if "betas" in g else g for g in groups]
        opt.load_state_dict({"state": state, "param_groups": fixed})
    except (ValueError, KeyError, TypeError) as exc:
        raise TrainingError(f"{path}: optimiser state does not fit ({exc})") from None


# -- summary ------------------------------------------------------------------------------------------------
def _finish(data: TrainingData, ctx: TrainingContext, plan: _Plan, nets: _Nets, b: _Batches, n_params: int,
            seconds: float, steps_run: int) -> VAERegionModel:
    """Whiten the latents over the training frames; report the run and have the loss curve drawn beside
    the saved model."""
    cfg, model, history = plan.cfg, nets.model, nets.history
    nets.net.eval()
    learned = _learned(data, nets.net, b, plan.device)
    if cfg.min_gain and learned["texture"] > (1.0 - cfg.min_gain) * learned["mean_patch_texture"]:
        raise TrainingError(
            f"region {ctx.region!r}: after {nets.steps_done} steps the vae reconstructs its own training frames "
            f"no better than their mean patch (texture MAE {learned['texture']:.4f} against "
            f"{learned['mean_patch_texture']:.4f}): it learned nothing, so no model is written; the region may "
            f"not move in this clip, or the clip is too short (the checkpoint {ctx.checkpoint_path} is kept)")
    model.fit_whitening(data.patches, data.vertices)
    model.to("cpu")
    epochs_run = cfg.epochs - plan.start_epoch
    ctx.summary.update({
        "preset": plan.preset, "device": str(plan.device), "world_size": ctx.dist.world, "parameters": n_params,
        "epochs": cfg.epochs, "epochs_run": epochs_run, "resumed_from_epoch": plan.start_epoch,
        "steps": nets.steps_done, "steps_per_epoch": b.n_batches, "batch": b.batch, "seconds": seconds,
        "seconds_per_step": seconds / steps_run if steps_run else None,
        "seconds_per_epoch": seconds / epochs_run if epochs_run > 0 else None,
        "losses": history[-1] if history else None, "history": history,
        "checkpoint": str(ctx.checkpoint_path), "seed": plan.seed, "learned": learned,
        "max_step_over_median": max((h.get("max_step_over_median", 0.0) for h in history), default=None),
    })
    title = f"{ctx.region} ({ctx.plugin}, preset {plan.preset})"

    def loss_curve(folder: Path) -> dict[str, Any]:
        png = _plot_history(history, folder / LOSS_PNG, title)
        return {"loss_png": None if png is None else str(png)}

    ctx.after_save(loss_curve)
    return model


def _plot_history(history: list[dict[str, float]], path: Path, title: str) -> Path | None:
    """Per-epoch losses as a PNG (matplotlib, Agg); None when matplotlib is not installed."""
    if not history:
        return None
    try:
        import matplotlib

        matplotlib.use("Agg", force=True)
        import matplotlib.pyplot as plt
    except ImportError:
        log.warning("matplotlib is not installed: no loss curve written (pip install matplotlib)")
        return None
    epochs = [h["epoch"] for h in history]
    panels = [("reconstruction", ("texture", "val_texture", "geometry", "val_geometry")),
              ("regularisers", ("kl",)), ("adversarial", ("adversarial", "discriminator"))]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, (name, keys) in zip(axes, panels, strict=True):
        for key in keys:
            ys = [h.get(key) for h in history]
            if all(y is not None for y in ys):
                ax.plot(epochs, ys, label=key, ls="--" if key.startswith("val_") else "-")
        if name == "reconstruction":
            ax.set_yscale("log")
        ax.set_title(name)
        ax.set_xlabel("epoch")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, path)
    return path
