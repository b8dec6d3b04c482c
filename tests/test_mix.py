"""--mix: how the two terms of Eq. 36 make one policy step, in all three scripts.

`sum` is the thesis' one loss and one Adam; `update` gives each term its own Adam and mixes their steps,
(1 - nu) Adam(grad PPO) + b Adam(grad Q). Defects these tests fail on (each a one-line change to a copy):
- the weights of the two steps swapped, or `b` replaced by 1 - nu (the first-step test);
- one Adam state shared by both terms, or Adam applied to the summed gradient (the first-step test);
- `--mix update` ignored, the summed loss always used (the first-step test);
- the Q step kept at nu = 0, or its weight 1 - nu (the endpoint test).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ppgi
import ppgi_cv
import ppgi_her

OD, GD, AD, N, M = 5, 3, 2, 64, 32


def phase(module, nu, mix, iters, lr=1e-3, b=None, seed=0):
    """One policy phase on random data with the script's own kernel; returns (actor, new actor, ppo/q inputs)."""
    ka, kx, kn, kq = jax.random.split(jax.random.PRNGKey(seed), 4)
    her = module is ppgi_her
    if her:
        actor, critic, _ = module.build_models(OD, GD, AD, 0.4, ka)
    else:
        actor, critic, _ = module.build_models(OD, AD, 0.6, ka)
    obs = np.asarray(jax.random.normal(kx, (N, OD)))
    goal = np.asarray(jax.random.normal(kq, (N, GD)))
    signal = np.asarray(jax.random.normal(kq, (N,)))
    args = module.Args(
        policy_lr=lr,
        mix=mix,
        pi_iters=iters,
        target_kl=1e9,
        **(dict(action_l2=0.0, learn_std=True) if her else dict(eta="recent", policy_batch_size=M)),
    )
    init = module.optax.adam(lr).init(eqx.filter(actor, eqx.is_array))
    opt_state = init if mix == "sum" else (init, init)
    nu, b = jnp.float32(nu), jnp.float32(nu if b is None else b)
    if her:
        norm = (module.RunningStats.init(OD).params(), module.RunningStats.init(GD).params())
        x = module.net_input(norm, obs, goal)
        a = np.asarray(actor(x) + 0.3 * jax.random.normal(kn, (N, AD)))
        data = module.OnPolicyBatch(obs, goal, a, signal)
        q_obs, q_goal = np.repeat(obs[None, :M], iters, 0), np.repeat(goal[None, :M], iters, 0)
        new, opt, stats = module.policy_phase(actor, opt_state, critic, norm, data, q_obs, q_goal, nu, b, args)
        xq = module.net_input(norm, obs[:M], goal[:M])
    else:
        x, a = obs, np.asarray(actor(obs) + 0.3 * jax.random.normal(kn, (N, AD)))
        data = module.OnPolicyBatch(obs, a, signal)
        buf = module.buffer_init(M, OD, AD)  # exactly M states: eta = recent draws all of them, in order
        buf = module.buffer_add(buf, module.Transition(obs[:M], a[:M], signal[:M], obs[:M], np.zeros(M, np.float32)))
        new, opt, stats = module.policy_phase(actor, opt_state, critic, data, buf, jax.random.PRNGKey(1), nu, b, args)
        xq = obs[:M]
    return actor, critic, new, (x, a, signal, xq), stats, (opt_state, opt)


def leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(eqx.filter(tree, eqx.is_array))]


@pytest.mark.parametrize("module", [ppgi, ppgi_cv, ppgi_her], ids=lambda m: m.__name__)
@pytest.mark.parametrize("nu", [0.0, 1.0])
def test_update_mix_is_exactly_ppo_at_nu_0_and_the_q_step_at_nu_1(module, nu):
    _, _, by_sum, *_ = phase(module, nu, "sum", iters=5)
    _, _, by_update, *_ = phase(module, nu, "update", iters=5)
    # the same steps up to float rounding (the summed loss is one XLA computation, the two terms two)
    for s, u in zip(leaves(by_sum), leaves(by_update), strict=True):
        np.testing.assert_allclose(s, u, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("module", [ppgi, ppgi_cv, ppgi_her], ids=lambda m: m.__name__)
@pytest.mark.parametrize("mix", ["sum", "update"])
def test_first_step_is_each_terms_adam_step_weighted_by_eq_36(module, mix):
    """Adam's first step is -lr g / (|g| + eps) per parameter: with --mix update the two terms' steps add with
    weights 1 - nu and b; with --mix sum the step is that of the weighted sum of the gradients."""
    nu, b, lr = 0.7, (1.0 if module is ppgi_cv else 0.7), 1e-3
    actor, critic, new, (x, a, signal, xq), *_ = phase(module, nu, mix, iters=1, lr=lr, b=b)
    logp_old = actor.log_prob(x, a)
    l2 = (0.0,) if module is ppgi_her else ()
    g_ppo = eqx.filter_grad(lambda m: module.ppo_loss(m, x, a, logp_old, signal, nu, 0.2)[0])(actor)
    g_q = eqx.filter_grad(lambda m: module.q_loss(m, critic, xq, *l2)[0])(actor)
    adam = lambda g: -lr * g / (np.abs(g) + 1e-8)
    if mix == "update":
        expected = [(1 - nu) * adam(p) + b * adam(q) for p, q in zip(leaves(g_ppo), leaves(g_q), strict=True)]
    else:
        expected = [adam((1 - nu) * p + b * q) for p, q in zip(leaves(g_ppo), leaves(g_q), strict=True)]
    for before, after, step in zip(leaves(actor), leaves(new), expected, strict=True):
        np.testing.assert_allclose(after - before, step, rtol=1e-3, atol=1e-7)
    # the two mixes differ where the terms disagree in scale: the test tells them apart
    assert any(
        np.abs(p).mean() > 3 * np.abs(q).mean() or np.abs(q).mean() > 3 * np.abs(p).mean()
        for p, q in zip(leaves(g_ppo.mean), leaves(g_q.mean), strict=True)
    )


@pytest.mark.parametrize("module", [ppgi, ppgi_cv, ppgi_her], ids=lambda m: m.__name__)
def test_grad_norms_are_each_terms_gradient_on_the_mean_network(module):
    actor, critic, _, (x, a, signal, xq), *_ = phase(module, 0.5, "sum", iters=1)
    l2 = (0.0,) if module is ppgi_her else ()
    g_ppo = eqx.filter_grad(lambda m: module.ppo_loss(m, x, a, actor.log_prob(x, a), signal, 0.5, 0.2)[0])(actor)
    g_q = eqx.filter_grad(lambda m: module.q_loss(m, critic, xq, *l2)[0])(actor)
    norm = lambda g: float(np.sqrt(sum((leaf**2).sum() for leaf in leaves(g.mean))))
    if module is ppgi_her:
        rs = (module.RunningStats.init(OD).params(), module.RunningStats.init(GD).params())
        data = module.OnPolicyBatch(x[:, :OD], x[:, OD:], a, signal)
        got = module.grad_norms(
            actor, critic, rs, data, xq[:, :OD], xq[:, OD:], jnp.float32(0.5), module.Args(action_l2=0.0)
        )
    else:
        buf = module.buffer_init(M, OD, AD)
        buf = module.buffer_add(buf, module.Transition(xq, a[:M], signal[:M], xq, np.zeros(M, np.float32)))
        args = module.Args(eta="recent", policy_batch_size=M)
        data = module.OnPolicyBatch(x, a, signal)
        got = module.grad_norms(actor, critic, data, buf, jax.random.PRNGKey(1), jnp.float32(0.5), args)
    np.testing.assert_allclose(float(got["grad_norm_ppo"]), norm(g_ppo), rtol=1e-4)
    np.testing.assert_allclose(float(got["grad_norm_q"]), norm(g_q), rtol=1e-4)


@pytest.mark.parametrize("module", [ppgi, ppgi_cv, ppgi_her], ids=lambda m: m.__name__)
def test_update_mix_leaves_the_adam_state_of_a_term_of_weight_0_as_it_was(module):
    """At nu = 1 the PPO term's gradient is 0: its Adam state must not step (count and moments), else nu annealed
    down from 1 starts PPO's Adam with moments decayed to 0 and no bias correction, steps far past lr."""
    nus = [1.0] if module is ppgi_cv else [1.0, 0.0]  # ppgi_cv's Q weight b is 1 at every nu
    for nu in nus:
        *_, (before, after) = phase(module, nu, "update", iters=5)
        frozen, moving = (0, 1) if nu == 1.0 else (1, 0)
        for x, y in zip(leaves(before[frozen]), leaves(after[frozen]), strict=True):
            np.testing.assert_array_equal(x, y)
        assert int(after[moving][0].count) == 5  # the other term's Adam steps as usual
