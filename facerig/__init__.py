"""facerig: a headless animation server for a hybrid photoreal face (Paier, Hilsmann & Eisert 2020).

The flow is one direction: controllers -> control state -> region models -> compositor -> renderer
-> sinks; each stage is one subpackage (docs/architecture.md).

What plugin authors import is re-exported here, so it has one stable path whatever the package's
inside looks like::

    from facerig import RegionModel, TrainingData, TrainingContext   # facerig.regions
    from facerig import Controller, ControlEvent, ControllerContext   # facerig.controllers
    from facerig import Sink, Frame, Topology                         # facerig.sinks

The names are resolved on first use, so ``import facerig`` stays light (no numpy until asked for).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: public name -> module that defines it
_PUBLIC = {
    "RegionModel": "facerig.region_model",
    "check_training_data": "facerig.region_model",
    "check_rotation": "facerig.region_model",
    "TrainingData": "facerig.region_model",
    "TrainingContext": "facerig.region_model",
    "TrainingError": "facerig.region_model",
    "Controller": "facerig.control.source",
    "ControllerContext": "facerig.control.source",
    "ControlTarget": "facerig.control.source",
    "ShowTarget": "facerig.control.source",
    "ShowError": "facerig.control.source",
    "ControlEvent": "facerig.control.state",
    "Sink": "facerig.sinks.base",
    "Frame": "facerig.sinks.base",
    "Topology": "facerig.sinks.base",
    "FacerigError": "facerig.errors",
    "PluginError": "facerig.errors",
}

__all__ = [  # the same names as _PUBLIC (a test checks), spelled out for linters and type checkers
    "__version__", "RegionModel", "check_training_data", "check_rotation", "TrainingData", "TrainingContext",
    "TrainingError", "Controller", "ControllerContext",
    "ControlTarget", "ShowTarget", "ShowError", "ControlEvent", "Sink", "Frame", "Topology", "FacerigError", "PluginError",
]

if TYPE_CHECKING:
    from facerig.control.source import Controller, ControllerContext, ControlTarget, ShowError, ShowTarget
    from facerig.control.state import ControlEvent
    from facerig.errors import FacerigError, PluginError
    from facerig.region_model import (
        RegionModel,
        TrainingContext,
        TrainingData,
        TrainingError,
        check_rotation,
        check_training_data,
    )
    from facerig.sinks.base import Frame, Sink, Topology


def __getattr__(name: str) -> Any:
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module 'facerig' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # resolved once
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
