"""The per-user secret that the local (one-machine) Zenoh profile logs in with.

One file, created on first use, readable by its owner only (0600, in a 0700
directory), read by the bridge and by the flight without any flag:

    $TELLO_NPE_ZENOH_CREDENTIALS                    (tests, or a file of your choice)
    $XDG_CONFIG_HOME/tello-npe/zenoh-credentials    (else)
    ~/.config/tello-npe/zenoh-credentials           (else)

Its one line, ``tello-npe:<64 hex digits>``, is in the format of a Zenoh
user/password dictionary (``transport/auth/usrpwd/dictionary_file``), so the
bridge's listener checks every session that connects against it. The same
password also gives the key the bridge signs each pose with (see
:func:`mocap.wire.sign`), which lets the flight check that a pose came from a
holder of the file: Zenoh's user/password only lets the *listener* check the
*connector*, not the other way round.

A file that is not owned by this user, is readable or writable by anyone
else, or is a symbolic link is refused (:class:`CredentialsError`). Anything
that runs as the same user can read the file: it keeps other users out, not
your own programs. See SECURITY.md.
"""

from __future__ import annotations

import hmac
import os
import secrets
import stat
from pathlib import Path
from typing import NamedTuple

ENV = "TELLO_NPE_ZENOH_CREDENTIALS"
USER = "tello-npe"
FILE_NAME = "zenoh-credentials"
_MAC_LABEL = b"tello-npe mocap pose mac v1"


class CredentialsError(RuntimeError):
    pass


class Credentials(NamedTuple):
    user: str
    password: str
    path: Path

    @property
    def pose_key(self) -> bytes:
        """The key poses are signed with (derived from the password, never the password itself)."""
        return hmac.digest(self.password.encode(), _MAC_LABEL, "sha256")


def credentials_path() -> Path:
    env = os.environ.get(ENV)
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "tello-npe" / FILE_NAME


def _parse(text: str, path: Path) -> Credentials:
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if len(lines) != 1 or ":" not in lines[0]:
        raise CredentialsError(f"{path}: expected one line 'user:password' (delete the file to make a new one)")
    user, password = lines[0].split(":", 1)
    if not user or len(password) < 16 or any(c in user + password for c in ";=: \t"):
        raise CredentialsError(f"{path}: not a usable user:password line (delete the file to make a new one)")
    return Credentials(user, password, path)


def _read(path: Path) -> Credentials:
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise CredentialsError(f"{path}: not a regular file")
        if hasattr(os, "getuid") and st.st_uid != os.getuid():
            raise CredentialsError(f"{path}: owned by uid {st.st_uid}, not by this user ({os.getuid()})")
        if st.st_mode & 0o077:
            raise CredentialsError(f"{path}: mode {stat.S_IMODE(st.st_mode):o} lets other users read or "
                                   f"change it; run: chmod 600 {path}")
        data = os.read(fd, 4096)
    finally:
        os.close(fd)
    return _parse(data.decode("ascii", "replace"), path)


def load_or_create(path: str | os.PathLike | None = None) -> Credentials:
    """The credentials at ``path`` (default :func:`credentials_path`), made on first use.

    Creation is atomic: the secret is written to a private temporary file that
    is then hard-linked into place, so two programs starting at once (the
    bridge and the flight) end up with the same file, and no one ever reads a
    half-written one."""
    path = Path(path).expanduser() if path is not None else credentials_path()
    try:
        return _read(path)
    except FileNotFoundError:
        pass
    except OSError as exc:      # e.g. ELOOP: a symbolic link
        raise CredentialsError(f"{path}: {exc}") from None
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    try:
        os.write(fd, f"{USER}:{secrets.token_hex(32)}\n".encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    try:
        os.link(tmp, path)
    except FileExistsError:
        pass                    # someone else made it first: use theirs
    except OSError:             # a file system without hard links: exclusive create instead
        _create_exclusive(path, tmp.read_bytes())
    finally:
        tmp.unlink(missing_ok=True)
    try:
        return _read(path)
    except OSError as exc:
        raise CredentialsError(f"{path}: {exc}") from None


def _create_exclusive(path: Path, data: bytes) -> None:
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    except FileExistsError:
        return
    try:
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
