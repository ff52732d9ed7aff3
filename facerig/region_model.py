"""The region model interface (SPEC §2), its folder format, and the training hook's data and context.

A region model maps a small latent vector to a texture patch and the region's vertices.  On disk it is
a folder with ``config.json`` (plugin name, class name and versions stamped in) and
``model.safetensors``; nothing is ever unpickled.  Plugins subclass :class:`RegionModel`: five methods
are required (``decode_batch``, ``encode``, ``_config``, ``_tensors``, ``_from_saved``); everything else
the core calls on a model is declared here too, with a default that suits a numpy model (``encode_batch``
loops over ``encode``, ``to`` is a no-op, no reduced-precision decode, not trainable).  ``facerig train``
trains any plugin that implements :meth:`RegionModel.from_training`, handing it a :class:`TrainingData`
and a :class:`TrainingContext`.

This module imports numpy and facerig.config only, so plugin discovery stays light.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
from abc import ABC, abstractmethod
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Protocol

import numpy as np

from facerig import __version__
from facerig.config import MAX_MODEL_BYTES, check_size
from facerig.errors import ConfigError, FacerigError, PluginError

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"


# -- what the training hook receives ------------------------------------------------------------------------
class TrainingError(FacerigError):
    """Training cannot start or cannot go on; the message says why and what was left on disk."""


@dataclass(frozen=True)
class TrainingData:
    """A region's frames as ``facerig train`` hands them to a plugin, already checked against the head.

    ``patches`` (N, H, W, 3) uint8 as the dataset stores them, ``vertices`` (N, V, 3) float32 in mesh
    units; the validation split likewise, or None when the dataset has none.  N >= 2.
    """

    patches: np.ndarray
    vertices: np.ndarray
    val_patches: np.ndarray | None = None
    val_vertices: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.patches)

    @property
    def patch_shape(self) -> tuple[int, int]:
        return int(self.patches.shape[1]), int(self.patches.shape[2])

    @property
    def vertex_count(self) -> int:
        return int(self.vertices.shape[1])

    @property
    def val_frames(self) -> int:
        return 0 if self.val_patches is None else len(self.val_patches)

    def float_patches(self, split: str = "train") -> np.ndarray:
        """The patches of ``split`` ("train" or "val") as float32 in [0, 1], the range models decode to."""
        p = self.patches if split == "train" else self.val_patches
        if p is None:
            raise ValueError(f"{split}: this dataset has no {split} frames")
        return p.astype(np.float32) / 255.0 if p.dtype == np.uint8 else p.astype(np.float32)


class Distributed(Protocol):
    """The process group of a ``torchrun`` launch (or one process): what a distributed hook needs."""

    world: int  # number of processes
    rank: int  # this process, 0 .. world - 1; rank 0 is the main one, the only one that writes files
    device: str  # this process's device ("cpu", "cuda:LOCAL_RANK", ...)

    @property
    def is_main(self) -> bool: ...

    def barrier(self) -> None: ...

    def mean(self, values: list[float]) -> list[float]:
        """The mean of ``values`` over all processes (the values themselves on one)."""
        ...

    def all_ok(self, ok: bool) -> bool:
        """True on every process when ``ok`` is true on all of them (a collective: all must call it)."""
        ...


@dataclass
class TrainingContext(ABC):
    """What the core gives :meth:`RegionModel.from_training` besides the frames: the run's options,
    where to keep checkpoints, the process group, a logger, and ways to add to the run's result.

    ``preset``, ``epochs`` and ``seed`` are None when not given: the plugin picks its defaults.  ``epochs``
    and ``resume`` reach only plugins that declare ``trains_in_epochs``; ``preset`` is one of the class's
    ``presets`` (the core has checked it).  ``device`` is this process's.
    """

    region: str
    plugin: str
    device: str
    preset: str | None
    epochs: int | None
    resume: bool
    seed: int | None
    progress: bool  # show a progress bar (on the main process)
    work_dir: Path  # HEAD/.train/REGION: the plugin's own scratch space, kept between runs
    checkpoint_path: Path  # where save_checkpoint writes and load_checkpoint reads (inside work_dir)
    model_dir: Path  # where the core will write the model (name it in messages; do not write there)
    dist: Distributed
    log: logging.Logger
    summary: dict[str, Any] = field(default_factory=dict)  # fields added to the run's summary (--json)
    _after_save: list[Callable[[Path], dict[str, Any] | None]] = field(default_factory=list, init=False, repr=False)

    @abstractmethod
    def save_checkpoint(self, tensors: dict[str, np.ndarray], meta: dict[str, Any]) -> Path:
        """Write ``tensors`` and the JSON-able ``meta`` (which must hold ``epoch``) to
        :attr:`checkpoint_path` atomically, in facerig's checkpoint format (safetensors, no pickle)."""

    @abstractmethod
    def load_checkpoint(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """(tensors, meta) from :attr:`checkpoint_path`; TrainingError when there is none, it is corrupt,
        or it belongs to another plugin or region."""

    def after_save(self, callback: Callable[[Path], dict[str, Any] | None]) -> None:
        """Call ``callback(model_folder)`` once the core has saved the model (main process only), e.g.
        to write a loss curve beside it; a dict it returns is added to the run's summary."""
        self._after_save.append(callback)


class RegionModel(ABC):
    """Base class of region models: whitened latents, batched decode, encode, save/load, training."""

    plugin_name: ClassVar[str]  # the entry-point name, stamped into config.json
    format_version: ClassVar[int] = 1

    # What the class declares about itself; the defaults suit a model fitted in one step.
    whitened: ClassVar[bool] = False  # latents have zero mean and unit covariance over the training frames
    presets: ClassVar[tuple[str, ...]] = ()  # names `facerig train --preset` accepts; () = it does not apply
    trains_in_epochs: ClassVar[bool] = False  # from_training honours ctx.epochs and ctx.resume
    distributed_training: ClassVar[bool] = False  # from_training runs on every torchrun process, not just rank 0

    latent_dim: int
    latent_bounds: np.ndarray  # (latent_dim, 2): low, high per axis; at least -4..+4
    patch_shape: tuple[int, int]  # (height, width) of the texture patch
    vertex_count: int

    # -- what plugins implement -------------------------------------------------------------------
    @abstractmethod
    def decode_batch(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, D) latents -> ((N, H, W, 3) float32 patches in [0, 1], (N, V, 3) float32 vertices)."""

    @abstractmethod
    def encode(self, patch: np.ndarray, vertices: np.ndarray) -> np.ndarray:
        """(H, W, 3) patch in [0, 1] and (V, 3) vertices -> (D,) latent."""

    @abstractmethod
    def _config(self) -> dict[str, Any]:
        """JSON-able settings that, with the tensors, rebuild the model."""

    @abstractmethod
    def _tensors(self) -> dict[str, np.ndarray]:
        """The model's arrays, saved to safetensors."""

    @classmethod
    @abstractmethod
    def _from_saved(cls, config: dict[str, Any], tensors: dict[str, np.ndarray]) -> RegionModel:
        """Rebuild from what :meth:`_config` and :meth:`_tensors` returned.  Raise ValueError if wrong."""

    # -- optional hooks, with defaults --------------------------------------------------------------
    def encode_batch(self, patches: np.ndarray, vertices: np.ndarray) -> np.ndarray:
        """(N, H, W, 3) patches in [0, 1] and (N, V, 3) vertices -> (N, D) float32 latents.

        Default: :meth:`encode` frame by frame; override when a batch is cheaper.
        """
        patches, vertices = np.asarray(patches), np.asarray(vertices)
        if len(patches) != len(vertices):
            raise ValueError(f"vertices: {len(vertices)} frames, but patches has {len(patches)}")
        out = np.zeros((len(patches), self.latent_dim), np.float32)
        for i, (p, v) in enumerate(zip(patches, vertices, strict=True)):
            out[i] = np.asarray(self.encode(p, v), np.float32).reshape(self.latent_dim)
        return out

    def to(self, device: str) -> RegionModel:
        """Decode and encode on ``device`` ("cpu", "cuda", ...) from now on; returns self.

        Default: nothing to move (a numpy model runs on the CPU whatever the device).
        """
        return self

    def reduced_precision(self, device: str) -> AbstractContextManager | None:
        """A context manager inside which :meth:`decode_batch` runs at reduced precision on ``device``
        (``facerig bench`` reports its speed and its error against full precision), or None: not
        supported (the default)."""
        return None

    @classmethod
    def from_training(cls, data: TrainingData, ctx: TrainingContext) -> RegionModel | None:
        """Train a new model on ``data`` (or resume one from ``ctx.load_checkpoint()``); ``facerig train``
        saves what this returns into the head and reports its metrics.

        Raise :class:`TrainingError` (or ValueError about the data) with one clear line.  Called on the
        main process only, unless the class declares ``distributed_training``; then on every process,
        and may return None on all but the main one.  Default: this plugin cannot be trained.
        """
        raise TrainingError(_not_trainable(cls))

    @classmethod
    def is_trainable(cls) -> bool:
        """Whether the class implements :meth:`from_training` (checked before anything is written)."""
        return getattr(cls.from_training, "__func__", None) is not RegionModel.from_training.__func__

    # -- provided -----------------------------------------------------------------------------------
    def clamp(self, z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=np.float32)
        return np.clip(z, self.latent_bounds[:, 0], self.latent_bounds[:, 1])

    def decode(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One latent -> ((H, W, 3) patch in [0, 1], (V, 3) vertices)."""
        z = np.asarray(z, dtype=np.float32).reshape(1, self.latent_dim)
        patches, verts = self.decode_batch(z)
        return patches[0], verts[0]

    def save(self, path: str | Path) -> Path:
        """Write the model folder atomically: a crash leaves the old folder or the new one, never half."""
        from safetensors.numpy import save_file

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
        umask = os.umask(0)
        os.umask(umask)
        try:
            os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes 0700; a model folder is ordinary data
            config = {
                "plugin": self.plugin_name,
                "class_name": type(self).__name__,
                "format_version": self.format_version,
                "facerig_version": __version__,
                "latent_dim": int(self.latent_dim),
                "latent_bounds": np.asarray(self.latent_bounds, dtype=float).tolist(),
                "patch_shape": [int(s) for s in self.patch_shape],
                "vertex_count": int(self.vertex_count),
                "config": self._config(),
            }
            (tmp / CONFIG_FILE).write_text(json.dumps(config, indent=2) + "\n")
            tensors = {k: np.ascontiguousarray(v) for k, v in self._tensors().items()}
            save_file(tensors, str(tmp / WEIGHTS_FILE), metadata={"plugin": self.plugin_name})
            for f in (CONFIG_FILE, WEIGHTS_FILE):
                os.chmod(tmp / f, 0o666 & ~umask)
            old = None
            if path.exists():
                old = path.with_name(f".{path.name}.old")
                if old.exists():
                    shutil.rmtree(old)
                os.replace(path, old)
            os.replace(tmp, path)
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return path

    @classmethod
    def load(cls, path: str | Path) -> RegionModel:
        """Load a folder written by :meth:`save`; errors name the folder and what is wrong."""
        from safetensors import SafetensorError
        from safetensors.numpy import load_file

        path = Path(path)
        config = read_model_config(path)
        if config.get("plugin") != cls.plugin_name:
            raise PluginError(f"{path / CONFIG_FILE}: plugin is {config.get('plugin')!r}, not {cls.plugin_name!r}")
        if int(config.get("format_version", -1)) > cls.format_version:
            raise PluginError(
                f"{path / CONFIG_FILE}: format_version {config.get('format_version')} is newer than this "
                f"facerig's {cls.plugin_name} plugin reads ({cls.format_version})"
            )
        try:
            check_size(path / WEIGHTS_FILE, MAX_MODEL_BYTES, "region model's weights file")
            tensors = load_file(str(path / WEIGHTS_FILE))
        except FileNotFoundError:
            raise PluginError(f"{path}: missing {WEIGHTS_FILE}") from None
        except ConfigError as exc:
            raise PluginError(str(exc)) from None
        except (SafetensorError, OSError, ValueError) as exc:
            raise PluginError(f"{path / WEIGHTS_FILE}: corrupt or truncated ({exc})") from None
        try:
            model = cls._from_saved(config.get("config", {}), tensors)
        except (ValueError, KeyError) as exc:
            raise PluginError(f"{path}: {exc}") from None
        return model


def _not_trainable(cls: type) -> str:
    return (f"plugin {getattr(cls, 'plugin_name', cls.__name__)!r} cannot be trained: "
            f"{cls.__module__}.{cls.__qualname__} does not implement RegionModel.from_training")


def read_model_config(path: str | Path) -> dict[str, Any]:
    """Read a model folder's ``config.json`` (which names the plugin that loads it)."""
    file = Path(path) / CONFIG_FILE
    try:
        config = json.loads(file.read_text())
    except FileNotFoundError:
        raise PluginError(f"{file}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PluginError(f"{file}: not valid JSON ({exc})") from None
    if not isinstance(config, dict) or not isinstance(config.get("plugin"), str):
        raise PluginError(f"{file}: must be a JSON object with a 'plugin' name")
    return config


def check_training_data(patches: np.ndarray, vertices: np.ndarray) -> int:
    """Validate ``(N, H, W, 3)`` patches and ``(N, V, 3)`` vertices for a ``fit``; returns N.

    Shared by the built-in models so every plugin names the same array in the same words.
    """
    if patches.ndim != 4 or patches.shape[-1] != 3:
        raise ValueError(f"patches: expected shape (N, H, W, 3), got {patches.shape}")
    if vertices.ndim != 3 or vertices.shape[-1] != 3:
        raise ValueError(f"vertices: expected shape (N, V, 3), got {vertices.shape}")
    n = patches.shape[0]
    if vertices.shape[0] != n:
        raise ValueError(f"vertices: {vertices.shape[0]} frames, but patches has {n}")
    return n


def check_rotation(rotation: np.ndarray, latent_dim: int) -> np.ndarray:
    """``rotation`` as float64 if it is an orthogonal (D, D) matrix (which keeps whitened latents whitened),
    else ValueError naming what is wrong.  Used by the models' ``rotated``."""
    rotation = np.asarray(rotation, dtype=np.float64)
    k = latent_dim
    if rotation.shape != (k, k):
        raise ValueError(f"rotation: expected shape ({k}, {k}), got {rotation.shape}")
    if not np.allclose(rotation @ rotation.T, np.eye(k), atol=1e-6):
        raise ValueError("rotation: must be orthogonal, or the latents would no longer be whitened")
    return rotation
