"""The READMEs stay true to the scripts: every `python ppgi*.py ...` command in a code block of README.md or
benchmarks/README.md parses with the script's own parser (a renamed or removed flag, or a value it no longer
takes, fails here), each script's `--help` exits 0, and every image the READMEs show exists."""

import importlib
import os
import re
import shlex

import pytest
from conftest import ROOT, run_script

READMES = ["README.md", os.path.join("benchmarks", "README.md")]


def code_lines(path):
    """The lines of fenced and indented (4 spaces, after a blank line or another such line) code blocks."""
    lines, out, fenced, indented = open(path).read().splitlines(), [], False, False
    for i, line in enumerate(lines):
        if line.strip().startswith("```"):
            fenced = not fenced
            continue
        indented = (
            line.startswith("    ") and not line.lstrip().startswith("-") and (indented or not lines[i - 1].strip())
        )
        if fenced or indented:
            out.append(line.strip())
    return out


def commands():
    """(readme, script, argv) of each `python ppgi*.py` command, the part after the last `&&`, comments cut."""
    found = []
    for readme in READMES:
        for line in code_lines(os.path.join(ROOT, readme)):
            for part in line.split("&&"):
                m = re.search(r"python3? (ppgi\w*\.py)(.*)", part.split(" # ")[0])
                if m:
                    found.append((readme, m.group(1), shlex.split(m.group(2))))
    return found


COMMANDS = commands()


def test_the_readmes_hold_the_main_commands():
    scripts = {(readme, script) for readme, script, _ in COMMANDS}
    assert {("README.md", "ppgi_her.py"), ("README.md", "ppgi.py")} <= scripts
    assert ("README.md", "ppgi_her.py", ["--env-id", "FetchPush-v2", "--nu", "0.8"]) in COMMANDS


@pytest.mark.parametrize("readme,script,argv", COMMANDS, ids=[f"{r}: {s} {' '.join(a)}" for r, s, a in COMMANDS])
def test_each_readme_command_parses(readme, script, argv):
    module = importlib.import_module(script[:-3])
    try:
        module.tyro.cli(module.Args, args=argv, default=module.cli_defaults(argv))
    except SystemExit as e:
        pytest.fail(f"{readme}: `python {script} {' '.join(argv)}` does not parse (exit {e.code})")


@pytest.mark.parametrize("script", ["ppgi.py", "ppgi_cv.py", "ppgi_her.py"])
def test_help_exits_0(tmp_path, script):
    p = run_script(script, ["--help"], tmp_path, timeout=120)
    assert p.returncode == 0 and "--nu" in p.stdout and "--mix" in p.stdout, p.stderr


@pytest.mark.parametrize("readme", READMES)
def test_every_image_a_readme_shows_exists(readme):
    path = os.path.join(ROOT, readme)
    images = re.findall(r"!\[[^\]]*\]\(([^)\s]+)\)", open(path).read())
    assert images
    missing = [im for im in images if not os.path.isfile(os.path.join(os.path.dirname(path), im))]
    assert not missing, missing
