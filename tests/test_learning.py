"""Learning on real envs, with thresholds and budgets measured on this project's 2-core machines (README).

FetchReach-v4 with ppgi_her.py --fast-settings (nu = 0.4, --mix update, 2-episode cycles, an evaluation of 20
episodes every 2000 steps): seeds 1 / 2 / 3 first passed eval success 0.9 at 6k / 8k / 6k steps on 2026-12-15
(benchmarks/results/fetchreach_fast/); the test runs seed 1 for 10k. InvertedPendulum-v5 at nu = 0.2, the
default 1000 critic steps of batch 256, evaluated every 20k steps: ppgi.py seeds 1 / 2 / 3 first reached an eval
return of 1000 at 60k steps each; ppgi_cv.py (the control variate hurts, as in the thesis' Fig. 6) first passed 50
at 40k / 60k / 40k. The tests run seed 1 one evaluation past that: 80k and 60k. A run that reaches its threshold
sooner is stopped there: what follows cannot change the verdict.
"""

import csv
import glob
import io
import os
import subprocess
import sys
import time

import pytest
from conftest import ROOT


def progress(cwd):
    """The complete rows of the run's progress.csv so far (a row being written is left for the next read)."""
    [path] = glob.glob(os.path.join(cwd, "runs", "*", "progress.csv")) or [None]
    if path is None:
        return []
    with open(path) as f:
        text = f.read()
    return list(csv.DictReader(io.StringIO(text[: text.rfind("\n") + 1])))


def first_step_reaching(rows, column, threshold):
    return next((int(r["global_step"]) for r in rows if r[column] != "" and float(r[column]) >= threshold), None)


def first_step_reaching_within_budget(script, args, cwd, column, threshold, timeout):
    """Run the script as a user would, until an evaluation reaches the threshold (then stop it) or its budget ends:
    the first step reaching it, or None; a run that fails before either fails the test with its stderr."""
    with open(cwd / "stderr.txt", "w") as err:
        proc = subprocess.Popen(
            [sys.executable, os.path.join(ROOT, script), *args], cwd=cwd, stdout=subprocess.DEVNULL, stderr=err
        )
    try:
        deadline = time.monotonic() + timeout
        while first_step_reaching(progress(cwd), column, threshold) is None and proc.poll() is None:
            assert time.monotonic() < deadline, "timed out"
            time.sleep(1)
    finally:
        proc.kill()
        code = proc.wait()
    step = first_step_reaching(rows := progress(cwd), column, threshold)
    assert step is not None or code == 0, (cwd / "stderr.txt").read_text()
    return step, [r[column] for r in rows if r[column]]


def test_hindsight_ppgi_solves_fetch_reach_with_its_defaults(tmp_path):
    args = ["--env-id", "FetchReach-v4", "--seed", "1", "--total-timesteps", "10000"]
    step, evals = first_step_reaching_within_budget("ppgi_her.py", args, tmp_path, "eval/success_rate", 0.9, 900)
    assert step is not None, evals


# budgets: one evaluation (20k steps) past where seed 1 first passed the threshold (runs are deterministic on CPU)
@pytest.mark.parametrize("script,threshold,budget", [("ppgi.py", 900, "80000"), ("ppgi_cv.py", 50, "60000")])
def test_ppgi_learns_inverted_pendulum(tmp_path, script, threshold, budget):
    """ppgi.py balances the pendulum (1000 is the maximum); ppgi_cv.py beats a random policy (5-10) clearly."""
    step, evals = first_step_reaching_within_budget(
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
        "eval/episodic_return",
        threshold,
        1800,
    )
    assert step is not None, evals
