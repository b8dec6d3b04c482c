"""Fig. 10 of the thesis: where the gripper and the object go, for saved FetchPush policies at a few points
of training.

For each saved model (one panel each): a few deterministic episodes (the mean action) from the same seeded
starts, drawn in the table's x-y plane: the gripper's path (obs[:3], dashed), the object's path (the
achieved goal, solid), the gripper's start (star, as the thesis), the object's start (square) and the goal
(circle). The same seed gives every panel the same starts and goals, so the panels differ only in the policy.

    python benchmarks/gripper_paths.py --sweep fig10 --budget small      # the models benchmarks/sweep.py saved
    python benchmarks/gripper_paths.py runs/<run>/models/model_*.eqx     # any saved ppgi_her.py models
    python benchmarks/gripper_paths.py runs/<run>/ --episodes 5 --out paths.png
    python benchmarks/gripper_paths.py --sweep fig10 --budget full --at 3500000 3750000 4000000   # as the thesis

A model is a `model.eqx` of `ppgi_her.py --save-model` (config.json beside it) or a snapshot
`RUN_DIR/models/model_<step>.eqx` (config.json in RUN_DIR); a folder stands for every model in it. Writes
the PNG and, beside it, a CSV of the paths (model, episode, t, gripper x y z, object x y z, goal x y z).
"""

import csv
import glob
import json
import os
import re
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from cli import Parser, UsageError, usage_errors  # noqa: E402


def write_table(path, rows, columns=None, digits=None):
    """rows (dicts) as a CSV at path, in `columns` (default: the first row's keys), floats rounded to `digits`."""
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, columns or list(rows[0]))
        w.writeheader()
        w.writerows({k: round(v, digits) if digits and isinstance(v, float) else v for k, v in r.items()} for r in rows)
    print(f"wrote {path}", file=sys.stderr)


def find_models(paths):
    """Expand folders to the models in them (model.eqx and models/model_*.eqx), in training order."""
    out = []
    for p in paths:
        if os.path.isdir(p):
            found = sorted(glob.glob(os.path.join(p, "**", "model*.eqx"), recursive=True))
            if not found:
                raise UsageError(f"no model*.eqx under {p}")
            out += found
        elif os.path.isfile(p):
            out.append(p)
        else:
            raise UsageError(f"no such model or folder: {p}")
    return out


def config_of(path):
    """config.json beside the model, or in the parent folder for RUN_DIR/models/model_<step>.eqx."""
    here = os.path.dirname(os.path.abspath(path))
    for d in (here, os.path.dirname(here)):
        f = os.path.join(d, "config.json")
        if os.path.isfile(f):
            try:
                with open(f) as fh:
                    cfg = json.load(fh)
            except ValueError:
                raise UsageError(f"{f} is not JSON") from None
            if not isinstance(cfg, dict) or cfg.get("script") != "ppgi_her.py":
                raise UsageError(f"{f} is not the config of a ppgi_her.py run")
            return cfg
    raise UsageError(f"no config.json beside {path} or in its parent folder")


def episode_steps(cfg):
    """The run's fixed episode length T (50 for Fetch); ppgi_her.py, imported first, registers the Fetch envs."""
    import gymnasium as gym  # noqa: PLC0415

    return gym.spec(cfg["env_id"]).max_episode_steps


def global_step_of(path, cfg):
    """The env steps a model was trained for: from a snapshot's name, else the run's whole budget."""
    m = re.search(r"model_(\d+)\.eqx$", path)
    if m:
        return int(m.group(1))
    unit = cfg["episodes_per_cycle"] * episode_steps(cfg)
    return cfg["total_timesteps"] // unit * unit


def load(ph, path, cfg):
    """The actor and normaliser of a saved model, in the shapes of its run's config (as --eval-model loads it)."""
    import equinox as eqx  # noqa: PLC0415

    try:
        like = ph.model_like(ph.resolve_env_id(cfg["env_id"]), cfg)
        actor, _, obs_stats, goal_stats = eqx.tree_deserialise_leaves(path, like)
    except Exception as e:  # a truncated file, or one of another env's shapes
        raise UsageError(f"cannot load {path}: {type(e).__name__}: {e}".splitlines()[0]) from None
    return actor, ph.norm_of(cfg, obs_stats, goal_stats)  # at the run's clips


def paths_of(ph, model, cfg, n_episodes, seed):
    """n deterministic episodes of one model from the envs seeded `seed`: gripper, object, goal per step."""
    import gymnasium as gym  # noqa: PLC0415

    env_id = ph.resolve_env_id(cfg["env_id"])
    # one env: episode i starts from the same state in every panel
    envs, _ = ph.make_vector_env(env_id, 1, seed, gym.vector.AutoresetMode.DISABLED)
    try:
        actor, norm = load(ph, model, cfg)
        policy = ph.make_policy(actor, norm, None, envs.single_action_space, deterministic=True)
        ep = ph.run_episodes(envs, policy, n_episodes, gym.spec(env_id).max_episode_steps)
    finally:
        envs.close()
    return ep.obs[:, :, :3], ep.ag, ep.goal, ep.success


def draw(panels, out_png, title):
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    n = len(panels)
    fig, axes = plt.subplots(1, n, figsize=(max(4.4 * n, 9.0), 4.6), squeeze=False)
    for ax, (name, (grip, obj, goal, success)) in zip(axes[0], panels):
        for e in range(len(goal)):
            c = f"C{e}"
            ax.plot(grip[e, :, 0], grip[e, :, 1], "--", color=c, lw=1, alpha=0.8)
            ax.plot(obj[e, :, 0], obj[e, :, 1], "-", color=c, lw=2)
            ax.plot(*grip[e, 0, :2], "*", color=c, ms=13, mec="black", mew=0.5)  # the thesis' markers: star start,
            ax.plot(*goal[e, :2], "o", color=c, ms=8, mec="black", mew=0.5)  # circle goal
            ax.plot(*obj[e, 0, :2], "s", color=c, ms=6, mfc="white")
        ax.set_title(f"{name}\n{int(success.sum())}/{len(success)} episodes end at the goal", fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    handles = [
        plt.Line2D([], [], ls="--", color="gray", label="gripper path"),
        plt.Line2D([], [], ls="-", lw=2, color="gray", label="object path"),
        plt.Line2D([], [], ls="", marker="*", ms=11, color="gray", mec="black", label="gripper start"),
        plt.Line2D([], [], ls="", marker="s", mfc="white", color="gray", label="object start"),
        plt.Line2D([], [], ls="", marker="o", color="gray", mec="black", label="goal"),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=5, fontsize=8, frameon=False, handlelength=1.8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def parse(argv):
    p = Parser(description=__doc__.split("\n\n")[0])
    p.add_argument("models", nargs="*", help="model .eqx files, or folders holding them")
    p.add_argument("--sweep", help="take the models of this sweep.py experiment (e.g. fig10)")
    p.add_argument("--budget", default="small", help="with --sweep: small or full")
    p.add_argument("--results-dir", help="with --sweep: sweep.py's --results-dir")
    p.add_argument("--episodes", type=int, default=5, help="episodes per panel (default %(default)s)")
    p.add_argument("--seed", type=int, default=100, help="env seed of the episodes, the same in every panel")
    p.add_argument("--at", type=int, nargs="+", help="draw only the models nearest these env steps")
    p.add_argument("--out", help="PNG to write (default benchmarks/results/fig10_<budget>_gripper.png with --sweep)")
    args = p.parse_args(argv)
    if bool(args.models) == bool(args.sweep):
        raise UsageError("give either model paths or --sweep EXPERIMENT")
    if args.episodes <= 0:
        raise UsageError(f"--episodes must be positive, got {args.episodes}")
    if args.at and any(a <= 0 for a in args.at):
        raise UsageError("--at steps must be positive")
    if args.seed < 0:
        raise UsageError(f"--seed must be non-negative, got {args.seed}")
    return args


def main(argv=None):
    with usage_errors("gripper_paths.py"):
        args = parse(sys.argv[1:] if argv is None else argv)
        if args.sweep:
            import sweep  # noqa: PLC0415

            if args.sweep not in sweep.EXPERIMENTS or args.budget not in ("small", "full"):
                raise UsageError(f"unknown experiment or budget: {args.sweep} {args.budget}")
            results = os.path.abspath(args.results_dir or sweep.RESULTS)
            models = []
            for r in sweep.make_runs(args.sweep, args.budget, results):
                got = sweep.progress_of(r.folder) if sweep.is_complete(r) else None
                if got is None:
                    raise UsageError(
                        f"{args.sweep} {args.budget}: run {r.label!r} seed {r.seed} is not complete; "
                        f"run benchmarks/sweep.py {args.sweep} --budget {args.budget} first"
                    )
                run_models = find_models([got[2]])
                models += [m for m in run_models if m not in models]
            out = args.out or os.path.join(results, f"{args.sweep}_{args.budget}_gripper.png")  # not sweep.py's own PNG
        else:
            models = find_models(args.models)
            out = args.out or "gripper_paths.png"
        import ppgi_her as ph  # noqa: PLC0415

        entries = []
        for m in models:
            cfg = config_of(m)
            step = global_step_of(m, cfg)
            entries.append((step, m, cfg))
        entries.sort(key=lambda e: (e[0], "models" not in e[1]))  # a snapshot before a model.eqx of its step
        entries = [e for i, e in enumerate(entries) if i == 0 or e[0] != entries[i - 1][0]]  # one per step
        if args.at:  # the model nearest each asked step
            entries = [min(entries, key=lambda e: abs(e[0] - at)) for at in args.at]
            entries = [e for i, e in enumerate(entries) if e not in entries[:i]]
        panels, rows = [], []
        for step, m, cfg in entries:
            grip, obj, goal, success = paths_of(ph, m, cfg, args.episodes, args.seed)
            cycles = step // (cfg["episodes_per_cycle"] * episode_steps(cfg))
            name = f"{cfg['env_id']} nu={cfg['nu']}: after {cycles} updates ({step:,} steps)"
            panels.append((name, (grip, obj, goal, success)))
            shown = os.path.relpath(m, ROOT) if os.path.abspath(m).startswith(ROOT + os.sep) else os.path.abspath(m)
            for e in range(len(goal)):
                for t in range(grip.shape[1]):
                    rows.append(
                        dict(
                            model=shown,
                            global_step=step,
                            episode=e,
                            t=t,
                            **{f"gripper_{a}": round(float(grip[e, t, i]), 5) for i, a in enumerate("xyz")},
                            **{f"object_{a}": round(float(obj[e, t, i]), 5) for i, a in enumerate("xyz")},
                            **{f"goal_{a}": round(float(goal[e, i]), 5) for i, a in enumerate("xyz")},
                            success=int(success[e]),
                        )
                    )
            print(f"{m}: {step} steps, {int(success.sum())}/{len(success)} at the goal", file=sys.stderr)
        os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
        draw(
            panels,
            out,
            f"Fig. 10: gripper and object paths in the x-y plane, {args.episodes} deterministic "
            f"episodes from env seed {args.seed}",
        )
        print(f"wrote {out}", file=sys.stderr)
        write_table(os.path.splitext(out)[0] + "_paths.csv", rows)


if __name__ == "__main__":
    main()
