"""`tello-npe bench`: the one table of every benchmark (its rows, its layout, its refusals)."""

import json
import subprocess
import sys

import pytest

from tello_npe.bench import TABLE, Figure, figures_in_child, format_table


def test_the_table_has_a_row_per_figure_with_its_columns():
    rows = [Figure("NatNet parse", 4.6, None, "us", "<= 15", "natnet (PyPI): 160 us"),
            Figure("decision latency", 3.69, 5.96, "ms", "p99 <= 5")]
    text = format_table(rows).splitlines()
    assert text[0].split()[:3] == ["figure", "median", "p99"]
    assert "4.6" in text[2] and "natnet (PyPI): 160 us" in text[2]
    assert text[3].split()[2:5] == ["3.69", "5.96", "ms"]
    assert "| decision latency | 3.69 | 5.96 | ms | p99 <= 5 | - |" in format_table(rows, markdown=True)


def test_a_missing_figure_shows_as_a_dash_not_as_none():
    line = format_table([Figure("x", None, None, "ms", "")]).splitlines()[2]
    assert "None" not in line and line.split()[1:3] == ["-", "-"]


@pytest.mark.slow
def test_an_entry_measures_in_its_own_process_and_returns_its_rows():
    figures, problem = figures_in_child("render", timeout=120)
    assert problem is None
    assert [f.name for f in figures] == ["twin render 48x48 (lab)", "twin render 320x240 (lab)"]
    for f in figures:
        assert f.unit == "ms" and 0 < f.median <= f.p99 < 1000


def test_an_unknown_benchmark_in_only_is_refused_by_name():
    p = subprocess.run([sys.executable, "-m", "tello_npe.cli", "bench", "--only", "env,warp"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert "no benchmark warp" in p.stderr and "Traceback" not in p.stderr


def test_every_table_entry_is_a_benchmark_the_cli_also_runs_alone():
    from tello_npe.bench import EXTERNAL

    assert set(TABLE) <= {"env", "render", *EXTERNAL}


def test_the_table_writes_its_rows_as_json(tmp_path):
    out = tmp_path / "bench.json"
    p = subprocess.run([sys.executable, "-m", "tello_npe.cli", "bench", "--only", "render", "--json", str(out)],
                       capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr
    rows = json.loads(out.read_text())
    assert [r["name"] for r in rows] == ["twin render 48x48 (lab)", "twin render 320x240 (lab)"]
    assert "twin render 320x240 (lab)" in p.stdout
