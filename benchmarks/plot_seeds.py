"""Several runs of one configuration (seeds) side by side: eval success against env steps and minutes, and a
Markdown table of when each first reached 0.5 and 0.9, its final success, the least success after 0.9, the
share of evaluations >= 0.8 from the first 0.9 on and how many steps that covers, and the evaluation from which
it stays >= 0.8.

    python benchmarks/plot_seeds.py benchmarks/results/<name>.png runs/*/progress.csv [--copy-csv-to DIR]
"""

import functools
import json
import os
import re
import shutil
import sys

import matplotlib
from cli import Parser, usage_errors
from runs_csv import first_reaching, read_progress

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


@functools.cache  # evals and copy_name both ask; read once
def run_config(path):
    """The config.json beside a CSV (a run folder's), or None."""
    config = os.path.join(os.path.dirname(path), "config.json")
    return json.load(open(config)) if os.path.exists(config) else None


def evals(path, metric, label_by=("seed",)):
    rows = read_progress(path)
    seed = None
    if (cfg := run_config(path)) is not None:
        seed = ", ".join(f"{k} {cfg.get(k)}" for k in label_by) if label_by != ("seed",) else cfg.get("seed")
    elif m := re.fullmatch(r"(?:(\w+?)_)?seed(\d+)(?:_(\w+))?\.csv", os.path.basename(path)):
        # seed<N>.csv: --copy-csv-to's; seed<N>_rerun.csv, <arm>_seed<N>.csv: another run, or a screen's
        note = " ".join(part.replace("_", " ") for part in (m[1], m[3]) if part)
        seed = int(m[2]) if not note else f"{m[2]} ({note})"
    return seed, [(int(r["global_step"]), float(r["wall_time"]) / 60, float(r[metric])) for r in rows if r[metric]]


def copy_name(path):
    """--copy-csv-to's name for a run's progress.csv: seed<N>.csv by its config.json, else the file's own name."""
    if os.path.basename(path) == "progress.csv" and "seed" in (run_config(path) or {}):
        return f"seed{run_config(path)['seed']}.csv"
    return os.path.basename(path)


def holds_from(points, threshold):
    """The first evaluation from which every later one is >= threshold (None if the last one is below)."""
    i = len(points)
    while i and points[i - 1][2] >= threshold:
        i -= 1
    return points[i][:2] if i < len(points) else None


def main(argv=None):
    p = Parser(description=__doc__.split("\n\n")[0])
    p.add_argument("png")
    p.add_argument("progress", nargs="+", help="progress.csv of each run")
    p.add_argument("--metric", default="eval/success_rate")
    p.add_argument("--title", default="")
    p.add_argument("--copy-csv-to", help="copy each progress.csv here as seed<N>.csv (committed beside the figure)")
    p.add_argument("--label-by", default="seed", help="config.json fields that name each run, comma-separated")
    with usage_errors("plot_seeds.py"):
        a = p.parse_args(argv)
    runs = []
    for path in a.progress:
        try:
            runs.append((path, *evals(path, a.metric, tuple(a.label_by.split(",")))))
        except (OSError, KeyError, ValueError) as e:
            print(f"plot_seeds.py: error: cannot read {a.metric} from {path}: {e}", file=sys.stderr)
            return 2
    copies = [copy_name(path) for path, *_ in runs] if a.copy_csv_to else []
    clash = next((n for n in copies if copies.count(n) > 1), None)
    if clash:  # two seeds' copies under one name: the second would overwrite the first
        print(f"plot_seeds.py: error: --copy-csv-to would write two runs as {clash}; copy them apart", file=sys.stderr)
        return 2
    if not any(pts for *_, pts in runs):
        print(f"plot_seeds.py: error: no run has a {a.metric} yet: nothing to plot", file=sys.stderr)
        return 2
    for (path, *_), name in zip(runs, copies, strict=True) if a.copy_csv_to else ():  # each, evaluated yet or not
        target = os.path.join(a.copy_csv_to, name)
        if os.path.isfile(target) and os.path.samefile(path, target):
            continue  # already the copy
        if os.path.isfile(target):  # a run copied again as it goes on: its longer CSV replaces the copy
            before = len(read_progress(target))
            print(f"plot_seeds.py: {target} replaced ({before} rows, now {len(read_progress(path))})", file=sys.stderr)
        os.makedirs(a.copy_csv_to, exist_ok=True)
        shutil.copy(path, target)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    head = ["seed", "steps (min) to 0.5", "steps (min) to 0.9", "final", "least after first 0.9"]
    head += ["evals >= 0.8 after it", "steps after it", ">= 0.8 from (min) on", "last step (min)"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for path, seed, pts in runs:
        name = os.path.basename(path) if seed is None else seed
        if not pts:
            print(f"| {name} | no evaluation yet |" + " |" * (len(head) - 2))
            continue
        label = f"seed {seed}" if seed is not None else path
        axes[0].plot([s for s, _, _ in pts], [v for _, _, v in pts], "o-", ms=2, label=label)
        axes[1].plot([m for _, m, _ in pts], [v for _, _, v in pts], "o-", ms=2, label=label)
        cells = []
        for threshold in (0.5, 0.9):
            hit = first_reaching(pts, threshold)
            cells.append(f"{hit[0]:,} ({hit[1]:.1f})" if hit else "-")
        hit = first_reaching(pts, 0.9)
        later = [v for s, _, v in pts if hit and s >= hit[0]]
        after = f"{min(later):.2f}" if hit else "-"
        share = f"{sum(v >= 0.8 for v in later) / len(later):.0%} of {len(later)}" if hit else "-"
        span = f"{pts[-1][0] - hit[0]:,}" if hit else "-"
        hold = holds_from(pts, 0.8)
        hold = f"{hold[0]:,} ({hold[1]:.1f})" if hold else "-"
        last = f"{pts[-1][0]:,} ({pts[-1][1]:.1f})"
        print(f"| {name} | {cells[0]} | {cells[1]} | {pts[-1][2]:.2f} | {after} | {share} | {span} | {hold} | {last} |")
    for ax, xlabel in zip(axes, ("env steps", "minutes (wall clock)"), strict=True):
        ax.set_xlabel(xlabel)
        ax.set_ylabel(a.metric)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(a.title, fontsize=9)
    fig.tight_layout()
    fig.savefig(a.png, dpi=110)
    return 0


if __name__ == "__main__":
    sys.exit(main())
