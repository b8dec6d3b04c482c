"""Shared test helpers: the scripts live at the repository root and are imported as modules."""

import atexit
import glob
import hashlib
import importlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import warnings

import pytest
from filelock import FileLock

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

# One JAX compilation cache for the whole session, every pytest-xdist worker and every script a test starts: the
# same kernels at the same shapes compile once (a tiny run takes ~4 s instead of ~13 s here). The main pytest
# process makes it before the workers start, and they inherit it; a directory per worker would share nothing, as
# JAX's cache key depends on the directory. A size limit turns on JAX's file lock (it needs `filelock`), so no
# process reads an entry another is still writing. Tests that count compilations switch it off.
if "PPGI_TESTS_JAX_CACHE" not in os.environ:
    os.environ["PPGI_TESTS_JAX_CACHE"] = tempfile.mkdtemp(prefix="ppgi-jax-cache-")
    atexit.register(shutil.rmtree, os.environ["PPGI_TESTS_JAX_CACHE"], ignore_errors=True)
os.environ.update(
    JAX_COMPILATION_CACHE_DIR=os.environ["PPGI_TESTS_JAX_CACHE"],
    JAX_COMPILATION_CACHE_MAX_SIZE=str(8 << 30),
    JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
    JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
)
NO_CACHE = {"JAX_ENABLE_COMPILATION_CACHE": "false"}

TINY = {  # a few seconds of training per run, every phase exercised
    "ppgi_her.py": """--env-id FetchPush-v4 --total-timesteps 300 --episodes-per-cycle 2 --num-envs 2
        --cycles-per-epoch 2 --critic-iters 3 --pi-iters 3 --v-iters 3 --batch-size 32 --n-eval-episodes 2""".split(),
    "ppgi.py": """--env-id Hopper-v5 --total-timesteps 600 --steps-per-epoch 200 --num-envs 2 --critic-iters 20
        --pi-iters 3 --v-iters 3 --policy-batch-size 64 --n-eval-episodes 1 --eval-every 2""".split(),
}
TINY["ppgi_cv.py"] = TINY["ppgi.py"]


def run_script(script, args, cwd, timeout=600, env=None):
    """Run a top-level script as a user would; returns the CompletedProcess."""
    path = script if os.path.isabs(script) else os.path.join(ROOT, script)
    return subprocess.run(
        [sys.executable, path, *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, **(env or {})},
    )


@pytest.fixture(scope="session")
def shared_run(tmp_path_factory, worker_id):
    """shared_run(script, *args): the run folder of `python SCRIPT ARGS...`, made once for the whole session, both
    pytest-xdist workers included, for the runs that several tests make with the same flags. Tests only read it
    (one that changes a run copies it first)."""
    root = tmp_path_factory.getbasetemp() if worker_id == "master" else tmp_path_factory.getbasetemp().parent

    def get(script, *args):
        cwd = root / f"shared-{hashlib.sha1(json.dumps([script, *args]).encode()).hexdigest()[:16]}"
        with FileLock(f"{cwd}.lock"):  # the other worker, wanting the same run, waits for this one
            if not (cwd / "done").exists():
                shutil.rmtree(cwd, ignore_errors=True)
                cwd.mkdir()
                p = run_script(script, list(args), cwd)
                assert p.returncode == 0, p.stderr
                (cwd / "done").touch()
        (run_dir,) = glob.glob(os.path.join(cwd, "runs", "*"))
        return run_dir

    return get


@pytest.fixture
def run(tmp_path):
    return lambda script, *args, **kw: run_script(script, list(args), kw.pop("cwd", tmp_path), **kw)


@pytest.fixture
def cli(tmp_path, monkeypatch, capfd):
    """A script's main() in this process, as `python SCRIPT ARGS...` in tmp_path would run it: returns (exit code,
    stderr). For input that is refused before anything runs, this is the process without its start-up cost.
    stderr is read at file descriptor 2 (what C code and child processes write too), and every warning raised
    is added to it as Python would print it: pytest's own warning capture would otherwise swallow them."""

    def call(script, *args):
        module = importlib.import_module(script[:-3])
        monkeypatch.chdir(tmp_path)
        monkeypatch.setattr(sys, "argv", [script, *args])
        capfd.readouterr()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                module.main()
                code = 0
            except SystemExit as e:
                code = e.code
        shown = "".join(warnings.formatwarning(w.message, w.category, w.filename, w.lineno) for w in caught)
        return code, capfd.readouterr().err + shown

    return call


def assert_runs_copied_alone(script, args, tmp_path):
    """The script copied alone into an empty folder runs there and writes its run folder."""
    lone = tmp_path / "elsewhere"
    lone.mkdir()
    shutil.copy(os.path.join(ROOT, script), lone)
    p = run_script(str(lone / script), args, lone)
    assert p.returncode == 0, p.stderr
    assert os.listdir(lone / "runs")


def assert_one_line_error(code, stderr, script, message, tmp_path):
    """Bad input: exit code 2, one stderr line naming the script and the problem, nothing written."""
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert code == 2, stderr
    assert len(lines) == 1 and lines[0].startswith(f"{script}: error: ") and message in lines[0], stderr
    assert not os.path.exists(tmp_path / "runs")


def assert_refused_by_the_parser(code, stderr, tmp_path):
    """Input tyro's parser refuses: its own message (a box, several lines), exit code 2, no traceback,
    nothing written."""
    assert code == 2 and "Traceback" not in stderr and stderr.strip(), stderr
    assert not os.path.exists(tmp_path / "runs")
