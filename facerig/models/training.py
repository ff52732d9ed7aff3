"""``facerig train``: train one region model on a prepared dataset and write it into a head folder (SPEC §1).

The core does what is the same for every plugin; the plugin's :meth:`RegionModel.from_training` does the
training itself (``vae``: the paper's loop in ``facerig_plugins.vae_training``; ``pca``, ``gplvm`` and
third-party models their own).  The core:

- finds the plugin through the ``facerig.regions`` entry points (never by name), refuses one that is not
  trainable and a ``--preset`` it does not list, warns about ``--preset/--epochs/--resume`` it ignores;
- loads and checks the region's train and val frames, creates HEAD from DATASET/head when missing and
  checks the dataset was made for it;
- hands the plugin a :class:`TrainingData` and a :class:`TrainingContext` (device, options, the work
  folder, checkpoint helpers in the format below, the process group under torchrun, a logger);
- saves the returned model, points head.toml at it, and reports reconstruction metrics.

Files, for head folder HEAD and region NAME::

    HEAD/regions/NAME/           config.json + model.safetensors (written at the end, atomically), and what
                                 the plugin adds after the save (the vae: loss.png)
    HEAD/head.toml               NAME's entry (roi, plugin, path) added or replaced; other regions kept
    HEAD/.train/NAME/checkpoint.safetensors
                                 ``ctx.save_checkpoint``: one safetensors file, written atomically, the
                                 plugin's tensors with its JSON settings (format, plugin, region, epoch, ...)
                                 in the header (no pickle); ``ctx.load_checkpoint`` reads it for --resume

Distributed: under ``torchrun`` (``WORLD_SIZE`` > 1) a plugin that declares ``distributed_training`` runs
on every process (gloo on CPU, NCCL on CUDA) and gets the process group as ``ctx.dist``; others run on
rank 0 alone.  Only rank 0 writes files.

Errors (a dataset from another head, a corrupt or mismatched checkpoint, NaN losses, no CUDA) raise
:class:`TrainingError` with one line that says what is wrong; nothing already on disk is overwritten.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from facerig.errors import FacerigError
from facerig.region_model import RegionModel, TrainingContext, TrainingData, TrainingError

log = logging.getLogger(__name__)

# libgomp's worker threads spin while they wait for each other.  On a machine shared with other work (two
# cores here) a spinning torch runs 10-40x slower: a training step of 0.1 s took 4 s with one core busy
# elsewhere.  Passive waiting costs next to nothing when the cores are free.  It only takes effect if set
# before torch is first imported (train_cli imports this module first); an explicit setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

TRAIN_DIR = ".train"
CHECKPOINT_FILE = "checkpoint.safetensors"
CHECKPOINT_FORMAT = 1
_NEUTRAL_TOLERANCE = 0.02  # RMS neutral-shape difference, relative to the mesh's size, that means "another head"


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
    """Train region ``region`` of ``dataset`` with ``plugin`` into head folder ``out_head``; returns a summary
    ({} on processes other than rank 0).

    ``preset``, ``epochs`` and ``seed`` default to the plugin's choice (the vae: preset ``cpu`` on the CPU
    and ``paper`` on CUDA, the preset's epochs, seed 0 or the checkpoint's).
    """
    from facerig.capture.dataset import Manifest
    from facerig.head import RegionSpec

    dataset, out_head = Path(dataset), Path(out_head)
    cls = _plugin_class(plugin, registry)
    name = cls.plugin_name
    if not cls.is_trainable():
        raise TrainingError(f"plugin {name!r} cannot be trained: {cls.__module__}.{cls.__qualname__} does not "
                            f"implement RegionModel.from_training")
    manifest = Manifest.load(dataset)
    entry = manifest.region(region)
    spec = RegionSpec(name=region, roi=tuple(int(v) for v in entry.roi), plugin=name, path=f"regions/{region}")
    try:
        spec.validate()
    except ValueError as exc:
        raise TrainingError(f"region {region!r}: {exc}") from None
    if epochs is not None and (isinstance(epochs, bool) or not isinstance(epochs, int) or epochs < 1):
        raise TrainingError(f"epochs: expected a positive integer, got {epochs!r}")
    _check_options(cls, preset, epochs, resume)
    data = _load_data(dataset, region, entry)

    dist = _Dist.start(device)
    try:
        if dist.is_main:
            _ensure_head(dataset, out_head)
        dist.barrier()
        head = _check_head(dataset, out_head, manifest, entry)
        work = out_head / TRAIN_DIR / region
        ctx = _Context(region=region, plugin=name, device=dist.device, preset=preset, epochs=epochs, resume=resume,
                       seed=seed, progress=progress, work_dir=work, checkpoint_path=work / CHECKPOINT_FILE,
                       model_dir=out_head / spec.path, dist=dist, log=log)
        summary: dict[str, Any] = {}
        if dist.is_main or cls.distributed_training:
            t0 = time.perf_counter()
            try:
                model = cls.from_training(data, ctx)
            except ValueError as exc:
                raise TrainingError(f"plugin {name!r} on region {region!r}: {exc}") from None
            seconds = time.perf_counter() - t0
            if dist.is_main:
                summary = _finish(cls, ctx, data, model, seconds, head, out_head, spec)
        dist.barrier()
        return summary
    finally:
        dist.close()


class _Context(TrainingContext):
    """The core's :class:`TrainingContext`: checkpoints in the format of :func:`save_checkpoint`."""

    def save_checkpoint(self, tensors: dict[str, np.ndarray], meta: dict[str, Any]) -> Path:
        if "epoch" not in meta:
            raise ValueError("checkpoint meta: needs an 'epoch'")
        save_checkpoint(self.checkpoint_path, tensors,
                        {"format": CHECKPOINT_FORMAT, "plugin": self.plugin, "region": self.region, **meta})
        return self.checkpoint_path

    def load_checkpoint(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        path = self.checkpoint_path
        if not path.is_file():
            raise TrainingError(f"--resume: no checkpoint at {path}; train without --resume to start")
        tensors, meta = load_checkpoint(path)
        for key, want in (("plugin", self.plugin), ("region", self.region)):
            if meta.get(key) != want:
                raise TrainingError(f"{path}: the checkpoint's {key} is {meta.get(key)!r}, this run's {want!r}; "
                                    f"train without --resume to start over")
        return tensors, meta


# -- plugins ------------------------------------------------------------------------------------------------
def _plugin_class(plugin: str | type, registry: Any) -> type[RegionModel]:
    """The region model class: given, or registered under ``plugin`` in the ``facerig.regions`` group."""
    if isinstance(plugin, type):
        if not issubclass(plugin, RegionModel):
            raise TrainingError(f"{plugin.__qualname__}: not a subclass of facerig.region_model.RegionModel")
        return plugin
    if registry is None:
        from facerig.registry import Registry

        registry = Registry()
    from facerig.registry import REGIONS

    return registry.get(REGIONS, plugin)


def _check_options(cls: type[RegionModel], preset: str | None, epochs: int | None, resume: bool) -> None:
    """Refuse a preset the plugin does not list; warn about options it does not take."""
    name = cls.plugin_name
    if preset is not None and cls.presets and preset not in cls.presets:
        raise TrainingError(f"--preset: no {name} preset {preset!r} (presets: {', '.join(cls.presets)})")
    takes = {"--preset": bool(cls.presets), "--epochs": cls.trains_in_epochs, "--resume": cls.trains_in_epochs}
    given = {"--preset": preset is not None, "--epochs": epochs is not None, "--resume": resume}
    ignored = [flag for flag in takes if given[flag] and not takes[flag]]
    if ignored:
        why = "is fitted in one step" if not cls.trains_in_epochs else "has no presets"
        log.warning("plugin %s %s: %s %s not apply", name, why, " and ".join(ignored),
                    "does" if len(ignored) == 1 else "do")


def _load_data(dataset: Path, region: str, entry: Any) -> TrainingData:
    """The region's train and val frames, checked against the manifest."""
    from facerig.capture.dataset import load_region_frames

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
    return TrainingData(train["patches"], train["vertices"], None if val is None else val["patches"],
                        None if val is None else val["vertices"])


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
def _finish(cls: type[RegionModel], ctx: _Context, data: TrainingData, model: Any, seconds: float, head: Any,
            head_root: Path, spec: Any) -> dict[str, Any]:
    """Check what the plugin returned, save it into the head, run its after-save callbacks, summarise."""
    name = cls.plugin_name
    if not isinstance(model, RegionModel):
        raise TrainingError(f"plugin {name!r}: from_training returned {type(model).__name__}, not a RegionModel")
    if model.plugin_name != name:
        raise TrainingError(f"plugin {name!r}: from_training returned a {model.plugin_name!r} model")
    if tuple(model.patch_shape) != data.patch_shape or int(model.vertex_count) != data.vertex_count:
        raise TrainingError(f"plugin {name!r}: the model's patch {tuple(model.patch_shape)} and {model.vertex_count} "
                            f"vertices do not match the region's {data.patch_shape} and {data.vertex_count}")
    model.to("cpu")
    path = _write_region(head_root, ctx.region, spec, model)
    extra: dict[str, Any] = {}
    for callback in ctx._after_save:
        extra.update(callback(path) or {})
    mpu = head.spec.metres_per_unit
    summary: dict[str, Any] = {
        "region": ctx.region, "plugin": name, "latent_dim": int(model.latent_dim), "train_frames": len(data),
        "val_frames": data.val_frames, "seconds": seconds, "model": str(path), "head": str(head_root),
        "metrics": {"train": _metrics(model, data.patches, data.vertices, mpu),
                    "val": _metrics(model, data.val_patches, data.val_vertices, mpu)},
    }
    summary.update(ctx.summary)
    summary.update(extra)
    return summary


def _write_region(head_root: Path, region: str, spec: Any, model: RegionModel) -> Path:
    """Save the model folder, then point head.toml's entry for the region at it (both atomic)."""
    from facerig.config import dump_toml, to_table
    from facerig.head import HEAD_FILE, load_head

    model_dir = head_root / spec.path
    model.save(model_dir)
    # Re-read head.toml now, not the copy from the start of training: another region may have been
    # trained into the same head meanwhile (e.g. eyes and mouth in parallel) and must not be dropped.
    current = load_head(head_root).spec
    regions = [r for r in current.regions if r.name != region]
    pos = next((i for i, r in enumerate(current.regions) if r.name == region), len(regions))
    regions.insert(pos, spec)
    new = dataclasses.replace(current, regions=tuple(regions))
    path = head_root / HEAD_FILE
    fd, tmp = tempfile.mkstemp(prefix=f".{HEAD_FILE}.", dir=head_root)
    with os.fdopen(fd, "w") as f:
        f.write(dump_toml(to_table(new)))
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)
    return model_dir


def _metrics(model: RegionModel, patches: np.ndarray | None, vertices: np.ndarray | None,
             metres_per_unit: float) -> dict[str, float] | None:
    """Reconstruction errors through encode -> decode (SPEC §6 units)."""
    if patches is None or not len(patches):
        return None
    tex_err, geo_err, n = 0.0, 0.0, 0
    for i in range(0, len(patches), 16):
        p = patches[i : i + 16].astype(np.float32) / 255.0
        v = vertices[i : i + 16]
        rp, rv = model.decode_batch(model.encode_batch(p, v))
        tex_err += float(np.abs(rp - p).mean()) * len(p)
        geo_err += float(np.abs(rv - v).mean()) * len(p)
        n += len(p)
    return {"texture_mae": tex_err / n, "geometry_mad_m": geo_err / n * metres_per_unit}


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
        """Check the device and join the process group; torch is imported only for CUDA or torchrun."""
        if device not in ("cpu", "cuda") and not device.startswith("cuda:"):
            raise TrainingError(f"--device {device}: expected cpu or cuda")
        world = int(os.environ.get("WORLD_SIZE", "1") or 1)
        if device == "cpu" and world <= 1:
            return cls(1, 0, device, False)  # a numpy-only plugin trains without torch
        import torch

        if device.startswith("cuda") and not torch.cuda.is_available():
            build = "a CPU-only build" if torch.version.cuda is None else f"built for CUDA {torch.version.cuda}"
            raise TrainingError(f"--device {device}: no CUDA device is available (torch {torch.__version__}, {build})")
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


__all__ = ["CHECKPOINT_FILE", "TRAIN_DIR", "TrainingError", "load_checkpoint", "save_checkpoint", "train_region"]
