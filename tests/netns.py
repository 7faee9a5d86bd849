"""A network namespace a test creates and removes (multicast stays inside it; REFERENCE.md: loopback only)."""

from __future__ import annotations

import contextlib
import shutil
import subprocess
import uuid

import pytest


def ip(*args, check=True):
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


@contextlib.contextmanager
def network_namespace(prefix: str):
    """A fresh namespace with loopback up and multicast on; the test is skipped where none can be made."""
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command")
    name = f"{prefix}-{uuid.uuid4().hex[:8]}"
    r = ip("netns", "add", name, check=False)
    if r.returncode != 0:
        pytest.skip(f"cannot create a network namespace: {r.stderr.strip()}")
    try:
        ip("netns", "exec", name, "ip", "link", "set", "lo", "up")
        ip("netns", "exec", name, "ip", "link", "set", "lo", "multicast", "on")
        yield name
    finally:
        ip("netns", "del", name, check=False)
