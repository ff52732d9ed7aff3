"""The control wire format (SPEC §5): one JSON object or msgpack map per message.

``{"eyes": [0.5, -1.0], "mouth": [2.0, 0.0], "seq": 17, "t": 1765564800.123, "smoothing": 0.05}``:
a region name maps to the values of its first latent axes (fewer than the latent size set the first
ones), ``seq`` is the sender's sequence number, ``t`` its Unix time, ``smoothing`` the filter's time
constant in seconds.  Decoding is pure: it returns a :class:`ControlMessage` or raises
:class:`ControlDecodeError` whose ``reason`` is the counter name.  A message is valid as a whole or not
at all.  The number checks (:func:`check_number`, :func:`region_axes`) are shared with the OSC router.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import msgpack

__all__ = [
    "MAX_MESSAGE",
    "ControlDecodeError",
    "ControlMessage",
    "check_number",
    "check_smoothing",
    "decode_control",
    "decode_object",
    "encode_control",
    "parse_control",
    "region_axes",
]

#: Largest control message accepted, in bytes: a few regions of a few dozen floats fit many times over.
MAX_MESSAGE = 65536

SEQ_KEY, T_KEY, SMOOTHING_KEY = "seq", "t", "smoothing"
_INT64 = 2**63


class ControlDecodeError(ValueError):
    """A control message is invalid; ``reason`` names the counter it is dropped under."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class ControlMessage:
    """A validated control message, ready to become one ControlEvent."""

    axes: tuple[tuple[str, int, float], ...] = ()
    smoothing: float | None = None
    seq: int | None = None
    t: float | None = None


# -- shared checks -------------------------------------------------------------------------------------
def check_number(value: Any, what: str = "value") -> float:
    """A finite int or float (not a bool) as float; else ``wrong_type`` or ``not_finite``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ControlDecodeError("wrong_type", f"{what} must be a number, got {type(value).__name__}")
    try:
        x = float(value)
    except OverflowError:  # an int too large for a float
        raise ControlDecodeError("not_finite", f"{what} is out of range") from None
    if not math.isfinite(x):
        raise ControlDecodeError("not_finite", f"{what} is {x}")
    return x


def check_smoothing(value: Any) -> float:
    """A smoothing time constant: a finite number >= 0 (``bad_smoothing`` when negative)."""
    x = check_number(value, "smoothing")
    if x < 0:
        raise ControlDecodeError("bad_smoothing", f"smoothing must be >= 0, got {x}")
    return x


def region_axes(region: str, values: Sequence[Any], region_dims: Mapping[str, int],
                first_axis: int = 0) -> tuple[tuple[str, int, float], ...]:
    """``values`` for axes ``first_axis, first_axis + 1, ...`` of ``region`` as event triples."""
    dim = region_dims.get(region)
    if dim is None:
        raise ControlDecodeError("unknown_region", f"no region {region!r}")
    if first_axis + len(values) > dim:
        raise ControlDecodeError(
            "too_many_axes", f"region {region!r} has {dim} latent axes, got up to axis {first_axis + len(values) - 1}")
    return tuple(
        (region, first_axis + i, check_number(v, f"{region}[{first_axis + i}]")) for i, v in enumerate(values)
    )


# -- decoding ------------------------------------------------------------------------------------------
def decode_object(data: bytes, max_size: int = MAX_MESSAGE) -> Mapping[str, Any]:
    """Bytes -> the object: JSON when it starts with '{' (after whitespace), else msgpack."""
    if len(data) > max_size:
        raise ControlDecodeError("oversize", f"{len(data)} bytes exceeds the {max_size}-byte limit")
    if not data:
        raise ControlDecodeError("malformed", "empty message")
    try:
        # '[' too, so a JSON array is reported as "not_object"; no valid msgpack map starts with either.
        if data.lstrip(b" \t\r\n")[:1] in (b"{", b"["):
            obj = json.loads(data)
        else:
            obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as e:  # noqa: BLE001 - json/msgpack raise many types (incl. RecursionError)
        raise ControlDecodeError("malformed", f"not JSON or msgpack: {type(e).__name__}") from None
    if not isinstance(obj, Mapping):
        raise ControlDecodeError("not_object", f"expected an object, got {type(obj).__name__}")
    return obj


def parse_control(obj: Mapping[str, Any], region_dims: Mapping[str, int]) -> ControlMessage:
    """Validate a decoded object against the regions' latent sizes."""
    axes: list[tuple[str, int, float]] = []
    smoothing = seq = t = None
    for key, value in obj.items():
        if not isinstance(key, str):
            raise ControlDecodeError("wrong_type", f"keys must be strings, got {type(key).__name__}")
        if key == SEQ_KEY:
            if isinstance(value, bool) or not isinstance(value, int) or not -_INT64 <= value < _INT64:
                raise ControlDecodeError("bad_seq", f"seq must be a 64-bit integer, got {value!r:.40}")
            seq = value
        elif key == T_KEY:
            try:
                t = check_number(value, "t")
            except ControlDecodeError as e:
                raise ControlDecodeError("bad_t", e.detail) from None
        elif key == SMOOTHING_KEY:
            smoothing = check_smoothing(value)
        else:
            if key not in region_dims:
                raise ControlDecodeError("unknown_region", f"no region {key!r:.60}")
            if not isinstance(value, (list, tuple)):
                raise ControlDecodeError("wrong_type", f"{key} must be a list of numbers")
            axes += region_axes(key, value, region_dims)
    if not axes and smoothing is None:
        raise ControlDecodeError("empty", "no region values and no smoothing")
    return ControlMessage(tuple(axes), smoothing, seq, t)


def decode_control(data: bytes, region_dims: Mapping[str, int], max_size: int = MAX_MESSAGE) -> ControlMessage:
    """Bytes -> a validated :class:`ControlMessage` (the whole of the wire format in one call)."""
    return parse_control(decode_object(data, max_size), region_dims)


def encode_control(obj: Mapping[str, Any], fmt: str = "json") -> bytes:
    """The inverse of :func:`decode_object`, for senders and tests: ``fmt`` is "json" or "msgpack"."""
    if fmt == "json":
        return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
    if fmt == "msgpack":
        return msgpack.packb(obj, use_bin_type=True)
    raise ValueError(f"unknown control format {fmt!r} (json or msgpack)")
