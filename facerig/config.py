"""Frozen dataclass configs loaded from TOML, with errors that name the file and the key.

Every component declares one frozen dataclass; :func:`from_table` fills it from a TOML table, refusing
unknown keys and wrong types so a typo in a config never passes silently.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

from facerig.errors import ConfigError

T = TypeVar("T")


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _err(source: str, key: str, msg: str) -> ConfigError:
    return ConfigError(f"{source}: {key}: {msg}" if key else f"{source}: {msg}")


def _convert(value: Any, tp: Any, source: str, key: str) -> Any:
    """Check ``value`` against the annotation ``tp``; return it converted (ints to floats, lists to tuples)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        first: ConfigError | None = None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, source, key)
            except ConfigError as exc:
                first = first or exc
        raise first or _err(source, key, f"unexpected value {value!r}")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise _err(source, key, f"expected a table, got {value!r}")
        return _build(tp, value, source, key)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise _err(source, key, f"expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise _err(source, key, f"expected {len(args)} values, got {len(value)}")
            return tuple(_convert(v, a, source, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
        item = args[0] if args else Any
        out = [_convert(v, item, source, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise _err(source, key, f"expected a table, got {value!r}")
        vt = args[1] if len(args) == 2 else Any
        return {str(k): _convert(v, vt, source, f"{key}.{k}") for k, v in value.items()}
    if tp is Any:
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _err(source, key, f"expected a number, got {value!r}")
        if not math.isfinite(float(value)):
            raise _err(source, key, f"expected a finite number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _err(source, key, f"expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise _err(source, key, f"expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise _err(source, key, f"expected a string, got {value!r}")
        return value
    if isinstance(tp, type) and not isinstance(value, tp):
        raise _err(source, key, f"expected {_type_name(tp)}, got {value!r}")
    return value


def _build(cls: type[T], table: dict[str, Any], source: str, key: str) -> T:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        bad = f"{key}.{unknown[0]}" if key else unknown[0]
        raise _err(source, bad, f"unknown key (known here: {', '.join(sorted(fields))})")
    kwargs = {}
    for name, f in fields.items():
        sub = f"{key}.{name}" if key else name
        if name in table:
            kwargs[name] = _convert(table[name], hints[name], source, sub)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise _err(source, sub, "missing")
    obj = cls(**kwargs)
    check = getattr(obj, "validate", None)
    if check is not None:
        try:
            check()
        except ValueError as exc:
            # validate() raises ValueError("field: message") so the key path can be completed here.
            field, _, msg = str(exc).partition(": ")
            if msg and field in fields:
                raise _err(source, f"{key}.{field}" if key else field, msg) from None
            raise _err(source, key, str(exc)) from None
    return obj


def from_table(cls: type[T], table: dict[str, Any], source: str, key: str = "") -> T:
    """Build ``cls`` from a parsed TOML table; errors read ``SOURCE: table.key: what is wrong``."""
    return _build(cls, table, str(source), key)


def default_config(name: str) -> Path:
    """The default config ``name`` (e.g. ``"regions.toml"``) that ships with facerig.

    The repository keeps the defaults in its top-level ``configs/``, where users read them; the package
    reaches them as ``facerig/configs`` (a link to that folder in a checkout, package data in a wheel).
    Looking them up through importlib.resources rather than by walking up from a module's file is what
    makes the same code work in an editable install and in a wheel with no checkout anywhere.
    """
    return Path(str(resources.files("facerig") / "configs" / name))


def read_toml(path: Path) -> dict[str, Any]:
    """Parse a TOML file, turning I/O and syntax errors into one-line :class:`ConfigError`."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML ({exc})") from None
    except UnicodeDecodeError as exc:  # found by the fuzz campaign: TOML is UTF-8, a file may not be
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start}: {exc.reason})") from None


def to_table(obj: Any) -> Any:
    """The inverse of :func:`from_table`: a dataclass as plain TOML-able values (tuples become lists)."""
    if dataclasses.is_dataclass(obj):
        out = {}
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if v is not None:
                out[f.name] = to_table(v)
        return out
    if isinstance(obj, (list, tuple)):
        return [to_table(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_table(v) for k, v in obj.items()}
    return obj


def dump_toml(table: dict[str, Any]) -> str:
    """A small TOML writer for the shapes facerig writes (scalars, arrays, tables, arrays of tables)."""
    lines: list[str] = []

    def scalar(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(scalar(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {scalar(x)}" for k, x in v.items()) + " }"
        raise TypeError(f"cannot write {type(v).__name__} to TOML")

    def emit(tbl: dict[str, Any], prefix: str) -> None:
        plain = {k: v for k, v in tbl.items() if not _is_table(v) and not _is_table_array(v)}
        for k, v in plain.items():
            lines.append(f"{k} = {scalar(v)}")
        for k, v in tbl.items():
            name = f"{prefix}.{k}" if prefix else k
            if _is_table(v):
                lines.append("")
                lines.append(f"[{name}]")
                emit(v, name)
            elif _is_table_array(v):
                for item in v:
                    lines.append("")
                    lines.append(f"[[{name}]]")
                    emit(item, name)

    emit(table, "")
    return "\n".join(lines).strip() + "\n"


def _is_table(v: Any) -> bool:
    return isinstance(v, dict)


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


#: Upper bounds on the tensor files facerig reads whole into memory (safetensors' loader reads every
#: tensor): a folder from elsewhere must not be able to exhaust memory before anything is checked.
MAX_MODEL_BYTES = 2 << 30  # a region model's weights (the paper preset's VAE is about 40 MB)
MAX_MESH_BYTES = 1 << 30  # a head's mesh and deformation basis
MAX_ARRAYS_BYTES = 16 << 30  # a dataset's per-clip region arrays (a long clip at texture 1024)


def check_size(path: Path, limit: int, what: str) -> None:
    """ConfigError when ``path`` is larger than ``limit`` bytes (``what`` names the kind of file).  A missing
    file is left to the caller (FileNotFoundError), which says it in its own words."""
    size = Path(path).stat().st_size
    if size > limit:
        raise ConfigError(f"{path}: {size:,} bytes, larger than a {what} may be ({limit:,}); refused before reading")
