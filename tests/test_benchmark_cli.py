"""Every benchmark tool refuses bad command lines as the scripts do: one line on stderr and exit code 2. argparse's
own refusals (an unknown flag, a missing argument) printed its usage block before the message."""

import glob
import os
import subprocess
import sys

import pytest
from conftest import ROOT

TOOLS = sorted(
    os.path.basename(p)
    for p in glob.glob(os.path.join(ROOT, "benchmarks", "*.py"))
    if 'if __name__ == "__main__":' in open(p).read()
)


@pytest.mark.parametrize("tool", TOOLS)
def test_an_unknown_flag_is_one_line_and_exit_code_2(tool, tmp_path):
    p = subprocess.run(
        [sys.executable, os.path.join(ROOT, "benchmarks", tool), "--no-such-flag"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 2 and p.stderr.startswith(f"{tool}: error: ") and p.stderr.count("\n") == 1, p.stderr
    assert "--no-such-flag" in p.stderr or "required" in p.stderr, p.stderr


def test_the_tools_are_all_found():
    assert len(TOOLS) >= 14 and "plot_seeds.py" in TOOLS and "cli.py" not in TOOLS
