"""The same command and seed twice on CPU gives the same progress.csv, apart from the time columns."""

import os

import pytest
from conftest import TINY, run_script
from test_reliability import only_run, rows


def fresh(script, seed, cwd):
    os.makedirs(cwd)
    p = run_script(script, [*TINY[script], "--seed", str(seed)], cwd)
    assert p.returncode == 0, p.stderr
    return rows(only_run(cwd))


@pytest.mark.parametrize("script", ["ppgi_her.py", "ppgi.py", "ppgi_cv.py"])
def test_same_seed_same_curve_other_seed_other_curve(tmp_path, shared_run, script):
    a = rows(shared_run(script, *TINY[script]))  # seed 1, the default, in a process of its own
    b = fresh(script, 1, tmp_path / "b")
    c = fresh(script, 4, tmp_path / "c")
    assert a == b
    assert a != c
