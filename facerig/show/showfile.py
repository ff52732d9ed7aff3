"""``show.toml``: the presets, clips and cues of a show folder, read and checked in one place.

A show folder (``facerig serve --show DIR``, SPEC §1 and §5) holds ``show.toml``, the clip files it names,
``takes/`` and a small state file.  This module turns ``show.toml`` into a frozen :class:`ShowFile`
(every error names the file and the key, as the serve config's do) and writes a preset into it without
losing the file's comments or layout (tomlkit), atomically.  It reads no clip files: that is
:mod:`facerig.show.playback`'s job, in the show's background thread.

The format, key by key (README, "A QLab-style cue list"):

- ``[settings]``: ``fps`` (spacing of clip frames that carry no ``t``), ``preset_seconds`` (the
  transition of a recall that names none), ``blend_s`` (crossfade when a clip starts or follows
  another), ``window_s`` (how far the concatenation looks for the best-matching frame pair),
  ``chase_timecode`` (clips run on MIDI Time Code instead of the wall clock).
- ``[presets.NAME]``: ``REGION = [latent values]`` for some or all regions.
- ``[clips.NAME]``: ``file`` (a parameter track in the folder), ``regions`` (default: every region the
  track has), ``speed`` (1), ``loop`` (false), ``next`` (a clip that follows this one when it ends).
- ``[[cues]]``: ``number`` (a decimal: ``1.5`` is ``1.50``), ``name`` (a label), and an action, or
  ``actions = [...]`` for several: ``preset`` (+ ``seconds``), ``clip`` (+ ``loop``, ``speed``) or
  ``clip_stop = true``.
"""

from __future__ import annotations

import math
import os
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from decimal import Decimal
from pathlib import Path, PurePosixPath
from typing import Any

from facerig.config import from_table
from facerig.errors import ConfigError
from facerig.wire.midi import MidiFormatError, cue_key

SHOW_FILE = "show.toml"
STATE_FILE = ".facerig-state.json"
TAKES_DIR = "takes"

#: Words of the OSC address space (SPEC §5): a preset or clip may not be called one of them, so that
#: ``/facerig/preset/save`` can never mean a preset called "save" and names stay unambiguous everywhere.
RESERVED_WORDS = frozenset({
    "facerig", "preset", "save", "clip", "play", "stop", "speed", "record", "start", "cue", "go",
    "resume", "load", "all_off", "reset", "calibrate", "head", "ypr", "smoothing", "source", "latest",
    "ping", "pong", "status", "xy", "x", "y", "z", "none",
})
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
#: Bounds of a playback speed; beyond them a typo (1000 for 1.0) would skip a clip in one frame.
MAX_SPEED = 100.0


class ShowFileError(ConfigError):
    """``show.toml`` cannot be used; the message names the file and the key."""


def check_name(name: object, what: str, regions: Sequence[str] = (), reserved: bool = True) -> str:
    """A preset, clip or take name: letters, digits, ``_`` and ``-`` (no path characters), at most 64,
    and (``reserved``: presets and clips) none of the address space's words or the head's region names."""
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ValueError(f"{what} name {name!r}: use letters, digits, '_' and '-' (at most 64, no path "
                         f"characters)")
    if reserved and (name in RESERVED_WORDS or name in regions):
        raise ValueError(f"{what} name {name!r}: a word of the OSC address space or a region name")
    return name


def check_speed(value: float) -> float:
    if not math.isfinite(value) or abs(value) > MAX_SPEED:
        raise ValueError(f"speed {value!r}: must be a finite number between -{MAX_SPEED:g} and {MAX_SPEED:g}")
    return float(value)


@dataclass(frozen=True)
class ShowSettings:
    """``[settings]`` of show.toml."""

    fps: float = 30.0  # frame spacing of clip files without "t"
    preset_seconds: float = 0.0  # transition of a recall that names no time
    blend_s: float = 0.25  # crossfade (wall seconds) when a clip starts, or follows another clip
    window_s: float = 0.5  # clip seconds searched for the best-matching frame pair when clips concatenate
    chase_timecode: bool = False  # clips advance with MIDI Time Code instead of the wall clock

    def validate(self) -> None:
        if not 0 < self.fps <= 1000:
            raise ValueError("fps: must be in (0, 1000]")
        for name in ("preset_seconds", "blend_s", "window_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: must be >= 0")


@dataclass(frozen=True)
class ClipSpec:
    """``[clips.NAME]``: a parameter track file and how it plays by default."""

    file: str
    regions: tuple[str, ...] = ()  # () = every region of the track that the head has
    speed: float = 1.0
    loop: bool = False
    next: str = ""  # a clip that follows this one when it ends (ignored while it loops)

    def validate(self) -> None:
        p = PurePosixPath(self.file.replace("\\", "/"))
        if not self.file or p.is_absolute() or ".." in p.parts:
            raise ValueError("file: a path inside the show folder (relative, without '..')")
        try:
            check_speed(self.speed)
        except ValueError as e:
            raise ValueError(f"speed: {e}") from None


@dataclass(frozen=True)
class CueAction:
    """One thing a cue does: recall a preset, play a clip, or stop the clips."""

    preset: str = ""
    seconds: float | None = None  # the preset's transition (default: settings.preset_seconds)
    clip: str = ""
    loop: bool | None = None  # None: the clip's own setting
    speed: float | None = None
    clip_stop: bool = False

    @property
    def kind(self) -> str:
        return "preset" if self.preset else "clip" if self.clip else "clip_stop"

    def validate(self) -> None:
        kinds = [k for k in ("preset", "clip", "clip_stop") if getattr(self, k)]
        if len(kinds) != 1:
            raise ValueError("a cue action needs exactly one of preset, clip or clip_stop = true")
        if self.seconds is not None and (not self.preset or self.seconds < 0):
            raise ValueError("seconds: a transition time >= 0, for a preset")
        if (self.loop is not None or self.speed is not None) and not self.clip:
            raise ValueError("loop and speed go with a clip")
        if self.speed is not None:
            try:
                check_speed(self.speed)
            except ValueError as e:
                raise ValueError(f"speed: {e}") from None


@dataclass(frozen=True)
class Cue:
    number: str  # as written, for messages and status
    key: Decimal  # what cue numbers compare by (1.5 == 1.50)
    name: str
    actions: tuple[CueAction, ...]


@dataclass(frozen=True)
class ShowFile:
    """A checked show.toml.  ``cues`` are in cue-number order."""

    settings: ShowSettings = field(default_factory=ShowSettings)
    presets: Mapping[str, Mapping[str, tuple[float, ...]]] = field(default_factory=dict)
    clips: Mapping[str, ClipSpec] = field(default_factory=dict)
    cues: tuple[Cue, ...] = ()
    title: str = ""

    def cue(self, key: Decimal) -> Cue | None:
        for c in self.cues:
            if c.key == key:
                return c
        return None

    def with_preset(self, name: str, values: Mapping[str, tuple[float, ...]]) -> ShowFile:
        return ShowFile(self.settings, {**self.presets, name: dict(values)}, self.clips, self.cues, self.title)


_TOP_KEYS = ("title", "settings", "presets", "clips", "cues")
_ACTION_KEYS = tuple(f.name for f in fields(CueAction))


def _fail(source: str, key: str, msg: str) -> ShowFileError:
    return ShowFileError(f"{source}: {key}: {msg}")


def _table(value: Any, source: str, key: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise _fail(source, key, f"expected a table, got {value!r}")
    return value


def _preset(value: Any, source: str, key: str, dims: Mapping[str, int]) -> dict[str, tuple[float, ...]]:
    out = {}
    for region, values in _table(value, source, key).items():
        where = f"{key}.{region}"
        if region not in dims:
            raise _fail(source, where, f"no region {region!r} in this head (regions: {', '.join(dims)})")
        if not isinstance(values, list) or len(values) != dims[region]:
            raise _fail(source, where, f"expected a list of {dims[region]} numbers, got {values!r}")
        nums = []
        for v in values:
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise _fail(source, where, f"expected finite numbers, got {v!r}")
            nums.append(float(v))
        out[region] = tuple(nums)
    if not out:
        raise _fail(source, key, "a preset sets at least one region")
    return out


def _cue_number(value: Any, source: str, key: str) -> tuple[str, Decimal]:
    if isinstance(value, bool) or not isinstance(value, int | float | str):
        raise _fail(source, key, f"expected a cue number such as 1 or \"1.5\", got {value!r}")
    text = repr(value) if isinstance(value, float) else str(value)
    try:
        return text, cue_key(text)
    except MidiFormatError as e:
        raise _fail(source, key, str(e)) from None


def _cue(value: Any, source: str, key: str) -> Cue:
    table = dict(_table(value, source, key))
    if "number" not in table:
        raise _fail(source, f"{key}.number", "missing")
    number, ckey = _cue_number(table.pop("number"), source, f"{key}.number")
    name = table.pop("name", "")
    if not isinstance(name, str):
        raise _fail(source, f"{key}.name", f"expected a string, got {name!r}")
    try:
        if "actions" in table:
            listed = table.pop("actions")
            if table:
                raise _fail(source, f"{key}.{sorted(table)[0]}", "a cue has either actions = [...] or one "
                                                                 "action's keys, not both")
            if not isinstance(listed, list) or not listed:
                raise _fail(source, f"{key}.actions", "expected a non-empty list of tables")
            actions = tuple(from_table(CueAction, _table(a, source, f"{key}.actions[{i}]"), source,
                                       f"{key}.actions[{i}]") for i, a in enumerate(listed))
        else:
            actions = (from_table(CueAction, table, source, key),)
    except ConfigError as e:
        raise ShowFileError(str(e)) from None
    return Cue(number, ckey, name, actions)


def parse_show(table: Mapping[str, Any], source: str, region_dims: Mapping[str, int]) -> ShowFile:
    """A parsed show.toml -> :class:`ShowFile`, checked against the head's regions and latent sizes."""
    regions = list(region_dims)
    for k in table:
        if k not in _TOP_KEYS:
            raise _fail(source, k, f"unknown key (known here: {', '.join(_TOP_KEYS)})")
    title = table.get("title", "")
    if not isinstance(title, str):
        raise _fail(source, "title", f"expected a string, got {title!r}")
    try:
        settings = from_table(ShowSettings, _table(table.get("settings", {}), source, "settings"), source,
                              "settings")
    except ConfigError as e:
        raise ShowFileError(str(e)) from None
    presets = {}
    for name, value in _table(table.get("presets", {}), source, "presets").items():
        key = f"presets.{name}"
        try:
            check_name(name, "preset", regions)
        except ValueError as e:
            raise _fail(source, key, str(e)) from None
        presets[name] = _preset(value, source, key, region_dims)
    clips = {}
    for name, value in _table(table.get("clips", {}), source, "clips").items():
        key = f"clips.{name}"
        try:
            check_name(name, "clip", regions)
            spec = from_table(ClipSpec, _table(value, source, key), source, key)
        except ValueError as e:
            raise _fail(source, key, str(e)) from None
        except ConfigError as e:
            raise ShowFileError(str(e)) from None
        for r in spec.regions:
            if r not in region_dims:
                raise _fail(source, f"{key}.regions", f"no region {r!r} in this head (regions: "
                                                      f"{', '.join(regions)})")
        clips[name] = spec
    for name, spec in clips.items():
        if spec.next and spec.next not in clips:
            raise _fail(source, f"clips.{name}.next", f"no clip {spec.next!r} in this show")
    raw_cues = table.get("cues", [])
    if not isinstance(raw_cues, list):
        raise _fail(source, "cues", "expected [[cues]] tables (an array of tables)")
    cues: list[Cue] = []
    seen: dict[Decimal, str] = {}
    for i, value in enumerate(raw_cues):
        key = f"cues[{i}]"
        cue = _cue(value, source, key)
        if cue.key in seen:
            raise _fail(source, f"{key}.number", f"cue {cue.number} is already cue {seen[cue.key]} "
                                                 f"(cue numbers compare as decimals)")
        seen[cue.key] = cue.number
        for j, a in enumerate(cue.actions):
            where = key if len(cue.actions) == 1 and "actions" not in value else f"{key}.actions[{j}]"
            if a.preset and a.preset not in presets:
                raise _fail(source, f"{where}.preset", f"no preset {a.preset!r} in this show")
            if a.clip and a.clip not in clips:
                raise _fail(source, f"{where}.clip", f"no clip {a.clip!r} in this show")
        cues.append(cue)
    cues.sort(key=lambda c: c.key)
    return ShowFile(settings, presets, clips, tuple(cues), title)


def parse_show_text(text: str, source: str, region_dims: Mapping[str, int]) -> ShowFile:
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ShowFileError(f"{source}: invalid TOML ({e})") from None
    return parse_show(table, source, region_dims)


def read_show_file(path: Path, region_dims: Mapping[str, int]) -> ShowFile:
    """The show file at ``path``; an empty show where there is none (a new show folder)."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return ShowFile()
    except UnicodeDecodeError:
        raise ShowFileError(f"{path}: not UTF-8 text") from None
    except OSError as e:
        raise ShowFileError(f"{path}: cannot read ({e.strerror or e})") from None
    return parse_show_text(text, str(path), region_dims)


# -- writing ------------------------------------------------------------------------------------------------
NEW_FILE_HEADER = ("facerig show file: presets, clips and cues (README: \"A QLab-style cue list from start "
                   "to finish\")")


def text_with_preset(text: str | None, name: str, values: Mapping[str, Sequence[float]]) -> str:
    """``text`` (a show.toml, or None for a new one) with preset ``name`` set to ``values``.

    tomlkit edits the document in place, so every comment, blank line and key order the operator wrote
    stays; an existing preset keeps its own comments and gets new numbers.  ValueError when ``text`` is
    not TOML or its ``presets`` is not a table.
    """
    import tomlkit
    from tomlkit.exceptions import TOMLKitError

    try:
        doc = tomlkit.parse(text) if text is not None else tomlkit.document()
    except TOMLKitError as e:
        raise ValueError(f"not valid TOML ({e})") from None
    if text is None:
        doc.add(tomlkit.comment(NEW_FILE_HEADER))
        doc.add(tomlkit.nl())
    numbers = {r: [round(float(v), 6) for v in vs] for r, vs in values.items()}
    presets = doc.get("presets")
    if presets is None:
        presets = tomlkit.table(is_super_table=True)
        doc.add("presets", presets)
    elif not isinstance(presets, Mapping):
        raise ValueError("presets: not a table")
    entry = presets.get(name)
    if entry is None:
        entry = tomlkit.table()
        for region, vs in numbers.items():
            entry.add(region, vs)
        entry.add(tomlkit.nl())
        presets.add(name, entry)
    elif isinstance(entry, Mapping):
        for region, vs in numbers.items():
            entry[region] = vs
    else:
        raise ValueError(f"presets.{name}: not a table")
    return tomlkit.dumps(doc)


def atomic_write(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder and a rename, so a reader
    (the show's own reload, an editor) sees the old file or the new one, never half of one."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        try:
            os.chmod(tmp, path.stat().st_mode & 0o7777)
        except FileNotFoundError:
            pass
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise
