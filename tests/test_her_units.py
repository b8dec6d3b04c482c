"""Unit tests of ppgi_her.py's pure pieces: HER sampling, normaliser, GAE, the interpolated policy loss."""

import json
import pickle
from dataclasses import asdict

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ppgi_her as H

T, OD, GD, AD = 5, 4, 3, 2
T_FETCH = 50  # a Fetch episode


@pytest.fixture(scope="module")
def compute_reward():
    env = gym.make("FetchReach-v4")
    yield env.unwrapped.compute_reward
    env.close()


def fill(buf, n_episodes, first_uid=0):
    """Add episodes whose achieved goals encode (episode uid, state index): ag[e, k] = (uid, k, 0.01 k).
    Returns the buffer with them."""
    uid = first_uid + np.arange(n_episodes, dtype=np.float32)
    k = np.arange(T + 1, dtype=np.float32)
    ag = np.stack(np.broadcast_arrays(uid[:, None], k[None], 0.01 * k[None]), -1)
    obs = np.concatenate([ag, np.zeros((n_episodes, T + 1, OD - GD), np.float32)], -1)
    g = np.full((n_episodes, T, GD), 7.0, np.float32) + uid[:, None, None]
    r = -np.ones((n_episodes, T), np.float32) * (1 + uid[:, None]) * 0.001  # distinct, recognisable rewards
    return H.buffer_add(buf, obs, ag, g, np.zeros((n_episodes, T, AD), np.float32), r)


@pytest.mark.parametrize("wraps", [False, True])
def test_her_relabels_with_future_goals_of_the_same_episode(compute_reward, wraps):
    buf = fill(H.buffer_init(8, T, OD, GD, AD), 6)
    if wraps:
        buf = fill(buf, 7, first_uid=100)  # the buffer holds 8: slots now mix the newest episodes of both adds
        assert buf.size == 8 and buf.n_added == 13
    rng = np.random.default_rng(0)
    future_p = 1 - 1 / (1 + 8)
    ep, t = H.sample_indices(buf, rng, 20000)
    tr = H.her_sample(buf, ep, t, rng, future_p, compute_reward)
    slot_uid = buf.ag[ep, 0, 0]
    assert np.array_equal(tr.obs[:, 0], slot_uid) and np.array_equal(tr.next_obs[:, 1], t + 1)
    relabelled = ~np.all(tr.goal == buf.g[ep, t], -1)
    # every relabelled goal is the achieved goal after a step t' >= t of the same stored episode
    assert np.array_equal(tr.goal[relabelled, 0], slot_uid[relabelled])
    k = tr.goal[relabelled, 1]
    assert np.all(k >= t[relabelled] + 1) and np.all(k <= T)
    assert np.allclose(tr.goal[relabelled, 2], 0.01 * k)
    # goals t' = t (the very next achieved goal) and t' = T - 1 both occur
    assert np.any(k == t[relabelled] + 1) and np.any(k == T)
    # not relabelled: the env's goal and the env's reward
    assert np.array_equal(tr.reward[~relabelled], buf.rewards[ep[~relabelled], t[~relabelled]])
    # relabelled: the reward recomputed by the env's compute_reward from ag_{t+1} and the new goal
    expect = compute_reward(buf.ag[ep, t + 1][relabelled], tr.goal[relabelled], None)
    assert np.array_equal(tr.reward[relabelled], expect)
    assert abs(relabelled.mean() - future_p) < 0.01


def test_her_off_keeps_every_goal(compute_reward):
    buf = fill(H.buffer_init(4, T, OD, GD, AD), 4)
    rng = np.random.default_rng(1)
    ep, t = H.sample_indices(buf, rng, 1000)
    tr = H.her_sample(buf, ep, t, rng, 0.0, compute_reward)
    assert np.array_equal(tr.goal, buf.g[ep, t]) and np.array_equal(tr.reward, buf.rewards[ep, t])


def test_random_indices_never_touch_unfilled_slots():
    buf = fill(H.buffer_init(10, T, OD, GD, AD), 3)
    ep, t = H.sample_indices(buf, np.random.default_rng(0), 5000)
    assert set(ep) == {0, 1, 2} and set(t) == set(range(T))


def test_recent_indices_are_the_newest_transitions():
    buf = fill(fill(H.buffer_init(4, T, OD, GD, AD), 3), 3, first_uid=10)  # wraps: slots 3, 0, 1 hold uids 10-12
    ep, t = H.sample_indices(buf, None, 7, recent=True)
    uid, step = buf.ag[ep, 0, 0], t
    # the newest 7 transitions: uid 12 steps 0..4 and uid 11 steps 3..4
    got = sorted(zip(uid.tolist(), step.tolist()))
    assert got == sorted([(12.0, s) for s in range(T)] + [(11.0, 3), (11.0, 4)])


def test_recent_indices_spread_over_all_held_while_b_holds_fewer_than_asked():
    """eta = recent before B holds M transitions: each held transition as often as the others (within one).
    Defect it fails on: the indices older than B holds clamped to its oldest, which then took most of the batch."""
    buf = fill(H.buffer_init(4, T, OD, GD, AD), 2)  # 10 transitions held, 23 asked for
    ep, t = H.sample_indices(buf, None, 23, recent=True)
    counts = np.unique(ep * T + t, return_counts=True)[1]
    assert len(counts) == 2 * T and counts.max() - counts.min() <= 1


def test_normaliser_matches_numpy_over_all_data_seen():
    rng = np.random.default_rng(0)
    s = H.RunningStats.init(3)
    seen = []
    for n in (1, 7, 100, 3):
        x = rng.normal(5.0, 3.0, (n, 3)) * np.array([1.0, 10.0, 0.001])
        seen.append(x)
        s = s.update(x)
    allx = np.concatenate(seen)
    assert s.count == len(allx)
    np.testing.assert_allclose(s.mean, allx.mean(0), rtol=1e-10)
    np.testing.assert_allclose(np.sqrt(s.var), allx.std(0), rtol=1e-10)
    _, std, clip = s.params()
    # the std floor (Appendix A.4): the third feature's std ~0.003 is raised to 0.01
    np.testing.assert_allclose(np.asarray(std), np.maximum(allx.std(0), 0.01), rtol=1e-6)
    assert float(std[2]) == pytest.approx(0.01)
    assert float(clip) == 5.0  # App. A.4's clip of the standardised inputs, unless --norm-clip says otherwise


def test_normaliser_clipping():
    s = H.RunningStats.init(2).update(np.array([[1e6, 0.0], [-1e6, 2.0]]))
    assert s.mean[0] == 0.0 and np.sqrt(s.var[0]) == pytest.approx(200.0)  # raw values clipped to +-200
    five = jnp.float32(5.0)
    norm = ((jnp.array([0.0, 1.0]), jnp.array([1.0, 0.1]), five), (jnp.zeros(1), jnp.ones(1), five))
    x = H.net_input(norm, jnp.array([[1e9, 3.0], [-1e9, -1e9]]), jnp.array([[1e9], [0.5]]))
    assert np.array_equal(np.asarray(x), [[5.0, 5.0, 5.0], [-5.0, -5.0, 0.5]])  # normalised values clipped to +-5
    # --norm-clip: the clip each input's stats carry (RunningStats.params)
    norm = tuple(H.RunningStats(np.ones(()), np.zeros(1), np.ones(1)).params(c) for c in (7.0, 5.0))
    assert np.array_equal(
        np.asarray(H.net_input(norm, jnp.array([[6.0], [-9.0]]), jnp.array([[6.0], [-9.0]]))),
        [
            [6.0, 5.0],
            [-7.0, -5.0],
        ],
    )


@pytest.mark.parametrize("env_id, positions", [("FetchPush-v4", 9), ("FetchReach-v4", 3)])
def test_the_positions_take_their_own_clip(env_id, positions):
    o, g = H.RunningStats.init(10 if env_id.startswith("FetchReach") else 25), H.RunningStats.init(3)  # Fetch's
    clips = lambda config: [np.broadcast_to(n[2], n[0].shape) for n in H.norm_of(config | dict(env_id=env_id), o, g)]
    obs, goal = clips(dict(norm_clip=5.0, norm_clip_positions=20.0))
    assert list(obs) == [20.0] * positions + [5.0] * (len(obs) - positions) and list(goal) == [20.0] * 3
    for config in (dict(norm_clip=2.5, norm_clip_positions=None), {}):  # unset: --norm-clip; before both: App. A.4's 5
        obs, goal = clips(config)
        assert set(obs) == set(goal) == {config.get("norm_clip", 5.0)}


def test_a_saved_model_evaluates_at_its_runs_norm_clip(monkeypatch):
    seen = []
    monkeypatch.setattr(H, "evaluate", lambda envs, actor, norm, *rest: seen.append(norm[0][2].tolist()) or {})
    model = H.model_like("FetchReach-v4", {})
    for config in ({"norm_clip": 2.5, "norm_clip_positions": 9.0}, {}):  # a run's; one from before the flags: 5
        H.evaluate_model("FetchReach-v4", config | {"env_id": "FetchReach-v4"}, model, 0, 1)
    assert seen == [[9.0] * 3 + [2.5] * 7, [5.0] * 10]


def gae_reference(r, v, nv, term, done, gamma, lam):
    """Plain-Python GAE and rewards-to-go for one env, time steps in order."""
    adv, ret, a_next, g_next = [0.0] * len(r), [0.0] * len(r), 0.0, 0.0
    for t in reversed(range(len(r))):
        if done[t]:
            a_next = 0.0
            g_next = 0.0 if term[t] else nv[t]  # truncation: bootstrap with V(s_T) of the final obs
        delta = r[t] + gamma * (0.0 if term[t] else nv[t]) - v[t]
        a_next = delta + gamma * lam * a_next
        g_next = r[t] + gamma * g_next
        adv[t], ret[t] = a_next, g_next
    return np.array(adv), np.array(ret)


def test_gae_matches_python_reference_with_truncation_and_termination():
    rng = np.random.default_rng(3)
    n, B = 9, 3
    r, v, nv = rng.normal(size=(n, B)), rng.normal(size=(n, B)), rng.normal(size=(n, B))
    term, trunc = np.zeros((n, B)), np.zeros((n, B))
    term[3, 0] = 1  # env 0: terminates at step 3, then a new episode truncated at the end
    trunc[5, 1] = 1  # env 1: truncated at step 5 (bootstrap), new episode
    trunc[-1] = 1  # every env is cut at the end of the batch
    done = np.maximum(term, trunc)
    adv, ret = H.gae(*(jnp.asarray(x, jnp.float32) for x in (r, v, nv, term, done)), 0.99, 0.95)
    for b in range(B):
        ea, er = gae_reference(r[:, b], v[:, b], nv[:, b], term[:, b], done[:, b], 0.99, 0.95)
        np.testing.assert_allclose(np.asarray(adv[:, b]), ea, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(ret[:, b]), er, rtol=1e-5, atol=1e-5)


def test_advantages_bootstrap_with_final_observation_value():
    """A Fetch episode is truncated at T: its last delta uses V(s_T), not V(s_{T-1}). Defects it fails on also:
    lambda not passed on, the standardisation over D dropped."""
    key = jax.random.PRNGKey(0)
    _, _, value = H.build_models(OD, GD, AD, 0.4, key)
    norm = (H.RunningStats.init(OD).params(), H.RunningStats.init(GD).params())
    obs = np.asarray(jax.random.normal(key, (2, T + 1, OD)))
    goal, rew = np.ones((2, GD), np.float32), -np.ones((2, T), np.float32)
    rew = rew * np.linspace(0.5, 1.5, 2 * T, dtype=np.float32).reshape(2, T)  # rewards that differ, so lambda shows
    adv, ret = H.advantages(value, norm, obs, goal, rew, 0.9, 0.8)  # lambda 0.8, no script's default
    v_final = value(H.net_input(norm, jnp.asarray(obs[:, T]), jnp.asarray(goal)))
    np.testing.assert_allclose(np.asarray(ret[-1]), rew[:, -1] + 0.9 * np.asarray(v_final), rtol=1e-5)
    # and the advantages are GAE(0.9, 0.8)'s (Eq. 32's estimator), standardised over D (Alg. 2 line 12): written
    # out here, the recursion A_t = delta_t + gamma lambda A_{t+1} with A_T = 0
    v = np.asarray(value(H.net_input(norm, jnp.asarray(obs.reshape(-1, OD)), jnp.repeat(goal, T + 1, 0)))).reshape(
        2, -1
    )
    raw, a_next = np.zeros((T, 2)), 0.0
    for t in reversed(range(T)):
        a_next = rew[:, t] + 0.9 * v[:, t + 1] - v[:, t] + 0.9 * 0.8 * a_next
        raw[t] = a_next
    np.testing.assert_allclose(np.asarray(adv), (raw - raw.mean()) / raw.std(), rtol=1e-4, atol=1e-5)


# ---------------------------------------------------------------- the interpolated policy loss (Eq. 36)
def setup_loss(seed=0, spread=0.05):
    ka, kc, kc2, kx = jax.random.split(jax.random.PRNGKey(seed), 4)
    actor, critic, _ = H.build_models(OD, GD, AD, 0.4, ka)
    critic2 = H.Critic(OD + GD, AD, kc2)
    x = jax.random.normal(kx, (64, OD + GD))
    a = actor(x) + 0.3 * jax.random.normal(kc, (64, AD))
    logp_old = actor.log_prob(x, a) + spread * jax.random.normal(kx, (64,))  # a ratio away from 1
    adv = jax.random.normal(kc2, (64,))
    xq = jax.random.normal(kc, (32, OD + GD))
    return actor, critic, critic2, x, a, logp_old, adv, xq


def grad_at(actor, critic, x, a, logp_old, adv, xq, nu, b=None):
    g = H.eqx.filter_grad(
        lambda m: H.policy_loss(m, critic, x, a, logp_old, adv, xq, nu, nu if b is None else b, 0.2)[0]
    )
    return g(actor)


def flat(tree):
    return jnp.concatenate([jnp.ravel(x) for x in jax.tree.leaves(H.eqx.filter(tree, H.eqx.is_array))])


@pytest.mark.parametrize("nu", [0.0, 0.3, 1.0])
def test_policy_gradient_interpolates(nu):
    actor, critic, _, x, a, lp, adv, xq = setup_loss()
    g_ppo, g_q = (
        flat(grad_at(actor, critic, x, a, lp, adv, xq, 0.0)),
        flat(grad_at(actor, critic, x, a, lp, adv, xq, 1.0)),
    )
    g = flat(grad_at(actor, critic, x, a, lp, adv, xq, nu))
    np.testing.assert_allclose(np.asarray(g), np.asarray((1 - nu) * g_ppo + nu * g_q), rtol=1e-4, atol=1e-6)
    assert float(jnp.abs(g_ppo).max()) > 1e-4 and float(jnp.abs(g_q).max()) > 1e-4


def test_nu_zero_is_ppo_and_ignores_the_critic():
    actor, critic, critic2, x, a, lp, adv, xq = setup_loss(1, spread=0.3)  # ratios spread past the clip
    g1, g2 = grad_at(actor, critic, x, a, lp, adv, xq, 0.0), grad_at(actor, critic2, x, a, lp, adv, xq, 0.0)
    np.testing.assert_array_equal(np.asarray(flat(g1)), np.asarray(flat(g2)))

    def ppo_clip(m):  # written independently: the PPO-clip surrogate of Schulman et al. (2017)
        mu, ls = jax.vmap(m.mean)(x), m.log_std
        logp = (-0.5 * ((a - mu) / jnp.exp(ls)) ** 2 - ls - 0.5 * jnp.log(2 * jnp.pi)).sum(-1)
        r = jnp.exp(logp - lp)
        return -jnp.mean(jnp.minimum(r * adv, jnp.clip(r, 0.8, 1.2) * adv))

    r = np.exp(np.asarray(actor.log_prob(x, a) - lp))
    clipped = (r > 1.2) & (adv > 0) | (r < 0.8) & (adv < 0)  # the samples whose gradient the clip removes
    assert 0.1 < clipped.mean() < 0.9, clipped.mean()  # so a clip that never bites, or bites the wrong side, fails
    np.testing.assert_allclose(
        np.asarray(flat(g1)), np.asarray(flat(H.eqx.filter_grad(ppo_clip)(actor))), rtol=1e-4, atol=1e-7
    )


def test_q_term_does_not_move_log_std():
    actor, critic, _, x, a, lp, adv, xq = setup_loss(2)
    g = grad_at(actor, critic, x, a, lp, adv, xq, 1.0)
    assert np.all(np.asarray(g.log_std) == 0.0)
    assert float(jnp.abs(flat(g.mean)).max()) > 0


def run_policy_phase(seed, iters, lr, nu, mix="sum", **flags):
    """One policy phase on random data; returns (actor, critic, norm, q_obs, q_goal, x, a, new actor, stats)."""
    actor, critic, _, x, a, lp, adv, xq = setup_loss(seed)
    norm = (H.RunningStats.init(OD).params(), H.RunningStats.init(GD).params())
    obs, goal = np.asarray(x[:, :OD]), np.asarray(x[:, OD:])
    data = H.OnPolicyBatch(obs, goal, np.asarray(a), np.asarray(adv))
    q_obs, q_goal = np.repeat(obs[None, :32], iters, 0), np.repeat(goal[None, :32], iters, 0)
    args, opt_state = (
        H.Args(**{"policy_lr": lr, "mix": mix, "action_l2": 0.0, "learn_std": True, **flags}),
        H.optax.adam(lr).init(H.eqx.filter(actor, H.eqx.is_array)),
    )
    opt_state = opt_state if mix == "sum" else (opt_state, opt_state)
    new_actor, _, stats = H.policy_phase(
        actor, opt_state, critic, norm, data, q_obs, q_goal, jnp.float32(nu), jnp.float32(nu), args
    )
    return actor, critic, norm, q_obs, q_goal, x, a, new_actor, stats


def test_the_kl_stop_halts_at_the_first_step_past_target_kl():
    """The original HER code's rule (not spinningup's 1.5 x): the phase takes n steps, where the KL of n steps
    without a stop is past target_kl and that of n - 1 steps is not. Defect it fails on: the factor 1.5 added."""
    n = int(run_policy_phase(4, 40, 3e-4, 0.5, "update", target_kl=0.01)[-1]["pi_iters"])
    kl = {k: float(run_policy_phase(4, k, 3e-4, 0.5, "update", target_kl=1e9)[-1]["approx_kl"]) for k in (n - 1, n)}
    assert 1 < n < 40 and kl[n - 1] <= 0.01 < kl[n] < 0.015, (n, kl)  # below 1.5 x: a factor of 1.5 would step on


def test_the_decoupled_weight_is_pi_theta_k_over_the_behaviour_truncated_at_1():
    """--ppo-correction decoupled: each PPO sample weighted by min(1, pi_theta_k(a|s) / b(a|s)). Defect it fails on:
    the ratio inverted, or not truncated."""
    logp_old, logp_b = jnp.log(jnp.array([0.5, 2.0, 1.0])), jnp.zeros(3)  # pi_theta_k / b = 0.5, 2, 1
    np.testing.assert_allclose(np.asarray(H.ppo_weight(logp_old, logp_b)), [0.5, 1.0, 1.0], rtol=1e-6)
    assert H.ppo_weight(logp_old, None) == 1.0


def test_policy_phase_climbs_q_through_the_mean_only():
    """nu = 1: the phase ascends Q_w and moves the mean network only. (Q_w is frozen in this phase by construction:
    policy_phase takes the critic and never returns one, so no test of it could fail; the gradient that must not
    reach the critic is checked where it could, in test_q_term_does_not_move_log_std and the loss tests.)
    Defects it fails on: q_loss with lax.stop_gradient on mu (no ascent); the Q term reaching log_std."""
    actor, critic, norm, q_obs, q_goal, x, a, new_actor, stats = run_policy_phase(3, 10, 3e-3, 1.0)
    xq0 = H.net_input(norm, q_obs[0], q_goal[0])
    assert float(critic(xq0, new_actor(xq0)).mean()) > float(critic(xq0, actor(xq0)).mean())  # ascends Q
    assert int(stats["pi_iters"]) == 10  # nu = 1: no KL early stop
    assert np.array_equal(np.asarray(new_actor.log_std), np.asarray(actor.log_std))  # nu = 1: Q term only


def test_kl_early_stop_when_nu_below_one():
    # big steps (lr 3e-2): the KL passes 0.01 (the original HER code's rule) within a few of the 40 iterations
    *_, st = run_policy_phase(4, 40, 3e-2, 0.5)
    assert 0 < int(st["pi_iters"]) < 40 and float(st["approx_kl"]) > 0.01  # the KL that stopped it is logged


def test_steps_after_the_kl_stop_move_nothing():
    """A phase that the KL stop halted after n steps leaves the actor as a phase of n steps without a stop would:
    the step that crossed the threshold is undone and the later ones are skipped, not merely left unlogged.
    Defect it fails on: the crossing step's update kept (the jnp.where on `stopped` dropped)."""
    for mix in ("sum", "update"):
        *_, halted, st = run_policy_phase(4, 40, 3e-2, 0.5, mix)
        n = int(st["pi_iters"])
        assert 0 < n < 40, mix
        *_, plain, st_n = run_policy_phase(4, n, 3e-2, 0.5, mix, target_kl=1e9)
        assert int(st_n["pi_iters"]) == n, mix
        np.testing.assert_allclose(np.asarray(flat(halted)), np.asarray(flat(plain)), rtol=1e-6, atol=1e-7, err_msg=mix)


def test_kl_stop_ppo_halts_the_ppo_term_and_lets_the_q_term_go_on():
    """--kl-stop ppo: the KL stop ends the PPO term's steps at the same step as --kl-stop both, and the Q term takes
    the rest of the 40, climbing Q further while log sigma (which only PPO moves) stays where PPO left it (with
    --mix update, an Adam per term: one shared Adam would carry PPO's momentum on, so --mix sum refuses it).
    Defect it fails on: the halted step kept as the old parameters (no Q steps after the stop)."""
    _, critic, norm, q_obs, q_goal, *_, both, st_both = run_policy_phase(4, 40, 3e-2, 0.5, "update")
    *_, ppo, st_ppo = run_policy_phase(4, 40, 3e-2, 0.5, "update", kl_stop="ppo")
    assert 0 < int(st_ppo["pi_iters"]) == int(st_both["pi_iters"]) < 40
    np.testing.assert_array_equal(np.asarray(ppo.log_std), np.asarray(both.log_std))
    xq = H.net_input(norm, q_obs[0], q_goal[0])
    assert float(critic(xq, ppo(xq)).mean()) > float(critic(xq, both(xq)).mean()) + 1e-3


def test_no_learn_std_keeps_sigma_constant():
    """--no-learn-std (Sec. 4.2's constant sigma): the phase moves the mean and not log sigma."""
    for mix in ("sum", "update"):
        actor, *_, new, _ = run_policy_phase(4, 10, 3e-3, 0.5, mix, learn_std=False)
        np.testing.assert_array_equal(np.asarray(new.log_std), np.asarray(actor.log_std), err_msg=mix)
        *_, learned, _ = run_policy_phase(4, 10, 3e-3, 0.5, mix)
        assert not np.array_equal(np.asarray(learned.log_std), np.asarray(actor.log_std)), mix


def test_nu_schedule_follows_section_6_3_5():
    args = H.Args(nu=1.0, nu_end=0.0, nu_hold_epochs=400, nu_step=0.2, nu_step_every=100)
    got = [H.nu_at(e, args) for e in (0, 399, 400, 499, 500, 700, 800, 999)]
    np.testing.assert_allclose(got, [1.0, 1.0, 0.8, 0.8, 0.6, 0.2, 0.0, 0.0], atol=1e-12)
    assert H.nu_at(900, H.Args(nu=0.4)) == 0.4  # no nu_end: constant


def test_sample_batches_shapes_and_eta(compute_reward):
    buf = fill(H.buffer_init(8, T, OD, GD, AD), 8)
    rng = np.random.default_rng(0)
    b = H.sample_batches(buf, rng, 6, 4, 0.5, compute_reward)
    assert b.obs.shape == (6, 4, OD) and b.goal.shape == (6, 4, GD) and b.reward.shape == (6, 4)
    r = H.sample_batches(buf, rng, 6, 4, 0.5, compute_reward, recent=True)
    assert np.all(r.obs == r.obs[:1])  # the newest 4 transitions in every batch ...
    assert np.all(r.obs[:, :, 0] == 7) and sorted(r.obs[0, :, 1].tolist()) == [1, 2, 3, 4]  # (uid 7, steps 1-4)
    assert not np.all(r.goal == r.goal[:1])  # ... relabelled afresh each time


def test_approx_kl_is_that_of_the_policy_the_phase_returns():
    """losses/approx_kl is KL(pi_theta_k || pi_theta) of the returned policy, whether or not the KL stop came.
    Defect it fails on: the KL logged at the last step taken, one update before the returned policy."""
    for target_kl in (1e9, 0.01):  # no stop in 10 steps; a stop within them
        actor, _, norm, *_, x, a, new, st = run_policy_phase(4, 10, 3e-2, 0.5, target_kl=target_kl)
        xn = H.net_input(norm, np.asarray(x[:, :OD]), np.asarray(x[:, OD:]))
        kl = float(jnp.mean(actor.log_prob(xn, a) - new.log_prob(xn, a)))
        np.testing.assert_allclose(float(st["approx_kl"]), kl, rtol=1e-4, atol=1e-7)
        assert (int(st["pi_iters"]) < 10) == (target_kl == 0.01) and kl > 0


def test_gaussian_kl_is_the_expectation_the_sample_on_d_estimates():
    """gaussian_kl is KL(pi_theta_k || pi_theta): the mean of log pi_theta_k - log pi_theta over actions drawn from
    pi_theta_k (a Monte Carlo of 20,000 per state), 0 for one policy, positive for two, sigma's change included."""
    actor, _, _, x, *_ = setup_loss(5)
    other = H.eqx.tree_at(lambda t: t.log_std, actor, actor.log_std + 0.1)
    other = H.eqx.tree_at(lambda t: t.mean.layers[-1].bias, other, other.mean.layers[-1].bias + 0.05)
    eps = jax.random.normal(jax.random.PRNGKey(6), (20_000, *x.shape[:1], AD)) * jnp.exp(actor.log_std)
    a = actor(x)[None] + eps
    mc = jnp.mean(jax.vmap(lambda a: actor.log_prob(x, a) - other.log_prob(x, a))(a))
    np.testing.assert_allclose(float(H.gaussian_kl(actor, other, x)), float(mc), rtol=0.02)
    assert float(H.gaussian_kl(actor, actor, x)) == 0.0 and float(H.gaussian_kl(actor, other, x)) > 0.005


def test_the_exact_kl_stop_reads_no_action():
    """--kl-estimate exact: with a zero learning signal the phase follows the Q term alone, so D's actions move
    nothing but the sampled estimate; moved by 0.5, they change where the `sample` stop comes (after 13 steps, then
    3) and not where the `exact` one does (8), and the KL logged is gaussian_kl of the policy returned.
    Defect it fails on: the stop reading aux["approx_kl"] whatever --kl-estimate says."""

    def phase(shift, estimate):
        actor, critic, _, x, a, lp, adv, xq = setup_loss(4)
        norm = (H.RunningStats.init(OD).params(), H.RunningStats.init(GD).params())
        obs, goal = np.asarray(x[:, :OD]), np.asarray(x[:, OD:])
        data = H.OnPolicyBatch(obs, goal, np.asarray(a) + shift, np.zeros(len(obs), np.float32))
        q_obs, q_goal = np.repeat(obs[None, :32], 40, 0), np.repeat(goal[None, :32], 40, 0)
        args = H.Args(action_l2=0.0, kl_estimate=estimate)  # policy-lr 3e-4, target-kl 0.01: the defaults
        state = H.optax.adam(3e-4).init(H.eqx.filter(actor, H.eqx.is_array))
        new, _, st = H.policy_phase(actor, (state, state), critic, norm, data, q_obs, q_goal, 0.5, 0.5, args)
        return actor, new, st, H.net_input(norm, obs, goal)

    n = {e: [int(phase(s, e)[2]["pi_iters"]) for s in (0.0, 0.5)] for e in ("sample", "exact")}
    assert n["exact"][0] == n["exact"][1] and 0 < n["exact"][0] < 40, n
    assert n["sample"][0] != n["sample"][1], n
    actor, new, st, x = phase(0.5, "exact")
    np.testing.assert_allclose(float(st["approx_kl"]), float(H.gaussian_kl(actor, new, x)), rtol=1e-5)
    assert float(st["approx_kl"]) > 0.01


def test_q_target_max_is_logged_before_the_clip():
    """losses/q_target_max shows where Q_w' runs away even while --clip-target (the default) holds the targets in
    [-1/(1-gamma), 0]. Defect it fails on: the max taken after the clip (0 in every row of every run)."""
    actor, critic, *_ = setup_loss(5)
    last = critic.net.layers[-1]
    runaway = H.eqx.tree_at(lambda c: c.net.layers[-1].bias, critic, last.bias + 10.0)  # Q_w' near +10
    rng = np.random.default_rng(0)
    z = lambda *shape: rng.standard_normal((3, 16, *shape)).astype(np.float32)
    batches = H.Transition(z(OD), z(GD), z(AD), -np.ones((3, 16), np.float32), z(OD))
    norm = (H.RunningStats.init(OD).params(), H.RunningStats.init(GD).params())
    opt_state = H.optax.adam(1e-3).init(H.eqx.filter(critic, H.eqx.is_array))
    *_, stats = H.critic_phase(critic, runaway, opt_state, actor, norm, batches, H.resolve_args(H.Args()))
    assert float(stats["q_target_max"]) > 5 and float(stats["q_target_mean"]) <= 0


def test_the_critic_phase_targets_the_target_critic_at_the_next_state_and_then_moves_it_by_polyak():
    """Alg. 2 lines 10-11: y = r + gamma Q_w'(s', g, mu(s', g)), clipped to [-1/(1-gamma), 0], then w' <- rho w' +
    (1 - rho) w once per phase. With the critic's learning rate at 0 its weights stay, so both have closed forms here.
    Defects it fails on: Q_w for Q_w', s for s', rho and 1 - rho swapped, the clip's lower bound wrong."""
    actor, critic, other, *_ = setup_loss(6)
    target = H.eqx.tree_at(lambda c: c.net.layers[-1].bias, other, other.net.layers[-1].bias - 5.0)  # y inside the clip
    rng = np.random.default_rng(2)
    z = lambda *shape: rng.standard_normal((2, 16, *shape)).astype(np.float32)
    batches = H.Transition(z(OD), z(GD), z(AD), -np.ones((2, 16), np.float32), z(OD))
    norm = (H.RunningStats.init(OD).params(), H.RunningStats.init(GD).params())
    args = H.replace(H.resolve_args(H.Args()), critic_lr=0.0)
    opt_state = H.optax.adam(0.0).init(H.eqx.filter(critic, H.eqx.is_array))
    new, new_target, _, stats = H.critic_phase(critic, target, opt_state, actor, norm, batches, args)
    xn = H.net_input(norm, batches.next_obs, batches.goal)
    y = [
        np.clip(r + args.gamma * np.asarray(target(x, actor(x))), -1 / (1 - args.gamma), 0)
        for r, x in zip(batches.reward, xn)
    ]
    assert -10 < np.mean(y) < -3  # inside the clip: the clip alone does not decide it
    np.testing.assert_allclose(float(stats["q_target_mean"]), np.mean(y), rtol=1e-5)
    rho = args.polyak
    assert 0.5 < rho < 1
    want = rho * flat(target) + (1 - rho) * flat(critic)
    np.testing.assert_allclose(np.asarray(flat(new_target)), np.asarray(want), rtol=1e-5, atol=1e-7)
    # a target far below the returns' range: every y at the clip's lower end, -1/(1-gamma) (--clip-target)
    low = H.eqx.tree_at(lambda c: c.net.layers[-1].bias, other, other.net.layers[-1].bias - 1e4)
    *_, stats = H.critic_phase(critic, low, opt_state, actor, norm, batches, args)
    np.testing.assert_allclose(float(stats["q_target_mean"]), -1 / (1 - args.gamma), rtol=1e-6)


def test_nu_annealing_at_the_defaults_ends_within_the_budget():
    """--nu-end alone anneals within the run: hold for 40% of its epochs, a step every 10% (Sec. 6.3.5's shape);
    with --thesis-settings the thesis' own 400 and 100 epochs. Defect it fails on: a fixed hold of 400 epochs,
    which at the defaults (epochs of 10k steps, 600k steps) never ends."""
    args = H.resolve_args(H.Args(env_id="FetchPush-v4", nu=1.0, nu_end=0.2))
    epochs = args.total_timesteps // (args.episodes_per_cycle * T_FETCH * args.cycles_per_epoch)
    assert (epochs, args.nu_hold_epochs, args.nu_step_every) == (60, 24, 6)
    assert H.nu_at(args.nu_hold_epochs - 1, args) == 1.0 and H.nu_at(epochs - 1, args) == pytest.approx(0.2)
    thesis = H.replace(H.cli_defaults(["--thesis-settings"]), env_id="FetchPush-v4", total_timesteps=40_000_000)
    thesis = H.resolve_args(H.replace(thesis, nu_end=0.0))  # Fig. 13's 1000 epochs
    assert (thesis.nu_hold_epochs, thesis.nu_step_every) == (400, 100)
    own = H.resolve_args(H.Args(env_id="FetchPush-v4", nu_end=0.0, nu_hold_epochs=3, nu_step_every=2))
    assert (own.nu_hold_epochs, own.nu_step_every) == (3, 2)  # given flags win


def test_the_hard_tasks_take_ddpg_hers_critic_gamma_and_exploration_and_given_flags_win():
    """FetchPickAndPlace and FetchSlide default to DDPG + HER's Q_w (3 x 256), gamma 0.98 and exploration (0.3, 0.2)
    over 1.3M / 2M steps, PickAndPlace with K = 16 and the positions' clip at 10; FetchPush and FetchReach keep the
    thesis' (2 x 100, 0.99, App. A.5's 0.2, 0.6) and K = 8, their positions clipped at --norm-clip; --thesis-settings
    keeps the thesis' on every task, and a flag given wins over either."""
    keys = "critic_width critic_depth gamma random_eps noise_eps her_k norm_clip_positions total_timesteps".split()
    got = lambda a: tuple(getattr(H.resolve_args(a), k) for k in keys)
    assert got(H.Args(env_id="FetchPush-v4")) == (100, 2, 0.99, 0.2, 0.6, 8, None, 600_000)
    assert got(H.Args(env_id="FetchReach-v4")) == (100, 2, 0.99, 0.2, 0.6, 8, None, 20_000)
    assert got(H.Args(env_id="FetchPickAndPlace-v4")) == (256, 3, 0.98, 0.3, 0.2, 16, 10.0, 1_300_000)
    assert got(H.Args(env_id="FetchSlide-v4")) == (256, 3, 0.98, 0.3, 0.2, 8, None, 2_000_000)
    for env_id in ("FetchPickAndPlace-v4", "FetchSlide-v4"):
        thesis = H.replace(H.cli_defaults(["--thesis-settings"]), env_id=env_id)
        assert got(thesis) == (100, 2, 0.99, 0.2, 0.6, 8, None, 4_000_000)
    given = dict(critic_width=64, critic_depth=1, gamma=0.95, random_eps=0.0, noise_eps=0.1, her_k=2)
    given |= dict(norm_clip_positions=3.0, total_timesteps=5000)
    for env_id in ("FetchPush-v4", "FetchPickAndPlace-v4", "FetchSlide-v4"):
        assert got(H.Args(env_id=env_id, **given)) == tuple(given.values())


def test_resume_refuses_a_config_whose_defaults_have_moved_since(tmp_path):
    """--resume re-resolves the run's config.json: a value stored as unset that now resolves otherwise (a
    FetchPickAndPlace run from before its positions' clip became 10 stored None, meaning --norm-clip's 5) would change
    the run's learning mid-way, so it is refused in one line; the same run as written today resumes."""
    cfg = asdict(H.resolve_args(H.Args(env_id="FetchPickAndPlace-v4", exp_name="old"))) | dict(script=H.SCRIPT)
    assert cfg["norm_clip_positions"] == 10.0
    for clip, ok in (None, False), (10.0, True):
        run = tmp_path / f"clip{clip}"
        run.mkdir()
        (run / "config.json").write_text(json.dumps(cfg | dict(norm_clip_positions=clip)))
        saved = dict(script=H.SCRIPT, config=cfg | dict(norm_clip_positions=clip), global_step=0, progress_bytes=0)
        (run / H.CHECKPOINT).write_bytes(pickle.dumps(saved))
        (run / "progress.csv").write_text("")
        if ok:
            assert H.load_run(H.Args(resume=str(run)), ["--resume"])[0].norm_clip_positions == 10.0
        else:
            with pytest.raises(H.UsageError, match="another version of ppgi_her.py: its norm_clip_positions None now"):
                H.load_run(H.Args(resume=str(run)), ["--resume"])


def test_a_config_written_before_a_field_existed_resumes_with_the_value_that_reproduces_it(tmp_path):
    """--policy-batch-size came after runs were written with M = --batch-size and no such field: their config.json
    and checkpoint resume with M = their N (ADDED), not refused as another version's. Defect it fails on: ADDED
    left out of read_config or of the checkpoint's config (refused in one line as another version's, or as another
    run's checkpoint)."""
    cfg = asdict(H.resolve_args(H.Args(env_id="FetchSlide-v4", batch_size=2048))) | dict(script=H.SCRIPT)
    old = {k: v for k, v in cfg.items() if k != "policy_batch_size"}
    run = tmp_path / "old"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(old))
    (run / H.CHECKPOINT).write_bytes(pickle.dumps(dict(script=H.SCRIPT, config=old, global_step=0, progress_bytes=0)))
    (run / "progress.csv").write_text("")
    args = H.load_run(H.Args(resume=str(run)), ["--resume"])[0]
    assert (args.batch_size, args.policy_batch_size) == (2048, 2048)
    assert args == H.check_args(H.Args(**{k: v for k, v in cfg.items() if k != "script"}))


def test_an_added_field_is_filled_only_in_configs_of_the_script_it_was_added_to():
    """ppgi.py and ppgi_cv.py have always had --policy-batch-size (M 4000 against N 256): a config of theirs without it
    is damaged, not older, and is refused as before; ppgi_her.py's gets M = N. Defect it fails on: the fill not
    limited to hindsight configs (a locomotion run resumed at M = 256)."""
    import ppgi  # noqa: PLC0415

    assert "policy_batch_size" not in ppgi.with_added(dict(env_id="Hopper-v5", batch_size=256))
    assert H.with_added(dict(env_id="FetchPush-v4", batch_size=256, her_k=8))["policy_batch_size"] == 256
    assert H.with_added(dict(batch_size=256, her_k=8, policy_batch_size=64))["policy_batch_size"] == 64


def test_an_nu_end_the_run_never_reaches_is_refused():
    """An annealing whose hold outlasts the run would leave nu where it started without a word: refused, one line.
    A last, partial epoch counts (600.1k steps at the defaults are 61 epochs, the last one cycle long)."""
    with pytest.raises(H.UsageError, match="^--nu-end never takes effect: nu is held 60 epochs, the run has 60$"):
        H.resolve_args(H.Args(env_id="FetchPush-v4", nu_end=0.0, nu_hold_epochs=60))
    with pytest.raises(H.UsageError, match="held 400 epochs, the run has 100$"):  # the thesis' hold, 4M steps
        H.resolve_args(H.replace(H.cli_defaults(["--thesis-settings"]), env_id="FetchPush-v4", nu_end=0.0))
    assert H.resolve_args(H.Args(env_id="FetchPush-v4", nu_end=0.0, nu_hold_epochs=59)).nu_hold_epochs == 59
    partial = H.Args(env_id="FetchPush-v4", nu_end=0.0, nu_hold_epochs=60, total_timesteps=600_100)
    assert H.nu_at(60, H.resolve_args(partial)) == pytest.approx(0.6)
    assert H.resolve_args(H.Args(env_id="FetchPush-v4", nu_hold_epochs=60)).nu_end is None  # no annealing asked


@pytest.mark.parametrize("explore", [(0.2, 0.6), (0.3, 0.5), (1.0, 0.6), None])
def test_behaviour_logp_is_the_density_make_policy_samples_from(explore):
    """b is the density make_policy samples from: App. A.5's mixture, uniform on the box with probability random_eps
    and else N(mu, noise_eps^2), or N(mu, sigma^2) itself. Checked three ways: the sampler's uniform share (on a wide
    box, where uniform draws lie far from mu), b against the mixture's closed form, and E_b[pi_theta_k / b] = 1 at
    the sampled actions (where pi's support lies within b's). Defects it fails on: the uniform part, noise_eps or
    random_eps left out of b, or fixed at App. A.5's 0.2 / 0.6 in either function."""
    actor, *_ = setup_loss(6)
    box = gym.spaces.Box(-1.0, 1.0, (AD,), np.float32)
    norm = (H.RunningStats.init(OD).params(), H.RunningStats.init(GD).params())
    obs, goal = np.zeros((40_000, OD), np.float32), np.full((40_000, GD), 0.3, np.float32)
    a = H.make_policy(actor, norm, np.random.default_rng(0), box, explore)(obs, goal)
    logp_b = H.behaviour_logp(actor, norm, obs, goal, a, box, explore)
    logp_k = np.asarray(actor.log_prob(H.net_input(norm, obs, goal), a))  # pi_theta_k = N(mu, sigma^2), sigma 0.4
    if explore is None:  # b is pi_theta_k itself: weight 1
        np.testing.assert_allclose(logp_b, logp_k, rtol=1e-4, atol=1e-4)
        return
    p, std = explore
    if p < 1:
        assert abs(np.exp(logp_k - logp_b).mean() - 1) < 0.03
    mu = np.asarray(jax.vmap(actor.mean)(H.net_input(norm, obs, goal)), np.float64)
    gauss = np.prod(np.exp(-0.5 * ((a - mu) / std) ** 2) / (std * np.sqrt(2 * np.pi)), -1)
    uniform = np.all(np.abs(a) <= 1, -1) / 2.0**AD  # the box [-1, 1]^AD
    np.testing.assert_allclose(logp_b, np.log((1 - p) * gauss + p * uniform), rtol=1e-4, atol=1e-4)
    wide = gym.spaces.Box(-100.0, 100.0, (AD,), np.float32)
    a = H.make_policy(actor, norm, np.random.default_rng(1), wide, explore)(obs, goal)
    assert abs((np.abs(a - mu).max(-1) > 5 * std).mean() - p) < 0.015  # the rest lie within 5 stds of mu


def test_lifted_counts_the_episodes_whose_object_rose_5_cm():
    ag = np.zeros((3, T + 1, GD), np.float32)
    ag[:, :, 2] = 0.42  # on the table
    ag[0, 3:, 2] += 0.06  # lifted, then held
    ag[1, 2, 2] += 0.04  # nudged, not lifted
    ag[2, 1:, :2] += 0.3  # pushed along the table
    ep = H.Episodes(None, ag, None, None, None, None, None)
    assert H.lifted(ep) == pytest.approx(1 / 3)


def test_evaluation_starts_are_rng_states_alone():
    """What evaluation sends to each env process per episode is the RNG state (a small dict), not the env's MjData:
    a pickled MjData carries its MjModel (about 9 MB for Fetch), and every one unpickled stays in the process's
    memory (mujoco 3.11), so the eval processes grew by gigabytes within 200k steps until the OOM killer came."""
    env = H.make_env("FetchPush-v4")()
    env.reset(seed=3)
    starts = H.episode_starts(env, 3)
    assert all(isinstance(s, dict) and "data" not in s for s in starts) and len(H.pickle.dumps(starts)) < 10_000
    again = H.make_env("FetchPush-v4")()
    again.reset(seed=99)
    again.rng = starts[1]  # set to the second start and reset: the second episode of `env`
    replay = H.make_env("FetchPush-v4")()
    replay.reset(seed=3)
    replay.reset()
    np.testing.assert_array_equal(again.reset()[0]["desired_goal"], replay.reset()[0]["desired_goal"])
