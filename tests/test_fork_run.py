"""benchmarks/fork_run.py: a fork of a ppgi_her.py run goes on from the source's checkpoint exactly as the source
would (same learner, buffer, RNGs and env states), and differs only where a changed setting makes it; what would not
fit the checkpoint, fails the script's checks, or would not resume (an older config, a short progress.csv), is one
line and exit code 2, with nothing written."""

import csv
import json
import os
import shutil
import sys

import pytest
from conftest import ROOT, TINY, run_script

sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import fork_run  # noqa: E402

TRAINING = ("losses/qf_loss", "losses/policy_loss", "losses/value_loss", "charts/episodic_return", "losses/approx_kl")


def rows(run_dir):
    return list(csv.DictReader(open(os.path.join(run_dir, "progress.csv"))))


def resumed_to(run_dir, steps):
    p = run_script("ppgi_her.py", ["--resume", str(run_dir), "--total-timesteps", str(steps)], os.path.dirname(run_dir))
    assert p.returncode == 0, p.stderr
    return rows(run_dir)


@pytest.fixture(scope="module")
def source(shared_run, tmp_path_factory):
    """A tiny FetchPush run at its end (300 steps, a checkpoint), copied into runs/ of a folder of its own."""
    runs = tmp_path_factory.mktemp("fork") / "runs"
    return shutil.copytree(shared_run("ppgi_her.py", *TINY["ppgi_her.py"]), runs / "source")


def test_a_fork_goes_on_as_its_source_would_and_a_change_changes_it(source, tmp_path):
    runs = tmp_path / "runs"
    src = shutil.copytree(source, runs / "src")
    same, clipped = runs / "same", runs / "clipped"
    fork_run.main([str(src), str(same), "--set", "exp_name=renamed"])
    fork_run.main([str(src), str(clipped), "--set", "norm_clip_positions=1"])
    clip = json.loads((clipped / "config.json").read_text())["norm_clip_positions"]
    assert repr(clip) == "1.0"  # a float, as the field
    record = json.loads((clipped / "forked_from.json").read_text())
    assert record["global_step"] == 300 and record["changes"] == dict(norm_clip_positions=1.0)
    assert rows(same) == rows(src)  # progress.csv to the checkpoint
    a, b, c = resumed_to(src, 600), resumed_to(same, 600), resumed_to(clipped, 600)
    assert len(a) == len(b) == len(c) > len(rows(source))
    assert [[r[k] for k in TRAINING] for r in a] == [[r[k] for k in TRAINING] for r in b]
    n = len(rows(source))
    assert [[r[k] for k in TRAINING] for r in a[:n]] == [[r[k] for k in TRAINING] for r in c[:n]]
    assert [r["losses/qf_loss"] for r in a[n:]] != [r["losses/qf_loss"] for r in c[n:]]


@pytest.mark.parametrize(
    "sets,message",
    [
        ([], "nothing to change: give at least one --set KEY=VALUE"),
        (["critic_width=8"], "--set critic_width=8: expected KEY=VALUE with KEY one of nu, "),
        (["her_k"], "--set her_k: expected KEY=VALUE"),
        (["clip_target=3"], "--set clip_target=3: clip_target is True in the run, not a value of that kind"),
        (["gamma=2"], "the changed config: --gamma must be in [0, 1], got 2.0"),
        (["her_k=2.5"], "--set her_k=2.5: her_k is a whole number (8 in the run)"),
    ],
)
def test_bad_input_is_one_line_and_exit_code_2(sets, message, source, tmp_path, capsys):
    args = [str(source), str(tmp_path / "new"), *(x for s in sets for x in ("--set", s))]
    with pytest.raises(SystemExit) as e:
        fork_run.main(args)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("fork_run.py: error: ") and message in err and err.count("\n") == 1, err
    assert not (tmp_path / "new").exists()


def test_a_missing_source_or_an_existing_target_is_refused(source, tmp_path, capsys):
    for args, message in [
        ([str(tmp_path / "nowhere"), str(tmp_path / "new")], "no run folder"),
        ([str(tmp_path), str(tmp_path / "new")], "is missing or is not the config of a ppgi_her.py run"),
        ([str(source), str(source)], "exists: the fork goes into a new folder"),
    ]:
        with pytest.raises(SystemExit) as e:
            fork_run.main([*args, "--set", "her_k=2"])
        assert e.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "new").exists()


def test_an_older_config_or_a_short_progress_csv_is_refused(source, tmp_path, capsys):
    """What --resume would refuse in the fork is refused before it is written (they were a KeyError traceback, and a
    fork that --resume then turned down)."""
    for broken, message in [
        (lambda d: (d / "progress.csv").write_text("global_step\n"), "is missing or shorter than its checkpoint"),
        (lambda d: (d / "progress.csv").unlink(), "is missing or shorter than its checkpoint"),
        (
            lambda d: (d / "config.json").write_text(
                json.dumps({k: v for k, v in json.loads((d / "config.json").read_text()).items() if k != "her_k"})
            ),
            "config.json has no her_k: it was written by another version of ppgi_her.py",
        ),
    ]:
        old = shutil.copytree(source, tmp_path / "old", dirs_exist_ok=False)
        broken(old)
        with pytest.raises(SystemExit) as e:
            fork_run.main([str(old), str(tmp_path / "new"), "--set", "gamma=0.9"])
        err = capsys.readouterr().err
        assert e.value.code == 2 and message in err and err.count("\n") == 1, err
        assert not (tmp_path / "new").exists()
        shutil.rmtree(old)


def test_a_run_from_before_policy_batch_size_forks_with_a_new_n_and_resumes(source, tmp_path):
    """A run written before --policy-batch-size (its config.json and checkpoint without the field: M was N) forked
    with another N keeps its M = the old N in both, so --resume takes the fork. Defect it fails on: the checkpoint's
    config left without the field, filled on resume from the new N (refused as another run's checkpoint)."""
    import pickle  # noqa: PLC0415

    import ppgi_her as ph  # noqa: PLC0415

    old = shutil.copytree(source, tmp_path / "old")
    cfg = {k: v for k, v in json.loads((old / "config.json").read_text()).items() if k != "policy_batch_size"}
    (old / "config.json").write_text(json.dumps(cfg))
    saved = pickle.loads((old / ph.CHECKPOINT).read_bytes())
    saved["config"] = {k: v for k, v in saved["config"].items() if k != "policy_batch_size"}
    (old / ph.CHECKPOINT).write_bytes(pickle.dumps(saved))
    fork_run.main([str(old), str(tmp_path / "new"), "--set", "batch_size=16", "--set", "total_timesteps=500"])
    args = ph.load_run(ph.Args(resume=str(tmp_path / "new")), ["--resume"])[0]
    assert (args.batch_size, args.policy_batch_size) == (16, cfg["batch_size"]) == (16, 32)
