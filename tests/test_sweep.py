"""benchmarks/sweep.py: a toy sweep through submitit's local executor runs, is skipped when done, resumes a
run stopped before its budget from its checkpoint, reruns one with no checkpoint, keeps a committed CSV's runs
when their folders are gone, and turns bad input into one line and exit code 2."""

import csv
import glob
import os
import re
import shutil
import subprocess
import sys

import numpy as np
from conftest import ROOT, run_script

SWEEP = os.path.join(ROOT, "benchmarks", "sweep.py")


def progress_files(results):
    return glob.glob(str(results / "runs" / "small" / "*" / "runs" / "*" / "progress.csv"))


def test_sweep_runs_skips_resumes_and_reruns(tmp_path):
    results = tmp_path / "results"
    p = run_script(SWEEP, ["smoke", "--results-dir", str(results)], tmp_path, timeout=300)
    assert p.returncode == 0, p.stderr
    [progress] = progress_files(results)
    with open(results / "smoke_small.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["global_step"]) for r in rows] == [200, 400]  # one row per eval point
    assert {r["label"] for r in rows} == {"nu=0.2"} and {r["seed"] for r in rows} == {"1"}
    assert (results / "smoke_small.png").stat().st_size > 0
    with open(results / "smoke_small_summary.csv", newline="") as f:
        [summary] = list(csv.DictReader(f))
    assert summary["env_id"] == "InvertedPendulum-v5" and summary["last_step"] == "400"
    assert float(summary["final_ci_lo"]) <= float(summary["final_iqm"]) <= float(summary["final_ci_hi"])

    # finished: kept and skipped, nothing rerun
    mtime = os.path.getmtime(progress)
    p = run_script(SWEEP, ["smoke", "--results-dir", str(results)], tmp_path, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "skip (done)" in p.stderr and "start:" not in p.stderr
    assert progress_files(results) == [progress] and os.path.getmtime(progress) == mtime

    # stopped half way with a checkpoint (begun here with half the budget): resumed from it, not begun again
    folder = os.path.dirname(os.path.dirname(os.path.dirname(progress)))
    with open(os.path.join(folder, "command.txt")) as f:
        script, *flags = f.read().split()[1:]
    flags[flags.index("--total-timesteps") + 1] = "200"
    shutil.rmtree(os.path.join(folder, "runs"))
    p = run_script(os.path.join(ROOT, script), flags, folder)
    assert p.returncode == 0, p.stderr
    [half] = progress_files(results)
    with open(half, newline="") as f:
        first = list(csv.DictReader(f))
    assert [int(r["global_step"]) for r in first] == [200]
    p = run_script(SWEEP, ["smoke", "--results-dir", str(results)], tmp_path, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "resume (incomplete, from its checkpoint)" in p.stderr and "rerun" not in p.stderr
    assert progress_files(results) == [half]
    with open(half, newline="") as f:
        resumed = list(csv.DictReader(f))
    assert [int(r["global_step"]) for r in resumed] == [200, 400] and resumed[0] == first[0]
    with open(os.path.join(folder, "log.txt")) as f:
        assert "resumed at step 200" in f.read()

    # killed before any checkpoint (progress.csv short of the budget, nothing to go on from): done again
    with open(half) as f:
        lines = f.readlines()
    with open(half, "w") as f:
        f.writelines(lines[:-1])
    os.remove(os.path.join(os.path.dirname(half), "checkpoint.ckpt"))
    p = run_script(SWEEP, ["smoke", "--results-dir", str(results)], tmp_path, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "rerun (incomplete, no checkpoint to go on from)" in p.stderr and "start:" in p.stderr
    [again] = progress_files(results)
    with open(again, newline="") as f:
        assert int(list(csv.DictReader(f))[-1]["global_step"]) == 400

    # a fresh clone has the CSV but no run folders: collecting again (here for one more seed) keeps its rows
    with open(results / "smoke_small.csv") as f:
        before = f.read()
    shutil.rmtree(results / "runs")
    p = run_script(SWEEP, ["smoke", "--collect-only", "--seeds", "2", "--results-dir", str(results)], tmp_path)
    assert p.returncode == 0, p.stderr
    assert "1 of 2 runs kept" in p.stderr and "1 of 2 runs not run" in p.stderr
    with open(results / "smoke_small.csv") as f:
        assert f.read() == before

    # a seed collected before with --seeds (here 3, its rows written in) stays when collecting without it
    with open(results / "smoke_small.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    with open(results / "smoke_small.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, list(rows[0]))
        writer.writeheader()
        writer.writerows(rows + [r | dict(seed="3") for r in rows])
    with open(results / "smoke_small.csv") as f:
        before = f.read()
    p = run_script(SWEEP, ["smoke", "--collect-only", "--results-dir", str(results)], tmp_path)
    assert p.returncode == 0, p.stderr
    assert "2 of 2 runs kept" in p.stderr
    with open(results / "smoke_small.csv") as f:
        assert f.read() == before


def test_sweep_bad_input_one_line(tmp_path):
    for args, message in (
        (["nope"], "unknown experiment 'nope'"),
        (["smoke", "--budget", "huge"], "--budget"),
        (["--list", "--budget", "huge"], "no experiment has --budget 'huge'"),
        (["smoke", "--parallel", "0"], "--parallel must be positive"),
        (["smoke", "--bogus"], "unrecognized arguments"),
        (["smoke", "--labels", "nu=0.3"], "--labels: 'nu=0.3' is in none of smoke"),
        (["smoke", "--env-ids", "Hopper-v5"], "--env-ids: 'Hopper-v5' is in none of smoke"),
        (["smoke", "fig12", "--labels", "nu=0.6", "--budget", "small"], "smoke has no run at --budget small"),
    ):
        p = run_script(SWEEP, [*args, "--results-dir", str(tmp_path / "r")], tmp_path, timeout=60)
        lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
        assert p.returncode == 2 and len(lines) == 1, p.stderr
        assert lines[0].startswith("sweep.py: error: ") and message in lines[0], p.stderr
        assert not (tmp_path / "r").exists()


def test_list_prints_the_commands_of_the_budget_asked_for(tmp_path):
    """`--list` alone prints every experiment at the small budget; named experiments and `--budget` print
    just those commands (a cluster user reads the full budget's before submitting it)."""
    p = run_script(SWEEP, ["fig5", "--budget", "full", "--list", "--labels", "nu=0.2"], tmp_path, timeout=60)
    assert p.returncode == 0, p.stderr
    commands = [ln for ln in p.stdout.splitlines() if ln.startswith("    ")]
    assert p.stdout.startswith("fig5: ") and "\nfig6: " not in p.stdout
    assert len(commands) == 2 and all("--total-timesteps 1000000" in c and "--nu 0.2" in c for c in commands)
    p = run_script(SWEEP, ["--list"], tmp_path, timeout=60)
    assert p.returncode == 0 and "\ntables: " in p.stdout and "--total-timesteps 1000000" not in p.stdout
    # a reader that stops early (`--list | head -1`) ends the listing quietly, not in a traceback
    head = subprocess.run(
        f"{sys.executable} {SWEEP} --list | head -1", shell=True, capture_output=True, text=True, timeout=60
    )
    assert head.returncode == 0 and head.stdout.startswith("fig8: ") and head.stderr == "", head.stderr


def test_task_scores_and_iqm_intervals():
    """Returns of each task are scaled by the lowest and highest final return of the experiment on it; the IQM of
    4 seeds is the mean of the middle 2, and seeds that agree give an interval of width 0."""
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import sweep_stats  # noqa: PLC0415

    rows = []
    for env_id, scale in (("A", 1.0), ("B", 100.0)):
        for seed in range(4):
            for step in (10, 20):
                for label, v in (("spread", seed), ("same", 3.0), ("early dip", -50.0 if step == 10 else 1.0)):
                    rows.append(dict(label=label, env_id=env_id, seed=seed, global_step=step, value=scale * v))
    steps, vals, seeds = sweep_stats.task_scores(rows, "spread", ("A", "B"))
    assert list(steps) == [10, 20] and seeds == [0, 1, 2, 3] and vals.shape == (4, 2, 2)
    np.testing.assert_allclose(vals[:, 0].T, [[0, 1 / 3, 2 / 3, 1]] * 2)  # the finals span 0..3; the dip is no bound
    np.testing.assert_allclose(vals[:, 0], vals[:, 1])  # task B's scale is gone
    _, one, _ = sweep_stats.task_scores(rows, "spread", ("B",))  # one task: the raw values
    np.testing.assert_allclose(one[:, 0, 0], [0, 100, 200, 300])
    iqm, lo, hi = sweep_stats.iqm_interval(one, reps=200)
    np.testing.assert_allclose(iqm, [150, 150])
    assert np.all(lo < iqm) and np.all(iqm < hi)
    np.testing.assert_allclose(
        np.stack(sweep_stats.iqm_interval(sweep_stats.task_scores(rows, "same", ("B",))[1], reps=200)), 300.0
    )
    assert sweep_stats.task_scores(rows, "spread", ("A", "missing")) is None


def test_success_rates_of_two_tasks_are_averaged_unscaled():
    """Success rates share the scale [0, 1]: the "all tasks" curve of a two-task Fetch figure is their IQM as they
    are, not rescaled by the final range (which would turn finals of 0 and 0.1 into 0 and 1)."""
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import sweep_stats  # noqa: PLC0415
    from experiments import EXPERIMENTS  # noqa: PLC0415

    exp = EXPERIMENTS["fig13"]
    [label] = exp.runs
    rows = [
        dict(label=label, env_id=env_id, seed=seed, global_step=step, value=v)
        for env_id, (early, final) in zip(exp.env_ids, ((0.2, 0.0), (0.3, 0.1)))
        for seed in (1, 2)
        for step, v in ((2000, early), (4000, final))
    ]
    _, scores, *_ = sweep_stats.estimates(exp, rows)[exp.env_ids][label]
    np.testing.assert_allclose(scores[:, :, 0], [[0.2, 0.3]] * 2)
    np.testing.assert_allclose(scores[:, :, 1], [[0.0, 0.1]] * 2)


def test_the_all_tasks_row_gives_each_tasks_first_step_at_the_threshold(tmp_path, monkeypatch):
    """The "all" row of a two-task figure's summary lists the first step at its threshold task by task, seed by
    seed, as per_seed_final does; it gave the first task's alone."""
    monkeypatch.syspath_prepend(os.path.join(ROOT, "benchmarks"))
    import sweep_stats  # noqa: PLC0415
    from experiments import EXPERIMENTS  # noqa: PLC0415

    exp = EXPERIMENTS["fig9"]
    label, (first, second) = next(iter(exp.runs)), exp.env_ids
    at = {first: 2000, second: 4000}  # where each task's success reaches the threshold
    rows = [
        dict(label=label, env_id=env_id, seed=seed, global_step=step, value=float(step >= at[env_id]))
        for env_id in exp.env_ids
        for seed in (1, 2)
        for step in (2000, 4000)
    ]
    out = sweep_stats.summarise("fig9", "small", sweep_stats.estimates(exp, rows), str(tmp_path))
    column = f"first_step_ge_{exp.threshold}"
    [everything] = [r for r in out if r["env_id"] == "all" and r["label"] == label]
    assert everything[column] == "2000 2000 4000 4000" and everything["per_seed_final"] == "1 1 1 1"


def test_every_experiment_runs_flags_the_scripts_accept():
    """Every run of every experiment and budget (what `--list` prints, and what a Slurm job of 8 CPUs is given)
    parses in its script and passes the script's input checks: a misspelt flag or a value out of range fails here,
    not hours into a sweep. Defect it fails on: slurm_argv taking 50-episode cycles for the `fast` budget, whose
    2-episode cycles refuse the --num-envs 5 that 8 CPUs then get. And what a figure's title says of the batch
    is the batch its runs use (Fig. 12's fast budget, at batch 1024, was titled "batch 4096")."""
    import importlib  # noqa: PLC0415

    import tyro  # noqa: PLC0415

    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    sweep = importlib.import_module("sweep")
    sweep_stats = importlib.import_module("sweep_stats")
    checked, parsed = set(), {}
    for name, exp in sweep.EXPERIMENTS.items():
        for budget in exp.budgets:
            for r in sweep.make_runs(name, budget, "/nonexistent"):
                argv = sweep.slurm_argv(r, 8)[1:]  # r.argv() and --num-envs: the local run's flags, checked too
                i = argv.index("--seed")  # a run's seeds differ in this flag alone: each other flag set parses once
                key = (r.script, *argv[:i], *argv[i + 2 :])
                if key not in parsed:
                    module = importlib.import_module(r.script[:-3])
                    parsed[key] = module.check_args(tyro.cli(module.Args, args=argv, default=module.cli_defaults(argv)))
                args = parsed[key]
                text = sweep_stats.figure_title(exp, budget) + " ".join(exp.panels)  # what its figure says of the batch
                for n, k, workers in re.findall(r"batch (\d+)(?: x (\d+)| on each of (\d+))?", text):
                    assert args.batch_size == int(n) * int(k or workers or 1), (name, budget, r.label, text)
                assert args.env_id.endswith("-v4") or args.env_id.endswith("-v5"), (name, budget, r.label)
                if r.script == "ppgi_her.py":  # the thesis' figures at its settings; `fast` at the script's defaults
                    assert args.thesis_settings == (budget != "fast"), (name, budget, r.label)
                checked.add((name, budget))
    assert {(n, b) for n, e in sweep.EXPERIMENTS.items() for b in e.budgets} == checked
    fig5 = sweep.EXPERIMENTS["fig5"]
    # --seeds, --env-ids and --labels each keep only their runs
    part = sweep.make_runs("fig12", "fast", "/r", seeds=[2], env_ids=["FetchPush-v4"], labels=["nu=1", "nu=0.6"])
    assert [(r.label, r.env_id, r.seed) for r in part] == [("nu=0.6", "FetchPush-v4", 2), ("nu=1", "FetchPush-v4", 2)]
    assert len(sweep.make_runs("fig12", "fast", "/r")) == 5 * 2 * 3
    assert [r[1]["--nu"] for r in fig5.runs.values()] == [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]  # Sec. 6.2.1's sweep


def test_tables_stand_beside_the_thesis_numbers(tmp_path):
    """Tables 1-2 read as Sec. 6.3.2 reads them (FetchPush's 0.23 at batch 1024, lr 0.001, std 0.4; SE beside it
    0.21), every run of `tables` has its printed number, and the summary carries it beside ours."""
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import sweep_stats  # noqa: PLC0415
    from experiments import EXPERIMENTS  # noqa: PLC0415

    exp = EXPERIMENTS["tables"]
    assert set(exp.reference) == {(env, label) for env in exp.env_ids for label in exp.runs}
    assert exp.reference[("FetchPush-v4", "lr=0.001, batch=1024, std=0.4")] == 0.23
    assert exp.reference[("FetchPush-v4", "lr=0.001, batch=1024, SE")] == 0.21
    assert exp.reference[("FetchPickAndPlace-v4", "lr=0.001, batch=512, std=0.6")] == 0.11  # Table 1's best
    assert exp.reference[("FetchPickAndPlace-v4", "lr=0.0001, batch=1024, SE")] == 0.044  # its last row
    label = "lr=0.001, batch=1024, std=0.4"
    rows = [
        dict(label=label, env_id="FetchPush-v4", seed=1, global_step=step, value=v)
        for step, v in ((2000, 0.0), (4000, 0.1))
    ]
    est = sweep_stats.estimates(exp, rows)
    [rec] = sweep_stats.summarise("tables", "small", est, str(tmp_path))
    assert (rec["env_id"], rec["label"], rec["final_iqm"], rec["thesis"]) == ("FetchPush-v4", label, 0.1, 0.23)
    sweep_stats.plot("tables", "small", est, str(tmp_path))
    assert (tmp_path / "tables_small.png").stat().st_size > 0
