"""The MIDI mapping file (configs/midi.toml, or a show folder's own midi.toml): what each control does.

One place for the schema, its validation (errors name the file and the key), the value curves and their
inverses (the inverse drives motor faders), the file edits ``facerig midi learn`` makes, and the
learner that decides from a stream of messages which control the user moved.  No ports here and no
mido import: the MIDI controller and ``facerig midi`` share this module, and tests drive it with plain
numbers.

Channels are written as users read them on a device, 1..16 (mido counts 0..15), or ``"any"``.
"""

from __future__ import annotations

import math
import os
import re
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from facerig.config import default_config, from_table, read_toml
from facerig.errors import ConfigError
from facerig.wire.midi import RELATIVE_STYLES

MAPPING_NAME = "midi.toml"  # the show folder's own mapping, which replaces the shipped one
ANY = "any"
CURVES = ("linear", "exp", "log")
MODES = ("absolute", "relative")
NOTE_ACTIONS = ("preset", "clip", "clip_stop", "cue_go", "cue_stop", "cue_resume", "cue_load", "all_off", "reset")
#: Actions that need a ``name`` (a preset or clip name, a cue number).
NAMED_ACTIONS = frozenset({"preset", "clip", "cue_load"})
_IDENT = re.compile(r"^[a-z_][a-z0-9_]*$")


def _check_channel(channel: int | str) -> None:
    if channel == ANY:
        return
    if isinstance(channel, str) or not 1 <= channel <= 16:
        raise ValueError(f"channel: expected 1..16 or \"any\", got {channel!r}")


def _check_range(lo: float, hi: float, curve: str, shape: float) -> None:
    if lo == hi:
        raise ValueError("max: must differ from min (min > max turns the control around)")
    if curve not in CURVES:
        raise ValueError(f"curve: must be one of {', '.join(CURVES)}")
    if not shape > 0:
        raise ValueError("shape: must be positive")


def _check_target(region: str, axis: int) -> None:
    if not _IDENT.match(region):
        raise ValueError(f"region: {region!r} is not a region name (lower-case identifier)")
    if axis < 0:
        raise ValueError("axis: must be >= 0")


@dataclass(frozen=True)
class CCMap:
    """A controller (fader, knob, encoder) driving one latent axis."""

    control: int  # CC number 0..127; with bits = 14, 0..31 (the MSB; the LSB comes on control + 32)
    region: str
    axis: int = 0
    channel: int | str = ANY
    min: float = -4.0  # latent value at the bottom of the control's travel
    max: float = 4.0  # ... and at the top (min > max turns it around)
    curve: str = "linear"  # "linear" | "exp" (fine near min) | "log" (fine near max)
    shape: float = 3.0  # how strongly exp/log bend
    bits: int = 7  # 7, or 14 for an MSB/LSB pair
    mode: str = "absolute"  # "absolute" | "relative" (an endless encoder sending steps)
    relative: str = "twos_complement"  # relative style: twos_complement | offset | sign_magnitude
    step: float = 0.05  # relative: latent units per encoder tick
    feedback: bool = False  # send the axis back as this CC when another source moves it (motor faders)

    def validate(self) -> None:
        if self.bits not in (7, 14):
            raise ValueError("bits: must be 7 or 14")
        top = 31 if self.bits == 14 else 127
        if not 0 <= self.control <= top:
            raise ValueError(f"control: must be 0..{top}" + (" (the MSB of a 14-bit pair)" if top == 31 else ""))
        _check_target(self.region, self.axis)
        _check_channel(self.channel)
        _check_range(self.min, self.max, self.curve, self.shape)
        if self.mode not in MODES:
            raise ValueError(f"mode: must be one of {', '.join(MODES)}")
        if self.relative not in RELATIVE_STYLES:
            raise ValueError(f"relative: must be one of {', '.join(RELATIVE_STYLES)}")
        if self.mode == "relative" and self.bits == 14:
            raise ValueError("bits: a relative encoder sends 7-bit steps (use bits = 7)")
        if not (self.step > 0 and math.isfinite(self.step)):
            raise ValueError("step: must be a positive number")


@dataclass(frozen=True)
class BendMap:
    """A pitch-bend wheel (14 bits, centre 0) driving one latent axis; the centre lands midway."""

    region: str
    axis: int = 0
    channel: int | str = ANY
    min: float = -4.0
    max: float = 4.0
    curve: str = "linear"
    shape: float = 3.0
    feedback: bool = False  # motor faders that send pitch bend (Mackie-style surfaces) follow the axis

    def validate(self) -> None:
        _check_target(self.region, self.axis)
        _check_channel(self.channel)
        _check_range(self.min, self.max, self.curve, self.shape)


@dataclass(frozen=True)
class NoteMap:
    """A pad or key (note-on) firing a show action."""

    note: int  # 0..127
    action: str  # one of NOTE_ACTIONS
    name: str = ""  # preset or clip name, or cue number (cue_go/cue_stop/cue_resume without one: current/next)
    channel: int | str = ANY
    seconds: float | None = None  # preset: transition time; unset = the show's default
    velocity: bool = False  # preset, clip: the harder the hit, the quicker the transition (the show scales it)
    loop: bool | None = None  # clip: loop it (true) or play it once (false); unset = as show.toml says
    feedback: bool = False  # light the pad (note-on out) while its preset, clip or cue is the active one

    def validate(self) -> None:
        if not 0 <= self.note <= 127:
            raise ValueError("note: must be 0..127")
        if self.action not in NOTE_ACTIONS:
            raise ValueError(f"action: must be one of {', '.join(NOTE_ACTIONS)}")
        if self.action in NAMED_ACTIONS and not self.name:
            raise ValueError(f"name: action {self.action!r} needs a name")
        _check_channel(self.channel)
        if self.seconds is not None and not (self.seconds >= 0 and math.isfinite(self.seconds)):
            raise ValueError("seconds: must be >= 0")
        if self.velocity and self.action not in ("preset", "clip"):
            raise ValueError("velocity: scales the transition of a preset or clip (action = \"preset\" or \"clip\")")
        if self.seconds is not None and self.action != "preset":
            raise ValueError("seconds: a preset's transition time (action = \"preset\")")
        if self.loop is not None and self.action != "clip":
            raise ValueError("loop: plays a clip looped (action = \"clip\")")
        if self.action.startswith("cue") and self.name:
            from facerig.wire.midi import MidiFormatError, cue_key

            try:
                cue_key(self.name)
            except MidiFormatError as e:
                raise ValueError(f"name: {e}") from None


@dataclass(frozen=True)
class MSCOptions:
    """MIDI Show Control in (SysEx ``F0 7F dev 02 ...``)."""

    enabled: bool = True
    device_id: int = 127  # 127: act on every device id; 0..111: this id, all-call (127) and the groups
    groups: tuple[int, ...] = ()  # group ids 112..126 this receiver belongs to

    def validate(self) -> None:
        if not 0 <= self.device_id <= 127 or 112 <= self.device_id <= 126:
            raise ValueError("device_id: must be 0..111 (one device) or 127 (every device id)")
        for g in self.groups:
            if not 112 <= g <= 126:
                raise ValueError(f"groups: {g} is not a group id (112..126, 0x70..0x7E)")


@dataclass(frozen=True)
class MTCOptions:
    enabled: bool = True  # MIDI Time Code (quarter and full frames) drives the show's timeline clock


@dataclass(frozen=True)
class FeedbackOptions:
    """How feedback goes out (to the serve config's ``[midi] output`` port)."""

    poll_s: float = 0.1  # how often the show's state and the latents are looked at
    interval_s: float = 0.05  # at most one message per fader this often
    hold_s: float = 0.5  # no feedback to a fader for this long after it moved itself (the hand is on it)
    on_velocity: int = 127  # pad light on
    off_velocity: int = 0  # pad light off (sent as note-on with this velocity)

    def validate(self) -> None:
        for name in ("poll_s", "interval_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be positive")
        if self.hold_s < 0:
            raise ValueError("hold_s: must be >= 0")
        for name in ("on_velocity", "off_velocity"):
            if not 0 <= getattr(self, name) <= 127:
                raise ValueError(f"{name}: must be 0..127")


@dataclass(frozen=True)
class MidiMapping:
    msc: MSCOptions = field(default_factory=MSCOptions)
    mtc: MTCOptions = field(default_factory=MTCOptions)
    feedback: FeedbackOptions = field(default_factory=FeedbackOptions)
    cc: tuple[CCMap, ...] = ()
    pitchbend: tuple[BendMap, ...] = ()
    note: tuple[NoteMap, ...] = ()

    def validate(self) -> None:
        lsbs = [(m.control + 32, m.channel, i) for i, m in enumerate(self.cc) if m.bits == 14]
        for lsb, channel, i in lsbs:
            for j, m in enumerate(self.cc):
                if m.control == lsb and _overlap(m.channel, channel):
                    raise ValueError(f"cc: cc[{j}] maps control {lsb}, the LSB of cc[{i}]'s 14-bit pair")


def _overlap(a: int | str, b: int | str) -> bool:
    return a == ANY or b == ANY or a == b


def matches(channel: int | str, midi_channel: int) -> bool:
    """Whether a mapping's channel (1..16 or "any") takes a message on mido's channel 0..15."""
    return channel == ANY or channel == midi_channel + 1


# -- files ---------------------------------------------------------------------------------------------
def shipped_mapping() -> Path:
    return default_config(MAPPING_NAME)


def mapping_path(option: str = "", show_dir: str | os.PathLike[str] | None = None) -> Path:
    """Which mapping applies: an explicit file, else the show folder's midi.toml if it has one, else the
    shipped configs/midi.toml.  The show's file replaces the shipped one whole (no merging: what the
    file says is what the pads do)."""
    if option:
        return Path(option)
    if show_dir:
        own = Path(show_dir) / MAPPING_NAME
        if own.is_file():
            return own
    return shipped_mapping()


def load_mapping(path: str | os.PathLike[str]) -> MidiMapping:
    """Read and validate a mapping file; ConfigError naming the file and key."""
    return from_table(MidiMapping, read_toml(Path(path)), str(path))


def check_regions(mapping: MidiMapping, dims: Mapping[str, int], source: str,
                  strict: bool = True) -> tuple[MidiMapping, list[str]]:
    """Entries whose region or axis the head lacks: ConfigError (``strict``), or left out with a note each.

    The shipped mapping is read leniently (it is written for the demo head's eyes and mouth; another head
    should not fail to start because of it); a user's own file is strict.
    """
    notes: list[str] = []
    kept: dict[str, list[Any]] = {"cc": [], "pitchbend": []}
    for table in kept:
        for i, m in enumerate(getattr(mapping, table)):
            problem = None
            if m.region not in dims:
                problem = (f"{table}[{i}].region", f"this head has no region {m.region!r} "
                                                   f"(it has {', '.join(sorted(dims)) or 'none'})")
            elif m.axis >= dims[m.region]:
                problem = (f"{table}[{i}].axis", f"region {m.region!r} has {dims[m.region]} latent axes (0.."
                                                 f"{dims[m.region] - 1})")
            if problem is None:
                kept[table].append(m)
            elif strict:
                raise ConfigError(f"{source}: {problem[0]}: {problem[1]}")
            else:
                notes.append(f"{source}: {problem[0]}: {problem[1]}; entry left out")
    return replace(mapping, cc=tuple(kept["cc"]), pitchbend=tuple(kept["pitchbend"])), notes


# -- curves ----------------------------------------------------------------------------------------------
def shape_curve(u: float, curve: str, shape: float) -> float:
    """0..1 -> 0..1: ``exp`` spends more of the travel near the bottom, ``log`` near the top."""
    if curve == "exp":
        return math.expm1(shape * u) / math.expm1(shape)
    if curve == "log":
        return math.log1p(math.expm1(shape) * u) / shape
    return u


def unshape_curve(y: float, curve: str, shape: float) -> float:
    """The inverse of :func:`shape_curve` (for feedback: where should the motor fader sit)."""
    if curve == "exp":
        return shape_curve(y, "log", shape)
    if curve == "log":
        return shape_curve(y, "exp", shape)
    return y


def to_latent(m: CCMap | BendMap, u: float) -> float:
    """A control position 0..1 -> the latent value."""
    return m.min + (m.max - m.min) * shape_curve(min(max(u, 0.0), 1.0), m.curve, m.shape)


def from_latent(m: CCMap | BendMap, value: float) -> float:
    """A latent value -> the control position 0..1 that gives it (clipped to the travel)."""
    y = (value - m.min) / (m.max - m.min)
    return unshape_curve(min(max(y, 0.0), 1.0), m.curve, m.shape)


# -- editing (facerig midi learn) -------------------------------------------------------------------------
_HEADER = re.compile(r"^\s*\[\[?\s*([A-Za-z0-9_.\-]+)\s*\]\]?")


def _claims(table: str, entry: Mapping[str, Any]) -> set[tuple[str, int]]:
    """(kind, number) pairs an entry listens to, for finding the entries a new one replaces."""
    if table == "note":
        return {("note", int(entry["note"]))}
    if table == "cc":
        c = int(entry["control"])
        return {("cc", c), ("cc", c + 32)} if entry.get("bits", 7) == 14 else {("cc", c)}
    return {("pitchbend", 0)}


def _conflicts(old_table: str, old: Mapping[str, Any], table: str, new: Mapping[str, Any],
               replace_axis: bool) -> bool:
    if replace_axis and "region" in old and "region" in new \
            and (old["region"], old.get("axis", 0)) == (new["region"], new.get("axis", 0)):
        return True  # the axis is learnt anew: the control that drove it until now lets go
    return _overlap(old.get("channel", ANY), new.get("channel", ANY)) \
        and bool(_claims(old_table, old) & _claims(table, new))


def entry_toml(table: str, entry: Mapping[str, Any]) -> str:
    """One ``[[table]]`` block."""
    from facerig.config import dump_toml

    body = dump_toml(dict(entry)).strip()
    return f"[[{table}]]\n{body}\n"


def _blocks(text: str) -> list[tuple[str, int, int]]:
    """(table name, header line, end line) of every table header; a block ends at its last key line, so
    the comments above the next header (its documentation) are never part of it."""
    lines = text.splitlines(keepends=True)
    heads = [(i, m.group(1)) for i, line in enumerate(lines) if (m := _HEADER.match(line))]
    out: list[tuple[str, int, int]] = []
    for k, (i, name) in enumerate(heads):
        end = heads[k + 1][0] if k + 1 < len(heads) else len(lines)
        while end > i + 1 and (not lines[end - 1].strip() or lines[end - 1].lstrip().startswith("#")):
            end -= 1
        out.append((name, i, end))
    return out


ENTRY_TABLES = ("cc", "pitchbend", "note")


def add_entry(path: str | os.PathLike[str], table: str, entry: Mapping[str, Any],
              template: str | os.PathLike[str] | None = None,
              replace_axis: bool = True) -> list[tuple[str, dict[str, Any]]]:
    """Add a ``[[table]]`` entry to a mapping file, removing the entries it supersedes; returns those.

    Superseded: an entry on the same control (or note, or pitch-bend wheel) and an overlapping channel;
    with ``replace_axis``, also any control that drove the same latent axis.  Everything else in the
    file stays as written, comments included.  A missing file starts as a copy of ``template`` (the
    mapping that applied until now, so learning one control keeps the others).  The result is
    validated before it replaces the file, and replaced atomically: a reader never sees half a file,
    and a bad result leaves the old file as it was.
    """
    path = Path(path)
    if table not in ENTRY_TABLES:
        raise ValueError(f"unknown mapping table {table!r}")
    try:
        if path.exists():
            text = path.read_text(encoding="utf-8")
        elif template is not None:
            text = Path(template).read_text(encoding="utf-8")
        else:
            text = ""
    except UnicodeDecodeError:
        raise ConfigError(f"{path if path.exists() else template}: not UTF-8 text") from None
    parsed = _parse(text, path)
    blocks = _blocks(text)
    for t in ENTRY_TABLES:
        written = sum(1 for name, _, _ in blocks if name == t)
        if isinstance(parsed.get(t), list) and len(parsed[t]) != written:
            raise ConfigError(f"{path}: {t}: written as an inline array; write each entry as a [[{t}]] table "
                              f"so facerig midi learn can edit the file")
    lines = text.splitlines(keepends=True)
    replaced: list[tuple[str, dict[str, Any]]] = []
    drop: list[tuple[int, int]] = []
    ordinal = dict.fromkeys(ENTRY_TABLES, 0)
    for name, start, end in blocks:
        if name not in ordinal:
            continue
        old = parsed[name][ordinal[name]]
        ordinal[name] += 1
        if _conflicts(name, old, table, entry, replace_axis):
            replaced.append((name, old))
            drop.append((start, end))
    for start, end in reversed(drop):
        del lines[start:end]
        while 0 < start < len(lines) and not lines[start].strip() and not lines[start - 1].strip():
            del lines[start]  # no growing runs of blank lines
    new_text = "".join(lines)
    if new_text and not new_text.endswith("\n"):
        new_text += "\n"
    new_text += ("\n" if new_text.strip() else "") + entry_toml(table, entry)
    from_table(MidiMapping, _parse(new_text, path), str(path))  # refuse to write a file that would not load
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        mode = path.stat().st_mode & 0o777
    else:
        umask = os.umask(0)
        os.umask(umask)
        mode = 0o666 & ~umask
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        os.fchmod(fd, mode)  # mkstemp's 0600 would otherwise replace the file's own mode
        with os.fdopen(fd, "w") as fh:
            fh.write(new_text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return replaced


def _parse(text: str, path: Path) -> dict[str, Any]:
    import tomllib

    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML ({e})") from None


# -- learning ------------------------------------------------------------------------------------------
@dataclass
class _Seen:
    values: list[int] = field(default_factory=list)

    @property
    def low(self) -> int:
        return min(self.values)

    @property
    def high(self) -> int:
        return max(self.values)


@dataclass(frozen=True)
class Detected:
    """What the learner concluded: a table and the entry's keys that come from the device."""

    table: str  # "cc" | "pitchbend" | "note"
    keys: dict[str, Any]
    summary: str  # one line for the user


class Learner:
    """Watches messages (as plain numbers) and says which control moved and how it sends.

    14-bit: an MSB controller n (0..31) whose LSB n + 32 arrives on the same channel.  Relative
    encoders: a control that repeats a few values from one style's step codes (1 and 127: two's
    complement; 63 and 65 around 64: offset; 1 and 65: sign and magnitude) instead of sweeping.
    """

    def __init__(self) -> None:
        self.cc: dict[tuple[int, int], _Seen] = {}
        self.bend: dict[int, list[int]] = {}
        self.notes: list[tuple[int, int, int]] = []  # (channel, note, velocity) of note-ons
        self.order: list[tuple[str, int, int]] = []  # first sighting of each control

    def feed_cc(self, channel: int, control: int, value: int) -> None:
        key = (channel, control)
        if key not in self.cc:
            self.cc[key] = _Seen()
            self.order.append(("cc", channel, control))
        self.cc[key].values.append(value)

    def feed_bend(self, channel: int, pitch: int) -> None:
        if channel not in self.bend:
            self.bend[channel] = []
            self.order.append(("pitchbend", channel, 0))
        self.bend[channel].append(pitch)

    def feed_note(self, channel: int, note: int, velocity: int) -> None:
        if velocity > 0:
            self.notes.append((channel, note, velocity))

    def summary(self) -> list[str]:
        """What moved so far, one line per control."""
        out = []
        for kind, ch, num in self.order:
            if kind == "pitchbend":
                v = self.bend[ch]
                out.append(f"pitch bend, channel {ch + 1}: {len(v)} messages, {min(v)}..{max(v)}")
                continue
            seen = self.cc[(ch, num)]
            if 32 <= num < 64 and (ch, num - 32) in self.cc:
                continue  # shown with its MSB
            line = f"cc {num}, channel {ch + 1}: {len(seen.values)} messages, values {seen.low}..{seen.high}"
            if num < 32 and (ch, num + 32) in self.cc:
                line += f" (14-bit with cc {num + 32} as LSB)"
            style = self._relative_style(seen.values)
            if style:
                line += f" (relative encoder, {style})"
            out.append(line)
        out += [f"note {n}, channel {ch + 1}, velocity {v}" for ch, n, v in self.notes]
        return out

    @staticmethod
    def _relative_style(values: list[int]) -> str | None:
        if len(values) < 3:
            return None
        distinct = set(values)
        if len(distinct) > 6:
            return None  # a sweep: an absolute control
        if distinct <= set(range(1, 16)) | set(range(113, 128)):
            return "twos_complement"
        if distinct <= set(range(49, 80)):
            return "offset"
        if distinct <= set(range(1, 16)) | set(range(65, 80)):
            return "sign_magnitude"
        return None

    def control(self, relative: str | None = None) -> Detected | None:
        """The control for a latent axis: the one with the most messages (CC or pitch bend)."""
        best: tuple[int, str, int, int] | None = None
        for kind, ch, num in self.order:
            if kind == "cc" and 32 <= num < 64 and (ch, num - 32) in self.cc:
                continue  # an LSB belongs to its MSB
            n = len(self.bend[ch]) if kind == "pitchbend" else len(self.cc[(ch, num)].values)
            if best is None or n > best[0]:
                best = (n, kind, ch, num)
        if best is None:
            return None
        _, kind, ch, num = best
        if kind == "pitchbend":
            return Detected("pitchbend", {"channel": ch + 1}, f"pitch bend on channel {ch + 1}")
        seen = self.cc[(ch, num)]
        keys: dict[str, Any] = {"control": num, "channel": ch + 1}
        style = relative or self._relative_style(seen.values)
        if style:
            keys |= {"mode": "relative", "relative": style}
            return Detected("cc", keys, f"cc {num} on channel {ch + 1}, a relative encoder ({style})")
        if num < 32 and (ch, num + 32) in self.cc:
            keys["bits"] = 14
            return Detected("cc", keys, f"cc {num} + {num + 32} on channel {ch + 1}, 14-bit")
        return Detected("cc", keys, f"cc {num} on channel {ch + 1}, values {seen.low}..{seen.high}")

    def pad(self) -> Detected | None:
        """The pad for a show action: the first note-on."""
        if not self.notes:
            return None
        ch, note, vel = self.notes[0]
        return Detected("note", {"note": note, "channel": ch + 1},
                        f"note {note} on channel {ch + 1} (velocity {vel})")


# -- learning asked for by another controller (the web page) -----------------------------------------------
@dataclass(frozen=True)
class LearnRequest:
    """Learn the control for latent axis ``axis`` of ``region``; ``id`` tells one request from the next."""

    id: int
    region: str
    axis: int
    deadline: float  # monotonic time after which the MIDI controller gives up


class LearnHub:
    """MIDI learn from the page: the web controller asks, the MIDI controller (which owns the ports) listens.

    Why a hub: controllers never reach each other; the server hands both the same hub.  One request at
    a time (a newer one replaces an older one).  Every call is quick and thread-safe; the MIDI controller
    polls :meth:`pending` from its reader loop, so the asker never waits on MIDI.
    """

    def __init__(self) -> None:
        import threading

        self._lock = threading.Lock()
        self._ids = 0
        self._request: LearnRequest | None = None
        self._listener: str | None = None  # what serves requests ("3 input ports"); None: no MIDI input
        self._state: dict[str, Any] = {"state": "idle"}

    def attach(self, description: str) -> None:
        """The MIDI controller is listening and can serve requests."""
        with self._lock:
            self._listener = description

    def detach(self) -> None:
        with self._lock:
            self._listener = None
            if self._request is not None:
                self._state = {"state": "failed", "target": _axis_name(self._request), "detail": "MIDI input stopped"}
            self._request = None

    def request(self, region: str, axis: int, timeout_s: float = 20.0) -> dict[str, Any]:
        """Start listening for the control of ``region``'s ``axis``; ValueError when no MIDI input serves it."""
        import time

        with self._lock:
            if self._listener is None:
                raise ValueError("no MIDI input is open (facerig serve --midi none, or no MIDI system)")
            self._ids += 1
            self._request = LearnRequest(self._ids, region, int(axis), time.monotonic() + float(timeout_s))
            self._state = {"state": "listening", "target": _axis_name(self._request), "id": self._ids,
                           "detail": "move the control through its travel, then let go"}
            return dict(self._state)

    def cancel(self) -> None:
        with self._lock:
            if self._request is not None:
                self._state = {"state": "cancelled", "target": _axis_name(self._request)}
            self._request = None

    def pending(self) -> LearnRequest | None:
        """The request to serve (the MIDI controller's side)."""
        with self._lock:
            return self._request

    def finish(self, request: LearnRequest, ok: bool, detail: str) -> None:
        """The MIDI controller's result for ``request`` (ignored when a newer request replaced it)."""
        with self._lock:
            if self._request is None or self._request.id != request.id:
                return
            self._request = None
            self._state = {"state": "learnt" if ok else "failed", "target": _axis_name(request), "id": request.id,
                           "detail": detail}

    def state(self) -> dict[str, Any]:
        with self._lock:
            return {**self._state, "available": self._listener is not None, "input": self._listener}


def _axis_name(r: LearnRequest) -> str:
    return f"{r.region}.{r.axis}"
