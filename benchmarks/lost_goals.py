"""Where FetchPickAndPlace's goals go once reached: of the deterministic episodes (the evaluation's mean action) that
come within the success threshold of the goal at some step, which end there and, of those that do not, what the
object did after its last step at the goal.

Training's evaluation counts success at the episode's last step (`eval/success_rate`) and at any step
(`eval/success_rate_any`); the gap between them is goals reached and then lost. This script replays a policy from fresh
starts (an env seeded apart from training's) and sorts every episode by the object's state at its last step at the
goal and at the episode's end, read from the observation (gripper position obs[0:3], object position obs[3:6], object
relative to the gripper obs[6:9]):
- `held at the goal` / `resting at the goal`: ended at the goal, in the gripper or not;
- `dropped`: in the air (above its start) at its last step at the goal, back on the table at the end, not held;
- `carried off`: in the gripper and in the air at the end, away from the goal;
- `pushed off`: on the table at its last step at the goal and at the end (pushed or slid past it);
- `lost, other`: lost in any other way (set down off the goal, still in the gripper, among them);
- `never reached, not lifted` / `never reached, lifted`: never at the goal, split by whether the object ever rose
  5 cm (the `eval/lifted` of training); and `never reached` for tasks without an object to lift.
Per class: the episodes, their share, how many of their goals are in the air (5 cm above the table), and the medians
of the last step at the goal, of the distance to it at the end and of the object's highest rise, and how many ended
past the goal (beyond it on the line from the object's start: FetchSlide's overshoots). Then, by the goal's
height above the table (below 5 cm, 5-15, 15-30, 30 cm and up), the share of episodes that end at the goal (beside
--out, as <out>_heights.csv), and the height above which the networks' input of the object's height is clipped
(the run's --norm-clip-positions standard deviations of its statistics above their mean): the object's own
coordinate does not tell heights above it apart (the gripper's still may). Then, on any task, the same share split
by whether the networks' inputs clip the goal: the object's position input when the object stands at the goal
(obs[3:6], the obs statistics), the goal's own input (the goal statistics), both or neither (beside --out, as
<out>_clip.csv): FetchSlide's goals lie far along the table from where the object rests. "In the gripper" is the
object's centre within --held of the gripper's, "in the air" 1 cm or more above its start (the table).

    python benchmarks/lost_goals.py runs/<run>/                         # its checkpoint: the policy of now
    python benchmarks/lost_goals.py runs/<run>/model.eqx runs/<other>/ --episodes 200 --out lost.csv
"""

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from cli import Parser, UsageError, usage_errors  # noqa: E402
from critic_error import load  # noqa: E402
from gripper_paths import write_table  # noqa: E402

CLASSES = (
    "held at the goal",
    "resting at the goal",
    "dropped",
    "carried off",
    "pushed off",
    "lost, other",
    "never reached, not lifted",
    "never reached, lifted",
    "never reached",
)
COLUMNS = ["source", "global_step", "outcome", "episodes", "share", "goals_in_air", "last_at_goal_median"]
COLUMNS += ["end_distance_median", "top_median", "past_goal"]
EDGES = (0.05, 0.15, 0.3)  # m of the goal above the object's start (FetchPickAndPlace lifts half its goals 0-45 cm)
AIR, LIFT = 0.01, 0.05  # m above the object's start: off the table; lifted (as ppgi_her.lifted counts)


def outcomes(obs, ag, goal, threshold=0.05, held=0.03, has_object=True):
    """Per episode (obs [E, T+1, obs_dim], ag [E, T+1, 3], goal [E, 3]): (its class in CLASSES, the last step at the
    goal or -1, the distance to the goal at the end, the object's highest rise above its start, whether it ended past
    the goal along the line from its start). Fetch's success is the achieved goal within `threshold`, counted after
    steps 1..T as `eval/success_rate_any` counts it (an object that starts at its goal has not reached it)."""
    dist = np.linalg.norm(ag - goal[:, None], axis=-1)  # [E, T+1]
    at = dist[:, 1:] < threshold  # after each step t = 1..T
    last = np.where(at.any(1), at.shape[1] - at[:, ::-1].argmax(1), -1)
    rise = ag[:, :, 2] - ag[:, :1, 2]
    in_air, in_hand = rise > AIR, np.linalg.norm(obs[:, :, 6:9], axis=-1) < held
    out = []
    for e, t in enumerate(last):
        if not has_object:
            name = "held at the goal" if at[e, -1] else ("lost, other" if t >= 0 else "never reached")
        elif at[e, -1]:
            name = "held at the goal" if in_hand[e, -1] else "resting at the goal"
        elif t < 0:
            name = "never reached, lifted" if rise[e].max() > LIFT else "never reached, not lifted"
        elif in_hand[e, -1] and in_air[e, -1]:
            name = "carried off"
        elif in_air[e, t] and not in_air[e, -1] and not in_hand[e, -1]:
            name = "dropped"
        elif not in_air[e, t] and not in_air[e, -1]:
            name = "pushed off"
        else:
            name = "lost, other"
        past = np.dot(ag[e, -1] - goal[e], goal[e] - ag[e, 0]) > 0  # beyond the goal, seen from the start
        out.append((name, int(t), float(dist[e, -1]), float(rise[e].max()), bool(past)))
    return out


def summary(source, step, got, goal_in_air):
    """One row per class that occurs (in CLASSES' order) from outcomes' list and each episode's goal in the air."""
    rows = []
    for name in CLASSES:
        idx = [i for i, g in enumerate(got) if g[0] == name]
        if not idx:
            continue
        last = [got[i][1] for i in idx if got[i][1] >= 0]
        rows.append(dict(source=source, global_step=step, outcome=name, episodes=len(idx), share=len(idx) / len(got)))
        rows[-1] |= dict(goals_in_air=int(sum(goal_in_air[i] for i in idx)))
        rows[-1] |= dict(last_at_goal_median=float(np.median(last)) if last else np.nan)
        rows[-1] |= dict(end_distance_median=float(np.median([got[i][2] for i in idx])))
        rows[-1] |= dict(top_median=float(np.median([got[i][3] for i in idx])), past_goal=sum(got[i][4] for i in idx))
    return rows


def by_height(source, step, rise, success, success_any):
    """Per band between EDGES (the goal's height above the object's start): episodes, the share ending at the goal,
    and the share at it at any step."""
    cm = [f"{e * 100:.0f}" for e in EDGES]
    names = [f"below {cm[0]} cm", *(f"{a}-{b} cm" for a, b in zip(cm, cm[1:])), f"{cm[-1]} cm and up"]
    masks = (np.digitize(rise, EDGES) == k for k in range(len(names)))
    return shares(source, step, "goal_height", zip(names, masks, strict=True), success, success_any)


def shares(source, step, column, groups, success, success_any):
    """One row per (name, episode mask) of groups that holds an episode: its episodes, the share ending at the goal,
    and the share at it at any step; the name in `column`."""
    rows = []
    for name, i in groups:
        if i.any():
            rows.append(dict(source=source, global_step=step, **{column: name}, episodes=int(i.sum())))
            rows[-1] |= dict(at_goal_end=float(success[i].mean()), at_goal_any=float(success_any[i].mean()))
    return rows


def shares_line(rows, column):
    """shares' rows as one printed line: `name share of episodes, ...`."""
    return ", ".join(f"{r[column]} {r['at_goal_end']:.2f} of {r['episodes']}" for r in rows)


CLIPPED = ("neither clipped", "object's input clipped", "goal's input clipped", "both clipped")


def clipped_at_goal(goal, norm):
    """Per episode of goals [E, 3]: whether the networks' input clips the object's position when the object stands at
    its goal (obs[3:6] standardised by the obs statistics), and whether it clips the goal's own input, on any axis.
    norm = ppgi_her.norm_of(...)."""
    (obs_mean, obs_std, obs_clip), (goal_mean, goal_std, goal_clip) = (tuple(map(np.asarray, n)) for n in norm)
    obj = np.abs(goal - obs_mean[3:6]) / obs_std[3:6] > obs_clip[3:6]
    own = np.abs(goal - goal_mean) / goal_std > goal_clip
    return obj.any(1), own.any(1)


def by_clip(source, step, obj, own, success, success_any):
    """Per class of CLIPPED (from clipped_at_goal's two masks): episodes, the share ending at the goal, and the share
    at it at any step."""
    masks = (~obj & ~own, obj & ~own, ~obj & own, obj & own)
    return shares(source, step, "goal", zip(CLIPPED, masks, strict=True), success, success_any)


def replay(ph, cfg, actor, norm, n_episodes, seed):
    """n deterministic episodes of the mean action (as the evaluation plays them) from one env seeded `seed`."""
    import gymnasium as gym  # noqa: PLC0415

    envs, _ = ph.make_vector_env(cfg["env_id"], 1, seed, gym.vector.AutoresetMode.DISABLED)
    try:
        policy = ph.make_policy(actor, norm, None, None, deterministic=True)
        ep = ph.run_episodes(envs, policy, n_episodes, gym.spec(cfg["env_id"]).max_episode_steps)
        threshold = envs.get_attr("distance_threshold")[0]
    finally:
        envs.close()
    return ep, threshold


def parse(argv):
    p = Parser(description=__doc__.split("\n\n")[0])
    p.add_argument("models", nargs="+", help="ppgi_her.py run folders (their checkpoints) or saved model .eqx files")
    p.add_argument("--episodes", type=int, default=200, help="episodes per model (default %(default)s)")
    p.add_argument("--seed", type=int, default=40_000, help="env seed of the episodes (default %(default)s)")
    p.add_argument("--held", type=float, default=0.03, help="object within this of the gripper: held (default 0.03 m)")
    p.add_argument("--out", help="also write the table to this CSV")
    args = p.parse_args(argv)
    if args.episodes <= 0:
        raise UsageError(f"--episodes must be positive, got {args.episodes}")
    if args.seed < 0:
        raise UsageError(f"--seed must be non-negative, got {args.seed}")
    if not args.held > 0:
        raise UsageError(f"--held must be positive, got {args.held}")
    return args


def main(argv=None):
    with usage_errors("lost_goals.py"):
        args = parse(sys.argv[1:] if argv is None else argv)
        import ppgi_her as ph  # noqa: PLC0415

        rows, heights, clips = [], [], []
        for path in args.models:
            cfg, step, actor, _, obs_stats, goal_stats = load(ph, path)
            norm = ph.norm_of(cfg, obs_stats, goal_stats)
            ep, threshold = replay(ph, cfg, actor, norm, args.episodes, args.seed)
            has_object = not cfg["env_id"].startswith("FetchReach")
            got = outcomes(ep.obs, ep.ag, ep.goal, threshold, args.held, has_object)
            goal_rise = ep.goal[:, 2] - ep.ag[:, 0, 2]  # the goal's height above the object's start
            goal_in_air = goal_rise > LIFT if has_object else np.zeros(len(got), bool)
            table = summary(path, step, got, goal_in_air)
            end, any_ = ep.success.mean(), ep.success_any.mean()
            print(f"{path}: {cfg['env_id']}, {step:,} steps, {len(got)} episodes from env seed {args.seed}")
            print(
                f"  at the goal at the end {end:.2f}, at any step {any_:.2f}; goals in the air {goal_in_air.mean():.2f}"
            )
            for r in table:
                last = (
                    "" if np.isnan(r["last_at_goal_median"]) else f"last at it at t = {r['last_at_goal_median']:.0f}, "
                )
                print(
                    f"  {r['outcome']:<26} {r['episodes']:4d} ({r['share']:4.0%}), {r['goals_in_air']:3d} goals in the "
                    f"air; medians: {last}{r['end_distance_median'] * 100:.1f} cm from the goal at the end, "
                    f"lifted {r['top_median'] * 100:.0f} cm at most; {r['past_goal']} ended past the goal"
                )
            rows += table
            if has_object:
                mine = by_height(path, step, goal_rise, ep.success, ep.success_any)
                mean, std, clip = map(np.asarray, norm[0])
                top = float(mean[5] + clip[5] * std[5] - ep.ag[:, 0, 2].mean())  # obs[5]: the object's height
                heights += [h | dict(height_input_saturates=top) for h in mine]
                print(f"  by the goal's height above the table: {shares_line(mine, 'goal_height')}")
                print(f"  the object's height, standardised, reaches the clip {top * 100:.0f} cm above the table")
            mine = by_clip(path, step, *clipped_at_goal(ep.goal, norm), ep.success, ep.success_any)
            clips += mine
            print(f"  by the inputs' clip at the goal: {shares_line(mine, 'goal')}")
        if args.out:
            write_table(args.out, rows, COLUMNS, 4)
            if heights:
                write_table(os.path.splitext(args.out)[0] + "_heights.csv", heights, digits=4)
            write_table(os.path.splitext(args.out)[0] + "_clip.csv", clips, digits=4)


if __name__ == "__main__":
    main()
