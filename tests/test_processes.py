"""The one-line promise for bad input, checked in real processes: what a user's terminal shows, at file
descriptor 2, with the warnings, notices and child processes that an in-process call of main() cannot see.
One or more cases of each bad-input table: exit code 2 exactly, one stderr line, no traceback, nothing written.

Defects these fail on (each a one-line change to a copy): a notice printed before the checks end (the
FetchPush-v2 case); gymnasium's "Using Hopper-v5" warning let through (the Hopper case); the render check's
child writing its GL teardown noise to stderr (the EGL case); a seed that reaches the env workers (the
seed case, a 60-line traceback from them)."""

import os

import pytest
from conftest import TINY, run_script

CASES = [  # (script, args, the message's key part, extra environment)
    ("ppgi_her.py", ["--env-id", "FetchPush-v2", "--total-timesteps", "50"], "below one cycle (100 steps)", {}),
    ("ppgi_her.py", ["--seed", "-1"], "--seed must be in [0, 2^32), got -1", {}),
    ("ppgi_her.py", [*TINY["ppgi_her.py"], "--checkpoint-every", "-1"], "--checkpoint-every must be >= 0", {}),
    ("ppgi.py", ["--env-id", "Hopper"], "unknown env id 'Hopper'", {}),
    ("ppgi.py", ["--env-id", "Pendulum-v1"], "Pendulum-v1 is not a MuJoCo env", {}),
    ("ppgi.py", ["--resume", "runs/nope"], "no run folder runs/nope", {}),
    ("ppgi_cv.py", ["--eval-model", "m.eqx", "--nu", "5"], "drop --nu", {}),
    ("ppgi_cv.py", ["--critic-lr", "inf"], "--critic-lr must be positive and finite, got inf", {}),
    # EGL without a vendor library: what a machine without EGL's drivers gives the headless renderer
    (
        "ppgi.py",
        [*TINY["ppgi.py"], "--capture-video"],
        "--capture-video cannot render or encode (MUJOCO_GL=egl)",
        {"MUJOCO_GL": "egl", "__EGL_VENDOR_LIBRARY_FILENAMES": "/nonexistent/egl_vendor.json"},
    ),
]


@pytest.mark.parametrize("script,args,message,env", CASES, ids=[f"{c[0]} {' '.join(c[1][-2:])}" for c in CASES])
def test_bad_input_in_a_process_is_one_line_exit_2_and_writes_nothing(tmp_path, script, args, message, env):
    p = run_script(script, args, tmp_path, timeout=180, env=env)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2, p.stderr
    assert len(lines) == 1 and lines[0].startswith(f"{script}: error: ") and message in lines[0], p.stderr
    assert "Traceback" not in p.stderr and not p.stdout.strip()
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("script", ["ppgi_her.py", "ppgi.py"])
def test_input_the_parser_refuses_in_a_process_exits_2_without_a_traceback(tmp_path, script):
    p = run_script(script, ["--nu", "abc"], tmp_path, timeout=180)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "--nu" in p.stderr, p.stderr
    assert os.listdir(tmp_path) == []
