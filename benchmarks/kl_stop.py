"""What the KL stop of hindsight PPGI's policy phase reads: the sampled estimate on D against the exact KL, along the
policy phase's steps from a run's checkpoint.

The policy phase (Alg. 2 lines 20-21) stops once KL(pi_theta_k || pi_theta) passes --target-kl. At the defaults
(`--kl-estimate sample`, the original HER code's rule) it reads mean(log pi_theta_k(a) - log pi_theta(a)) over D's
E * T actions, which `--strong-exploration` draws from App. A.5's mixture (uniform with probability random-eps, else
N(mu, noise-eps^2)), not from pi_theta_k. `--kl-estimate exact` reads the two Gaussians' KL in closed form at D's
states (`gaussian_kl`), which no action moves. This script loads a checkpoint's Learner (policy, critic, value and
their Adam states, the normaliser) and B, then draws D many times (E episodes of the behaviour policy each, from an
env seeded apart from training's) and, from each, takes the policy phase's pi_iters steps as `policy_phase` takes them
(Eq. 36 at the run's nu, the advantages of V_u, M fresh states from B per step, the checkpoint's Adam moments) but
without its stop, reading both KLs after each step. Printed: their mean and spread over the draws after 1, 2, 4, ...
steps, the share of draws where the sample reads below 0 (a KL cannot), and the steps a stop at --target-kl lets
through on each. What differs from a training cycle: the critic and the normaliser are the checkpoint's, not updated
on this D first.

    python benchmarks/kl_stop.py runs/<run>/ [--draws 30] [--out kl_stop.csv]
"""

import dataclasses
import functools
import os
import pickle
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from cli import Parser, UsageError, usage_errors  # noqa: E402
from gripper_paths import config_of, write_table  # noqa: E402

COLUMNS = ["source", "global_step", "step", "exact_mean", "exact_sd", "sample_mean", "sample_sd", "sample_below_0"]


def first_past(kl, target, n_steps):
    """Per draw (columns of kl: row j after j + 1 steps), the steps a stop at `target` lets through: policy_phase
    checks the KL of the policy it has before each step, so the first policy past it is the one returned."""
    past = kl > target
    return np.where(past.any(0), past.argmax(0) + 1, n_steps)


def load(ph, run):
    """The run's Args, the checkpoint's step, Learner and B, in the structures train() builds."""
    import gymnasium as gym  # noqa: PLC0415

    ckpt = os.path.join(run, "checkpoint.ckpt")
    if not os.path.isfile(ckpt):
        raise UsageError(f"no checkpoint.ckpt in {run} (see ppgi_her.py --checkpoint-every)")
    cfg, names = ph.with_added(config_of(ckpt)), [f.name for f in dataclasses.fields(ph.Args)]  # M = N before M's flag
    if missing := [n for n in names if n not in cfg]:  # a flag added later keeps the behaviour before it by default
        flags = ", ".join("--" + n.replace("_", "-") for n in missing)
        print(f"notice: {run} predates {flags}: the default{'s' * (len(missing) > 1)} taken", file=sys.stderr)
    try:
        # a run from before Q_w's size was a flag ran the thesis' 100 x 2, on every task
        a = ph.Args(**ph.THESIS_TASK | {n: cfg[n] for n in names if n in cfg})
        a = dataclasses.replace(a, env_id=ph.resolve_env_id(a.env_id))  # an older run's config may name -v2
    except ph.UsageError as e:
        raise UsageError(f"{run}: {e}") from None
    env, T = ph.make_env(a.env_id)(), gym.spec(a.env_id).max_episode_steps
    (obs_dim, goal_dim), act_dim = ph.env_dims(env.observation_space), env.action_space.shape[0]
    buf = ph.buffer_init(a.buffer_size // T, T, obs_dim, goal_dim, act_dim)
    like = ph.init_learner(a, obs_dim, goal_dim, act_dim), buf  # as train() builds them
    try:
        with open(ckpt, "rb") as f:
            state = pickle.load(f)
        return a, state["global_step"], *ph.put_arrays(state["arrays"], like)
    except ph.UsageError as e:
        raise UsageError(f"{ckpt}: {e}") from None
    except Exception as e:
        raise UsageError(f"cannot read {ckpt}: {type(e).__name__}: {e}".splitlines()[0]) from None


def policy_steps(ph, L, norm, data, q, nu, a):
    """policy_phase's steps (Eq. 36, --mix as the run's) from L's policy and Adam state, with no stop: after each,
    [exact, sample] KL(pi_theta_k || pi_theta_j), the values `--kl-estimate exact` and `sample` stop on."""
    x = ph.net_input(norm, data.obs, data.goal)
    logp_old = L.actor.log_prob(x, data.action)
    ppo_args = (
        x,
        data.action,
        logp_old,
        data.learning_signal,
        nu,
        a.clip_coef,
        ph.ppo_weight(logp_old, data.behaviour_logp),
    )
    actor, state, kls = L.actor, L.actor_opt, []
    for xq in (ph.net_input(norm, o, g) for o, g in zip(q.obs, q.goal, strict=True)):
        actor, state = jitted(step)(a, actor, state, L.critic, xq, ppo_args)
        kls.append([ph.gaussian_kl(L.actor, actor, x), ph.ppo_loss(actor, *ppo_args)[1]["approx_kl"]])
    return np.array(kls, np.float64)


@functools.cache
def jitted(fn):
    import equinox as eqx  # noqa: PLC0415

    return eqx.filter_jit(fn)


def step(a, actor, state, critic, xq, ppo_args):
    """One of policy_phase's steps, as its `summed` / `mixed` take it (b = nu, as without the control variate)."""
    import equinox as eqx  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415
    import optax  # noqa: PLC0415

    import ppgi_her as ph  # noqa: PLC0415

    opt, params, nu = optax.adam(a.policy_lr), eqx.filter(actor, eqx.is_array), ppo_args[4]
    no_std = lambda g: g if a.learn_std else eqx.tree_at(lambda t: t.log_std, g, replace_fn=jnp.zeros_like)
    if a.mix == "sum":
        sum_args = (*ppo_args[:4], xq, nu, nu, a.clip_coef, a.action_l2, ppo_args[6])
        g, _ = eqx.filter_grad(ph.policy_loss, has_aux=True)(actor, critic, *sum_args)
        updates, state = opt.update(no_std(g), state, params)
    else:
        g_ppo, _ = eqx.filter_grad(ph.ppo_loss, has_aux=True)(actor, *ppo_args)
        g_q, _ = eqx.filter_grad(ph.q_loss, has_aux=True)(actor, critic, xq, a.action_l2)
        updates, state, _ = ph.mixed_update(opt, state, params, no_std(g_ppo), no_std(g_q), nu, nu)
    return eqx.apply_updates(actor, updates), state


def measure(ph, a, global_step, L, buf, draws, seed):
    """(exact, sample), each [pi_iters, draws]: both KLs of pi_theta_j against pi_theta_k after j + 1 steps."""
    import gymnasium as gym  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415

    E, T = a.episodes_per_cycle, gym.spec(a.env_id).max_episode_steps
    envs = gym.vector.SyncVectorEnv([lambda: gym.make(a.env_id)] * E, autoreset_mode=gym.vector.AutoresetMode.DISABLED)
    rng, explore = np.random.default_rng(seed), (a.random_eps, a.noise_eps) if a.strong_exploration else None
    norm, space = ph.norm_of(vars(a), L.obs_stats, L.goal_stats), envs.single_action_space
    nu = jnp.asarray(ph.nu_at(global_step // (E * T) // a.cycles_per_epoch, a), jnp.float32)  # the next cycle's
    future_p = 1 - 1 / (1 + a.her_k) if a.her else 0.0
    out = []
    try:
        envs.reset(seed=seed)
        for _ in range(draws):  # D, as one cycle collects it (Alg. 2 line 8), and what lines 12-21 make of it
            ep = ph.run_episodes(envs, ph.make_policy(L.actor, norm, rng, space, explore), E, T)
            adv, _ = ph.advantages(L.value, norm, ep.obs, ep.goal, ep.reward, a.gamma, a.gae_lambda)
            obs, goal, act = ep.obs[:, :-1].reshape(E * T, -1), np.repeat(ep.goal, T, 0), ep.action.reshape(E * T, -1)
            decoupled = a.ppo_correction == "decoupled"
            logp_b = ph.behaviour_logp(L.actor, norm, obs, goal, act, space, explore) if decoupled else None
            data = ph.OnPolicyBatch(obs, goal, act, adv.T.reshape(-1), logp_b)
            q = ph.sample_batches(buf, rng, a.pi_iters, a.policy_batch_size, future_p, recent=a.eta == "recent")
            out.append(policy_steps(ph, L, norm, data, q, nu, a))
    finally:
        envs.close()
    kls = np.stack(out, -1)  # [pi_iters, 2, draws]
    return kls[:, 0], kls[:, 1]


def parse(argv):
    p = Parser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", help="a ppgi_her.py run folder (its checkpoint)")
    p.add_argument("--draws", type=int, default=30, help="draws of D (default %(default)s)")
    p.add_argument("--seed", type=int, default=30_000, help="env and noise seed of the draws (default %(default)s)")
    p.add_argument("--out", help="also write the table to this CSV")
    args = p.parse_args(argv)
    if args.draws < 2:
        raise UsageError(f"--draws must be at least 2, got {args.draws}")
    if args.seed < 0:
        raise UsageError(f"--seed must be non-negative, got {args.seed}")
    if not os.path.isdir(args.run):
        raise UsageError(f"{args.run} is not a run folder")
    return args


def main(argv=None):
    with usage_errors("kl_stop.py"):
        args = parse(sys.argv[1:] if argv is None else argv)
        import ppgi_her as ph  # noqa: PLC0415

        a, step, L, buf = load(ph, args.run)
        exact, sample = measure(ph, a, step, L, buf, args.draws, args.seed)
        n, target = len(exact), a.target_kl
        T = ph.steps_per_round(a) // a.episodes_per_cycle
        nu_next = ph.nu_at(step // (a.episodes_per_cycle * T) // a.cycles_per_epoch, a)  # as measure() takes it
        sigma = float(np.exp(np.asarray(L.actor.log_std)).mean())
        print(f"{args.run}: {a.env_id}, {step:,} steps, sigma {sigma:.3f}, {args.draws} draws of D")
        rows = []
        for j in range(n):
            rows.append(dict(source=args.run, global_step=step, step=j + 1, exact_mean=exact[j].mean()))
            rows[-1] |= dict(exact_sd=exact[j].std(), sample_mean=sample[j].mean(), sample_sd=sample[j].std())
            rows[-1] |= dict(sample_below_0=np.mean(sample[j] < 0))
            if j + 1 in (1, 2, 4, 8, 16, 32) or j + 1 == n:
                r = rows[-1]
                print(
                    f"  after {j + 1:2d} steps: exact {r['exact_mean']:.4f} (sd {r['exact_sd']:.4f}), sample on D "
                    f"{r['sample_mean']:.4f} (sd {r['sample_sd']:.4f}, below 0 in {r['sample_below_0']:.0%})"
                )
        for name, kl in [("exact", exact), ("sample", sample)]:
            if nu_next >= 1:  # policy_phase stops only while the PPO term has weight: at nu = 1 it takes every step
                print(f"  steps a stop at {target} lets through, {name}: all {n} (no KL stop at nu = 1)")
                continue
            let = first_past(kl, target, n)
            print(
                f"  steps a stop at {target} lets through, {name}: median {np.median(let):.0f}, {let.min()}-{let.max()}"
            )
        if args.out:
            write_table(args.out, rows, COLUMNS, 6)


if __name__ == "__main__":
    main()
