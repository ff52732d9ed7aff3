"""The region dataset written by ``facerig prepare`` and read by ``facerig train`` / ``facerig eval``.

Layout of a dataset folder::

    head/                      the performer's head (head.toml, texture.png, mesh.safetensors with the
                               fitted neutral shape and the 20-mode PCA deformation basis)
    manifest.json              clips, regions (ROI, vertex indices) and one entry per frame
    regions/NAME/CLIP.safetensors   per tracked frame: patches (N, h, w, 3) uint8, vertices (N, V_r, 3)
                               float32 in head space (mm), frame (N,) int32 frame index in the clip
    tracking/CLIP.safetensors  per frame: pose (N, 7), coeffs (N, K), landmarks (N, 478, 3), ok (N,)
    report.json                SPEC §1 fields plus drift and timing
    figures/                   contact sheets of region crops over time, tracking error per frame
    work/                      caches that make ``prepare`` resumable

Frames are split into train and val by clip (several clips: the last one is val) or by time (one clip:
its last ``val_fraction``), never by random frames.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from facerig.errors import FacerigError

MANIFEST = "manifest.json"
FORMAT_VERSION = 1


@dataclass
class FrameEntry:
    clip: str
    index: int  # frame index in the clip
    t: float  # seconds from the clip's start
    tracked: bool
    split: str  # "train", "val" or "" (untracked)
    landmark_rmse_px: float | None = None
    reason: str | None = None  # why the frame was left out


@dataclass
class RegionEntry:
    name: str
    roi: list[int]  # x, y, w, h in texels of the dataset's texture
    vertex_indices: list[int]

    @property
    def width(self) -> int:
        return self.roi[2]

    @property
    def height(self) -> int:
        return self.roi[3]


@dataclass
class ClipEntry:
    name: str
    path: str
    fps: float
    width: int
    height: int
    frames: int


@dataclass
class Manifest:
    texture_size: int
    regions: list[RegionEntry]
    clips: list[ClipEntry]
    frames: list[FrameEntry] = field(default_factory=list)
    version: int = FORMAT_VERSION

    def save(self, root: Path) -> None:
        atomic_write_text(root / MANIFEST, json.dumps(asdict(self), indent=1) + "\n")

    @classmethod
    def load(cls, root: Path) -> Manifest:
        path = Path(root) / MANIFEST
        try:
            data = json.loads(path.read_text())
            if not isinstance(data, dict):
                raise FacerigError(f"{path}: corrupt manifest (a JSON {type(data).__name__}, not an object)")
            if data.get("version") != FORMAT_VERSION:
                raise FacerigError(f"{path}: dataset format {data.get('version')} is not {FORMAT_VERSION}")
            manifest = cls(
                texture_size=int(data["texture_size"]),
                regions=[RegionEntry(**r) for r in data["regions"]],
                clips=[ClipEntry(**c) for c in data["clips"]],
                frames=[FrameEntry(**f) for f in data["frames"]],
                version=data["version"],
            )
        except FileNotFoundError:
            raise FacerigError(f"{path}: not a facerig dataset (no manifest); run facerig prepare") from None
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError, AttributeError) as exc:
            raise FacerigError(f"{path}: corrupt manifest ({exc!r})") from None
        except IsADirectoryError:
            raise FacerigError(f"{path}: a folder, not a manifest") from None
        for name in [c.name for c in manifest.clips] + [r.name for r in manifest.regions]:
            if not _safe_name(name):
                raise FacerigError(f"{path}: clip or region name {name!r} is not a plain file name")
        return manifest

    def region(self, name: str) -> RegionEntry:
        for r in self.regions:
            if r.name == name:
                return r
        raise FacerigError(f"dataset has no region {name!r} (it has {', '.join(r.name for r in self.regions)})")


def _safe_name(name: Any) -> bool:
    """A clip or region name becomes a file or folder name in the dataset: no separators, no ``..``."""
    return (isinstance(name, str) and 0 < len(name) <= 255 and name not in (".", "..")
            and not any(c in name for c in "/\\\0"))


def atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def save_arrays(path: Path, arrays: dict[str, np.ndarray], metadata: dict[str, str] | None = None) -> None:
    """safetensors, written atomically (a crash never leaves a truncated file behind)."""
    from safetensors.numpy import save_file

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    save_file({k: np.ascontiguousarray(v) for k, v in arrays.items()}, str(tmp), metadata=metadata)
    os.replace(tmp, path)


def load_arrays(path: Path) -> dict[str, np.ndarray]:
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    from facerig.config import MAX_ARRAYS_BYTES, check_size

    try:
        check_size(path, MAX_ARRAYS_BYTES, "dataset arrays file")
        return load_file(str(path))
    except FileNotFoundError:
        raise FacerigError(f"{path}: missing") from None
    except (SafetensorError, OSError) as exc:
        raise FacerigError(f"{path}: corrupt or truncated ({exc})") from None


def load_region_frames(root: Path, region: str, split: str | None = None) -> dict[str, Any]:
    """All frames of one region (optionally of one split): patches, vertices, clip names, frame indices."""
    root = Path(root)
    manifest = Manifest.load(root)
    manifest.region(region)
    splits = {(f.clip, f.index): f.split for f in manifest.frames if f.tracked}
    patches, verts, clips, index = [], [], [], []
    for clip in manifest.clips:
        path = root / "regions" / region / f"{clip.name}.safetensors"
        if not path.exists():
            continue
        arrays = load_arrays(path)
        missing = [k for k in ("patches", "vertices", "frame") if k not in arrays]
        if missing:
            raise FacerigError(f"{path}: missing tensor {', '.join(repr(k) for k in missing)} (not a facerig dataset file)")
        keep = np.array([split is None or splits.get((clip.name, int(i))) == split for i in arrays["frame"]], bool)
        patches.append(arrays["patches"][keep])
        verts.append(arrays["vertices"][keep])
        index.append(arrays["frame"][keep])
        clips += [clip.name] * int(keep.sum())
    if not patches:
        raise FacerigError(f"{root}: no frames for region {region!r}")
    return {
        "patches": np.concatenate(patches),
        "vertices": np.concatenate(verts),
        "frame": np.concatenate(index),
        "clip": clips,
    }


def split_frames(frames: list[FrameEntry], clips: list[str], val_fraction: float) -> None:
    """Assign train/val in place: by clip when there are several, else the last part of the one clip."""
    tracked_clips = [c for c in clips if any(f.tracked and f.clip == c for f in frames)]
    if len(tracked_clips) >= 2:
        val_clip = tracked_clips[-1]
        for f in frames:
            f.split = ("val" if f.clip == val_clip else "train") if f.tracked else ""
        return
    n = max((f.index for f in frames), default=0) + 1
    cut = int(round(n * (1.0 - val_fraction)))
    for f in frames:
        f.split = ("val" if f.index >= cut else "train") if f.tracked else ""
