"""The diagnostics that read a ppgi_her.py run: benchmarks/critic_error.py (the off-policy critic against the returns
of the mean action), benchmarks/kl_stop.py (the KL stop's sample against the exact KL) and benchmarks/gripper_paths.py
(Fig. 10's paths). All three load the policy and critic of a run whose
networks are not the thesis' sizes, critic_error.py reads a checkpoint as the saved model of the same step, its
returns are discounted from each step on, and bad input is one line and exit code 2."""

import csv
import dataclasses
import glob
import json
import os
import shutil
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import ROOT, TINY

sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import critic_error  # noqa: E402
import gripper_paths  # noqa: E402
import kl_stop  # noqa: E402
import lost_goals  # noqa: E402

import ppgi_her  # noqa: E402


def test_returns_are_discounted_from_each_step_to_the_end():
    rewards = np.array([[-1.0, -1.0, -1.0, 0.0], [0.0, -1.0, 0.0, -1.0]])
    g = critic_error.discounted_returns(rewards, 0.5)
    assert np.allclose(g, [[-1.75, -1.5, -1.0, 0.0], [-0.625, -1.25, -0.5, -1.0]])
    long = critic_error.discounted_returns(-np.ones((1, 400)), 0.98)
    assert np.allclose(long[0, :50], -(1 - 0.98 ** (400 - np.arange(50))) / 0.02)


@pytest.fixture(scope="module")
def sized_run(tmp_path_factory):
    """A tiny FetchPush run with networks of other sizes than the defaults, saved at its end (checkpoint and model)."""
    from conftest import run_script  # noqa: PLC0415

    cwd = tmp_path_factory.mktemp("sized")
    sizes = ["--critic-width", "24", "--critic-depth", "3", "--policy-width", "16", "--policy-depth", "1"]
    p = run_script("ppgi_her.py", [*TINY["ppgi_her.py"], *sizes, "--save-model"], cwd)
    assert p.returncode == 0, p.stderr
    (run_dir,) = glob.glob(os.path.join(cwd, "runs", "*"))
    return run_dir


def test_a_checkpoint_reads_as_the_saved_model_of_its_step(sized_run):
    _, step, *from_ckpt = critic_error.load(ppgi_her, sized_run)
    _, _, *from_model = critic_error.load(ppgi_her, os.path.join(sized_run, "model.eqx"))
    assert step == 300
    for a, b in zip(jax.tree.leaves(from_ckpt), jax.tree.leaves(from_model), strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    assert from_ckpt[0].mean.width_size == 16 and from_ckpt[1].net.depth == 3


def test_critic_error_writes_its_table(sized_run, tmp_path, capsys):
    out = tmp_path / "ce.csv"
    critic_error.main([sized_run, "--episodes", "2", "--horizon", "5", "--out", str(out)])
    rows = list(csv.DictReader(open(out)))
    assert [r["goal"] for r in rows] == ["env", "env (ended at it)", "env (did not)", "hindsight"]
    assert rows[0]["global_step"] == "300" and rows[0]["states"] == "100"  # 2 episodes x T = 50 steps
    assert np.isfinite(float(rows[0]["q_mean"])) and float(rows[0]["return_mean"]) <= 0
    assert "returns within" in capsys.readouterr().out


def test_gripper_paths_draws_a_model_of_other_sizes(sized_run, tmp_path):
    out = tmp_path / "paths.png"
    gripper_paths.main([os.path.join(sized_run, "model.eqx"), "--episodes", "1", "--out", str(out)])
    assert out.is_file() and len(list(csv.DictReader(open(tmp_path / "paths_paths.csv")))) == 51


def test_kl_stop_counts_the_steps_policy_phase_lets_through():
    """policy_phase checks the KL of the policy it holds before each step: with the KL past the target after the
    second step, two steps are let through (the policy returned is the first past it); never past, all of them."""
    kl = np.array([[0.005, 0.001], [0.02, 0.002], [0.03, 0.003]])  # [step, draw]
    assert kl_stop.first_past(kl, 0.01, 3).tolist() == [2, 3]


def test_kl_stop_steps_as_policy_phase_does(sized_run):
    """Without a stop, the tool's steps from the checkpoint end where policy_phase's do on the same D and M states:
    from the checkpoint's Adam moments, the Q term's step weighted by nu. A fresh Adam, or b = 1, ends elsewhere."""
    a, _, L, buf = kl_stop.load(ppgi_her, sized_run)
    a = dataclasses.replace(a, target_kl=1e9)  # never past: all pi_iters steps
    rng, norm, T = np.random.default_rng(0), (L.obs_stats.params(), L.goal_stats.params()), 50
    obs, goal = buf.obs[:2, :-1].reshape(2 * T, -1), buf.g[:2].reshape(2 * T, -1)
    data = ppgi_her.OnPolicyBatch(obs, goal, buf.actions[:2].reshape(2 * T, -1), rng.normal(size=2 * T).astype("f4"))
    q, nu = ppgi_her.sample_batches(buf, rng, a.pi_iters, 64, 0.8), jnp.float32(0.8)
    kls = kl_stop.policy_steps(ppgi_her, L, norm, data, q, nu, a)
    actor, _, stats = ppgi_her.policy_phase(L.actor, L.actor_opt, L.critic, norm, data, q.obs, q.goal, nu, nu, a)
    assert kls.shape == (a.pi_iters, 2) and int(stats["pi_iters"]) == a.pi_iters
    exact = ppgi_her.gaussian_kl(L.actor, actor, ppgi_her.net_input(norm, obs, goal))
    np.testing.assert_allclose(kls[-1], [exact, stats["approx_kl"]], rtol=1e-4)  # a.kl_estimate: sample


def test_kl_stop_reads_a_run_from_before_a_flag_at_its_default(sized_run, tmp_path, capsys):
    run = shutil.copytree(sized_run, tmp_path / "old")
    cfg = json.load(open(run / "config.json"))
    del cfg["kl_estimate"]  # a run made before --kl-estimate existed
    json.dump(cfg, open(run / "config.json", "w"))
    a, step, *_ = kl_stop.load(ppgi_her, str(run))
    assert a.kl_estimate == "sample" and step == 300
    assert capsys.readouterr().err == f"notice: {run} predates --kl-estimate: the default taken\n"


def test_kl_stop_writes_a_row_per_policy_step(sized_run, tmp_path, capsys):
    out = tmp_path / "ks.csv"
    kl_stop.main([sized_run, "--draws", "2", "--out", str(out)])
    rows = list(csv.DictReader(open(out)))
    assert [r["step"] for r in rows] == ["1", "2", "3"] and rows[0]["global_step"] == "300"  # TINY: --pi-iters 3
    assert all(float(r["exact_mean"]) >= 0 and np.isfinite(float(r["sample_mean"])) for r in rows)
    assert "lets through, exact" in capsys.readouterr().out


@pytest.mark.parametrize(
    "tool,args",
    [
        (lost_goals, ["{run}", "--episodes", "1"]),
        (critic_error, ["{run}", "--episodes", "1", "--horizon", "2"]),
        (gripper_paths, ["{run}/model.eqx", "--episodes", "1", "--out", "{run}/paths.png"]),
        (kl_stop, ["{run}", "--draws", "2"]),
    ],
    ids=lambda v: getattr(v, "__name__", ""),
)
def test_the_tools_standardise_at_the_runs_clips(tool, args, sized_run, tmp_path, monkeypatch):
    run = tmp_path / "run"
    shutil.copytree(sized_run, run)
    cfg = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps(cfg | dict(norm_clip=1.0, norm_clip_positions=2.0)))
    clips, params = [], ppgi_her.RunningStats.params
    seen = lambda self, clip=5.0: clips.append(tuple(np.unique(clip))) or params(self, clip)
    monkeypatch.setattr(ppgi_her.RunningStats, "params", seen)
    tool.main([a.format(run=run) for a in args])
    assert clips and set(clips) == {(1.0, 2.0), (2.0,)}  # the obs's positions and the goal at 2, the rest at 1


def test_eval_parallel_standardises_a_fresh_policy_at_the_default_clips():
    import eval_parallel  # noqa: PLC0415

    L, cfg, _ = eval_parallel.learner("FetchPush-v4", None)  # no --run: a fresh policy, no config.json
    obs, goal = ppgi_her.norm_of(cfg, L.obs_stats, L.goal_stats)
    assert np.asarray(obs[2]).tolist() == [5.0] * 25 and float(goal[2]) == 5.0  # App. A.4's


def fetch_episodes(paths):
    """Episodes [E, T+1] from per-episode object paths [(x, y, z) per step], the gripper on the object where a path's
    step is marked held: obs[0:3] the gripper, obs[3:6] the object, obs[6:9] the object relative to the gripper."""
    ag = np.array([[p[:3] for p in path] for path in paths], np.float32)
    grip = np.array([[p[:3] if p[3] else (p[0], p[1], 0.9) for p in path] for path in paths], np.float32)
    obs = np.zeros((*ag.shape[:2], 25), np.float32)
    obs[..., 0:3], obs[..., 3:6], obs[..., 6:9] = grip, ag, ag - grip
    return obs, ag


def test_lost_goals_sorts_episodes_by_where_the_object_went():
    z, up, goal, off = 0.42, 0.62, (1.3, 0.75, 0.62), (1.5, 0.75, 0.62)  # the table's height, the goal 20 cm up
    at_goal, above, on_table = (*goal, 1), (1.3, 0.75, up, 1), (1.3, 0.75, z, 0)
    paths = [
        [(1.2, 0.75, z, 0), above, at_goal, at_goal],  # held at the goal
        [(1.2, 0.75, z, 0), at_goal, at_goal, (1.3, 0.75, z, 0)],  # dropped: in the air at the goal, then down
        [(1.2, 0.75, z, 0), at_goal, at_goal, (*off, 1)],  # carried off, still in the gripper
        [(1.2, 0.75, z, 0), on_table, on_table, (1.5, 0.75, z, 0)],  # pushed off along the table (its goal there)
        [(1.2, 0.75, z, 0), (1.2, 0.75, 0.5, 1), (1.2, 0.75, 0.5, 1), (1.2, 0.75, 0.5, 1)],  # lifted, never reached
        [(1.2, 0.75, z, 0)] * 4,  # never moved
        [(1.2, 0.75, z, 0), on_table, on_table, on_table],  # resting at the goal (on the table)
        [(1.2, 0.75, z, 0), at_goal, at_goal, (1.5, 0.75, z, 1)],  # set down off the goal, still held: other
        [on_table, (1.4, 0.75, z, 0), (1.5, 0.75, z, 0), (1.5, 0.75, z, 0)],  # started at its goal: not reached
    ]
    obs, ag = fetch_episodes(paths)
    table = (1.3, 0.75, z)
    goals = np.array([goal, goal, goal, table, goal, goal, table, goal, table], np.float32)
    got = lost_goals.outcomes(obs, ag, goals)
    assert [g[0] for g in got] == [
        "held at the goal",
        "dropped",
        "carried off",
        "pushed off",
        "never reached, lifted",
        "never reached, not lifted",
        "resting at the goal",
        "lost, other",
        "never reached, not lifted",
    ]
    assert [g[1] for g in got] == [3, 2, 2, 2, -1, -1, 3, 2, -1]  # the last step at the goal
    assert got[2][2] == pytest.approx(0.2, abs=1e-5)  # carried 20 cm off
    assert got[4][3] == pytest.approx(0.08, abs=1e-5) and got[5][3] == 0.0  # the object's highest rise
    assert [g[4] for g in got[:6]] == [False, False, True, True, False, False]  # carried and pushed beyond the goal
    # FetchReach: the achieved goal is the gripper; at the goal at the end, or lost, or never reached
    reach = lost_goals.outcomes(obs[:3], ag[:3], goals[:3], has_object=False)
    assert [g[0] for g in reach] == ["held at the goal", "lost, other", "lost, other"]


def test_lost_goals_counts_success_by_the_goals_height():
    rise = np.array([0.0, 0.02, 0.1, 0.2, 0.3, 0.45])  # 30 cm: the last band
    end, any_ = np.array([1, 1, 1, 0, 0, 0], bool), np.array([1, 1, 1, 1, 1, 0], bool)
    rows = lost_goals.by_height("run", 5, rise, end, any_)
    assert [(r["goal_height"], r["episodes"], r["at_goal_end"], r["at_goal_any"]) for r in rows] == [
        ("below 5 cm", 2, 1.0, 1.0),
        ("5-15 cm", 1, 1.0, 1.0),
        ("15-30 cm", 1, 0.0, 1.0),
        ("30 cm and up", 2, 0.0, 0.5),
    ]


def test_lost_goals_splits_success_by_whether_the_inputs_clip_the_goal():
    obs_mean, obs_std = np.zeros(25, np.float32), np.ones(25, np.float32)
    obs_mean[3:6], obs_std[3:6] = (1.3, 0.75, 0.42), (0.1, 0.1, 0.01)  # the object at rest: 5 stds out is 5 cm up
    norm = (obs_mean, obs_std, np.full(25, 5.0)), (np.array([1.3, 0.75, 0.5]), np.full(3, 0.2), 5.0)
    goals = np.array([[1.3, 0.75, 0.42], [1.3, 0.75, 0.6], [1.3, 1.95, 0.42], [2.5, 0.75, 0.6]], np.float32)
    obj, own = lost_goals.clipped_at_goal(goals, norm)
    assert obj.tolist() == [False, True, True, True] and own.tolist() == [False, False, True, True]
    end, any_ = np.array([1, 0, 0, 1], bool), np.array([1, 1, 0, 1], bool)
    rows = lost_goals.by_clip("run", 5, obj, own, end, any_)
    assert [(r["goal"], r["episodes"], r["at_goal_end"], r["at_goal_any"]) for r in rows] == [
        ("neither clipped", 1, 1.0, 1.0),
        ("object's input clipped", 1, 0.0, 1.0),
        ("both clipped", 2, 0.5, 0.5),
    ]


def test_lost_goals_writes_its_tables(sized_run, tmp_path, capsys):
    out = tmp_path / "lost.csv"
    lost_goals.main([sized_run, "--episodes", "3", "--out", str(out)])
    rows = list(csv.DictReader(open(out)))
    assert sum(int(r["episodes"]) for r in rows) == 3 and rows[0]["global_step"] == "300"
    assert {r["outcome"] for r in rows} <= set(lost_goals.CLASSES)
    heights = list(csv.DictReader(open(tmp_path / "lost_heights.csv")))
    assert sum(int(r["episodes"]) for r in heights) == 3  # FetchPush: its goals on the table, in the first band
    clips = list(csv.DictReader(open(tmp_path / "lost_clip.csv")))
    assert sum(int(r["episodes"]) for r in clips) == 3 and {r["goal"] for r in clips} <= set(lost_goals.CLIPPED)
    assert "at the goal at the end" in capsys.readouterr().out


@pytest.mark.parametrize(
    "tool,args,message",
    [
        (critic_error, ["nowhere"], "nowhere is neither a run folder nor a model .eqx"),
        (critic_error, ["nowhere.eqx"], "no such model: nowhere.eqx"),
        (critic_error, ["."], "no checkpoint.ckpt in . (see ppgi_her.py --checkpoint-every)"),
        (critic_error, [".", "--episodes", "0"], "--episodes must be positive, got 0"),
        (kl_stop, ["nowhere"], "nowhere is not a run folder"),
        (kl_stop, [".", "--draws", "1"], "--draws must be at least 2, got 1"),
        (gripper_paths, [], "give either model paths or --sweep EXPERIMENT"),
        (lost_goals, ["nowhere"], "nowhere is neither a run folder nor a model .eqx"),
        (lost_goals, [".", "--episodes", "0"], "--episodes must be positive, got 0"),
        (lost_goals, [".", "--held", "0"], "--held must be positive, got 0.0"),
        (gripper_paths, ["nowhere"], "no such model or folder: nowhere"),
    ],
)
def test_bad_input_is_one_line_and_exit_code_2(tool, args, message, capsys, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        tool.main(args)
    assert e.value.code == 2
    assert capsys.readouterr().err == f"{os.path.basename(tool.__file__)}: error: {message}\n"


def test_a_config_json_that_is_not_an_object_is_one_line(tmp_path, capsys):
    """A config.json of valid JSON that is not an object (`[]`) was an AttributeError traceback in the tools that read
    a run's config (kl_stop.py, eval_parallel.py --run, critic_error.py, gripper_paths.py)."""
    (tmp_path / "checkpoint.ckpt").write_bytes(b"not read")
    (tmp_path / "config.json").write_text("[]")
    with pytest.raises(SystemExit) as e:
        kl_stop.main([str(tmp_path)])
    err = capsys.readouterr().err
    assert (
        e.value.code == 2
        and err == f"kl_stop.py: error: {tmp_path}/config.json is not the config of a ppgi_her.py run\n"
    )
