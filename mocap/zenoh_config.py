"""Loading the shipped Zenoh configs (mocap/zenoh/*.json5), with overrides.

``load_config(None)`` or ``"loopback"`` is the safe default; other shipped
names are ``production-bridge`` and ``production-client``; anything else is
a path to a JSON5 file. Overrides are Zenoh config paths -> values, e.g.
``{"listen/endpoints": ["tcp/127.0.0.11:7000"]}``; ``listen``/``connect``
are shorthands for the endpoint lists.
"""

from __future__ import annotations

import json
from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parent / "zenoh"
SHIPPED = ("loopback", "production-bridge", "production-client")


def config_path(spec: str | None) -> Path:
    if spec is None or spec in SHIPPED:
        return CONFIG_DIR / f"{spec or 'loopback'}.json5"
    path = Path(spec)
    if not path.is_file():
        raise FileNotFoundError(f"Zenoh config {spec!r}: not a shipped name {SHIPPED} nor a file")
    return path


def load_config(spec: str | None = None, *, listen: list[str] | None = None,
                connect: list[str] | None = None, overrides: dict | None = None):
    import zenoh

    path = config_path(spec)
    try:
        cfg = zenoh.Config.from_file(str(path))
    except Exception as exc:       # zenoh raises its own ZError
        raise ValueError(f"Zenoh config {path}: {exc}") from None
    items = dict(overrides or {})
    if listen is not None:
        items["listen/endpoints"] = list(listen)
    if connect is not None:
        items["connect/endpoints"] = list(connect)
    for key, value in items.items():
        try:
            cfg.insert_json5(key, json.dumps(value))
        except Exception as exc:
            raise ValueError(f"Zenoh config {path}: cannot set {key!r}: {exc}") from None
    return cfg


def open_session(spec=None, **kw):
    """A zenoh.Session from a config spec (or a zenoh.Config as is)."""
    import zenoh

    cfg = spec if isinstance(spec, zenoh.Config) else load_config(spec, **kw)
    return zenoh.open(cfg)
