"""Runs that can be repeated, resumed and trusted. Checkpoints resume bit for bit after SIGINT, SIGTERM or
SIGKILL; NaN/inf stops a run and keeps the last good checkpoint; a saved model acts and evaluates
the same in a fresh process; videos, W&B and the buffer's size; and the table of bad input around runs."""

import csv
import glob
import hashlib
import importlib.util
import json
import os
import pickle
import re
import shutil
import signal
import subprocess
import sys
import time
import weakref

import numpy as np
import pytest
from conftest import ROOT, TINY, run_script

SCRIPTS = ["ppgi_her.py", "ppgi.py", "ppgi_cv.py"]
LONG = {  # long enough that a signal sent after the second logged row lands mid-run
    "ppgi_her.py": [*TINY["ppgi_her.py"], "--total-timesteps", "1500"],
    "ppgi.py": [*TINY["ppgi.py"], "--total-timesteps", "4000"],
}
LONG["ppgi_cv.py"] = LONG["ppgi.py"]
TIME_COLUMNS = ("wall_time", "charts/SPS")


def rows(run_dir):
    with open(os.path.join(run_dir, "progress.csv"), newline="") as f:
        return [
            {k: v for k, v in r.items() if k not in TIME_COLUMNS and not k.startswith("time/")}
            for r in csv.DictReader(f)
        ]


def tensorboard_steps(run_dir, tag):
    """The steps at which the run's TensorBoard event files hold `tag`, read as the records they are (length, CRC,
    an Event, CRC); a record a killed process left half-written ends its file."""
    from tensorboardX.proto.event_pb2 import Event

    steps = set()
    for path in glob.glob(os.path.join(run_dir, "events.out.tfevents.*")):
        data, i = open(path, "rb").read(), 0
        while i + 16 <= len(data) and i + 16 + (n := int.from_bytes(data[i : i + 8], "little")) <= len(data):
            event = Event.FromString(data[i + 12 : i + 12 + n])
            steps |= {event.step for v in event.summary.value if v.tag == tag}
            i += 16 + n
    return steps


def only_run(cwd):
    (d,) = glob.glob(os.path.join(cwd, "runs", "*"))
    return d


def start(script, args, cwd):
    """The script in its own process group, as a terminal would run it (Ctrl-C reaches the group)."""
    return subprocess.Popen(
        [sys.executable, os.path.join(ROOT, script), *args],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def wait_for_rows(cwd, n, proc, timeout=300):
    t = time.time()
    while time.time() - t < timeout:
        found = glob.glob(os.path.join(cwd, "runs", "*", "progress.csv"))
        if found and sum(1 for _ in open(found[0])) > n:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.1)
    raise AssertionError("no progress")


@pytest.fixture
def uninterrupted(shared_run):
    """uninterrupted(script): the rows of its LONG run, straight through. Checkpoints change nothing learned, so this
    one run (with the default --checkpoint-every) is the curve that every interrupted and resumed run must give."""
    return lambda script: rows(shared_run(script, *LONG[script]))


@pytest.mark.parametrize(
    "script,sig", [("ppgi_her.py", signal.SIGINT), ("ppgi.py", signal.SIGTERM), ("ppgi_cv.py", signal.SIGINT)]
)
def test_interrupt_writes_a_checkpoint_and_resume_continues_the_curve_bit_for_bit(tmp_path, uninterrupted, script, sig):
    expected = uninterrupted(script)
    cwd = tmp_path / "cut"
    cwd.mkdir()
    proc = start(script, [*LONG[script], "--checkpoint-every", "0"], cwd)
    wait_for_rows(cwd, 2, proc)
    os.killpg(proc.pid, sig)  # the whole group, env processes included, as Ctrl-C or a scheduler does
    _, err = proc.communicate(timeout=120)
    run_dir = only_run(cwd)
    assert proc.returncode == 128 + sig, err
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"{script}: {signal.Signals(sig).name} at step ") and last.endswith(
        f"resume with: python {script} --resume {os.path.relpath(run_dir, cwd)}"
    ), err
    assert os.path.isfile(os.path.join(run_dir, "checkpoint.ckpt"))
    assert 2 <= len(rows(run_dir)) < len(expected)

    p = run_script(script, ["--resume", os.path.relpath(run_dir, cwd)], cwd)
    assert p.returncode == 0, p.stderr
    assert "resumed at step" in p.stderr
    assert rows(run_dir) == expected  # model, optimisers, buffer, normaliser, RNGs, envs mid-episode: all restored
    assert not glob.glob(os.path.join(run_dir, "*.tmp"))


@pytest.mark.parametrize("script", ["ppgi_her.py", "ppgi.py"])
def test_sigkill_at_any_moment_leaves_a_checkpoint_that_resumes_to_the_same_curve(tmp_path, uninterrupted, script):
    """SIGKILL gives no chance to clean up: the periodic checkpoint (written beside, then renamed) survives
    whole, and rows logged after it are redone identically."""
    expected = uninterrupted(script)
    cwd = tmp_path / "killed"
    cwd.mkdir()
    proc = start(script, [*LONG[script], "--checkpoint-every", "1"], cwd)
    wait_for_rows(cwd, 3, proc)
    time.sleep(0.37)  # some moment, possibly mid-write
    os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate()
    run_dir = only_run(cwd)
    p = run_script(script, ["--resume", os.path.relpath(run_dir, cwd)], cwd)
    assert p.returncode == 0, p.stderr
    assert rows(run_dir) == expected


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_checkpoint_is_written_after_the_tensorboard_events_before_it(tmp_path, script):
    """Resumed, the writer purges TensorBoard's steps past the checkpoint, so those up to it must be on disk by then:
    tensorboardX flushes its file every 120 s, and a SIGKILL loses what its buffer holds for good."""
    m = importlib.import_module(script[:-3])
    with m.Run(m.Args(checkpoint_every=1), str(tmp_path / "run")) as run:
        run.begin(100, None)
        for step in 1, 2, 3:
            run.log({"global_step": step, "charts/x": 0.5})
        time.sleep(0.5)  # for tensorboardX's thread to take the events off its queue: a checkpoint flushes its file
        run.end_round(3, 0, True, lambda: ((np.zeros(2),), {}, None))
        assert tensorboard_steps(run.dir, "charts/x") == {1, 2, 3}


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_resumed_run_frees_the_checkpoints_arrays_once_they_are_in_place(tmp_path, script):
    """The checkpoint's copy of the buffer goes once put into the run's own: held, a resumed run would carry its
    replay buffer twice to the end. A numpy buffer saved to its filled rows is padded into a new array, one saved in
    full is taken as it is; a JAX one is put on the device (on a CPU, XLA may keep the numpy array as its own)."""
    import jax.numpy as jnp

    m = importlib.import_module(script[:-3])
    run_dir, loaded = tmp_path / "run", [np.arange(3.0), np.arange(6, dtype=np.float32), np.arange(6.0)]
    run_dir.mkdir()
    (run_dir / "progress.csv").write_text("global_step\n1\n")
    saved = dict(global_step=1, columns=["global_step"], progress_bytes=14, elapsed=0.0, host={}, arrays=loaded)
    partial, whole = weakref.ref(loaded[0]), weakref.ref(loaded[2])
    del loaded
    with m.Run(m.Args(), str(run_dir), saved) as run:
        (padded, on_device, same), host = run.begin(100, (np.zeros(6), jnp.zeros(6), np.zeros(6)))
        assert partial() is None and whole() is same and host == {}
        assert padded.tolist() == [0, 1, 2, 0, 0, 0] and on_device.tolist() == same.tolist() == list(range(6))


@pytest.mark.parametrize("script", SCRIPTS)
def test_periodic_checkpoints_keep_models_that_evaluate_and_a_finished_run_does_not_resume(run, tmp_path, script):
    p = run(script, *TINY[script], "--checkpoint-every", "1", "--keep-checkpoints")
    assert p.returncode == 0, p.stderr
    run_dir = only_run(tmp_path)
    models = sorted(os.listdir(os.path.join(run_dir, "models")))
    # every epoch (FetchPush: 2 cycles of 100 steps) and the end
    expected = [200, 300] if script == "ppgi_her.py" else [200, 400, 600]
    assert models == [f"model_{s:09d}.eqx" for s in expected]
    steps = [int(r["global_step"]) for r in rows(run_dir)]
    p = run(script, "--eval-model", os.path.join(run_dir, "models", models[0]), "--n-eval-episodes", "1")
    assert p.returncode == 0, p.stderr
    p = run(script, "--resume", os.path.relpath(run_dir, tmp_path))
    assert p.returncode == 2 and p.stderr.strip() == (
        f"{script}: error: {os.path.relpath(run_dir, tmp_path)} has finished ({steps[-1]} steps); nothing to resume "
        "(a larger --total-timesteps extends it)"
    )

    # A larger --total-timesteps extends the finished run: its training curve is a longer run's, row for row (the
    # evaluation made at the old end shifts the eval envs' stream, so eval columns are left out).
    longer = 2 * steps[-1]
    p = run(script, "--resume", os.path.relpath(run_dir, tmp_path), "--total-timesteps", str(longer))
    assert p.returncode == 0, p.stderr
    assert json.load(open(os.path.join(run_dir, "config.json")))["total_timesteps"] == longer
    straight = tmp_path / "straight"
    straight.mkdir()
    p = run(script, *TINY[script], "--checkpoint-every", "1", "--total-timesteps", str(longer), cwd=straight)
    assert p.returncode == 0, p.stderr
    no_eval = lambda rs: [{k: v for k, v in r.items() if not k.startswith("eval/")} for r in rs]
    assert no_eval(rows(run_dir)) == no_eval(rows(only_run(straight)))


def test_nan_in_an_observation_stops_the_run_naming_it_and_keeps_the_last_good_checkpoint(run, tmp_path):
    args = [
        "--env-id",
        "nan_env:NaNHopper-v0",
        "--total-timesteps",
        "4000",
        "--steps-per-epoch",
        "400",
        "--num-envs",
        "2",
        "--critic-iters",
        "20",
        "--pi-iters",
        "3",
        "--v-iters",
        "3",
        "--policy-batch-size",
        "64",
        "--n-eval-episodes",
        "1",
        "--checkpoint-every",
        "1",
    ]
    p = run("ppgi.py", *args, env={"PYTHONPATH": os.path.join(ROOT, "tests")})
    run_dir = os.path.relpath(only_run(tmp_path), tmp_path)
    assert p.returncode == 1
    assert p.stderr.strip().splitlines()[-1] == (
        "ppgi.py: error: NaN or inf in the observations at step 800 (epoch 1); stopped, nothing saved from this "
        f"epoch; the last good checkpoint is {run_dir}/checkpoint.ckpt (step 400)"
    )
    assert [r["global_step"] for r in rows(tmp_path / run_dir)] == ["400"]  # the bad epoch is not logged
    assert pickle.load(open(tmp_path / run_dir / "checkpoint.ckpt", "rb"))["global_step"] == 400


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_diverging_critic_stops_the_run_with_one_line(run, tmp_path, script):
    p = run(script, *TINY[script], "--critic-lr", "1e30")  # Adam moves every weight by ~1e30: inf at once
    assert p.returncode == 1
    last = p.stderr.strip().splitlines()[-1]
    # the first of the critic's logged quantities to overflow: its loss, or the targets it is fitted to
    assert re.fullmatch(
        rf"{script}: error: NaN or inf in the losses/(qf_loss|q_target_mean|q_target_max) at step "
        r"\d+ \((epoch|cycle) \d+\); stopped, nothing saved from this (epoch|cycle); no checkpoint was written",
        last,
    ), p.stderr
    assert not os.path.exists(os.path.join(only_run(tmp_path), "checkpoint.ckpt"))


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_saved_models_evaluation_plays_no_training_episode(monkeypatch, script):
    """--save-model's evaluation, and --eval-model's, at --seed S: training's envs are seeded S + i, so an env seeded
    S would play training env 0's episodes (its starts and goals) again and call that the evaluation."""
    m, seeds = importlib.import_module(script[:-3]), []

    class Reset(Exception): ...

    def recording(env_id, render=False):
        def make():
            def reset(seed=None, options=None):
                seeds.append(seed)
                raise Reset  # the first reset's seed is all this test needs

            env = real(env_id, render)()
            env.reset = reset
            return env

        return make

    real = m.make_env
    monkeypatch.setattr(m, "make_env", recording)
    with pytest.raises(Reset):
        m.evaluate_model("FetchReach-v4" if script == "ppgi_her.py" else "InvertedPendulum-v5", {}, None, 3, 1)
    assert seeds and seeds[0] not in range(3, 3 + 64), seeds


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_saved_model_acts_and_evaluates_the_same_in_a_fresh_process(run, tmp_path, script):
    p = run(script, *TINY[script], "--save-model", "--n-eval-episodes", "3")
    assert p.returncode == 0, p.stderr
    run_dir = only_run(tmp_path)
    saved = json.load(open(os.path.join(run_dir, "model.json")))
    p = run(script, "--eval-model", os.path.join(run_dir, "model.eqx"), "--n-eval-episodes", "3")
    assert p.returncode == 0, p.stderr
    out = p.stdout.strip()
    key = "success_rate" if script == "ppgi_her.py" else "episodic_return"
    assert f" {key}={saved[key]:.3f} " in out.split("(at save time")[0] and "(at save time" in out, out

    # The same actions for the same observations: in this process, and in a fresh one that loads the file.
    code = f"""
import sys, json, numpy as np, jax, equinox as eqx
sys.path.insert(0, {ROOT!r})
import {script[:-3]} as m
cfg = json.load(open({os.path.join(run_dir, "config.json")!r}))
"""
    if script == "ppgi_her.py":
        code += """
env = m.make_env(cfg["env_id"])()
o, _ = env.reset(seed=0)
od, gd, ad = len(o["observation"]), len(o["desired_goal"]), env.action_space.shape[0]
actor, critic, _ = m.build_models(od, gd, ad, cfg["policy_std"], jax.random.PRNGKey(0))
like = (actor, critic, m.RunningStats.init(od), m.RunningStats.init(gd))
actor, critic, s1, s2 = eqx.tree_deserialise_leaves(sys.argv[1], like)
x = np.random.default_rng(0).normal(size=(16, od)).astype(np.float32)
g = np.random.default_rng(1).normal(size=(16, gd)).astype(np.float32)
pol = m.make_policy(actor, (s1.params(), s2.params()), None, None, deterministic=True)
print(pol(x, g).tobytes().hex())
init = m.build_models(od, gd, ad, cfg["policy_std"], jax.random.PRNGKey(cfg["seed"]))[0]
"""
    else:
        code += """
env = m.make_env(cfg["env_id"])()
od, ad = env.observation_space.shape[0], env.action_space.shape[0]
actor, critic, _ = m.build_models(od, ad, 1.0, jax.random.PRNGKey(0))
actor, critic = eqx.tree_deserialise_leaves(sys.argv[1], (actor, critic))
x = np.random.default_rng(0).normal(size=(16, od)).astype(np.float32)
print(m.make_policy(actor, None, deterministic=True)(x).tobytes().hex())
init = m.build_models(od, ad, cfg["policy_std"], jax.random.split(jax.random.PRNGKey(cfg["seed"]))[1])[0]
"""
    # The saved policy is the trained one: the actor of the final checkpoint (the Learner's first leaves), not the
    # initial network (defect: `run.save_model` given the models built before training).
    code += f"""
import pickle
leaves = [np.asarray(x) for x in jax.tree.leaves(eqx.filter(actor, eqx.is_array))]
final = pickle.load(open({os.path.join(run_dir, "checkpoint.ckpt")!r}, "rb"))["arrays"][: len(leaves)]
start = [np.asarray(x) for x in jax.tree.leaves(eqx.filter(init, eqx.is_array))]
print(all(np.array_equal(a, b) for a, b in zip(leaves, final)), any((a != b).any() for a, b in zip(leaves, start)))
"""
    model = os.path.join(run_dir, "model.eqx")
    a = subprocess.run([sys.executable, "-c", code, model], capture_output=True, text=True, cwd=tmp_path)
    b = subprocess.run([sys.executable, "-c", code, model], capture_output=True, text=True, cwd=tmp_path)
    assert a.returncode == 0, a.stderr
    assert a.stdout == b.stdout and len(a.stdout) > 100
    assert a.stdout.split()[-2:] == ["True", "True"], a.stdout  # the final checkpoint's actor, moved from the start

    # An older version's model.json (no eval_seed: its env was reset at --seed, training env 0's episodes) is not
    # shown as this evaluation "at save time", though its seed and episodes match.
    with open(os.path.join(run_dir, "model.json"), "w") as f:
        json.dump({k: v for k, v in saved.items() if k != "eval_seed"}, f)
    p = run(script, "--eval-model", model, "--n-eval-episodes", "3")
    assert p.returncode == 0 and f" {key}=" in p.stdout and "(at save time" not in p.stdout, p.stdout + p.stderr


@pytest.mark.parametrize("script", SCRIPTS)
def test_network_sizes_reach_the_run_and_the_saved_model(run, tmp_path, script):
    """--critic-width/--critic-depth/--policy-width/--policy-depth shape the networks that train, and
    --eval-model rebuilds those shapes from config.json. Defects it fails on: a size flag not passed to
    build_models in train() (the checkpoint's shapes are the defaults'), or model_like reading the defaults."""
    sizes = ["--critic-width", "24", "--critic-depth", "3", "--policy-width", "16", "--policy-depth", "1"]
    p = run(script, *TINY[script], "--save-model", "--n-eval-episodes", "1", *sizes)
    assert p.returncode == 0, p.stderr
    run_dir = only_run(tmp_path)
    arrays = pickle.load(open(os.path.join(run_dir, "checkpoint.ckpt"), "rb"))["arrays"]
    shapes = [tuple(a.shape) for a in arrays]
    assert any(len(s) == 2 and s[0] == 16 for s in shapes) and (16, 16) not in shapes  # one hidden layer of 16
    assert shapes.count((24, 24)) == 8  # the critic's two middle layers, in it, its target and its Adam's moments
    p = run(script, "--eval-model", os.path.join(run_dir, "model.eqx"), "--n-eval-episodes", "1")
    assert p.returncode == 0, p.stderr


@pytest.mark.parametrize("script", ["ppgi_her.py", "ppgi.py"])
def test_capture_video_writes_an_mp4_per_evaluation_headless(run, tmp_path, script):
    p = run(script, *TINY[script], "--capture-video")
    assert p.returncode == 0, p.stderr
    videos = glob.glob(os.path.join(only_run(tmp_path), "videos", "eval_*.mp4"))
    evals = [r for r in rows(only_run(tmp_path)) if r["eval/episodic_return"] != ""]
    assert len(videos) == len(evals) >= 1
    assert all(os.path.getsize(v) > 1000 for v in videos)
    import imageio  # noqa: PLC0415

    frame = imageio.v2.get_reader(videos[0]).get_data(0)
    assert frame.ndim == 3 and frame.std() > 1  # a picture, not a blank


@pytest.mark.parametrize("script", ["ppgi_her.py", "ppgi.py"])
def test_track_logs_to_weights_and_biases(run, tmp_path, script):
    """A stand-in `wandb` module records what the script asks of W&B (no network here)."""
    fake = tmp_path / "fake"
    fake.mkdir()
    (fake / "wandb.py").write_text(
        "import json, os\n"
        "def init(**kw):\n"
        "    json.dump(kw, open(os.environ['WANDB_RECORD'], 'w'))\n"
        "def finish():\n"
        "    open(os.environ['WANDB_RECORD'] + '.finished', 'w').close()\n"
    )
    record = tmp_path / "wandb.json"
    p = run(script, *TINY[script], "--track", env={"PYTHONPATH": str(fake), "WANDB_RECORD": str(record)})
    assert p.returncode == 0, p.stderr
    kw = json.load(open(record))
    assert kw["project"] == "ppgi" and kw["sync_tensorboard"] and kw["name"] == os.path.basename(only_run(tmp_path))
    assert kw["config"]["seed"] == 1 and os.path.exists(f"{record}.finished")


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_replay_buffer_size_is_reported_at_start(run, tmp_path, script):
    p = run(script, *TINY[script], "--buffer-size", "5000")
    assert p.returncode == 0, p.stderr
    line = next(ln for ln in p.stderr.splitlines() if ln.startswith("replay buffer: "))
    if script == "ppgi_her.py":  # FetchPush: 100 episodes of 50 steps; obs 25, goal 3, action 4
        assert (
            line == f"replay buffer: {100 * (51 * 25 + 51 * 3 + 50 * 3 + 50 * 4 + 50) * 4 / 2**20:.1f} MiB "
            "for 100 episodes (5000 transitions)"
        )
    else:  # Hopper: obs 11, action 3: obs, action, reward, next obs, terminated
        assert line == f"replay buffer: {5000 * (11 + 3 + 1 + 11 + 1) * 4 / 2**20:.1f} MiB for 5000 transitions"


# ---------------------------------------------------------------- bad input around runs and checkpoints
def folder_digest(path):
    """Every file under `path` and its bytes: what an error must leave untouched."""
    return {
        os.path.relpath(f, path): hashlib.sha256(open(f, "rb").read()).hexdigest()
        for f in glob.glob(os.path.join(path, "**"), recursive=True)
        if os.path.isfile(f)
    }


def interrupted_run(script, cwd):
    """A run stopped by SIGINT after two rows: its folder, with a checkpoint to resume."""
    cwd.mkdir(exist_ok=True)
    proc = start(script, LONG[script], cwd)
    wait_for_rows(cwd, 2, proc)
    os.killpg(proc.pid, signal.SIGINT)
    proc.communicate(timeout=120)
    assert proc.returncode == 130
    return only_run(cwd)


@pytest.fixture(scope="module")
def stopped(tmp_path_factory):
    """One interrupted run of each script, shared by the table below (which must leave them as they are)."""
    base = tmp_path_factory.mktemp("stopped")
    return {s: interrupted_run(s, base / s[:-3]) for s in SCRIPTS}


# (what is tried, how it is set up, the message's key part). Every case: exit 2, exactly one stderr line
# "<script>: error: ...", and every file of every run folder byte for byte as before.
RESUME_CASES = [
    ("a run folder that does not exist", "missing", "no run folder"),
    ("another flag beside --resume", "extra", "its own config.json (--total-timesteps may extend it); drop --seed"),
    ("a folder without config.json", "noconfig", "is missing or is not the config of a"),
    ("a run with no checkpoint yet", "nockpt", "nothing to resume (see --checkpoint-every)"),
    ("a truncated checkpoint", "truncated", "it is truncated or not a checkpoint"),
    ("a run without its progress.csv", "nocsv", "progress.csv is missing or shorter than its checkpoint"),
    (
        "a progress.csv cut short of its checkpoint",
        "shortcsv",
        "progress.csv is missing or shorter than its checkpoint",
    ),
    ("a checkpoint file of garbage", "garbage", "it is truncated or not a checkpoint"),
    ("another script's run folder", "otherscript", "is missing or is not the config of a"),
    ("another script's checkpoint in this run", "otherckpt", "was written by"),
    ("the checkpoint of a run with another config", "otherconfig", "is another run's checkpoint: its"),
    ("a --total-timesteps that does not extend the run", "shorter", "does not extend"),
]


@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.parametrize("what,case,message", RESUME_CASES, ids=[c[1] for c in RESUME_CASES])
def test_bad_resume_gets_one_line_and_loses_nothing(stopped, cli, tmp_path, script, what, case, message):
    src = stopped[script]
    work = tmp_path / "runs" / os.path.basename(src)
    shutil.copytree(src, work)
    ckpt = work / "checkpoint.ckpt"
    other = SCRIPTS[(SCRIPTS.index(script) + 1) % 3]
    args = ["--resume", str(work)]
    if case == "missing":
        args = ["--resume", str(tmp_path / "runs" / "nope")]
    elif case == "extra":
        args += ["--seed", "3"]
    elif case == "noconfig":
        os.remove(work / "config.json")
    elif case == "nockpt":
        os.remove(ckpt)
    elif case == "truncated":
        data = open(ckpt, "rb").read()
        open(ckpt, "wb").write(data[: len(data) // 2])
    elif case == "nocsv":
        os.remove(work / "progress.csv")
    elif case == "shortcsv":  # as a power cut could leave it: os.truncate would pad it back with NUL bytes
        os.truncate(work / "progress.csv", 10)
    elif case == "garbage":
        open(ckpt, "wb").write(os.urandom(5000))
    elif case == "otherscript":
        shutil.rmtree(work)
        shutil.copytree(stopped[other], work)
    elif case == "otherckpt":
        shutil.copy(os.path.join(stopped[other], "checkpoint.ckpt"), ckpt)
    elif case == "shorter":  # one round: the run is past it
        args += ["--total-timesteps", "100" if script == "ppgi_her.py" else "200"]
    elif case == "otherconfig":
        cfg = json.load(open(work / "config.json"))
        cfg["seed"] = 7
        json.dump(cfg, open(work / "config.json", "w"))
    before, before_src = folder_digest(tmp_path / "runs"), folder_digest(src)
    code, err = cli(script, *args)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith(f"{script}: error: ") and message in lines[0], err
    assert folder_digest(tmp_path / "runs") == before and folder_digest(src) == before_src


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_checkpoint_that_does_not_fit_the_networks_is_refused_and_nothing_is_lost(stopped, tmp_path, script):
    """A checkpoint written by a version with other networks or optimiser states, its config.json alike, is found
    out only once train() has built them. Refused, the run folder stays as it was: config.json keeps its budget
    although --total-timesteps asked for more."""
    work = tmp_path / "runs" / os.path.basename(stopped[script])
    shutil.copytree(stopped[script], work)
    state = pickle.load(open(work / "checkpoint.ckpt", "rb"))
    pickle.dump(state | dict(arrays=state["arrays"][:-1]), open(work / "checkpoint.ckpt", "wb"))
    before = folder_digest(tmp_path / "runs")
    p = run_script(script, ["--resume", str(work), "--total-timesteps", "100000"], tmp_path)
    error = f"{script}: error: the checkpoint's arrays do not fit this run's networks and buffer"
    assert p.returncode == 2 and p.stderr.strip().splitlines()[-1] == error, p.stderr
    assert folder_digest(tmp_path / "runs") == before


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_buffer_too_large_for_memory_is_one_line_and_no_run_folder(tmp_path, script):
    """The replay buffer is allocated in full at the start (numpy's on the host, JAX's on the device): one too large
    for the machine is one line, exit code 2, and no run folder (config.json is written once the run has its memory)."""
    p = run_script(script, [*TINY[script], "--buffer-size", str(10**14)], tmp_path)  # past any address space
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2 and len(lines) == 1, p.stderr
    assert lines[0].startswith(f"{script}: error: out of memory: ") and "--buffer-size" in lines[0], p.stderr
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_buffer_larger_than_the_free_memory_is_refused_before_it_is_allocated(tmp_path, script):
    """A buffer within the address space but past the memory free: numpy's zeros (ppgi_her.py's) are backed lazily,
    so it would be allocated and the run killed hours later, without a word, as the buffer fills; XLA's (the others')
    are written at once, and the kernel's OOM killer would end the run there, as silently. It is refused at the
    start: one line giving its size, exit code 2, no run folder. The script runs in a fresh process, as from the
    command line, with the free memory set to 1 MiB rather than the machine's."""
    module = importlib.import_module(script[:-3])
    if sys.platform.startswith("linux"):
        assert module.free_memory() > 2**20  # MemAvailable is read: the check is on where it matters
    argv = [script, *TINY[script], "--buffer-size", "100000"]
    code = f"import sys; sys.argv = {argv!r}; import {script[:-3]} as m; m.free_memory = lambda: 2**20; m.main()"
    env = os.environ | {"PYTHONPATH": ROOT}
    p = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2 and len(lines) == 1, p.stderr
    want = (
        rf"{script}: error: out of memory: the replay buffer needs [\d,]+ MiB, 1 MiB are free \(--buffer-size sets it\)"
    )
    assert re.fullmatch(want, lines[0]), p.stderr
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_saved_leaf_is_freed_before_its_device_copy_is_made(script, monkeypatch):
    """A buffer saved to its filled rows is padded on the host, then copied to the device: the saved rows are freed
    in between, or a resumed JAX buffer would hold them three times (saved, padded, on the device) at its peak."""
    import jax.numpy as jnp

    m = importlib.import_module(script[:-3])
    arrays = [np.arange(3, dtype=np.float32)]
    saved, freed = weakref.ref(arrays[0]), []

    class Jnp:  # jnp, whose asarray first notes whether the saved rows are gone
        def __getattr__(self, name):
            return getattr(jnp, name)

        def asarray(self, x):
            freed.append(saved() is None)
            return jnp.asarray(x)

    monkeypatch.setattr(m, "jnp", Jnp())
    (placed,) = m.put_arrays(arrays, (jnp.zeros(6, jnp.float32),))
    assert freed == [True] and placed.tolist() == [0, 1, 2, 0, 0, 0] and arrays == []


@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.skipif(importlib.import_module("jax").default_backend() != "cpu", reason="a GPU's memory is XLA's")
def test_a_resumed_buffer_of_jax_arrays_counts_twice_against_the_free_memory(tmp_path, script, monkeypatch):
    """Resumed, the checkpoint's copy of a buffer of JAX arrays (ppgi.py's, XLA's memory written at once) is put
    beside the one allocated before that is dropped; numpy's (ppgi_her.py's) takes no second backing."""
    import jax.numpy as jnp

    m = importlib.import_module(script[:-3])
    mib = 2**20
    monkeypatch.setattr(m, "free_memory", lambda: 6 * mib)
    as_jax, as_numpy = (
        (lambda n: (jnp.zeros((n, mib // 4), jnp.float32),)),
        lambda n: (np.zeros((n, mib // 4), np.float32),),
    )
    fresh = m.Run(m.Args(), str(tmp_path / "fresh"))
    resumed = m.Run(m.Args(), str(tmp_path / "resumed"), dict(global_step=1, columns=None))
    assert fresh.allocate(as_jax, 4)[0].shape == (4, mib // 4)
    assert resumed.allocate(as_numpy, 4)[0].shape == (4, mib // 4)
    with pytest.raises(m.UsageError, match=r"^out of memory: the replay buffer needs 8 MiB \(resumed: with the che"):
        resumed.allocate(as_jax, 4)


GIB = 2**30
V1, V2 = "36 32 0:33 {} {}/v1 rw - cgroup cgroup rw,memory", "42 32 0:39 {} {}/v2 rw - cgroup2 cgroup2 rw"
STAT = lambda inactive, active=0, v="": f"anon 5\n{v}inactive_file {inactive}\n{v}active_file {active}"
CGROUP_CASES = [  # /proc/self/cgroup, /proc/self/mountinfo (its mount roots), the files under the mounts, bytes free
    ("none", [], [], {}, 8 * GIB),
    (
        "v2",
        ["0::/job/step"],
        [V2.format("/", "{}")],
        {"v2/job/memory.max": 4 * GIB, "v2/job/memory.current": 3 * GIB},
        GIB,
    ),
    (
        "v2 page cache",  # reclaimed before the OOM killer: it counts as free
        ["0::/job"],
        [V2.format("/", "{}")],
        {"v2/job/memory.max": 4 * GIB, "v2/job/memory.current": 3 * GIB, "v2/job/memory.stat": STAT(GIB, GIB // 2)},
        GIB * 5 // 2,
    ),
    (
        "v2 unlimited",
        ["0::/job"],
        [V2.format("/", "{}")],
        {"v2/job/memory.max": "max", "v2/job/memory.current": 1},
        8 * GIB,
    ),
    (
        "v2 above",  # a parent's limit binds its children
        ["0::/a/b"],
        [V2.format("/", "{}")],
        {
            "v2/a/memory.max": 2 * GIB,
            "v2/a/memory.current": GIB,
            "v2/a/b/memory.max": "max",
            "v2/a/b/memory.current": 1,
        },
        GIB,
    ),
    (
        "v2 outside",  # in another cgroup namespace's tree: the mount's root is no cgroup of this process
        ["0::/../x"],
        [V2.format("/", "{}")],
        {"v2/memory.max": GIB, "v2/memory.current": 0},
        8 * GIB,
    ),
    (
        "v1 docker",  # the container's own cgroup is mounted at the root: /proc/self/cgroup names it in full
        ["4:memory:/docker/abc"],
        [V1.format("/docker/abc", "{}")],
        {
            "v1/memory.limit_in_bytes": 3 * GIB,
            "v1/memory.usage_in_bytes": GIB,
            "v1/memory.stat": STAT(GIB, 0, "total_"),
            "v1/docker/abc/memory.limit_in_bytes": 1,  # a cgroup of that name inside it holds another process
            "v1/docker/abc/memory.usage_in_bytes": 0,
        },
        3 * GIB,
    ),
    (
        "v1 use_hierarchy 0",  # older kernels: a parent without it neither counts nor limits its children
        ["4:memory:/a/b"],
        [V1.format("/", "{}")],
        {"v1/a/memory.limit_in_bytes": GIB, "v1/a/memory.usage_in_bytes": GIB // 2, "v1/a/memory.use_hierarchy": 0}
        | {"v1/a/b/memory.limit_in_bytes": 3 * GIB, "v1/a/b/memory.usage_in_bytes": GIB},
        2 * GIB,
    ),
    (
        "hybrid",  # a v1 memory controller beside a v2 tree without one; another controller's path is not memory's
        ["9:cpu,cpuacct:/cpu", "4:memory:/job", "0::/user.slice"],
        [V1.format("/", "{}"), V2.format("/", "{}")],
        {"v1/job/memory.limit_in_bytes": 6 * GIB, "v1/job/memory.usage_in_bytes": GIB}
        | {
            "v1/cpu/memory.limit_in_bytes": 1,
            "v1/cpu/memory.usage_in_bytes": 0,
            "v1/memory.limit_in_bytes": 2**63 - 4096,
        },
        5 * GIB,
    ),
    ("host's is less", ["0::/"], [V2.format("/", "{}")], {"v2/memory.max": 64 * GIB, "v2/memory.current": 0}, 8 * GIB),
]


@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.parametrize("case,cgroup,mounts,files,free", CGROUP_CASES, ids=[c[0] for c in CGROUP_CASES])
def test_the_free_memory_is_the_hosts_or_less_where_a_cgroup_limit_leaves_less(
    tmp_path, script, case, cgroup, mounts, files, free
):
    """A container's or a Slurm job's memory limit kills a buffer past it as silently as the host's memory would."""
    module = importlib.import_module(script[:-3])
    proc, cg = tmp_path / "proc", tmp_path / "cg"
    (proc / "self").mkdir(parents=True)
    (proc / "meminfo").write_text(f"MemTotal: {32 * GIB // 1024} kB\nMemAvailable: {8 * GIB // 1024} kB\n")
    (proc / "self/cgroup").write_text("".join(f"{line}\n" for line in cgroup))
    (proc / "self/mountinfo").write_text("".join(f"{line.format(cg)}\n" for line in mounts))
    for name, value in files.items():
        (cg / name).parent.mkdir(parents=True, exist_ok=True)
        (cg / name).write_text(f"{value}\n")
    assert module.free_memory(str(proc)) == free
    assert module.free_memory(str(tmp_path / "none")) is None  # not Linux


@pytest.mark.parametrize("script", SCRIPTS)
def test_an_unwritable_run_folder_is_one_line_and_nothing_is_lost(tmp_path, script):
    (tmp_path / "runs").write_text("a file where the runs folder should be")
    p = run_script(script, TINY[script], tmp_path)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip() and not ln.startswith("replay buffer")]
    assert p.returncode == 2 and len(lines) == 1 and "cannot create run folder runs/" in lines[0], p.stderr
    assert (tmp_path / "runs").read_text() == "a file where the runs folder should be"


@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.parametrize(
    "args,message",
    [
        (["--checkpoint-every", "-1"], "--checkpoint-every must be >= 0, got -1"),
        (["--track"], "--track needs Weights & Biases: pip install wandb"),
    ],
)
def test_bad_reliability_flags_get_one_line(cli, tmp_path, script, args, message):
    if "--track" in args and importlib.util.find_spec("wandb"):
        pytest.skip("wandb is installed here")
    code, err = cli(script, *TINY[script], *args)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and lines == [f"{script}: error: {message}"], err
    assert not os.path.exists(tmp_path / "runs")


def copied(run_dir, cwd):
    """A shared run folder copied into cwd/runs, for a test that changes it."""
    return shutil.copytree(run_dir, os.path.join(cwd, "runs", os.path.basename(run_dir)))


def test_a_run_logged_with_fewer_columns_resumes_with_its_own(run, tmp_path, shared_run):
    """A run begun by an older script, which logged fewer columns (before charts/lifted, say), resumes under today's
    and keeps its own columns. Defect it fails on: the CSV writer refusing the new keys (a traceback, exit 1)."""
    run_dir = copied(shared_run("ppgi_her.py", *TINY["ppgi_her.py"]), tmp_path)
    path, ckpt = os.path.join(run_dir, "progress.csv"), os.path.join(run_dir, "checkpoint.ckpt")
    with open(path, newline="") as f:
        old = [{k: v for k, v in r.items() if k != "charts/lifted"} for r in csv.DictReader(f)]
    with open(path, "w", newline="") as f:  # the run as the older script wrote it
        writer = csv.DictWriter(f, list(old[0]))
        writer.writeheader()
        writer.writerows(old)
    with open(ckpt, "rb") as f:
        saved = pickle.load(f)
    saved |= dict(columns=list(old[0]), progress_bytes=os.path.getsize(path))
    with open(ckpt, "wb") as f:
        pickle.dump(saved, f)
    p = run("ppgi_her.py", "--resume", os.path.relpath(run_dir, tmp_path), "--total-timesteps", "500")
    assert p.returncode == 0, p.stderr
    with open(path, newline="") as f:
        resumed = list(csv.DictReader(f))
    assert [int(r["global_step"]) for r in resumed] == [100, 200, 300, 400, 500] and list(resumed[-1]) == list(old[0])


def test_a_checkpoint_holding_whole_env_states_resumes_as_one_holding_their_rngs(run, tmp_path, shared_run):
    """ppgi_her.py's checkpoints hold each env's RNG state (every cycle begins with a reset); those of older versions
    held each env's whole state, and the one in-process evaluation env's as `eval_envs`. Both resume to the same
    rows. Defect it fails on: the older form handed to the RNG setter (a ValueError traceback)."""
    new = copied(shared_run("ppgi_her.py", *TINY["ppgi_her.py"]), tmp_path)
    old = os.path.join(tmp_path, "runs", "older")
    shutil.copytree(new, old)
    ckpt = os.path.join(old, "checkpoint.ckpt")
    with open(ckpt, "rb") as f:
        saved = pickle.load(f)
    whole = lambda rng: dict(data=None, elapsed=0, rng=rng)  # the older form (its MjData is not read)
    host = saved["host"]
    host |= dict(envs=[whole(r) for r in host["envs"]], eval_envs=[whole(host.pop("eval_env"))])
    with open(ckpt, "wb") as f:
        pickle.dump(saved, f)
    for d in (new, old):
        p = run("ppgi_her.py", "--resume", os.path.relpath(d, tmp_path), "--total-timesteps", "500")
        assert p.returncode == 0, p.stderr
    assert rows(old) == rows(new) and len(rows(new)) == 5
