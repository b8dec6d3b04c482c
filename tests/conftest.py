"""Shared test helpers: the scripts live at the repository root and are imported as modules."""
import os
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

TINY = {  # a few seconds of training per run, every phase exercised
    "ppgi_her.py": ["--env-id", "FetchPush-v4", "--total-timesteps", "300", "--episodes-per-cycle", "2",
                    "--num-envs", "2", "--cycles-per-epoch", "2", "--critic-iters", "3", "--pi-iters", "3",
                    "--v-iters", "3", "--batch-size", "32", "--n-eval-episodes", "2"],
    "ppgi.py": ["--env-id", "Hopper-v5", "--total-timesteps", "600", "--steps-per-epoch", "200", "--num-envs", "2",
                "--critic-iters", "20", "--pi-iters", "3", "--v-iters", "3", "--policy-batch-size", "64",
                "--n-eval-episodes", "1", "--eval-every", "2"],
}
TINY["ppgi_cv.py"] = TINY["ppgi.py"]


def run_script(script, args, cwd, timeout=600, env=None):
    """Run a top-level script as a user would; returns the CompletedProcess."""
    path = script if os.path.isabs(script) else os.path.join(ROOT, script)
    return subprocess.run([sys.executable, path, *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, **(env or {})})


@pytest.fixture
def run(tmp_path):
    return lambda script, *args, **kw: run_script(script, list(args), kw.pop("cwd", tmp_path), **kw)


def assert_runs_copied_alone(script, args, tmp_path):
    """The script copied alone into an empty folder runs there and writes its run folder."""
    lone = tmp_path / "elsewhere"
    lone.mkdir()
    shutil.copy(os.path.join(ROOT, script), lone)
    p = run_script(str(lone / script), args, lone)
    assert p.returncode == 0, p.stderr
    assert os.listdir(lone / "runs")


def assert_one_line_error(p, script, message, tmp_path):
    """Bad input: a non-zero exit, one stderr line naming the script and the problem, nothing written."""
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode != 0
    assert len(lines) == 1 and lines[0].startswith(f"{script}: error: ") and message in lines[0], p.stderr
    assert not os.path.exists(tmp_path / "runs")
