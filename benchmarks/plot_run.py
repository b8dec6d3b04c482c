"""One run's progress.csv as a PNG: the evaluation and the diagnostics that show a runaway before it is a NaN.

    python benchmarks/plot_run.py runs/<run>/progress.csv benchmarks/results/<name>.png [--copy-csv <name>.csv]

Panels: eval success (or return) and training success against env steps; mean |mu| and the share of mean
components outside the action box; mean Q(s, mu) on the Q-term states with the critic targets' mean and largest;
the policy steps taken before the KL stop.
"""

import os
import shutil
import sys

import matplotlib
from cli import Parser, usage_errors
from runs_csv import read_progress

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def column(rows, key):
    return [(int(r["global_step"]), float(r[key])) for r in rows if r.get(key, "") != ""]


def main(argv=None):
    p = Parser(description=__doc__.split("\n\n")[0])
    p.add_argument("progress", help="a run's progress.csv")
    p.add_argument("png", help="where to write the figure")
    p.add_argument("--copy-csv", help="also copy the CSV here (results are committed beside their figure)")
    p.add_argument("--title", default=None)
    with usage_errors("plot_run.py"):
        a = p.parse_args(argv)
    try:
        rows = read_progress(a.progress)
    except OSError as e:
        print(f"plot_run.py: error: cannot read {a.progress}: {e.strerror}", file=sys.stderr)
        return 2
    if not rows or "global_step" not in rows[0]:
        print(f"plot_run.py: error: {a.progress} has no rows of a run", file=sys.stderr)
        return 2
    goal = "eval/success_rate" in rows[0]
    fig, axes = plt.subplots(1, 4, figsize=(18, 3.8))
    metric = "success_rate" if goal else "episodic_return"
    # training success is a 2-episode cycle's (0, 0.5 or 1): faint, under the evaluation's curve
    for key, style, kw in ((f"charts/{metric}", "-", dict(alpha=0.3, lw=0.6)), (f"eval/{metric}", "o-", {})):
        xs = column(rows, key)
        axes[0].plot([x for x, _ in xs], [y for _, y in xs], style, ms=3, label=key, **kw)
    axes[0].set_title("evaluation and training")
    for key in ("charts/mu_abs_mean", "charts/mu_out_of_box"):
        xs = column(rows, key)
        axes[1].plot([x for x, _ in xs], [y for _, y in xs], label=key)
    axes[1].set_title("policy mean on D's states")
    for key in ("losses/q_objective", "losses/q_target_mean", "losses/q_target_max"):
        xs = column(rows, key)
        axes[2].plot([x for x, _ in xs], [y for _, y in xs], label=key)
    axes[2].set_title("critic")
    xs = column(rows, "losses/pi_iters")
    axes[3].plot([x for x, _ in xs], [y for _, y in xs], ".", ms=2, label="losses/pi_iters")
    axes[3].set_title("policy steps before the KL stop")
    for ax in axes:
        ax.set_xlabel("env steps")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    folder, name = os.path.split(os.path.abspath(a.progress))  # a run folder's name, or a committed copy's own
    fig.suptitle(a.title or os.path.basename(folder) + ("" if name == "progress.csv" else f"/{name}"), fontsize=10)
    fig.tight_layout()
    fig.savefig(a.png, dpi=110)
    if a.copy_csv:
        shutil.copy(a.progress, a.copy_csv)
    print(f"{a.png}: {len(rows)} rows, last step {rows[-1]['global_step']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
