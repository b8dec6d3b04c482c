"""Unit tests of ppgi.py and ppgi_cv.py: the interpolated gradient, the control variate, eta sampling,
terminal handling in the Q target, GAE and the rollout."""

import pickle

import equinox as eqx
import gymnasium as gym
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import optax
import pytest

import ppgi
import ppgi_cv
import ppgi_her

OD, AD = 5, 2
SCRIPTS = [ppgi, ppgi_cv]


def flat(tree):
    return jnp.concatenate([jnp.ravel(x) for x in jax.tree.leaves(eqx.filter(tree, eqx.is_array))])


def setup(module, seed=0, n=64, spread=0.05):
    ka, kx, kn, kq, kd = jax.random.split(jax.random.PRNGKey(seed), 5)
    actor, critic, _ = module.build_models(OD, AD, np.exp(-0.5), ka)
    x = jax.random.normal(kx, (n, OD))
    a = actor(x) + 0.6 * jax.random.normal(kn, (n, AD))
    logp_old = actor.log_prob(x, a) + spread * jax.random.normal(kq, (n,))  # ratios away from 1
    adv = jax.random.normal(kd, (n,))  # its own key: drawn from logp_old's, each ratio would move against its sign
    return actor, critic, x, a, logp_old, adv, jax.random.normal(kn, (32, OD))


def grad(module, actor, critic, x, a, lp, signal, xq, nu, b):
    return flat(eqx.filter_grad(lambda m: module.policy_loss(m, critic, x, a, lp, signal, xq, nu, b, 0.2)[0])(actor))


@pytest.mark.parametrize("module", SCRIPTS, ids=lambda m: m.__name__)
@pytest.mark.parametrize("nu", [0.0, 0.2, 1.0])
def test_gradient_is_the_interpolation_of_ppo_and_q_gradients(module, nu):
    actor, critic, x, a, lp, adv, xq = setup(module)
    g_ppo = grad(module, actor, critic, x, a, lp, adv, xq, 0.0, 0.0)
    g_q = grad(module, actor, critic, x, a, lp, adv, xq, 1.0, 1.0)
    g = grad(module, actor, critic, x, a, lp, adv, xq, nu, nu)
    np.testing.assert_allclose(np.asarray(g), np.asarray((1 - nu) * g_ppo + nu * g_q), rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("module", SCRIPTS, ids=lambda m: m.__name__)
def test_nu_zero_gradient_is_plain_ppo_clip(module):
    actor, critic, x, a, lp, adv, xq = setup(module, 1, spread=0.3)  # ratios spread past the clip
    r = np.exp(np.asarray(actor.log_prob(x, a) - lp))
    clipped = (r > 1.2) & (adv > 0) | (r < 0.8) & (adv < 0)  # the samples whose gradient the clip removes
    assert 0.1 < clipped.mean() < 0.9, clipped.mean()  # so a clip that never bites, or bites the wrong side, fails

    def ppo_clip(m):  # written independently of the scripts
        mu, ls = jax.vmap(m.mean)(x), m.log_std
        logp = (-0.5 * ((a - mu) / jnp.exp(ls)) ** 2 - ls - 0.5 * jnp.log(2 * jnp.pi)).sum(-1)
        r = jnp.exp(logp - lp)
        return -jnp.mean(jnp.minimum(r * adv, jnp.clip(r, 0.8, 1.2) * adv))

    expect = flat(eqx.filter_grad(ppo_clip)(actor))
    np.testing.assert_allclose(
        np.asarray(grad(module, actor, critic, x, a, lp, adv, xq, 0.0, 0.0)), np.asarray(expect), rtol=1e-4, atol=1e-7
    )
    other = module.Critic(OD, AD, jax.random.PRNGKey(9))
    np.testing.assert_array_equal(
        np.asarray(grad(module, actor, other, x, a, lp, adv, xq, 0.0, 0.0)),
        np.asarray(grad(module, actor, critic, x, a, lp, adv, xq, 0.0, 0.0)),
    )


@pytest.mark.parametrize("module", SCRIPTS, ids=lambda m: m.__name__)
def test_q_term_reaches_the_mean_network_only(module):
    actor, critic, x, a, lp, adv, xq = setup(module, 2)
    g = eqx.filter_grad(lambda m: module.policy_loss(m, critic, x, a, lp, adv, xq, 1.0, 1.0, 0.2)[0])(actor)
    assert np.all(np.asarray(g.log_std) == 0.0) and float(jnp.abs(flat(g.mean)).max()) > 0


# ---------------------------------------------------------------- the control variate (Eq. 37)
class LinearCritic(eqx.Module):
    w: jax.Array
    v: jax.Array

    def __call__(self, x, a):
        return x @ self.w + a @ self.v


class QuadraticCritic(eqx.Module):
    c: jax.Array

    def __call__(self, x, a):
        return -jnp.sum((a - self.c) ** 2, -1) + x.sum(-1)


class ZeroCritic(eqx.Module):
    def __call__(self, x, a):
        return jnp.zeros(x.shape[0])


def test_qbar_is_exact_for_a_critic_linear_in_the_action():
    actor, _, x, *_ = setup(ppgi_cv)
    critic = LinearCritic(jnp.arange(OD, dtype=jnp.float32), jnp.array([1.5, -2.0]))
    for n in (1, 3):
        qbar = ppgi_cv.q_bar(critic, actor, x, jax.random.PRNGKey(n), n)
        np.testing.assert_allclose(np.asarray(qbar), np.asarray(critic(x, actor(x))), rtol=1e-5, atol=1e-5)


def test_qbar_approaches_the_gaussian_expectation_for_a_quadratic_critic():
    actor, _, x, *_ = setup(ppgi_cv)
    critic = QuadraticCritic(jnp.array([0.3, -0.2]))
    sigma2 = jnp.exp(2 * actor.log_std)
    exact = -jnp.sum((actor(x) - critic.c) ** 2 + sigma2, -1) + x.sum(-1)  # E[-(mu + e s - c)^2]
    errors = [
        float(jnp.abs(ppgi_cv.q_bar(critic, actor, x, jax.random.PRNGKey(0), n) - exact).mean()) for n in (1, 64, 4096)
    ]
    assert errors[0] > errors[1] > errors[2] and errors[2] < 0.03 * float(sigma2.sum()), errors


def test_cv_with_a_zero_critic_gives_ppgis_gradient():
    actor, _, x, a, lp, adv, xq = setup(ppgi_cv, 3)
    zero = ZeroCritic()
    a_w = ppgi_cv.control_variate(zero, actor, x, a, jax.random.PRNGKey(0), 4)
    assert np.all(np.asarray(a_w) == 0)
    for nu in (0.0, 0.2, 0.7):
        g_cv = grad(ppgi_cv, actor, zero, x, a, lp, adv - a_w, xq, nu, 1.0)  # Alg. 2 line 16: b = 1
        g = grad(ppgi, actor, zero, x, a, lp, adv, xq, nu, nu)  # line 18: b = nu
        np.testing.assert_allclose(np.asarray(g_cv), np.asarray(g), rtol=1e-6, atol=1e-8)


def test_control_variate_is_q_minus_qbar_and_has_no_gradient():
    actor, critic, x, a, *_ = setup(ppgi_cv, 4)
    a_w = ppgi_cv.control_variate(critic, actor, x, a, jax.random.PRNGKey(1), 2)
    np.testing.assert_allclose(
        np.asarray(a_w),
        np.asarray(critic(x, a) - ppgi_cv.q_bar(critic, actor, x, jax.random.PRNGKey(1), 2)),
        rtol=1e-5,
        atol=1e-5,
    )
    g = eqx.filter_grad(lambda m: ppgi_cv.control_variate(critic, m, x, a, jax.random.PRNGKey(1), 2).sum())(actor)
    assert float(jnp.abs(flat(g)).max()) == 0.0


# ---------------------------------------------------------------- replay buffer and eta
def filled_buffer(module, capacity, n):
    buf = module.buffer_init(capacity, OD, AD)
    for start in range(0, n, 7):  # several adds, wrapping when n > capacity
        k = min(7, n - start)
        ids = jnp.arange(start, start + k, dtype=jnp.float32)
        buf = module.buffer_add(
            buf,
            module.Transition(
                jnp.repeat(ids[:, None], OD, 1), jnp.zeros((k, AD)), ids, jnp.zeros((k, OD)), jnp.zeros(k)
            ),
        )
    return buf


@pytest.mark.parametrize("module", SCRIPTS, ids=lambda m: m.__name__)
@pytest.mark.parametrize("n_added", [30, 100])  # 100 > capacity 50: the buffer has wrapped
def test_eta_recent_draws_exactly_the_newest_m(module, n_added):
    buf = filled_buffer(module, 50, n_added)
    idx = module.sample_indices(jax.random.PRNGKey(0), buf, 20, recent=True)
    assert sorted(np.asarray(buf.data.reward[idx]).tolist()) == list(range(n_added - 20, n_added))


@pytest.mark.parametrize("module", SCRIPTS, ids=lambda m: m.__name__)
def test_eta_random_draws_from_the_whole_filled_buffer_only(module):
    buf = filled_buffer(module, 50, 30)
    idx = np.asarray(module.sample_indices(jax.random.PRNGKey(0), buf, 5000))
    assert set(idx.tolist()) == set(range(30))  # every filled slot, never an unfilled one
    full = filled_buffer(module, 50, 100)
    assert set(np.asarray(module.sample_indices(jax.random.PRNGKey(1), full, 5000)).tolist()) == set(range(50))


def policy_phase_on(module, iters, mix, target_kl, nu=0.5, lr=3e-2):
    """One policy phase (nu = 0.5 unless given, big steps) on random data; eta = recent, so every step draws the
    same M states whatever the number of steps. b = nu, as in ppgi.py (ppgi_cv.py trains with b = 1: the KL stop
    is the same rule either way). Returns (actor, steps taken, the KL of the actor returned)."""
    actor, critic, x, a, _, signal, _ = setup(module, 4)
    args = module.Args(policy_lr=lr, pi_iters=iters, mix=mix, target_kl=target_kl, eta="recent", policy_batch_size=32)
    opt = module.optax.adam(args.policy_lr).init(eqx.filter(actor, eqx.is_array))
    data = module.OnPolicyBatch(x, a, signal)
    nu = jnp.float32(nu)
    new, _, stats = module.policy_phase(
        actor,
        opt if mix == "sum" else (opt, opt),
        critic,
        data,
        filled_buffer(module, 50, 50),
        jax.random.PRNGKey(0),
        nu,
        nu,
        args,
    )
    return new, int(stats["pi_iters"]), float(stats["approx_kl"])


@pytest.mark.parametrize("module", SCRIPTS, ids=lambda m: m.__name__)
@pytest.mark.parametrize("mix", ["sum", "update"])
def test_steps_after_the_kl_stop_move_nothing(module, mix):
    """A phase that the KL stop halted after n steps leaves the actor as a phase of n steps without a stop would:
    the step that crossed 1.5 x target_kl is undone and the later ones are skipped, not merely left unlogged.
    Defect it fails on: the crossing step's update kept (the jnp.where on `stopped` dropped)."""
    halted, n, _ = policy_phase_on(module, 80, mix, 0.01, lr=1e-4)
    assert 1 < n < 80  # at 1e-4, 4 steps (sum) and 10 (update)
    plain, n_plain, _ = policy_phase_on(module, n, mix, 1e9, lr=1e-4)
    assert n_plain == n
    np.testing.assert_allclose(np.asarray(flat(halted)), np.asarray(flat(plain)), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("module", SCRIPTS, ids=lambda m: m.__name__)
def test_the_kl_stop_halts_at_the_first_step_past_1_5_times_target_kl(module):
    """spinningup's rule: the phase takes n steps, where the KL of n steps without a stop is past 1.5 x target_kl
    and that of n - 1 steps is not. Defect it fails on: the factor 1.5 dropped or changed."""
    _, n, _ = policy_phase_on(module, 80, "update", 0.01, lr=1e-4)
    kl = {k: policy_phase_on(module, k, "update", 1e9, lr=1e-4)[2] for k in (n - 1, n)}
    assert 1 < n < 80 and kl[n - 1] <= 0.015 < kl[n], (n, kl)
    assert kl[n - 1] > 0.01  # the steps between 1 and 1.5 x target_kl are taken


@pytest.mark.parametrize("module", SCRIPTS, ids=lambda m: m.__name__)
def test_nu_one_takes_every_policy_step_however_far_the_kl(module):
    """Alg. 2 line 21 has no KL stop, and at nu = 1 there is no PPO term for one to guard: all pi_iters steps are
    taken though the Q term moves the policy far past 1.5 x target_kl. Defect it fails on: the stop's `nu < 1`
    dropped."""
    _, n, kl = policy_phase_on(module, 80, "sum", 0.01, nu=1.0, lr=1e-4)
    assert n == 80 and kl > 0.015, (n, kl)


# ---------------------------------------------------------------- terminal handling
@pytest.mark.parametrize("module", SCRIPTS, ids=lambda m: m.__name__)
def test_q_target_bootstraps_through_truncation_but_not_termination(module):
    actor, critic, x, *_ = setup(module, 5, n=4)
    b = module.Transition(
        x, jnp.zeros((4, AD)), jnp.array([1.0, 2.0, 3.0, 4.0]), x[::-1], jnp.array([1.0, 0.0, 1.0, 0.0])
    )
    y = module.q_target(critic, actor, b, 0.9)
    boot = critic(x[::-1], actor(x[::-1]))
    np.testing.assert_allclose(
        np.asarray(y), [1.0, 2.0 + 0.9 * float(boot[1]), 3.0, 4.0 + 0.9 * float(boot[3])], rtol=1e-5
    )


@pytest.mark.parametrize("module", SCRIPTS, ids=lambda m: m.__name__)
def test_the_critic_phase_targets_the_target_critic_at_the_next_state_moved_by_polyak_each_step(module):
    """Alg. 2 lines 10-11 (DDPG): y = r + gamma (1 - terminated) Q_w'(s', mu(s')), then w' <- rho w' + (1 - rho) w
    after every critic step. With the critic's learning rate at 0 its weights stay, and with every transition in B
    the same, each step's target has a closed form: after k steps w' = rho^k w'_0 + (1 - rho^k) w.
    Defects it fails on: Q_w for Q_w', s for s', rho and 1 - rho swapped, one Polyak update per phase."""
    actor, critic, x, *_ = setup(module, 6, n=2)
    target = module.Critic(OD, AD, jax.random.PRNGKey(11))
    row = module.Transition(x[0], jnp.zeros(AD), jnp.float32(-1.0), x[1], jnp.float32(0.0))
    buf = module.buffer_init(8, OD, AD)
    buf = module.buffer_add(buf, jax.tree.map(lambda v: jnp.stack([v] * 8), row))
    args = module.replace(module.Args(), critic_lr=0.0, polyak=0.8, critic_iters=3, batch_size=4)
    opt_state = optax.adam(0.0).init(eqx.filter(critic, eqx.is_array))
    _, new_target, _, stats = module.critic_phase(critic, target, opt_state, actor, buf, jax.random.PRNGKey(0), args)
    static = eqx.partition(target, eqx.is_array)[1]
    at = lambda k: eqx.combine(
        jax.tree.map(
            lambda t, w: 0.8**k * t + (1 - 0.8**k) * w,
            eqx.filter(target, eqx.is_array),
            eqx.filter(critic, eqx.is_array),
        ),
        static,
    )
    y = [-1.0 + args.gamma * float(at(k)(x[1:2], actor(x[1:2]))[0]) for k in range(3)]
    np.testing.assert_allclose(float(stats["q_target_mean"]), np.mean(y), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(flat(new_target)), np.asarray(flat(at(3))), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("module", [ppgi, ppgi_cv, ppgi_her], ids=lambda m: m.__name__)
def test_the_nu_schedule_holds_then_steps_toward_nu_end_down_or_up(module):
    """Sec. 6.3.5's annealing, in every script: hold nu, then a step of nu_step every nu_step_every epochs, never
    past nu_end, whichever way it goes. Defects it fails on: min for max (or the reverse), an off-by-one epoch."""
    kw = dict(nu_hold_epochs=10, nu_step=0.2, nu_step_every=5)
    epochs = (0, 9, 10, 14, 15, 20, 25, 40)
    down = [module.nu_at(e, module.Args(nu=1.0, nu_end=0.0, **kw)) for e in epochs]
    up = [module.nu_at(e, module.Args(nu=0.2, nu_end=0.8, **kw)) for e in epochs]
    np.testing.assert_allclose(down, [1.0, 1.0, 0.8, 0.8, 0.6, 0.4, 0.2, 0.0], atol=1e-12)
    np.testing.assert_allclose(up, [0.2, 0.2, 0.4, 0.4, 0.6, 0.8, 0.8, 0.8], atol=1e-12)


def gae_reference(r, v, nv, term, done, gamma, lam):
    adv, ret, a_next, g_next = [0.0] * len(r), [0.0] * len(r), 0.0, 0.0
    for t in reversed(range(len(r))):
        if done[t]:
            a_next, g_next = 0.0, (0.0 if term[t] else nv[t])
        a_next = r[t] + gamma * (0.0 if term[t] else nv[t]) - v[t] + gamma * lam * a_next
        g_next = r[t] + gamma * g_next
        adv[t], ret[t] = a_next, g_next
    return np.array(adv), np.array(ret)


@pytest.mark.parametrize("module", [ppgi, ppgi_cv, ppgi_her], ids=lambda m: m.__name__)
def test_gae_matches_reference(module):
    rng = np.random.default_rng(0)
    r, v, nv = rng.normal(size=(12, 2)), rng.normal(size=(12, 2)), rng.normal(size=(12, 2))
    term, done = np.zeros((12, 2)), np.zeros((12, 2))
    term[4, 0] = done[4, 0] = 1  # a terminal: no bootstrap
    done[7, 1] = 1  # a truncation: bootstrap with V(s_T)
    done[-1] = 1
    adv, ret = module.gae(*(jnp.asarray(z, jnp.float32) for z in (r, v, nv, term, done)), 0.99, 0.95)
    for i in range(2):
        ea, er = gae_reference(r[:, i], v[:, i], nv[:, i], term[:, i], done[:, i], 0.99, 0.95)
        np.testing.assert_allclose(np.asarray(adv[:, i]), ea, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(ret[:, i]), er, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("module", SCRIPTS, ids=lambda m: m.__name__)
def test_advantages_cut_the_epoch_as_a_truncation(module):
    """The epoch's last step is not an episode end, yet GAE must bootstrap there with V(s'), not with 0; and the
    advantages are GAE(gamma, lambda)'s, standardised over D (Alg. 2 line 12). Defects it fails on: the epoch's end
    as a terminal, lambda not passed on, the standardisation dropped."""
    _, _, value = module.build_models(OD, AD, np.exp(-0.5), jax.random.PRNGKey(0))
    S, N = 6, 2
    rng = np.random.default_rng(1)
    f = lambda *s: rng.normal(size=(S, N, *s)).astype(np.float32)
    z = np.zeros((S, N), np.float32)
    term = z.copy()
    term[2, 0] = 1
    d = module.Rollout(f(OD), f(AD), f(), f(OD), term, term.copy())
    adv, ret = module.advantages(value, d, 0.9, 0.8)  # lambda 0.8, no script's default
    ret = np.asarray(ret).reshape(S, N)
    last_v = np.asarray(value(jnp.asarray(d.next_obs[-1])))
    np.testing.assert_allclose(ret[-1], d.reward[-1] + 0.9 * last_v, rtol=1e-5)
    np.testing.assert_allclose(ret[2, 0], d.reward[2, 0], rtol=1e-6)  # the terminal step: no bootstrap
    v, nv = (np.asarray(value(jnp.asarray(x.reshape(S * N, OD)))).reshape(S, N) for x in (d.obs, d.next_obs))
    done = term.copy()
    done[-1] = 1
    raw = np.stack(
        [gae_reference(d.reward[:, i], v[:, i], nv[:, i], term[:, i], done[:, i], 0.9, 0.8)[0] for i in range(N)], 1
    )
    np.testing.assert_allclose(np.asarray(adv).reshape(S, N), (raw - raw.mean()) / raw.std(), rtol=1e-4, atol=1e-5)


def test_cv_orders_normalise_a_hat_or_the_difference():
    """ppgi_cv's two orders of Alg. 2 lines 13-19: normalise(A_hat) - A_w (default, the thesis' code) against
    normalise(A_hat - A_w); the raw advantages are the normalised ones before normalisation."""
    _, critic, value = ppgi_cv.build_models(OD, AD, np.exp(-0.5), jax.random.PRNGKey(0))
    S, N = 8, 2
    rng = np.random.default_rng(2)
    f = lambda *s: rng.normal(size=(S, N, *s)).astype(np.float32)
    z = np.zeros((S, N), np.float32)
    d = ppgi_cv.Rollout(f(OD), f(AD), 3 * f(), f(OD), z, z.copy())
    adv_norm, ret = ppgi_cv.advantages(value, d, 0.99, 0.95)
    adv_raw, ret_raw = ppgi_cv.advantages(value, d, 0.99, 0.95, normalise=False)
    np.testing.assert_array_equal(np.asarray(ret), np.asarray(ret_raw))
    np.testing.assert_allclose(np.asarray(ppgi_cv.normalised(adv_raw)), np.asarray(adv_norm), rtol=1e-5, atol=1e-6)
    assert float(jnp.std(adv_raw)) > 1.5  # reward units, not standardised
    a_w = jnp.asarray(rng.normal(size=S * N).astype(np.float32))
    other = ppgi_cv.normalised(adv_raw - a_w)
    np.testing.assert_allclose([float(other.mean()), float(other.std())], [0.0, 1.0], atol=1e-5)
    assert float(jnp.abs(other - (adv_norm - a_w)).max()) > 0.1  # the orders give different signals


def test_the_cv_learning_signal_subtracts_the_critics_advantage():
    """Alg. 2 lines 13-19 with the CV: l = A_hat - A_w, in both orders of normalising. Defect it fails on: A_w added,
    or the orders swapped."""
    rng = np.random.default_rng(3)
    adv, a_w = (jnp.asarray(rng.normal(size=16).astype(np.float32)) for _ in range(2))
    np.testing.assert_allclose(np.asarray(ppgi_cv.cv_learning_signal(adv, a_w, True)), np.asarray(adv - a_w), rtol=1e-6)
    np.testing.assert_allclose(
        np.asarray(ppgi_cv.cv_learning_signal(3 * adv, a_w, False)),
        np.asarray(ppgi_cv.normalised(3 * adv - a_w)),
        rtol=1e-5,
        atol=1e-6,
    )


def test_collect_never_stores_a_transition_across_a_reset():
    # in-process envs: this test process already runs JAX, which must not be forked
    envs = gym.vector.SyncVectorEnv(
        [ppgi.make_env("InvertedPendulum-v5")] * 2, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
    )
    obs = envs.reset(seed=0)[0].astype(np.float32)
    actor, *_ = ppgi.build_models(4, 1, np.exp(0.5), jax.random.PRNGKey(0))  # wide: episodes end within steps
    d, _, finished = ppgi.collect(
        envs, ppgi.make_policy(actor, np.random.default_rng(0)), obs, 200, np.zeros(2), np.zeros(2, np.int64)
    )
    envs.close()
    done = d.done.astype(bool)
    assert done.sum() >= 4 and len(finished) == done.sum()
    assert np.all(d.terminated[done] == 1)  # InvertedPendulum ends by termination here
    cont = ~done[:-1]
    np.testing.assert_array_equal(d.next_obs[:-1][cont], d.obs[1:][cont])  # within an episode: s' = next s
    assert not np.any(np.all(d.next_obs[:-1][done[:-1]] == d.obs[1:][done[:-1]], -1))  # at an end: final obs
    assert sum(n for _, n in finished) <= d.done.size
    assert np.any(np.abs(d.action) > 3.0)  # the sample is stored as drawn; the env saw clip(a) to [-3, 3]


def test_zero_critic_needs_no_gradient_through_q():
    """Sanity: at nu = 1 with a zero critic the policy gradient is zero (nothing but the Q term)."""
    actor, _, x, a, lp, adv, xq = setup(ppgi, 6)
    assert float(jnp.abs(grad(ppgi, actor, ZeroCritic(), x, a, lp, adv, xq, 1.0, 1.0)).max()) == 0.0


@pytest.mark.parametrize("module", SCRIPTS, ids=lambda m: m.__name__)
def test_an_nu_end_the_run_never_reaches_is_refused(module):
    """An annealing whose hold outlasts the run (1M steps are 250 epochs of 4000) would leave nu where it started."""
    with pytest.raises(module.UsageError, match="^--nu-end never takes effect: nu is held 250 epochs, the run has 250"):
        module.resolve_args(module.Args(env_id="Hopper-v5", nu_end=0.8, nu_hold_epochs=250))
    assert module.resolve_args(module.Args(env_id="Hopper-v5", nu_end=0.8, nu_hold_epochs=249)).nu_hold_epochs == 249
    assert module.resolve_args(module.Args(env_id="Hopper-v5", nu_hold_epochs=250)).nu_end is None


@pytest.mark.parametrize("module", SCRIPTS, ids=lambda m: m.__name__)
def test_goal_env_is_refused_with_a_pointer_to_ppgi_her(module):
    with pytest.raises(module.UsageError, match="ppgi_her.py"):
        module.resolve_env_id("FetchReach-v4")
    assert module.resolve_env_id("Hopper-v4") == "Hopper-v5"
    assert gym.spec(module.resolve_env_id("Reacher-v5")).id == "Reacher-v5"


@pytest.mark.parametrize("module", [ppgi, ppgi_cv, ppgi_her], ids=lambda m: m.__name__)
def test_host_policy_mean_equals_the_network(module):
    actor = module.Actor(OD, AD, 0.5, jax.random.PRNGKey(7))
    x = np.random.default_rng(0).normal(size=(3, OD)).astype(np.float32) * 3
    np.testing.assert_allclose(module.host_mean(actor)(x), np.asarray(actor(x)), rtol=1e-5, atol=1e-6)


def test_her_host_policy_normalises_like_the_kernels():
    rng = np.random.default_rng(1)
    actor = ppgi_her.Actor(OD + 3, AD, 0.4, jax.random.PRNGKey(0))
    s_o = ppgi_her.RunningStats.init(OD).update(rng.normal(2, 3, (50, OD)))
    s_g = ppgi_her.RunningStats.init(3).update(rng.normal(-1, 0.001, (50, 3)))
    norm = (s_o.params(), s_g.params())
    obs, goal = rng.normal(0, 50, (4, OD)).astype(np.float32), rng.normal(0, 1, (4, 3)).astype(np.float32)
    policy = ppgi_her.make_policy(actor, norm, None, None, deterministic=True)
    np.testing.assert_allclose(
        policy(obs, goal), np.asarray(actor(ppgi_her.net_input(norm, obs, goal))), rtol=1e-5, atol=1e-5
    )


@pytest.mark.parametrize("module", SCRIPTS, ids=lambda m: m.__name__)
def test_an_env_state_crosses_processes_without_an_unpickled_mjdata_and_restores_the_same_steps(module):
    """A checkpoint reads each env process's state through a pipe every epoch; an MjData unpickled there would leak
    a copy of its MjModel each time (about 0.7 MB for HalfCheetah). Restored into another env, it steps the same."""
    env, twin = module.make_env("HalfCheetah-v5")(), module.make_env("HalfCheetah-v5")()
    env.reset(seed=3), twin.reset(seed=4)
    actions = np.random.default_rng(0).uniform(-1, 1, (6, 6))
    for a in actions[:3]:
        env.step(a)
    received = pickle.loads(pickle.dumps(env.state))  # what the main process gets from get_attr("state")
    assert not any(isinstance(v, mujoco.MjData) for v in received.values())
    twin.state = received
    older = module.make_env("HalfCheetah-v5")()  # a checkpoint of an older version holds the MjData itself
    older.reset(seed=5)
    older.state = received | dict(data=pickle.loads(received["data"]))
    for a in actions[3:]:
        obs = env.step(a)[0]
        assert np.array_equal(obs, twin.step(a)[0]) and np.array_equal(obs, older.step(a)[0])
