"""ARKit's 52 blendshape coefficients (SPEC §5c): the canonical order, the three spellings, VRM0 presets.

One table holds the names in Apple's order (= Unreal's ``EARFaceBlendShape`` = what Live Link Face sends).
Every other form is derived from it by one rule, so the spellings cannot drift apart:

- ``lowerCamel`` (``eyeBlinkLeft``): Apple's constants, MediaPipe, Unity and three.js morph targets;
  what facerig sends unless configured.
- ``UpperCamel`` (``EyeBlinkLeft``): Unreal, Unity Live Capture, VRM "Perfect Sync" clips.
- ``raw`` (``eyeBlink_L``): ARKit's own strings, as iFacialMocap sends them: a trailing ``Left``/``Right``
  becomes ``_L``/``_R``, except ``jawLeft``/``jawRight``/``mouthLeft``/``mouthRight`` (whole-part moves,
  spelled as in lowerCamel by ARKit too).

:func:`index` accepts all three, exactly first and then ignoring case (the VMC spec's names are
case-sensitive; tolerant receivers ignore case).  VRM0 expression presets (``Blink``, ``A``, ``Joy``...)
are not ARKit names; :data:`VRM_PRESETS` says which coefficients each one stands for.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

__all__ = [
    "COUNT",
    "HEAD_AND_EYES",
    "NAMES",
    "SPELLINGS",
    "VRM_PRESETS",
    "index",
    "names",
    "preset",
    "preset_coefficients",
    "spell",
]

#: The 52 coefficients in the canonical order (SPEC §5c).
NAMES: tuple[str, ...] = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft",
    "eyeLookUpLeft", "eyeSquintLeft", "eyeWideLeft", "eyeBlinkRight",
    "eyeLookDownRight", "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight",
    "eyeSquintRight", "eyeWideRight", "jawForward", "jawLeft",
    "jawRight", "jawOpen", "mouthClose", "mouthFunnel",
    "mouthPucker", "mouthLeft", "mouthRight", "mouthSmileLeft",
    "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight", "mouthDimpleLeft",
    "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight", "mouthRollLower",
    "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper", "mouthPressLeft",
    "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
    "mouthUpperUpRight", "browDownLeft", "browDownRight", "browInnerUp",
    "browOuterUpLeft", "browOuterUpRight", "cheekPuff", "cheekSquintLeft",
    "cheekSquintRight", "noseSneerLeft", "noseSneerRight", "tongueOut",
)
COUNT = len(NAMES)
#: What Live Link Face sends after the 52 coefficients (9 more floats: 61 in all).
HEAD_AND_EYES: tuple[str, ...] = (
    "HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll",
    "RightEyeYaw", "RightEyePitch", "RightEyeRoll",
)
SPELLINGS = ("lowerCamel", "UpperCamel", "raw")
# Whole-part moves whose ARKit string keeps Left/Right (ARBlendShapeLocationJawLeft is "jawLeft").
_WHOLE_PART = frozenset({"jawLeft", "jawRight", "mouthLeft", "mouthRight"})


def _raw(name: str) -> str:
    if name in _WHOLE_PART:
        return name
    for side, suffix in (("Left", "_L"), ("Right", "_R")):
        if name.endswith(side):
            return name[: -len(side)] + suffix
    return name


_FORMS: dict[str, tuple[str, ...]] = {
    "lowerCamel": NAMES,
    "UpperCamel": tuple(n[0].upper() + n[1:] for n in NAMES),
    "raw": tuple(_raw(n) for n in NAMES),
}
_EXACT: dict[str, int] = {name: i for form in _FORMS.values() for i, name in enumerate(form)}
_FOLDED: dict[str, int] = {name.lower(): i for name, i in _EXACT.items()}
assert len(set(_FOLDED.values())) == COUNT and len(_FOLDED) == len({n.lower() for n in _EXACT})


def spell(i: int, spelling: str = "lowerCamel") -> str:
    """Coefficient ``i`` in one of :data:`SPELLINGS`."""
    try:
        return _FORMS[spelling][i]
    except KeyError:
        raise ValueError(f"unknown ARKit spelling {spelling!r} (one of {', '.join(SPELLINGS)})") from None


def names(spelling: str = "lowerCamel") -> tuple[str, ...]:
    """All 52 names in canonical order, in one spelling."""
    return tuple(spell(i, spelling) for i in range(COUNT))


def index(name: str) -> int | None:
    """Canonical index of an ARKit name in any of the three spellings (case ignored), else None."""
    i = _EXACT.get(name)
    if i is None:
        i = _FOLDED.get(name.lower())
    return i


# -- VRM0 presets ----------------------------------------------------------------------------------------
def _both(stem: str, value: float) -> dict[str, float]:
    return {f"{stem}Left": value, f"{stem}Right": value}


#: VRM0 blend-shape presets (and their VRM1 names) -> the ARKit coefficients each stands for, at value 1.
#: Vowels after the usual visemes: A open jaw, I spread lips, U rounded and pushed forward, E half open
#: and spread, O rounded and open.  Emotions: Joy a smile with cheeks and eyes squinting, Fun a smile
#: alone, Angry brows down and a frown, Sorrow inner brows up and a frown.  VRM's Blink_L is the avatar's
#: own left eye, as ARKit's eyeBlinkLeft is.  LookLeft: the avatar looks to its own left.
VRM_PRESETS: dict[str, dict[str, float]] = {
    "blink": _both("eyeBlink", 1.0),
    "blink_l": {"eyeBlinkLeft": 1.0},
    "blink_r": {"eyeBlinkRight": 1.0},
    "a": {"jawOpen": 0.8},
    "i": {"jawOpen": 0.15, **_both("mouthStretch", 0.6)},
    "u": {"jawOpen": 0.1, "mouthPucker": 0.8, "mouthFunnel": 0.3},
    "e": {"jawOpen": 0.35, **_both("mouthStretch", 0.4)},
    "o": {"jawOpen": 0.45, "mouthFunnel": 0.8},
    "joy": {**_both("mouthSmile", 1.0), **_both("cheekSquint", 0.6), **_both("eyeSquint", 0.4)},
    "fun": _both("mouthSmile", 0.8),
    "angry": {**_both("browDown", 1.0), **_both("mouthFrown", 0.5), **_both("noseSneer", 0.4)},
    "sorrow": {"browInnerUp": 1.0, **_both("mouthFrown", 0.7)},
    "lookup": _both("eyeLookUp", 1.0),
    "lookdown": _both("eyeLookDown", 1.0),
    "lookleft": {"eyeLookOutLeft": 1.0, "eyeLookInRight": 1.0},
    "lookright": {"eyeLookInLeft": 1.0, "eyeLookOutRight": 1.0},
    "neutral": {},
}
_VRM1 = {"blinkleft": "blink_l", "blinkright": "blink_r", "aa": "a", "ih": "i", "ou": "u", "ee": "e",
         "oh": "o", "happy": "joy", "relaxed": "fun", "sad": "sorrow"}
_PRESET_VECTORS: dict[str, np.ndarray] = {}
for _name, _shape in VRM_PRESETS.items():
    _v = np.zeros(COUNT)
    for _n, _x in _shape.items():
        _v[NAMES.index(_n)] = _x
    _PRESET_VECTORS[_name] = _v
_PRESET_VECTORS["surprised"] = np.zeros(COUNT)
_PRESET_VECTORS["surprised"][[NAMES.index("browInnerUp"), NAMES.index("eyeWideLeft"),
                              NAMES.index("eyeWideRight"), NAMES.index("jawOpen")]] = (1.0, 0.8, 0.8, 0.4)


def preset(name: str) -> str | None:
    """The preset key of a VRM0 or VRM1 expression name (case ignored), else None."""
    key = name.lower()
    if key in _PRESET_VECTORS:
        return key
    return _VRM1.get(key)


def preset_coefficients(weights: Mapping[str, float]) -> np.ndarray:
    """Preset weights (keys from :func:`preset`) -> 52 coefficients: the presets' shapes summed, clipped to 0..1."""
    out = np.zeros(COUNT)
    for key, w in weights.items():
        out += w * _PRESET_VECTORS[key]
    return np.clip(out, 0.0, 1.0)
