"""The mixer: which source's values a region shows when several sources speak at once.

Two rules (``[mixer] mode``):

- ``latest``: the newest message wins, per axis (what a single operator expects).
- ``priority``: per region, the highest source in ``priority`` that has spoken within ``takeover_s``
  holds it; a higher source that goes quiet for that long hands the region back to the next one, whose
  own newest values show at once.  Sources not listed rank below every listed one, equal among
  themselves (the newest of them wins).  When nobody has spoken lately, the last holder keeps it.

Each source's values pass through its ``gain`` and ``offset`` (``value * gain + offset``) before
clamping.  The mixer knows nothing of threads: :class:`facerig.control.state.ControlState` calls it
under its own lock.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

MODES = ("latest", "priority")
LATEST = "latest"  # `/facerig/source latest` returns to the newest-message rule


@dataclass(frozen=True)
class MixerConfig:
    mode: str = "latest"  # "latest" | "priority"
    priority: tuple[str, ...] = ()  # source names, highest first (e.g. ["show", "midi", "osc"])
    takeover_s: float = 1.0  # a higher source quiet this long hands its regions back
    gain: dict[str, float] = field(default_factory=dict)  # per source, default 1
    offset: dict[str, float] = field(default_factory=dict)  # per source, default 0

    def validate(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode: must be one of {', '.join(MODES)}")
        if not (self.takeover_s > 0 and math.isfinite(self.takeover_s)):
            raise ValueError("takeover_s: must be a positive number")
        if len(set(self.priority)) != len(self.priority):
            raise ValueError("priority: a source is listed twice")
        for table in ("gain", "offset"):
            for name, value in getattr(self, table).items():
                if not math.isfinite(value):
                    raise ValueError(f"{table}.{name}: must be a finite number")


@dataclass
class SourceStats:
    messages: int = 0
    last: float | None = None  # Unix time of its newest message


class Mixer:
    """Per-source values and the rule that picks each region's holder."""

    def __init__(self, config: MixerConfig, targets: Mapping[str, np.ndarray]) -> None:
        config.validate()
        self.mode = config.mode
        self.priority: list[str] = list(config.priority)
        self.takeover_s = config.takeover_s
        self._gain = dict(config.gain)
        self._offset = dict(config.offset)
        self._regions = list(targets)
        self.holders: dict[str, str | None] = {r: None for r in targets}
        self._values: dict[str, dict[str, np.ndarray]] = {}  # source -> region -> its newest values
        self._spoke: dict[tuple[str, str], float] = {}  # (source, region) -> when it last wrote there
        self.sources: dict[str, SourceStats] = {}

    # -- settings --------------------------------------------------------------------------------
    def set_priority(self, source: str) -> None:
        """``source`` first (switching to the priority rule), or ``latest`` for the newest-message rule."""
        if source == LATEST:
            self.mode = LATEST
            return
        self.mode = "priority"
        self.priority = [source, *(s for s in self.priority if s != source)]

    def scale(self, source: str, value: float) -> float:
        return value * self._gain.get(source, 1.0) + self._offset.get(source, 0.0)

    # -- writing ---------------------------------------------------------------------------------
    def note(self, source: str, now: float) -> None:
        st = self.sources.setdefault(source, SourceStats())
        st.messages += 1
        st.last = now

    def write(self, source: str, region: str, axis: int, value: float, targets: dict[str, np.ndarray],
              now: float) -> None:
        """Record a clamped value; in ``latest`` mode it is the region's target at once."""
        if self.mode == LATEST:
            targets[region][axis] = value
            self.holders[region] = source
            return
        mine = self._values.setdefault(source, {})
        if region not in mine:
            mine[region] = targets[region].copy()  # axes it never sent start where the region is
        mine[region][axis] = value
        self._spoke[(source, region)] = now

    def resolve(self, targets: dict[str, np.ndarray], now: float) -> None:
        """Priority mode: pick each region's holder and copy its values into ``targets``."""
        if self.mode == LATEST:
            return
        for region in self._regions:
            live = [(s, t) for (s, r), t in self._spoke.items() if r == region and now - t <= self.takeover_s]
            if live:
                holder = min(live, key=lambda st: (self._rank(st[0]), -st[1]))[0]
            else:
                holder = self.holders[region]
            self.holders[region] = holder
            if holder is not None and region in self._values.get(holder, {}):
                targets[region][:] = self._values[holder][region]

    def _rank(self, source: str) -> int:
        try:
            return self.priority.index(source)
        except ValueError:
            return len(self.priority)

    # -- status ----------------------------------------------------------------------------------
    def status(self, now: float) -> dict[str, object]:
        return {
            "mode": self.mode,
            "priority": list(self.priority),
            "holders": dict(self.holders),
            "sources": {name: {"messages": st.messages,
                               "age_s": None if st.last is None else round(max(0.0, now - st.last), 3)}
                        for name, st in self.sources.items()},
        }


def check_source_name(name: object) -> str:
    """A source name from a message (``/facerig/source s``): a short identifier."""
    if not isinstance(name, str) or not name or len(name) > 64 or not all(c.isalnum() or c in "_-" for c in name):
        raise ValueError(f"source name {name!r}: expected a short identifier (letters, digits, _ and -)")
    return name
