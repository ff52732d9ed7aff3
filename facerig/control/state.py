"""Control state: what every controller writes and what the render loop reads once per frame.

Controllers turn their messages into :class:`ControlEvent` values and hand them to
:meth:`ControlState.apply`; the mixer (:mod:`facerig.control.mixer`) decides whose values a region shows
(by default the newest value wins per axis).  The loop calls :meth:`ControlState.snapshot`
once per frame, which advances a per-axis One Euro filter (the smoothing of SPEC §5) and returns an
immutable :class:`ControlSnapshot`.  All locking lives here, so controllers stay lock-free.

Besides the regions' latents the state holds the head pose (``/facerig/head/ypr``, VMC's head bone, Live
Link's head rotation): the pseudo-region :data:`HEAD` with three axes, yaw, pitch and roll in degrees,
clamped to :data:`HEAD_BOUNDS_DEG`.  It goes through the same mixer and the same One Euro filter as the
latents, on degrees / :data:`HEAD_UNIT_DEG` so that the filter's ``beta`` and ``snap`` mean for a head
turn what they mean for a latent (a 45 degree turn is 4.5 units, a latent's range -4..+4); source gains
and offsets do not apply to it.  It is never a region: not in ``region_dims`` nor in ``latents``, but in
the snapshot's ``head``.
"""

from __future__ import annotations

import heapq
import itertools
import math
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from facerig.control.mixer import Mixer, MixerConfig

#: The head pose's pseudo-region name in control events (a head may not name a region so).
HEAD = "head"
#: Bounds of yaw, pitch and roll in degrees: what a face filmed from the front can turn and stay a face.
HEAD_BOUNDS_DEG = ((-45.0, 45.0), (-30.0, 30.0), (-30.0, 30.0))
HEAD_UNIT_DEG = 10.0  # the head pose is filtered in units of this many degrees


@dataclass(frozen=True)
class ControlEvent:
    """Set some latent axes at once.  A bundle is one event, so it applies atomically.

    ``axes`` holds ``(region, axis, value)`` triples.  ``seq`` and ``t`` are the sender's own
    sequence number and Unix time when the message carried them; ``received`` is when facerig got it.
    ``playback`` marks values facerig makes itself (a clip or a preset fade, once per frame): they move
    the face but are not control messages, so frames keep naming the newest message in ``control_seq``
    and ``control_t`` (what latency is measured against).
    """

    source: str
    axes: tuple[tuple[str, int, float], ...]
    seq: int | None = None
    t: float | None = None
    received: float = field(default_factory=time.time)
    playback: bool = False


@dataclass(frozen=True)
class ControlSnapshot:
    """The control values one frame is rendered from."""

    latents: Mapping[str, tuple[float, ...]]  # after clamping and smoothing
    targets: Mapping[str, tuple[float, ...]]  # newest raw values, clamped
    control_seq: int  # newest applied event's own seq, else the count of applied events
    control_t: float  # its own t, else when it was received (Unix seconds)
    applied: int  # events applied so far
    head: tuple[float, float, float] = (0.0, 0.0, 0.0)  # yaw, pitch, roll in degrees, clamped and smoothed


@dataclass(frozen=True)
class SmoothingConfig:
    """One Euro filter settings (Casiez et al. 2012).  ``time_constant`` = 1 / (2 pi min_cutoff)."""

    time_constant: float = 0.03  # seconds; 0 turns smoothing off
    beta: float = 0.5  # how quickly the cutoff rises with speed (1/latent unit)
    d_cutoff_hz: float = 1.0  # cutoff of the speed estimate
    snap: float = 1e-3  # within this distance of the target the filter lands on it, so decoding stops

    def validate(self) -> None:
        if self.time_constant < 0 or not math.isfinite(self.time_constant):
            raise ValueError("time_constant: must be a finite number >= 0")
        if self.beta < 0:
            raise ValueError("beta: must be >= 0")
        if self.d_cutoff_hz <= 0:
            raise ValueError("d_cutoff_hz: must be positive")


class OneEuro:
    """A One Euro low-pass filter over a vector, advanced with explicit time steps."""

    def __init__(self, x0: np.ndarray, config: SmoothingConfig) -> None:
        self.config = config
        self.x = np.array(x0, dtype=np.float64)
        self.dx = np.zeros_like(self.x)

    @staticmethod
    def _alpha(cutoff_hz: np.ndarray | float, dt: float) -> np.ndarray | float:
        tau = 1.0 / (2.0 * math.pi * cutoff_hz)
        return 1.0 / (1.0 + tau / dt)

    def step(self, target: np.ndarray, dt: float, time_constant: float) -> np.ndarray:
        if time_constant <= 0 or dt <= 0:
            self.x = np.array(target, dtype=np.float64)
            self.dx[:] = 0
            return self.x
        c = self.config
        raw_dx = (target - self.x) / dt
        self.dx += self._alpha(c.d_cutoff_hz, dt) * (raw_dx - self.dx)
        cutoff = 1.0 / (2.0 * math.pi * time_constant) + c.beta * np.abs(self.dx)
        self.x = self.x + self._alpha(cutoff, dt) * (target - self.x)
        close = np.abs(target - self.x) < c.snap
        self.x[close] = target[close]
        self.dx[close] = 0.0
        return self.x


class ControlState:
    """Thread-safe newest-value-wins store of latent targets, with smoothing and scheduled bundles.

    ``bounds`` maps each region to a ``(D, 2)`` array of (low, high) per latent axis; values are
    clamped to them.  NaN and infinity never reach here: controllers drop them and count them.
    """

    MAX_SCHEDULED = 256

    def __init__(
        self,
        bounds: Mapping[str, np.ndarray],
        smoothing: SmoothingConfig | None = None,
        clock=time.time,
        mixer: MixerConfig | None = None,
    ) -> None:
        self._lock = threading.Lock()
        self._clock = clock
        if HEAD in bounds:
            raise ValueError(f"{HEAD!r} is the head pose, not a region name")
        self._bounds = {k: np.asarray(v, dtype=np.float64).reshape(-1, 2) for k, v in bounds.items()}
        self._regions = list(self._bounds)
        self._bounds[HEAD] = np.array(HEAD_BOUNDS_DEG) / HEAD_UNIT_DEG
        self._smoothing = smoothing or SmoothingConfig()
        self._time_constant = self._smoothing.time_constant
        self._targets = {k: np.clip(0.0, b[:, 0], b[:, 1]) for k, b in self._bounds.items()}
        self._filters = {k: OneEuro(v, self._smoothing) for k, v in self._targets.items()}
        self._mixer = Mixer(mixer or MixerConfig(), self._targets)
        self._last_snapshot_t: float | None = None
        self._applied = 0
        self._control_seq = 0
        self._control_t = 0.0
        self._scheduled: list[tuple[float, int, ControlEvent]] = []
        self._tiebreak = itertools.count()
        self.scheduled_dropped = 0

    @property
    def region_dims(self) -> dict[str, int]:
        """Latent size per region: what controllers need to validate addresses (the head pose is not one)."""
        return {k: len(self._bounds[k]) for k in self._regions}

    @property
    def time_constant(self) -> float:
        return self._time_constant

    def set_smoothing(self, time_constant: float) -> None:
        """Set the filter's time constant in seconds (0 turns smoothing off)."""
        if not math.isfinite(time_constant) or time_constant < 0:
            raise ValueError("smoothing time constant must be a finite number >= 0")
        with self._lock:
            self._time_constant = float(time_constant)

    def set_priority(self, source: str) -> None:
        """Put ``source`` first in the mixer's priority order (``latest``: the newest message wins)."""
        with self._lock:
            self._mixer.set_priority(source)

    def mixer_status(self) -> dict[str, object]:
        """Mode, priority, which source holds each region, and each source's count and last-message age."""
        with self._lock:
            return self._mixer.status(self._clock())

    def apply(self, event: ControlEvent, at: float | None = None) -> None:
        """Apply ``event`` now, or at Unix time ``at`` (bundle time tags) without blocking the caller."""
        with self._lock:
            if at is not None and at > self._clock():
                if len(self._scheduled) >= self.MAX_SCHEDULED:
                    heapq.heappop(self._scheduled)  # the earliest is the oldest intent: drop it, count it
                    self.scheduled_dropped += 1
                heapq.heappush(self._scheduled, (at, next(self._tiebreak), event))
                return
            self._apply_locked(event)

    def _apply_locked(self, event: ControlEvent) -> None:
        for region, axis, _ in event.axes:
            b = self._bounds.get(region)
            if b is None or not 0 <= axis < len(b):
                raise KeyError(f"no latent axis {axis} in region {region!r}")
        mixer, now = self._mixer, self._clock()
        mixer.note(event.source, now)
        for region, axis, value in event.axes:
            b = self._bounds[region]
            # The head pose arrives in degrees and is kept in HEAD_UNIT_DEG units; gains are for latents.
            v = float(value) / HEAD_UNIT_DEG if region == HEAD else mixer.scale(event.source, float(value))
            clamped = min(max(v, b[axis, 0]), b[axis, 1])
            mixer.write(event.source, region, axis, clamped, self._targets, now)
        if event.playback:
            return
        self._applied += 1
        self._control_seq = event.seq if event.seq is not None else self._applied
        self._control_t = event.t if event.t is not None else event.received

    def snapshot(self, now: float | None = None) -> ControlSnapshot:
        """Advance the smoothing filters to ``now`` and return the values to render."""
        with self._lock:
            now = self._clock() if now is None else now
            while self._scheduled and self._scheduled[0][0] <= now:
                self._apply_locked(heapq.heappop(self._scheduled)[2])
            self._mixer.resolve(self._targets, now)
            dt = 0.0 if self._last_snapshot_t is None else max(0.0, now - self._last_snapshot_t)
            self._last_snapshot_t = now
            latents = {
                k: tuple(float(v) for v in f.step(self._targets[k], dt, self._time_constant))
                for k, f in self._filters.items()
            }
            head = latents.pop(HEAD)
            targets = {k: tuple(float(v) for v in self._targets[k]) for k in self._regions}
            return ControlSnapshot(latents, targets, self._control_seq, self._control_t, self._applied,
                                   head=tuple(v * HEAD_UNIT_DEG for v in head))
