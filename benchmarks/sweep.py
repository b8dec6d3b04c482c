"""Sweeps that reproduce the thesis' experiments (Sec. 6), with resumable runs, a results CSV and a plot.

An experiment is data (EXPERIMENTS below): named runs (a script and its flags), the panels of the thesis
figure they go into, and its budgets: `small` (fits this 2-core machine), `full` (the thesis' epochs and
seeds, for a cluster) and, for the FetchPush questions, `fast` (ppgi_her.py's own defaults). Each run is the
plain script with flags, run as a subprocess in its own folder; the runs go through submitit (its local executor
here, Slurm on a cluster).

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
from dataclasses import dataclass, field

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "benchmarks", "results")


class UsageError(Exception):
    """Bad input: one line on stderr, exit code 2."""


# ---------------------------------------------------------------- experiments as data
@dataclass
class Budget:
    seeds: tuple
    flags: dict  # flags shared by every run of the experiment at this budget (--total-timesteps among them)
    note: str = ""  # how it deviates from the thesis, printed by --list


@dataclass
class Experiment:
    title: str
    env_ids: tuple  # the tasks: every run is run on each (its --env-id)
    metric: str  # the progress.csv column plotted (an eval column)
    runs: dict  # label -> (script, {flag: value}); value None is a bare switch
    panels: dict  # panel title -> (env id, labels drawn in it)
    budgets: dict  # "small" / "full" -> Budget
    threshold: float = None  # summary: first step where a seed's metric reaches it
    per_run: dict = field(default_factory=dict)  # label -> {budget: {flag: value}} overrides (e.g. a run's length)
    only: dict = field(default_factory=dict)  # label -> the budgets it runs at (default: all)
    profile: bool = False  # plot a performance profile of the final scores too (Agarwal et al., 2021)
    reference: dict = field(default_factory=dict)  # (env id, label) -> the thesis' number: a table, drawn as bars


# FetchReach: the thesis' cycle is 50 episodes and 10 cycles per epoch (25k steps per epoch, ~40 epochs to
# converge). `small` uses 10 episodes per cycle and 4 cycles per epoch: five times more critic/policy
# updates per env step (40 of each per 500 steps), which is what lets nu = 0.4 converge within 70k steps
# (README, Measured figures). Evaluation every epoch = every 2000 steps.
_THESIS = {"--thesis-settings": None}  # ppgi_her.py's defaults are not the thesis': its figures run with this flag
_FETCH_SMALL = {**_THESIS, "--episodes-per-cycle": 10, "--cycles-per-epoch": 4}

# Fig. 10 draws policies at points of one run: keep a model snapshot (RUN_DIR/models/model_<step>.eqx) every
# 5 epochs, and the final model.
_SNAPSHOTS = {"--save-model": None, "--keep-checkpoints": None, "--checkpoint-every": 5}

# Sec. 6.2.1's nu sweep
_NUS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)


def _nu_label(nu):
    return f"nu={nu:g}" + (" (PPO)" if nu == 0 else "")


# The locomotion budgets: `small` 20 epochs of 4000 steps, `full` the thesis' 250 epochs (Fig. 5's x-axis)
_LOCO = {
    "small": Budget(
        (1, 2, 3),
        {"--total-timesteps": 80_000, "--eval-every": 2, "--n-eval-episodes": 5},
        "80k steps = 20 epochs of 4000, eval (5 episodes) every 2 epochs, 3 seeds",
    ),
    "full": Budget(
        (1, 2, 3, 4, 5),
        {"--total-timesteps": 1_000_000, "--eval-every": 5},  # every epoch would add half again to a run's time
        "250 epochs of 4 episodes x 1000 steps (the script's default length), eval (10 episodes) every 5, 5 seeds",
    ),
}

# The complex Fetch tasks at the thesis' settings: `small` as fig12 small, `full` 100 epochs (Fig. 9, Tables 1-2)
_PUSH_SMALL = {"--total-timesteps": 40_000, **_FETCH_SMALL}
_EPOCHS_100 = {**_THESIS, "--total-timesteps": 4_000_000}
_COMPLEX = ("FetchPickAndPlace-v4", "FetchPush-v4")

# `fast`: ppgi_her.py's own defaults (2-episode cycles, one Adam per term of Eq. 36, ...; README), 600k steps
_FAST = Budget((1, 2, 3), {"--total-timesteps": 600_000}, "ppgi_her.py's measured defaults (batch 1024), 600k steps")


# Tables 1-2's axes: critic lr, off-policy batch per worker, policy std or strong exploration (SE)
_TABLE_LRS, _TABLE_BATCHES, _TABLE_STDS = (1e-2, 1e-3, 1e-4), (256, 512, 1024), (0.4, 0.6, 0.8, "SE")


def _tables_runs():
    """Tables 1-2 (App. A.5), nu = 1, 100 epochs: critic lr x batch per worker x sampling (std 0.4 / 0.6 / 0.8, or
    SE), 36 runs per task."""
    runs = {}
    for lr in _TABLE_LRS:
        for batch in _TABLE_BATCHES:
            for std in _TABLE_STDS:
                flags = {"--nu": 1.0, "--critic-lr": lr, "--batch-size": 4 * batch}
                flags |= {"--strong-exploration": None} if std == "SE" else {"--policy-std": std}
                runs[_table_label(lr, batch, std)] = ("ppgi_her.py", flags)
    return runs


def _table_label(lr, batch, std):
    return f"lr={lr:g}, batch={batch}, " + ("SE" if std == "SE" else f"std={std}")


def _tables_reference():
    """The success rates Tables 1-2 print, (env id, label) -> value. The extracted tables lose their marks' columns
    and keep 36 values in 9 blocks of 4; read as blocks of batch 256 / 512 / 1024 per worker, each with critic lr
    0.01 / 0.001 / 0.0001, rows std 0.4 / 0.6 / 0.8 / SE. That order is Sec. 6.3.2's text: FetchPush's best, 0.23, at
    batch 1024, lr 0.001, std 0.4, and SE "some learning" beside it (0.21); lr outermost would put 0.23 at batch 512,
    lr 0.0001. Which statistic (final or mean over the 100 epochs) the tables give is not said."""
    printed = {  # as they read down the page
        "FetchPickAndPlace-v4": """0.04 0.046 0.06 0.039  0.02 0.04 0.06 0.066  0.033 0.046 0.053 0.033
            0.026 0.033 0.033 0.02  0.04 0.11 0.08 0.046  0.026 0.066 0.006 0.026
            0.028 0.056 0.04 0.027  0.056 0.08 0.06 0.052  0.048 0.032 0.02 0.044""",
        "FetchPush-v4": """0.06 0.086 0.093 0.093  0.08 0.053 0.1 0.073  0.066 0.066 0.1 0.053
            0.053 0.053 0.066 0.073  0.046 0.093 0.09 0.066  0.06 0.10 0.093 0.08
            0.024 0.092 0.012 0.064  0.23 0.096 0.092 0.21  0.068 0.076 0.056 0.064""",
    }
    cells = [(lr, b, s) for b in _TABLE_BATCHES for lr in _TABLE_LRS for s in _TABLE_STDS]
    return {(env, _table_label(*c)): float(v) for env, vals in printed.items() for c, v in zip(cells, vals.split())}


_TABLES = _tables_runs()


EXPERIMENTS = {
    "fig8": Experiment(
        title="Fig. 8: hindsight PPGI on FetchReach-v4, nu sweep with and without HER",
        env_ids=("FetchReach-v4",),
        metric="eval/success_rate",
        threshold=0.9,
        runs={
            "nu=0 (PPO)": ("ppgi_her.py", {"--nu": 0.0}),
            "nu=0.2": ("ppgi_her.py", {"--nu": 0.2}),
            "nu=0.4": ("ppgi_her.py", {"--nu": 0.4}),
            "nu=0.6": ("ppgi_her.py", {"--nu": 0.6}),
            "nu=0.8": ("ppgi_her.py", {"--nu": 0.8}),
            "nu=1": ("ppgi_her.py", {"--nu": 1.0}),
            "nu=1, no HER": ("ppgi_her.py", {"--nu": 1.0, "--no-her": None}),
        },
        panels={
            "Fig. 8a: with HER": ("FetchReach-v4", ["nu=0 (PPO)", "nu=0.2", "nu=0.4", "nu=0.6", "nu=0.8", "nu=1"]),
            "Fig. 8b: nu=1 without HER (with HER for reference)": ("FetchReach-v4", ["nu=1", "nu=1, no HER"]),
        },
        budgets={
            "small": Budget(
                (1, 2, 3),
                {"--total-timesteps": 70_000, **_FETCH_SMALL},
                "10 episodes x 4 cycles per epoch (thesis: 50 x 10), 70k steps, 3 seeds",
            ),
            "full": Budget(
                (1, 2, 3, 4, 5),
                {**_THESIS, "--total-timesteps": 1_250_000},
                "thesis: 50 epochs of 10 cycles x 50 episodes, batch 256 on each of 4 workers (1024), 5 seeds",
            ),
        },
    ),
    "fig5": Experiment(
        title="Fig. 5: PPGI on HalfCheetah-v5 and Ant-v5, nu sweep",
        env_ids=("HalfCheetah-v5", "Ant-v5"),
        metric="eval/episodic_return",
        runs={_nu_label(nu): ("ppgi.py", {"--nu": nu}) for nu in _NUS},
        panels={
            "Fig. 5a: HalfCheetah-v5": (
                "HalfCheetah-v5",
                [_nu_label(nu) for nu in _NUS],
            ),
            "Fig. 5b: Ant-v5": ("Ant-v5", [_nu_label(nu) for nu in _NUS]),
        },
        profile=True,
        budgets=_LOCO,
    ),
    "fig6": Experiment(
        title="Fig. 6: PPGI at nu=0.2 on HalfCheetah-v5 and Ant-v5, control variate x eta",
        env_ids=("HalfCheetah-v5", "Ant-v5"),
        metric="eval/episodic_return",
        runs={
            "no CV, random": ("ppgi.py", {"--nu": 0.2}),
            "CV, random": ("ppgi_cv.py", {"--nu": 0.2}),
            "no CV, recent": ("ppgi.py", {"--nu": 0.2, "--eta": "recent"}),
            "CV, recent": ("ppgi_cv.py", {"--nu": 0.2, "--eta": "recent"}),
        },
        panels={
            "Fig. 6a: HalfCheetah-v5": (
                "HalfCheetah-v5",
                ["no CV, random", "CV, random", "no CV, recent", "CV, recent"],
            ),
            "Fig. 6b: Ant-v5": ("Ant-v5", ["no CV, random", "CV, random", "no CV, recent", "CV, recent"]),
        },
        budgets=_LOCO,
    ),
    # Not a thesis figure: the two orders of the control variate's advantage (Eq. 35; ppgi_cv.py --cv-order).
    # The default order's runs are fig6's "CV, random" (the same command).
    "cv_order": Experiment(
        title="ppgi_cv.py on HalfCheetah-v5 at nu=0.2: normalise A_hat then subtract A_w, or subtract then normalise",
        env_ids=("HalfCheetah-v5",),
        metric="eval/episodic_return",
        runs={
            "normalise-then-subtract (default)": ("ppgi_cv.py", {"--nu": 0.2}),
            "subtract-then-normalise": ("ppgi_cv.py", {"--nu": 0.2, "--cv-order": "subtract-then-normalise"}),
        },
        panels={
            "--cv-order on HalfCheetah-v5": (
                "HalfCheetah-v5",
                ["normalise-then-subtract (default)", "subtract-then-normalise"],
            )
        },
        budgets=_LOCO,
    ),
    "fig12": Experiment(
        title="Fig. 12 / 11: hindsight PPGI on FetchPickAndPlace-v4 and FetchPush-v4, nu sweep",
        env_ids=_COMPLEX,
        metric="eval/success_rate",
        threshold=0.5,
        runs={
            "nu=0.2": ("ppgi_her.py", {"--nu": 0.2}),
            "nu=0.4": ("ppgi_her.py", {"--nu": 0.4}),
            "nu=0.6": ("ppgi_her.py", {"--nu": 0.6}),
            "nu=0.8": ("ppgi_her.py", {"--nu": 0.8, **_SNAPSHOTS}),  # its FetchPush seed 1 is fig10's run
            "nu=1": ("ppgi_her.py", {"--nu": 1.0}),  # Fig. 11's batch 1024, for reference
        },
        panels={
            f"Fig. 12{p}: {env}": (env, ["nu=0.2", "nu=0.4", "nu=0.6", "nu=0.8", "nu=1"])
            for p, env in zip("ab", _COMPLEX)
        },
        budgets={
            "small": Budget(
                (1, 2, 3),
                {"--total-timesteps": 40_000, "--batch-size": 4096, **_FETCH_SMALL},
                "10 episodes x 4 cycles per epoch, 40k steps (thesis: 1000 epochs of 40k), 3 seeds",
            ),
            "full": Budget(
                (1, 2, 3),
                {**_THESIS, "--total-timesteps": 40_000_000, "--batch-size": 4096},
                "thesis: 1000 epochs of 16 cycles x 50 episodes, batch 1024 on each of 4 workers, 3 seeds",
            ),
            "fast": _FAST,
        },
    ),
    "fig7": Experiment(
        title="Fig. 7: PPGI on five more MuJoCo tasks, nu = 0, 0.2 and 1",
        env_ids=("Hopper-v5", "Walker2d-v5", "Reacher-v5", "InvertedPendulum-v5", "InvertedDoublePendulum-v5"),
        metric="eval/episodic_return",
        runs={_nu_label(nu): ("ppgi.py", {"--nu": nu}) for nu in (0.0, 0.2, 1.0)},
        panels={
            f"Fig. 7{p}: {env}": (env, ["nu=0 (PPO)", "nu=0.2", "nu=1"])
            for p, env in zip(
                "abcde", ("Hopper-v5", "Walker2d-v5", "Reacher-v5", "InvertedPendulum-v5", "InvertedDoublePendulum-v5")
            )
        },
        profile=True,
        budgets=_LOCO,  # the thesis' caption: epochs of 4 x 1000 steps, 5 seeds; its epochs taken as Fig. 5's 250
    ),
    "fig9": Experiment(
        title="Fig. 9: hindsight PPGI at nu = 1, critic learning rate, batch 256 x 4 workers, 100 epochs",
        env_ids=_COMPLEX,
        metric="eval/success_rate",
        threshold=0.1,
        runs={
            f"lr={lr:g}": ("ppgi_her.py", {"--nu": 1.0, "--critic-lr": lr, "--batch-size": 1024})
            for lr in (1e-2, 1e-3, 1e-4)
        },
        panels={f"Fig. 9{p}: {env}": (env, ["lr=0.01", "lr=0.001", "lr=0.0001"]) for p, env in zip("ab", _COMPLEX)},
        budgets={
            "small": Budget((1, 2, 3), _PUSH_SMALL, "10 episodes x 4 cycles per epoch, 40k steps, 3 seeds"),
            "full": Budget((1, 2, 3, 4, 5), _EPOCHS_100, "thesis: 100 epochs of 16 cycles x 50 episodes, 5 seeds"),
        },
    ),
    "fig11": Experiment(
        title="Fig. 11: hindsight PPGI at nu = 1, std 0.4, critic lr 1e-3, batch per worker 256 / 512 / 1024 (x 4)",
        env_ids=_COMPLEX,
        metric="eval/success_rate",
        threshold=0.5,
        runs={f"batch={b}": ("ppgi_her.py", {"--nu": 1.0, "--batch-size": 4 * b}) for b in (256, 512, 1024)},
        panels={
            f"Fig. 11{p}: {env}": (env, ["batch=256", "batch=512", "batch=1024"]) for p, env in zip("ab", _COMPLEX)
        },
        budgets={
            "small": Budget((1, 2, 3), _PUSH_SMALL, "10 episodes x 4 cycles per epoch, 40k steps, 3 seeds"),
            "full": Budget(
                (1, 2, 3), {**_THESIS, "--total-timesteps": 40_000_000}, "thesis: 1000 epochs of 40k steps, 3 seeds"
            ),
        },
    ),
    # Sec. 6.3.5: nu = 1 for 400 epochs, then -0.2 every 100 epochs, nu = 0 from epoch 800 to 1000. The small
    # and fast budgets keep the shape: hold for 40% of the run, then a step every 10% of it.
    "fig13": Experiment(
        title="Fig. 13: hindsight PPGI with nu annealed from 1 to 0 (Sec. 6.3.5)",
        env_ids=_COMPLEX,
        metric="eval/success_rate",
        threshold=0.5,
        runs={"nu annealed 1 -> 0": ("ppgi_her.py", {"--nu": 1.0, "--nu-end": 0.0, "--nu-step": 0.2})},
        panels={f"Fig. 13{p}: {env}": (env, ["nu annealed 1 -> 0"]) for p, env in zip("ab", _COMPLEX)},
        budgets={
            "small": Budget(
                (1, 2, 3),
                {**_PUSH_SMALL, "--batch-size": 4096, "--nu-hold-epochs": 8, "--nu-step-every": 2},
                "as fig12 small (20 epochs of 2000 steps): nu = 1 for 8 epochs, then -0.2 every 2",
            ),
            "fast": Budget(
                (1, 2, 3),
                {**_FAST.flags, "--nu-hold-epochs": 24, "--nu-step-every": 6},
                "the measured defaults (batch 1024), 60 epochs of 10k steps: nu = 1 for 24 epochs, then -0.2 every 6",
            ),
            "full": Budget(
                (1, 2, 3),
                {
                    **_THESIS,
                    "--total-timesteps": 40_000_000,
                    "--batch-size": 4096,
                    "--nu-hold-epochs": 400,
                    "--nu-step-every": 100,
                },
                "thesis: 1000 epochs of 40k steps, nu = 1 for 400, then -0.2 every 100, 3 seeds",
            ),
        },
    ),
    "fig15": Experiment(
        title="Fig. 15 (App. A.4): hindsight PPGI at nu = 1 on FetchReach-v4, with and without the normaliser",
        env_ids=("FetchReach-v4",),
        metric="eval/success_rate",
        threshold=0.9,
        runs={
            "moving-average normalisation": ("ppgi_her.py", {"--nu": 1.0}),  # fig8's nu=1
            "no normalisation": ("ppgi_her.py", {"--nu": 1.0, "--no-normalise": None}),
        },
        panels={"Fig. 15: FetchReach-v4": ("FetchReach-v4", ["moving-average normalisation", "no normalisation"])},
        budgets={
            "small": Budget((1, 2, 3), {"--total-timesteps": 70_000, **_FETCH_SMALL}, "as fig8 small"),
            "full": Budget(
                (1, 2, 3, 4, 5), {**_THESIS, "--total-timesteps": 1_250_000}, "as fig8 full (50 epochs), 5 seeds"
            ),
        },
    ),
    "tables": Experiment(
        title="Tables 1-2 (App. A.5): hindsight PPGI at nu = 1, critic lr x batch x std / SE, 100 epochs",
        env_ids=_COMPLEX,
        metric="eval/success_rate",
        runs=_TABLES,
        reference=_tables_reference(),
        panels={f"Table {i + 1}: {env}": (env, list(_TABLES)) for i, env in enumerate(_COMPLEX)},
        budgets={
            "small": Budget((1,), _PUSH_SMALL, "10 episodes x 4 cycles per epoch, 40k steps, 1 seed"),
            "full": Budget((1, 2, 3, 4, 5), _EPOCHS_100, "thesis: 100 epochs, 5 seeds (3 where its captions say)"),
        },
    ),
    # A toy sweep for the tests and for checking a set-up in seconds (not a thesis figure).
    "smoke": Experiment(
        title="smoke test: InvertedPendulum-v5, tiny budget",
        env_ids=("InvertedPendulum-v5",),
        metric="eval/episodic_return",
        runs={"nu=0.2": ("ppgi.py", {"--nu": 0.2})},
        panels={"smoke": ("InvertedPendulum-v5", ["nu=0.2"])},
        budgets={
            b: Budget(
                (1,),
                {
                    "--total-timesteps": 400,
                    "--steps-per-epoch": 200,
                    "--critic-iters": 5,
                    "--pi-iters": 2,
                    "--v-iters": 2,
                    "--policy-batch-size": 64,
                    "--n-eval-episodes": 1,
                    "--eval-every": 1,
                    "--num-envs": 1,
                },
                "2 epochs of 200 steps",
            )
            for b in ("small", "full")
        },
    ),
    # Fig. 10: saved FetchPush policies at points of one run, drawn by benchmarks/gripper_paths.py. At the small
    # budget it is fig12's nu=0.8 seed 1 (the same command: one run serves both). At the full budget the
    # thesis' Fig. 10 setting (Sec. 6.3.2: nu = 1 as Fig. 9, std 0.6, batch 256 per worker) for 1600 cycles, with
    # an epoch of 100 cycles so that snapshots fall after 1400, 1500 and 1600 updates (cycles).
    "fig10": Experiment(
        title="Fig. 10: FetchPush-v4 policies at points of training (models for gripper_paths.py)",
        env_ids=("FetchPush-v4",),
        metric="eval/success_rate",
        runs={"FetchPush run": ("ppgi_her.py", {"--nu": 0.8, **_SNAPSHOTS})},
        per_run={
            "FetchPush run": {
                "full": {
                    "--nu": 1.0,
                    "--policy-std": 0.6,
                    "--batch-size": 1024,
                    "--cycles-per-epoch": 100,
                    "--checkpoint-every": 1,
                }
            }
        },
        panels={"Fig. 10 run": ("FetchPush-v4", ["FetchPush run"])},
        budgets={
            "small": Budget(
                (1,),
                {"--total-timesteps": 40_000, "--batch-size": 4096, **_FETCH_SMALL},
                "fig12 small's nu=0.8 seed 1, snapshots every 10k steps (20 updates)",
            ),
            "full": Budget(
                (1,),
                {**_THESIS, "--total-timesteps": 4_000_000},
                "nu=1, std 0.6, batch 256 x 4 workers, 1600 cycles of 2500 steps, snapshots every 100 cycles",
            ),
        },
    ),
}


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
            if budget not in exp.only.get(label, (budget,)) or (labels and label not in labels):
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
        with open(found[0], newline="") as f:
            rows = list(csv.DictReader(f))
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


# ---------------------------------------------------------------- collect, summarise, plot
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
    all_seeds = sorted(set(exp.budgets[budget].seeds) | set(seeds or ()))
    rows, missing, kept, runs = [], 0, 0, make_runs(name, budget, results_dir, all_seeds)
    for r in runs:
        key, got = (r.label, r.script, r.env_id, r.seed), progress_of(r.folder) if is_complete(r) else None
        if got is None and not os.path.isdir(r.folder) and key in earlier:
            rows += earlier[key]
            kept += 1
            continue
        if got is None:
            missing += 1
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
            if exp.threshold is not None:
                firsts = []
                for row in vals[:, 0]:
                    hit = np.nonzero(row >= exp.threshold)[0]
                    firsts.append(str(int(steps[hit[0]])) if len(hit) else "-")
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


# ---------------------------------------------------------------- command line
class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse's usage + message becomes our one line
        raise UsageError(message)


def parse(argv):
    p = _Parser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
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
