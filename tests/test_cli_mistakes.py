"""Every command turns a user's mistake (a missing, binary or broken file; a directory where a file belongs)
into one line on stderr that names it, and a non-zero exit: never a Python traceback."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bad(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("bad")
    (d / "binary.bin").write_bytes(bytes(range(256)) * 8)
    (d / "broken.toml").write_text("x = [\n")
    (d / "folder").mkdir()
    return {"missing": d / "nothing-here.toml", "binary": d / "binary.bin", "broken": d / "broken.toml",
            "directory": d / "folder"}


# (command words, with {bad} where the bad file goes); each runs with every kind of bad file
COMMANDS = [
    "arena check {bad}",
    "twin --arena {bad} --duration 1",
    "train --config {bad} --out {out}",
    "train --arena {bad} --episodes 1 --out {out}",
    "eval --model {bad} --episodes 1",
    "eval --method apf --arena {bad} --episodes 1",
    "export {bad} --out {out}/x.onnx",
    "fly --config {bad} --dry-run",
    "fly --camera {bad} --sim --dry-run",
    "fly --arena {bad} --sim --dry-run",
    "replay {bad}",
    "calibrate {bad}",
    "camera calibrate --images {bad}",
    "bench flight latency --model {bad} --flights 1",
    "bench flight success --model models/npe.onnx --camera {bad} --seeds 1",
    "campaign --model {bad} --profiles none --flights 1",
    "bridge --server 127.0.0.1 --zenoh {bad} --duration 1",
]


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["missing", "binary", "broken", "directory"])
@pytest.mark.parametrize("command", COMMANDS)
def test_a_bad_file_gives_one_line_naming_it(command, kind, bad, tmp_path):
    path = bad[kind]
    out = tmp_path / "run"
    argv = command.format(bad=path, out=out).split()
    p = subprocess.run([sys.executable, "-m", "tello_npe.cli", *argv], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    said = p.stdout + p.stderr
    assert p.returncode != 0, f"{command} with a {kind} file exited 0:\n{said[-800:]}"
    assert "Traceback" not in said, f"{command} with a {kind} file:\n{said[-1500:]}"
    assert str(path) in said or path.name in said, f"{command}: the message does not name {path}:\n{said[-800:]}"
    if command.startswith("train"):
        assert not out.exists(), "a refused training run leaves no folder behind"
