"""ppgi_her.py's evaluation on one in-process env against the same episodes on env processes, side by side: seconds
per evaluation and whether the two score alike (they must: evaluation plays one env's episodes in a row).

    python benchmarks/eval_parallel.py                                  # a fresh policy, FetchPush-v4
    python benchmarks/eval_parallel.py --run runs/FetchPush-v4__ppgi_her__1__1797739721   # a run's checkpoint
"""

import os
import pickle
import sys
import time

import equinox as eqx
import gymnasium as gym
import jax
import optax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from cli import Parser, usage_errors  # noqa: E402

import ppgi_her as H  # noqa: E402


def learner(env_id, run_dir):
    """The Learner of a run's checkpoint (on the run's own task and network sizes), or a fresh one on env_id; with the
    config norm_of reads and what it is."""
    saved, cfg = None, dict(env_id=env_id)  # a fresh policy: the defaults' clips
    if run_dir:
        cfg = H.read_config(run_dir)  # the run's task, not --env-id
        try:
            with open(os.path.join(run_dir, H.CHECKPOINT), "rb") as f:
                saved = pickle.load(f)
        except Exception:
            raise H.UsageError(f"cannot read a checkpoint in {run_dir}") from None
    env = H.make_env(H.resolve_env_id(cfg["env_id"]))()
    (od, gd), ad, T = H.env_dims(env.observation_space), env.action_space.shape[0], env.spec.max_episode_steps
    sizes = (cfg.get("critic_width") or 100, cfg.get("critic_depth") or 2)
    sizes = sizes, (cfg.get("policy_width", 64), cfg.get("policy_depth", 2))
    actor, critic, value = H.build_models(od, gd, ad, 0.4, jax.random.PRNGKey(0), *sizes)
    init = lambda lr, net: optax.adam(lr).init(eqx.filter(net, eqx.is_array))
    actor_opt = init(3e-4, actor) if cfg.get("mix") == "sum" else (init(3e-4, actor),) * 2
    opts = actor_opt, init(1e-3, critic), init(1e-3, value)
    L = H.Learner(actor, critic, critic, value, *opts, H.RunningStats.init(od), H.RunningStats.init(gd))
    if not saved:
        return L, cfg, "a fresh policy"
    buf = H.buffer_init(cfg["buffer_size"] // T, T, od, gd, ad)
    L, _ = H.put_arrays(saved["arrays"], (L, buf))
    return L, cfg, f"the policy of {run_dir} at step {saved['global_step']}"


def main():
    ap = Parser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env-id", default="FetchPush-v4")
    ap.add_argument("--run", help="a ppgi_her.py run folder whose checkpoint's policy evaluates")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--num-envs", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    with usage_errors("eval_parallel.py"):
        a = ap.parse_args()
    try:
        L, cfg, what = learner(a.env_id, a.run)
    except H.UsageError as e:
        print(f"eval_parallel.py: error: {e}", file=sys.stderr)
        sys.exit(2)
    a.env_id = H.resolve_env_id(cfg["env_id"])
    mode, T = gym.vector.AutoresetMode.DISABLED, gym.spec(a.env_id).max_episode_steps
    one, _ = H.make_vector_env(a.env_id, 1, 10_000, mode)  # as ppgi_her.py evaluated until 2026-12-20
    many, _ = H.make_vector_env(a.env_id, a.num_envs, 10_000, mode)
    sequence = H.make_env(a.env_id)()  # the one env whose episodes `many` plays
    sequence.reset(seed=10_000)
    norm = H.norm_of(cfg, L.obs_stats, L.goal_stats)
    print(f"{a.env_id}, {what}, {a.episodes} episodes, {os.cpu_count()} cores:\n")
    print(f"| repeat | one in-process env s | {a.num_envs} env processes s | ratio | success (one, many) | alike |")
    print("|---|---|---|---|---|---|")
    for i in range(a.repeats):
        t0 = time.perf_counter()
        by_one = H.evaluate(one, L.actor, norm, a.episodes, T)
        t1 = time.perf_counter()
        by_many = H.evaluate(many, L.actor, norm, a.episodes, T, None, H.episode_starts(sequence, a.episodes))
        t2 = time.perf_counter()
        rates = f"{by_one['success_rate']:.2f}, {by_many['success_rate']:.2f}"
        print(
            f"| {i + 1} | {t1 - t0:.2f} | {t2 - t1:.2f} | {(t2 - t1) / (t1 - t0):.2f} | {rates} | {by_one == by_many} |"
        )


if __name__ == "__main__":
    main()
