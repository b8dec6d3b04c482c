"""ppgi_her.py's evaluation on one in-process env against the same episodes on env processes, side by side: seconds
per evaluation and whether the two score alike (they must: evaluation plays one env's episodes in a row).

    python benchmarks/eval_parallel.py                                  # a fresh policy, FetchPush-v4
    python benchmarks/eval_parallel.py --run runs/FetchPush-v4__ppgi_her__1__1797739721   # a run's checkpoint
"""

import os
import sys
import time

import gymnasium as gym

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import kl_stop  # noqa: E402
from cli import Parser, UsageError, usage_errors  # noqa: E402

import ppgi_her as H  # noqa: E402


def learner(env_id, run_dir):
    """The Learner of a run's checkpoint (on the run's own task and network sizes, as kl_stop.py loads it), or a fresh
    one at env_id's defaults; with the config norm_of reads and what it is."""
    if run_dir:
        args, step, L, _ = kl_stop.load(H, run_dir)  # the run's task, not --env-id
        return L, vars(args), f"the policy of {run_dir} at step {step}"
    args = H.resolve_args(H.Args(env_id=env_id))  # a fresh policy: the task's sizes and clips
    env = H.make_env(args.env_id)()
    (od, gd), ad = H.env_dims(env.observation_space), env.action_space.shape[0]
    return H.init_learner(args, od, gd, ad), vars(args), "a fresh policy"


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
            raise UsageError(str(e)) from None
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
