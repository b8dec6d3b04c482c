"""Learning on real envs, with thresholds and budgets measured on this project's 2-core machines (README).

FetchReach-v4 with ppgi_her.py --fast-settings (nu = 0.4, --mix update, 2-episode cycles, an evaluation of 20
episodes every 2000 steps): seeds 1 / 2 / 3 first passed eval success 0.9 at 6k / 8k / 6k steps on 2026-12-15
(benchmarks/results/fetchreach_fast/); the test runs seed 1 for 10k. InvertedPendulum-v5 at nu = 0.2, the
default 1000 critic steps of batch 256, evaluated every 20k steps: ppgi.py seeds 1 / 2 / 3 first reached an eval
return of 1000 at 60k steps each; ppgi_cv.py (the control variate hurts, as in the thesis' Fig. 6) first passed 50
at 40k / 60k / 40k. The tests run seed 1 one evaluation past that: 80k and 60k.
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


def test_hindsight_ppgi_solves_fetch_reach_with_its_defaults(tmp_path):
    args = ["--env-id", "FetchReach-v4", "--seed", "1", "--total-timesteps", "10000"]
    p = run_script("ppgi_her.py", args, tmp_path, timeout=900)
    assert p.returncode == 0, p.stderr
    rows = progress(tmp_path)
    step = first_step_reaching(rows, "eval/success_rate", 0.9)
    assert step is not None, [r["eval/success_rate"] for r in rows if r["eval/success_rate"]]


# budgets: one evaluation (20k steps) past where seed 1 first passed the threshold (runs are deterministic on CPU)
@pytest.mark.parametrize("script,threshold,budget", [("ppgi.py", 900, "80000"), ("ppgi_cv.py", 50, "60000")])
def test_ppgi_learns_inverted_pendulum(tmp_path, script, threshold, budget):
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
            budget,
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
