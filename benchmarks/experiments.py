"""The thesis' experiments (Sec. 6) as data, for benchmarks/sweep.py: Budget (a budget's seeds, shared flags and
note), Experiment (named runs, each a script and its flags, the panels of the thesis figure they go into, its
budgets and, for a table, the thesis' numbers) and EXPERIMENTS, every experiment by name, with the helpers that
build them (the nu labels, the locomotion and Fetch budgets, Tables 1-2's runs and printed numbers). Nothing here
runs anything; sweep.py turns an experiment into runs (make_runs) and sweep_stats.py summarises and plots them."""

from dataclasses import dataclass, field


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
# (on FetchPickAndPlace since 2026-12-22 with DDPG + HER's critic, gamma and exploration: fig13_fast's committed
# FetchPickAndPlace CSVs ran before, at the thesis' 2 x 100, 0.99 and 0.2 / 0.6; fig12_fast's are FetchPush only)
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
