"""The READMEs stay true to the scripts: every `python ppgi*.py ...` command in a code block of README.md or
benchmarks/README.md parses with the script's own parser (a renamed or removed flag, or a value it no longer
takes, fails here), each script's `--help` exits 0, every image the READMEs show exists, and every link within the
repository reaches a file and, with a #fragment, one of that Markdown file's headings."""

import functools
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
    assert "{None}" not in p.stdout and "(default: None)" not in p.stdout  # a None default says what it becomes


@pytest.mark.parametrize("readme", READMES)
def test_every_image_a_readme_shows_exists(readme):
    path = os.path.join(ROOT, readme)
    images = re.findall(r"!\[[^\]]*\]\(([^)\s]+)\)", open(path).read())
    assert images
    missing = [im for im in images if not os.path.isfile(os.path.join(os.path.dirname(path), im))]
    assert not missing, missing


def test_the_readme_states_ppgi_her_defaults_as_the_script_resolves_them():
    """The defaults README.md states for ppgi_her.py (cycle, batch, nu, evaluation size and interval, budget; with
    --thesis-settings: cycle, batch, budget) are what the script resolves: change a default, and this fails until the
    text follows."""
    H = importlib.import_module("ppgi_her")
    text = " ".join(open(os.path.join(ROOT, "README.md")).read().split())  # one line: sentences wrap anywhere
    got = lambda pattern: [int(x) for x in re.search(pattern, text).groups()]
    push, reach = (H.resolve_args(H.Args(env_id=e)) for e in ("FetchPush-v4", "FetchReach-v4"))
    thesis = [
        H.resolve_args(H.replace(H.cli_defaults(["--thesis-settings"]), env_id=e))
        for e in ("FetchPush-v4", "FetchReach-v4")
    ]
    steps = lambda a: a.episodes_per_cycle * 50 * a.cycles_per_epoch // 1000  # an epoch (evaluation) in k steps
    # "- 2-episode cycles (...), batch 1024, ..., a 50-episode evaluation every 10k steps (...), 600k steps
    # (FetchReach: an evaluation every 2k steps, 20k steps)."
    (cycle,) = got(r"- (\d+)-episode cycles \(\d+ critic and \d+ policy steps per \d+ env steps")
    assert cycle == push.episodes_per_cycle == reach.episodes_per_cycle
    (batch,) = got(r"the thesis 50 episodes\), batch (\d+),")
    assert batch == push.batch_size == reach.batch_size
    n_eval, every = got(r"a (\d+)-episode evaluation every (\d+)k steps")
    assert n_eval == push.n_eval_episodes and every == steps(push)
    total, reach_every, reach_total = got(
        r"(\d+)k steps \(FetchReach: an evaluation every (\d+)k steps, (\d+)k steps\)"
    )
    assert (total, reach_every, reach_total) == (
        push.total_timesteps // 1000,
        steps(reach),
        reach.total_timesteps // 1000,
    )
    nu_reach, nu_push = re.search(r"\| `--nu` \| ([\d.]+) FetchReach \(Fig. 8a\), ([\d.]+) the others", text).groups()
    assert (float(nu_reach), float(nu_push)) == (reach.nu, push.nu)
    # the flags table: "| `--episodes-per-cycle`, ... | 2 x 50 steps per cycle, an epoch every 10k steps (FetchReach
    # 2k), N = M = 1024"
    row = got(r"\| (\d+) x 50 steps per cycle, an epoch every (\d+)k steps \(FetchReach (\d+)k\), N = M = (\d+)")
    row.append(row[-1])  # N = M
    assert row == [push.episodes_per_cycle, steps(push), steps(reach), push.batch_size, push.policy_batch_size]
    # "- On FetchPickAndPlace and FetchSlide, DDPG + HER's critic 3 x 256, gamma 0.98 and exploration 0.3 / 0.2 (...),
    # 1.3M and 2M steps; on FetchPickAndPlace also HER's K at 16 and the positions' input clip at 10 stds (...). With
    # the thesis' 2 x 100, 0.99 and 0.2 / 0.6, ..."
    m = re.search(
        r"- On FetchPickAndPlace and FetchSlide, DDPG \+ HER's critic (\d+) x (\d+), gamma ([\d.]+) and exploration "
        r"([\d.]+) / ([\d.]+) .*?, ([\d.]+)M and ([\d.]+)M steps; on FetchPickAndPlace also HER's K at (\d+) and "
        r"the positions' input clip at (\d+) stds .*?\. "
        r"With the thesis' (\d+) x (\d+), ([\d.]+) and ([\d.]+) / ([\d.]+),",
        text,
    )
    d, w, g, r, n, pnp_total, slide_total, k, clip, td, tw, tg, tr, tn = (float(x) for x in m.groups())
    pnp, slide = (H.resolve_args(H.Args(env_id=e)) for e in ("FetchPickAndPlace-v4", "FetchSlide-v4"))
    for a in pnp, slide:
        assert (a.critic_depth, a.critic_width, a.gamma, a.random_eps, a.noise_eps) == (d, w, g, r, n)
    assert (pnp.total_timesteps, slide.total_timesteps) == (pnp_total * 10**6, slide_total * 10**6)
    assert (pnp.her_k, pnp.norm_clip_positions) == (k, clip) and (push.her_k, slide.her_k) == (8, 8)
    assert (push.critic_depth, push.critic_width, push.gamma, push.random_eps, push.noise_eps) == (td, tw, tg, tr, tn)
    # --thesis-settings: "50-episode cycles, batch 4096 as its 4 MPI workers x 1024, ..., 2M steps"
    t_cycle, t_batch, t_total = got(
        r"one learner: (\d+)-episode cycles, batch (\d+) as its 4 MPI workers x \d+, .*?(\d+)M steps\)"
    )
    assert (t_cycle, t_batch, t_total) == (
        thesis[0].episodes_per_cycle,
        thesis[0].batch_size,
        thesis[0].total_timesteps // 10**6,
    )
    assert thesis[1].batch_size == int(re.search(r"batch 4096 / FetchReach (\d+),", text).group(1))


@functools.cache  # read once per file, however many links point into it
def heading_anchors(path):
    """The #fragments of a Markdown file's headings as GitHub makes them: lower case, each character other than a
    letter, digit, `_`, `-` or space dropped, spaces made `-`, a repeated one suffixed -1, -2, ..."""
    anchors, seen, fenced = set(), {}, False
    for line in open(path).read().splitlines():
        fenced ^= line.strip().startswith("```")
        m = None if fenced else re.match(r"#{1,6} +(.*?) *$", line)
        if m:
            slug = re.sub(r"[^\w\- ]", "", m.group(1).lower()).replace(" ", "-")
            anchors.add(slug if slug not in seen else f"{slug}-{seen[slug]}")
            seen[slug] = seen.get(slug, 0) + 1
    return anchors


def test_heading_anchors_follow_githubs_rule(tmp_path):
    md = tmp_path / "x.md"
    md.write_text("# A b\n## The clip at +-10: `fork_run.py` (0.99)\n```\n# not a heading\n```\n## A b\n")
    assert heading_anchors(md) == {"a-b", "the-clip-at--10-fork_runpy-099", "a-b-1"}


@pytest.mark.parametrize("readme", READMES)
def test_every_link_within_the_repository_resolves(readme):
    path, broken = os.path.join(ROOT, readme), []
    for target in re.findall(r"\]\(([^)\s]+)\)", open(path).read()):
        if re.match(r"[a-z]+:", target):  # https:, mailto:
            continue
        file, _, fragment = target.partition("#")
        file = os.path.normpath(os.path.join(os.path.dirname(path), file)) if file else path
        if not os.path.exists(file) or (fragment and file.endswith(".md") and fragment not in heading_anchors(file)):
            broken.append(target)
    assert not broken, broken
