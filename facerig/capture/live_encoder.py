"""Distilled live encoders: a region model's encoder, imitated by a small network on a coarser patch.

The live capture path's two largest stages in ``encoder`` mode are unwrapping each region's patch at the
head's texture resolution (tens of thousands of texels per region at texture 512) and running the region
model's full encoder on it.  ``facerig distill`` (:mod:`facerig.models.distill`) trains, per region, a
small convolutional network that maps every ``stride``-th texel of the patch (rows and columns; 1/16 of the
texels at stride 4) and the region's vertices to the latents the region model's own encoder gives the
full patch.  Live, :class:`facerig.capture.live.RegionUnwrap` samples only those texels and this network
replaces the full encoder; its error against the full encoder is measured on the dataset's held-out
frames when it is trained and kept in its config.

On disk: ``HEAD/live/REGION/config.json`` + ``model.safetensors`` (no pickle).  The config names the
region model it imitates by the SHA-256 of that model's files, so an encoder left over from before the
region was retrained is recognised as stale and not used.

Torch is imported only when a network is built or loaded.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from facerig.errors import FacerigError

log = logging.getLogger(__name__)

LIVE_DIR = "live"
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
FORMAT_VERSION = 1
MAX_STRIDE = 16


def teacher_digest(model_dir: str | Path) -> str:
    """SHA-256 over a region model folder's ``config.json`` and ``model.safetensors``: what a distilled
    encoder was trained to imitate."""
    h = hashlib.sha256()
    for name in ("config.json", "model.safetensors"):
        path = Path(model_dir) / name
        try:
            with path.open("rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
        except OSError as exc:
            raise FacerigError(f"{path}: cannot read ({exc.strerror or exc})") from None
    return h.hexdigest()


def sample_grid(length: int, stride: int, phase: int) -> np.ndarray:
    """Indices ``phase, phase + stride, ...``: ``length // stride`` of them (so every phase below the
    stride gives the same count)."""
    if not 0 <= phase < stride:
        raise ValueError(f"phase {phase}: must be in 0..{stride - 1}")
    return phase + stride * np.arange(max(length // stride, 1))


def subsample(patches: np.ndarray, stride: int, phase: tuple[int, int]) -> np.ndarray:
    """(..., H, W, C) -> every ``stride``-th row and column from ``phase`` (row, column)."""
    h, w = patches.shape[-3], patches.shape[-2]
    rows, cols = sample_grid(h, stride, phase[0]), sample_grid(w, stride, phase[1])
    return patches[..., rows[:, None], cols[None, :], :]


@dataclass(frozen=True)
class LiveEncoderConfig:
    """What a distilled encoder needs to run, and how well it imitates its teacher."""

    region: str
    patch_shape: tuple[int, int]  # the region model's full patch (H, W)
    stride: int  # every stride-th texel in rows and columns
    phase: int  # the texel sampled first in each block, live (training saw every phase)
    vertex_count: int
    latent_dim: int
    channels: tuple[int, ...] = (16, 32, 64, 64)
    hidden: int = 128
    teacher: str = ""  # teacher_digest of the region model folder
    teacher_plugin: str = ""
    fit: dict[str, Any] = field(default_factory=dict)  # held-out error against the teacher, training time

    @property
    def small_shape(self) -> tuple[int, int]:
        return (len(sample_grid(self.patch_shape[0], self.stride, 0)),
                len(sample_grid(self.patch_shape[1], self.stride, 0)))

    def validate(self) -> None:
        if not 1 <= self.stride <= MAX_STRIDE or not 0 <= self.phase < self.stride:
            raise ValueError(f"stride must be 1..{MAX_STRIDE} and phase 0..stride-1")
        if min(self.patch_shape) < 1 or self.vertex_count < 0 or self.latent_dim < 1:
            raise ValueError("patch_shape, vertex_count and latent_dim must be positive")
        if not self.channels or min(self.channels) < 1 or len(self.channels) > 6 or not 1 <= self.hidden <= 4096:
            raise ValueError("channels: 1 to 6 positive counts; hidden: 1..4096")

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["patch_shape"], d["channels"] = list(self.patch_shape), list(self.channels)
        return {"format_version": FORMAT_VERSION, **d}

    @classmethod
    def from_json(cls, d: Any, where: str) -> LiveEncoderConfig:
        if not isinstance(d, dict):
            raise FacerigError(f"{where}: not a JSON object")
        if d.get("format_version") != FORMAT_VERSION:
            raise FacerigError(f"{where}: format_version {d.get('format_version')!r}; this facerig reads {FORMAT_VERSION}")
        try:
            cfg = cls(region=str(d["region"]), patch_shape=(int(d["patch_shape"][0]), int(d["patch_shape"][1])),
                      stride=int(d["stride"]), phase=int(d["phase"]), vertex_count=int(d["vertex_count"]),
                      latent_dim=int(d["latent_dim"]), channels=tuple(int(c) for c in d["channels"]),
                      hidden=int(d["hidden"]), teacher=str(d.get("teacher", "")),
                      teacher_plugin=str(d.get("teacher_plugin", "")), fit=dict(d.get("fit") or {}))
            cfg.validate()
        except (KeyError, IndexError, TypeError, ValueError) as exc:
            raise FacerigError(f"{where}: bad live encoder config ({type(exc).__name__}: {exc})") from None
        return cfg


def build_network(cfg: LiveEncoderConfig) -> Any:
    """The torch module: a few strided 3x3 convolutions over the coarse patch, its feature map flattened
    (where things are matters: gaze, lid and lip positions), beside a linear embedding of the vertices."""
    import torch
    from torch import nn

    class Net(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            layers: list[nn.Module] = []
            c_in = 3
            for i, c in enumerate(cfg.channels):
                layers += [nn.Conv2d(c_in, c, 3, stride=1 if i == 0 else 2, padding=1), nn.LeakyReLU(0.2)]
                c_in = c
            self.conv = nn.Sequential(*layers)
            with torch.no_grad():
                flat = self.conv(torch.zeros(1, 3, *cfg.small_shape)).numel()
            geo = 64 if cfg.vertex_count else 0
            self.geo = nn.Sequential(nn.Linear(3 * cfg.vertex_count, geo), nn.LeakyReLU(0.2)) if geo else None
            self.head = nn.Sequential(nn.Linear(flat + geo, cfg.hidden), nn.LeakyReLU(0.2),
                                      nn.Linear(cfg.hidden, cfg.latent_dim))

        def forward(self, x: Any, v: Any) -> Any:
            f = self.conv(x).flatten(1)
            if self.geo is not None:
                f = torch.cat([f, self.geo(v)], 1)
            return self.head(f)

    return Net()


class LiveEncoder:
    """A distilled encoder ready to run: :meth:`encode` takes the coarse patch and the vertices.

    ``norm`` holds the input and output normalisation learned with it: the mean coarse patch, the mean
    vertices and their scale, the teacher latents' mean and standard deviation.
    """

    def __init__(self, cfg: LiveEncoderConfig, net: Any, norm: dict[str, np.ndarray]) -> None:
        import torch

        self.cfg = cfg
        self.net = net.eval()
        self._t = {k: torch.from_numpy(np.ascontiguousarray(v, np.float32)) for k, v in norm.items()}
        self.norm = norm

    @property
    def stride(self) -> int:
        return self.cfg.stride

    @property
    def phase(self) -> int:
        return self.cfg.phase

    def inputs(self, small: Any, vertices: Any) -> tuple[Any, Any]:
        """(N, h, w, 3) coarse patches in [0, 1] and (N, V, 3) vertices (torch) -> the network's inputs."""
        t = self._t
        x = ((small - t["patch_mean"]) * 4.0).permute(0, 3, 1, 2)
        v = ((vertices - t["vertex_mean"]) / t["vertex_scale"]).flatten(1)
        return x.contiguous(), v

    def encode_batch(self, small: np.ndarray, vertices: np.ndarray) -> np.ndarray:
        """(N, h, w, 3) coarse patches (float in [0, 1]) and (N, V, 3) vertices -> (N, D) latents."""
        import torch

        small = np.asarray(small, np.float32)
        if small.shape[1:] != (*self.cfg.small_shape, 3):
            raise ValueError(f"patch shape {small.shape[1:]}; this encoder takes {(*self.cfg.small_shape, 3)}")
        with torch.inference_mode():
            x, v = self.inputs(torch.from_numpy(small), torch.from_numpy(np.asarray(vertices, np.float32)))
            z = self.net(x, v) * self._t["latent_std"] + self._t["latent_mean"]
        return z.numpy().astype(np.float32)

    def encode(self, small: np.ndarray, vertices: np.ndarray) -> np.ndarray:
        return self.encode_batch(np.asarray(small)[None], np.asarray(vertices)[None])[0]

    # -- the folder ------------------------------------------------------------------------------------------
    def save(self, folder: str | Path) -> Path:
        from facerig.capture.dataset import atomic_write_text, save_arrays

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        # float16 on disk (upcast on load): half the size, and facerig distill measures the rounded weights
        tensors = {f"net.{k}": v.detach().cpu().numpy().astype(np.float16) for k, v in self.net.state_dict().items()}
        tensors.update({f"norm.{k}": np.asarray(v, np.float32) for k, v in self.norm.items()})
        save_arrays(folder / WEIGHTS_FILE, tensors)
        os.chmod(folder / WEIGHTS_FILE, 0o644)  # a head folder is shared and shipped: readable by all
        atomic_write_text(folder / CONFIG_FILE, json.dumps(self.cfg.to_json(), indent=1) + "\n")
        return folder

    @classmethod
    def load(cls, folder: str | Path) -> LiveEncoder:
        import torch

        from facerig.capture.dataset import load_arrays

        folder = Path(folder)
        where = str(folder / CONFIG_FILE)
        try:
            raw = json.loads((folder / CONFIG_FILE).read_text())
        except FileNotFoundError:
            raise FacerigError(f"{where}: missing") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise FacerigError(f"{where}: unreadable ({exc})") from None
        cfg = LiveEncoderConfig.from_json(raw, where)
        arrays = load_arrays(folder / WEIGHTS_FILE)
        net = build_network(cfg)
        state = {k[4:]: torch.from_numpy(np.array(v, np.float32)) for k, v in arrays.items() if k.startswith("net.")}
        norm = {k[5:]: np.array(v) for k, v in arrays.items() if k.startswith("norm.")}
        need = {"patch_mean", "vertex_mean", "vertex_scale", "latent_mean", "latent_std"}
        if not need <= set(norm):
            raise FacerigError(f"{folder / WEIGHTS_FILE}: missing {', '.join(sorted(need - set(norm)))}")
        try:
            net.load_state_dict(state)
        except RuntimeError as exc:
            raise FacerigError(f"{folder / WEIGHTS_FILE}: does not match its config ({str(exc)[:200]})") from None
        return cls(cfg, net, norm)


def live_encoder_dir(head_root: str | Path, region: str) -> Path:
    return Path(head_root) / LIVE_DIR / region


def find_live_encoder(head: Any, region: str) -> tuple[LiveEncoder | None, str]:
    """The head's distilled encoder for ``region`` when there is one that imitates the region's current
    model; else None and why not (for the log and the status)."""
    folder = live_encoder_dir(head.root, region)
    if not (folder / CONFIG_FILE).exists():
        return None, "none distilled (facerig distill)"
    enc = LiveEncoder.load(folder)
    if enc.cfg.teacher != teacher_digest(head.region_path(region)):
        return None, f"{folder} is stale: the region model changed since it was distilled (run facerig distill again)"
    return enc, "distilled"
