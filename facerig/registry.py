"""Plugin discovery through entry points, in three phases: find -> load -> classify.

Built-in region models, controllers and sinks are registered in facerig's own ``pyproject.toml`` the
same way a third-party distribution registers its own.  A plugin that fails to import, or is not what
its group expects, becomes a reported :class:`PluginInfo` with an ``error``; it never stops discovery.
Plugin modules must keep heavy imports (torch, GL, ZeroMQ) inside functions, so listing stays light.
"""

from __future__ import annotations

import importlib.metadata as md
import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

from facerig.errors import FacerigError, PluginError
from facerig.region_model import RegionModel, read_model_config

if TYPE_CHECKING:
    from facerig.head import Head

log = logging.getLogger(__name__)

REGIONS = "facerig.regions"
CONTROLLERS = "facerig.controllers"
SINKS = "facerig.sinks"
GROUPS = (REGIONS, CONTROLLERS, SINKS)


@dataclass(frozen=True)
class PluginInfo:
    """One discovered plugin: where it comes from and, once loaded, the object or the error."""

    group: str
    name: str
    value: str  # "module:attribute"
    distribution: str
    version: str
    obj: Any = None
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None and self.obj is not None


def _base_for(group: str) -> type:
    # Imported here: these modules import numpy at most.
    if group == REGIONS:
        from facerig.region_model import RegionModel

        return RegionModel
    if group == CONTROLLERS:
        from facerig.control.source import Controller

        return Controller
    from facerig.sinks.base import Sink

    return Sink


def find(entry_points: Callable[[], Iterable[md.EntryPoint]] | None = None) -> list[PluginInfo]:
    """Phase 1: every entry point in facerig's groups, without importing anything."""
    infos = []
    seen: set[tuple[str, str]] = set()
    eps = entry_points() if entry_points else md.entry_points()
    selected = [ep for ep in eps if ep.group in GROUPS] if entry_points else [
        ep for g in GROUPS for ep in md.entry_points(group=g)
    ]
    for ep in selected:
        dist = getattr(ep, "dist", None)
        key = (ep.group, ep.name)
        if key in seen:
            # The same distribution can be visible twice (e.g. an editable install plus a build dir).
            continue
        seen.add(key)
        infos.append(
            PluginInfo(
                group=ep.group,
                name=ep.name,
                value=ep.value,
                distribution=dist.metadata["Name"] if dist is not None else "?",
                version=dist.version if dist is not None else "?",
            )
        )
    return sorted(infos, key=lambda i: (GROUPS.index(i.group), i.name))


def load(info: PluginInfo) -> PluginInfo:
    """Phase 2: import the object; an exception becomes the info's ``error``."""
    module, _, attr = info.value.partition(":")
    try:
        obj = __import__(module, fromlist=["_"])
        for part in attr.split(".") if attr else []:
            obj = getattr(obj, part)
    except Exception as exc:  # noqa: BLE001 - any failure in third-party code is reported, not raised
        return replace(info, error=f"failed to load {info.value}: {type(exc).__name__}: {exc}")
    return replace(info, obj=obj)


def classify(info: PluginInfo) -> PluginInfo:
    """Phase 3: check the loaded object is a subclass of its group's base class."""
    if info.error is not None:
        return info
    base = _base_for(info.group)
    if not (isinstance(info.obj, type) and issubclass(info.obj, base)):
        return replace(info, obj=None, error=f"{info.value} is not a subclass of {base.__module__}.{base.__name__}")
    return info


class Registry:
    """The discovered plugins of one process.  Built once and passed around; never a global."""

    def __init__(self, entry_points: Callable[[], Iterable[md.EntryPoint]] | None = None) -> None:
        self._entry_points = entry_points
        self._infos: list[PluginInfo] | None = None

    def all(self) -> list[PluginInfo]:
        if self._infos is None:
            self._infos = [classify(load(i)) for i in find(self._entry_points)]
            for info in self._infos:
                if info.error:
                    log.warning("plugin %s %r (%s): %s", info.group, info.name, info.distribution, info.error)
        return list(self._infos)

    def names(self, group: str) -> list[str]:
        return [i.name for i in self.all() if i.group == group and i.ok]

    def get(self, group: str, name: str) -> Any:
        """The class registered as ``name`` in ``group``; PluginError naming it when missing or broken."""
        for info in self.all():
            if info.group == group and info.name == name:
                if info.error:
                    raise PluginError(f"{group} plugin {name!r} from {info.distribution} is broken: {info.error}")
                return info.obj
        known = ", ".join(self.names(group)) or "none"
        raise PluginError(f"no {group} plugin named {name!r} (installed: {known})")


def load_region_models(head: Head, registry: Registry) -> dict[str, RegionModel]:
    """Each region's model through its plugin, checked against the head's ROI and vertex set."""
    models = {}
    for spec in head.regions:
        path = head.region_path(spec.name)
        saved = read_model_config(path).get("plugin")
        if saved != spec.plugin:
            raise FacerigError(f"region {spec.name!r}: head.toml says plugin {spec.plugin!r}, {path} holds {saved!r}")
        model = registry.get(REGIONS, spec.plugin).load(path)
        x, y, w, h = spec.roi
        if tuple(model.patch_shape) != (h, w):
            raise FacerigError(f"region {spec.name!r}: model patch {model.patch_shape[1]}x{model.patch_shape[0]} "
                               f"does not match roi {w}x{h} ({path})")
        n = len(head.region_vertices[spec.name])
        if model.vertex_count != n:
            raise FacerigError(f"region {spec.name!r}: model has {model.vertex_count} vertices, the head's roi "
                               f"selects {n} ({path})")
        models[spec.name] = model
    return models
