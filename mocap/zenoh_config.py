"""Loading the shipped Zenoh configs (mocap/zenoh/*.json5), with overrides.

Shipped names:

* ``loopback`` (also ``None``): a consumer on the bridge's machine (the flight):
  connects to ``tcp/127.0.0.1:7447`` and listens nowhere;
* ``loopback-bridge``: the bridge on that machine: listens on
  ``tcp/127.0.0.1:7447`` (refusing to start when the port is taken), connects
  nowhere, lets logged-in sessions subscribe and put nothing.
  :func:`bridge_spec` maps ``None`` and ``loopback`` to it, so the bridge
  and the flight both just say "loopback";
* ``production-bridge`` and ``production-client``: the lab network (TLS,
  user/password from files you place, access control).

Anything else is a path to a JSON5 file. The two local profiles log in with
the per-user credentials file (:mod:`mocap.credentials`, created on first
use): :func:`load_config` fills ``transport/auth/usrpwd`` (user, password
and the dictionary the listener checks against) unless ``credentials=None``.
Overrides are Zenoh config paths -> values, e.g.
``{"listen/endpoints": ["tcp/127.0.0.11:7000"]}``; ``listen``/``connect``
are shorthands for the endpoint lists.
"""

from __future__ import annotations

import json
from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parent / "zenoh"
LOCAL = ("loopback", "loopback-bridge")
SHIPPED = (*LOCAL, "production-bridge", "production-client")
AUTO = "auto"


def config_path(spec: str | None) -> Path:
    if spec is None or spec in SHIPPED:
        return CONFIG_DIR / f"{spec or 'loopback'}.json5"
    path = Path(spec)
    if not path.is_file():
        raise FileNotFoundError(f"Zenoh config {spec!r}: not a shipped name {SHIPPED} nor a file")
    return path


def is_local(spec) -> bool:
    """Whether ``spec`` names a shipped one-machine profile (the ones that log in with the credentials file)."""
    return spec is None or (isinstance(spec, str) and spec in LOCAL)


def bridge_spec(spec):
    """What the bridge opens for ``spec``: the listening local profile for ``None``/``loopback``."""
    return "loopback-bridge" if spec is None or (isinstance(spec, str) and spec == "loopback") else spec


def resolve_credentials(spec, credentials=AUTO):
    """The :class:`mocap.credentials.Credentials` a session for ``spec`` uses, or None.

    ``credentials``: ``"auto"`` (the credentials file for a local profile, none
    otherwise), ``None`` (none), ``True`` (the credentials file), a path, or a
    ``Credentials``."""
    from mocap import credentials as cr

    if credentials is None or credentials is False:
        return None
    if isinstance(credentials, cr.Credentials):
        return credentials
    if credentials == AUTO:
        return cr.load_or_create() if is_local(spec) else None
    if credentials is True:
        return cr.load_or_create()
    return cr.load_or_create(credentials)


def load_config(spec: str | None = None, *, listen: list[str] | None = None,
                connect: list[str] | None = None, overrides: dict | None = None, credentials=AUTO):
    import zenoh

    path = config_path(spec)
    try:
        cfg = zenoh.Config.from_file(str(path))
    except Exception as exc:       # zenoh raises its own ZError
        raise ValueError(f"Zenoh config {path}: {exc}") from None
    items = {}
    creds = resolve_credentials(spec, credentials)
    if creds is not None:
        items["transport/auth/usrpwd"] = {"user": creds.user, "password": creds.password,
                                          "dictionary_file": str(creds.path)}
        try:
            acl = json.loads(cfg.get_json("access_control"))
        except Exception:
            acl = None
        if isinstance(acl, dict) and acl.get("enabled") and spec == "loopback-bridge":
            # the shipped subject names the default user; follow the file if it names another
            items["access_control/subjects"] = [{"id": s["id"], "usernames": [creds.user]}
                                                for s in acl.get("subjects", [])]
    items.update(overrides or {})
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
