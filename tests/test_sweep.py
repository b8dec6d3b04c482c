"""benchmarks/sweep.py: a toy sweep through submitit's local executor runs, is skipped when done, reruns a
run whose progress.csv was cut short, and turns bad input into one line and exit code 2."""

import csv
import glob
import os

from conftest import ROOT, run_script

SWEEP = os.path.join(ROOT, "benchmarks", "sweep.py")


def progress_files(results):
    return glob.glob(str(results / "runs" / "small" / "*" / "runs" / "*" / "progress.csv"))


def test_sweep_runs_skips_and_reruns(tmp_path):
    results = tmp_path / "results"
    p = run_script(SWEEP, ["smoke", "--results-dir", str(results)], tmp_path, timeout=300)
    assert p.returncode == 0, p.stderr
    [progress] = progress_files(results)
    with open(results / "smoke_small.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["global_step"]) for r in rows] == [200, 400]  # one row per eval point
    assert {r["label"] for r in rows} == {"nu=0.2"} and {r["seed"] for r in rows} == {"1"}
    assert (results / "smoke_small.png").stat().st_size > 0

    # finished: kept and skipped, nothing rerun
    mtime = os.path.getmtime(progress)
    p = run_script(SWEEP, ["smoke", "--results-dir", str(results)], tmp_path, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "skip (done)" in p.stderr and "start:" not in p.stderr
    assert progress_files(results) == [progress] and os.path.getmtime(progress) == mtime

    # killed mid-run (progress.csv stops before the budget): the folder is deleted and the run done again
    with open(progress) as f:
        lines = f.readlines()
    with open(progress, "w") as f:
        f.writelines(lines[:-1])
    p = run_script(SWEEP, ["smoke", "--results-dir", str(results)], tmp_path, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "rerun (incomplete)" in p.stderr and "start:" in p.stderr
    [again] = progress_files(results)
    with open(again, newline="") as f:
        assert int(list(csv.DictReader(f))[-1]["global_step"]) == 400


def test_sweep_bad_input_one_line(tmp_path):
    for args, message in (
        (["nope"], "unknown experiment 'nope'"),
        (["smoke", "--budget", "huge"], "--budget"),
        (["smoke", "--parallel", "0"], "--parallel must be positive"),
        (["smoke", "--bogus"], "unrecognized arguments"),
    ):
        p = run_script(SWEEP, [*args, "--results-dir", str(tmp_path / "r")], tmp_path, timeout=60)
        lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
        assert p.returncode == 2 and len(lines) == 1, p.stderr
        assert lines[0].startswith("sweep.py: error: ") and message in lines[0], p.stderr
        assert not (tmp_path / "r").exists()
