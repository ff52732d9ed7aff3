"""MIDI message formats facerig reads: MIDI Show Control, MIDI Time Code, 14-bit and relative CCs.

Pure functions over the bytes a MIDI port delivers (for SysEx, the data between ``F0`` and ``F7``, as
mido's ``Message("sysex").data`` holds it), so they are tested without a MIDI device and shared by the
MIDI controller, ``facerig midi learn`` and the tests' senders.  Malformed input raises
:class:`MidiFormatError` naming what is wrong; callers count it and go on.

MIDI Show Control (MSC 1.0): ``F0 7F <device> 02 <format> <command> <data> F7``.  ``device`` 0x00-0x6F
is one device, 0x70-0x7E a group, 0x7F all-call.  The data of GO, STOP, RESUME and LOAD is up to three
ASCII fields, cue number, cue list and cue path, separated by 0x00; each is digits with at most one
dot per field part (``1``, ``12.5``).  Cue numbers compare as decimals: ``1.5`` is ``1.50``.

MIDI Time Code: quarter-frame messages (``F1 0nnn dddd``, eight pieces make one time) and the full-frame
SysEx ``F0 7F <device> 01 01 hr mn sc fr F7`` (``hr`` = ``0rrhhhhh``, rate code rr: 24, 25, 29.97 drop
frame, 30).
"""

from __future__ import annotations

from dataclasses import dataclass
from decimal import Decimal, InvalidOperation

MSC_SUB_ID = 0x02
MTC_SUB_ID = 0x01
UNIVERSAL_REALTIME = 0x7F
ALL_CALL = 0x7F
MAX_SYSEX = 128  # MSC messages are short (the spec's longest is well under this); longer is refused

#: MSC command bytes (MSC 1.0, table 2) -> name.  Those facerig acts on are listed in CUE_COMMANDS.
MSC_COMMANDS: dict[int, str] = {
    0x01: "GO", 0x02: "STOP", 0x03: "RESUME", 0x04: "TIMED_GO", 0x05: "LOAD", 0x06: "SET", 0x07: "FIRE",
    0x08: "ALL_OFF", 0x09: "RESTORE", 0x0A: "RESET", 0x0B: "GO_OFF",
    0x10: "GO/JAM_CLOCK", 0x11: "STANDBY_+", 0x12: "STANDBY_-", 0x13: "SEQUENCE_+", 0x14: "SEQUENCE_-",
    0x15: "START_CLOCK", 0x16: "STOP_CLOCK", 0x17: "ZERO_CLOCK", 0x18: "SET_CLOCK", 0x19: "MTC_CHASE_ON",
    0x1A: "MTC_CHASE_OFF", 0x1B: "OPEN_CUE_LIST", 0x1C: "CLOSE_CUE_LIST", 0x1D: "OPEN_CUE_PATH",
    0x1E: "CLOSE_CUE_PATH",
}
MSC_CODES = {name: code for code, name in MSC_COMMANDS.items()}
#: Commands whose data is (cue number, cue list, cue path).
CUE_COMMANDS = frozenset({"GO", "STOP", "RESUME", "LOAD", "GO_OFF"})
#: MTC rate code -> frames per second (code 2 is 29.97 drop frame, counted as 30 frame numbers).
MTC_RATES = {0: 24.0, 1: 25.0, 2: 29.97, 3: 30.0}


class MidiFormatError(ValueError):
    """A MIDI message that does not follow its format; the text says what is wrong."""


# -- MIDI Show Control ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ShowControl:
    """One decoded MSC message."""

    device_id: int
    command_format: int
    command: str
    cue: str | None = None
    cue_list: str | None = None
    cue_path: str | None = None


def _check_data_bytes(data: bytes, what: str) -> None:
    bad = next((b for b in data if b > 0x7F), None)
    if bad is not None:
        raise MidiFormatError(f"{what}: byte 0x{bad:02X} is not a MIDI data byte (0x00-0x7F)")


def _cue_field(raw: bytes, what: str) -> str:
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        raise MidiFormatError(f"MSC {what}: not ASCII") from None
    if not text or any(c not in "0123456789." for c in text) or text.startswith(".") or text.endswith(".") \
            or ".." in text:
        raise MidiFormatError(f"MSC {what} {text!r}: expected digits with dots between them")
    return text


def parse_msc(data: bytes | bytearray | list[int] | tuple[int, ...]) -> ShowControl:
    """Decode the SysEx data (between F0 and F7) of an MSC message."""
    data = bytes(data)
    if len(data) > MAX_SYSEX:
        raise MidiFormatError(f"MSC: {len(data)} bytes, more than the {MAX_SYSEX} an MSC message can need")
    if len(data) < 5:
        raise MidiFormatError(f"MSC: {len(data)} bytes, too short (7F device 02 format command)")
    _check_data_bytes(data, "MSC")
    if data[0] != UNIVERSAL_REALTIME or data[2] != MSC_SUB_ID:
        raise MidiFormatError("MSC: not a MIDI Show Control message (expected 7F <device> 02 ...)")
    device, fmt, code = data[1], data[3], data[4]
    command = MSC_COMMANDS.get(code)
    if command is None:
        raise MidiFormatError(f"MSC: unknown command 0x{code:02X}")
    fields: list[str | None] = [None, None, None]
    if command in CUE_COMMANDS and len(data) > 5:
        parts = data[5:].split(b"\x00")
        if parts and parts[-1] == b"":
            parts.pop()  # a trailing 00 terminator is allowed
        if len(parts) > 3:
            raise MidiFormatError(f"MSC {command}: {len(parts)} cue fields, at most 3 (number, list, path)")
        for i, (raw, what) in enumerate(zip(parts, ("cue number", "cue list", "cue path"), strict=False)):
            fields[i] = _cue_field(raw, what)
    return ShowControl(device, fmt, command, *fields)


def encode_msc(command: str, device_id: int = ALL_CALL, command_format: int = 0x7F, cue: str | None = None,
               cue_list: str | None = None, cue_path: str | None = None) -> bytes:
    """The SysEx data of an MSC message (what QLab or a lighting desk sends), for senders and tests."""
    if command not in MSC_CODES:
        raise ValueError(f"unknown MSC command {command!r}")
    if not 0 <= device_id <= 0x7F or not 0 <= command_format <= 0x7F:
        raise ValueError("device_id and command_format must be 0..127")
    out = bytearray([UNIVERSAL_REALTIME, device_id, MSC_SUB_ID, command_format, MSC_CODES[command]])
    fields = [cue, cue_list, cue_path]
    while fields and fields[-1] is None:
        fields.pop()
    for i, f in enumerate(fields):
        if f is None:
            raise ValueError("a cue list or path needs the fields before it")
        if i:
            out.append(0)
        out += _cue_field(f.encode("ascii"), "cue field").encode("ascii")
    return bytes(out)


def msc_addressed_to(device_id: int, mine: int, groups: frozenset[int] | set[int] = frozenset()) -> bool:
    """Whether an MSC message for ``device_id`` is for a receiver with id ``mine`` and group ids ``groups``."""
    return device_id == ALL_CALL or device_id == mine or device_id in groups


def cue_key(number: str) -> Decimal:
    """A cue number as a decimal, so ``1.5`` and ``1.50`` are the same cue and ``2`` sorts before ``10``."""
    try:
        value = Decimal(number)
    except (InvalidOperation, TypeError):
        raise MidiFormatError(f"cue number {number!r}: not a decimal number") from None
    if not value.is_finite() or value < 0:
        raise MidiFormatError(f"cue number {number!r}: must be a non-negative decimal")
    return value.normalize()


# -- MIDI Time Code ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Timecode:
    hours: int
    minutes: int
    seconds: int
    frames: int
    fps: float

    @property
    def total_seconds(self) -> float:
        """Seconds from 00:00:00:00 (frame numbers at the nominal rate; drop frame counted as 30)."""
        nominal = 30.0 if self.fps == 29.97 else self.fps
        return self.hours * 3600 + self.minutes * 60 + self.seconds + self.frames / nominal


def _timecode(hr: int, mn: int, sc: int, fr: int) -> Timecode:
    rate = MTC_RATES[(hr >> 5) & 0x03]
    tc = Timecode(hr & 0x1F, mn, sc, fr, rate)
    nominal = 30 if rate == 29.97 else int(rate)
    if tc.hours > 23 or tc.minutes > 59 or tc.seconds > 59 or tc.frames >= nominal:
        raise MidiFormatError(f"MTC: {tc.hours:02d}:{tc.minutes:02d}:{tc.seconds:02d}:{tc.frames:02d} is not "
                              f"a time at {rate:g} fps")
    return tc


def parse_mtc_full_frame(data: bytes | bytearray | list[int] | tuple[int, ...]) -> Timecode:
    """Decode the SysEx data of an MTC full-frame message: ``7F <device> 01 01 hr mn sc fr``."""
    data = bytes(data)
    if len(data) != 8 or data[0] != UNIVERSAL_REALTIME or data[2] != MTC_SUB_ID or data[3] != 0x01:
        raise MidiFormatError("MTC full frame: expected 7F <device> 01 01 hr mn sc fr")
    _check_data_bytes(data, "MTC full frame")
    return _timecode(*data[4:8])


def is_mtc_full_frame(data: bytes | bytearray | list[int] | tuple[int, ...]) -> bool:
    return len(data) >= 4 and data[0] == UNIVERSAL_REALTIME and data[2] == MTC_SUB_ID and data[3] == 0x01


class QuarterFrameClock:
    """Assembles MTC quarter-frame messages into times.

    Eight pieces (0-7) carry one time; a receiver has it once piece 7 arrives after 0-6 in order, and by
    then the sender is two frames further (the spec's own latency), which :meth:`feed` adds.  A piece
    out of order starts the assembly again (the sender jumped or reversed).
    """

    def __init__(self) -> None:
        self._nibbles = [0] * 8
        self._next = 0

    def feed(self, data_byte: int) -> Timecode | None:
        """One quarter-frame data byte (``0nnndddd``); returns the time when a full set is in."""
        if not 0 <= data_byte <= 0x7F:
            raise MidiFormatError(f"MTC quarter frame: 0x{data_byte:02X} is not a data byte")
        piece, value = data_byte >> 4, data_byte & 0x0F
        if piece != self._next:
            self._next = 0
            if piece != 0:
                return None
        self._nibbles[piece] = value
        self._next = piece + 1
        if piece != 7:
            return None
        self._next = 0
        n = self._nibbles
        fr, sc, mn = n[0] | (n[1] & 0x1) << 4, n[2] | (n[3] & 0x3) << 4, n[4] | (n[5] & 0x3) << 4
        hr = n[6] | (n[7] & 0x7) << 4
        tc = _timecode(hr, mn, sc, fr)
        return _advance(tc, 2)


def _advance(tc: Timecode, frames: int) -> Timecode:
    nominal = 30 if tc.fps == 29.97 else int(tc.fps)
    total = ((tc.hours * 60 + tc.minutes) * 60 + tc.seconds) * nominal + tc.frames + frames
    total %= 24 * 3600 * nominal
    fr, rest = total % nominal, total // nominal
    return Timecode(rest // 3600, rest // 60 % 60, rest % 60, fr, tc.fps)


def quarter_frames(tc: Timecode) -> list[int]:
    """The eight quarter-frame data bytes that send ``tc`` (for senders and tests)."""
    code = next(k for k, v in MTC_RATES.items() if v == tc.fps)
    hr = tc.hours | code << 5
    nibbles = [tc.frames & 0xF, tc.frames >> 4, tc.seconds & 0xF, tc.seconds >> 4, tc.minutes & 0xF,
               tc.minutes >> 4, hr & 0xF, hr >> 4]
    return [i << 4 | v for i, v in enumerate(nibbles)]


# -- controller values -------------------------------------------------------------------------------------
#: Relative-encoder styles controllers send: the 7-bit value -> a signed step.
RELATIVE_STYLES = ("twos_complement", "offset", "sign_magnitude")


def relative_step(value: int, style: str) -> int:
    """The signed step of a relative encoder's CC value.

    ``twos_complement``: 1..63 up, 127..65 down by 1..63 (64 is -64); ``offset`` (binary offset): 64 is
    no move, 65.. up, ..63 down; ``sign_magnitude``: bit 6 is the sign (1 = down), the low 6 bits the size.
    """
    if not 0 <= value <= 127:
        raise MidiFormatError(f"CC value {value}: outside 0..127")
    if style == "twos_complement":
        return value if value < 64 else value - 128
    if style == "offset":
        return value - 64
    if style == "sign_magnitude":
        return -(value & 0x3F) if value & 0x40 else value & 0x3F
    raise ValueError(f"unknown relative style {style!r} (one of {', '.join(RELATIVE_STYLES)})")


class Pair14:
    """Pairs 14-bit CCs: MSB on controller n (0-31), LSB on n + 32.

    A controller sends the MSB then the LSB; the value is usable after either.  A new MSB resets the
    LSB, as the MIDI spec asks, so a controller that only sends MSBs still moves in 7-bit steps.
    """

    def __init__(self) -> None:
        self._msb: dict[tuple[int, int], int] = {}
        self._lsb: dict[tuple[int, int], int] = {}

    def feed(self, channel: int, control: int, value: int) -> tuple[int, float] | None:
        """A CC; returns (MSB controller number, value in 0..1) when it belongs to a 14-bit pair."""
        if control < 32:
            self._msb[(channel, control)] = value
            self._lsb[(channel, control)] = 0
            key = control
        elif control < 64:
            key = control - 32
            if (channel, key) not in self._msb:
                return None  # an LSB before any MSB says nothing yet
            self._lsb[(channel, key)] = value
        else:
            return None
        raw = self._msb[(channel, key)] << 7 | self._lsb[(channel, key)]
        return key, raw / 16383.0


def pitch_bend_unit(pitch: int) -> float:
    """mido's pitch (-8192..8191) -> -1..1, centre exactly 0."""
    if not -8192 <= pitch <= 8191:
        raise MidiFormatError(f"pitch bend {pitch}: outside -8192..8191")
    return pitch / 8192.0 if pitch < 0 else pitch / 8191.0
