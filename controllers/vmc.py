"""VMC in (SPEC §4, §5c): a VMC marionette (receiver) on UDP, 127.0.0.1:39539 by default.

What a VMC performer (VSeeFace, VMagicMirror, Virtual Motion Capture, iFacialMocap's VMC mode, Warudo)
sends each frame: bone and root poses, ``/VMC/Ext/Blend/Val s f`` for every blendshape, then
``/VMC/Ext/Blend/Apply``, ``/VMC/Ext/OK i`` and ``/VMC/Ext/T f``, bundled or as separate datagrams.

- Blend values accumulate until Apply, across datagrams (half a frame waits for its Apply); at Apply
  they are merged into the face's current values (a sender may send only the shapes that changed) and
  mapped to latents through the head's ARKit mapping.  Names: the 52 ARKit coefficients in any of the
  three spellings (case ignored), and VRM0/VRM1 presets (Blink, Blink_L, A, I, U, E, O, Joy, Angry,
  Sorrow, Fun, ...: :data:`facerig.wire.arkit.VRM_PRESETS`).  Once a sender has sent ARKit names its
  presets are ignored (a Perfect Sync sender sends both, and the presets are derived from the same
  face); other names (an avatar's own clips) are counted as ``unknown_blendshapes`` and ignored.
- ``/VMC/Ext/Bone/Pos`` of ``Head`` (and ``Neck``, composed with it when sent) is the head pose, taken
  when the datagram that carried it has been read; other bones and ``/VMC/Ext/Root/Pos`` are checked
  and ignored.  ``/VMC/Ext/OK`` and ``/VMC/Ext/T`` are kept for the status.  Addresses VMC defines
  for other things (trackers, cameras, MIDI, settings) are ignored and counted, not bad.
- Strict on types, as the spec asks: a Blend/Val must be ``s f`` (an int is not a float), a bone ``s``
  and seven floats, OK an int, T a float; extra arguments are ignored.  Wrong types, NaN, infinity and
  malformed datagrams are dropped and counted under their reason (``wrong_type``, ``not_finite``,
  ``wrong_arg_count``, ``malformed``...); values are clamped to 0..1.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np

from facerig import ControllerContext
from facerig.wire import arkit, vmc
from facerig.wire import osc as wire
from facerig.wire import pose as wire_pose
from facerig_controllers.avatar import UDPInput


class _Bad(ValueError):
    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason
        self.detail = detail


def _is_float(v: Any) -> bool:
    return isinstance(v, float)


def _floats(address: str, args: tuple[Any, ...], first: int, n: int) -> tuple[float, ...]:
    if len(args) < first + n:
        raise _Bad("wrong_arg_count", f"{address} takes {first + n} arguments, got {len(args)}")
    values = args[first:first + n]
    if not all(_is_float(v) for v in values):
        raise _Bad("wrong_type", f"{address}: expected {n} floats, got {values!r}")
    if not all(math.isfinite(v) for v in values):
        raise _Bad("not_finite", f"{address}: {values!r}")
    return tuple(values)


def _name(address: str, args: tuple[Any, ...]) -> str:
    if not args:
        raise _Bad("wrong_arg_count", f"{address} takes a name first")
    if not isinstance(args[0], str):
        raise _Bad("wrong_type", f"{address}: the name must be a string, got {args[0]!r}")
    return args[0]


class VMCController(UDPInput):
    """VMC over UDP; see the module docstring for what is read and what is counted."""

    name: ClassVar[str] = "vmc"
    flag: ClassVar[str] = "--vmc"
    default_endpoint: ClassVar[str] = f"127.0.0.1:{vmc.DEFAULT_PORT}"
    source: ClassVar[str] = "vmc"

    def __init__(self, endpoint: str | None, context: ControllerContext,
                 options: Mapping[str, Any] | None = None) -> None:
        super().__init__(endpoint, context, options)
        self._pending: dict[int, float] = {}  # ARKit index -> value, since the last Apply
        self._pending_presets: dict[str, float] = {}
        self._current = np.zeros(arkit.COUNT)  # what the face shows (sticky across frames)
        self._presets: dict[str, float] = {}
        self._arkit_seen = False
        self._head_q: tuple[float, ...] | None = None
        self._neck_q: tuple[float, ...] | None = None
        self.sender_ok: int | None = None
        self.sender_time: float | None = None

    def state_stats(self) -> dict[str, Any]:
        return {"pending": len(self._pending) + len(self._pending_presets),
                "sender_ok": self.sender_ok, "sender_time": self.sender_time,
                "names": "arkit" if self._arkit_seen else ("vrm" if self._presets else None)}

    def handle_packet(self, data: bytes, now: float | None = None) -> None:
        """Decode one datagram and apply what it completes (an Apply, a head bone)."""
        self.count("received")
        try:
            messages = wire.decode_packet(data)
        except wire.OSCDecodeError as e:
            self.count_bad(e.reason, str(e))
            return
        applied = pose_moved = False
        for msg in messages:
            try:
                kind = self._message(msg.address, msg.args)
            except _Bad as e:
                self.count_bad(e.reason, e.detail)
                continue
            applied |= kind == "apply"
            pose_moved |= kind == "pose"
        coefficients = self._apply() if applied else None
        head = self._head_ypr() if pose_moved else None
        self.emit_face(coefficients, head, received=now)

    def _message(self, address: str, args: tuple[Any, ...]) -> str:
        if address == vmc.BLEND_VAL:
            name = _name(address, args)
            (value,) = _floats(address, args, 1, 1)
            value = min(max(value, 0.0), 1.0)
            i = arkit.index(name)
            if i is not None:
                self._pending[i] = value
            else:
                key = arkit.preset(name)
                if key is None:
                    self.count("unknown_blendshapes")
                else:
                    self._pending_presets[key] = value
            return "val"
        if address == vmc.BLEND_APPLY:
            self.count("frames")
            return "apply"
        if address == vmc.BONE_POS:
            bone = _name(address, args)
            q = _floats(address, args, 1, 7)[3:]
            if bone in (vmc.HEAD_BONE, vmc.NECK_BONE) or bone.lower() in ("head", "neck"):
                try:
                    wire_pose.quaternion_to_matrix(q)
                except ValueError as e:
                    raise _Bad("bad_value", f"{address} {bone}: {e}") from None
                if bone.lower() == "head":
                    self._head_q = q
                else:
                    self._neck_q = q
                self.count("head_bones")
                return "pose"
            self.count("bones")
            return "bone"
        if address == vmc.ROOT_POS:
            _name(address, args)
            _floats(address, args, 1, 7)
            self.count("root")
            return "root"
        if address == vmc.OK:
            if not args or not isinstance(args[0], int) or isinstance(args[0], bool):
                raise _Bad("wrong_type", f"{address}: expected an int, got {args!r}")
            self.sender_ok = int(args[0])
            return "ok"
        if address == vmc.TIME:
            (self.sender_time,) = _floats(address, args, 0, 1)
            return "time"
        self.count("ignored")
        return "ignored"

    def _apply(self) -> np.ndarray:
        """Merge what accumulated into the face's current values; the 52 coefficients to show."""
        for i, v in self._pending.items():
            self._current[i] = v
        self._arkit_seen |= bool(self._pending)
        self._presets.update(self._pending_presets)
        self._pending.clear()
        self._pending_presets.clear()
        if self._arkit_seen or not self._presets:
            return self._current.copy()
        return arkit.preset_coefficients(self._presets)

    def _head_ypr(self) -> tuple[float, float, float] | None:
        if self._head_q is None and self._neck_q is None:
            return None
        identity = (0.0, 0.0, 0.0, 1.0)
        m = wire_pose.quaternion_to_matrix(self._neck_q or identity) @ wire_pose.quaternion_to_matrix(
            self._head_q or identity)
        return wire_pose.unity_quaternion_to_ypr(wire_pose.matrix_to_quaternion(m))
