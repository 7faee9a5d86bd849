"""scripts/test.sh's split of the suite into parallel parts (tests/conftest.py's --shard)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from conftest import parse_shard, part_of

ROOT = Path(__file__).resolve().parents[1]


def test_every_file_goes_to_exactly_one_part_and_the_parts_are_even():
    files = [f"tests/test_{i:02d}.py" for i in range(7)]
    for count in (1, 2, 3):
        parts = [part_of(f, files, count, host_netns=False) for f in files]
        assert all(0 <= p < count for p in parts)
        sizes = [parts.count(p) for p in range(count)]
        assert max(sizes) - min(sizes) <= 1, sizes
    # the deal follows the sorted paths, whatever order collection gave
    assert part_of("tests/test_01.py", list(reversed(files)), 2, False) == 1


def test_a_host_netns_test_stays_in_part_zero():
    files = ["tests/test_a.py", "tests/test_b.py"]
    assert part_of("tests/test_b.py", files, 2, host_netns=False) == 1
    assert part_of("tests/test_b.py", files, 2, host_netns=True) == 0


@pytest.mark.parametrize("text", ["2", "a/b", "2/2", "-1/2", "0/0", "1/2/3"])
def test_a_malformed_shard_is_refused_naming_it(text):
    with pytest.raises(pytest.UsageError, match="--shard"):
        parse_shard(text)


def collected(*args: str) -> set[str]:
    files = ["tests/test_shield.py", "tests/test_geometry.py", "tests/test_bridge_multicast.py", "tests/test_arena.py"]
    p = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider", *args,
                        *files], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr
    return {line for line in p.stdout.splitlines() if "::" in line}


def test_the_two_parts_of_a_real_collection_are_disjoint_and_make_the_whole():
    whole, first, second = collected(), collected("--shard", "0/2"), collected("--shard", "1/2")
    assert first and second and not first & second and first | second == whole
    # test_bridge_multicast.py is second in the sorted files, so dealt to part 1, but it is host_netns
    assert {t for t in whole if t.startswith("tests/test_bridge_multicast.py")} <= first
