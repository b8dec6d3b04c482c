"""One script at two commits, run in turn (A B B A ...) on the same command: where the wall clock goes in each, and
whether their progress.csv rows agree (training and evaluation columns; the time columns aside).

Each script stands alone, so the old one is `git show REV:SCRIPT` in a folder of its own. Runs alternate so that
a machine that slows down or speeds up over the measurement weighs on both alike; the ratios are what to read.

    python benchmarks/speed_ab.py 97a2371                                   # ppgi_her.py, FetchPush defaults, 40k
    python benchmarks/speed_ab.py 97a2371 --steps 100000 --rounds 2 -- --env-id FetchPickAndPlace-v4
"""

import glob
import os
import subprocess
import sys
import tempfile

import numpy as np
from cli import Parser, usage_errors
from runs_csv import read_progress

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PHASES = ("rollout", "critic", "policy", "value")
TIME_COLUMNS = {"wall_time", "charts/SPS"}


def run(script, argv, folder):
    """The script's progress.csv rows, run in `folder` as a user would run it."""
    p = subprocess.run([sys.executable, script, *argv], cwd=folder, capture_output=True, text=True)
    if p.returncode:
        sys.exit(f"{script} failed: {(p.stderr.strip().splitlines() or ['?'])[-1]}")
    (path,) = glob.glob(os.path.join(folder, "runs", "*", "progress.csv"))
    return read_progress(path)


def summary(rows):
    """Minutes in each phase, in evaluations and the rest (the wall clock less the phases), and in all."""
    total = float(rows[-1]["wall_time"])
    out = {k: sum(float(r[f"time/{k}"]) for r in rows) / 60 for k in PHASES}
    out["eval and rest"] = total / 60 - sum(out.values())
    return out | {"wall": total / 60}


def differing(a, b, ignore):
    """Cells (row, column) that differ between two progress.csv row lists, time columns and `ignore` aside."""
    skip = lambda k: k in TIME_COLUMNS or k.startswith("time/") or k in ignore
    cols = [k for k in a[0] if not skip(k)]
    if len(a) != len(b) or set(cols) - set(b[0]):
        return [("shape", len(a), len(b))]
    return [(i, k) for i, (ra, rb) in enumerate(zip(a, b, strict=True)) for k in cols if ra[k] != rb[k]]


def main():
    ap = Parser(description=__doc__.split("\n\n")[0])
    ap.add_argument("rev", help="the other commit (A); B is the working tree")
    ap.add_argument("--script", default="ppgi_her.py")
    ap.add_argument("--steps", type=int, default=40_000, help="--total-timesteps of each run")
    ap.add_argument("--rounds", type=int, default=1, help="A B B A rounds")
    ap.add_argument("--ignore", nargs="*", default=[], help="columns whose meaning changed between A and B")
    own, extra = (
        (sys.argv[1 : sys.argv.index("--")], sys.argv[sys.argv.index("--") + 1 :])
        if "--" in sys.argv
        else (
            sys.argv[1:],
            [],
        )
    )
    with usage_errors("speed_ab.py"):
        a = ap.parse_args(own)  # what follows `--` goes to both runs
    argv = ["--total-timesteps", str(a.steps), *extra]
    with tempfile.TemporaryDirectory() as d:
        old = os.path.join(d, "A", a.script)
        os.makedirs(os.path.dirname(old))
        shown = subprocess.run(["git", "show", f"{a.rev}:{a.script}"], cwd=ROOT, capture_output=True, text=True)
        if shown.returncode:  # a revision or script git does not know
            why = (shown.stderr.strip() or "?").splitlines()[0]
            print(f"speed_ab.py: error: git show {a.rev}:{a.script}: {why}", file=sys.stderr)
            sys.exit(2)
        with open(old, "w") as f:
            f.write(shown.stdout)
        scripts = {"A": old, "B": os.path.join(ROOT, a.script)}
        results = {"A": [], "B": []}
        for i, which in enumerate("ABBA" * a.rounds):
            folder = os.path.join(d, f"run{i}")
            os.makedirs(folder)
            results[which].append(run(scripts[which], argv, folder))
            print(
                f"run {i + 1}/{4 * a.rounds} ({which}): {float(results[which][-1][-1]['wall_time']) / 60:.2f} min",
                file=sys.stderr,
                flush=True,
            )
    mean = {w: {k: np.mean([summary(r)[k] for r in rs]) for k in summary(rs[0])} for w, rs in results.items()}
    print(
        f"`{a.script} {' '.join(argv)}`, A = {a.rev}, B = the working tree; {os.cpu_count()} cores, "
        f"{2 * a.rounds} runs each, minutes (mean):\n"
    )
    print("| | " + " | ".join(mean["A"]) + " |\n|---|" + "---|" * len(mean["A"]))
    for w in "AB":
        print(f"| {w} | " + " | ".join(f"{v:.2f}" for v in mean[w].values()) + " |")
    print("| B / A | " + " | ".join(f"{mean['B'][k] / mean['A'][k]:.3f}" for k in mean["A"]) + " |")
    diff = differing(results["A"][0], results["B"][0], set(a.ignore))
    same_b = all(not differing(results["B"][0], r, set()) for r in results["B"][1:])
    print(
        f"\nprogress.csv, A against B: {'the same' if not diff else f'{len(diff)} cells differ, first {diff[:3]}'}"
        f" (time columns{' and ' + ', '.join(a.ignore) if a.ignore else ''} aside); B's runs alike: {same_b}"
    )


if __name__ == "__main__":
    main()
