"""``facerig train``: fit one region model on a prepared dataset and write it into a head folder (SPEC §1).

A plugin with a ``fit`` classmethod and no iterative training (``pca``) is fitted in one call.  The ``vae``
plugin runs the paper's training loop (§5.1): texture L1 (or L2) + geometry MSE + beta * KL + an
adversarial loss from a PatchGAN discriminator, Adam at the preset's learning rate, the preset's batch.

Files, for head folder HEAD and region NAME::

    HEAD/regions/NAME/           config.json + model.safetensors (written at the end, atomically), loss.png
    HEAD/head.toml               NAME's entry (roi, plugin, path) added or replaced; other regions kept
    HEAD/.train/NAME/checkpoint.safetensors
                                 after every epoch, atomically: network, discriminator and optimiser
                                 tensors, with the run's settings, epoch and loss history as JSON in the
                                 safetensors header (no pickle); ``resume=True`` continues from it

Randomness: torch, numpy and ``random`` are seeded from ``seed`` before the network is built, and again
at the start of every epoch from (seed, epoch, rank); the shuffle order is a function of (seed, epoch).
A resumed run therefore continues exactly as the uninterrupted one would.

Distributed: under ``torchrun`` (``WORLD_SIZE`` > 1) every process trains on its share of the frames
(DistributedSampler) with the networks wrapped in DistributedDataParallel, on gloo (CPU) or NCCL (CUDA);
only rank 0 writes files.

Errors (a dataset from another head, a corrupt or mismatched checkpoint, NaN losses, no CUDA) raise
:class:`TrainingError` with one line that says what is wrong; nothing already on disk is overwritten.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import random
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from facerig.errors import FacerigError

log = logging.getLogger(__name__)

# libgomp's worker threads spin while they wait for each other.  On a machine shared with other work (two
# cores here) a spinning torch runs 10-40x slower: a training step of 0.1 s took 4 s with one core busy
# elsewhere.  Passive waiting costs next to nothing when the cores are free.  It only takes effect if set
# before torch is first imported (train_cli imports this module first); an explicit setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

TRAIN_DIR = ".train"
CHECKPOINT_FILE = "checkpoint.safetensors"
LOSS_PNG = "loss.png"
CHECKPOINT_FORMAT = 1
PCA_LATENT_DIM = 20  # the paper's linear baseline (§6): 20 components
_BUILTIN = {"vae": "facerig_plugins.vae:VAERegionModel", "pca": "facerig_plugins.pca:PCARegionModel"}
_NEUTRAL_TOLERANCE = 0.02  # RMS neutral-shape difference, relative to the mesh's size, that means "another head"


class TrainingError(FacerigError):
    """Training cannot start or cannot go on; the message says why and what was left on disk."""


# -- the entry point --------------------------------------------------------------------------------------
def train_region(
    dataset: str | Path,
    region: str,
    plugin: str | type,
    out_head: str | Path,
    preset: str | None = None,
    epochs: int | None = None,
    device: str = "cpu",
    resume: bool = False,
    seed: int | None = None,
    progress: bool = True,
    registry: Any = None,
) -> dict[str, Any]:
    """Train region ``region`` of ``dataset`` with ``plugin`` into head folder ``out_head``; returns a summary.

    ``preset`` defaults to ``cpu`` on the CPU and ``paper`` on CUDA (plugins with presets only);
    ``epochs`` overrides the preset's.  ``seed`` defaults to 0 (or the checkpoint's when resuming).
    """
    from facerig.capture.dataset import Manifest, load_region_frames
    from facerig.head import RegionSpec

    dataset, out_head = Path(dataset), Path(out_head)
    cls = _plugin_class(plugin, registry)
    name = getattr(cls, "plugin_name", str(plugin))
    manifest = Manifest.load(dataset)
    entry = manifest.region(region)
    spec = RegionSpec(name=region, roi=tuple(int(v) for v in entry.roi), plugin=name, path=f"regions/{region}")
    try:
        spec.validate()
    except ValueError as exc:
        raise TrainingError(f"region {region!r}: {exc}") from None
    if epochs is not None and (isinstance(epochs, bool) or not isinstance(epochs, int) or epochs < 1):
        raise TrainingError(f"epochs: expected a positive integer, got {epochs!r}")
    if preset is not None and _is_iterative(cls):
        try:
            cls.preset_config(preset)
        except ValueError as exc:
            raise TrainingError(f"--preset: {exc}") from None

    train = load_region_frames(dataset, region, "train")
    try:
        val = load_region_frames(dataset, region, "val")
    except FacerigError:
        val = None
    if val is not None and not len(val["patches"]):
        val = None
    for split, frames in (("train", train), ("val", val)):
        if frames is not None:
            _check_frames(dataset, region, split, frames, entry)
    if len(train["patches"]) < 2:
        raise TrainingError(f"{dataset}: region {region!r} has {len(train['patches'])} training frame(s); need 2")

    dist = _Dist.start(device)
    try:
        if dist.is_main:
            _ensure_head(dataset, out_head)
        dist.barrier()
        head = _check_head(dataset, out_head, manifest, entry)
        work = out_head / TRAIN_DIR / region
        ctx = _Run(dataset=dataset, region=region, plugin=name, cls=cls, head_root=out_head, head=head,
                   spec=spec, train=train, val=val, preset=preset, epochs=epochs, device=dist.device,
                   resume=resume, seed=seed, progress=progress, dist=dist, work=work)
        if _is_iterative(cls):
            summary = _train_vae(ctx)
        else:
            summary = _fit_direct(ctx)
        dist.barrier()
        return summary
    finally:
        dist.close()


@dataclasses.dataclass
class _Run:
    """Everything one training run needs, resolved and checked."""

    dataset: Path
    region: str
    plugin: str
    cls: type
    head_root: Path
    head: Any  # facerig.head.Head
    spec: Any  # the RegionSpec written into head.toml
    train: dict[str, Any]
    val: dict[str, Any] | None
    preset: str | None
    epochs: int | None
    device: str
    resume: bool
    seed: int | None
    progress: bool
    dist: _Dist
    work: Path

    @property
    def model_dir(self) -> Path:
        return self.head_root / self.spec.path


# -- plugins ------------------------------------------------------------------------------------------------
def _plugin_class(plugin: str | type, registry: Any) -> type:
    from facerig.errors import PluginError
    from facerig.region_model import RegionModel

    if isinstance(plugin, type):
        return plugin
    if registry is None:
        from facerig.registry import Registry

        registry = Registry()
    try:
        return registry.get("facerig.regions", plugin)
    except PluginError:
        if plugin not in _BUILTIN:
            raise
        # A built-in whose entry point is not (yet) in this installation's metadata.
        import importlib

        module, attr = _BUILTIN[plugin].split(":")
        cls = getattr(importlib.import_module(module), attr)
        if not issubclass(cls, RegionModel):
            raise
        return cls


def _is_iterative(cls: type) -> bool:
    """Plugins trained by the loop here expose ``create`` + ``make_discriminator`` (the vae)."""
    return hasattr(cls, "create") and hasattr(cls, "make_discriminator")


# -- dataset and head checks ------------------------------------------------------------------------------
def _check_frames(dataset: Path, region: str, split: str, frames: dict[str, Any], entry: Any) -> None:
    p, v = frames["patches"], frames["vertices"]
    want = (entry.height, entry.width, 3)
    if p.ndim != 4 or p.shape[1:] != want:
        raise TrainingError(f"{dataset}: region {region!r} {split} patches are {p.shape[1:]}, the manifest's "
                            f"roi says {want}")
    if v.ndim != 3 or v.shape[1:] != (len(entry.vertex_indices), 3) or len(v) != len(p):
        raise TrainingError(f"{dataset}: region {region!r} {split} vertices are {v.shape}, expected "
                            f"({len(p)}, {len(entry.vertex_indices)}, 3)")
    if not np.all(np.isfinite(v)):
        raise TrainingError(f"{dataset}: region {region!r} {split} vertices contain NaN or infinity")


def _ensure_head(dataset: Path, out_head: Path) -> None:
    """Create HEAD from DATASET/head when it has no head.toml (atomically: a copy, then a rename)."""
    from facerig.head import HEAD_FILE

    if (out_head / HEAD_FILE).is_file():
        return
    src = dataset / "head"
    if not (src / HEAD_FILE).is_file():
        raise TrainingError(f"{dataset}: no head/{HEAD_FILE}; is this a dataset written by facerig prepare?")
    if out_head.exists() and (not out_head.is_dir() or any(out_head.iterdir())):
        raise TrainingError(f"{out_head}: exists but is not a head folder (no {HEAD_FILE}); "
                            f"name a new folder or an existing head")
    out_head.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_head.name}.", dir=out_head.parent))
    try:
        shutil.copytree(src, tmp, dirs_exist_ok=True)
        os.chmod(tmp, 0o755)
        if out_head.exists():
            out_head.rmdir()
        os.replace(tmp, out_head)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("created head %s from %s", out_head, src)


def _check_head(dataset: Path, out_head: Path, manifest: Any, entry: Any):
    """Load HEAD and make sure the dataset was made for it; a mismatch is a TrainingError naming it."""
    from facerig.capture.dataset import load_arrays
    from facerig.head import load_head, vertices_in_roi

    head = load_head(out_head)
    w, h = head.spec.texture.width, head.spec.texture.height
    other = f"{dataset} is from another head than {out_head}"
    if (w, h) != (manifest.texture_size, manifest.texture_size):
        raise TrainingError(f"{other}: its texture is {manifest.texture_size}x{manifest.texture_size}, "
                            f"the head's {w}x{h}")
    mesh_path = dataset / "head" / head.spec.mesh.file
    ds_mesh = load_arrays(mesh_path) if mesh_path.is_file() else None
    if ds_mesh is not None:
        dv = np.asarray(ds_mesh.get("vertices", np.zeros((0, 3))), np.float64)
        if dv.shape != head.vertices.shape:
            raise TrainingError(f"{other}: its mesh has {len(dv)} vertices, the head's {len(head.vertices)}")
        if "triangles" in ds_mesh and not np.array_equal(ds_mesh["triangles"], head.triangles):
            raise TrainingError(f"{other}: the meshes' triangles differ")
        size = float(np.linalg.norm(head.vertices.max(0) - head.vertices.min(0))) or 1.0
        rms = float(np.sqrt(np.mean(np.sum((dv - head.vertices) ** 2, axis=1))))
        if rms > _NEUTRAL_TOLERANCE * size:
            raise TrainingError(f"{other}: the neutral shapes differ by {rms:.3g} mesh units RMS "
                                f"({100 * rms / size:.1f}% of the mesh's size)")
    idx = vertices_in_roi(head.uvs, tuple(entry.roi), w, h)
    if not np.array_equal(idx, np.asarray(entry.vertex_indices)):
        raise TrainingError(f"{other}: region {entry.name!r} (roi {list(entry.roi)}) covers "
                            f"{len(entry.vertex_indices)} vertices in the dataset, {len(idx)} other ones in the head")
    return head


# -- writing the result -------------------------------------------------------------------------------------
def _write_region(ctx: _Run, model: Any) -> Path:
    """Save the model folder, then point head.toml's entry for the region at it (both atomic)."""
    from facerig.config import dump_toml, to_table
    from facerig.head import HEAD_FILE, load_head

    model.save(ctx.model_dir)
    # Re-read head.toml now, not the copy from the start of training: another region may have been
    # trained into the same head meanwhile (e.g. eyes and mouth in parallel) and must not be dropped.
    spec = load_head(ctx.head_root).spec
    regions = [r for r in spec.regions if r.name != ctx.region]
    pos = next((i for i, r in enumerate(spec.regions) if r.name == ctx.region), len(regions))
    regions.insert(pos, ctx.spec)
    new = dataclasses.replace(spec, regions=tuple(regions))
    path = ctx.head_root / HEAD_FILE
    fd, tmp = tempfile.mkstemp(prefix=f".{HEAD_FILE}.", dir=ctx.head_root)
    with os.fdopen(fd, "w") as f:
        f.write(dump_toml(to_table(new)))
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)
    return ctx.model_dir


def _metrics(model: Any, frames: dict[str, Any] | None, metres_per_unit: float) -> dict[str, float] | None:
    """Reconstruction errors through encode -> decode (SPEC §6 units)."""
    if frames is None or not len(frames["patches"]):
        return None
    tex_err, geo_err, n = 0.0, 0.0, 0
    for i in range(0, len(frames["patches"]), 16):
        p = frames["patches"][i : i + 16].astype(np.float32) / 255.0
        v = frames["vertices"][i : i + 16]
        if hasattr(model, "encode_batch"):
            z = model.encode_batch(p, v)
        else:
            z = np.stack([model.encode(a, b) for a, b in zip(p, v, strict=True)])
        rp, rv = model.decode_batch(z)
        tex_err += float(np.abs(rp - p).mean()) * len(p)
        geo_err += float(np.abs(rv - v).mean()) * len(p)
        n += len(p)
    return {"texture_mae": tex_err / n, "geometry_mad_m": geo_err / n * metres_per_unit}


def _fit_direct(ctx: _Run) -> dict[str, Any]:
    """Plugins fitted in one call (pca): latent_dim 20 for pca as in the paper, capped at N - 1."""
    if ctx.preset is not None or ctx.epochs is not None or ctx.resume:
        log.warning("plugin %s is fitted in one step: --preset, --epochs and --resume do not apply", ctx.plugin)
    if not hasattr(ctx.cls, "fit"):
        raise TrainingError(f"plugin {ctx.plugin!r} has no training procedure that facerig train knows "
                            f"(neither fit() nor the iterative interface)")
    if not ctx.dist.is_main:
        return {}
    t0 = time.perf_counter()
    patches = ctx.train["patches"].astype(np.float32) / 255.0
    kwargs = {"latent_dim": min(PCA_LATENT_DIM, len(patches) - 1)} if ctx.plugin == "pca" else {}
    try:
        model = ctx.cls.fit(patches, ctx.train["vertices"], **kwargs)
    except ValueError as exc:
        raise TrainingError(f"plugin {ctx.plugin!r} on region {ctx.region!r}: {exc}") from None
    seconds = time.perf_counter() - t0
    path = _write_region(ctx, model)
    mpu = ctx.head.spec.metres_per_unit
    return {"region": ctx.region, "plugin": ctx.plugin, "latent_dim": int(model.latent_dim),
            "train_frames": len(patches), "val_frames": 0 if ctx.val is None else len(ctx.val["patches"]),
            "seconds": seconds, "model": str(path), "head": str(ctx.head_root),
            "metrics": {"train": _metrics(model, ctx.train, mpu), "val": _metrics(model, ctx.val, mpu)}}


# -- the VAE loop -------------------------------------------------------------------------------------------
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


def vae_losses(cfg: Any, net, x, v) -> tuple[Any, dict[str, Any]]:
    """One forward pass: (generator outputs, reconstruction and KL terms); kept apart so tests can poison it.

    ``x`` (B, 3, H, W) in [0, 1], ``v`` (B, 3V) normalised vertices.
    """
    import torch
    import torch.nn.functional as F

    tex, geo, mu, logvar = net(x, v)
    rec_t = F.l1_loss(tex, x) if cfg.texture_loss == "l1" else F.mse_loss(tex, x)
    rec_g = F.mse_loss(geo, v)
    kl = (-0.5 * torch.sum(1 + logvar - mu.pow(2) - logvar.exp(), dim=1)).mean()
    return tex, {"texture": rec_t, "geometry": rec_g, "kl": kl}


_LOSS_KEYS = ("total", "texture", "geometry", "kl", "adversarial", "discriminator")


def _train_vae(ctx: _Run) -> dict[str, Any]:
    import torch

    cls, dist, dev = ctx.cls, ctx.dist, torch.device(ctx.device)
    ck_path = ctx.work / CHECKPOINT_FILE
    patches, verts = ctx.train["patches"], ctx.train["vertices"]
    n_train = len(patches)

    ck = None
    if ctx.resume:
        if not ck_path.is_file():
            raise TrainingError(f"--resume: no checkpoint at {ck_path}; train without --resume to start")
        ck = load_checkpoint(ck_path)
        meta = ck[1]
        for key, want in (("plugin", ctx.plugin), ("region", ctx.region),
                          ("patch_shape", list(patches.shape[1:3])), ("vertex_count", int(verts.shape[1]))):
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
        if ck_path.exists() and dist.is_main:
            log.info("starting afresh: %s will be replaced after the first epoch (--resume continues it)", ck_path)
    if ctx.epochs is not None:
        cfg = dataclasses.replace(cfg, epochs=int(ctx.epochs))
    start_epoch = int(ck[1]["epoch"]) if ck else 0
    if start_epoch > cfg.epochs:
        raise TrainingError(f"{ck_path}: the checkpoint has {start_epoch} epochs already, more than "
                            f"--epochs {cfg.epochs}")

    # The model: fresh (normalisation from the training frames) or the checkpoint's.
    _seed_all(seed)
    if ck:
        tensors, meta = ck
        try:
            model = cls(cfg, tuple(meta["patch_shape"]), int(meta["vertex_count"]), tensors["norm.vertex_mean"],
                        float(meta["vertex_std"]), preset=preset)
        except (KeyError, ValueError) as exc:
            raise TrainingError(f"{ck_path}: cannot rebuild the model ({exc})") from None
    else:
        model = cls.create(cfg, patches, verts, preset=preset)
    net = model.net.to(dev)
    gan = cfg.adversarial_weight > 0
    disc = model.make_discriminator().to(dev) if gan else None
    opt_g = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    opt_d = torch.optim.Adam(disc.parameters(), lr=cfg.lr) if gan else None
    history: list[dict[str, float]] = []
    steps_done = 0
    if ck:
        tensors, meta = ck
        _load_module(net, tensors, "net.", ck_path)
        _load_optimizer(opt_g, tensors, "opt_g.", meta["opt_g"], ck_path)
        if gan:
            if "opt_d" not in meta:
                raise TrainingError(f"{ck_path}: the checkpoint has no discriminator")
            _load_module(disc, tensors, "disc.", ck_path)
            _load_optimizer(opt_d, tensors, "opt_d.", meta["opt_d"], ck_path)
        history = list(meta.get("history", []))
        steps_done = int(meta.get("steps", 0))
        del ck, tensors

    net_t, disc_t = net, disc
    if dist.world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        ids = [dev.index] if dev.type == "cuda" else None
        net_t = DDP(net, device_ids=ids)
        disc_t = DDP(disc, device_ids=ids) if gan else None

    from torch.utils.data import DistributedSampler

    sampler = DistributedSampler(range(n_train), num_replicas=dist.world, rank=dist.rank, shuffle=True, seed=seed)
    per_rank = len(sampler)
    if per_rank < 2:
        raise TrainingError(f"region {ctx.region!r}: {n_train} training frames over {dist.world} processes "
                            f"leave {per_rank} per process; batch norm needs 2")
    batch = min(cfg.batch_size, per_rank)
    n_batches = per_rank // batch + (1 if per_rank % batch >= 2 else 0)  # a last batch of 1 breaks batch norm
    x_all = torch.from_numpy(np.ascontiguousarray(patches)).permute(0, 3, 1, 2)  # (N, 3, H, W) uint8
    v_all = torch.from_numpy(model.normalise_vertices(verts))  # (N, 3V) float32
    val_x = val_v = None
    if ctx.val is not None and dist.is_main:
        val_x = torch.from_numpy(np.ascontiguousarray(ctx.val["patches"])).permute(0, 3, 1, 2)
        val_v = torch.from_numpy(model.normalise_vertices(ctx.val["vertices"]))

    n_params = sum(p.numel() for p in net.parameters())
    if dist.is_main:
        log.info("training %s/%s: plugin %s, preset %s, %d parameters, %d frames (%d val), %d epochs of %d "
                 "steps, batch %d x %d process(es), %s", ctx.head_root, ctx.region, ctx.plugin, preset, n_params,
                 n_train, 0 if ctx.val is None else len(ctx.val["patches"]), cfg.epochs, n_batches, batch,
                 dist.world, dev)
    from tqdm import tqdm

    bar = tqdm(total=cfg.epochs * n_batches, initial=start_epoch * n_batches, desc=f"train {ctx.region}",
               unit="step", disable=not (ctx.progress and dist.is_main), dynamic_ncols=True, leave=True)
    t_start = time.perf_counter()
    steps_run = 0
    try:
        for epoch in range(start_epoch, cfg.epochs):
            _seed_all(seed * 1_000_003 + epoch * 1_009 + dist.rank)
            sampler.set_epoch(epoch)
            order = list(sampler)
            net.train()
            # The adversarial term may start later (VAEConfig.adversarial_start): reconstruction first.
            adversarial = gan and epoch >= int(round(cfg.adversarial_start * cfg.epochs))
            if gan:
                disc.train()
            sums = dict.fromkeys(_LOSS_KEYS, 0.0)
            for b in range(n_batches):
                idx = torch.as_tensor(order[b * batch : (b + 1) * batch])
                x = (x_all[idx].to(dev).float() / 255.0).contiguous()
                v = v_all[idx].to(dev)
                tex, terms = vae_losses(cfg, net_t, x, v)
                loss_g = (cfg.texture_weight * terms["texture"] + cfg.geometry_weight * terms["geometry"]
                          + cfg.kl_weight * terms["kl"])
                loss_d = None
                if adversarial:
                    # Real and fake in separate passes, so batch norm sees the same statistics here
                    # as in the generator's pass below (a mixed batch lets D tell them apart by that).
                    loss_d = 0.5 * (_gan_loss(cfg.gan_loss, disc_t(x), True)
                                    + _gan_loss(cfg.gan_loss, disc_t(tex.detach()), False))
                    _check_finite(dist, ctx, epoch, b, terms, loss_d, None, start_epoch)
                    opt_d.zero_grad(set_to_none=True)
                    loss_d.backward()
                    opt_d.step()
                    adv = _gan_loss(cfg.gan_loss, disc_t(tex), True)
                    terms["adversarial"] = adv
                    loss_g = loss_g + cfg.adversarial_weight * adv
                _check_finite(dist, ctx, epoch, b, terms, loss_d, loss_g, start_epoch)
                opt_g.zero_grad(set_to_none=True)
                loss_g.backward()
                opt_g.step()
                if adversarial:
                    opt_d.zero_grad(set_to_none=True)  # the generator's pass left gradients in D
                now = {"total": loss_g, "discriminator": loss_d, **terms}
                vals = {k: float(now[k].detach()) if now.get(k) is not None else 0.0 for k in _LOSS_KEYS}
                for k in _LOSS_KEYS:
                    sums[k] += vals[k]
                steps_run += 1
                bar.update(1)
                bar.set_postfix(ep=f"{epoch + 1}/{cfg.epochs}", tex=f"{vals['texture']:.4f}",
                                geo=f"{vals['geometry']:.4f}", kl=f"{vals['kl']:.2f}",
                                adv=f"{vals['adversarial']:.3f}", d=f"{vals['discriminator']:.3f}", refresh=False)
            means = dist.mean([sums[k] / n_batches for k in _LOSS_KEYS])
            record = {"epoch": epoch + 1, **{k: m for k, m in zip(_LOSS_KEYS, means, strict=True)}}
            steps_done += n_batches
            if dist.is_main:
                if val_x is not None:
                    record.update(_val_losses(cfg, net, val_x, val_v, dev))
                history.append(record)
                save_checkpoint(ck_path, _checkpoint_tensors(model, net, disc, opt_g, opt_d), {
                    "format": CHECKPOINT_FORMAT, "plugin": ctx.plugin, "region": ctx.region, "preset": preset,
                    "config": cfg.to_dict(), "patch_shape": list(model.patch_shape),
                    "vertex_count": model.vertex_count, "vertex_std": model.vertex_std, "seed": seed,
                    "epoch": epoch + 1, "steps": steps_done, "world_size": dist.world, "history": history,
                    "opt_g": _optimizer_groups(opt_g), **({"opt_d": _optimizer_groups(opt_d)} if gan else {}),
                })
                log.debug("epoch %d: %s", epoch + 1, record)
            dist.barrier()
    finally:
        bar.close()
    seconds = time.perf_counter() - t_start

    summary: dict[str, Any] = {}
    if dist.is_main:
        net.eval()
        model.fit_whitening(patches, verts)
        model.to("cpu")
        path = _write_region(ctx, model)
        png = _plot_history(history, path / LOSS_PNG, f"{ctx.region} ({ctx.plugin}, preset {preset})")
        mpu = ctx.head.spec.metres_per_unit
        summary = {
            "region": ctx.region, "plugin": ctx.plugin, "preset": preset, "device": str(dev),
            "world_size": dist.world, "parameters": n_params, "epochs": cfg.epochs, "epochs_run": cfg.epochs - start_epoch,
            "resumed_from_epoch": start_epoch, "steps": steps_done, "steps_per_epoch": n_batches, "batch": batch,
            "seconds": seconds, "seconds_per_step": seconds / steps_run if steps_run else None,
            "seconds_per_epoch": seconds / (cfg.epochs - start_epoch) if cfg.epochs > start_epoch else None,
            "train_frames": n_train, "val_frames": 0 if ctx.val is None else len(ctx.val["patches"]),
            "losses": history[-1] if history else None, "history": history,
            "metrics": {"train": _metrics(model, ctx.train, mpu), "val": _metrics(model, ctx.val, mpu)},
            "model": str(path), "head": str(ctx.head_root), "checkpoint": str(ck_path),
            "loss_png": None if png is None else str(png), "seed": seed,
        }
    return summary


def _check_finite(dist: _Dist, ctx: _Run, epoch: int, step: int, terms: dict[str, Any], loss_d, loss_g,
                  start_epoch: int) -> None:
    """Raise TrainingError (on every process at once) when a loss is NaN or infinite."""
    import torch

    values = [t for t in (*terms.values(), loss_d, loss_g) if t is not None]
    ok = bool(torch.isfinite(torch.stack([t.detach().float().reshape(()) for t in values])).all())
    if dist.world > 1:
        ok = dist.all_ok(ok)
    if ok:
        return
    parts = ", ".join(f"{k} {float(t.detach()):.4g}" for k, t in terms.items())
    if loss_d is not None:
        parts += f", discriminator {float(loss_d.detach()):.4g}"
    last = ctx.work / CHECKPOINT_FILE
    kept = (f"the checkpoint of epoch {epoch} at {last} is kept" if epoch > 0 and last.exists()
            else "no checkpoint was written")
    raise TrainingError(f"region {ctx.region!r}: the loss is not finite at epoch {epoch + 1}, step {step + 1} "
                        f"({parts}); stopped: {ctx.model_dir} is untouched and {kept}; try a lower learning "
                        f"rate or another --seed")


def _val_losses(cfg: Any, net, val_x, val_v, dev) -> dict[str, float]:
    """Validation reconstruction losses through the posterior means (eval mode)."""
    import torch
    import torch.nn.functional as F

    net.eval()
    tex_sum, geo_sum, n = 0.0, 0.0, 0
    with torch.no_grad():
        for i in range(0, len(val_x), 16):
            x = val_x[i : i + 16].to(dev).float() / 255.0
            v = val_v[i : i + 16].to(dev)
            tex, geo, _, _ = net(x, v, sample=False)
            rec = F.l1_loss(tex, x) if cfg.texture_loss == "l1" else F.mse_loss(tex, x)
            tex_sum += float(rec) * len(x)
            geo_sum += float(F.mse_loss(geo, v)) * len(x)
            n += len(x)
    net.train()
    return {"val_texture": tex_sum / n, "val_geometry": geo_sum / n}


# -- checkpoints ------------------------------------------------------------------------------------------
def save_checkpoint(path: Path, tensors: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    """One safetensors file, the run's JSON in its header; written to a temporary name, then renamed."""
    from safetensors.numpy import save_file

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        save_file({k: np.ascontiguousarray(v) for k, v in tensors.items()}, str(tmp),
                  metadata={"facerig_checkpoint": json.dumps(meta)})
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def load_checkpoint(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(tensors, settings) of a checkpoint; TrainingError when it is missing, truncated or not one."""
    from safetensors import SafetensorError, safe_open
    from safetensors.numpy import load_file

    hint = "delete it or train without --resume"
    try:
        with safe_open(str(path), framework="numpy") as fh:
            raw = (fh.metadata() or {}).get("facerig_checkpoint")
        tensors = load_file(str(path))
    except FileNotFoundError:
        raise TrainingError(f"{path}: no such checkpoint") from None
    except (SafetensorError, OSError, ValueError) as exc:
        raise TrainingError(f"{path}: corrupt or truncated checkpoint ({exc}); {hint}") from None
    if raw is None:
        raise TrainingError(f"{path}: not a facerig checkpoint (no facerig_checkpoint header); {hint}")
    try:
        meta = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise TrainingError(f"{path}: corrupt checkpoint header ({exc}); {hint}") from None
    if not isinstance(meta, dict) or "epoch" not in meta:
        raise TrainingError(f"{path}: malformed checkpoint header; {hint}")
    if int(meta.get("format", -1)) != CHECKPOINT_FORMAT:
        raise TrainingError(f"{path}: checkpoint format {meta.get('format')!r} is not {CHECKPOINT_FORMAT}; {hint}")
    return tensors, meta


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


# -- loss curves --------------------------------------------------------------------------------------------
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


# -- distributed --------------------------------------------------------------------------------------------
class _Dist:
    """The process group under torchrun, or a single process; owns the device choice."""

    def __init__(self, world: int, rank: int, device: str, created: bool) -> None:
        self.world, self.rank, self.device, self._created = world, rank, device, created

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @classmethod
    def start(cls, device: str) -> _Dist:
        import torch

        if device not in ("cpu", "cuda") and not device.startswith("cuda:"):
            raise TrainingError(f"--device {device}: expected cpu or cuda")
        if device.startswith("cuda") and not torch.cuda.is_available():
            build = "a CPU-only build" if torch.version.cuda is None else f"built for CUDA {torch.version.cuda}"
            raise TrainingError(f"--device {device}: no CUDA device is available (torch {torch.__version__}, {build})")
        world = int(os.environ.get("WORLD_SIZE", "1") or 1)
        if world <= 1:
            return cls(1, 0, device, False)
        import torch.distributed as tdist

        local = int(os.environ.get("LOCAL_RANK", "0"))
        if device.startswith("cuda"):
            if local >= torch.cuda.device_count():
                raise TrainingError(f"LOCAL_RANK {local}: only {torch.cuda.device_count()} CUDA device(s) here")
            torch.cuda.set_device(local)
            device = f"cuda:{local}"
        created = False
        if not tdist.is_initialized():
            tdist.init_process_group(backend="nccl" if device.startswith("cuda") else "gloo")
            created = True
        return cls(tdist.get_world_size(), tdist.get_rank(), device, created)

    def barrier(self) -> None:
        if self.world > 1:
            import torch.distributed as tdist

            tdist.barrier()

    def mean(self, values: list[float]) -> list[float]:
        if self.world == 1:
            return [float(v) for v in values]
        import torch
        import torch.distributed as tdist

        t = torch.tensor(values, dtype=torch.float64, device=self._tensor_device())
        tdist.all_reduce(t)
        return (t / self.world).cpu().tolist()

    def all_ok(self, ok: bool) -> bool:
        import torch
        import torch.distributed as tdist

        t = torch.tensor([1 if ok else 0], dtype=torch.int32, device=self._tensor_device())
        tdist.all_reduce(t, op=tdist.ReduceOp.MIN)
        return bool(t.item())

    def _tensor_device(self) -> str:
        return self.device if self.device.startswith("cuda") else "cpu"

    def close(self) -> None:
        if self._created:
            import torch.distributed as tdist

            if tdist.is_initialized():
                tdist.destroy_process_group()
            self._created = False


__all__ = ["TrainingError", "load_checkpoint", "save_checkpoint", "train_region", "vae_losses"]
