"""The head pose: facerig's convention and the conversions to what VMC and Live Link carry.

facerig's pose is yaw, pitch, roll in degrees in the head's own frame (x to the image's right, y up, z
towards the camera, right-handed): yaw + turns the face towards the image's right (the subject's left),
pitch + tilts it up, roll + tilts the top of the head towards the image's right.  The rotation is
``Ry(yaw) @ Rx(-pitch) @ Rz(-roll)`` (roll first, then pitch, then yaw).

VMC (Unity): left-handed, x right, y up, z forward, and an avatar faces +z, so its own right is +x,
which is the image's left for a camera in front of it; bone rotations are quaternions (x, y, z, w) of
the normalised humanoid bones (axes aligned with the world in T-pose).  Mirroring x takes Unity's frame
to facerig's: a Unity quaternion (x, y, z, w) is facerig's (x, -y, -z, w).

Live Link Face: HeadYaw, HeadPitch, HeadRoll in radians with facerig's signs (SPEC §5c is silent; the
app's CSV recordings hold values of a fraction of one, which are radians).  The eye rotations
(LeftEyeYaw/Pitch, RightEyeYaw/Pitch) take the same signs: yaw + turns the eye towards the image's right
(the subject's left), pitch + up.  :func:`eye_look_from_rotations` and :func:`eye_rotations_from_look`
convert them to and from ARKit's eight eyeLook coefficients, a coefficient of 1 being
:data:`EYE_LOOK_FULL_DEG` of rotation (VRCFaceTracking normalises gaze the same way: 0..45 degrees to
0..1; ARKit itself does not say).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from facerig.wire import arkit

__all__ = [
    "EYE_LOOK_FULL_DEG",
    "EYE_LOOK_INDICES",
    "eye_look_from_rotations",
    "eye_rotations_from_look",
    "head_rotation",
    "matrix_to_quaternion",
    "quaternion_to_matrix",
    "rotation_to_ypr",
    "unity_quaternion_to_ypr",
    "ypr_to_unity_quaternion",
]


def head_rotation(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """3x3 rotation of the head in its own frame for a pose in facerig's convention (module docstring)."""
    y, p, r = np.radians([yaw_deg, -pitch_deg, -roll_deg])
    cy, sy, cp, sp, cr, sr = np.cos(y), np.sin(y), np.cos(p), np.sin(p), np.cos(r), np.sin(r)
    ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]])
    rz = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    return ry @ rx @ rz


def rotation_to_ypr(m: np.ndarray) -> tuple[float, float, float]:
    """The inverse of :func:`head_rotation` (pitch within +-90 degrees)."""
    m = np.asarray(m, np.float64)
    b = math.asin(max(-1.0, min(1.0, -m[1, 2])))
    a = math.atan2(m[0, 2], m[2, 2])
    c = math.atan2(m[1, 0], m[1, 1])
    return math.degrees(a), -math.degrees(b), -math.degrees(c)


def quaternion_to_matrix(q: Sequence[float]) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> 3x3 rotation matrix (normalised first; ValueError when zero)."""
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not n > 1e-9 or not math.isfinite(n):
        raise ValueError("a rotation quaternion must have a finite, non-zero length")
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quaternion(m: np.ndarray) -> tuple[float, float, float, float]:
    """3x3 rotation matrix -> unit quaternion (x, y, z, w) with w >= 0."""
    m = np.asarray(m, np.float64)
    t = m[0, 0] + m[1, 1] + m[2, 2]
    if t > 0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = (s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ((m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s)
    return tuple(float(v) for v in (q if q[3] >= 0 else [-x for x in q]))  # type: ignore[return-value]


def unity_quaternion_to_ypr(q: Sequence[float]) -> tuple[float, float, float]:
    """A Unity (VMC) head rotation -> facerig's yaw, pitch, roll in degrees."""
    x, y, z, w = q
    return rotation_to_ypr(quaternion_to_matrix((x, -y, -z, w)))


def ypr_to_unity_quaternion(yaw: float, pitch: float, roll: float) -> tuple[float, float, float, float]:
    """facerig's pose -> the Unity (VMC) rotation quaternion (x, y, z, w)."""
    x, y, z, w = matrix_to_quaternion(head_rotation(yaw, pitch, roll))
    return x, -y, -z, w


#: Degrees of eye rotation that one eyeLook coefficient at 1 stands for (module docstring).
EYE_LOOK_FULL_DEG = 45.0
# Per eye: the coefficient a positive yaw raises, the one a negative yaw raises, then up and down.  Yaw + is
# towards the subject's left: out for the left eye, in for the right.
_EYE_LOOK = tuple(tuple(arkit.NAMES.index(n) for n in eye) for eye in (
    ("eyeLookOutLeft", "eyeLookInLeft", "eyeLookUpLeft", "eyeLookDownLeft"),
    ("eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight", "eyeLookDownRight")))
EYE_LOOK_INDICES: tuple[int, ...] = tuple(i for eye in _EYE_LOOK for i in eye)


def eye_look_from_rotations(left: Sequence[float], right: Sequence[float]) -> dict[int, float]:
    """Each eye's (yaw, pitch) in degrees -> {coefficient index: value in 0..1} for the eight eyeLook
    coefficients (a sender that gives eye rotations but no eyeLook coefficients still moves the gaze)."""
    out: dict[int, float] = {}
    for (pos_yaw, neg_yaw, up, down), (yaw, pitch) in zip(_EYE_LOOK, (left, right), strict=True):
        for i, v in ((pos_yaw, yaw), (neg_yaw, -yaw), (up, pitch), (down, -pitch)):
            out[i] = min(1.0, max(0.0, float(v) / EYE_LOOK_FULL_DEG))
    return out


def eye_rotations_from_look(coefficients: Sequence[float]) -> tuple[tuple[float, float], tuple[float, float]]:
    """(52,) coefficients -> each eye's (yaw, pitch) in degrees: the inverse of
    :func:`eye_look_from_rotations` for coefficients it gave (opposite pairs cancel)."""
    c = np.asarray(coefficients, np.float64).reshape(arkit.COUNT)
    eyes = []
    for eye in _EYE_LOOK:
        pos_yaw, neg_yaw, up, down = c[list(eye)]
        eyes.append((float(pos_yaw - neg_yaw) * EYE_LOOK_FULL_DEG, float(up - down) * EYE_LOOK_FULL_DEG))
    return eyes[0], eyes[1]
