"""Shared pytest configuration.

`--shard I/N` keeps the I-th of N disjoint parts of the collected tests (0-based), so that scripts/test.sh
can run the suite as parallel pytest processes, each in a network namespace of its own: whole files go to
one part (module fixtures are built once, a file's order is kept), dealt in turn over the sorted paths.
Tests marked `host_netns` (they create a named namespace with `ip netns add`, which needs the host's network
namespace) always go to part 0, which scripts/test.sh runs in the host's namespace.
"""

from __future__ import annotations

import pytest

# The mock Tello fixtures (tello, tello_rig, tello_rigs): see tests/tello_fixtures.py.
pytest_plugins = ["tello_fixtures"]


def pytest_addoption(parser):
    parser.addoption("--shard", default=None, metavar="I/N",
                     help="keep part I (0-based) of N of the collected tests, whole files dealt in turn")


def parse_shard(text: str) -> tuple[int, int]:
    try:
        index, count = (int(x) for x in text.split("/"))
    except ValueError:
        raise pytest.UsageError(f"--shard {text!r}: expected I/N, e.g. 0/2") from None
    if count < 1 or not 0 <= index < count:
        raise pytest.UsageError(f"--shard {text!r}: I must be in 0..N-1 and N at least 1")
    return index, count


def part_of(path: str, files: list[str], count: int, host_netns: bool) -> int:
    """The part a test goes to: its file's place in the sorted list of files, dealt in turn; part 0 if it
    must stay in the host's network namespace."""
    return 0 if host_netns else sorted(files).index(path) % count


def pytest_collection_modifyitems(config, items):
    text = config.getoption("--shard")
    if text is None:
        return
    index, count = parse_shard(text)
    files = list({str(item.path) for item in items})
    parts = [part_of(str(item.path), files, count, item.get_closest_marker("host_netns") is not None)
             for item in items]
    kept = [item for item, part in zip(items, parts) if part == index]
    dropped = [item for item, part in zip(items, parts) if part != index]
    if dropped:
        config.hook.pytest_deselected(items=dropped)
    items[:] = kept
