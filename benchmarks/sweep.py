"""Sweeps that reproduce the thesis' experiments (Sec. 6), with resumable runs, a results CSV and a plot.

An experiment is data (EXPERIMENTS, in experiments.py beside this file): named runs (a script and its flags), the
panels of the thesis figure they go into, and its budgets: `small` (fits this 2-core machine), `full` (the thesis'
epochs and seeds, for a cluster) and, for the FetchPush questions, `fast` (ppgi_her.py's own defaults). Each run is
the plain script with flags, run as a subprocess in its own folder; the runs go through submitit (its local executor
here, Slurm on a cluster). This file holds the runs (resuming, submitit, Slurm), collecting them into the CSV and
the command line; sweep_stats.py the statistics, the summary and the plot; runs_csv.py the reader of progress.csv.

    python benchmarks/sweep.py fig8 --budget small                  # Fig. 8a/8b, FetchReach-v4
    python benchmarks/sweep.py fig5 fig6 --budget small             # Fig. 5, Fig. 6, HalfCheetah-v5 and Ant-v5
    python benchmarks/sweep.py cv_order --budget small              # ppgi_cv.py's two --cv-order, HalfCheetah-v5
    python benchmarks/sweep.py fig7 --budget small                  # Fig. 7, five more MuJoCo tasks
    python benchmarks/sweep.py fig12 --budget small                 # Fig. 12a/12b (and 11's batch 1024)
    python benchmarks/sweep.py fig9 fig11 fig13 fig15 tables        # Fig. 9, 11, 13, 15 and Tables 1-2
    python benchmarks/sweep.py fig12 fig13 --budget fast            # the same questions at ppgi_her.py's defaults
    python benchmarks/sweep.py fig10 --budget small                 # models for Fig. 10 (then gripper_paths.py)
    python benchmarks/sweep.py fig5 --budget full --labels nu=0.4 nu=0.6 --seeds 1 2   # a part of one
    python benchmarks/sweep.py fig8 --budget full --cluster slurm --partition gpu --timeout-min 2880
    python benchmarks/sweep.py fig8 --budget small --collect-only   # re-collect the CSV and re-plot
    python benchmarks/sweep.py --list                               # every experiment, its runs and budgets
    python benchmarks/sweep.py fig5 --budget full --list            # one experiment's commands at a budget

Layout under --results-dir (default benchmarks/results/):
    runs/<budget>/<script>__<env>__<hash>__s<seed>/   one run: command.txt, log.txt and the script's runs/...
                                                    (shared by all experiments: the same command and seed
                                                    is one run, e.g. nu = 0.2 of Fig. 5a is Fig. 6's "no CV")
    submitit/<budget>/                              submitit's job files
    <experiment>_<budget>.csv                       one row per run and eval point
    <experiment>_<budget>_summary.csv               per task and curve: final, best, first step over a threshold
                                                    (and, for Tables 1-2, the number the thesis prints)
    <experiment>_<budget>.png                       IQM across seeds with a 95% stratified bootstrap band
                                                    (rliable), one panel per thesis figure; with several
                                                    tasks, one over all (returns normalised), and a performance
                                                    profile where the experiment asks for it; a table
                                                    of the thesis' as bars, its numbers beside ours

Resuming: a run whose progress.csv ends at its budget (and has model.eqx if it was asked to save one) is
kept and skipped; a run stopped before its budget with a checkpoint (killed, or a machine gone; the scripts
write one every few minutes) goes on from it with the script's --resume, bit for bit; any other run folder
(failed before its first checkpoint, another seed) is deleted and the run is rerun, unless its script is still
alive on this machine (a killed sweep whose local job lives on: left alone).
A failed run is reported with the last line of its log.txt and the sweep exits 1.

Collecting: the CSV is the record of the runs. A run whose folder is not here (run folders are not committed,
so a fresh clone has none) keeps the rows the CSV already holds, and a sweep of a few seeds or labels collects
them beside all the rest.
"""

import argparse
import contextlib
import csv
import functools
import glob
import hashlib
import importlib
import io
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass

from cli import Parser, UsageError
from experiments import EXPERIMENTS
from runs_csv import read_progress
from sweep_stats import estimates, plot, summarise, write_csv

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "benchmarks", "results")


# ---------------------------------------------------------------- runs
@dataclass
class Run:
    experiment: str
    label: str
    env_id: str
    script: str
    flags: dict
    seed: int
    folder: str

    def argv(self):
        out = [os.path.join(ROOT, self.script)]
        for k, v in self.flags.items():
            out += [k] if v is None else [k, str(v)]
        return out + ["--seed", str(self.seed)]


def make_runs(name, budget, results_dir, seeds=None, env_ids=None, labels=None):
    """The experiment's runs at this budget; seeds, env_ids and labels, where given, keep only those."""
    exp = EXPERIMENTS[name]
    b = exp.budgets[budget]
    runs = []
    for env_id in exp.env_ids:
        if env_ids and env_id not in env_ids:
            continue
        for label, (script, flags) in exp.runs.items():
            if labels and label not in labels:
                continue
            merged = {"--env-id": env_id, **b.flags, **flags, **exp.per_run.get(label, {}).get(budget, {})}
            key = json.dumps([script, sorted((k, str(v)) for k, v in merged.items())])
            h = hashlib.sha1(key.encode()).hexdigest()[:10]
            for seed in seeds or b.seeds:
                folder = os.path.join(results_dir, "runs", budget, f"{script[:-3]}__{env_id}__{h}__s{seed}")
                runs.append(Run(name, label, env_id, script, merged, seed, folder))
    return runs


def progress_of(folder):
    """(config, progress rows) of the script's run inside `folder`, or None when there is not exactly one."""
    found = glob.glob(os.path.join(folder, "runs", "*", "progress.csv"))
    if len(found) != 1:
        return None
    run_dir = os.path.dirname(found[0])
    try:
        with open(os.path.join(run_dir, "config.json")) as f:
            cfg = json.load(f)
        rows = read_progress(found[0])
    except (OSError, ValueError):
        return None
    return cfg, rows, run_dir


@functools.cache
def episode_steps(env_id):
    """The fixed episode length T of a ppgi_her.py task (50 for Fetch), from its gymnasium spec."""
    import gymnasium as gym  # noqa: PLC0415 - only a ppgi_her.py run's config needs it

    with contextlib.redirect_stderr(io.StringIO()):  # its import prints a notice about the Adroit envs
        import gymnasium_robotics  # noqa: PLC0415
    gym.register_envs(gymnasium_robotics)
    return gym.spec(env_id).max_episode_steps


def run_state(run):
    """(config, run dir, last logged step, the step its budget ends at: whole cycles or epochs) of the run in its
    folder, or None when there is none or its progress.csv cannot be read."""
    got = progress_of(run.folder)
    if got is None:
        return None
    cfg, rows, run_dir = got
    her = "episodes_per_cycle" in cfg  # a ppgi_her.py run: whole cycles of fixed-length episodes
    unit = cfg["episodes_per_cycle"] * episode_steps(cfg["env_id"]) if her else cfg["steps_per_epoch"]
    try:
        last = int(rows[-1]["global_step"]) if rows else -1
    except (KeyError, ValueError):
        return None
    return cfg, run_dir, last, int(run.flags["--total-timesteps"]) // unit * unit


def is_complete(run):
    """The run's progress.csv ends at its budget, and model.eqx is there if asked for."""
    got = run_state(run)
    if got is None:
        return False
    cfg, run_dir, last, end = got
    if cfg.get("total_timesteps") != int(run.flags["--total-timesteps"]) or cfg.get("seed") != run.seed or last != end:
        return False
    return "--save-model" not in run.flags or os.path.isfile(os.path.join(run_dir, "model.eqx"))


def resume_argv(run):
    """`script --resume RUN_DIR --total-timesteps N` for a run of this command stopped before its budget with a
    checkpoint to go on from (the scripts resume bit for bit; N extends one begun with a smaller budget), or None
    when its folder must be run again from the start."""
    got = run_state(run)
    if got is None:
        return None
    cfg, run_dir, last, end = got
    total = int(run.flags["--total-timesteps"])
    own = cfg.get("seed") == run.seed and cfg.get("script") == run.script and cfg.get("total_timesteps", 0) <= total
    if not own or last >= end or not os.path.isfile(os.path.join(run_dir, "checkpoint.ckpt")):
        return None
    return [os.path.join(ROOT, run.script), "--resume", run_dir, "--total-timesteps", str(total)]


def run_job(argv, folder):
    """One run (what a submitit job executes): the plain script, in its own folder, output to log.txt (a resumed
    run's appended to it)."""
    os.makedirs(folder, exist_ok=True)
    resumed = "--resume" in argv
    with open(os.path.join(folder, "command.txt"), "a" if resumed else "w") as f:
        f.write(" ".join(["python", os.path.relpath(argv[0], ROOT), *argv[1:]]) + "\n")
    t0 = time.time()
    with open(os.path.join(folder, "log.txt"), "a" if resumed else "w") as log:
        proc = subprocess.Popen([sys.executable, *argv], cwd=folder, stdout=log, stderr=subprocess.STDOUT)
        with open(os.path.join(folder, "pid"), "w") as f:  # a later sweep leaves a live run alone
            f.write(f"{os.uname().nodename} {proc.pid}\n")
        rc = proc.wait()
    if rc != 0:
        raise RuntimeError(f"{' '.join(argv)} exited with {rc}; see {folder}/log.txt")
    return time.time() - t0


def slurm_argv(run, cpus):
    """On a cluster node os.cpu_count() is the whole node's: give the scripts --num-envs for the CPUs the job
    has (the largest divisor of the per-round episodes or steps that fits), unless the run sets it. The episodes or
    steps per round are what the script itself makes of the run's flags (its defaults, --thesis-settings or not)."""
    import tyro  # noqa: PLC0415 - only a Slurm sweep needs the scripts' own parser

    argv = run.argv()
    if "--num-envs" in run.flags:
        return argv
    if ROOT not in sys.path:
        sys.path.insert(0, ROOT)
    module = importlib.import_module(run.script[:-3])
    args = tyro.cli(module.Args, args=argv[1:], default=module.cli_defaults(argv[1:]))
    per_round = args.episodes_per_cycle if run.script == "ppgi_her.py" else args.steps_per_epoch
    return argv + ["--num-envs", str(max(d for d in range(1, cpus + 1) if per_round % d == 0))]


def still_running(folder):
    """The run's script is alive on this machine (a sweep was killed but its local job was not)."""
    try:
        with open(os.path.join(folder, "pid")) as f:
            node, pid = f.read().split()
        if node != os.uname().nodename:
            return False
        return os.path.realpath(os.readlink(f"/proc/{int(pid)}/cwd")) == os.path.realpath(folder)
    except (OSError, ValueError):
        return False


def make_executor(args, budget):
    import submitit  # noqa: PLC0415 - --list and --collect-only need no job engine

    folder = os.path.join(args.results_dir, "submitit", budget)
    if args.cluster == "slurm":
        try:
            ex = submitit.AutoExecutor(folder=folder, cluster="slurm")
        except RuntimeError as e:  # no srun / sbatch on this machine
            raise UsageError(f"--cluster slurm: {e}") from None
        params = dict(
            timeout_min=args.timeout_min,
            cpus_per_task=args.cpus_per_task,
            name="ppgi_sweep",
            slurm_array_parallelism=args.array_parallelism,
        )
        if args.partition:
            params["slurm_partition"] = args.partition
        if args.mem_gb:
            params["mem_gb"] = args.mem_gb
        ex.update_parameters(**params)
    else:
        ex = submitit.LocalExecutor(folder=folder)
        ex.update_parameters(timeout_min=args.timeout_min)
    return ex


def execute(runs, args, budget):
    """Run what is not complete: locally at most --parallel jobs at a time, on Slurm as one job array."""
    todo, resume = [], {}
    for r in runs:
        if is_complete(r):
            print(f"skip (done): {r.experiment} {r.label!r} seed {r.seed}", file=sys.stderr)
            continue
        if still_running(r.folder):
            print(f"still running, left alone: {r.folder}", file=sys.stderr)
            continue
        if any(t.folder == r.folder for t in todo):  # the same run twice in one sweep: once
            continue
        argv = resume_argv(r)
        if argv:
            print(f"resume (incomplete, from its checkpoint): {r.folder}", file=sys.stderr)
            resume[r.folder] = argv
        elif os.path.exists(r.folder):
            print(f"rerun (incomplete, no checkpoint to go on from): {r.folder}", file=sys.stderr)
            shutil.rmtree(r.folder)
        todo.append(r)
    if not todo:
        return 0
    ex = make_executor(args, budget)
    failed = 0
    if args.cluster == "slurm":  # one job array; Slurm itself keeps at most --array-parallelism running
        argvs = [resume.get(r.folder) or slurm_argv(r, args.cpus_per_task) for r in todo]  # resumed: its own envs
        jobs = ex.map_array(run_job, argvs, [r.folder for r in todo])
        print(f"submitted {len(jobs)} runs as Slurm array {jobs[0].job_id.split('_')[0]}", file=sys.stderr)
        if args.no_wait:
            print("not waiting (--no-wait): collect later with --collect-only", file=sys.stderr)
            return 0
        for job, r in zip(jobs, todo):
            while not job.done():
                time.sleep(30)
            failed += report(job, r, r.folder in resume)
        return failed
    queue, running = list(todo), []  # local: a window of --parallel jobs, the next submitted as one ends
    while queue or running:
        while queue and len(running) < args.parallel:
            r = queue.pop(0)
            print(f"start: {r.experiment} {r.label!r} seed {r.seed} -> {r.folder}", file=sys.stderr)
            running.append((ex.submit(run_job, resume.get(r.folder) or r.argv(), r.folder), r))
        time.sleep(2)
        for job, r in [jr for jr in running if jr[0].done()]:
            running.remove((job, r))
            failed += report(job, r, r.folder in resume)
    return failed


def report(job, r, resumed=False):
    try:
        secs = job.result()
        print(f"done: {r.experiment} {r.label!r} seed {r.seed} in {secs:.0f} s", file=sys.stderr)
        return 0
    except Exception:  # the run's own last words are in its log
        try:
            with open(os.path.join(r.folder, "log.txt")) as f:
                last = [ln.strip() for ln in f if ln.strip()][-1]
        except (OSError, IndexError):
            last = "no log (see the submitit folder)"
        again = f" (it was resumed; delete {r.folder} to run it from the start)" if resumed else ""
        print(f"FAILED: {r.experiment} {r.label!r} seed {r.seed}: {last}{again}", file=sys.stderr)
        return 1


# ---------------------------------------------------------------- collect (summarise and plot: sweep_stats.py)
def collect(name, budget, results_dir, seeds=None):
    """Every complete run of the experiment (--env-ids, --labels and --seeds choose what runs, not what is
    collected, so a budget run a part at a time still gives one CSV and plot of all it has). A run whose folder
    is not here (a fresh clone: run folders are not committed) keeps its rows from the CSV already written."""
    exp = EXPERIMENTS[name]
    path = os.path.join(results_dir, f"{name}_{budget}.csv")
    earlier = {}
    if os.path.isfile(path):
        with open(path, newline="") as f:
            for row in csv.DictReader(f):
                row.update({k: int(row[k]) for k in ("seed", "global_step", "epoch")})
                row.update({k: float(row[k]) for k in ("value", "wall_time")})
                earlier.setdefault((row["label"], row["script"], row["env_id"], row["seed"]), []).append(row)
    # the budget's seeds, those asked for, and those the CSV holds (collected before with --seeds): none dropped
    asked = set(exp.budgets[budget].seeds) | set(seeds or ())
    all_seeds = sorted(asked | {key[3] for key in earlier})
    rows, missing, kept, runs = [], 0, 0, make_runs(name, budget, results_dir, all_seeds)
    for r in runs:
        key, got = (r.label, r.script, r.env_id, r.seed), progress_of(r.folder) if is_complete(r) else None
        if got is None and not os.path.isdir(r.folder) and key in earlier:
            rows += earlier[key]
            kept += 1
            continue
        if got is None:
            missing += r.seed in asked  # a seed only the CSV holds may have had only some of the runs
            continue
        for p in got[1]:
            if p.get(exp.metric, "") != "":
                rows.append(
                    dict(
                        experiment=name,
                        budget=budget,
                        label=r.label,
                        script=r.script,
                        env_id=r.env_id,
                        seed=r.seed,
                        global_step=int(p["global_step"]),
                        epoch=int(p["epoch"]),
                        metric=exp.metric,
                        value=float(p[exp.metric]),
                        wall_time=float(p["wall_time"]),
                    )
                )
    if kept:
        print(f"{name} {budget}: {kept} of {len(runs)} runs kept from {path} (run folders not here)", file=sys.stderr)
    if missing:
        print(f"{name} {budget}: {missing} of {len(runs)} runs not run or not complete, left out", file=sys.stderr)
    if not rows:
        return None
    os.makedirs(results_dir, exist_ok=True)
    write_csv(path, rows)
    print(f"wrote {path} ({len(rows)} rows)", file=sys.stderr)
    return rows


# ---------------------------------------------------------------- command line
def parse(argv):
    p = Parser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("experiments", nargs="*", help=f"one or more of: {', '.join(EXPERIMENTS)}")
    p.add_argument(
        "--budget", default="small", help="small (this machine), full (the thesis'; a cluster) or fast (fig12, fig13)"
    )
    p.add_argument("--seeds", type=int, nargs="+", help="only these seeds (default: the budget's)")
    p.add_argument("--env-ids", nargs="+", help="only these tasks of the experiments (default: all)")
    p.add_argument("--labels", nargs="+", help="only the runs with these labels, as --list prints them (default: all)")
    p.add_argument("--results-dir", default=RESULTS, help="where runs, CSVs and plots go (default: %(default)s)")
    p.add_argument("--collect-only", action="store_true", help="run nothing: collect the CSV and plot again")
    p.add_argument(
        "--list", action="store_true", help="print the experiments (default: all), their budgets and runs at --budget"
    )
    p.add_argument(
        "--parallel",
        type=int,
        default=1,
        help="local runs at a time (default 1: each run already steps 2 env processes)",
    )
    p.add_argument("--cluster", default="local", help="local (submitit's LocalExecutor) or slurm")
    p.add_argument("--partition", help="Slurm partition")
    p.add_argument("--timeout-min", type=int, default=24 * 60, help="per-run time limit in minutes")
    p.add_argument("--cpus-per-task", type=int, default=8, help="Slurm CPUs per run (env processes follow them)")
    p.add_argument("--mem-gb", type=int, help="Slurm memory per run")
    p.add_argument("--array-parallelism", type=int, default=64, help="Slurm array jobs at a time")
    p.add_argument("--no-wait", action="store_true", help="Slurm: submit and exit (collect later)")
    args = p.parse_args(argv)
    if not args.list and not args.experiments:
        raise UsageError("name at least one experiment (--list shows them)")
    for name in args.experiments:
        if name not in EXPERIMENTS:
            raise UsageError(f"unknown experiment {name!r}; one of {', '.join(EXPERIMENTS)}")
    if not any(args.budget in e.budgets for e in EXPERIMENTS.values()):
        known = sorted({b for e in EXPERIMENTS.values() for b in e.budgets})
        raise UsageError(f"no experiment has --budget {args.budget!r}; one of {', '.join(known)}")
    for name in args.experiments:
        if args.budget not in EXPERIMENTS[name].budgets:
            raise UsageError(f"{name} has no --budget {args.budget!r}; it has {', '.join(EXPERIMENTS[name].budgets)}")
    if args.cluster not in ("local", "slurm"):
        raise UsageError(f"--cluster must be local or slurm, got {args.cluster!r}")
    for k in ("parallel", "timeout_min", "cpus_per_task", "array_parallelism", "mem_gb"):
        v = getattr(args, k)
        if v is not None and v <= 0:
            raise UsageError(f"--{k.replace('_', '-')} must be positive, got {v}")
    if args.seeds and any(s < 0 for s in args.seeds):
        raise UsageError("--seeds must be non-negative")
    for flag, given, known in (
        ("--env-ids", args.env_ids, {e for n in args.experiments for e in EXPERIMENTS[n].env_ids}),
        ("--labels", args.labels, {label for n in args.experiments for label in EXPERIMENTS[n].runs}),
    ):
        for v in given or ():
            if v not in known:
                raise UsageError(
                    f"{flag}: {v!r} is in none of {', '.join(args.experiments)}; one of {', '.join(sorted(known))}"
                )
    for name in args.experiments if args.env_ids or args.labels else ():
        if not make_runs(name, args.budget, args.results_dir, args.seeds, args.env_ids, args.labels):
            raise UsageError(f"{name} has no run at --budget {args.budget} with these --env-ids and --labels")
    args.results_dir = os.path.abspath(args.results_dir)
    return args


def list_experiments(names, budget, env_ids=None, labels=None):
    """Each experiment's budgets, then its runs' commands at `budget` (one line a command, without --seed)."""
    for name in names:
        exp = EXPERIMENTS[name]
        print(f"{name}: {exp.title}  [{exp.metric}]")
        for b_name, b in exp.budgets.items():
            print(f"  {b_name}: seeds {list(b.seeds)}; {b.note}")
        if budget not in exp.budgets:
            print(f"    (no {budget} budget)")
            continue
        for r in make_runs(name, budget, RESULTS, exp.budgets[budget].seeds[:1], env_ids, labels):
            argv = [os.path.relpath(a, ROOT) if i == 0 else a for i, a in enumerate(r.argv()[:-2])]
            print(f"    {r.label}: python {' '.join(argv)}")


def main(argv=None):
    try:
        args = parse(sys.argv[1:] if argv is None else argv)
    except UsageError as e:
        print(f"sweep.py: error: {e}", file=sys.stderr)
        sys.exit(2)
    if args.list:
        try:
            list_experiments(args.experiments or list(EXPERIMENTS), args.budget, args.env_ids, args.labels)
            sys.stdout.flush()
        except BrokenPipeError:  # `--list | head`: the reader has what it wanted
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit's flush
        return 0
    failed = 0
    for name in args.experiments:
        t0 = time.time()
        if not args.collect_only:
            try:
                runs = make_runs(name, args.budget, args.results_dir, args.seeds, args.env_ids, args.labels)
                failed += execute(runs, args, args.budget)
            except UsageError as e:
                print(f"sweep.py: error: {e}", file=sys.stderr)
                sys.exit(2)
            print(f"{name} {args.budget}: runs took {time.time() - t0:.0f} s", file=sys.stderr)
        rows = collect(name, args.budget, args.results_dir, args.seeds)
        if rows:
            est = estimates(EXPERIMENTS[name], rows)
            summarise(name, args.budget, est, args.results_dir)
            plot(name, args.budget, est, args.results_dir)
    if failed:
        print(f"sweep.py: {failed} runs failed", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
