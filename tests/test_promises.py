"""README promises about runs, each checked where it can fail: TensorBoard purged past the checkpoint on resume,
a second SIGINT at once, and quietly while the logs close, the NaN guard on observations in every script, the W&B
run continued on resume, the --num-envs default, --total-timesteps in whole rounds, and a kill at any moment of a
checkpoint write.

Defects these fail on (each a one-line change to a copy): `purge_step` not passed to SummaryWriter; the second
signal handled like the first; the signal handlers put in after the logs open (given back before they close);
`"observations"` left out of check_finite's names; W&B's `id=` or `resume=` dropped; num_envs defaulting to the
CPU count; total_timesteps not rounded; write_atomic writing in place."""

import glob
import importlib
import json
import os
import pickle
import signal
import struct
import subprocess
import sys
import time

import pytest
from conftest import ROOT, TINY, run_script
from test_reliability import LONG, only_run, rows, start, wait_for_rows

import ppgi
import ppgi_her


@pytest.fixture
def her_curve(shared_run):
    """The uninterrupted LONG run of ppgi_her.py (checkpoints change nothing learned: one curve for all)."""
    return rows(shared_run("ppgi_her.py", *LONG["ppgi_her.py"]))


# ---------------------------------------------------------------- TensorBoard on resume
def tensorboard_steps(run_dir, tag):
    """The steps of `tag` as TensorBoard shows them: a SessionLog START at step s drops what came before at s+."""
    from tensorboardX.proto import event_pb2  # noqa: PLC0415

    steps, purges = [], []
    for path in sorted(glob.glob(os.path.join(run_dir, "events.out.tfevents.*"))):
        data, i = open(path, "rb").read(), 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i : i + 8])
            ev = event_pb2.Event.FromString(data[i + 12 : i + 12 + n])
            i += 12 + n + 4
            if ev.HasField("session_log") and ev.session_log.status == event_pb2.SessionLog.START:
                purges.append(ev.step)
                steps = [s for s in steps if s < ev.step]
            steps += [ev.step for v in ev.summary.value if v.tag == tag]
    return steps, purges


def written_steps(run_dir):
    """The charts/nu steps in the event file so far (a record still being written is no step yet)."""
    from google.protobuf.message import DecodeError  # noqa: PLC0415

    try:
        return tensorboard_steps(run_dir, "charts/nu")[0]
    except (struct.error, DecodeError, OSError):  # a partial record at the end, or no event file yet
        return []


def test_resume_after_sigkill_purges_tensorboard_past_the_checkpoint(tmp_path, her_curve):
    script, extra, expected = "ppgi_her.py", ["--checkpoint-every", "4"], her_curve  # checkpoints at step 800
    cwd = tmp_path / "killed"
    cwd.mkdir()
    proc = start(script, [*LONG[script], *extra], cwd)
    wait_for_rows(cwd, 10, proc)  # rows past the checkpoint of step 800, logged to TensorBoard too
    run_dir = only_run(cwd)
    while proc.poll() is None and max(written_steps(run_dir), default=0) <= 800:  # its writer thread may lag
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate()
    before, _ = tensorboard_steps(run_dir, "charts/nu")
    assert max(before) > 800
    p = run_script(script, ["--resume", os.path.relpath(run_dir, cwd)], cwd)
    assert p.returncode == 0, p.stderr
    assert rows(run_dir) == expected
    steps, purges = tensorboard_steps(run_dir, "charts/nu")
    assert purges == [801] and steps == [int(r["global_step"]) for r in expected]  # each step once


# ---------------------------------------------------------------- a second SIGINT
def test_a_second_sigint_stops_at_once_and_keeps_the_last_checkpoint(tmp_path):
    # long rounds (30k critic steps an epoch, seconds): both signals land inside one round
    args = [*TINY["ppgi.py"], "--total-timesteps", "4000", "--critic-iters", "30000", "--checkpoint-every", "1"]
    proc = start("ppgi.py", args, tmp_path)
    wait_for_rows(tmp_path, 1, proc)
    ckpt = os.path.join(only_run(tmp_path), "checkpoint.ckpt")
    while not os.path.exists(ckpt):  # the first epoch's checkpoint follows its row: on a slow machine, seconds later
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    time.sleep(0.2)  # into the next round
    os.killpg(proc.pid, signal.SIGINT)
    time.sleep(0.2)
    t = time.time()
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and time.time() - t < 5 and "Traceback" not in err, err
    assert err.strip().splitlines()[-1] == "ppgi.py: second SIGINT: stopped at once; the last checkpoint is kept"
    run_dir = only_run(tmp_path)
    logged = [int(r["global_step"]) for r in rows(run_dir)]
    assert len(logged) < 20  # stopped inside the run, not at its end
    saved = pickle.load(open(ckpt, "rb"))  # the kept checkpoint, whole
    assert saved["global_step"] in logged


def test_a_second_sigint_while_the_stopped_run_exits_is_quiet(tmp_path):
    """The first SIGINT ends the run at a checkpoint; a second one during the exit's clean-up adds nothing."""
    proc = start("ppgi.py", [*TINY["ppgi.py"], "--total-timesteps", "4000"], tmp_path)
    wait_for_rows(tmp_path, 2, proc)
    os.killpg(proc.pid, signal.SIGINT)
    for line in proc.stderr:  # the stop's own line, then the exit begins
        if "checkpoint written; resume with" in line:
            break
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err and "Exception ignored" not in err, err


@pytest.mark.parametrize("script", ["ppgi.py", "ppgi_cv.py", "ppgi_her.py"])
def test_the_run_closes_its_logs_before_it_gives_back_the_signal_handlers(script, tmp_path, monkeypatch):
    """Its handlers stay in while TensorBoard, the CSV and the bar close, so a Ctrl-C then cannot raise there."""
    module = importlib.import_module(script[:-3])
    monkeypatch.chdir(tmp_path)
    seen, before = [], signal.getsignal(signal.SIGINT)
    with module.Run(module.check_args(module.Args()), str(tmp_path / "run")) as run:
        run.begin(1000, None)
        close = run.writer.close  # the first of the logs to open, so the last to close
        monkeypatch.setattr(run.writer, "close", lambda: (seen.append(signal.getsignal(signal.SIGINT)), close()))
    assert seen == [run.on_signal] and signal.getsignal(signal.SIGINT) is before


# ---------------------------------------------------------------- the NaN guard on observations
NAN_CV = ["--env-id", "nan_env:NaNHopper-v0", "--total-timesteps", "4000", "--steps-per-epoch", "400"]
NAN_CV += ["--num-envs", "2", "--critic-iters", "20", "--pi-iters", "3", "--v-iters", "3"]
NAN_CV += ["--policy-batch-size", "64", "--n-eval-episodes", "1", "--checkpoint-every", "1"]

# ppgi_her.py takes Fetch tasks only: its env is patched in place, in a process that then runs main()
NAN_HER = f"""
import sys
sys.path.insert(0, {ROOT!r})
import numpy as np, gymnasium as gym, ppgi_her as m

class NaNAfter(gym.Wrapper):  # observations turn to NaN after 120 steps of each env process
    steps = 0
    def step(self, a):
        o, r, te, tr, info = self.env.step(a)
        NaNAfter.steps += 1
        if NaNAfter.steps > 120:
            o = dict(o, observation=o["observation"] * np.nan)
        return o, r, te, tr, info

make_env = m.make_env
m.make_env = lambda env_id, render=False: lambda: m.Resumable(NaNAfter(make_env(env_id, render)().env))
sys.argv = ["ppgi_her.py", *sys.argv[1:]]
m.main()
"""


@pytest.mark.parametrize("script", ["ppgi_cv.py", "ppgi_her.py"])
def test_nan_in_an_observation_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, script):
    if script == "ppgi_her.py":  # 2 envs, 100 steps a cycle: env step 121 falls in cycle 2 (steps 200-300)
        cmd = [sys.executable, "-c", NAN_HER, *TINY[script], "--total-timesteps", "600", "--checkpoint-every", "1"]
        p = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
        at, ckpt = "at step 300 (cycle 2)", 200
    else:
        env = {"PYTHONPATH": os.path.join(ROOT, "tests")}
        p = run_script(script, NAN_CV, tmp_path, env=env)
        at, ckpt = "at step 800 (epoch 1)", 400
    run_dir = os.path.relpath(only_run(tmp_path), tmp_path)
    assert p.returncode == 1, p.stderr
    round_ = at.split("(")[1].split()[0]
    assert p.stderr.strip().splitlines()[-1] == (
        f"{script}: error: NaN or inf in the observations {at}; stopped, nothing saved from this {round_}; "
        f"the last good checkpoint is {run_dir}/checkpoint.ckpt (step {ckpt})"
    )
    assert int(rows(tmp_path / run_dir)[-1]["global_step"]) == ckpt  # the bad round is not logged


# ---------------------------------------------------------------- W&B on resume
def test_track_continues_the_same_wandb_run_on_resume(tmp_path):
    fake = tmp_path / "fake"
    fake.mkdir()
    (fake / "wandb.py").write_text(  # a stand-in `wandb`: records each init (no network here)
        "import json, os\n"
        "def init(**kw):\n"
        "    open(os.environ['WANDB_RECORD'], 'a').write(json.dumps(kw) + '\\n')\n"
        "def finish():\n"
        "    pass\n"
    )
    env = {"PYTHONPATH": str(fake), "WANDB_RECORD": str(tmp_path / "wandb.jsonl")}
    cwd = tmp_path / "run"
    cwd.mkdir()
    proc = subprocess.Popen(
        [sys.executable, os.path.join(ROOT, "ppgi.py"), *LONG["ppgi.py"], "--track"],
        cwd=cwd,
        env={**os.environ, **env},
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    wait_for_rows(cwd, 2, proc)
    os.killpg(proc.pid, signal.SIGINT)
    proc.communicate(timeout=120)
    run_dir = only_run(cwd)
    p = run_script("ppgi.py", ["--resume", os.path.relpath(run_dir, cwd)], cwd, env=env)
    assert p.returncode == 0, p.stderr
    first, again = (json.loads(line) for line in open(tmp_path / "wandb.jsonl"))
    name = os.path.basename(run_dir)
    assert first["id"] == again["id"] == first["name"] == again["name"] == name
    assert first["resume"] == again["resume"] == "allow"


# ---------------------------------------------------------------- defaults and rounding
@pytest.mark.parametrize("cpus,expected", [(1, 1), (2, 2), (3, 2), (4, 4), (16, 16), (None, 1)])
def test_num_envs_defaults_to_the_largest_divisor_of_a_round_up_to_the_cpu_count(monkeypatch, cpus, expected):
    monkeypatch.setattr(os, "cpu_count", lambda: cpus)
    assert ppgi.resolve_args(ppgi.Args(env_id="Hopper-v5")).num_envs == expected  # 4000 steps an epoch
    thesis = ppgi_her.Args(env_id="FetchReach-v4", thesis_settings=True, episodes_per_cycle=50)
    assert ppgi_her.resolve_args(thesis).num_envs == {3: 2, 4: 2, 16: 10}.get(cpus, expected)  # 50 episodes
    assert ppgi_her.resolve_args(ppgi_her.Args(env_id="FetchReach-v4")).num_envs == min(expected, 2)  # 2 episodes


@pytest.mark.parametrize(
    "script,args,last",
    [("ppgi_her.py", ["--total-timesteps", "350"], 300), ("ppgi.py", ["--total-timesteps", "500"], 400)],
)
def test_total_timesteps_is_rounded_down_to_whole_rounds(tmp_path, script, args, last):
    p = run_script(script, [*TINY[script], *args], tmp_path)
    assert p.returncode == 0, p.stderr
    assert int(rows(only_run(tmp_path))[-1]["global_step"]) == last


# ---------------------------------------------------------------- a kill inside a checkpoint write
# A run whose second checkpoint write blocks at one point (signals "at <point>" on stderr, then sleeps): inside
# pickle's output (half of it written), before the temporary file's fsync, between that fsync and the rename.
BLOCKED = f"""
import os, pickle, sys, time
sys.path.insert(0, {ROOT!r})
import ppgi_her as m
point, seen = sys.argv[1], []

def block():
    print("at", point, file=sys.stderr, flush=True)
    time.sleep(600)

def dump(obj, f, protocol=None):
    data = pickle.dumps(obj, protocol=protocol)
    seen.append(1)
    if point == "inside" and len(seen) == 2:
        f.write(data[: len(data) // 2])
        f.flush()
        block()
    f.write(data)

def fsync(fd, real=os.fsync):
    if point == "fsync" and len(seen) == 2 and os.readlink(f"/proc/self/fd/{{fd}}").endswith("checkpoint.ckpt.tmp"):
        block()
    real(fd)

def replace(src, dst, real=os.replace):
    if point == "rename" and len(seen) == 2 and dst.endswith("checkpoint.ckpt"):
        block()
    real(src, dst)

m.pickle.dump, m.os.fsync, m.os.replace = dump, fsync, replace
sys.argv = ["ppgi_her.py", *sys.argv[2:]]
m.main()
"""


@pytest.mark.parametrize("point", ["inside", "fsync", "rename"])
def test_a_kill_inside_a_checkpoint_write_keeps_the_last_one_and_resumes_to_the_same_curve(tmp_path, point, her_curve):
    extra, expected = ["--checkpoint-every", "1"], her_curve
    cwd = tmp_path / "killed"
    cwd.mkdir()
    cmd = [sys.executable, "-c", BLOCKED, point, *LONG["ppgi_her.py"], *extra]
    proc = subprocess.Popen(cmd, cwd=cwd, stderr=subprocess.PIPE, text=True, start_new_session=True)
    for line in proc.stderr:
        if line.startswith("at "):
            break
    os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate()
    run_dir = only_run(cwd)
    assert os.path.isfile(os.path.join(run_dir, "checkpoint.ckpt.tmp"))  # killed mid-write, as intended
    assert int(rows(run_dir)[-1]["global_step"]) == 400  # the second checkpoint's round (epoch 1) was logged
    p = run_script("ppgi_her.py", ["--resume", os.path.relpath(run_dir, cwd)], cwd)
    assert p.returncode == 0, p.stderr
    assert "resumed at step 200" in p.stderr  # from the first checkpoint, whole
    assert rows(run_dir) == expected
