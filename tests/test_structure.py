"""The shape of the three scripts: the run plumbing below one fence line is the same text in all of them, each
script stands alone and names itself after its file, and every file passes ruff (format and lint)."""

import ast
import os
import re
import shutil
import subprocess
import sys

import pytest
from conftest import ROOT, assert_one_line_error, run_script

SCRIPTS = ["ppgi.py", "ppgi_cv.py", "ppgi_her.py"]
FENCE = "# ---- run plumbing: nothing below this line changes what is learned ----\n"


def parts(script):
    text = open(os.path.join(ROOT, script)).read()
    assert text.count(FENCE) == 1, f"{script} has no single fence line"
    return text.split(FENCE)


def test_the_plumbing_below_the_fence_is_the_same_text_in_all_three_scripts():
    below = {s: parts(s)[1] for s in SCRIPTS}
    assert below["ppgi.py"] == below["ppgi_cv.py"] == below["ppgi_her.py"]


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_algorithm_above_the_fence_imports_no_project_file_and_ends_in_train(script):
    above = parts(script)[0]
    assert not re.search(r"^\s*(from|import)\s+(ppgi|ppgi_cv|ppgi_her|tests|benchmarks)\b", above, re.M)
    assert re.findall(r"^def (\w+)", above, re.M)[-1] == "train"


def top_level_names(tree):
    """The names a module's top level binds: functions, classes and assignment targets."""
    names = set()
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.ClassDef):
            names.add(node.name)
        for target in node.targets if isinstance(node, ast.Assign) else [getattr(node, "target", None)]:
            names |= {n.id for n in ast.walk(target) if isinstance(n, ast.Name)} if target else set()
    return names


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_algorithm_above_the_fence_uses_no_name_defined_below_it(script):
    """A reader who stops at the fence has read every name the algorithm uses (it once needed UsageError, NOTICES,
    Resumable, VIDEO_SIZE and make_vector_env from the plumbing)."""
    above, below = map(ast.parse, parts(script))
    used = {n.id for n in ast.walk(above) if isinstance(n, ast.Name)}
    assert not used & top_level_names(below), sorted(used & top_level_names(below))


def test_a_renamed_copy_reports_its_own_name(tmp_path):
    shutil.copy(os.path.join(ROOT, "ppgi.py"), tmp_path / "my_ppgi.py")
    p = run_script(str(tmp_path / "my_ppgi.py"), ["--nu", "2"], tmp_path)
    assert_one_line_error(p.returncode, p.stderr, "my_ppgi.py", "--nu must be in [0, 1], got 2.0", tmp_path)


@pytest.mark.parametrize("command", [["format", "--check"], ["check"]], ids=" ".join)
def test_every_file_passes_ruff(command):
    ruff = shutil.which("ruff", path=os.path.dirname(sys.executable)) or shutil.which("ruff")
    assert ruff, "ruff is in requirements.txt"
    p = subprocess.run([ruff, *command, "."], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 0, p.stdout + p.stderr


@pytest.mark.parametrize("script", SCRIPTS)
def test_help_gives_one_paragraph_per_flag_and_no_none(script):
    """--help reads as one paragraph per flag: tyro keeps a docstring's line breaks inside its box (the source's
    continuation lines are indented), so every field's docstring is one line; and a None default prints what the run
    makes of it ("per task", "none"), not `{None}|INT (default: None)` (tests/test_readme.py runs --help)."""
    import docstring_parser  # noqa: PLC0415 - what tyro reads the docstrings with

    module = __import__(script[:-3])
    helps = {p.arg_name: p.description for p in docstring_parser.parse_from_object(module.Args).params}
    assert set(helps) == {f.name for f in module.fields(module.Args)}  # a docstring under every field
    assert not [k for k, v in helps.items() if "\n" in v]  # the None defaults: test_readme.py's --help test


# Lines above each fence, counted at the commit that named policy_phase's variants (2026-12-20). They were 634 / 669
# / 765 when the lighter read was asked for; since then the review moved 37 lines of each script above the fence
# (UsageError, NOTICES, SIGNALS, VIDEO_SIZE, Resumable, make_vector_env) and the hard-task work added its flags.
# A change that adds lines to the algorithm takes as many out, or raises the ceiling in the same commit, saying why:
# +4 / +4 / +7 for --policy-width/--policy-depth (the policy's size, a lever for FetchPickAndPlace).
# +1 / +1 / 0: ppgi.py and ppgi_cv.py pass MjData between processes as its pickle (each unpickled one leaked its model).
# 0 / 0 / -4: --kl-stop ppo refused with --mix sum (one shared Adam carried the halted PPO term on by momentum).
# +3 / +3 / +3: --nu-end refused where the run ends before nu-hold-epochs (the annealing silently never began).
# 0 / 0 / +1: the module docstring says what HER changes at nu = 0 (the goal normaliser's statistics).
# 0 / 0 / +13: --kl-estimate exact (gaussian_kl): the stop's sample on D's 100 mixture-drawn actions is that noisy.
# 0 / 0 / +12: FetchPickAndPlace and FetchSlide default to DDPG + HER's critic, gamma and exploration (THESIS_TASK,
# HARD_TASK, BUDGETS): with the thesis' values neither learned to pick or slide.
# 0 / 0 / +3: --norm-clip (App. A.4's clip of the standardised inputs): at 5, FetchPickAndPlace's object height
# input reached it 27 cm above the table at 610k steps, where its goals reach 45 cm and those above 30 cm were missed.
# 0 / 0 / +9: --norm-clip-positions and norm_of, the one place a run's inputs get their clips (train, evaluate_model
# and the benchmark tools): at 5 FetchPickAndPlace's goals above 30 cm were the ones missed at 1M steps.
# 0 / 0 / +2: FetchPickAndPlace's own HER K and positions' clip (TASKS): at 5 its goals above 30 cm were missed.
# +1 / +1 / +1: EVAL_SEED_OFFSET, evaluate_model's too (a saved model's evaluation replayed training env 0's episodes).
# 0 / +4 / 0: cv_learning_signal, Alg. 2 lines 13-19's l = A_hat - A_w as a function, so a test checks A_w's sign.
# -3 / -3 / -7: a read for readability (one NOTICES comment, grad_norms' dict, pstats split; in ppgi_her.py also
# grad's closure and NON_NEGATIVE / FRACTIONS on a line each); tiny runs' CSVs and saved models are unchanged.
# 0 / 0 / +3: --policy-batch-size, M apart from N (Alg. 2 line 20's M states; ppgi.py's and ppgi_cv.py's flag).
# 0 / 0 / +5: init_learner, train()'s initial Learner as a function, which the tools that read a checkpoint into
# train()'s structures (kl_stop.py, eval_parallel.py) build theirs with instead of a copy of train()'s lines.
CEILINGS = {"ppgi.py": 705, "ppgi_cv.py": 742, "ppgi_her.py": 956}


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_algorithm_above_the_fence_does_not_grow(script):
    assert len(parts(script)[0].splitlines()) <= CEILINGS[script]
