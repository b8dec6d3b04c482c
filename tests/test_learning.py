"""Learning on real envs, with thresholds and budgets measured on this project's 2-core machines (README).

FetchReach-v4, hindsight PPGI nu = 0.4, 10 episodes per cycle, seeds 1/2/3 first passed eval success 0.9 at
54k / 84k / 68k steps: the budget is 120k. InvertedPendulum-v5 at nu = 0.2, evaluated every 20k steps:
ppgi.py seeds 1/2/3 first reached an eval return of 1000 at 80k / 100k / 80k steps; ppgi_cv.py (the CV hurts,
as in the thesis' Fig. 6) first passed 50 at 60k / 60k / 40k and peaked at 108 / 241 / 95 within 120k.
"""

import csv
import glob
import os

import pytest
from conftest import run_script


def progress(cwd):
    return list(csv.DictReader(open(glob.glob(os.path.join(cwd, "runs", "*", "progress.csv"))[0])))


def first_step_reaching(rows, column, threshold):
    return next((int(r["global_step"]) for r in rows if r[column] != "" and float(r[column]) >= threshold), None)


def test_hindsight_ppgi_solves_fetch_reach(tmp_path):
    p = run_script(
        "ppgi_her.py",
        [
            "--env-id",
            "FetchReach-v4",
            "--nu",
            "0.4",
            "--her",
            "--seed",
            "1",
            "--episodes-per-cycle",
            "10",
            "--cycles-per-epoch",
            "4",
            "--total-timesteps",
            "120000",
        ],
        tmp_path,
        timeout=1800,
    )
    assert p.returncode == 0, p.stderr
    rows = progress(tmp_path)
    step = first_step_reaching(rows, "eval/success_rate", 0.9)
    assert step is not None, [r["eval/success_rate"] for r in rows if r["eval/success_rate"]]
    assert step <= 120000


@pytest.mark.parametrize("script,threshold", [("ppgi.py", 900), ("ppgi_cv.py", 50)])
def test_ppgi_learns_inverted_pendulum(tmp_path, script, threshold):
    """ppgi.py balances the pendulum (1000 is the maximum); ppgi_cv.py beats a random policy (5-10) clearly."""
    p = run_script(
        script,
        [
            "--env-id",
            "InvertedPendulum-v5",
            "--nu",
            "0.2",
            "--seed",
            "1",
            "--total-timesteps",
            "120000",
            "--eval-every",
            "5",
        ],
        tmp_path,
        timeout=1800,
    )
    assert p.returncode == 0, p.stderr
    rows = progress(tmp_path)
    assert first_step_reaching(rows, "eval/episodic_return", threshold) is not None, [
        r["eval/episodic_return"] for r in rows if r["eval/episodic_return"]
    ]
