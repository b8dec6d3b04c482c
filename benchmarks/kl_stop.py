"""What the KL stop of hindsight PPGI's policy phase reads: the sampled estimate on D against the exact KL, along the
policy's steps from a run's checkpoint.

The policy phase (Alg. 2 lines 20-21) stops once KL(pi_theta_k || pi_theta) passes --target-kl. At the defaults
(`--kl-estimate sample`, the original HER code's rule) it reads mean(log pi_theta_k(a) - log pi_theta(a)) over D's
E * T actions, which `--strong-exploration` draws from App. A.5's mixture (uniform with probability random-eps, else
N(mu, noise-eps^2)), not from pi_theta_k. `--kl-estimate exact` reads the two Gaussians' KL in closed form at D's
states (`gaussian_kl`), which no action moves. This script loads a checkpoint's policy, critic and normaliser, draws
D many times (E episodes of the behaviour policy each, from an env seeded apart from training's), takes pi_iters
Adam steps of the Q term alone from theta_k (nu = 1's direction; Q-term states: the D's pooled, as B is not in the
checkpoint) and, after each step, reads both values on every D. Printed: their mean and spread over the draws after
1, 2, 4, ... steps, the share of draws where the sample reads below 0 (a KL cannot), and the step at which each first
passes --target-kl (the step the stop would halt at).

    python benchmarks/kl_stop.py runs/<run>/ [--draws 30] [--out kl_stop.csv]
"""

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from critic_error import load  # noqa: E402
from gripper_paths import Parser, UsageError, usage_errors, write_table  # noqa: E402

COLUMNS = ["source", "global_step", "step", "exact_mean", "exact_sd", "sample_mean", "sample_sd", "sample_below_0"]


def first_past(kl, target, n_steps):
    """Per draw (columns of kl: row j after j + 1 steps), the steps a stop at `target` lets through: policy_phase
    checks the KL of the policy it has before each step, so the first policy past it is the one returned."""
    past = kl > target
    return np.where(past.any(0), past.argmax(0) + 1, n_steps)


def measure(ph, actor, critic, obs_stats, goal_stats, cfg, draws, seed):
    """(exact, sample), each [pi_iters, draws]: both KLs of pi_theta_j against pi_theta_k after j + 1 Q-term steps."""
    import equinox as eqx  # noqa: PLC0415
    import gymnasium as gym  # noqa: PLC0415
    import jax  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415
    import optax  # noqa: PLC0415

    env_id, E = cfg["env_id"], cfg["episodes_per_cycle"]
    T = gym.spec(env_id).max_episode_steps
    envs = gym.vector.SyncVectorEnv([lambda: gym.make(env_id)] * E, autoreset_mode=gym.vector.AutoresetMode.DISABLED)
    rng, explore = np.random.default_rng(seed), (cfg["random_eps"], cfg["noise_eps"])
    norm = (obs_stats.params(), goal_stats.params())
    try:
        envs.reset(seed=seed)
        policy = ph.make_policy(
            actor, norm, rng, envs.single_action_space, explore if cfg["strong_exploration"] else None
        )
        sets = []
        for _ in range(draws):  # D, as one cycle collects it (Alg. 2 line 8)
            ep = ph.run_episodes(envs, policy, E, T)
            x = ph.net_input(
                norm, jnp.asarray(ep.obs[:, :-1].reshape(E * T, -1)), jnp.asarray(np.repeat(ep.goal, T, 0))
            )
            sets.append((x, jnp.asarray(ep.action.reshape(E * T, -1))))
    finally:
        envs.close()
    xq = jnp.concatenate([x for x, _ in sets])
    params, static = eqx.partition(actor, eqx.is_array)
    opt = optax.adam(cfg["policy_lr"])
    state = opt.init(params)

    @jax.jit
    def step(params, state):  # one Adam step of the Q term (q_loss), sigma untouched as in policy_phase
        g = eqx.filter_grad(lambda a: ph.q_loss(a, critic, xq, cfg["action_l2"])[0])(eqx.combine(params, static))
        g = eqx.tree_at(lambda t: t.log_std, g, replace_fn=jnp.zeros_like)
        updates, state = opt.update(g, state, params)
        return optax.apply_updates(params, updates), state

    logp_k = [actor.log_prob(x, a) for x, a in sets]
    exact, sample = [], []
    for _ in range(cfg["pi_iters"]):
        params, state = step(params, state)
        new = eqx.combine(params, static)
        exact.append([float(ph.gaussian_kl(actor, new, x)) for x, _ in sets])
        sample.append([float(jnp.mean(lp - new.log_prob(x, a))) for (x, a), lp in zip(sets, logp_k, strict=True)])
    return np.array(exact), np.array(sample)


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

        cfg, step, *model = load(ph, args.run)
        exact, sample = measure(ph, *model, cfg, args.draws, args.seed)
        n, target = len(exact), cfg["target_kl"]
        sigma = float(np.exp(np.asarray(model[0].log_std)).mean())
        print(f"{args.run}: {cfg['env_id']}, {step:,} steps, sigma {sigma:.3f}, {args.draws} draws of D")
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
            let = first_past(kl, target, n)
            print(
                f"  steps a stop at {target} lets through, {name}: median {np.median(let):.0f}, {let.min()}-{let.max()}"
            )
        if args.out:
            write_table(args.out, rows, COLUMNS, 6)


if __name__ == "__main__":
    main()
