"""The same command and seed twice on CPU gives the same progress.csv, apart from the time columns."""

import csv
import glob
import os

import pytest
from conftest import TINY, run_script


def rows_without_time(script, seed, cwd):
    os.makedirs(cwd)
    p = run_script(script, [*TINY[script], "--seed", str(seed)], cwd)
    assert p.returncode == 0, p.stderr
    rows = list(csv.DictReader(open(glob.glob(os.path.join(cwd, "runs", "*", "progress.csv"))[0])))
    return [
        {k: v for k, v in r.items() if k not in ("wall_time", "charts/SPS") and not k.startswith("time/")} for r in rows
    ]


@pytest.mark.parametrize("script", ["ppgi_her.py", "ppgi.py", "ppgi_cv.py"])
def test_same_seed_same_curve_other_seed_other_curve(tmp_path, script):
    a = rows_without_time(script, 3, tmp_path / "a")
    b = rows_without_time(script, 3, tmp_path / "b")
    c = rows_without_time(script, 4, tmp_path / "c")
    assert a == b
    assert a != c
