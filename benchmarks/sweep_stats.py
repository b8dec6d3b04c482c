"""Statistics and figures of benchmarks/sweep.py's experiments, from the rows it collects from the runs (one per
run and eval point, as in `<experiment>_<budget>.csv`): the per-seed curves, returns normalised task by task, the
interquartile mean over seeds (and tasks) with its 95% stratified bootstrap interval (rliable, Agarwal et al.,
2021), the summary CSV (`<experiment>_<budget>_summary.csv`: final, best, mean over the run, first step at a
threshold) and the figure (`<experiment>_<budget>.png`: IQM curves, a performance profile, a table of the
thesis' as bars) with its title."""

import csv
import os
import sys

import numpy as np
from experiments import EXPERIMENTS
from runs_csv import first_reaching


def write_csv(path, rows):
    tmp = path + ".tmp"
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def curves(rows, label, env_id):
    """steps, (seeds x steps) values over the eval steps all seeds of `label` on `env_id` share, and the seeds."""
    by_seed = {}
    for r in rows:
        if r["label"] == label and r["env_id"] == env_id:
            by_seed.setdefault(r["seed"], {})[r["global_step"]] = r["value"]
    if not by_seed:
        return None
    steps = sorted(set.intersection(*(set(d) for d in by_seed.values())))
    seeds = sorted(by_seed)
    return np.array(steps), np.array([[by_seed[s][t] for t in steps] for s in seeds]), seeds


def final_ranges(rows):
    """env id -> (lowest, highest) final evaluation of the runs on it: the scale of its normalised scores."""
    last = {}  # (env id, label, seed) -> (step, value) of the run's final evaluation
    for r in rows:
        key = (r["env_id"], r["label"], r["seed"])
        last[key] = max(last.get(key, (-1, 0.0)), (r["global_step"], r["value"]))
    ranges = {}
    for (env_id, _, _), (_, v) in last.items():
        lo, hi = ranges.get(env_id, (v, v))
        ranges[env_id] = (min(lo, v), max(hi, v))
    return ranges


def task_scores(rows, label, env_ids, ranges=None):
    """(steps, runs x tasks x steps, seeds) of `label` over the tasks. With several tasks each task's returns
    are scaled by the range of the final evaluations of all the experiment's runs on it (`final_ranges`): 0 is the
    worst run at the end, 1 the best (returns of different tasks are not comparable; the final range, not every
    eval point's, so that one early collapse does not squash the scale). None unless every task has the same seeds
    and eval steps."""
    got = [curves(rows, label, e) for e in env_ids]
    if any(g is None for g in got) or any(g[2] != got[0][2] or not np.array_equal(g[0], got[0][0]) for g in got):
        return None
    vals = [v for _, v, _ in got]
    if len(env_ids) > 1:
        ranges = ranges or final_ranges(rows)
        vals = [(v - ranges[e][0]) / (np.ptp(ranges[e]) or 1.0) for e, v in zip(env_ids, vals)]
    return got[0][0], np.stack(vals, axis=1), got[0][2]


def iqm_interval(scores, reps=2000, seed=0):
    """rliable (Agarwal et al., 2021): the interquartile mean over runs x tasks at each eval step of `scores`
    (runs x tasks x steps) and its 95% stratified bootstrap interval (runs resampled within each task).
    Returns (iqm, lo, hi), each [steps]."""
    from rliable import library as rly  # noqa: PLC0415 - --list and the runs need no statistics
    from scipy.stats import trim_mean  # noqa: PLC0415

    def per_step(x):  # rliable's metrics.aggregate_iqm (a 25% trimmed mean over runs x tasks), at every step at once
        return trim_mean(x.reshape(-1, x.shape[-1]), proportiontocut=0.25, axis=0)

    # rliable draws from NumPy's global generator: seeded for each curve, so that its interval does not depend on
    # which other curves are estimated with it, and a summary row and a plotted band agree
    np.random.seed(seed)
    point, ci = rly.get_interval_estimates({"x": scores}, per_step, reps=reps)
    return point["x"], ci["x"][0], ci["x"][1]


def _is_rate(exp):
    return exp.metric.endswith("success_rate")


def estimates(exp, rows):
    """Per group of tasks (each task alone, and all of them where there are several): label -> (steps, scores,
    seeds, iqm, lo, hi). Computed once, for the summary and the plot. Success rates share one scale, [0, 1], and
    are aggregated as they are; returns are normalised task by task (`task_scores`)."""
    groups = [(e,) for e in exp.env_ids] + ([exp.env_ids] if len(exp.env_ids) > 1 else [])
    ranges = {e: (0.0, 1.0) for e in exp.env_ids} if _is_rate(exp) else final_ranges(rows)
    out = {}
    for tasks in groups:
        scores = {label: task_scores(rows, label, tasks, ranges) for label in exp.runs}
        out[tasks] = {label: (*sc, *iqm_interval(sc[1])) for label, sc in scores.items() if sc is not None}
    return out


def summarise(name, budget, est, results_dir):
    """Per task and curve: the final IQM over seeds with its 95% stratified bootstrap interval, the best IQM and
    its step, the IQM curve's mean over all eval points (an area under the curve) and over the last quarter of
    them, its largest drop from the running best, each seed's final value (task by task); with a threshold, each
    seed's first step at it. With several tasks, a row per curve over all of them too (task "all"; returns
    normalised)."""
    exp = EXPERIMENTS[name]
    out = []
    for tasks, curves_of in est.items():
        for label, (steps, vals, seeds, iqm, lo, hi) in curves_of.items():
            q = max(1, len(steps) // 4)
            rec = dict(
                env_id=tasks[0] if len(tasks) == 1 else "all",
                label=label,
                seeds=" ".join(map(str, seeds)),
                last_step=int(steps[-1]),
                final_iqm=round(float(iqm[-1]), 3),
                final_ci_lo=round(float(lo[-1]), 3),
                final_ci_hi=round(float(hi[-1]), 3),
                best_iqm=round(float(iqm.max()), 3),
                best_step=int(steps[iqm.argmax()]),
                iqm_over_run=round(float(iqm.mean()), 3),
                last_quarter_iqm=round(float(iqm[-q:].mean()), 3),
                max_drop_from_best=round(float((np.maximum.accumulate(iqm) - iqm).max()), 3),
                per_seed_final=" ".join(f"{v:.3g}" for v in vals[:, :, -1].T.ravel()),
            )
            if exp.reference:  # the "all tasks" row has none
                rec["thesis"] = exp.reference.get((tasks[0], label), "") if len(tasks) == 1 else ""
            if exp.threshold is not None:  # task by task, seed by seed, as per_seed_final
                firsts = []
                for row in vals.transpose(1, 0, 2).reshape(-1, vals.shape[-1]):
                    hit = first_reaching(zip(steps, row), exp.threshold)
                    firsts.append(str(int(hit[0])) if hit else "-")
                rec[f"first_step_ge_{exp.threshold}"] = " ".join(firsts)
            out.append(rec)
    path = os.path.join(results_dir, f"{name}_{budget}_summary.csv")
    write_csv(path, out)
    for rec in out:
        print("  " + ", ".join(f"{k}={v}" for k, v in rec.items()), file=sys.stderr)
    return out


def plot(name, budget, est, results_dir):
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415
    from rliable import library as rly  # noqa: PLC0415

    exp = EXPERIMENTS[name]
    panels = [(title, (env_id,), labels) for title, (env_id, labels) in exp.panels.items()]
    if len(exp.env_ids) > 1 and not exp.reference:  # a table of the thesis' compares task by task
        scale = "" if _is_rate(exp) else " (normalised)"
        panels.append((f"all {len(exp.env_ids)} tasks{scale}", exp.env_ids, list(exp.runs)))
    n = len(panels) + exp.profile
    cols = n if n <= 3 else 2
    height = 0.3 * max(len(labels) for _, _, labels in panels) + 1.5 if exp.reference else 3.8
    fig, axes = plt.subplots(-(-n // cols), cols, figsize=(max(5.2 * cols, 9.5), height * -(-n // cols)), squeeze=False)
    axes = axes.reshape(1, -1)
    colours = {label: f"C{i}" for i, label in enumerate(exp.runs)}
    empty = lambda ax: ax.text(
        0.5, 0.5, "no complete run on all its tasks yet", ha="center", transform=ax.transAxes, color="0.4"
    )
    for ax, (title, tasks, labels) in zip(axes[0], panels):
        if exp.reference:
            bars(ax, exp, tasks[0], labels, est[tasks])
        else:
            for label in (label for label in labels if label in est[tasks]):
                steps, _, seeds, iqm, lo, hi = est[tasks][label]
                ax.plot(steps, iqm, color=colours[label], label=f"{label} ({len(seeds)} seed{'s' * (len(seeds) != 1)})")
                ax.fill_between(steps, lo, hi, color=colours[label], alpha=0.2, linewidth=0)
            ax.set_xlabel("env steps")
            ax.set_ylabel(exp.metric if len(tasks) == 1 or _is_rate(exp) else "normalised score")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
        elif not exp.reference:  # a budget run a part at a time: say why the panel is empty
            empty(ax)
    if exp.profile:  # the fraction of runs (seeds x tasks) whose final normalised score exceeds tau
        ax = axes[0][len(panels)]
        final = {label: c[1][..., -1] for label, c in est[exp.env_ids].items()}
        if final:
            taus = np.linspace(0.0, 1.0, 41)
            np.random.seed(0)
            profiles, cis = rly.create_performance_profile(final, taus, reps=2000)
            for label in final:
                ax.plot(taus, profiles[label], color=colours[label], label=label)
                ax.fill_between(taus, cis[label][0], cis[label][1], color=colours[label], alpha=0.2, linewidth=0)
            ax.legend(fontsize=8)
        else:
            empty(ax)
        ax.set_title("performance profile, final eval", fontsize=10)
        ax.set_xlabel("normalised score tau")
        ax.set_ylabel("fraction of runs with score > tau")
        ax.grid(alpha=0.3)
    for ax in axes[0][n:]:  # an odd number of panels leaves the grid's last cell empty
        ax.axis("off")
    fig.suptitle(figure_title(exp, budget), fontsize=10)
    fig.tight_layout()
    path = os.path.join(results_dir, f"{name}_{budget}.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"wrote {path}", file=sys.stderr)


def figure_title(exp, budget):
    """A figure's title: the experiment, and the budget's own note (its batch, steps and seeds where they matter)."""
    note = exp.budgets[budget].note
    return f"{exp.title}\n[{budget} budget{': ' + note if note else ''}; IQM, 95% stratified bootstrap CI over seeds]"


def bars(ax, exp, env_id, labels, curves_of):
    """A table of the thesis' as bars, a row per label: its number, our final IQM over seeds (with its 95%
    interval) and our IQM's mean over the run. A label not run yet has the thesis' bar alone."""
    y, got = np.arange(len(labels)), [curves_of.get(label) for label in labels]
    final = np.array([c[3][-1] if c else 0.0 for c in got])
    err = np.array([[c[3][-1] - c[4][-1], c[5][-1] - c[3][-1]] if c else [0.0, 0.0] for c in got]).T
    ax.barh(y - 0.27, [exp.reference.get((env_id, label), 0.0) for label in labels], 0.27, color="0.6", label="thesis")
    ax.barh(y, final, 0.27, xerr=err, color="C0", label="ours: final")
    ax.barh(y + 0.27, [c[3].mean() if c else 0.0 for c in got], 0.27, color="C1", label="ours: mean over the run")
    ax.set_yticks(y, labels, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel(exp.metric)
