"""A capture performer's calibration: landmark features -> ARKit coefficients, neutral and range per axis.

The capture source (``facerig serve --capture``) measures a few geometric *features* on the FaceMesh
landmarks of each frame (:data:`FEATURES`, computed by :mod:`facerig.capture.expressions` on landmarks
aligned to the head's template: lid openings, iris offsets, brow heights, jaw and lip distances, mouth
corners; lengths in units of the template's inter-ocular distance).  A feature means nothing until it is
compared with the same performer's neutral face: :class:`Calibration` holds, per feature, the neutral
value and the range seen (low, high), and turns features into the 52 ARKit coefficients
(:meth:`Calibration.coefficients`): each supported coefficient is how far one feature has moved from
its neutral towards one end of its range, clipped to 0..1.  Coefficients landmarks do not show are 0.

``facerig calibrate`` and ``/facerig/calibrate`` record a few seconds of range of motion
(:func:`calibrate`): the first :data:`NEUTRAL_FRACTION` of the window is the neutral hold (median), the
1st and 99th percentiles over the window are the range.  An axis the performer did not move (its range
smaller than a third of the default span) keeps the default span, so a short take never makes an axis
hypersensitive.  The same record holds the head pose's neutral (subtracted from the tracked pose) and,
for the ``encoder`` mode, each region's neutral latents (shifted onto the head's own neutral).

File (JSON; written atomically)::

    {"format": "facerig-capture-calibration", "version": 1, "samples": 90, "seconds": 3.0,
     "features": {"eye_open_l": [neutral, low, high], ...}, "head_neutral": [yaw, pitch, roll],
     "latent_neutral": {"mouth": [...], ...}}
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from facerig.errors import FacerigError
from facerig.wire import arkit
from facerig.wire.jsonfile import write_json_atomic

FORMAT = "facerig-capture-calibration"
VERSION = 1
NEUTRAL_FRACTION = 0.2  # the first fifth of a calibration window is the neutral hold
MIN_SPAN_FRACTION = 1.0 / 3.0  # an axis that moved less than this much of its default span keeps the default

#: Landmark features, in this order (lengths over the template's inter-ocular distance; "l" is the subject's
#: left, which is the image's right; x grows to the image's right, y upwards, on the frontalised face).
FEATURES: tuple[str, ...] = (
    "eye_open_l", "eye_open_r",  # lid opening over eye width
    "gaze_x_l", "gaze_x_r",  # iris centre from the eye's centre, over eye width (+: the image's right)
    "gaze_y_l", "gaze_y_r",  # the same upwards
    "brow_inner",  # the inner brow points' height above the eyes
    "brow_outer_l", "brow_outer_r",  # an outer brow point's height above its eye
    "brow_l", "brow_r",  # the whole brow's mean height above its eye
    "jaw",  # nose base to chin
    "lip_gap",  # inner lips apart
    "mouth_width",  # corner to corner
    "corner_up_l", "corner_up_r",  # a mouth corner's height over the lips' centre
    "corner_out_l", "corner_out_r",  # a mouth corner's distance out from the lips' centre
)
F = {name: i for i, name in enumerate(FEATURES)}

#: A typical neutral face's features and the spans (neutral - low, high - neutral) an average performer
#: moves, in feature units: the first frames and the 1st/99th percentiles of the clips in ../shared/data
#: (README, "Capture").  They stand in until a performer is calibrated.
DEFAULT_NEUTRAL: dict[str, float] = {
    "eye_open_l": 0.28, "eye_open_r": 0.29, "gaze_x_l": -0.01, "gaze_x_r": 0.01, "gaze_y_l": 0.04,
    "gaze_y_r": 0.03, "brow_inner": 0.35, "brow_outer_l": 0.235, "brow_outer_r": 0.33, "brow_l": 0.33,
    "brow_r": 0.38, "jaw": 0.93, "lip_gap": 0.005, "mouth_width": 0.69, "corner_up_l": 0.015,
    "corner_up_r": 0.035, "corner_out_l": 0.355, "corner_out_r": 0.34,
}
DEFAULT_SPAN: dict[str, tuple[float, float]] = {
    "eye_open_l": (0.24, 0.08), "eye_open_r": (0.24, 0.08),
    "gaze_x_l": (0.15, 0.15), "gaze_x_r": (0.15, 0.15),
    "gaze_y_l": (0.07, 0.06), "gaze_y_r": (0.07, 0.06),
    "brow_inner": (0.05, 0.09),
    "brow_outer_l": (0.05, 0.09), "brow_outer_r": (0.05, 0.09),
    "brow_l": (0.05, 0.09), "brow_r": (0.05, 0.09),
    "jaw": (0.03, 0.2),
    "lip_gap": (0.01, 0.35),
    "mouth_width": (0.3, 0.3),
    "corner_up_l": (0.05, 0.12), "corner_up_r": (0.05, 0.12),
    "corner_out_l": (0.15, 0.15), "corner_out_r": (0.15, 0.15),
}

#: ARKit coefficients estimated from landmarks (the rest stay 0): (feature, direction), direction +1 is
#: "towards high", -1 "towards low".  mouthClose, mouthFunnel, mouthPucker and mouthStretch combine
#: features and are computed in :meth:`Calibration.coefficients`.
SIMPLE: dict[str, tuple[str, int]] = {
    "eyeBlinkLeft": ("eye_open_l", -1), "eyeBlinkRight": ("eye_open_r", -1),
    "eyeWideLeft": ("eye_open_l", +1), "eyeWideRight": ("eye_open_r", +1),
    # Gaze towards the image's right is towards the subject's left: out for the left eye, in for the right.
    "eyeLookOutLeft": ("gaze_x_l", +1), "eyeLookInLeft": ("gaze_x_l", -1),
    "eyeLookInRight": ("gaze_x_r", +1), "eyeLookOutRight": ("gaze_x_r", -1),
    "eyeLookUpLeft": ("gaze_y_l", +1), "eyeLookDownLeft": ("gaze_y_l", -1),
    "eyeLookUpRight": ("gaze_y_r", +1), "eyeLookDownRight": ("gaze_y_r", -1),
    "jawOpen": ("jaw", +1),
    "mouthSmileLeft": ("corner_up_l", +1), "mouthSmileRight": ("corner_up_r", +1),
    # The other side of the same features: corners below their neutral height, lips closer than at rest.
    "mouthFrownLeft": ("corner_up_l", -1), "mouthFrownRight": ("corner_up_r", -1),
    "mouthPressLeft": ("lip_gap", -1), "mouthPressRight": ("lip_gap", -1),
    "browInnerUp": ("brow_inner", +1),
    "browOuterUpLeft": ("brow_outer_l", +1), "browOuterUpRight": ("brow_outer_r", +1),
    "browDownLeft": ("brow_l", -1), "browDownRight": ("brow_r", -1),
}
COMBINED = ("mouthClose", "mouthFunnel", "mouthPucker", "mouthStretchLeft", "mouthStretchRight")
#: The coefficients landmarks support, in canonical order (what a mapping fitted on landmarks reads).
SUPPORTED: tuple[str, ...] = tuple(n for n in arkit.NAMES if n in SIMPLE or n in COMBINED)


@dataclass(frozen=True, eq=False)
class Calibration:
    """Per feature neutral, low and high; the head pose's neutral; per region neutral latents (encoder mode)."""

    neutral: np.ndarray  # (F,)
    low: np.ndarray  # (F,)
    high: np.ndarray  # (F,)
    head_neutral: tuple[float, float, float] = (0.0, 0.0, 0.0)
    latent_neutral: Mapping[str, tuple[float, ...]] = field(default_factory=dict)
    samples: int = 0  # 0: the defaults, not a recorded calibration
    seconds: float = 0.0
    created: str = ""

    @classmethod
    def default(cls, neutral: Sequence[float] | None = None) -> Calibration:
        """The default spans about ``neutral`` (default :data:`DEFAULT_NEUTRAL`): an uncalibrated performer."""
        n = np.array([DEFAULT_NEUTRAL[f] for f in FEATURES]) if neutral is None else np.asarray(
            neutral, np.float64).reshape(len(FEATURES))
        down = np.array([DEFAULT_SPAN[f][0] for f in FEATURES])
        up = np.array([DEFAULT_SPAN[f][1] for f in FEATURES])
        return cls(n, n - down, n + up)

    @property
    def recorded(self) -> bool:
        return self.samples > 0

    # -- applying -----------------------------------------------------------------------------------
    def coefficients(self, features: Sequence[float]) -> np.ndarray:
        """(F,) features -> (52,) ARKit coefficients in 0..1 (the unsupported ones 0)."""
        f = np.asarray(features, np.float64).reshape(len(FEATURES))
        n = self.neutral
        up = np.clip((f - n) / np.maximum(self.high - n, 1e-6), 0.0, 1.0)
        down = np.clip((n - f) / np.maximum(n - self.low, 1e-6), 0.0, 1.0)
        c = np.zeros(arkit.COUNT)
        for name, (feat, sign) in SIMPLE.items():
            c[arkit.index(name)] = (up if sign > 0 else down)[F[feat]]
        lips_apart = min(1.0, 2.0 * up[F["lip_gap"]])
        narrow = down[F["mouth_width"]]
        c[arkit.index("mouthClose")] = max(0.0, up[F["jaw"]] - up[F["lip_gap"]])
        c[arkit.index("mouthFunnel")] = narrow * lips_apart
        c[arkit.index("mouthPucker")] = narrow * (1.0 - lips_apart)
        c[arkit.index("mouthStretchLeft")] = up[F["corner_out_l"]] * (1.0 - up[F["corner_up_l"]])
        c[arkit.index("mouthStretchRight")] = up[F["corner_out_r"]] * (1.0 - up[F["corner_up_r"]])
        return c

    def head(self, ypr: Sequence[float]) -> tuple[float, float, float]:
        """The tracked pose relative to the performer's neutral pose (degrees)."""
        return tuple(float(a) - float(b) for a, b in zip(ypr, self.head_neutral, strict=True))  # type: ignore[return-value]

    def latents(self, latents: Mapping[str, Sequence[float]],
                head_neutral: Mapping[str, Sequence[float]]) -> dict[str, np.ndarray]:
        """Encoder mode: each region's latents shifted so the performer's neutral lands on the head's."""
        out = {}
        for region, z in latents.items():
            z = np.asarray(z, np.float64)
            mine = self.latent_neutral.get(region)
            theirs = head_neutral.get(region)
            if mine is not None and theirs is not None and len(mine) == len(z) == len(theirs):
                z = z - np.asarray(mine) + np.asarray(theirs)
            out[region] = z
        return out

    # -- the file -----------------------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT, "version": VERSION, "samples": self.samples, "seconds": round(self.seconds, 3),
            "created": self.created,
            "features": {name: [round(float(self.neutral[i]), 6), round(float(self.low[i]), 6),
                                round(float(self.high[i]), 6)] for i, name in enumerate(FEATURES)},
            "head_neutral": [round(float(v), 4) for v in self.head_neutral],
            "latent_neutral": {k: [round(float(v), 6) for v in z] for k, z in self.latent_neutral.items()},
        }


def calibrate(features: np.ndarray, head_ypr: np.ndarray | None = None,
              latents: Mapping[str, np.ndarray] | None = None, default: Calibration | None = None,
              seconds: float = 0.0, neutral_frames: int | None = None) -> Calibration:
    """A calibration from a range-of-motion window: ``features`` (N, F) of the frames with a face, in time
    order, their head poses (N, 3) and, in encoder mode, their latents {region: (N, D)}.

    The first :data:`NEUTRAL_FRACTION` of the frames (at least 1) is the neutral hold; the 1st and 99th
    percentiles over all frames are the range, except where an axis moved less than
    :data:`MIN_SPAN_FRACTION` of ``default``'s span (that side keeps the default span).  ``neutral_frames``
    overrides how many of the first frames are the neutral hold (a dataset: its first few frames)."""
    x = np.asarray(features, np.float64)
    if x.ndim != 2 or x.shape[1] != len(FEATURES) or len(x) < 3:
        raise ValueError(f"calibration needs at least 3 frames with a face, got {len(x) if x.ndim else 0}")
    if not np.isfinite(x).all():
        raise ValueError("calibration features hold NaN or infinity")
    k = max(1, int(round(NEUTRAL_FRACTION * len(x))) if neutral_frames is None else min(neutral_frames, len(x)))
    neutral = np.median(x[:k], axis=0)
    base = default or Calibration.default(neutral)
    d_down, d_up = base.neutral - base.low, base.high - base.neutral
    lo, hi = np.percentile(x, 1, axis=0), np.percentile(x, 99, axis=0)
    down = np.where(neutral - lo >= MIN_SPAN_FRACTION * d_down, neutral - lo, d_down)
    up = np.where(hi - neutral >= MIN_SPAN_FRACTION * d_up, hi - neutral, d_up)
    head = (0.0, 0.0, 0.0)
    if head_ypr is not None and len(head_ypr):
        head = tuple(float(v) for v in np.median(np.asarray(head_ypr, np.float64)[:k], axis=0))
    lat = {r: tuple(float(v) for v in np.median(np.asarray(z, np.float64)[:k], axis=0))
           for r, z in (latents or {}).items() if len(z)}
    return Calibration(neutral, neutral - down, neutral + up, head, lat, samples=len(x), seconds=float(seconds),
                       created=time.strftime("%Y-%m-%dT%H:%M:%S%z"))


def save_calibration(cal: Calibration, path: str | Path) -> Path:
    """Write ``cal`` to ``path`` atomically (its folder is created)."""
    return write_json_atomic(path, cal.to_json())


def load_calibration(path: str | Path) -> Calibration:
    """Read a calibration file; FacerigError naming the file and the field at fault."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise FacerigError(f"{path}: cannot read the calibration ({exc.strerror or exc})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FacerigError(f"{path}: not a JSON calibration file ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise FacerigError(f"{path}: format: expected {FORMAT!r}")
    if data.get("version") != VERSION:
        raise FacerigError(f"{path}: version: expected {VERSION}, got {data.get('version')!r}")
    feats = data.get("features")
    if not isinstance(feats, dict):
        raise FacerigError(f"{path}: features: expected a table of [neutral, low, high] per feature")
    table = np.zeros((len(FEATURES), 3))
    for i, name in enumerate(FEATURES):
        v = feats.get(name)
        if not (isinstance(v, list) and len(v) == 3 and all(_finite(x) for x in v)):
            raise FacerigError(f"{path}: features.{name}: expected [neutral, low, high] (finite numbers)")
        if not v[1] <= v[0] <= v[2]:
            raise FacerigError(f"{path}: features.{name}: expected low <= neutral <= high, got {v}")
        table[i] = v
    unknown = sorted(set(feats) - set(FEATURES))
    if unknown:
        raise FacerigError(f"{path}: features: unknown feature {unknown[0]!r}")
    head = data.get("head_neutral", [0.0, 0.0, 0.0])
    if not (isinstance(head, list) and len(head) == 3 and all(_finite(x) for x in head)):
        raise FacerigError(f"{path}: head_neutral: expected [yaw, pitch, roll] in degrees")
    lat = data.get("latent_neutral", {})
    if not isinstance(lat, dict) or not all(isinstance(z, list) and all(_finite(x) for x in z) for z in lat.values()):
        raise FacerigError(f"{path}: latent_neutral: expected {{region: [finite numbers]}}")
    samples = data.get("samples", 0)
    if not isinstance(samples, int) or samples < 0:
        raise FacerigError(f"{path}: samples: expected a count")
    return Calibration(table[:, 0].copy(), table[:, 1].copy(), table[:, 2].copy(),
                       tuple(float(x) for x in head), {k: tuple(float(x) for x in z) for k, z in lat.items()},
                       samples=samples, seconds=float(data.get("seconds", 0.0) or 0.0),
                       created=str(data.get("created", "")))


def _finite(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


class CalibrationHub:
    """``/facerig/calibrate`` from any controller reaches the capture source through this hub.

    Why a hub: controllers never reach each other; the server hands every controller the same hub, the
    capture controller attaches a callback and the OSC controller calls :meth:`request`.  Every call is
    quick and thread-safe (the callback only queues the request)."""

    def __init__(self) -> None:
        import threading

        self._lock = threading.Lock()
        self._listener: Any = None

    def attach(self, callback: Any) -> None:
        """``callback(seconds)`` starts a calibration window (seconds None: the source's default)."""
        with self._lock:
            self._listener = callback

    def detach(self) -> None:
        with self._lock:
            self._listener = None

    def request(self, seconds: float | None = None) -> bool:
        """Ask the capture source to calibrate; False when there is none."""
        with self._lock:
            listener = self._listener
        if listener is None:
            return False
        listener(seconds)
        return True
