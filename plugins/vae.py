"""The ``vae`` region model: the paper's variational autoencoder of a region's texture and vertices (§5.1).

Layout (Paier, Hilsmann & Eisert 2020, Fig. 8)::

    patch (3, H, W) --texture encoder: `blocks` x [conv s2, BN, LReLU, conv, BN, LReLU]--> (C, H/2^b, W/2^b)
    vertices (V*3)  --geometry encoder: [linear, BN, LReLU] per entry of `geometry_hidden`--> (G,)
    [flat texture features, geometry features] --FC bottleneck--> mu, logvar (latent_dim each)
    z = mu + eps * exp(logvar / 2) --FC--> the two feature vectors --mirrored decoders--> patch, vertices

    PatchGAN discriminator (training only): 4 x [conv s2, BN, LReLU], then a 1x1 conv to one channel.

Channels start at ``base_channels`` (32 in the paper) and double per block.  Six full doublings reach
1024 channels and ~40 M parameters, far above the ~9.6 M the paper reports per VAE, so the widths are
capped by ``max_channels``; the ``paper`` preset's cap and bottleneck width put the count near 9.6 M at
the paper's region sizes (eyes 360x100, mouth 470x380): see :func:`parameter_count`.

The fully connected bottleneck has no batch norm (``bottleneck_norm``, off by default; the paper's
figure does not say).  With the paper's batch of 4, batch norm right after the 2-D latent normalises each
feature over the four samples: a decoded patch then depends on the other latents in the batch, the
latent's scale stops mattering (so the KL term can shrink it freely), and the running statistics used at
inference disagree with what training saw.  Measured on a real clip (d18 mouth, 124x100, CPU preset):
with it the texture MAE stalled at the mean training patch's (0.0139 vs 0.0128-0.0172) and the geometry
got *worse* with training; without it both fell steadily.  The KL weight is on the per-texel scale of
the reconstruction losses (means over texels), so ``2e-6`` ~ 1 / (3 H W) is the standard VAE; the
earlier 1e-4 (50x that) let the posterior collapse (posterior sigma rose to the prior's).

The CPU preset also drops batch norm from the geometry path (``geometry_norm``; the paper preset keeps
it): for the same reason as in the bottleneck, with batch 4 it made the geometry error *grow* during
training (d18 mouth, 1,840 steps, normalised vertex MAE train 0.08 -> 0.32) and held the texture back;
without it: geometry 0.076 train / 0.154 val, texture MAE 0.0089 / 0.0118 instead of 0.0125 / 0.0123.

The CPU preset trains without the adversarial term: with the few thousand steps a CPU affords, every
variant tried made the reconstruction worse (d18, 40 epochs, texture MAE train / val): mouth without the
GAN 0.0104 / 0.0128; with it at 1e-2 from the start 0.0149 / 0.0148; at 1e-3 from epoch 20 0.0122 /
0.0159; eyes 0.0105 at epoch 20 before the GAN (1e-2) joined, 0.0179 at epoch 40 after.  The paper
preset keeps it (weight 1e-2; ``adversarial_start`` delays it if wanted).

The ``cpu`` preset's network is :class:`BasisVAENet` (``architecture = "basis"``, issue 10): the encoder's
first layer and the decoder's last are the training frames' principal directions (all of them, up to
``basis_size``), fixed, and what is learned is two small MLPs between the coefficients and the 2-D latent.
A step then costs milliseconds whatever the patch size, so a CPU affords 6,000 steps of 32 frames in a
minute or two, and a decoded patch keeps the frames' full resolution (the conv network's texture path
worked at 16,384 texels and capped its sharpness).  On the held-out frames of d14's mouth at texture 512 it
reaches a texture MAE of 0.0174 where the conv network reached 0.0203, in 65 s instead of 511 s
(docs/models.md, "The basis VAE: the cpu preset since 2026-12-22").

The basis network's ``encode`` refines the encoder's mean (``refine_steps``, ``refine_grid``; the cpu
preset's 50 and 32): from it and from the nearest point of a grid over the -4..+4 box, Adam moves each
frame's latent to where its decode is nearest the frame, as the gplvm model encodes.  The encoder is one
network's guess for every frame and lands short of the decoder's best latent on frames it did not train
on: refined, the held-out texture MAE of the 12 judged regions fell by 6-23% (docs/models.md, "Encoding by
refinement").  The distance costs one small matrix product in coefficient space, so the conv network
(whose distance needs a full decode) does not offer it.

The ``cpu-conv`` recipe (issue 10: the one tuned on one clip at texture 256 did not carry over to other
performers at the default 512).  ``residual_mean``: the decoder adds its output to the training frames' mean patch (in
logits, at full resolution), so a run starts at the mean patch's error rather than at grey and the static
detail (skin, lashes) stays as sharp as the frames even where the texture path works at a lower resolution.
``work_texels`` 16,384 (a mouth of 247x199 is worked on at 142x114): a step costs a third of the full size's,
which buys the steps; ``target_steps`` sizes the run by steps, not epochs, so a 200-frame and a 1,000-frame
clip both finish in about the same time.  Batch 8 (batch norm's statistics over 4 frames were noisy), warm-up
and cosine decay of the 1e-3 rate and gradient clipping at 1.0: the old recipe's single steps reached 10-60x
their epoch's loss (KL 2,189, geometry 54 and 67); the KL weight ramps in over the first 10% of the steps.
Where the VAE still trails PCA-20D on held-out frames: the last 15% of a clip differs from the training
frames' mean mostly at low spatial frequencies (shading as the head turns: on d14's mouth 0.0267 of MAE, of
which 0.0062 is left once a 17-texel box blur of the difference is removed; d3's eyes 0.0760 -> 0.0177).  Twenty
linear components follow such drifts, two latent axes spent on expression cannot, and the run-time Poisson
blend discards them anyway (it keeps the patch's gradients and takes its low frequencies from the head).

Patches of any size are padded (edge replicate) to a multiple of ``2**blocks`` inside the network and
cropped back; losses only see the real texels.  Vertices are normalised by the training frames' mean
shape and one overall standard deviation.  After training, :meth:`VAERegionModel.fit_whitening` stores an
affine map of the encoder means over the training frames to unit covariance, so the latents that
``decode`` and ``encode`` speak are whitened like every built-in model's (SPEC §2) and -4..+4 is the
paper's preview range.

Importing this module does not import torch (plugin discovery must stay light): the networks are built
by :func:`nets` on first use.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any

import numpy as np

from facerig.region_model import RegionModel, TrainingContext, TrainingData, check_rotation

LATENT_BOUND = 4.0  # the paper's preview range; SPEC §2 asks for at least -4..+4
_EIG_FLOOR = 1e-10  # whitening: covariance eigenvalues below this (relative) are lifted to it
_FLOAT16_MIN_VALUES = 1 << 14  # store_float16: weight tensors of fewer values stay float32 (see there)
_FLOAT16_MAX = 65504.0  # store_float16: a weight tensor with larger values stays float32
_GRAM_COLUMNS = 1 << 15  # basis network: columns of the frames handled at once in float64
_BASIS_FLOOR = 1e-8  # basis network: principal components of less variance than this share of the first are dropped
_REFINE_LR = 0.05  # encode refinement: Adam's step in whitened latent units (the box is -4..+4)
_REFINE_GRID_POINTS = 1 << 16  # encode refinement: the most grid points refine_grid may ask for
LOGVAR_RANGE = (-30.0, 20.0)  # training: the posterior's log variance is clamped to this (sigma 3e-7 .. 2e4)
#                               so that one bad step cannot sample a z of 1e30 (a run with Fourier features of z
#                               at the decoder's input, tried and dropped, diverged to kl inf); trained runs
#                               stay well inside (d10 mouth, KL weight 2e-8: -20.9 .. -4.4)


@dataclass(frozen=True)
class VAEConfig:
    """Architecture and training settings; a preset by name is :meth:`VAEConfig.preset`."""

    latent_dim: int = 2  # size of the latent code (the paper: 2 per region)
    blocks: int = 6  # texture encoder/decoder blocks, each halving/doubling the resolution (paper: 6)
    base_channels: int = 32  # channels of the first texture block, doubled per block (paper: 32)
    max_channels: int = 256  # cap on the doubling, which sets the parameter count (paper: ~9.6 M in all)
    geometry_hidden: tuple[int, ...] = (512, 256)  # widths of the geometry encoder layers (decoder mirrors)
    bottleneck: int = 64  # width of the fully connected layer that merges texture and geometry
    bottleneck_norm: bool = False  # batch norm in the bottleneck's FC layers (off: see the module docstring)
    geometry_norm: bool = True  # batch norm in the geometry path's layers (the paper's; off in the cpu preset)
    work_texels: int = 0  # 0: full resolution; else the texture path runs on the patch scaled to at most
    #                       this many texels (area down on the way in, bilinear up on the way out): CPU presets
    leak: float = 0.2  # LeakyReLU slope, everywhere (paper: 0.2)
    disc_channels: int = 64  # channels of the discriminator's first block, doubled per block
    disc_max_channels: int = 512  # cap on the discriminator's channels
    texture_loss: str = "l1"  # "l1" or "l2": reconstruction loss on texels in [0, 1]
    texture_weight: float = 1.0  # weight of the texture reconstruction loss
    geometry_weight: float = 0.1  # weight of the MSE on normalised vertex coordinates
    kl_weight: float = 2e-6  # weight of the KL divergence (summed over latent axes, mean over batch); the
    #                         texture loss is a per-texel mean, so ~1 / (3 H W) is the standard VAE (beta 1)
    adversarial_weight: float = 0.01  # weight of the generator's adversarial loss; 0 turns the GAN off
    adversarial_start: float = 0.0  # share of the epochs trained without the GAN first (0: from the start)
    gan_loss: str = "bce"  # "bce" (the paper: real -> 1, fake -> 0) or "lsgan" (least squares)
    lr: float = 1e-4  # Adam learning rate, generator and discriminator (paper: 1e-4, default betas)
    batch_size: int = 4  # frames per step (per process under DDP) (paper: 4)
    epochs: int = 100  # passes over the training frames (paper: 100)
    # The recipe that carries over to a new performer (issue 10; the module docstring says why).  Every
    # default here is the behaviour of the models trained before these settings existed, so their saved
    # configs, which lack the keys, load as they were trained; the presets switch them on.
    residual_mean: bool = False  # decode the training frames' mean patch (full resolution) plus a residual
    lr_schedule: str = "constant"  # "constant" or "cosine" (decay to 3% of lr over the run, after warm-up)
    warmup_steps: int = 0  # linear learning-rate warm-up over this many steps
    grad_clip: float = 0.0  # clip the generator's gradient norm to this (0: off)
    kl_warmup: float = 0.0  # share of the steps over which the KL weight ramps up from 0
    target_steps: int = 0  # >0: the number of epochs is chosen so the run has about this many steps
    #                        (a clip of 200 frames and one of 1,000 cost the same); --epochs overrides it
    amp: bool = False  # CUDA only: bfloat16 autocast for the forward passes (the paper preset)
    min_frames: int = 2  # fewer training frames are refused: a 2-D manifold cannot be learned from them
    min_gain: float = 0.0  # a run that does not reconstruct its training frames at least this share better
    #                       than their mean patch learned nothing: train fails rather than write it (0: off)
    # The network (issue 10): "conv" is the paper's (Fig. 8); "basis" is the cpu preset's, an MLP encoder and
    # decoder over the coefficients of the training frames' principal components (see BasisVAENet).
    architecture: str = "conv"
    basis_size: int = 1024  # basis: the principal components kept at most (a model keeps min(this, N - 1) for N
    #                         training frames, and its saved config says how many)
    mlp_hidden: tuple[int, ...] = (512, 256)  # basis: the encoder's layer widths (the decoder mirrors them)
    kl_weight_per_texel: float = 0.0  # >0: the KL weight is this over the patch's 3 H W values (replaces
    #                                   kl_weight), so one setting weighs the KL alike at every patch size
    checkpoint_seconds: float = 0.0  # write the checkpoint after an epoch only when this long has passed since
    #                                  the last one (and after the last epoch); 0: after every epoch
    # Encoding (basis only): the encoder's mean is a guess that held-out frames make poor; refining it finds the
    # latent whose decode is nearest the frame, as the gplvm model encodes (VAERegionModel.encode_batch).
    refine_steps: int = 0  # Adam steps on each frame's latent after the encoder (0: the encoder's mean)
    refine_grid: int = 0  # >0: also start from the nearest of a refine_grid ** latent_dim grid over the -4..+4 box

    def validate(self) -> None:
        """Raise ValueError naming the first field out of range."""
        ints = {"work_texels": 0, "latent_dim": 1, "blocks": 1, "base_channels": 1, "max_channels": 1, "bottleneck": 1,
                "disc_channels": 1, "disc_max_channels": 1, "batch_size": 2, "epochs": 1}
        for name, low in ints.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"{name}: expected an integer >= {low}, got {v!r}")
        if self.blocks > 10:
            raise ValueError(f"blocks: at most 10, got {self.blocks}")
        for name in ("bottleneck_norm", "geometry_norm"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: expected true or false, got {getattr(self, name)!r}")
        if not self.geometry_hidden or any(not isinstance(g, int) or g < 1 for g in self.geometry_hidden):
            raise ValueError(f"geometry_hidden: expected positive integers, got {self.geometry_hidden!r}")
        if self.texture_loss not in ("l1", "l2"):
            raise ValueError(f"texture_loss: expected 'l1' or 'l2', got {self.texture_loss!r}")
        if self.gan_loss not in ("bce", "lsgan"):
            raise ValueError(f"gan_loss: expected 'bce' or 'lsgan', got {self.gan_loss!r}")
        for name in ("leak", "texture_weight", "geometry_weight", "kl_weight", "adversarial_weight"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: expected a finite number >= 0, got {v!r}")
        if not (isinstance(self.adversarial_start, (int, float)) and 0 <= self.adversarial_start <= 1):
            raise ValueError(f"adversarial_start: expected a share of the epochs in [0, 1], got {self.adversarial_start!r}")
        if not (isinstance(self.lr, (int, float)) and 0 < self.lr < 1):
            raise ValueError(f"lr: expected a number in (0, 1), got {self.lr!r}")
        if self.lr_schedule not in ("constant", "cosine"):
            raise ValueError(f"lr_schedule: expected 'constant' or 'cosine', got {self.lr_schedule!r}")
        for name in ("residual_mean", "amp"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: expected true or false, got {getattr(self, name)!r}")
        for name in ("warmup_steps", "target_steps", "min_frames", "refine_steps", "refine_grid"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{name}: expected an integer >= 0, got {v!r}")
        if not (isinstance(self.grad_clip, (int, float)) and math.isfinite(self.grad_clip) and self.grad_clip >= 0):
            raise ValueError(f"grad_clip: expected a finite number >= 0, got {self.grad_clip!r}")
        if not (isinstance(self.min_gain, (int, float)) and 0 <= self.min_gain < 1):
            raise ValueError(f"min_gain: expected a share in [0, 1), got {self.min_gain!r}")
        if not (isinstance(self.kl_warmup, (int, float)) and 0 <= self.kl_warmup <= 1):
            raise ValueError(f"kl_warmup: expected a share of the steps in [0, 1], got {self.kl_warmup!r}")
        if self.architecture not in ("conv", "basis"):
            raise ValueError(f"architecture: expected 'conv' or 'basis', got {self.architecture!r}")
        if isinstance(self.basis_size, bool) or not isinstance(self.basis_size, int) or self.basis_size < 1:
            raise ValueError(f"basis_size: expected an integer >= 1, got {self.basis_size!r}")
        if not self.mlp_hidden or any(isinstance(g, bool) or not isinstance(g, int) or g < 1 for g in self.mlp_hidden):
            raise ValueError(f"mlp_hidden: expected positive integers, got {self.mlp_hidden!r}")
        for name in ("kl_weight_per_texel", "checkpoint_seconds"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: expected a finite number >= 0, got {v!r}")
        if self.refine_grid ** self.latent_dim > _REFINE_GRID_POINTS:
            raise ValueError(f"refine_grid: {self.refine_grid} ** {self.latent_dim} latent axes is more than "
                             f"{_REFINE_GRID_POINTS} grid points; lower it or set it to 0")
        if self.architecture != "basis" and (self.refine_steps or self.refine_grid):
            raise ValueError("refine_steps: refining the latent needs the basis network (architecture 'basis'), "
                             "where the distance to a frame costs one small matrix product; set it to 0")
        if self.architecture == "basis":
            if self.texture_loss != "l2":
                raise ValueError("texture_loss: the basis network's loss is the squared error of the coefficients "
                                 "(an L2 on the texels); set it to 'l2'")

    @classmethod
    def preset(cls, name: str) -> VAEConfig:
        try:
            return PRESETS[name]
        except KeyError:
            raise ValueError(f"no vae preset {name!r} (presets: {', '.join(PRESETS)})") from None

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["geometry_hidden"] = list(self.geometry_hidden)
        d["mlp_hidden"] = list(self.mlp_hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> VAEConfig:
        """Rebuild from :meth:`to_dict`; unknown keys and bad values raise ValueError naming them."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"config: unknown vae setting {unknown[0]!r}")
        d = dict(d)
        if "geometry_hidden" in d:
            if not isinstance(d["geometry_hidden"], (list, tuple)):
                raise ValueError(f"geometry_hidden: expected a list of integers, got {d['geometry_hidden']!r}")
            d["geometry_hidden"] = tuple(d["geometry_hidden"])
        if "mlp_hidden" in d:
            if not isinstance(d["mlp_hidden"], (list, tuple)):
                raise ValueError(f"mlp_hidden: expected a list of integers, got {d['mlp_hidden']!r}")
            d["mlp_hidden"] = tuple(d["mlp_hidden"])
        cfg = cls(**d)
        cfg.validate()
        return cfg


# CPU (issue 10): the basis network (BasisVAENet), trained on the coefficients of the training frames'
# principal components, so a step costs milliseconds however large the patch: 6,000 steps of 32 frames
# in about a minute a region on 2 cores (batch 16 let one step of d9's mouth reach 15.5x its epoch's
# median as the KL ramp ended; 32: 2.3).  The reconstruction loss is the squared error of the joint
# texture + geometry vector, the two weighted as the pca and gplvm models weigh them; the KL weight is
# one over the patch's 3 H W values (the standard VAE's per-texel scale).  Warm-up, cosine decay,
# clipping and the KL ramp as in cpu-conv.  Why: docs/models.md, "The basis VAE: the cpu preset since
# 2026-12-22".  Encoding refines the encoder's mean (50 Adam steps, and a start from the nearest point of
# a 32 x 32 grid): held-out MAE 6-23% lower on the 12 judged regions (docs/models.md, "Encoding by
# refinement").
_CPU = VAEConfig(architecture="basis", basis_size=1024, mlp_hidden=(512, 256), texture_loss="l2",
                 texture_weight=1.0, geometry_weight=1.0, kl_weight_per_texel=1.0, adversarial_weight=0.0,
                 lr=1e-3, batch_size=32, epochs=100, target_steps=6000, lr_schedule="cosine", warmup_steps=100,
                 grad_clip=1.0, kl_warmup=0.1, min_frames=48, min_gain=0.1, checkpoint_seconds=30.0,
                 refine_steps=50, refine_grid=32)

PRESETS: dict[str, VAEConfig] = {
    # The paper's network and schedule; widths capped so the VAE has ~9.6 M parameters (§6).  On CUDA the
    # forward passes run in bfloat16 autocast (``amp``): float16's range needs a loss scaler with a GAN and
    # batch norm, bfloat16's does not.
    "paper": VAEConfig(amp=True, min_frames=48, min_gain=0.1),
    # CPU (issue 10): the basis network; why each setting: _CPU above.
    "cpu": _CPU,
    # The cpu preset with an adversarial term over coefficients (CoefficientDiscriminator) for the second
    # half of the steps: the discriminator judges decodes between two training frames' latents, so the
    # decoder learns to give sharp patches there instead of averages.  Sharper held out, at a few percent
    # of texture MAE: docs/models.md, "An adversarial term for the basis VAE".
    "cpu-adversarial": dataclasses.replace(_CPU, adversarial_weight=3e-5, adversarial_start=0.5),
    # The cpu preset before the basis network (the demo head's VAEs are this): any clip in about 12 minutes
    # per region on 2 cores (about 2,500 steps of 8 frames, whatever the clip's length); the texture path works at 128x128 texels' worth (16,384) and adds the full-resolution
    # mean patch, so static detail keeps its sharpness.  Adam at 1e-3 (ten times the paper's rate: a CPU run
    # has a few thousand steps, not ~50,000), warmed up, cosine-decayed, gradients clipped; the KL term ramps
    # in over the first 10% of the steps.  Why each: the module docstring.
    "cpu-conv": VAEConfig(blocks=5, base_channels=16, max_channels=128, geometry_hidden=(256, 128), bottleneck=64,
                          work_texels=16384, disc_channels=16, disc_max_channels=64, lr=1e-3, batch_size=8,
                          epochs=100, target_steps=2500, adversarial_weight=0.0, geometry_norm=False,
                          residual_mean=True, lr_schedule="cosine", warmup_steps=100, grad_clip=1.0, kl_warmup=0.1,
                          min_frames=48, min_gain=0.1),
    # Tests: seconds on a tiny synthetic region.
    "tiny": VAEConfig(blocks=3, base_channels=8, max_channels=16, geometry_hidden=(32,), bottleneck=16,
                      disc_channels=8, disc_max_channels=16, lr=1e-3, epochs=2),
}


def work_shape(patch_shape: tuple[int, int], work_texels: int) -> tuple[int, int]:
    """The (height, width) the texture path sees: the patch, scaled down to ``work_texels`` if that is set."""
    h, w = int(patch_shape[0]), int(patch_shape[1])
    if work_texels <= 0 or h * w <= work_texels:
        return h, w
    s = math.sqrt(work_texels / (h * w))
    return max(1, int(h * s)), max(1, int(w * s))


def padded_shape(patch_shape: tuple[int, int], blocks: int) -> tuple[int, int]:
    """The (height, width) the texture path works on: each side rounded up to a multiple of 2**blocks."""
    m = 2**blocks
    return (-(-patch_shape[0] // m) * m, -(-patch_shape[1] // m) * m)


def texture_channels(cfg: VAEConfig) -> list[int]:
    """Output channels of the texture encoder blocks: base, doubled per block, capped."""
    return [min(cfg.base_channels * 2**i, cfg.max_channels) for i in range(cfg.blocks)]


def parameter_count(cfg: VAEConfig, patch_shape: tuple[int, int], vertex_count: int) -> int:
    """Trainable parameters of the VAE (without the discriminator), computed without torch."""
    lin = lambda cin, cout: cin * cout + cout  # noqa: E731
    if cfg.architecture == "basis":  # the fixed basis is a buffer, not a parameter
        widths = [cfg.basis_size, *cfg.mlp_hidden]
        n = sum(lin(a, b) for a, b in zip(widths[:-1], widths[1:], strict=True)) + 2 * lin(widths[-1], cfg.latent_dim)
        back = [cfg.latent_dim, *cfg.mlp_hidden[::-1], cfg.basis_size]
        return n + sum(lin(a, b) for a, b in zip(back[:-1], back[1:], strict=True))
    chans = texture_channels(cfg)
    conv = lambda cin, cout, k: cin * cout * k * k + cout  # noqa: E731
    bn = lambda c: 2 * c  # noqa: E731
    n = 0
    cin = 3
    for c in chans:  # encoder blocks
        n += conv(cin, c, 3) + bn(c) + conv(c, c, 3) + bn(c)
        cin = c
    outs = chans[::-1][1:] + [chans[0]]
    for cout in outs:  # decoder blocks: transposed conv 4x4 then conv 3x3
        n += conv(cin, cout, 4) + bn(cout) + conv(cout, cout, 3) + bn(cout)
        cin = cout
    n += conv(chans[0], 3, 3)  # to RGB
    gbn = bn if cfg.geometry_norm else (lambda c: 0)  # noqa: E731
    g = 3 * vertex_count
    for h in cfg.geometry_hidden:
        n += lin(g, h) + gbn(h)
        g = h
    hp, wp = padded_shape(work_shape(patch_shape, cfg.work_texels), cfg.blocks)
    feat = chans[-1] * (hp >> cfg.blocks) * (wp >> cfg.blocks)
    merged = feat + cfg.geometry_hidden[-1]
    fbn = bn if cfg.bottleneck_norm else (lambda c: 0)  # noqa: E731
    n += lin(merged, cfg.bottleneck) + fbn(cfg.bottleneck) + 2 * lin(cfg.bottleneck, cfg.latent_dim)
    n += lin(cfg.latent_dim, cfg.bottleneck) + fbn(cfg.bottleneck) + lin(cfg.bottleneck, merged) + fbn(merged)
    g = cfg.geometry_hidden[-1]
    for h in list(cfg.geometry_hidden[::-1][1:]):
        n += lin(g, h) + gbn(h)
        g = h
    n += lin(g, 3 * vertex_count)
    return n


@functools.cache
def nets():
    """The torch modules (imported on first use): ``(VAENet, PatchDiscriminator)``."""
    import torch
    import torch.nn.functional as F
    from torch import nn

    class EncoderBlock(nn.Module):
        """conv 3x3 stride 2, BN, LReLU, conv 3x3, BN, LReLU: (cin, h, w) -> (cout, h/2, w/2)."""

        def __init__(self, cin: int, cout: int, leak: float) -> None:
            super().__init__()
            self.body = nn.Sequential(
                nn.Conv2d(cin, cout, 3, stride=2, padding=1), nn.BatchNorm2d(cout), nn.LeakyReLU(leak),
                nn.Conv2d(cout, cout, 3, padding=1), nn.BatchNorm2d(cout), nn.LeakyReLU(leak),
            )

        def forward(self, x):
            return self.body(x)

    class DecoderBlock(nn.Module):
        """transposed conv 4x4 stride 2, BN, LReLU, conv 3x3, BN, LReLU: (cin, h, w) -> (cout, 2h, 2w)."""

        def __init__(self, cin: int, cout: int, leak: float) -> None:
            super().__init__()
            self.body = nn.Sequential(
                nn.ConvTranspose2d(cin, cout, 4, stride=2, padding=1), nn.BatchNorm2d(cout), nn.LeakyReLU(leak),
                nn.Conv2d(cout, cout, 3, padding=1), nn.BatchNorm2d(cout), nn.LeakyReLU(leak),
            )

        def forward(self, x):
            return self.body(x)

    def dense(cin: int, cout: int, leak: float, norm: bool = True) -> nn.Sequential:
        """linear, BN (unless ``norm`` is off), LReLU."""
        if not norm:
            return nn.Sequential(nn.Linear(cin, cout), nn.LeakyReLU(leak))
        return nn.Sequential(nn.Linear(cin, cout), nn.BatchNorm1d(cout), nn.LeakyReLU(leak))

    class VAENet(nn.Module):
        """Texture and geometry paths joined in a fully connected bottleneck (Fig. 8)."""

        def __init__(self, cfg: VAEConfig, patch_shape: tuple[int, int], vertex_count: int) -> None:
            super().__init__()
            self.patch_shape = tuple(patch_shape)
            self.work_shape = work_shape(self.patch_shape, cfg.work_texels)
            self.padded = padded_shape(self.work_shape, cfg.blocks)
            chans = texture_channels(cfg)
            self.feat_shape = (chans[-1], self.padded[0] >> cfg.blocks, self.padded[1] >> cfg.blocks)
            feat = math.prod(self.feat_shape)
            geo = cfg.geometry_hidden[-1]
            self.split = (feat, geo)
            leak = cfg.leak

            self.tex_enc = nn.Sequential(*[EncoderBlock(a, b, leak) for a, b in zip([3, *chans[:-1]], chans, strict=True)])
            widths = [3 * vertex_count, *cfg.geometry_hidden]
            gn = cfg.geometry_norm
            self.geo_enc = nn.Sequential(*[dense(a, b, leak, gn) for a, b in zip(widths[:-1], widths[1:], strict=True)])
            bn = cfg.bottleneck_norm
            self.fc_enc = dense(feat + geo, cfg.bottleneck, leak, bn)
            self.fc_mu = nn.Linear(cfg.bottleneck, cfg.latent_dim)
            self.fc_logvar = nn.Linear(cfg.bottleneck, cfg.latent_dim)

            self.fc_dec = nn.Sequential(dense(cfg.latent_dim, cfg.bottleneck, leak, bn),
                                        dense(cfg.bottleneck, feat + geo, leak, bn))
            outs = [*chans[::-1][1:], chans[0]]
            self.tex_dec = nn.Sequential(*[DecoderBlock(a, b, leak) for a, b in zip(chans[::-1], outs, strict=True)])
            self.to_rgb = nn.Conv2d(chans[0], 3, 3, padding=1)
            if cfg.residual_mean:  # the training frames' mean patch as logits, set by VAERegionModel.create
                self.register_buffer("mean_logit", torch.zeros(1, 3, *self.patch_shape))
            back = widths[::-1]  # geometry_hidden reversed, then 3V
            self.geo_dec = nn.Sequential(*[dense(a, b, leak, gn) for a, b in zip(back[:-2], back[1:-1], strict=True)],
                                         nn.Linear(back[-2], back[-1]))

        def pad(self, x):
            """(N, 3, H, W) in [0, 1] -> (N, 3, Hp, Wp): scaled to the working size, edges replicated."""
            if self.work_shape != self.patch_shape:
                x = F.interpolate(x, size=self.work_shape, mode="area")
            h, w = self.work_shape
            ph, pw = self.padded
            if (ph, pw) == (h, w):
                return x
            return F.pad(x, (0, pw - w, 0, ph - h), mode="replicate")

        def encode(self, patches, verts):
            """patches (N, 3, H, W) in [0, 1], normalised vertices (N, 3V) -> mu, logvar (N, D)."""
            t = self.tex_enc(self.pad(patches) * 2.0 - 1.0).flatten(1)  # (N, C*h*w)
            g = self.geo_enc(verts)  # (N, G)
            h = self.fc_enc(torch.cat([t, g], 1))  # (N, bottleneck)
            return self.fc_mu(h), self.fc_logvar(h)

        def decode(self, z):
            """(N, D) latents (unwhitened) -> patches (N, 3, H, W) in [0, 1], normalised vertices (N, 3V)."""
            t, g = self.fc_dec(z).split(self.split, 1)
            x = self.tex_dec(t.reshape(-1, *self.feat_shape))  # (N, C0, Hp, Wp)
            x = self.to_rgb(x)[..., : self.work_shape[0], : self.work_shape[1]]
            if self.work_shape != self.patch_shape:
                x = F.interpolate(x, size=self.patch_shape, mode="bilinear", align_corners=False)
            if hasattr(self, "mean_logit"):
                x = x + self.mean_logit
            return torch.sigmoid(x), self.geo_dec(g)

        def forward(self, patches, verts, sample: bool = True):
            """-> (patches, vertices, mu, logvar); ``sample`` draws z by reparameterisation, else z = mu."""
            mu, logvar = self.encode(patches, verts)
            logvar = logvar.clamp(*LOGVAR_RANGE)
            z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar) if sample else mu
            tex, geo = self.decode(z)
            return tex, geo, mu, logvar

    class PatchDiscriminator(nn.Module):
        """PatchGAN: 4 x [conv 4x4 stride 2, BN, LReLU], then a 1x1 conv to one logit per patch."""

        def __init__(self, cfg: VAEConfig) -> None:
            super().__init__()
            layers: list[nn.Module] = []
            cin = 3
            for i in range(4):
                cout = min(cfg.disc_channels * 2**i, cfg.disc_max_channels)
                layers += [nn.Conv2d(cin, cout, 4, stride=2, padding=1), nn.BatchNorm2d(cout),
                           nn.LeakyReLU(cfg.leak)]
                cin = cout
            layers.append(nn.Conv2d(cin, 1, 1))
            self.body = nn.Sequential(*layers)

        def forward(self, x):
            """(N, 3, H, W) in [0, 1] -> (N, 1, H/16, W/16) logits: high means real."""
            h, w = x.shape[-2:]
            if h < 16 or w < 16:  # four halvings need 16 texels a side
                x = F.pad(x, (0, max(0, 16 - w), 0, max(0, 16 - h)), mode="replicate")
            return self.body(x * 2.0 - 1.0)

    return VAENet, PatchDiscriminator


@functools.cache
def basis_net():
    """The basis network's torch module classes (imported on first use): ``(BasisVAENet,
    CoefficientDiscriminator)``."""
    import torch
    from torch import nn

    def mlp(widths: list[int], leak: float) -> list[nn.Module]:
        """[linear, LReLU] from each width to the next."""
        return [m for a, b in zip(widths[:-1], widths[1:], strict=True) for m in (nn.Linear(a, b), nn.LeakyReLU(leak))]

    class BasisVAENet(nn.Module):
        """The cpu preset's VAE: MLPs over the coefficients of the training frames' principal components.

        A frame is the joint vector ``[patch (C, H, W) flattened, normalised vertices * geometry_scale]``
        minus the training frames' mean, with the geometry scaled to the texture's total variance (as the
        ``pca`` and ``gplvm`` models weigh them).  The encoder's first layer is the fixed projection on the
        ``basis_size`` leading principal directions of the training frames (``basis``, orthonormal rows) and
        the decoder's last the fixed expansion back: the learned layers in between are small MLPs, so a
        training step costs the same for any patch size, and the decoded patch keeps the training frames'
        full resolution.  Because the basis is orthonormal, the squared error of the coefficients is the
        squared error of the joint vector within the basis' span: training runs on coefficients alone
        (:meth:`coefficient_terms`) and never touches a full-size patch.

        The same ``encode`` / ``decode`` / ``forward`` signatures as the conv network, so the model class,
        whitening, checkpoints and ``facerig eval`` treat both alike.
        """

        coefficient_space = True

        def __init__(self, cfg: VAEConfig, patch_shape: tuple[int, int], vertex_count: int) -> None:
            super().__init__()
            self.patch_shape = tuple(patch_shape)
            self.texels = 3 * self.patch_shape[0] * self.patch_shape[1]
            joint = self.texels + 3 * int(vertex_count)
            r, leak = cfg.basis_size, cfg.leak
            # Set from the training frames by fit_basis (VAERegionModel.create); saved with the weights.
            self.register_buffer("mean", torch.zeros(joint))
            self.register_buffer("basis", torch.zeros(r, joint))
            self.register_buffer("live", torch.zeros(r))  # 1 for the basis rows in use, 0 beyond the rank
            self.register_buffer("geometry_scale", torch.ones(()))
            self.register_buffer("coefficient_scale", torch.ones(()))
            hidden = list(cfg.mlp_hidden)
            self.enc = nn.Sequential(*mlp([r, *hidden], leak))
            self.fc_mu = nn.Linear(hidden[-1], cfg.latent_dim)
            self.fc_logvar = nn.Linear(hidden[-1], cfg.latent_dim)
            self.dec = nn.Sequential(*mlp([cfg.latent_dim, *hidden[::-1]], leak), nn.Linear(hidden[0], r))

        @torch.no_grad()
        def fit_basis(self, patches, verts) -> None:
            """Principal directions, mean and scales from the training frames: ``patches`` (N, 3, H, W) in
            [0, 1], ``verts`` (N, 3V) normalised.  Through the N x N Gram matrix (N frames, not texels)."""
            x = patches.reshape(len(patches), -1).float()
            v = verts.float()
            mt, mv = x.mean(0), v.mean(0)
            tex_var, geo_var = float(((x - mt) ** 2).sum()), float(((v - mv) ** 2).sum())
            gs = math.sqrt(tex_var / geo_var) if geo_var > 1e-12 and tex_var > 0 else 1.0
            self.geometry_scale.fill_(gs)
            self.mean.copy_(torch.cat([mt, mv * gs]))
            y = torch.cat([x, v * gs], 1) - self.mean
            # The Gram matrix and the rows in float64, a block of columns at a time (y itself in float64 would
            # be twice the memory): in float32 the small components' rows came out far from unit length, and
            # the coefficients' squared error was then not the texels' (held-out MAE 0.0218 against 0.0160).
            cols = range(0, y.shape[1], _GRAM_COLUMNS)
            gram = sum(y[:, c : c + _GRAM_COLUMNS].double() @ y[:, c : c + _GRAM_COLUMNS].double().T for c in cols)
            vals, vecs = torch.linalg.eigh(gram)
            order = torch.argsort(vals, descending=True)
            vals, vecs = vals[order], vecs[:, order]
            keep = int(min(len(self.live), int((vals > vals[0].clamp_min(1e-300) * _BASIS_FLOOR).sum())))
            self.basis.zero_()
            self.live.zero_()
            if keep:
                proj = vecs[:, :keep].T / vals[:keep].sqrt()[:, None]  # (keep, N) float64
                for c in cols:
                    self.basis[:keep, c : c + _GRAM_COLUMNS] = (proj @ y[:, c : c + _GRAM_COLUMNS].double()).float()
                self.live[:keep] = 1.0
                coeffs = y @ self.basis[:keep].T
                self.coefficient_scale.fill_(float(coeffs.pow(2).mean().sqrt().clamp_min(1e-8)))

        def centred(self, patches, verts):
            """(N, 3, H, W) patches in [0, 1] and (N, 3V) normalised vertices -> (N, joint) minus the mean."""
            j = torch.cat([patches.reshape(len(patches), -1).float(), verts.float() * self.geometry_scale], 1)
            return j - self.mean

        def coefficients(self, patches, verts):
            """(N, 3, H, W) patches in [0, 1] and (N, 3V) normalised vertices -> (N, basis_size)."""
            return self.centred(patches, verts) @ self.basis.T

        def residual(self, patches, verts):
            """Per frame squared norms of what the basis misses, per texel value like
            :meth:`coefficient_terms`: ``(coefficients, texture rest (N,), geometry rest (N,))``.  A held-out
            frame's squared error is its coefficients' plus these: exactly in sum (the rest is orthogonal to
            the basis), and texture and geometry each to within a cross term of the two that the sum cancels."""
            j = self.centred(patches, verts)
            c = j @ self.basis.T
            rest = j - c @ self.basis
            tex = rest[:, : self.texels].pow(2).sum(1) / self.texels
            return c, tex, rest[:, self.texels :].pow(2).sum(1) / self.texels

        def expand(self, c):
            """(N, basis_size) coefficients -> patches (N, 3, H, W) clamped to [0, 1], normalised vertices."""
            j = c @ self.basis + self.mean
            tex = j[:, : self.texels].reshape(len(c), 3, *self.patch_shape).clamp(0.0, 1.0)
            return tex, j[:, self.texels :] / self.geometry_scale

        def encode_coefficients(self, c):
            h = self.enc(c / self.coefficient_scale)
            return self.fc_mu(h), self.fc_logvar(h)

        def decode_coefficients(self, z):
            return self.dec(z) * self.coefficient_scale * self.live

        def encode(self, patches, verts):
            """patches (N, 3, H, W) in [0, 1], normalised vertices (N, 3V) -> mu, logvar (N, D)."""
            return self.encode_coefficients(self.coefficients(patches, verts))

        def decode(self, z):
            """(N, D) latents (unwhitened) -> patches (N, 3, H, W) in [0, 1], normalised vertices (N, 3V)."""
            return self.expand(self.decode_coefficients(z))

        def forward(self, x, verts, sample: bool = True):
            """Patches and vertices -> (patches, vertices, mu, logvar), as the conv network; or, given (N,
            basis_size) coefficients as ``x``, -> (coefficients, None, mu, logvar) (training's fast path)."""
            c = x if x.ndim == 2 else self.coefficients(x, verts)
            mu, logvar = self.encode_coefficients(c)
            logvar = logvar.clamp(*LOGVAR_RANGE)
            z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar) if sample else mu
            out = self.decode_coefficients(z)
            if x.ndim == 2:
                return out, None, mu, logvar
            tex, geo = self.expand(out)
            return tex, geo, mu, logvar

        def coefficient_terms(self, predicted, target) -> dict:
            """Squared errors per texel value of (N, basis_size) coefficients: ``texture`` (the texels' MSE)
            and ``geometry`` (the vertices' share of the joint error, on the same per-texel scale), within
            the basis' span.  Only the geometry columns of the basis are expanded (3V of them)."""
            d = (predicted - target) * self.live
            geo = d @ self.basis[:, self.texels :]
            total, geo_sq = d.pow(2).sum(1), geo.pow(2).sum(1)
            return {"texture": (total - geo_sq).clamp_min(0.0).mean() / self.texels,
                    "geometry": geo_sq.mean() / self.texels}

        def between(self, mu):
            """(B, D) latents -> (B, basis_size) decodes at a uniform random point between each latent and
            the next one in the batch: what the adversarial term judges (a cross-fade of two frames is
            exactly what a sharp decoder should not give there)."""
            a = torch.rand(len(mu), 1, device=mu.device, dtype=mu.dtype)
            return self.decode_coefficients(a * mu + (1 - a) * mu.roll(1, 0))

    class CoefficientDiscriminator(nn.Module):
        """The basis network's discriminator: an MLP over a frame's coefficients (in units of the training
        frames' RMS coefficient, ``coefficient_scale``, saved with it) to one logit."""

        def __init__(self, cfg: VAEConfig, basis_size: int) -> None:
            super().__init__()
            self.register_buffer("coefficient_scale", torch.ones(()))
            self.body = nn.Sequential(*mlp([basis_size, *cfg.mlp_hidden], cfg.leak), nn.Linear(cfg.mlp_hidden[-1], 1))

        def forward(self, c):
            return self.body(c / self.coefficient_scale)

    return BasisVAENet, CoefficientDiscriminator


def build_net(cfg: VAEConfig, patch_shape: tuple[int, int], vertex_count: int):
    """The network ``cfg.architecture`` names, untrained."""
    cls = basis_net()[0] if cfg.architecture == "basis" else nets()[0]
    return cls(cfg, patch_shape, vertex_count)


class VAERegionModel(RegionModel):
    """The paper's VAE: ``decode_batch`` and ``encode`` work in whitened latent units.

    :meth:`from_training` (``facerig train``) runs the loop in :mod:`facerig_plugins.vae_training`.  By hand:
    build an untrained one with :meth:`create`, train ``model.net``, then call :meth:`fit_whitening` with the
    training frames before saving.
    """

    plugin_name = "vae"
    whitened = True
    presets = tuple(PRESETS)
    trains_in_epochs = True
    distributed_training = True
    #: Store the large weight tensors (conv and linear, at least 16,384 values: ~98% of the bytes) as
    #: float16, upcast to float32 on load: half the file.  The small ones stay float32 at no real cost:
    #: they are the shallow full-resolution layers (all tensors in float16 moved the demo mouth's eval PSNR
    #: by 0.003 dB, ``to_rgb`` alone by 0.0016; with the small ones kept, 0.0003), and so do biases, norms
    #: and the whitening.  Off by default (a saved model decodes bit for bit as trained); the demo head
    #: sets it to stay within SPEC §3's 20 MB.  A loaded model keeps the precision it was stored in.
    #: Files stay format_version 1: safetensors records each tensor's dtype and ``load_state_dict`` casts,
    #: so earlier facerig versions read these files correctly too.
    store_float16 = False

    def __init__(self, config: VAEConfig, patch_shape: tuple[int, int], vertex_count: int,
                 vertex_mean: np.ndarray, vertex_std: float, preset: str | None = None) -> None:
        config.validate()
        vertex_mean = np.asarray(vertex_mean, dtype=np.float32)
        if vertex_mean.shape != (vertex_count, 3) or not np.all(np.isfinite(vertex_mean)):
            raise ValueError(f"vertex_mean: expected finite shape ({vertex_count}, 3), got {vertex_mean.shape}")
        if not (math.isfinite(vertex_std) and vertex_std > 0):
            raise ValueError(f"vertex_std: expected a positive finite number, got {vertex_std!r}")
        self.config = config
        self.preset = preset
        self.latent_dim = config.latent_dim
        self.latent_bounds = np.tile(np.float32([-LATENT_BOUND, LATENT_BOUND]), (config.latent_dim, 1))
        self.patch_shape = (int(patch_shape[0]), int(patch_shape[1]))
        self.vertex_count = int(vertex_count)
        self.vertex_mean = vertex_mean
        self.vertex_std = float(vertex_std)
        self.net = build_net(config, self.patch_shape, self.vertex_count)
        self.net.eval()
        # Whitening: z_white = whiten @ (mu - latent_mean); identity until fit_whitening.
        self.latent_mean = np.zeros(config.latent_dim, np.float32)
        self.whiten = np.eye(config.latent_dim, dtype=np.float32)
        self._unwhiten = np.eye(config.latent_dim, dtype=np.float32)
        self._grid = None  # refined_latents' grid: (what it was made for, points, decoded coefficients)

    # -- building and training support ---------------------------------------------------------------
    @classmethod
    def from_training(cls, data: TrainingData, ctx: TrainingContext) -> VAERegionModel | None:
        """The paper's training loop (§5.1); preset ``cpu`` on the CPU and ``paper`` on CUDA unless
        ``ctx.preset`` names one.  Imports torch (and the loop's module) only now."""
        from facerig_plugins.vae_training import train

        return train(cls, data, ctx)

    @classmethod
    def preset_config(cls, name: str) -> VAEConfig:
        """The settings of a preset by name (``paper``, ``cpu``, ``tiny``); ValueError naming the choices."""
        return VAEConfig.preset(name)

    @classmethod
    def config_from_dict(cls, d: dict[str, Any]) -> VAEConfig:
        return VAEConfig.from_dict(d)

    @classmethod
    def create(cls, config: VAEConfig, patches: np.ndarray, vertices: np.ndarray,
               preset: str | None = None) -> VAERegionModel:
        """An untrained model sized for ``(N, H, W, 3)`` patches and ``(N, V, 3)`` training vertices.

        The vertices' normalisation (mean shape, one overall std) comes from them; torch's global seed
        decides the initial weights.
        """
        vertices = np.asarray(vertices, dtype=np.float64)
        if patches.ndim != 4 or patches.shape[-1] != 3:
            raise ValueError(f"patches: expected shape (N, H, W, 3), got {patches.shape}")
        if vertices.ndim != 3 or vertices.shape[-1] != 3 or len(vertices) != len(patches):
            raise ValueError(f"vertices: expected shape ({len(patches)}, V, 3), got {vertices.shape}")
        mean = vertices.mean(0)
        std = float(np.sqrt(np.mean((vertices - mean) ** 2)))
        if not std > 1e-8:
            std = 1.0  # no motion at all: any scale will do
        if config.architecture == "basis":  # N centred frames span at most N - 1 directions: no zero rows stored
            config = dataclasses.replace(config, basis_size=max(1, min(config.basis_size, len(patches) - 1)))
        model = cls(config, patches.shape[1:3], vertices.shape[1], mean, std, preset=preset)
        if config.architecture == "basis":
            import torch

            model.net.fit_basis(_patches_to_tensor(patches, "cpu"), torch.from_numpy(model.normalise_vertices(vertices)))
        elif config.residual_mean:
            model.set_mean_patch(patches)
        return model

    def set_mean_patch(self, patches: np.ndarray) -> None:
        """Store the mean of ``(N, H, W, 3)`` patches (uint8, or float in [0, 1]) as the decoder's base
        (``residual_mean``); the network decodes a residual over it, in logits."""
        import torch

        p = np.asarray(patches)
        mean = p.reshape(-1, *p.shape[1:]).astype(np.float64).mean(0) / (255.0 if p.dtype == np.uint8 else 1.0)
        mean = np.clip(mean, 1e-3, 1 - 1e-3)
        logit = np.log(mean / (1 - mean)).transpose(2, 0, 1)[None].astype(np.float32)
        self.net.mean_logit.copy_(torch.from_numpy(logit))

    def make_discriminator(self):
        """A fresh discriminator for this model's config (used only in training): PatchGAN over patches, or
        for the basis network an MLP over coefficients."""
        if self.config.architecture == "basis":
            disc = basis_net()[1](self.config, self.config.basis_size)
            disc.coefficient_scale.copy_(self.net.coefficient_scale)
            return disc
        _, PatchDiscriminator = nets()
        return PatchDiscriminator(self.config)

    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.net.parameters())

    def normalise_vertices(self, vertices: np.ndarray) -> np.ndarray:
        """(N, V, 3) mesh units -> (N, 3V) float32 network units."""
        v = (np.asarray(vertices, dtype=np.float32) - self.vertex_mean) / self.vertex_std
        return v.reshape(len(v), -1)

    def encoder_means(self, patches: np.ndarray, vertices: np.ndarray, batch: int = 16) -> np.ndarray:
        """(N, H, W, 3) patches (uint8, or float in [0, 1]) and (N, V, 3) vertices -> (N, D) raw mu."""
        import torch

        self.net.eval()
        with torch.inference_mode():
            out = [self.net.encode(x, v)[0].float().cpu().numpy() for x, v in self._inputs(patches, vertices, batch)]
        return np.concatenate(out).astype(np.float64) if out else np.zeros((0, self.latent_dim))

    def _inputs(self, patches: np.ndarray, vertices: np.ndarray, batch: int):
        """The network's inputs, ``batch`` frames at a time: ((B, 3, H, W) patches, (B, 3V) normalised
        vertices) tensors on the network's device, after checking the shapes."""
        import torch

        self._check_inputs(patches, vertices)
        dev = self._device()
        for i in range(0, len(patches), batch):
            yield (_patches_to_tensor(patches[i : i + batch], dev),
                   torch.from_numpy(self.normalise_vertices(vertices[i : i + batch])).to(dev))

    def fit_whitening(self, patches: np.ndarray, vertices: np.ndarray) -> np.ndarray:
        """Store the affine map that whitens the encoder means of these (training) frames; returns them whitened.

        The map is symmetric (ZCA), which keeps the axes close to the network's own.  A direction with no
        spread at all (a collapsed latent axis) is lifted to a tiny variance instead of dividing by zero.
        """
        mu = self.encoder_means(patches, vertices)
        if len(mu) < 2:
            raise ValueError("patches: need at least 2 frames to whiten the latents")
        mean = mu.mean(0)
        cov = np.cov(mu - mean, rowvar=False, bias=True).reshape(self.latent_dim, self.latent_dim)
        vals, vecs = np.linalg.eigh(cov)
        vals = np.maximum(vals, _EIG_FLOOR * max(float(vals.max()), 1e-30))
        self.latent_mean = mean.astype(np.float32)
        self.whiten = (vecs @ np.diag(vals**-0.5) @ vecs.T).astype(np.float32)
        self._unwhiten = (vecs @ np.diag(vals**0.5) @ vecs.T).astype(np.float32)
        return ((mu - mean) @ self.whiten.astype(np.float64).T).astype(np.float32)

    def rotated(self, rotation: np.ndarray, training_latents: np.ndarray | None = None) -> VAERegionModel:
        """This model with latents ``z' = rotation @ z`` (in place; returns self): an orthogonal rotation keeps
        them whitened, and gives the axes a meaning (e.g. gaze and openness).  ``training_latents`` is
        accepted for the PCA model's signature; the VAE's bounds are the fixed -4..+4 box either way.
        """
        rotation = check_rotation(rotation, self.latent_dim)
        self.whiten = (rotation @ self.whiten.astype(np.float64)).astype(np.float32)
        self._unwhiten = (self._unwhiten.astype(np.float64) @ rotation.T).astype(np.float32)
        return self

    def to(self, device: str) -> VAERegionModel:
        """Move the network (``"cpu"``, ``"cuda"``, ...) for decoding and encoding; returns self."""
        self.net.to(device)
        return self

    def reduced_precision(self, device: str) -> AbstractContextManager:
        """bfloat16 autocast on ``device``'s type: the network's convolutions in half the bits."""
        import torch

        return torch.autocast(torch.device(device).type, dtype=torch.bfloat16)

    def _device(self):
        return next(self.net.parameters()).device

    def _check_inputs(self, patches: np.ndarray, vertices: np.ndarray) -> None:
        h, w = self.patch_shape
        if patches.ndim != 4 or patches.shape[1:] != (h, w, 3):
            raise ValueError(f"patch: expected shape ({h}, {w}, 3), got {patches.shape[1:]}")
        if vertices.ndim != 3 or vertices.shape[1:] != (self.vertex_count, 3) or len(vertices) != len(patches):
            raise ValueError(f"vertices: expected shape ({self.vertex_count}, 3), got {vertices.shape[1:]}")

    # -- the RegionModel interface --------------------------------------------------------------------
    def decode_batch(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, D) whitened latents -> ((N, H, W, 3) float32 patches in [0, 1], (N, V, 3) float32 vertices)."""
        import torch

        z = np.asarray(z, dtype=np.float32)
        if z.ndim != 2 or z.shape[1] != self.latent_dim:
            raise ValueError(f"z: expected shape (N, {self.latent_dim}), got {z.shape}")
        raw = self.latent_mean + z @ self._unwhiten.T
        self.net.eval()
        with torch.inference_mode():
            tex, geo = self.net.decode(torch.from_numpy(np.ascontiguousarray(raw)).to(self._device()))
            patches = tex.permute(0, 2, 3, 1).float().cpu().numpy()
            geo = geo.float().cpu().numpy()
        verts = geo.reshape(len(z), self.vertex_count, 3) * np.float32(self.vertex_std) + self.vertex_mean
        return np.ascontiguousarray(patches, dtype=np.float32), verts.astype(np.float32)

    def encode(self, patch: np.ndarray, vertices: np.ndarray) -> np.ndarray:
        """(H, W, 3) patch in [0, 1] and (V, 3) vertices -> (D,) whitened posterior mean."""
        return self.encode_batch(np.asarray(patch)[None], np.asarray(vertices)[None])[0]

    def encode_batch(self, patches: np.ndarray, vertices: np.ndarray) -> np.ndarray:
        """(N, H, W, 3) patches and (N, V, 3) vertices -> (N, D) whitened latents: the posterior means, or,
        with ``refine_steps``, the latents refined from them (:meth:`refined_latents`)."""
        patches, vertices = np.asarray(patches), np.asarray(vertices)
        if self.config.refine_steps or self.config.refine_grid:
            return self.refined_latents(patches, vertices)
        mu = self.encoder_means(patches, vertices)
        return ((mu - self.latent_mean) @ self.whiten.astype(np.float64).T).astype(np.float32)

    def refined_latents(self, patches: np.ndarray, vertices: np.ndarray, batch: int = 16) -> np.ndarray:
        """(N, H, W, 3) patches and (N, V, 3) vertices -> (N, D) whitened latents whose decodes are nearest
        the frames (basis network only).

        Why: the encoder is one network's guess for every frame (an amortised posterior), and on frames
        it did not train on the guess lands short of the decoder's best latent; on the 12 judged regions
        refining took the held-out texture MAE 6-23% below the encoder's mean's.

        From two starts, the encoder's mean and (``refine_grid``) the nearest point of a grid over the
        -4..+4 box, Adam takes ``refine_steps`` steps on the joint squared error; the nearest of the
        starts and their ends wins, so a refined latent is never further than the encoder's mean.  That
        error is the training loss: the distance of the decoded coefficients to the frame's (what the
        basis misses is the same for every latent).  Each frame's steps are its own (Adam works per
        element), so a frame's latent does not depend on the others in the batch.
        """
        import torch

        net, dev = self.net, self._device()
        net.eval()
        with torch.no_grad():
            c = [net.coefficients(x, v) for x, v in self._inputs(patches, vertices, batch)]
            if not c:
                return np.zeros((0, self.latent_dim), np.float32)
            c = torch.cat(c)
            mean = torch.from_numpy(self.latent_mean).to(dev)
            whiten = torch.from_numpy(self.whiten).to(dev)
            unwhiten = torch.from_numpy(self._unwhiten).to(dev)
            mu, _ = net.encode_coefficients(c)
            starts = [(mu - mean) @ whiten.T]
            if self.config.refine_grid:
                points, decoded = self._refine_grid(dev)
                nearest = torch.cat([torch.cdist(c[i : i + 256], decoded).argmin(1) for i in range(0, len(c), 256)])
                starts.append(points[nearest])

        # All starts in one batch (each row's steps are its own), then each frame's nearest row.
        k = len(starts)
        target = c.repeat(2 * k, 1)  # rows: each start's, and (refine_steps) each start's end
        begun = torch.cat(starts)
        w = begun.clone().requires_grad_(True)

        def errors(w):
            return (net.decode_coefficients(mean + w @ unwhiten.T) - target[: len(w)]).pow(2).sum(1)

        if self.config.refine_steps:
            opt = torch.optim.Adam([w], lr=_REFINE_LR)
            with torch.enable_grad():
                for _ in range(self.config.refine_steps):
                    (w.grad,) = torch.autograd.grad(errors(w).sum(), [w])
                    opt.step()
            w = torch.cat([begun, w.detach()])
            k *= 2
        with torch.no_grad():
            best = errors(w).reshape(k, len(c)).argmin(0)
            w = w.detach().reshape(k, len(c), self.latent_dim)[best, torch.arange(len(c), device=dev)]
        return w.float().cpu().numpy()

    def _refine_grid(self, device):
        """The whitened grid points over the -4..+4 box and their decoded coefficients, made on first use
        and kept for as long as the grid's size, the whitening, the device and the decoder's weights are the
        same (a tensor's ``_version`` counts its in-place updates: an optimiser step or ``load_state_dict``)."""
        import torch

        weights = tuple(t._version for t in self.net.dec.parameters())
        key = (self.config.refine_grid, self.latent_mean.tobytes(), self._unwhiten.tobytes(), str(device), weights)
        if self._grid is None or self._grid[0] != key:
            axis = torch.linspace(-LATENT_BOUND, LATENT_BOUND, self.config.refine_grid, device=device)
            points = torch.cartesian_prod(*[axis] * self.latent_dim).reshape(-1, self.latent_dim)
            raw = torch.from_numpy(self.latent_mean).to(device) + points @ torch.from_numpy(self._unwhiten).to(device).T
            with torch.no_grad():
                self._grid = (key, points, self.net.decode_coefficients(raw))
        return self._grid[1:]

    def _config(self) -> dict[str, Any]:
        return {"preset": self.preset, "patch_shape": list(self.patch_shape), "vertex_count": self.vertex_count,
                "vertex_std": self.vertex_std, "network": self.config.to_dict()}

    def _tensors(self) -> dict[str, np.ndarray]:
        out = {f"net.{k}": v.detach().cpu().numpy().reshape(v.shape or (1,)) for k, v in self.net.state_dict().items()}
        if self.store_float16:
            for k, v in out.items():
                if (v.ndim >= 2 and v.size >= _FLOAT16_MIN_VALUES and v.dtype == np.float32
                        and k != "net.mean_logit" and np.abs(v).max() <= _FLOAT16_MAX):
                    out[k] = v.astype(np.float16)
        out["vertex_mean"] = self.vertex_mean
        out["latent_mean"] = self.latent_mean
        out["whiten"] = self.whiten
        out["unwhiten"] = self._unwhiten
        return out

    @classmethod
    def _from_saved(cls, config: dict[str, Any], tensors: dict[str, np.ndarray]) -> VAERegionModel:
        import torch

        try:
            net_cfg = VAEConfig.from_dict(dict(config["network"]))
            shape = [int(s) for s in config["patch_shape"]]
            vertex_count = int(config["vertex_count"])
            vertex_std = float(config["vertex_std"])
        except (KeyError, TypeError) as exc:
            raise ValueError(f"config: missing or malformed vae setting ({exc})") from None
        if len(shape) != 2 or min(shape) < 1 or vertex_count < 1:
            raise ValueError(f"patch_shape/vertex_count: bad values {shape}, {vertex_count}")
        for name in ("vertex_mean", "latent_mean", "whiten", "unwhiten"):
            if name not in tensors:
                raise ValueError(f"{name}: missing tensor")
        model = cls(net_cfg, (shape[0], shape[1]), vertex_count, tensors["vertex_mean"], vertex_std,
                    preset=config.get("preset"))
        d = net_cfg.latent_dim
        for name, want in (("latent_mean", (d,)), ("whiten", (d, d)), ("unwhiten", (d, d))):
            arr = np.asarray(tensors[name], dtype=np.float32)
            if arr.shape != want or not np.all(np.isfinite(arr)):
                raise ValueError(f"{name}: expected finite shape {want}, got {arr.shape}")
        model.latent_mean = np.asarray(tensors["latent_mean"], np.float32)
        model.whiten = np.asarray(tensors["whiten"], np.float32)
        model._unwhiten = np.asarray(tensors["unwhiten"], np.float32)
        state = model.net.state_dict()
        for key, ref in state.items():
            name = f"net.{key}"
            if name not in tensors:
                raise ValueError(f"{name}: missing tensor")
            arr = tensors[name]
            if ref.ndim == 0 and arr.shape in ((), (1,)):  # safetensors stores scalars as (1,)
                arr = tensors[name] = np.asarray(arr).reshape(())
            if tuple(arr.shape) != tuple(ref.shape):
                raise ValueError(f"{name}: expected shape {tuple(ref.shape)}, got {tuple(arr.shape)}")
            if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
                raise ValueError(f"{name}: contains NaN or infinity")
        extra = sorted(k for k in tensors if k.startswith("net.") and k[4:] not in state)
        if extra:
            raise ValueError(f"{extra[0]}: unexpected tensor (not part of this network)")
        saved = {k: tensors[f"net.{k}"] for k in state}
        model.store_float16 = any(a.dtype == np.float16 for a in saved.values())
        upcast = {k: a.astype(np.float32) if a.dtype == np.float16 else np.array(a) for k, a in saved.items()}
        model.net.load_state_dict({k: torch.from_numpy(a) for k, a in upcast.items()})
        model.net.eval()
        return model


def _patches_to_tensor(patches: np.ndarray, device):
    """(N, H, W, 3) uint8 or float in [0, 1] -> (N, 3, H, W) float32 tensor on ``device``."""
    import torch

    x = torch.from_numpy(np.ascontiguousarray(patches))
    x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
    return x.permute(0, 3, 1, 2).contiguous().to(device)
