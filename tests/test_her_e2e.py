"""End-to-end runs of ppgi_her.py on the real gymnasium-robotics Fetch tasks, as a user runs it."""

import csv
import glob
import json
import os
import re

import pytest
from conftest import NO_CACHE, assert_one_line_error, assert_refused_by_the_parser, assert_runs_copied_alone
from conftest import TINY as CONFTEST_TINY

TINY = CONFTEST_TINY["ppgi_her.py"][2:]  # the tiny run without its --env-id


def only_run_dir(cwd):
    dirs = glob.glob(os.path.join(cwd, "runs", "*"))
    assert len(dirs) == 1, dirs
    return dirs[0]


@pytest.mark.parametrize(
    "env_id,runs_as",
    [
        ("FetchReach-v4", "FetchReach-v4"),
        ("FetchPush-v2", "FetchPush-v4"),
        ("FetchPickAndPlace-v1", "FetchPickAndPlace-v4"),
        ("FetchSlide-v4", "FetchSlide-v4"),
    ],
)
def test_tiny_run_writes_outputs_and_the_saved_model_evaluates(run, tmp_path, env_id, runs_as):
    p = run("ppgi_her.py", "--env-id", env_id, "--save-model", *TINY)
    assert p.returncode == 0, p.stderr
    assert (f"{env_id} runs as {runs_as}" in p.stderr) == (env_id != runs_as)
    d = only_run_dir(tmp_path)
    assert os.path.basename(d).startswith(f"{runs_as}__ppgi_her__1__")
    cfg = json.load(open(os.path.join(d, "config.json")))
    assert cfg["env_id"] == runs_as and cfg["nu"] == (0.4 if "Reach" in runs_as else 0.8)
    rows = list(csv.DictReader(open(os.path.join(d, "progress.csv"))))
    assert [int(r["global_step"]) for r in rows] == [100, 200, 300]
    assert [r["eval/success_rate"] != "" for r in rows] == [False, True, True]  # every epoch and at the end
    assert float(rows[-1]["wall_time"]) > 0 and {"charts/SPS", "losses/qf_loss", "charts/nu"} <= set(rows[0])
    assert glob.glob(os.path.join(d, "events.out.tfevents.*"))
    model = os.path.join(d, "model.eqx")
    assert os.path.getsize(model) > 0
    e = run("ppgi_her.py", "--eval-model", model, "--n-eval-episodes", "2")
    assert e.returncode == 0, e.stderr
    assert re.search(r"success_rate=\d\.\d{3}", e.stdout), e.stdout


def test_options_run_together(run, tmp_path):
    """Strong exploration (A.5), no HER (Fig. 8b), eta = recent and the clipped target on one tiny run."""
    p = run(
        "ppgi_her.py",
        "--env-id",
        "FetchPush-v4",
        "--strong-exploration",
        "--no-her",
        "--eta",
        "recent",
        "--clip-target",
        "--her-k",
        "4",
        "--nu",
        "1.0",
        *TINY,
    )
    assert p.returncode == 0, p.stderr
    cfg = json.load(open(os.path.join(only_run_dir(tmp_path), "config.json")))
    assert cfg["strong_exploration"] and not cfg["her"] and cfg["eta"] == "recent" and cfg["batch_size"] == 32


def test_no_kernel_retraces_after_the_first_cycle(run, tmp_path):
    """Three cycles (with an eval and an nu change) compile each update kernel exactly once."""
    p = run(
        "ppgi_her.py",
        "--env-id",
        "FetchReach-v4",
        "--nu",
        "1.0",
        "--nu-end",
        "0.0",
        "--nu-hold-epochs",
        "0",
        "--nu-step-every",
        "1",
        *TINY,
        "--cycles-per-epoch",
        "1",
        env={"JAX_LOG_COMPILES": "1", **NO_CACHE},
    )
    assert p.returncode == 0, p.stderr
    rows = list(csv.DictReader(open(os.path.join(only_run_dir(tmp_path), "progress.csv"))))
    assert [float(r["charts/nu"]) for r in rows] == pytest.approx([0.8, 0.6, 0.4])
    compiled = re.findall(r"Finished XLA compilation of jit\((\w+)\)", p.stderr)
    for kernel in ("critic_phase", "policy_phase", "value_phase", "advantages"):
        assert compiled.count(kernel) == 1, (kernel, compiled.count(kernel))


def test_script_copied_alone_into_an_empty_folder_runs(run, tmp_path):
    assert_runs_copied_alone("ppgi_her.py", ["--env-id", "FetchReach-v4", *TINY], tmp_path)


BAD_INPUTS = [
    (["--nu", "1.5"], "--nu must be in [0, 1]"),
    (["--nu", "-0.1"], "--nu must be in [0, 1]"),
    (["--nu-end", "2"], "--nu-end must be in [0, 1]"),
    (["--env-id", "NoSuchEnv-v1"], "unknown env id 'NoSuchEnv-v1'"),
    (["--env-id", "HalfCheetah-v5"], "not a Fetch goal task"),
    (["--total-timesteps", "0"], "--total-timesteps must be positive"),
    (["--thesis-settings", "--total-timesteps", "1000"], "--total-timesteps 1000 is below one cycle (2500 steps)"),
    (["--total-timesteps", "50"], "--total-timesteps 50 is below one cycle (100 steps)"),
    (["--env-id", "FetchPush-v2", "--total-timesteps", "50"], "below one cycle"),  # no notice before the error
    (["--batch-size", "0"], "--batch-size must be positive"),
    (["--num-envs", "-2"], "--num-envs must be positive"),
    (["--num-envs", "3"], "must be a multiple of --num-envs"),
    (["--episodes-per-cycle", "0"], "--episodes-per-cycle must be positive"),
    (["--critic-iters", "0"], "--critic-iters must be positive"),
    (["--buffer-size", "99"], "--buffer-size 99 must hold one cycle (100 transitions)"),
    (["--seed", "-1"], "--seed must be in [0, 2^32), got -1"),
    (["--critic-lr", "inf"], "--critic-lr must be positive and finite, got inf"),
    (["--exp-name", "a/b"], "--exp-name must be 1-64 letters"),
    (["--exp-name", "x" * 300], "--exp-name must be 1-64 letters"),
    (["--eval-model", "None"], "--eval-model needs a path"),
    (["--resume", "None"], "--resume needs a path"),
    (["--eval-model", "m.eqx", "--nu", "0.5"], "drop --nu"),
    (["--policy-std", "0"], "--policy-std must be positive"),
    (["--her-k", "-1"], "--her-k must be >= 0"),
    (["--action-l2", "-1"], "--action-l2 must be >= 0, got -1.0"),
    (["--noise-eps", "0"], "--noise-eps must be positive"),
    (["--random-eps", "1.5"], "--random-eps must be in [0, 1]"),
    (["--eval-model", "missing/model.eqx"], "no saved model at missing/model.eqx"),
    (["--eval-model", "m.eqx", "--seed", "-1"], "--seed must be in [0, 2^32), got -1"),  # gymnasium's traceback
    (["--gamma", "1", "--clip-target"], "--clip-target needs --gamma below 1"),
    (["--mix", "sum", "--kl-stop", "ppo"], "--kl-stop ppo needs --mix update: an Adam per term"),
    (["--thesis-settings", "--kl-stop", "ppo"], "--kl-stop ppo needs --mix update"),  # --thesis-settings: --mix sum
]


@pytest.mark.parametrize("args,message", BAD_INPUTS, ids=[" ".join(a) for a, _ in BAD_INPUTS])
def test_bad_input_gets_one_clear_line(cli, tmp_path, args, message):
    assert_one_line_error(*cli("ppgi_her.py", *args), "ppgi_her.py", message, tmp_path)


@pytest.mark.parametrize("args", [["--nu", "abc"], ["--eta", "oldest"], ["--no-such-flag"]], ids=" ".join)
def test_input_the_parser_refuses_exits_without_a_traceback(cli, tmp_path, args):
    assert_refused_by_the_parser(*cli("ppgi_her.py", *args), tmp_path)


def test_bad_input_in_a_real_process_is_one_line(run, tmp_path):
    p = run("ppgi_her.py", "--nu", "1.5", timeout=120)
    assert_one_line_error(p.returncode, p.stderr, "ppgi_her.py", "--nu must be in [0, 1], got 1.5", tmp_path)


def test_corrupt_or_foreign_saved_model_is_refused(run, tmp_path):
    d = tmp_path / "runs" / "x"
    d.mkdir(parents=True)
    (d / "model.eqx").write_bytes(b"not a model")
    p = run("ppgi_her.py", "--eval-model", str(d / "model.eqx"))
    assert p.returncode != 0 and "is not the config of a ppgi_her.py run" in p.stderr
    (d / "config.json").write_text(json.dumps({"script": "ppgi_her.py", "env_id": "FetchReach-v4", "policy_std": 0.4}))
    p = run("ppgi_her.py", "--eval-model", str(d / "model.eqx"))
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode != 0 and len(lines) == 1 and "cannot load" in lines[0], p.stderr
    assert (d / "model.eqx").read_bytes() == b"not a model"


def progress(cwd):
    with open(os.path.join(only_run_dir(cwd), "progress.csv"), newline="") as f:
        return [
            {k: v for k, v in r.items() if k not in ("wall_time", "charts/SPS") and "time/" not in k}
            for r in csv.DictReader(f)
        ]


# Each option reaches the kernels: switched off inside the script (a one-line defect such as `if args.clip_target:`
# made `if False:`, `action_l2` not passed to q_loss, M drawn at N, `future_p` fixed, `explore` not passed to
# make_policy or fixed at App. A.5's (0.2, 0.6), the normaliser's update skipped), the run with it would equal the run
# without it. --mix is tests/test_mix.py's.
FLIPPED = [  # (flag, a column the option changes in the first rows)
    (["--no-clip-target"], "losses/q_target_mean"),
    (["--action-l2", "0"], "losses/policy_loss"),
    (["--no-her"], "losses/q_target_mean"),
    (["--no-strong-exploration"], "losses/qf_loss"),
    (["--random-eps", "0.3"], "losses/qf_loss"),
    (["--noise-eps", "0.2"], "losses/qf_loss"),
    (["--no-normalise"], "losses/qf_loss"),
    (["--norm-clip", "1"], "losses/qf_loss"),
    (["--norm-clip-positions", "1"], "losses/qf_loss"),
    (["--ppo-correction", "decoupled"], "losses/approx_kl"),
    (["--kl-estimate", "exact"], "losses/approx_kl"),
    (["--policy-batch-size", "16"], "losses/q_objective"),
]


@pytest.fixture
def defaults_run(shared_run):
    """The tiny run at the defaults, every option below on: the run each flipped one is compared with."""
    return progress(os.path.dirname(os.path.dirname(shared_run("ppgi_her.py", "--env-id", "FetchPush-v4", *TINY))))


def test_the_defaults_clip_targets_to_the_returns_range(defaults_run):
    assert all(float(r["losses/q_target_mean"]) <= 0 for r in defaults_run)  # [-1/(1-gamma), 0]


@pytest.mark.parametrize("flags,column", FLIPPED, ids=[" ".join(f) for f, _ in FLIPPED])
def test_each_option_changes_the_run(run, tmp_path, defaults_run, flags, column):
    p = run("ppgi_her.py", "--env-id", "FetchPush-v4", *TINY, *flags)
    assert p.returncode == 0, p.stderr
    assert [r[column] for r in progress(tmp_path)] != [r[column] for r in defaults_run], flags
