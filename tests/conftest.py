"""Shared test helpers: the scripts live at the repository root and are imported as modules."""
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def run_script(script, args, cwd, timeout=600, env=None):
    """Run a top-level script as a user would; returns the CompletedProcess."""
    path = script if os.path.isabs(script) else os.path.join(ROOT, script)
    return subprocess.run([sys.executable, path, *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, **(env or {})})


@pytest.fixture
def run(tmp_path):
    return lambda script, *args, **kw: run_script(script, list(args), kw.pop("cwd", tmp_path), **kw)
