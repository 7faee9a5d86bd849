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
