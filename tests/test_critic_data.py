"""What the off-policy critic is fitted on, and a finite nu = 1: B holds the sampled action a ~ pi_theta (Alg. 1
line 8, Alg. 2 lines 8-9), the policy loss of Eq. 36 and its gradient stay finite at any log-ratio, and hindsight
PPGI at nu = 1 on FetchPush keeps Q(s, mu) within the range of the returns. Before these fixes the critic was fitted
on clip(a) while queried at the unbounded mean, and the same FetchPush run stopped on NaN at 5600 steps."""

import csv
import glob
import os
import pickle

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY

import ppgi
import ppgi_cv
import ppgi_her

SCRIPTS = ["ppgi_her.py", "ppgi.py", "ppgi_cv.py"]


def progress(cwd):
    (path,) = glob.glob(os.path.join(cwd, "runs", "*", "progress.csv"))
    return list(csv.DictReader(open(path)))


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_buffer_holds_the_sampled_action_where_it_leaves_the_box(run, tmp_path, script):
    own = ["--no-strong-exploration"] if script == "ppgi_her.py" else []  # App. A.5's sampling ignores sigma
    p = run(script, *TINY[script], "--policy-std", "3", *own)  # most samples leave the action box [-1, 1]
    assert p.returncode == 0, p.stderr
    (ckpt,) = glob.glob(os.path.join(tmp_path, "runs", "*", "checkpoint.ckpt"))
    arrays = pickle.load(open(ckpt, "rb"))["arrays"]  # the leaves of (Learner, B): B's fields come last
    actions = arrays[-5] if script == "ppgi_her.py" else arrays[-6]  # (..., actions, rewards, ptr, size[, n_added])
    assert actions.shape[-1] in (3, 4) and actions.ndim == (3 if script == "ppgi_her.py" else 2)
    assert np.abs(actions).max() > 2 and np.mean(np.abs(actions) > 1) > 0.3


def loss_and_grad(module, nu, log_ratio):
    key = jax.random.split(jax.random.PRNGKey(0), 4)
    dims = (3, 2, 2) if module is ppgi_her else (5, 2)  # obs (+ goal), action
    actor, critic, _ = module.build_models(*dims, 0.5, key[0])
    x, xq = jax.random.normal(key[1], (16, 5)), jax.random.normal(key[2], (8, 5))
    a = actor(x) + 0.5 * jax.random.normal(key[3], (16, 2))
    logp_old = actor.log_prob(x, a) - log_ratio * jnp.sign(jnp.arange(16) - 7.5)  # +-200: exp overflows float32
    adv = jnp.where(jnp.arange(16) % 2 == 0, 1.0, -1.0)
    loss = lambda m: module.policy_loss(m, critic, x, a, logp_old, adv, xq, nu, nu, 0.2)[0]
    return eqx.filter_value_and_grad(loss)(actor)


@pytest.mark.parametrize("module", [ppgi_her, ppgi, ppgi_cv], ids=lambda m: m.__name__)
@pytest.mark.parametrize("nu", [1.0, 0.8])
def test_the_policy_loss_and_its_gradient_are_finite_at_a_log_ratio_of_200(module, nu):
    loss, grads = loss_and_grad(module, jnp.float32(nu), 200.0)
    assert np.isfinite(float(loss))
    assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree.leaves(eqx.filter(grads, eqx.is_array)))
    if nu == 1.0:  # no PPO term at all: the gradient is the Q term's alone, whatever the log-ratio
        _, at_zero = loss_and_grad(module, jnp.float32(nu), 0.0)
        for g, g0 in zip(jax.tree.leaves(grads), jax.tree.leaves(at_zero), strict=True):
            np.testing.assert_allclose(np.asarray(g), np.asarray(g0), rtol=1e-6, atol=1e-8)


def test_fetch_push_at_nu_one_keeps_q_within_the_returns_range(run, tmp_path):
    """10k steps of FetchPush at nu = 1, 2 episodes per cycle (100 critic and policy updates): Q(s, mu) on the
    Q-term states stays within [-1/(1-gamma), 1] and nothing turns NaN. The diagnostics are all logged."""
    p = run(
        "ppgi_her.py",
        "--env-id",
        "FetchPush-v4",
        "--total-timesteps",
        "10000",
        "--episodes-per-cycle",
        "2",
        "--cycles-per-epoch",
        "10",
        "--nu",
        "1.0",
        "--batch-size",
        "256",
        "--n-eval-episodes",
        "2",
        "--checkpoint-every",
        "0",
        timeout=900,
    )
    assert p.returncode == 0, p.stderr
    rows = progress(tmp_path)
    assert len(rows) == 100
    q = [float(r["losses/q_objective"]) for r in rows]
    assert -100 <= min(q) and max(q) <= 1, (min(q), max(q))
    for column in (
        "charts/mu_abs_mean",
        "charts/mu_out_of_box",
        "losses/q_target_mean",
        "losses/q_target_max",
        "losses/pi_iters",
    ):
        assert all(np.isfinite(float(r[column])) for r in rows), column


def test_evaluation_runs_on_envs_of_its_own(run, tmp_path, shared_run):
    """--n-eval-episodes changes the evaluation, not the training curve (2 episodes in TINY, then 3)."""
    p = run("ppgi_her.py", *TINY["ppgi_her.py"], "--n-eval-episodes", "3")
    assert p.returncode == 0, p.stderr
    shared = os.path.dirname(os.path.dirname(shared_run("ppgi_her.py", *TINY["ppgi_her.py"])))
    learned = lambda r: {k: v for k, v in r.items() if k.startswith(("charts/", "losses/")) and k != "charts/SPS"}
    curves = [[learned(r) for r in progress(cwd)] for cwd in (shared, tmp_path)]
    assert curves[0] == curves[1] and len(curves[0]) == 3
