"""Configurations that differ in one setting (arms), several seeds each, side by side: eval success against env
steps (one panel per arm with every seed, and one of each arm's mean over its seeds) and a Markdown table of how
soon each arm learns and how steadily it holds what it learned.

    python benchmarks/compare_arms.py benchmarks/results/<name>.png \
        --arm "nu = 0.8" benchmarks/results/fetchpush_defaults_nu08/seed{1,2,3}.csv \
        --arm "nu = 1" benchmarks/results/fetchpush_defaults_nu1/seed{1,2,3}.csv

With --until, every run is read only to that step (arms stopped at different steps compare over the same steps).
Steadiness is read two ways. From each seed's first evaluation >= 0.9 to its end: the share of evaluations >= 0.8,
the least, and how many fall below 0.6 (these depend on when the seed learned). Over a window, each run's last
--window steps or, with --window-from, its evaluations from that step on (pick a step that every seed has passed 0.9
by: in a fixed window a seed that learned late may still be learning): the mean, the share >= 0.8, the least, and
the spread of a seed's evaluations about its own mean beside the spread that the evaluation's own sampling gives
(binomial, --eval-episodes episodes at the window's success rate): a policy that holds what it learned shows
little more than the sampling spread.
"""

import math
import sys

import matplotlib
from cli import Parser, usage_errors
from runs_csv import first_reaching, read_progress

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import FuncFormatter  # noqa: E402


def evals(path, metric):
    return [(int(r["global_step"]), float(r[metric])) for r in read_progress(path) if r[metric]]


def steadiness(runs, window, episodes, window_from=None):
    """One arm's row: runs is a list of [(step, success)], one per seed."""
    firsts, after, win, within, binom, jumps = [], [], [], [], [], []
    for pts in runs:
        reached = first_reaching(pts, 0.9)
        hit = reached[0] if reached else None
        firsts.append(hit)
        after += [v for s, v in pts if hit is not None and s >= hit]
        last = [v for s, v in pts if (s >= window_from if window_from is not None else s > pts[-1][0] - window)]
        if not last:
            raise ValueError(f"no evaluation from step {window_from} on")
        win += last
        mean = sum(last) / len(last)
        within.append((sum((v - mean) ** 2 for v in last), len(last) - 1))  # pooled below, weighted by dof
        binom.append(mean * (1 - mean) / episodes)
        jumps += [abs(b - a) for a, b in zip(last, last[1:], strict=False)]
    first = " / ".join(f"{s // 1000}k" if s is not None else "-" for s in firsts)
    if after:
        held = f"{sum(v >= 0.8 for v in after) / len(after):.0%} of {len(after)}"
        least, low = f"{min(after):.2f}", str(sum(v < 0.6 for v in after))
    else:
        held = least = low = "-"
    return [
        first,
        held,
        least,
        low,
        f"{sum(win) / len(win):.2f}",
        f"{sum(v >= 0.8 for v in win) / len(win):.0%} of {len(win)}",
        f"{min(win):.2f}",
        f"{math.sqrt(sum(ss for ss, _ in within) / max(sum(d for _, d in within), 1)):.3f}"
        f" ({math.sqrt(sum(binom) / len(binom)):.3f})",
        f"{sum(jumps) / max(len(jumps), 1):.3f}",
    ]


def main(argv=None):
    p = Parser(description=__doc__.split("\n\n")[0])
    p.add_argument("png")
    p.add_argument(
        "--arm",
        nargs="+",
        action="append",
        required=True,
        metavar=("LABEL", "CSV"),
        help="an arm's label, then one progress.csv (or committed seed<N>.csv) per seed",
    )
    p.add_argument("--metric", default="eval/success_rate")
    p.add_argument(
        "--window", type=int, default=300_000, help="env steps at the end of each run read for the mean and spread"
    )
    p.add_argument("--window-from", type=int, help="read the window from this env step on instead")
    p.add_argument("--until", type=int, help="read every run only to this env step: arms stopped at different steps")
    p.add_argument("--eval-episodes", type=int, default=50, help="episodes per evaluation (for the sampling spread)")
    p.add_argument("--title", default="")
    with usage_errors("compare_arms.py"):
        a = p.parse_args(argv)
    for flag, v in (("--window", a.window), ("--eval-episodes", a.eval_episodes)):
        if v <= 0:
            print(f"compare_arms.py: error: {flag} must be positive, got {v}", file=sys.stderr)
            return 2
    arms = []
    for label, *paths in a.arm:
        if not paths:
            print(f"compare_arms.py: error: --arm {label!r} names no CSV", file=sys.stderr)
            return 2
        runs = []
        for path in paths:
            try:
                runs.append([(s, v) for s, v in evals(path, a.metric) if a.until is None or s <= a.until])
            except (OSError, KeyError, ValueError) as e:
                print(f"compare_arms.py: error: cannot read {a.metric} from {path}: {e}", file=sys.stderr)
                return 2
            if not runs[-1]:
                until = "" if a.until is None else f" by step {a.until}"
                print(f"compare_arms.py: error: {path} has no {a.metric}{until} yet", file=sys.stderr)
                return 2
        arms.append((label, paths, runs))
    w = f"from {a.window_from:,}" if a.window_from is not None else f"last {a.window // 1000}k steps"
    head = ["arm", "seeds", "first >= 0.9", "evals >= 0.8 after it", "least after it", "below 0.6 after it"]
    head += [
        f"mean, {w}",
        f">= 0.8, {w}",
        f"least, {w}",
        "spread in a seed (sampling)",
        "mean abs. change eval to eval",
    ]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    fig, axes = plt.subplots(1, len(arms) + 1, figsize=(4.2 * (len(arms) + 1), 3.6), sharey=True)
    for i, (label, paths, runs) in enumerate(arms):
        try:
            row = steadiness(runs, a.window, a.eval_episodes, a.window_from)
        except ValueError as e:
            print(f"compare_arms.py: error: {label}: {e}", file=sys.stderr)
            return 2
        print(f"| {label} | {len(runs)} | " + " | ".join(row) + " |")
        for path, pts in zip(paths, runs, strict=True):
            axes[i].plot([s for s, _ in pts], [v for _, v in pts], "-", lw=0.9, alpha=0.8, label=path.split("/")[-1])
        steps = sorted(set.intersection(*(set(s for s, _ in pts) for pts in runs)))
        mean = [sum(dict(pts)[s] for pts in runs) / len(runs) for s in steps]
        axes[i].plot(steps, mean, "k-", lw=1.6, label="mean")
        named = f"{label} ({len(runs)} seed{'s' * (len(runs) > 1)})"
        axes[-1].plot(steps, mean, "-", lw=1.4, label=named)
        axes[i].set_title(named, fontsize=9)
    axes[-1].set_title("mean over seeds", fontsize=9)
    for ax in axes:
        ax.axhline(0.8, color="grey", lw=0.6, ls=":")
        ax.set_xlabel("env steps")
        ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:.0f}k"))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0].set_ylabel(a.metric)
    fig.suptitle(a.title, fontsize=9)
    fig.tight_layout()
    fig.savefig(a.png, dpi=110)
    return 0


if __name__ == "__main__":
    sys.exit(main())
