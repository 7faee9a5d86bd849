"""Reading the project's TOML files (arenas, flight configs, fault profiles) with errors that name the file.

A config kind is a dataclass whose fields are its table's keys; `table_values` checks a table against it and
refuses a bad one with one line, `FILE: [TABLE] key 'KEY' must be ..., got ...`. What a field allows beyond
its type is said in its metadata, most simply with `within`:

    watchdog: float = field(default=0.05, metadata=within(0.01, 0.5, "s"))

    "range": (lo, hi)   the value, or each element of a tuple of numbers, lies in lo..hi, both included; None
                        leaves a side open. In the file's units (degrees for an angle); `within(lo, hi, unit)`.
    "unit": "s"         printed after the range in the error.
    "degrees": True     the field holds radians; the file writes degrees as `NAME_deg`, and a bare `NAME` is
                        refused (angles in config files are degrees).
    "choices": (...)    the strings allowed.

Cross-field checks (one value against another, or against the arena) stay with the caller.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from pathlib import Path

try:  # Python 3.11+
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - 3.10
    import tomli as tomllib


def read_toml(path: str | Path, error: type[Exception]) -> dict:
    """The file's tables; `error` with the path, on one line, for anything that is not a readable TOML text
    file: missing, a directory, binary, not UTF-8, not valid TOML (line and column) or nested too deeply."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise error(f"{path}: file not found") from None
    except IsADirectoryError:
        raise error(f"{path}: a directory, not a TOML file") from None
    except OSError as e:
        raise error(f"{path}: cannot be read: {e.strerror or e}") from None
    if b"\0" in raw:
        raise error(f"{path}: a binary file, not TOML")
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise error(f"{path}: not UTF-8 text (byte 0x{raw[e.start]:02x} at offset {e.start})") from None
    except tomllib.TOMLDecodeError as e:
        raise error(f"{path}: not valid TOML: {e}") from None
    except RecursionError:
        raise error(f"{path}: not valid TOML: nested too deeply") from None


def within(lo: float | None, hi: float | None, unit: str = "", **more) -> dict:
    """Field metadata: the value must lie in lo..hi (both included; None: open), in `unit` as the file writes it."""
    return {"range": (lo, hi), "unit": unit, **more}


def table_values(cls, table: dict, source: str, where: str = "", error: type[Exception] = ValueError) -> dict:
    """The entries of a TOML table checked against the fields of dataclass `cls`: field name -> value.

    Refuses, with `error` and one line naming `source` (the file), `where` ("" or e.g. "[flight] ") and the
    key: a key that is no field (suggesting a close one), a value of the wrong type (a bool is no number, a
    whole number is a float, a float is no int), a number that is not finite or outside its range and a
    string not among its choices. Types understood: bool, int, float, str, `X | None`, tuples of these, dict
    and list (a table, an array, as they are), a dataclass (a sub-table, read the same way, as `[table.key]`)
    and `dict[str, dataclass]` (named sub-tables, each `[table.key.name]`); fields annotated otherwise take
    the value as it is.
    """
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    keys = {f"{name}_deg" if f.metadata.get("degrees") else name: name for name, f in fields.items()}
    values: dict = {}
    for key, value in table.items():
        if key not in keys:
            if key in fields:
                raise error(f"{source}: {where}key '{key}': angles in config files are degrees, write '{key}_deg'")
            close = difflib.get_close_matches(key, sorted(keys), n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise error(f"{source}: {where}unknown key '{key}'{hint}")
        name = keys[key]

        def fail(problem: str) -> Exception:
            return error(f"{source}: {where}key '{key}' {problem}")

        typ = _optional(hints.get(name))
        named = typing.get_args(typ)[-1] if typing.get_origin(typ) is dict else None
        if dataclasses.is_dataclass(typ):
            values[name] = _subtable_value(typ, value, source, where, key, error)
        elif dataclasses.is_dataclass(named):
            if not isinstance(value, dict):
                raise fail(f"must be a table, got {value!r}")
            inner = _subtable(where, key)
            values[name] = {k: _subtable_value(named, v, source, inner, k, error) for k, v in value.items()}
        else:
            values[name] = _value(typ, value, fields[name].metadata, fail)
    return values


def dataclass_from_table(cls, table: dict, source: str, where: str = "", error: type[Exception] = ValueError,
                         base=None):
    """An instance of dataclass `cls` from a TOML table (`table_values` checks it): `base` (default: the
    dataclass's defaults) with the table's entries replacing its fields. Without a base, a field with no
    default that the table lacks is refused as missing, after any unknown key."""
    values = table_values(cls, table, source, where, error)
    if base is not None:
        return dataclasses.replace(base, **values)
    for f in dataclasses.fields(cls):
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if f.init and required and f.name not in values:
            key = f"{f.name}_deg" if f.metadata.get("degrees") else f.name
            raise error(f"{source}: {where}key '{key}' is missing")
    return cls(**values)


def _optional(typ):
    """X for `X | None`: TOML has no null, so a value given is an X."""
    args = [a for a in typing.get_args(typ) if a is not type(None)]
    if typing.get_origin(typ) in (typing.Union, types.UnionType) and len(args) == 1:
        return args[0]
    return typ


def _subtable(where: str, key: str) -> str:
    """The `where` of a sub-table: "[tello] " and key "link_loss" give "[tello.link_loss] "."""
    path = where.strip()
    return f"[{path[1:-1]}.{key}] " if path.startswith("[") and not path.startswith("[[") else f"{where}[{key}] "


def _subtable_value(cls, value, source: str, where: str, key: str, error: type[Exception]):
    """Sub-table `key` of the table at `where`, read as dataclass `cls`."""
    if not isinstance(value, dict):
        raise error(f"{source}: {where}key '{key}' must be a table, got {value!r}")
    return dataclass_from_table(cls, value, source, _subtable(where, key), error)


def _fmt(v) -> str:
    return str(v) if isinstance(v, int) else f"{v:g}"


def _range_text(meta) -> str:
    lo, hi = meta.get("range", (None, None))
    unit = f" {meta['unit']}" if meta.get("unit") else ""
    if lo is not None and hi is not None:
        return f"within {_fmt(lo)}..{_fmt(hi)}{unit}"
    if lo is not None:
        return f">= {_fmt(lo)}{unit}"
    return f"<= {_fmt(hi)}{unit}" if hi is not None else ""


def _in_range(v, meta) -> bool:
    lo, hi = meta.get("range", (None, None))
    return (lo is None or v >= lo) and (hi is None or v <= hi)


def _problem(typ, v, meta) -> str | None:
    """What is wrong with one scalar of type `typ`, its range and choices included; None if nothing."""
    if typ is bool:
        return None if isinstance(v, bool) else "must be true or false"
    if typ is str:
        if not isinstance(v, str):
            return "must be a string"
        choices = meta.get("choices")
        return None if choices is None or v in choices else f"must be one of {', '.join(choices)}"
    if typ in (int, float):
        if isinstance(v, bool) or not isinstance(v, int if typ is int else (int, float)):
            return "must be a whole number" if typ is int else "must be a number"
        if not math.isfinite(v):
            return "must be a finite number"
        return None if _in_range(v, meta) else f"must be {_range_text(meta)}"
    return None


def _value(typ, value, meta, fail):
    """One field's value from the table, checked and converted (a whole number to a float, degrees to radians)."""
    if typing.get_origin(typ) is tuple:
        args = typing.get_args(typ)
        elem = args[0]
        what = {float: "numbers", int: "whole numbers", str: "strings", bool: "booleans"}.get(elem, "values")
        wanted = f"a list of {what}" if args[-1] is Ellipsis else f"{len(args)} {what}"
        if "range" in meta:
            wanted += f" {_range_text(meta)}"
        if (not isinstance(value, (list, tuple)) or (args[-1] is not Ellipsis and len(value) != len(args))
                or any(_problem(elem, v, meta) for v in value)):
            raise fail(f"must be {wanted}, got {value!r}")
        return tuple(float(v) if elem is float else v for v in value)
    if typ is dict and not isinstance(value, dict):
        raise fail(f"must be a table, got {value!r}")
    if typ is list and not isinstance(value, list):
        raise fail(f"must be an array, got {value!r}")
    problem = _problem(typ, value, meta)
    if problem:
        raise fail(f"{problem}, got {value!r}")
    value = float(value) if typ is float else value
    return math.radians(value) if meta.get("degrees") else value
