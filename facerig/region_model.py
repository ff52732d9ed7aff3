"""The region model interface (SPEC §2) and its folder format.

A region model maps a small latent vector to a texture patch and the region's vertices.  On disk it is
a folder with ``config.json`` (plugin name, class name and versions stamped in) and
``model.safetensors``; nothing is ever unpickled.  Plugins subclass :class:`RegionModel` and fill in
four hooks: ``decode_batch``, ``encode``, ``_config`` / ``_tensors`` and ``_from_saved``.

This module imports numpy only, so plugin discovery stays light.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from facerig import __version__
from facerig.errors import PluginError

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"


class RegionModel(ABC):
    """Base class of region models: whitened latents, batched decode, encode, save/load."""

    plugin_name: ClassVar[str]  # the entry-point name, stamped into config.json
    format_version: ClassVar[int] = 1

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
            tensors = load_file(str(path / WEIGHTS_FILE))
        except FileNotFoundError:
            raise PluginError(f"{path}: missing {WEIGHTS_FILE}") from None
        except (SafetensorError, OSError, ValueError) as exc:
            raise PluginError(f"{path / WEIGHTS_FILE}: corrupt or truncated ({exc})") from None
        try:
            model = cls._from_saved(config.get("config", {}), tensors)
        except (ValueError, KeyError) as exc:
            raise PluginError(f"{path}: {exc}") from None
        return model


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
