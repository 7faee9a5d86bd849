"""Reading the project's TOML files (arenas, flight configs, fault profiles) with errors that name the file."""

from __future__ import annotations

from pathlib import Path

try:  # Python 3.11+
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - 3.10
    import tomli as tomllib


def read_toml(path: str | Path, error: type[Exception]) -> dict:
    """The file's tables; `error` with the path when the file is missing or not valid TOML (line and column)."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise error(f"{path}: file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise error(f"{path}: not valid TOML: {e}") from None


def table_values(cls, table: dict, source: str, where: str = "", error: type[Exception] = ValueError) -> dict:
    """The entries of a TOML table checked against the fields of dataclass `cls`: field name -> value.

    Refuses, with `error` and one line naming `source` (the file), `where` (e.g. "[flight] ") and the key: a
    key that is no field (suggesting a close one), a value of the wrong type (a bool is no number, a whole
    number is a float, a float is no int) and a number that is not finite. Fields annotated with another type
    take the value as it is. Ranges are the caller's.
    """
    import dataclasses
    import difflib
    import math
    import types
    import typing

    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    values: dict = {}
    for key, value in table.items():
        if key not in known:
            close = difflib.get_close_matches(key, sorted(known), n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise error(f"{source}: {where}unknown key '{key}'{hint}")
        typ = hints.get(key)
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if typing.get_origin(typ) in (typing.Union, types.UnionType) and len(args) == 1:
            typ = args[0]  # X | None: TOML has no null, so the value is an X
        if typ is bool:
            if not isinstance(value, bool):
                raise error(f"{source}: {where}key '{key}' must be true or false, got {value!r}")
        elif typ is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise error(f"{source}: {where}key '{key}' must be a whole number, got {value!r}")
        elif typ is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise error(f"{source}: {where}key '{key}' must be a number, got {value!r}")
            if not math.isfinite(value):
                raise error(f"{source}: {where}key '{key}' must be a finite number, got {value!r}")
            value = float(value)
        elif typ is str:
            if not isinstance(value, str):
                raise error(f"{source}: {where}key '{key}' must be a string, got {value!r}")
        values[key] = value
    return values


def dataclass_from_table(cls, table: dict, source: str, where: str = "", error: type[Exception] = ValueError,
                         base=None):
    """An instance of dataclass `cls` from a TOML table (`table_values` checks it): `base` (default: the
    dataclass's defaults) with the table's entries replacing its fields."""
    import dataclasses

    values = table_values(cls, table, source, where, error)
    return dataclasses.replace(base, **values) if base is not None else cls(**values)
