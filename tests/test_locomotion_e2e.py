"""End-to-end runs of ppgi.py and ppgi_cv.py on the seven MuJoCo tasks of the thesis, as a user runs them."""

import csv
import glob
import json
import os
import re

import pytest
from conftest import NO_CACHE, assert_one_line_error, assert_refused_by_the_parser, assert_runs_copied_alone
from conftest import TINY as CONFTEST_TINY

TASKS = [
    "HalfCheetah-v5",
    "Ant-v5",
    "Hopper-v5",
    "Walker2d-v5",
    "Reacher-v5",
    "InvertedPendulum-v5",
    "InvertedDoublePendulum-v5",
]
TINY = CONFTEST_TINY["ppgi.py"][2:]  # the tiny run without its --env-id


def only_run_dir(cwd):
    dirs = glob.glob(os.path.join(cwd, "runs", "*"))
    assert len(dirs) == 1, dirs
    return dirs[0]


@pytest.mark.parametrize("script", ["ppgi.py", "ppgi_cv.py"])
@pytest.mark.parametrize("env_id", TASKS)
def test_short_run_writes_outputs_and_the_saved_model_evaluates(run, tmp_path, script, env_id):
    p = run(script, "--env-id", env_id, "--save-model", *TINY)
    assert p.returncode == 0, p.stderr
    d = only_run_dir(tmp_path)
    assert os.path.basename(d).startswith(f"{env_id}__{script[:-3]}__1__")
    cfg = json.load(open(os.path.join(d, "config.json")))
    assert cfg["env_id"] == env_id and cfg["script"] == script and cfg["nu"] == 0.2
    rows = list(csv.DictReader(open(os.path.join(d, "progress.csv"))))
    assert [int(r["global_step"]) for r in rows] == [200, 400, 600]
    assert [r["eval/episodic_return"] != "" for r in rows] == [False, True, True]
    assert {"charts/episodic_return", "losses/qf_loss", "time/critic", "wall_time"} <= set(rows[0])
    assert glob.glob(os.path.join(d, "events.out.tfevents.*"))
    e = run(script, "--eval-model", os.path.join(d, "model.eqx"), "--n-eval-episodes", "1")
    assert e.returncode == 0, e.stderr
    assert re.search(r"episodic_return=-?\d+\.\d\d", e.stdout)


def test_old_env_ids_run_as_v5(run, tmp_path):
    p = run("ppgi.py", "--env-id", "Hopper-v4", "--total-timesteps", "200", *TINY[2:])
    assert p.returncode == 0, p.stderr
    assert "Hopper-v4 runs as Hopper-v5" in p.stderr
    assert json.load(open(os.path.join(only_run_dir(tmp_path), "config.json")))["env_id"] == "Hopper-v5"


@pytest.mark.parametrize("script", ["ppgi.py", "ppgi_cv.py"])
def test_no_kernel_retraces_after_the_first_epoch(run, tmp_path, script):
    p = run(
        script,
        "--env-id",
        "Hopper-v5",
        *TINY,
        "--nu-end",
        "0.8",
        "--nu-hold-epochs",
        "1",
        "--nu-step-every",
        "1",
        "--eta",
        "recent",
        env={"JAX_LOG_COMPILES": "1", **NO_CACHE},
    )
    assert p.returncode == 0, p.stderr
    rows = list(csv.DictReader(open(os.path.join(only_run_dir(tmp_path), "progress.csv"))))
    assert [float(r["charts/nu"]) for r in rows] == pytest.approx([0.2, 0.4, 0.6])
    compiled = re.findall(r"Finished XLA compilation of jit\((\w+)\)", p.stderr)
    kernels = ["critic_phase", "policy_phase", "value_phase", "advantages", "buffer_add"]
    for kernel in kernels + (["control_variate"] if script == "ppgi_cv.py" else []):
        assert compiled.count(kernel) == 1, (kernel, compiled.count(kernel))


@pytest.mark.parametrize("script", ["ppgi.py", "ppgi_cv.py"])
def test_script_copied_alone_into_an_empty_folder_runs(run, tmp_path, script):
    assert_runs_copied_alone(script, ["--env-id", "InvertedPendulum-v5", *TINY], tmp_path)


BAD_INPUTS = [
    (["--nu", "1.01"], "--nu must be in [0, 1]"),
    (["--nu", "-1"], "--nu must be in [0, 1]"),
    (["--env-id", "FetchReach-v4"], "use ppgi_her.py"),
    (["--env-id", "FetchPush-v2"], "use ppgi_her.py"),
    (["--env-id", "NoSuchEnv-v0"], "unknown env id 'NoSuchEnv-v0'"),
    (["--env-id", "CartPole-v1"], "needs a flat Box observation and a Box action space"),
    (["--total-timesteps", "-5"], "--total-timesteps must be positive"),
    (["--total-timesteps", "3999"], "--total-timesteps 3999 is below one epoch (4000 steps)"),
    (["--steps-per-epoch", "0"], "--steps-per-epoch must be positive"),
    (["--batch-size", "0"], "--batch-size must be positive"),
    (["--policy-batch-size", "0"], "--policy-batch-size must be positive"),
    (["--num-envs", "3"], "must be a multiple of --num-envs"),
    (["--buffer-size", "10"], "must hold one epoch"),
    (["--gamma", "1.5"], "--gamma must be in [0, 1]"),
    (["--nu-hold-epochs", "-3", "--nu-end", "0"], "--nu-hold-epochs must be >= 0, got -3"),  # else nu_end from epoch 0
    (["--eval-model", "nope.eqx"], "no saved model at nope.eqx"),
    (["--eval-model", "m.eqx", "--seed", "-1"], "--seed must be in [0, 2^32), got -1"),  # gymnasium's traceback
    (["--eval-model", "m.eqx", "--nu", "5", "--env-id", "HalfCheetah-v5"], "drop --nu"),
    (["--eval-model", "None"], "--eval-model needs a path"),
    (["--env-id", "Pendulum-v1"], "Pendulum-v1 is not a MuJoCo env"),
    (["--env-id", "Hopper"], "unknown env id 'Hopper'"),  # without gymnasium's "Using Hopper-v5" before it
    (["--env-id", "Hopper-v4", "--total-timesteps", "10"], "below one epoch"),  # no notice before the error
    (["--seed", "-1"], "--seed must be in [0, 2^32), got -1"),
    (["--seed", str(2**32)], "--seed must be in [0, 2^32)"),
    (["--critic-lr", "inf"], "--critic-lr must be positive and finite, got inf"),
    (["--policy-lr", "nan"], "--policy-lr must be positive and finite, got nan"),
    (["--exp-name", "a/b"], "--exp-name must be 1-64 letters"),
    (["--exp-name", ".."], "--exp-name must be 1-64 letters"),
]


@pytest.mark.parametrize("script", ["ppgi.py", "ppgi_cv.py"])
@pytest.mark.parametrize("args,message", BAD_INPUTS, ids=[" ".join(a) for a, _ in BAD_INPUTS])
def test_bad_input_gets_one_clear_line(cli, tmp_path, script, args, message):
    assert_one_line_error(*cli(script, *args), script, message, tmp_path)


@pytest.mark.parametrize("script", ["ppgi.py", "ppgi_cv.py"])
def test_input_the_parser_refuses_exits_without_a_traceback(cli, tmp_path, script):
    assert_refused_by_the_parser(*cli(script, "--eta", "old"), tmp_path)


@pytest.mark.parametrize("script", ["ppgi.py", "ppgi_cv.py"])
def test_bad_input_in_a_real_process_is_one_line(run, tmp_path, script):
    p = run(script, "--env-id", "FetchPush-v2", timeout=120)
    assert_one_line_error(p.returncode, p.stderr, script, "use ppgi_her.py", tmp_path)


def test_cv_samples_must_be_positive(cli, tmp_path):
    code, err = cli("ppgi_cv.py", "--cv-samples", "0")
    assert code == 2 and err.strip() == "ppgi_cv.py: error: --cv-samples must be positive, got 0"


def test_cv_order_flag_runs_the_other_order_and_is_recorded(run, tmp_path):
    """The other order changes the learning signal (defect: `first = args.cv_order == ...` made `first = True`)."""
    signal = {}
    for order in ("normalise-then-subtract", "subtract-then-normalise"):
        (tmp_path / order).mkdir()
        p = run("ppgi_cv.py", "--env-id", "Hopper-v5", "--cv-order", order, *TINY, cwd=tmp_path / order)
        assert p.returncode == 0, p.stderr
        d = only_run_dir(tmp_path / order)
        assert json.load(open(os.path.join(d, "config.json")))["cv_order"] == order
        signal[order] = [r["losses/ppo_objective"] for r in csv.DictReader(open(os.path.join(d, "progress.csv")))]
        assert len(signal[order]) == 3
    assert signal["normalise-then-subtract"] != signal["subtract-then-normalise"]


@pytest.mark.parametrize("script,b", [("ppgi.py", "nu"), ("ppgi_cv.py", 1.0)])
def test_the_q_terms_weight_is_nu_without_the_control_variate_and_1_with_it(run, tmp_path, script, b):
    """Alg. 2 line 16: b = nu without the CV, 1 with it (defect: `b = nu_j` in ppgi_cv.py). One policy step a
    round, so the logged loss is the first step's: (1 - nu) (-PPO) + b (-Q) of the logged objectives."""
    p = run(script, "--env-id", "Hopper-v5", *TINY, "--pi-iters", "1", "--nu", "0.5")
    assert p.returncode == 0, p.stderr
    for r in csv.DictReader(open(os.path.join(only_run_dir(tmp_path), "progress.csv"))):
        ppo, q, loss = (float(r[f"losses/{k}"]) for k in ("ppo_objective", "q_objective", "policy_loss"))
        weight = 0.5 if b == "nu" else b
        assert abs(loss - (-0.5 * ppo - weight * q)) <= 1e-5 * (1 + abs(loss)), r


def test_cv_order_must_be_one_of_the_two(cli, tmp_path):
    assert_refused_by_the_parser(*cli("ppgi_cv.py", "--cv-order", "both"), tmp_path)


def test_model_of_another_script_is_refused(run, tmp_path):
    d = tmp_path / "runs" / "x"
    d.mkdir(parents=True)
    (d / "model.eqx").write_bytes(b"\x00" * 10)
    (d / "config.json").write_text(json.dumps({"script": "ppgi_her.py", "env_id": "FetchReach-v4"}))
    p = run("ppgi.py", "--eval-model", str(d / "model.eqx"))
    assert p.returncode != 0 and "is not the config of a ppgi.py run" in p.stderr
