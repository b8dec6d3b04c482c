"""Training throughput against the raw env rate, measured side by side in one run.

For each env: (a) the raw rate of the scripts' own vector-env configuration stepping uniform random actions,
no learning; (b) the script's steady-state training rate (first update round, which compiles, reported
apart); (c) their ratio; (d) seconds per update round split into rollout / critic / policy / V / rest.

    python benchmarks/throughput.py                   # FetchPush-v4 (ppgi_her.py), HalfCheetah-v5 (ppgi.py, ppgi_cv.py)
    python benchmarks/throughput.py --rounds 6 --envs FetchReach-v4
    python benchmarks/throughput.py --scaling 1 2 4 8      # training steps/s against --num-envs
"""

import csv
import glob
import importlib
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
from cli import Parser, UsageError, usage_errors

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def raw_rate(env_id, num_envs, steps):
    """Random actions through the same vector env the training script builds."""
    import gymnasium as gym  # noqa: PLC0415

    if env_id.startswith("Fetch"):
        import ppgi_her as script

        envs, _ = script.make_vector_env(env_id, num_envs, 0, gym.vector.AutoresetMode.DISABLED)
        T = gym.spec(env_id).max_episode_steps  # 50
    else:
        import ppgi as script

        envs, _ = script.make_vector_env(env_id, num_envs, 0, gym.vector.AutoresetMode.SAME_STEP)
        T = None
    rng = np.random.default_rng(0)
    space = envs.single_action_space
    n_vec = steps // num_envs
    t0 = time.perf_counter()
    for t in range(n_vec):
        if T and t % T == 0:
            envs.reset()  # the HER script's fixed-length episodes, all envs reset together
        envs.step(rng.uniform(space.low, space.high, (num_envs, *space.shape)).astype(np.float32))
    rate = n_vec * num_envs / (time.perf_counter() - t0)
    envs.close()
    return rate


def training(env_id, rounds, extra, script=None):
    """Run the script for `rounds` update rounds; per-round times come from its progress.csv."""
    import gymnasium as gym  # noqa: PLC0415

    fetch = env_id.startswith("Fetch")
    script = script or ("ppgi_her.py" if fetch else "ppgi.py")
    flag, module = ("--episodes-per-cycle", "ppgi_her") if fetch else ("--steps-per-epoch", "ppgi")
    defaults = importlib.import_module(module).Args()
    given = int(extra[extra.index(flag) + 1]) if flag in extra else None
    if fetch:  # the script's own round: E episodes of the task's T steps (its default E, unless given)
        per_round = (given or defaults.episodes_per_cycle) * gym.spec(env_id).max_episode_steps
    else:
        per_round = given or defaults.steps_per_epoch
    with tempfile.TemporaryDirectory() as d:
        cmd = [
            sys.executable,
            os.path.join(ROOT, script),
            "--env-id",
            env_id,
            "--total-timesteps",
            str(rounds * per_round),
            *extra,
        ]
        if fetch:  # no evaluation inside the timed rounds: the run's last one evaluates, and is left out below
            cmd += ["--cycles-per-epoch", str(rounds + 1), "--n-eval-episodes", "1"]
        else:
            cmd += ["--eval-every", "0", "--n-eval-episodes", "1"]
        p = subprocess.run(cmd, cwd=d, capture_output=True, text=True)
        if p.returncode:
            sys.exit(f"{script} failed: {p.stderr.strip().splitlines()[-1]}")
        rows = list(csv.DictReader(open(glob.glob(os.path.join(d, "runs", "*", "progress.csv"))[0])))
    wall = np.diff([0.0] + [float(r["wall_time"]) for r in rows])
    steady = slice(1, len(rows) - 1)  # the first round compiles; the last also evaluates
    phases = {
        k: np.mean([float(r[f"time/{k}"]) for r in rows[steady]]) for k in ("rollout", "critic", "policy", "value")
    }
    phases["rest"] = wall[steady].mean() - sum(phases.values())
    return dict(
        script=script,
        sps=per_round / wall[steady].mean(),
        first_round=wall[0],
        compile=wall[0] - wall[steady].mean(),
        round=wall[steady].mean(),
        **phases,
    )


def main():
    ap = Parser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", nargs="+", default=["FetchPush-v4", "HalfCheetah-v5"])
    ap.add_argument("--rounds", type=int, default=5, help="update rounds per training measurement (>= 3)")
    ap.add_argument("--raw-steps", type=int, default=10000)
    ap.add_argument("--num-envs", type=int, default=2)
    ap.add_argument("--scaling", type=int, nargs="*", help="instead: rates against these --num-envs values")
    with usage_errors("throughput.py"):
        a = ap.parse_args()
        if a.rounds < 3:
            raise UsageError(f"--rounds must be at least 3 (the first compiles, the last evaluates), got {a.rounds}")
    if a.scaling:
        # 40 episodes per cycle, divisible by 1, 2, 4 and 8 (the default 2 is not)
        print(f"machine: {os.cpu_count()} cores; {a.rounds} rounds per training run; Fetch: --episodes-per-cycle 40\n")
        print("| env | num_envs | raw env steps/s | training steps/s | ratio | s/round | rollout s | updates s |")
        print("|---|---|---|---|---|---|---|---|")
        for env_id in a.envs:
            for n in a.scaling:
                extra = ["--num-envs", str(n)] + (["--episodes-per-cycle", "40"] if env_id.startswith("Fetch") else [])
                raw = raw_rate(env_id, n, a.raw_steps)
                tr = training(env_id, a.rounds, extra)
                print(
                    f"| {env_id} | {n} | {raw:.0f} | {tr['sps']:.0f} | {tr['sps'] / raw:.2f} | {tr['round']:.2f} | "
                    f"{tr['rollout']:.2f} | {tr['critic'] + tr['policy'] + tr['value']:.2f} |",
                    flush=True,
                )
        return
    print(f"machine: {os.cpu_count()} cores; num_envs={a.num_envs}; {a.rounds} rounds per training run\n")
    print(
        "| env | script | raw env steps/s | training steps/s | ratio | s/round | rollout | critic | policy | V | rest "
        "| first round (compile) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for env_id, script in [
        (e, s) for e in a.envs for s in (["ppgi_her.py"] if e.startswith("Fetch") else ["ppgi.py", "ppgi_cv.py"])
    ]:
        raw = raw_rate(env_id, a.num_envs, a.raw_steps)
        tr = training(env_id, a.rounds, ["--num-envs", str(a.num_envs)], script)
        print(
            f"| {env_id} | {tr['script']} | {raw:.0f} | {tr['sps']:.0f} | {tr['sps'] / raw:.2f} | {tr['round']:.2f} | "
            f"{tr['rollout']:.2f} | {tr['critic']:.2f} | {tr['policy']:.2f} | {tr['value']:.2f} | {tr['rest']:.2f} | "
            f"{tr['first_round']:.1f} s ({tr['compile']:.1f} s) |",
            flush=True,
        )


if __name__ == "__main__":
    main()
