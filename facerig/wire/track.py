"""Parameter tracks (SPEC §1): the file format of ``facerig encode``'s output, of clips and of takes.

Two spellings of one thing, one control object per frame:

- JSON Lines (``.jsonl``, ``.ndjson``, ``.json``): ``{"t": 0.04, "eyes": [x, y], "mouth": [x, y]}``;
  ``t`` (seconds from the start) is optional; keys a reader does not use (``tracked``, a take's
  ``controls``) are kept in :attr:`Track.extra` and otherwise ignored.  A first line whose object has a
  ``"format"`` key is a header (a take's), not a frame.
- CSV (``.csv``): a header ``t,eyes.0,eyes.1,mouth.0,mouth.1`` (``t`` optional; one ``REGION.k`` column
  per latent axis; other columns, such as ``tracked``, kept as extra).

Errors name the file and the line; every region must have the same number of axes on every frame, and
numbers must be finite.  Without ``t``, frames are spaced at the reader's ``fps``.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from facerig.errors import FacerigError

JSONL_SUFFIXES = (".jsonl", ".ndjson", ".json")
CSV_SUFFIXES = (".csv",)
MAX_TRACK_BYTES = 512 * 1024 * 1024  # a day of 4-D latents at 60 fps is ~1 GB of JSON; refuse beyond half


class TrackError(FacerigError):
    """A track file that cannot be read; the message names the file and line."""


def track_format(path: str | Path) -> str:
    """``"jsonl"`` or ``"csv"`` by the file's extension; TrackError for anything else."""
    suffix = Path(path).suffix.lower()
    if suffix in JSONL_SUFFIXES:
        return "jsonl"
    if suffix in CSV_SUFFIXES:
        return "csv"
    raise TrackError(f"{path}: unknown track format {suffix or '(no extension)'!r}; use .jsonl (JSON Lines) "
                     f"or .csv")


@dataclass
class Track:
    """Frames of latents: ``times[i]`` seconds and ``latents[region][i]`` per frame ``i``."""

    times: list[float]
    latents: dict[str, list[list[float]]]
    extra: list[dict[str, Any]] = field(default_factory=list)  # per frame: the keys a reader may not use
    header: dict[str, Any] | None = None

    def __len__(self) -> int:
        return len(self.times)

    @property
    def duration(self) -> float:
        return self.times[-1] - self.times[0] if self.times else 0.0

    def frame(self, i: int) -> dict[str, list[float]]:
        return {name: values[i] for name, values in self.latents.items()}


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TrackError(f"{where}: expected a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise TrackError(f"{where}: not a finite number ({value!r})")
    return x


class _Builder:
    """Collects frames, checking that times rise and every region keeps its number of axes."""

    def __init__(self, path: Path, fps: float) -> None:
        self.path, self.fps = path, fps
        self.times: list[float] = []
        self.latents: dict[str, list[list[float]]] = {}
        self.extra: list[dict[str, Any]] = []
        self.timed: bool | None = None

    def add(self, line: int, t: float | None, regions: dict[str, list[float]], extra: dict[str, Any]) -> None:
        where = f"{self.path}:{line}"
        if not regions:
            raise TrackError(f"{where}: no region latents on this frame")
        if self.timed is None:
            self.timed = t is not None
        elif self.timed != (t is not None):
            raise TrackError(f"{where}: 't' must be on every frame or on none")
        if t is None:
            t = len(self.times) / self.fps
        elif self.times and t < self.times[-1]:
            raise TrackError(f"{where}: t = {t} goes back in time (previous frame {self.times[-1]})")
        if self.latents and set(regions) != set(self.latents):
            raise TrackError(f"{where}: regions {sorted(regions)} differ from the first frame's "
                             f"{sorted(self.latents)}")
        for name, values in regions.items():
            column = self.latents.setdefault(name, [])
            if column and len(values) != len(column[0]):
                raise TrackError(f"{where}: {name!r} has {len(values)} axes, earlier frames {len(column[0])}")
            column.append(values)
        self.times.append(t)
        self.extra.append(extra)

    def track(self, header: dict[str, Any] | None) -> Track:
        if not self.times:
            raise TrackError(f"{self.path}: no frames")
        return Track(self.times, self.latents, self.extra, header)


def _read_text(path: Path) -> str:
    try:
        size = path.stat().st_size
        if size > MAX_TRACK_BYTES:
            raise TrackError(f"{path}: {size} bytes, more than a track may have ({MAX_TRACK_BYTES})")
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise TrackError(f"{path}: no such file") from None
    except UnicodeDecodeError:
        raise TrackError(f"{path}: not UTF-8 text") from None
    except OSError as exc:
        raise TrackError(f"{path}: cannot read ({exc.strerror or exc})") from None


def _read_jsonl(path: Path, text: str, fps: float) -> Track:
    b = _Builder(path, fps)
    header = None
    for line_no, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        where = f"{path}:{line_no}"
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as exc:
            raise TrackError(f"{where}: not JSON ({exc.msg})") from None
        if not isinstance(obj, dict):
            raise TrackError(f"{where}: expected a JSON object per line")
        if "format" in obj and not b.times and header is None:
            header = obj
            continue
        t = None if "t" not in obj else _number(obj["t"], f"{where}: 't'")
        regions, extra = {}, {}
        for key, value in obj.items():
            if key == "t":
                continue
            if isinstance(value, list) and value and all(
                    isinstance(v, int | float) and not isinstance(v, bool) for v in value):
                regions[key] = [_number(v, f"{where}: {key!r}") for v in value]
            else:
                extra[key] = value
        b.add(line_no, t, regions, extra)
    return b.track(header)


def _read_csv(path: Path, text: str, fps: float) -> Track:
    rows = csv.reader(io.StringIO(text))
    try:
        header = next(rows)
    except StopIteration:
        raise TrackError(f"{path}: empty") from None
    columns: dict[str, list[tuple[int, int]]] = {}
    extra_cols: list[tuple[int, str]] = []
    t_col = None
    for i, name in enumerate(h.strip() for h in header):
        region, dot, axis = name.rpartition(".")
        if name == "t":
            t_col = i
        elif dot and region and axis.isdigit():
            columns.setdefault(region, []).append((int(axis), i))
        else:
            extra_cols.append((i, name))
    if not columns:
        raise TrackError(f"{path}:1: no REGION.k columns in the header {header}")
    for region, cols in columns.items():
        if sorted(a for a, _ in cols) != list(range(len(cols))):
            raise TrackError(f"{path}:1: {region!r} columns must be {region}.0 .. {region}.{len(cols) - 1}")
        cols.sort()
    b = _Builder(path, fps)
    for line_no, row in enumerate(rows, 2):
        if not row or not any(cell.strip() for cell in row):
            continue
        where = f"{path}:{line_no}"
        if len(row) != len(header):
            raise TrackError(f"{where}: {len(row)} cells, the header has {len(header)}")

        def cell(i: int, name: str, row=row, where=where) -> float:
            try:
                return _number(float(row[i]), f"{where}: {name}")
            except ValueError:
                raise TrackError(f"{where}: {name}: {row[i]!r} is not a number") from None

        t = None if t_col is None else cell(t_col, "t")
        regions = {r: [cell(i, f"{r}.{a}") for a, i in cols] for r, cols in columns.items()}
        b.add(line_no, t, regions, {name: row[i] for i, name in extra_cols})
    return b.track(None)


def read_track(path: str | Path, fps: float = 30.0) -> Track:
    """Read a track in either format (by extension); ``fps`` spaces frames that carry no ``t``."""
    path = Path(path)
    fmt = track_format(path)
    text = _read_text(path)
    return _read_jsonl(path, text, fps) if fmt == "jsonl" else _read_csv(path, text, fps)


def format_track(rows: list[dict[str, Any]], regions: list[str], fmt: str) -> str:
    """Rows ``{"t", REGION: [...], other keys}`` as JSON Lines or CSV text (CSV: other keys after the
    latents, booleans as 1/0)."""
    if fmt == "jsonl":
        return "".join(json.dumps(r, allow_nan=False) + "\n" for r in rows)
    dims = {name: len(rows[0][name]) for name in regions} if rows else {}
    others = [k for k in (rows[0] if rows else {}) if k not in regions and k != "t"]
    header = ["t"] + [f"{name}.{j}" for name in regions for j in range(dims[name])] + others

    def text(v: Any) -> str:
        return str(int(v)) if isinstance(v, bool) else repr(v) if isinstance(v, float) else str(v)

    lines = [",".join(header)]
    for r in rows:
        cells = [repr(r["t"])] + [repr(v) for name in regions for v in r[name]] + [text(r[k]) for k in others]
        lines.append(",".join(cells))
    return "\n".join(lines) + "\n"


def write_track(path: str | Path, rows: list[dict[str, Any]], regions: list[str]) -> None:
    """Write rows atomically, in the format the extension names."""
    path = Path(path)
    data = format_track(rows, regions, track_format(path))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(data)
        os.replace(tmp, path)
    except OSError as exc:
        raise TrackError(f"{path}: cannot write ({exc.strerror or exc})") from None
