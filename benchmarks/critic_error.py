"""How well hindsight PPGI's off-policy critic knows the returns of the policy it is fitted to, on episodes it never
saw: a diagnostic of the Q term of Eq. 36, which follows the critic's gradient and so inherits its errors.

Alg. 2 line 10 fits Q_w(s, g, a) to r + gamma * Q_w'(s', g, mu_theta(s')): at its fixed point Q_w(s, g, mu_theta(s))
is the discounted return of acting with the mean action mu_theta from s on, for ever (a Fetch episode is only
truncated, so the target always bootstraps). This script measures that return directly. From fresh starts (an env
seeded apart from training's and evaluation's) it plays episodes of the mean action T + H steps long, H past the
training episode's T = 50, and compares, at every step t < T, Q_w(s_t, g, mu(s_t)) with the discounted sum of the
rewards from t to the episode's end; the H extra steps leave that sum within gamma^(H+1) / (1 - gamma) of the
infinite one (printed). Two goals per episode:
- `env`: the episode's own goal, split by whether the first T steps ended at it (the evaluation's success);
- `hindsight`: the object's position after T steps (HER's `final` goal, reached by construction), the kind of goal
  that most of the critic's minibatches carry (Alg. 1).
Per group: the states, the mean of Q and of the return, the bias (Q - return), the RMSE and the correlation; per
model, the shares of episodes that end at the goal, move the object (1 cm) and lift it (5 cm) in their first T steps.

    python benchmarks/critic_error.py runs/<run>/                   # its checkpoint: the policy and critic of now
    python benchmarks/critic_error.py runs/<run>/models/model_*.eqx  # --keep-checkpoints' snapshots, or model.eqx
    python benchmarks/critic_error.py runs/<run>/ --episodes 100 --horizon 300 --out critic_error.csv
"""

import glob
import os
import pickle
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from cli import Parser, UsageError, usage_errors  # noqa: E402
from gripper_paths import config_of, global_step_of, write_table  # noqa: E402

COLUMNS = ["source", "global_step", "goal", "episodes", "states", "q_mean", "return_mean", "bias", "rmse", "corr"]


def discounted_returns(rewards, gamma):
    """G_t = sum_{k >= t} gamma^(k - t) r_k along the last axis, to the end of each row."""
    out, g = np.zeros(rewards.shape, np.float64), np.zeros(rewards.shape[:-1], np.float64)
    for t in range(rewards.shape[-1] - 1, -1, -1):
        g = rewards[..., t] + gamma * g
        out[..., t] = g
    return out


def error_stats(q, ret):
    """Mean Q, mean return, bias, RMSE and correlation over paired values (NaN where fewer than two)."""
    q, ret = np.ravel(q).astype(np.float64), np.ravel(ret).astype(np.float64)
    if len(q) < 2:
        return dict(states=len(q), q_mean=np.nan, return_mean=np.nan, bias=np.nan, rmse=np.nan, corr=np.nan)
    corr = np.corrcoef(q, ret)[0, 1] if q.std() > 0 and ret.std() > 0 else np.nan
    d = q - ret
    return dict(
        states=len(q), q_mean=q.mean(), return_mean=ret.mean(), bias=d.mean(), rmse=np.sqrt(np.mean(d**2)), corr=corr
    )


def load(ph, path):
    """(config, global_step, actor, critic, obs_stats, goal_stats) of a run folder's checkpoint or a saved model."""
    import equinox as eqx  # noqa: PLC0415
    import jax  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415

    ckpt = os.path.join(path, "checkpoint.ckpt") if os.path.isdir(path) else None
    if ckpt is None and not path.endswith(".eqx"):
        raise UsageError(f"{path} is neither a run folder nor a model .eqx")
    if ckpt is not None and not os.path.isfile(ckpt):
        raise UsageError(f"no checkpoint.ckpt in {path} (see ppgi_her.py --checkpoint-every)")
    if ckpt is None and not os.path.isfile(path):
        raise UsageError(f"no such model: {path}")
    cfg = config_of(ckpt or path)
    try:  # an older run's config may name a Fetch -v2 id
        cfg = cfg | dict(env_id=ph.resolve_env_id(cfg["env_id"]))
    except ph.UsageError as e:
        raise UsageError(f"{path}: {e}") from None
    template = ph.model_like(cfg["env_id"], cfg)  # actor, critic, obs_stats, goal_stats
    if ckpt is None:
        try:
            return cfg, global_step_of(path, cfg), *eqx.tree_deserialise_leaves(path, template)
        except Exception as e:  # a truncated file, or another env's shapes
            raise UsageError(f"cannot load {path}: {type(e).__name__}: {e}".splitlines()[0]) from None
    try:
        with open(ckpt, "rb") as f:
            state = pickle.load(f)
        arrays, step = state["arrays"], state["global_step"]
    except Exception as e:
        raise UsageError(f"cannot read {ckpt}: {type(e).__name__}: {e}".splitlines()[0]) from None
    # The checkpoint holds the leaves of (Learner, B): the Learner's actor and critic come first and its two
    # RunningStats last (3 leaves each), then B's five arrays and three counters.
    parts, at = [], 0
    for net in template[:2]:
        params, static = eqx.partition(net, eqx.is_array)
        n = len(jax.tree.leaves(params))
        parts.append((params, static, arrays[at : at + n]))
        at += n
    parts += [(stats, None, arrays[-14 + 3 * i : -11 + 3 * i]) for i, stats in enumerate(template[2:])]
    for like, _, got in parts:
        if [np.shape(x) for x in jax.tree.leaves(like)] != [np.shape(x) for x in got]:
            raise UsageError(f"{ckpt} does not hold a {cfg['env_id']} policy and critic of its config.json's sizes")
    actor, critic = (
        eqx.combine(jax.tree.unflatten(jax.tree.structure(p), map(jnp.asarray, a)), s) for p, s, a in parts[:2]
    )
    obs_stats, goal_stats = (type(like)(*map(np.asarray, a)) for like, _, a in parts[2:])
    return cfg, step, actor, critic, obs_stats, goal_stats


def measure(ph, actor, critic, obs_stats, goal_stats, cfg, n_episodes, horizon, seed):
    """Play n_episodes of the mean action, T + horizon steps each, and compare Q_w with the returns for t < T."""
    import gymnasium as gym  # noqa: PLC0415
    import jax.numpy as jnp  # noqa: PLC0415

    env_id, gamma = cfg["env_id"], cfg["gamma"]
    T = gym.spec(env_id).max_episode_steps
    make = lambda: gym.make(env_id, max_episode_steps=T + horizon)
    envs = gym.vector.SyncVectorEnv([make], autoreset_mode=gym.vector.AutoresetMode.DISABLED)
    try:
        envs.reset(seed=seed)
        norm = ph.norm_of(cfg, obs_stats, goal_stats)
        policy = ph.make_policy(actor, norm, None, envs.single_action_space, deterministic=True)
        ep = ph.run_episodes(envs, policy, n_episodes, T + horizon)
        compute_reward = envs.envs[0].unwrapped.compute_reward
    finally:
        envs.close()
    n, od = ep.obs.shape[0], ep.obs.shape[-1]
    success = ep.reward[:, T - 1] == 0  # Fetch's reward: 0 at the goal, else -1
    moved = np.linalg.norm(ep.ag[:, 1 : T + 1] - ep.ag[:, :1], axis=-1).max(1) > 0.01
    shares = dict(success=success.mean(), moved=moved.mean(), lifted=ph.lifted(ep._replace(ag=ep.ag[:, : T + 1])))
    if env_id.startswith("FetchReach"):  # its achieved goal is the gripper: there is no object to move or lift
        shares = dict(success=shares["success"])
    hindsight = ep.ag[:, T]  # where the object is after T steps
    h_reward = compute_reward(ep.ag[:, 1:], np.repeat(hindsight[:, None], T + horizon, 1), None).astype(np.float32)
    rows = []
    for goal_name, g, rewards in [("env", ep.goal, ep.reward), ("hindsight", hindsight, h_reward)]:
        x = ph.net_input(norm, jnp.asarray(ep.obs[:, :T].reshape(n * T, od)), jnp.asarray(np.repeat(g, T, 0)))
        q = np.asarray(critic(x, actor(x))).reshape(n, T)  # Q_w(s_t, g, mu_theta(s_t)): what Eq. 36 queries
        ret = discounted_returns(rewards, gamma)[:, :T]
        groups = [("", np.ones(n, bool))] + (
            [(" (ended at it)", success), (" (did not)", ~success)] if goal_name == "env" else []
        )
        for suffix, mask in groups:
            rows.append(dict(goal=goal_name + suffix, episodes=int(mask.sum())) | error_stats(q[mask], ret[mask]))
    return rows, shares, gamma ** (horizon + 1) / (1 - gamma)


def parse(argv):
    p = Parser(description=__doc__.split("\n\n")[0])
    p.add_argument("sources", nargs="+", help="ppgi_her.py run folders (their checkpoint) or model .eqx files")
    p.add_argument("--episodes", type=int, default=50, help="episodes per model (default %(default)s)")
    p.add_argument("--horizon", type=int, default=300, help="steps played past T (default %(default)s)")
    p.add_argument("--seed", type=int, default=20_000, help="env seed of the episodes (default %(default)s)")
    p.add_argument("--out", help="also write the table to this CSV")
    args = p.parse_args(argv)
    for name in ("episodes", "horizon"):
        if getattr(args, name) <= 0:
            raise UsageError(f"--{name} must be positive, got {getattr(args, name)}")
    if args.seed < 0:
        raise UsageError(f"--seed must be non-negative, got {args.seed}")
    return args


def main(argv=None):
    with usage_errors("critic_error.py"):
        args = parse(sys.argv[1:] if argv is None else argv)
        sources = [m for s in args.sources for m in (sorted(glob.glob(s)) if glob.has_magic(s) else [s])]
        if not sources:
            raise UsageError(f"no model matches {' '.join(args.sources)}")
        import ppgi_her as ph  # noqa: PLC0415

        loaded = [(s, *load(ph, s)) for s in sources]  # every source read before anything is played
        for source, cfg, *_ in loaded:
            if cfg["gamma"] >= 1:  # the truncated sums' bound, gamma^(H+1) / (1 - gamma), is then infinite
                raise UsageError(f"{source}: a run with --gamma {cfg['gamma']}: the returns are compared discounted")
        table = []
        for source, cfg, step, *model in loaded:
            rows, shares, bound = measure(ph, *model, cfg, args.episodes, args.horizon, args.seed)
            shown = ", ".join(f"{k} {v:.2f}" for k, v in shares.items())
            head = f"{source}: {cfg['env_id']}, {step:,} steps, {args.episodes} episodes of the mean action"
            print(f"{head}: {shown}; returns within {bound:.3f} of the infinite sum")
            print(f"  {'goal':<24}{'states':>7}{'Q':>9}{'return':>9}{'bias':>9}{'rmse':>9}{'corr':>7}")
            for r in rows:
                values = "".join(f"{r[k]:>9.3f}" for k in COLUMNS[5:9])
                print(f"  {r['goal']:<24}{r['states']:>7}{values}{r['corr']:>7.3f}")
                table.append(dict(source=source, global_step=step) | r)
        if args.out:
            write_table(args.out, table, COLUMNS, 5)


if __name__ == "__main__":
    main()
