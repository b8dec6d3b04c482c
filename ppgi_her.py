"""Hindsight PPGI: Proximal Policy Gradient Interpolation with Hindsight Experience Replay, on the Fetch tasks.

Thesis Sec. 5.3: Algorithm 2 (PPGI) whose replay buffer B holds HER-relabelled transitions (Algorithm 1, `future`
strategy). Each cycle the Gaussian policy collects E episodes (D), an off-policy critic Q_w is fitted on hindsight
transitions from B, and the policy follows (`nu = 1` is the "DDPG variant"; `nu = 0` is PPO, which HER reaches
only through the goal normaliser)

    (1 - nu) * PPO-clip(A_hat)  +  nu * mean_j Q_w(s_j, g_j, mu_theta(s_j, g_j))      (Eq. 36)

Sections in Alg. 2's order, train() last, run plumbing below the fence. Usage: python ppgi_her.py --env-id FetchReach-v4
"""

import atexit
import contextlib
import csv
import importlib.util
import io
import json
import math
import multiprocessing
import os
import pickle
import re
import signal
import sys
import time
import warnings
from dataclasses import asdict, dataclass, fields, replace
from typing import Annotated, Literal, NamedTuple

import equinox as eqx
import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import optax
import tyro
from jax import lax
from tensorboardX import SummaryWriter
from tqdm import tqdm

with contextlib.redirect_stderr(io.StringIO()):  # its import prints a notice about the Adroit envs
    import gymnasium_robotics
gym.register_envs(gymnasium_robotics)


def unset(metavar, default):  # --help for a None default: what the run makes of it, not "None"
    return tyro.conf.arg(metavar=metavar, help_behavior_hint=f"(default: {default})")


@dataclass(frozen=True)  # hashable: the jitted kernels take it as a static argument
class Args:
    exp_name: str = "ppgi_her"
    """the name of this experiment (part of the run folder's name)"""
    seed: int = 1
    """seed of the experiment (envs, sampling and network initialisation)"""
    env_id: str = "FetchPush-v4"
    """a gymnasium-robotics goal task: FetchReach, FetchPush, FetchPickAndPlace or FetchSlide (-v1 to -v3 run as -v4)"""
    total_timesteps: Annotated[int | None, unset("INT", "per task")] = None
    """total env steps, rounded down to whole cycles: 600k, Reach 20k, PickAndPlace 1.3M, Slide 2M (thesis: 4M; 2M)"""
    num_envs: Annotated[int | None, unset("INT", "per CPU count")] = None
    """env processes stepped in parallel: the largest divisor of episodes-per-cycle <= the CPU count"""
    save_model: bool = False
    """save policy, critic and normaliser to the run folder (`model.eqx`) at the end"""
    eval_model: Annotated[str | None, unset("PATH", "none")] = None
    """path of a saved `model.eqx`: evaluate it (deterministic mean action) and exit without training"""
    resume: Annotated[str | None, unset("RUN_DIR", "none")] = None
    """folder of an interrupted run: continue it from its checkpoint, with that folder's config.json"""
    checkpoint_every: int = 1
    """epochs between checkpoints (about a minute of FetchPush); each replaces the last; 0: only when stopped"""
    keep_checkpoints: bool = False
    """also keep the policy, critic and normaliser of every checkpoint as models/model_STEP.eqx (Fig. 10)"""
    capture_video: bool = False
    """record the first episode of each evaluation to videos/ in the run folder (headless MuJoCo rendering)"""
    track: bool = False
    """log to Weights & Biases (`pip install wandb`), CleanRL-style: the TensorBoard scalars are synced"""
    wandb_project_name: str = "ppgi"
    """the W&B project"""
    wandb_entity: Annotated[str | None, unset("STR", "yours")] = None
    """the W&B team or user"""

    # Sec. 5.3, 6.3, App. A.3 and its code: also no target clip, action penalty or strong exploration, 10-episode
    # evaluations every 16 (FetchReach 10) cycles. Without it the defaults are those measured on FetchPush (README).
    thesis_settings: bool = False
    """the thesis' settings as defaults (50-episode cycles, --mix sum, trained sigma; batch 4096, 4M; Reach 1024, 2M)"""

    # Algorithm 2 / Sec. 5.3
    nu: Annotated[float | None, unset("FLOAT", "per task")] = None
    """interpolation nu in [0, 1] (0 = PPO); default per env: 0.4 FetchReach (Fig. 8a), 0.8 others (Fig. 12)"""
    nu_end: Annotated[float | None, unset("FLOAT", "none: nu stays")] = None
    """nu annealing (Sec. 6.3.5): if set, hold nu for nu-hold-epochs, then step it toward nu-end"""
    nu_hold_epochs: Annotated[int | None, unset("INT", "per budget")] = None
    """annealing: epochs at the start nu; 40% of the run's (Sec. 6.3.5: 400 of 1000; --thesis-settings: 400)"""
    nu_step: float = 0.2
    """annealing: size of each change of nu"""
    nu_step_every: Annotated[int | None, unset("INT", "per budget")] = None
    """annealing: epochs between two changes of nu; 10% of the run's (--thesis-settings: 100)"""
    eta: Literal["random", "recent"] = "random"
    """how the policy's Q-term states are drawn from B (Alg. 2 line 20): uniformly, or the newest M"""
    her: bool = True
    """relabel the replay buffer with hindsight goals (Alg. 1, future strategy); --no-her for Fig. 8b"""
    her_k: Annotated[int | None, unset("INT", "per task")] = None
    """future goals per transition K (relabelled: 1 - 1/(1+K)): 8; PickAndPlace 16 (with clip 10 it holds 0.9)"""
    gamma: Annotated[float | None, unset("FLOAT", "per task")] = None
    """discount: 0.99 (the thesis); PickAndPlace, Slide 0.98 (DDPG+HER's: the thesis' values learn neither task)"""
    gae_lambda: float = 0.95
    """GAE lambda (thesis A.3; the original HER code used 0.97)"""
    episodes_per_cycle: int = 2
    """episodes E collected per cycle: 40 critic and policy steps per 100 env steps (measured; Sec. 5.3: 50)"""
    cycles_per_epoch: Annotated[int | None, unset("INT", "per task")] = None
    """cycles per epoch (evaluation every epoch); default 10k steps, FetchReach 2k (thesis: 16 cycles, FetchReach 10)"""
    buffer_size: int = 1_000_000
    """replay buffer capacity in transitions (the thesis' 4 workers held 4 x 1e6)"""
    critic_iters: int = 40
    """critic minibatch steps per cycle (Sec. 5.3; Appendix A.3 says 80, the original code used 40)"""
    batch_size: Annotated[int | None, unset("INT", "per task")] = None
    """batch N of each critic step: 1024 (thesis: 4096, FetchReach 1024: its 4 MPI workers x 1024 / 256)"""
    policy_batch_size: Annotated[int | None, unset("INT", "--batch-size")] = None
    """M: Q-term states and goals from B, drawn afresh each policy step (Alg. 2 line 20); the thesis sets M = N"""
    critic_lr: float = 1e-3
    """Adam learning rate of the off-policy critic Q_w"""
    polyak: float = 0.95
    """target network w' <- rho w' + (1 - rho) w, once per cycle (Alg. 2 line 11)"""
    clip_target: bool = True
    """clip the critic target to [-1/(1-gamma), 0], as DDPG+HER clips its returns (not in the thesis)"""
    action_l2: float = 1.0
    """C * mean(mu^2) over the Q-term states, in the Q term's loss: DDPG+HER's action penalty (not in the thesis: 0)"""
    mix: Literal["sum", "update"] = "update"
    # `update` (not in the thesis): the step (1 - nu) Adam(grad PPO) + nu Adam(grad Q), nu each term's share of it
    """Eq. 36's two terms: `sum`, one loss and one Adam (the thesis); `update`, an Adam each, their steps mixed"""
    policy_lr: float = 3e-4
    """Adam learning rate of the policy"""
    pi_iters: int = 40
    """full-batch policy steps per cycle (the original HER code used 40; Appendix A.3 says 80)"""
    clip_coef: float = 0.2
    """PPO clip epsilon"""
    target_kl: float = 0.01
    """early-stop the policy steps once approx. KL > target-kl (the original HER code's rule; only if nu < 1)"""
    kl_stop: Literal["both", "ppo"] = "both"
    # `ppo` (not in the thesis; Alg. 2 line 21 has no KL stop): the Q term takes every one of the pi_iters steps
    """what the KL stop halts: `both` terms of Eq. 36 (the original HER code), or the `ppo` term only (--mix update)"""
    kl_estimate: Literal["sample", "exact"] = "sample"
    # `exact` (not in the thesis; TRPO's KL of two Gaussians): D's 100 actions, drawn from App. A.5's mixture, give an
    # estimate whose noise is of the order of target-kl itself, and which the mixture's uniform part biases
    """the KL stop's KL: `sample`, on D's actions (the original HER code); `exact`, two Gaussians' at D's states"""
    vf_lr: float = 1e-3
    """Adam learning rate of the on-policy critic V_u"""
    v_iters: int = 40
    """full-batch V steps per cycle (the original HER code used 40; Appendix A.3 says 80)"""
    policy_std: float = 0.4
    """initial std of the Gaussian policy (Sec. 6.3.2 found 0.4 best; the original code started at exp(-0.9))"""
    critic_width: Annotated[int | None, unset("INT", "per task")] = None
    """units per hidden layer of Q_w: 100 (the thesis); PickAndPlace, Slide 256 (DDPG+HER's, the reason in --gamma)"""
    critic_depth: Annotated[int | None, unset("INT", "per task")] = None
    """hidden layers of Q_w: 2 (the thesis); FetchPickAndPlace and FetchSlide 3 (DDPG+HER's, the reason in --gamma)"""
    policy_width: int = 64
    """hidden units per layer of the policy's tanh mean network (the thesis 64; DDPG+HER 256, TQC 512)"""
    policy_depth: int = 2
    """hidden layers of the policy's mean network (the thesis 2; DDPG+HER and TQC 3)"""
    learn_std: bool = False
    """train log sigma with the PPO term (the original HER code); off: Sec. 4.2's constant sigma"""
    ppo_correction: Literal["none", "decoupled"] = "none"
    """`decoupled`: PPO's term and sample KL weighted by min(1, pi_theta_k / b), b D's sampler (Hilton et al. 2021)"""
    normalise: bool = True
    """standardise the networks' inputs by running mean and std (App. A.4); --no-normalise is Fig. 15's ablation"""
    norm_clip: float = 5.0
    """clip of the networks' standardised inputs, +-norm-clip (App. A.4 and the HER code's clip_range: 5)"""
    norm_clip_positions: Annotated[float | None, unset("FLOAT", "per task")] = None
    """ours: clip of the standardised positions (gripper, object, gap; goal): --norm-clip; PickAndPlace 10 (45 cm up)"""
    strong_exploration: bool = True
    """Appendix A.5: with probability --random-eps a uniform random action, else a Gaussian sample, std --noise-eps"""
    random_eps: Annotated[float | None, unset("FLOAT", "per task")] = None
    """with --strong-exploration, the uniform share: 0.2 (App. A.5); PickAndPlace, Slide 0.3 (DDPG+HER's, as --gamma)"""
    noise_eps: Annotated[float | None, unset("FLOAT", "per task")] = None
    """with --strong-exploration, Gaussian noise's std about mu: 0.6 (App. A.5); PickAndPlace, Slide 0.2 (as --gamma)"""
    n_eval_episodes: int = 50
    """evaluation episodes with the deterministic mean action, every epoch and at the end (thesis: 10)"""


NOTICES = []  # resolve_env_id's notices (an env id that runs as another), printed once the run starts


class UsageError(Exception): ...  # bad input: one line on stderr and exit code 2, with nothing written


# Range tables (checked first), and the update round of Alg. 2
POSITIVE = """total_timesteps episodes_per_cycle buffer_size critic_iters pi_iters v_iters n_eval_episodes nu_step_every
    cycles_per_epoch batch_size policy_batch_size num_envs critic_lr policy_lr vf_lr policy_std clip_coef target_kl
    nu_step critic_width critic_depth policy_width policy_depth noise_eps norm_clip norm_clip_positions""".split()
NON_NEGATIVE = ["her_k", "checkpoint_every", "action_l2", "nu_hold_epochs"]
FRACTIONS = ["nu", "nu_end", "gamma", "gae_lambda", "polyak", "random_eps"]
ROUND = "cycle"
steps_per_round = lambda args: args.episodes_per_cycle * gym.spec(args.env_id).max_episode_steps
# The defaults above are not the thesis': measured on FetchPush at nu = 0.8 on one 2-core machine (first eval >= 0.9
# at 180k-280k steps), where the thesis' settings below stay at chance through 4M steps (its own Table 2: at most 0.23
# after 100 epochs). --thesis-settings swaps these in; flags given beside it still win.
THESIS_SETTINGS = dict(episodes_per_cycle=50, clip_target=False, action_l2=0.0, mix="sum", strong_exploration=False)
THESIS_SETTINGS |= dict(learn_std=True, n_eval_episodes=10, thesis_settings=True)


def cli_defaults(argv) -> Args:
    """The defaults the command line starts from: the measured ones, or with --thesis-settings the thesis'."""
    return replace(Args(), **THESIS_SETTINGS) if "--thesis-settings" in argv else Args()


# Per task, Q_w's size, gamma, App. A.5's exploration and HER's K: the thesis' on FetchReach and FetchPush, DDPG + HER's
# on PickAndPlace and Slide (at the thesis' PickAndPlace only pushes, best 0.54 in 600k steps; Slide learns nothing).
# PickAndPlace's goals reach 45 cm up, past +-5 stds of the object's mostly table-bound height: at K = 16 and its
# positions' clip at 10, seeds 1-3 pass 0.9 by 810k and hold it to 1.3M. --thesis-settings keeps the thesis' values.
THESIS_TASK = dict(critic_width=100, critic_depth=2, gamma=0.99, random_eps=0.2, noise_eps=0.6, her_k=8)
HARD_TASK = THESIS_TASK | dict(critic_width=256, critic_depth=3, gamma=0.98, random_eps=0.3, noise_eps=0.2)
TASKS = dict(FetchPickAndPlace=HARD_TASK | dict(her_k=16, norm_clip_positions=10.0), FetchSlide=HARD_TASK)
BUDGETS = dict(FetchReach=20_000, FetchPickAndPlace=1_300_000, FetchSlide=2_000_000)  # the others 600k


def resolve_args(args: Args) -> Args:
    """The env id that runs, the per-task defaults (Sec. 6.3) and the checks that need the task."""
    env_id = resolve_env_id(args.env_id)
    reach, E, T = env_id.startswith("FetchReach"), args.episodes_per_cycle, gym.spec(env_id).max_episode_steps
    num_envs = args.num_envs or max(d for d in range(1, min(E, os.cpu_count() or 1) + 1) if E % d == 0)
    if args.thesis_settings:  # batch: 4 MPI workers x 256 / 1024; epochs of 10 / 16 cycles; 100 (Reach 80), Sec. 6.3.3
        batch_size, cycles, total = (1024, 10, 2_000_000) if reach else (4096, 16, 4_000_000)
    else:  # an evaluation every 2k / 10k steps
        batch_size, cycles = 1024, (2000 if reach else 10_000) // (E * T) or 1
        total = BUDGETS.get(env_id.split("-")[0], 600_000)
    total = args.total_timesteps or total
    own = THESIS_TASK if args.thesis_settings else TASKS.get(env_id.split("-")[0], THESIS_TASK)
    task = {k: getattr(args, k) for k in own}  # as given; the task's values where not
    task |= {k: v for k, v in own.items() if task[k] is None}
    for bad, msg in [
        (args.clip_target and task["gamma"] >= 1, "--clip-target needs --gamma below 1"),
        (args.kl_stop == "ppo" and args.mix == "sum", "--kl-stop ppo needs --mix update: an Adam per term"),
        (E % num_envs, f"--episodes-per-cycle ({E}) must be a multiple of --num-envs ({num_envs})"),
        (total < E * T, f"--total-timesteps {total} is below one cycle ({E * T} steps)"),
        (args.buffer_size < E * T, f"--buffer-size {args.buffer_size} must hold one cycle ({E * T} transitions)"),
    ]:
        if bad:
            raise UsageError(msg)
    defaults = dict(batch_size=args.batch_size or batch_size, cycles_per_epoch=args.cycles_per_epoch or cycles, **task)
    defaults |= dict(policy_batch_size=args.policy_batch_size or defaults["batch_size"])
    defaults |= dict(total_timesteps=total, nu=(0.4 if reach else 0.8) if args.nu is None else args.nu)  # Fig. 8a, 12
    epochs = total // (E * T * defaults["cycles_per_epoch"])  # Sec. 6.3.5's schedule: hold 40%, then a step every 10%
    hold, every = (400, 100) if args.thesis_settings else (round(0.4 * epochs), max(1, round(0.1 * epochs)))
    defaults |= dict(nu_hold_epochs=hold if args.nu_hold_epochs is None else args.nu_hold_epochs)
    defaults |= dict(nu_step_every=every if args.nu_step_every is None else args.nu_step_every)
    held, visited = defaults["nu_hold_epochs"], -(-(total // (E * T)) // defaults["cycles_per_epoch"])
    if args.nu_end is not None and held >= visited:  # Sec. 6.3.5's schedule would never begin
        raise UsageError(f"--nu-end never takes effect: nu is held {held} epochs, the run has {visited}")
    return replace(args, env_id=env_id, num_envs=num_envs, **defaults)


# ---------------------------------------------------------------- the env
FETCH_TASKS = ("FetchReach", "FetchPush", "FetchPickAndPlace", "FetchSlide")


def resolve_env_id(env_id: str) -> str:
    """Map Fetch -v1/-v2/-v3 to -v4 (the same task; gymnasium-robotics 1.4 builds only -v4, -v1 needs mujoco-py)."""
    new = env_id[:-1] + "4"
    if re.fullmatch(r"Fetch\w+-v[123]", env_id):
        NOTICES.append(f"notice: {env_id} runs as {new} (the same task; gymnasium-robotics 1.4 has only -v4)")
        env_id = new
    try:
        spec = gym.spec(env_id)
    except gym.error.Error as e:
        raise UsageError(f"unknown env id {env_id!r}: {e}") from None
    if not env_id.startswith(FETCH_TASKS):
        raise UsageError(f"{env_id} is not a Fetch goal task ({', '.join(FETCH_TASKS)}); use ppgi.py for flat ones")
    try:
        gym.make(env_id).close()
    except Exception as e:  # e.g. the bare AssertionError of every Fetch env under mujoco >= 3.12
        raise UsageError(f"cannot build {env_id}: {type(e).__name__} {e} (Fetch needs mujoco < 3.12)") from None
    return spec.id


SIGNALS, VIDEO_SIZE = (signal.SIGINT, signal.SIGTERM), 240  # pixels: CPU rendering costs ~25 ms a frame at 240
EVAL_SEED_OFFSET = 10_000  # evaluation's envs are seeded seed + 10_000, training's seed + i: no episode in common


class Resumable(gym.Wrapper):
    """An env whose RNG state reads and writes as `rng`, a small dict: all a Fetch env's state where every cycle and
    evaluation episode begins (a reset, which wipes the simulation). A pickled MjData would carry its MjModel."""

    @property
    def rng(self):
        return self.env.unwrapped.np_random.bit_generator.state

    @rng.setter
    def rng(self, s):
        self.env.unwrapped.np_random.bit_generator.state = s


def make_env(env_id: str, render=False):
    kw = dict(render_mode="rgb_array", width=VIDEO_SIZE, height=VIDEO_SIZE) if render else {}
    return lambda: Resumable(gym.make(env_id, **kw))  # Resumable: checkpoints hold the env's RNG


def make_vector_env(env_id, num_envs, seed, autoreset_mode, render=False):
    """num_envs envs (over one: a process each), env i seeded seed + i; the env processes ignore SIGINT/SIGTERM."""
    fns = [make_env(env_id, render) for _ in range(num_envs)]
    handlers = [signal.signal(sig, signal.SIG_IGN) for sig in SIGNALS]
    kw = dict(autoreset_mode=autoreset_mode) | ({} if num_envs == 1 else dict(context="fork"))
    envs = (gym.vector.SyncVectorEnv if num_envs == 1 else gym.vector.AsyncVectorEnv)(fns, **kw)
    for sig, h in zip(SIGNALS, handlers, strict=True):
        signal.signal(sig, h)
    atexit.register(envs.close)  # on every way out: multiprocessing's own exit would SIGTERM them, and wait
    return envs, envs.reset(seed=seed)[0]


def env_dims(space):
    return space["observation"].shape[0], space["desired_goal"].shape[0]


# ---------------------------------------------------------------- networks (UVFA inputs, Sec. 2.12.2)
class Actor(eqx.Module):
    """Gaussian policy: a tanh mean network, 64x64 by default (the thesis), and a state-independent log-std."""

    mean: eqx.nn.MLP
    log_std: jax.Array

    def __init__(self, in_dim, act_dim, std, key, width=64, depth=2):
        self.mean = eqx.nn.MLP(in_dim, act_dim, width, depth, activation=jax.nn.tanh, key=key)
        self.log_std = jnp.full(act_dim, math.log(std), jnp.float32)

    def __call__(self, x):
        return jax.vmap(self.mean)(x)

    def log_prob(self, x, a):
        mu, log_std = self(x), self.log_std
        return jnp.sum(-0.5 * ((a - mu) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * math.log(2 * math.pi), -1)


class Critic(eqx.Module):
    """Off-policy critic Q_w(s, g, a): a ReLU MLP, 100x100 by default (the thesis)."""

    net: eqx.nn.MLP

    def __init__(self, in_dim, act_dim, key, width=100, depth=2):
        self.net = eqx.nn.MLP(in_dim + act_dim, "scalar", width, depth, activation=jax.nn.relu, key=key)

    def __call__(self, x, a):
        return jax.vmap(self.net)(jnp.concatenate([x, a], -1))


class Value(eqx.Module):
    """On-policy critic V_u(s, g): 64x64 tanh."""

    net: eqx.nn.MLP

    def __init__(self, in_dim, key):
        self.net = eqx.nn.MLP(in_dim, "scalar", 64, 2, activation=jax.nn.tanh, key=key)

    def __call__(self, x):
        return jax.vmap(self.net)(x)


def build_models(obs_dim, goal_dim, act_dim, policy_std, key, critic_size=(100, 2), policy_size=(64, 2)):
    ka, kc, kv = jax.random.split(key, 3)
    in_dim = obs_dim + goal_dim
    actor = Actor(in_dim, act_dim, policy_std, ka, *policy_size)
    return actor, Critic(in_dim, act_dim, kc, *critic_size), Value(in_dim, kv)


# ---------------------------------------------------------------- normaliser (Appendix A.4)
class RunningStats(NamedTuple):
    """Running count, mean and variance per feature of one input (obs or goal), float64 on the host."""

    count: np.ndarray
    mean: np.ndarray
    var: np.ndarray

    @staticmethod
    def init(dim):
        return RunningStats(np.zeros(()), np.zeros(dim), np.ones(dim))

    def update(self, x):
        """Merge a batch [n, dim] (raw values clipped to +-200) into the running stats (Chan et al.)."""
        x = np.clip(np.asarray(x, np.float64).reshape(-1, self.mean.shape[0]), -200.0, 200.0)
        n, delta = self.count + len(x), x.mean(0) - self.mean
        m2 = self.var * self.count + x.var(0) * len(x) + delta**2 * self.count * len(x) / n
        return RunningStats(n, self.mean + delta * len(x) / n, m2 / n)

    def params(self, clip=5.0):
        """The float32 mean, std (floored at 0.01) and clip that the networks' inputs are standardised with."""
        return tuple(jnp.asarray(x, jnp.float32) for x in (self.mean, np.maximum(np.sqrt(self.var), 0.01), clip))


def norm_of(config, obs_stats, goal_stats):
    """The networks' `norm`: the stats' float32 mean, std and a clip per input: --norm-clip-positions on the positions
    (obs[:9]: the gripper's, the object's, their difference; obs[:3] on FetchReach; the goal), --norm-clip elsewhere."""
    clip = config.get("norm_clip", 5.0)  # a run from before the flags: App. A.4's 5 on every input
    pos = config.get("norm_clip_positions") or clip  # None (the default off PickAndPlace): --norm-clip
    n = 3 if config["env_id"].startswith("FetchReach") else 9  # obs[:n]: the positions
    return obs_stats.params(np.where(np.arange(len(obs_stats.mean)) < n, pos, clip)), goal_stats.params(pos)


def net_input(norm, obs, goal, xp=jnp):
    """[normalised obs, normalised goal], the input of every network; norm = norm_of(...), or (obs_stats.params(clip),
    goal_stats.params(clip)). Raw values clipped to +-200, standardised, clipped to +-clip. xp=np: on the host."""
    f = lambda x, mean, std, clip: ((x.clip(-200.0, 200.0) - mean) / std).clip(-clip, clip)
    return xp.concatenate([f(obs, *norm[0]), f(goal, *norm[1])], -1)


# ---------------------------------------------------------------- rollouts (Alg. 2 line 8) and evaluation
class Episodes(NamedTuple):
    obs: np.ndarray  # [E, T+1, obs_dim]
    ag: np.ndarray  # [E, T+1, goal_dim]: achieved goals
    goal: np.ndarray  # [E, goal_dim]: the desired goal, fixed within a Fetch episode
    action: np.ndarray  # [E, T, act_dim]: the behaviour's a (App. A.5's mixture), stored in B; the env gets clip(a)
    reward: np.ndarray  # [E, T]
    success: np.ndarray  # [E]: info["is_success"] at the final step
    success_any: np.ndarray  # [E]: success at any step (what the original code counted)


def run_episodes(envs, policy, n_episodes, T, frames=None, starts=None) -> Episodes:
    """Fixed-length episodes on all envs at once, all reset together: no transition crosses a reset. `policy(obs,
    goal)` acts for all envs at each vector step; with a `frames` list, env 0's first episode is rendered into it.
    With `starts` (see episode_starts), episode k is the one that starts from starts[k]."""
    n, (obs_dim, goal_dim), space = envs.num_envs, env_dims(envs.single_observation_space), envs.single_action_space
    E = -(-n_episodes // n) * n
    shapes = [(T + 1, obs_dim), (T + 1, goal_dim), (goal_dim,), (T, *space.shape), (T,)]
    out = Episodes(*(np.zeros((E, *shape), np.float32) for shape in shapes), np.zeros(E, bool), np.zeros(E, bool))
    for i in (slice(j, j + n) for j in range(0, E, n)):
        if starts is not None:  # the envs left over in the last batch replay the last start; their episodes are cut
            envs.set_attr("rng", (starts + starts[-1:] * n)[i])
        o, _ = envs.reset()
        out.goal[i] = o["desired_goal"]
        for t in range(T):
            if frames is not None and i.start == 0:
                frames.append(envs.render()[0])
            out.obs[i, t], out.ag[i, t] = o["observation"], o["achieved_goal"]  # float64 -> float32 here
            out.action[i, t] = policy(out.obs[i, t], out.goal[i])
            o, out.reward[i, t], _, _, info = envs.step(np.clip(out.action[i, t], space.low, space.high))
            out.success_any[i] |= info["is_success"] > 0
        out.obs[i, T], out.ag[i, T], out.success[i] = o["observation"], o["achieved_goal"], info["is_success"] > 0
    return Episodes(*(x[:n_episodes] for x in out))


def host_mean(actor):
    """The mean network's forward in numpy, for acting on the host: ~20 us a call against 150-300 us jitted."""
    layers = [(np.asarray(layer.weight), np.asarray(layer.bias)) for layer in actor.mean.layers]

    def mean(x):
        for i, (weight, bias) in enumerate(layers):
            x = x @ weight.T + bias
            x = np.tanh(x) if i < len(layers) - 1 else x  # the Actor's tanh hidden layers, linear output
        return x

    return mean


def make_policy(actor, norm, rng, act_space, explore=None, deterministic=False):
    """Behaviour policy on the host: one mean forward per vector step for all envs, the noise from numpy.
    explore: (random_eps, noise_eps) of App. A.5's strong exploration, or None for a ~ pi_theta."""
    mean, std, norm = host_mean(actor), np.exp(np.asarray(actor.log_std)), jax.tree.map(np.asarray, norm)

    def policy(obs, goal):
        x = net_input(norm, obs, goal, np)
        if deterministic:  # row by row: a batched matmul rounds apart from one row's, and contacts amplify the bit;
            return np.concatenate([mean(row[None]) for row in x])  # so no episode depends on the envs beside it
        mu = mean(x)
        if explore is None:
            return mu + std * rng.standard_normal(mu.shape).astype(np.float32)
        # Appendix A.5, the thesis' reading of HER's exploration; the PPO ratio still uses pi_theta_k, as HER's code did
        random_eps, noise_eps = explore
        a = mu + noise_eps * rng.standard_normal(mu.shape).astype(np.float32)
        uniform = rng.uniform(act_space.low, act_space.high, mu.shape).astype(np.float32)
        return np.where(rng.random((len(mu), 1)) < random_eps, uniform, a)

    return policy


def episode_starts(env, n):
    """The RNG states that n episodes in a row of one env start from. A Fetch reset wipes the simulation
    (mj_resetData) and draws the object and the goal from the env's RNG alone, and a step draws nothing, so envs set
    to these and reset play the same n episodes as `env` would, in parallel: evaluation runs on every env process
    and scores as one env seeded apart."""
    starts = []
    for _ in range(n):
        starts.append(env.rng)  # before the reset: an env set to it makes that same reset
        env.reset()
    return starts


def behaviour_logp(actor, norm, obs, goal, a, act_space, explore):
    """log b(a|s) of make_policy's sampling at its actions: App. A.5's mixture of a uniform action on the box
    (random_eps) and N(mu, noise_eps^2), or N(mu, sigma^2) (explore None), for --ppo-correction decoupled."""
    mu = host_mean(actor)(net_input(jax.tree.map(np.asarray, norm), obs, goal, np))
    std = explore[1] if explore else np.exp(np.asarray(actor.log_std))
    log_gauss = np.sum(-0.5 * ((a - mu) / std) ** 2 - np.log(std) - 0.5 * math.log(2 * math.pi), -1)
    if not explore:
        return log_gauss
    low, high, p = act_space.low, act_space.high, explore[0]
    log_uniform = np.where(np.all((a >= low) & (a <= high), -1), -np.sum(np.log(high - low)), -np.inf)
    return np.logaddexp.reduce([math.log(w) + logp for w, logp in [(1 - p, log_gauss), (p, log_uniform)] if w > 0])


def lifted(ep: Episodes):
    """The share of episodes whose achieved goal (the object, where the task has one) rose 5 cm above its start:
    on FetchPickAndPlace, the episodes that lift it, which its goals in the air need and pushing never does."""
    return np.mean((ep.ag[:, :, 2] - ep.ag[:, :1, 2]).max(1) > 0.05)


EVAL_KEYS = ("success_rate", "success_rate_any", "episodic_return", "lifted")


def evaluate(envs, actor, norm, n_episodes, T, frames=None, starts=None):
    """Success, return and lifts of the deterministic mean action over n episodes (from `starts`, if given)."""
    ep = run_episodes(envs, make_policy(actor, norm, None, None, deterministic=True), n_episodes, T, frames, starts)
    values = ep.success.mean(), ep.success_any.mean(), ep.reward.sum(1).mean(), lifted(ep)
    return dict(zip(EVAL_KEYS, map(float, values)))


def model_like(env_id, config):
    """What --save-model writes, policy, critic and normaliser, shaped for env_id: a saved model loads into it."""
    env = make_env(env_id)()
    (obs_dim, goal_dim), act_dim = env_dims(env.observation_space), env.action_space.shape[0]
    size = lambda net, w, d: (config.get(f"{net}_width", w), config.get(f"{net}_depth", d))  # older: the thesis'
    sizes = size("critic", 100, 2), size("policy", 64, 2)
    actor, critic, _ = build_models(obs_dim, goal_dim, act_dim, 1.0, jax.random.PRNGKey(0), *sizes)
    return actor, critic, RunningStats.init(obs_dim), RunningStats.init(goal_dim)


def evaluate_model(env_id, config, model, seed, n_episodes):
    """What --save-model records and --eval-model repeats: `seed`'s evaluation episodes, at the run's clip."""
    envs, _ = make_vector_env(env_id, 1, seed + EVAL_SEED_OFFSET, gym.vector.AutoresetMode.DISABLED)
    actor, _, obs_stats, goal_stats = model
    norm, T = norm_of(config, obs_stats, goal_stats), gym.spec(env_id).max_episode_steps
    return evaluate(envs, actor, norm, n_episodes, T)


# ---------------------------------------------------------------- replay buffer of whole episodes + HER (Alg. 1)
class Transition(NamedTuple):
    obs: np.ndarray
    goal: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray


class EpisodeBuffer(NamedTuple):
    """B as a circular buffer of whole episodes, relabelled at sample time (equivalent in expectation to Alg. 1's
    K stored duplicates). `obs` and `ag` hold T+1 entries: index t+1 is the state after step t."""

    obs: np.ndarray  # [capacity, T+1, obs_dim]
    ag: np.ndarray  # [capacity, T+1, goal_dim]
    g: np.ndarray  # [capacity, T, goal_dim]
    actions: np.ndarray  # [capacity, T, act_dim]
    rewards: np.ndarray  # [capacity, T]
    ptr: int = 0  # the slot of the next episode
    size: int = 0  # episodes held
    n_added: int = 0  # episodes ever added


def buffer_init(capacity, T, obs_dim, goal_dim, act_dim) -> EpisodeBuffer:
    z = lambda *shape: np.zeros((capacity, *shape), np.float32)
    return EpisodeBuffer(z(T + 1, obs_dim), z(T + 1, goal_dim), z(T, goal_dim), z(T, act_dim), z(T))


def buffer_add(buf: EpisodeBuffer, obs, ag, g, actions, rewards) -> EpisodeBuffer:
    """Alg. 2 line 9: store a batch of episodes in place, overwriting the oldest when full."""
    capacity, n = len(buf.rewards), len(obs)
    idx = (buf.ptr + np.arange(n)) % capacity
    buf.obs[idx], buf.ag[idx], buf.g[idx], buf.actions[idx], buf.rewards[idx] = obs, ag, g, actions, rewards
    return buf._replace(ptr=int((buf.ptr + n) % capacity), size=min(buf.size + n, capacity), n_added=buf.n_added + n)


def filled(buf: EpisodeBuffer) -> EpisodeBuffer:
    """The episodes B holds: what a checkpoint keeps of it."""
    return EpisodeBuffer(*(x[: buf.size] for x in buf[:5]), *buf[5:])


def sample_indices(buf: EpisodeBuffer, rng, n, recent=False):
    """n transitions (episode slot, step): uniformly over the filled part of B, or (eta = recent) the newest n."""
    capacity, T = buf.rewards.shape
    if not recent:
        return rng.integers(0, buf.size, n), rng.integers(0, T, n)
    held = buf.size * T  # while B holds fewer than n, all it holds, each as often (within one) as the others
    flat = buf.n_added * T - held + (np.arange(n) + max(0, held - n)) % held
    return (flat // T) % capacity, flat % T


def her_sample(buf: EpisodeBuffer, ep, t, rng, future_p, compute_reward=None) -> Transition:
    """Alg. 1 / Eq. 38, `future`: with probability future_p the goal becomes the achieved goal after a step
    t' >= t of the same episode, and the reward is recomputed; otherwise the env's goal and reward are kept.
    Without compute_reward, only the states and goals (the same draws from rng): what the Q term of Eq. 36 uses."""
    T = buf.rewards.shape[1]
    relabel = rng.random(len(ep)) < future_p
    future = t + 1 + (rng.random(len(ep)) * (T - t)).astype(np.int64)  # ag index t'+1, t' >= t
    # rows of the arrays flattened over (episode, step): np.take there is ~7x faster than 2-D fancy indexing
    row = lambda x, i: np.take(x.reshape(-1, *x.shape[2:]), i, axis=0)
    si, ai = ep * (T + 1) + t, ep * T + t  # flat (episode, step) rows of the T+1-step arrays (obs, ag), the T-step ones
    goal = np.where(relabel[:, None], row(buf.ag, ep * (T + 1) + future), row(buf.g, ai))
    if compute_reward is None:
        return Transition(row(buf.obs, si), goal, None, None, None)
    reward = row(buf.rewards, ai)
    if relabel.any():
        reward[relabel] = compute_reward(row(buf.ag, si[relabel] + 1), goal[relabel], None)
    return Transition(row(buf.obs, si), goal, row(buf.actions, ai), reward.astype(np.float32), row(buf.obs, si + 1))


def sample_batches(buf, rng, n_batches, batch_size, future_p, compute_reward=None, recent=False) -> Transition:
    """n_batches fresh HER minibatches, drawn in one vectorised call and shaped [n_batches, batch_size, ...]
    as one lax.scan input. eta = recent: the same newest transitions each time, relabelled afresh."""
    ep, t = sample_indices(buf, rng, batch_size if recent else n_batches * batch_size, recent)
    ep, t = (np.tile(ep, n_batches), np.tile(t, n_batches)) if recent else (ep, t)
    tr = her_sample(buf, ep, t, rng, future_p, compute_reward)
    return Transition(*(x if x is None else x.reshape(n_batches, batch_size, *x.shape[1:]) for x in tr))


# ---------------------------------------------------------------- critic Q_w (Alg. 2 lines 10-11)
@eqx.filter_jit
def critic_phase(critic, critic_target, opt_state, actor, norm, batches: Transition, args: Args):
    """Alg. 2 lines 10-11: one Adam step per HER minibatch of `batches`, then one Polyak update of the target."""
    params, static = eqx.partition(critic, eqx.is_array)
    opt, gamma, polyak = optax.adam(args.critic_lr), args.gamma, args.polyak

    def step(carry, mb):
        params, opt_state = carry
        x, x_next = net_input(norm, mb.obs, mb.goal), net_input(norm, mb.next_obs, mb.goal)
        # Alg. 2 line 10 as written: the CURRENT policy mean mu_theta_k(s'), no target actor. Fetch never
        # terminates (episodes only truncate), so the target always bootstraps.
        y = mb.reward + gamma * critic_target(x_next, actor(x_next))
        y_max = y.max()  # logged before the clip: a runaway of Q_w' shows here first
        if args.clip_target:  # a static flag: returns lie in [-1/(1-gamma), 0] for rewards in {-1, 0}
            y = jnp.clip(y, -1.0 / (1.0 - gamma), 0.0)
        # Fitted on D's behaviour actions (spread about mu, App. A.5), Q_w covers mu, where Eq. 36 queries it.
        td_loss = lambda c: jnp.mean((c(x, mb.action) - lax.stop_gradient(y)) ** 2)  # Eq. 27
        loss, grads = eqx.filter_value_and_grad(td_loss)(eqx.combine(params, static))
        updates, opt_state = opt.update(grads, opt_state, params)
        return (eqx.apply_updates(params, updates), opt_state), (loss, y.mean(), y_max)

    (params, opt_state), (loss, y_mean, y_max) = lax.scan(step, (params, opt_state), batches)
    target = jax.tree.map(lambda t, w: polyak * t + (1 - polyak) * w, eqx.filter(critic_target, eqx.is_array), params)
    stats = dict(qf_loss=loss.mean(), q_target_mean=y_mean.mean(), q_target_max=y_max.max())
    return eqx.combine(params, static), eqx.combine(target, static), opt_state, stats


# ---------------------------------------------------------------- advantages (Alg. 2 line 12, Eq. 32)
def gae(rewards, values, next_values, terminated, dones, gamma, lam):
    """Time-major [T, B]. next_values[t] = V(s_{t+1}) of the true next state, so a truncated step bootstraps
    with V(s_T) of the final observation; a terminated one does not. Returns (advantages, returns-to-go)."""

    def step(carry, x):
        (adv_next, ret_next), (r, v, nv, term, done) = carry, x
        delta = r + gamma * (1 - term) * nv - v  # the TD error
        adv = delta + gamma * lam * (1 - done) * adv_next
        ret = r + gamma * (1 - term) * jnp.where(done, nv, ret_next)
        return (adv, ret), (adv, ret)

    init = (jnp.zeros_like(rewards[0]), jnp.zeros_like(rewards[0]))
    return lax.scan(step, init, (rewards, values, next_values, terminated, dones), reverse=True)[1]


@eqx.filter_jit
def advantages(value, norm, obs, goal, rewards, gamma, lam):
    """GAE over D: obs [E, T+1], one goal per episode [E], rewards [E, T]; every episode is truncated at T and
    none terminates. Returns the advantages, normalised over the batch, and the returns-to-go, time-major [T, E]."""
    E, T1 = obs.shape[:2]
    v = value(net_input(norm, obs.reshape(E * T1, -1), jnp.repeat(goal, T1, 0))).reshape(E, T1)
    zeros = jnp.zeros((T1 - 1, E))  # truncation at T: bootstrap with V(s_T) of the final observation
    adv, ret = gae(rewards.T, v[:, :-1].T, v[:, 1:].T, zeros, zeros.at[-1].set(1.0), gamma, lam)
    return (adv - adv.mean()) / (adv.std() + 1e-8), ret


# ---------------------------------------------------------------- policy (Alg. 2 lines 13-21, Eq. 36)
class OnPolicyBatch(NamedTuple):
    """D flattened to [E*T, ...]: raw obs and goal, the unclipped sampled action, the learning signal."""

    obs: jax.Array
    goal: jax.Array
    action: jax.Array
    learning_signal: jax.Array  # Alg. 2 lines 13-19: A_hat without the control variate
    behaviour_logp: jax.Array | None = None  # log b(a|s) of the sampling policy (--ppo-correction decoupled)


def ppo_weight(logp_old, behaviour_logp):
    """Decoupled PPO (Hilton et al. 2021): D's actions come from the behaviour policy b (App. A.5's mixture, not
    pi_theta_k), so each sample of the PPO term is weighted by pi_theta_k(a|s) / b(a|s), truncated at 1 (as V-trace
    truncates); the clip and the KL stop stay on pi_theta against pi_theta_k. None: weight 1 (the thesis)."""
    return 1.0 if behaviour_logp is None else jnp.minimum(jnp.exp(logp_old - behaviour_logp), 1.0)


def ppo_loss(actor, x, a, logp_old, learning_signal, nu, clip_coef, weight=1.0):
    """Eq. 36's first term as a loss, -PPO-clip(l), and its diagnostics; `weight` per sample (ppo_weight)."""
    logp = actor.log_prob(x, a)
    # nu = 1 has no PPO term: its log-ratio is masked, else exp overflows and 0 * inf is NaN in every gradient.
    # The clamp keeps exp finite for nu < 1 too; a ratio past e^+-20 loses its gradient (far past any KL-stopped step).
    ratio = jnp.exp(jnp.clip(jnp.where(nu < 1, logp - logp_old, 0.0), -20.0, 20.0))
    clipped = jnp.clip(ratio, 1 - clip_coef, 1 + clip_coef)
    ppo = jnp.mean(weight * jnp.minimum(ratio * learning_signal, clipped * learning_signal))
    kl = jnp.mean(weight * (logp_old - logp)) / jnp.mean(weight)  # KL(pi_theta_k || pi_theta) on the weighted D
    aux = dict(approx_kl=kl, clipfrac=jnp.mean(jnp.abs(ratio - 1) > clip_coef))
    return -ppo, aux | dict(ppo_objective=ppo)


def gaussian_kl(actor_k, actor, x):
    """KL(pi_theta_k || pi_theta) in closed form, averaged over the states x: what the sampled estimate on D estimates
    without its noise (on E * T = 100 actions, of the order of target-kl) or the bias of actions drawn from a mixture
    whose uniform part is centred on 0, not mu_theta_k."""
    mu_k, ls_k, mu, ls = actor_k(x), actor_k.log_std, actor(x), actor.log_std
    return jnp.mean(jnp.sum(ls - ls_k + (jnp.exp(2 * ls_k) + (mu_k - mu) ** 2) / (2 * jnp.exp(2 * ls)) - 0.5, -1))


def q_loss(actor, critic, xq, action_l2=0.0):
    """Eq. 36's second term as a loss, -mean_j Q_w(s_j, mu_theta(s_j)) [+ action_l2 * mean_j mu_theta(s_j)^2].
    Q_w is not differentiated (only `actor` is), and the Q term reaches the mean network only."""
    mu = actor(xq)
    q = jnp.mean(critic(xq, mu))
    return -q + action_l2 * jnp.mean(mu**2), dict(q_objective=q)


def policy_loss(actor, critic, x, a, logp_old, learning_signal, xq, nu, b, clip_coef, action_l2=0.0, weight=1.0):
    """Eq. 36 as one loss (--mix sum): (1 - nu) * ppo_loss + b * q_loss, q_loss with its action_l2 penalty."""
    ppo, aux = ppo_loss(actor, x, a, logp_old, learning_signal, nu, clip_coef, weight)
    q, q_aux = q_loss(actor, critic, xq, action_l2)
    return (1 - nu) * ppo + b * q, aux | q_aux


def mixed_update(opt, opt_state, params, g_ppo, g_q, nu, b):
    """--mix update: each term of Eq. 36 its own Adam, their steps mixed by its weights. Adam's normalisation of the
    summed gradient would give the larger term the step (on sparse rewards the unit-scale PPO noise), whatever nu
    says; so nu = 0 is PPO's step exactly, nu = 1 the Q term's. Returns the step, the states, and the Q term's alone."""
    u_ppo, s_ppo = opt.update(g_ppo, opt_state[0], params)
    u_q, s_q = opt.update(g_q, opt_state[1], params)
    # a term of weight 0 keeps its Adam state: nu annealed down from 1 starts PPO's Adam afresh, not from moments
    # decayed by the hold's zero gradients (and a bias correction long gone)
    keep = lambda w, new, old: jax.tree.map(lambda n, o: jnp.where(w > 0, n, o), new, old)
    s_ppo, s_q = keep(1 - nu, s_ppo, opt_state[0]), keep(b, s_q, opt_state[1])
    step = jax.tree.map(lambda u, v: (1 - nu) * u + b * v, u_ppo, u_q)
    return step, (s_ppo, s_q), (jax.tree.map(lambda v: b * v, u_q), (opt_state[0], s_q))


@eqx.filter_jit
def policy_phase(actor, opt_state, critic, norm, data: OnPolicyBatch, q_obs, q_goal, nu, b, args: Args):
    """Alg. 2 lines 20-21: pi_iters full-batch Adam steps on Eq. 36, a fresh draw of M states from B per step
    (q_obs/q_goal are [pi_iters, M, ...]). Early stop once approx. KL > target_kl (the original HER code's rule;
    only if nu < 1): --kl-stop both halts the whole update, --kl-stop ppo the PPO term, the Q term stepping on."""
    x, actor_k = net_input(norm, data.obs, data.goal), actor
    # pi_theta_k is evaluated here with the normaliser of this update, so the first ratio is exactly 1.
    logp_old = lax.stop_gradient(actor.log_prob(x, data.action))
    kl_of = lambda actor, aux: aux["approx_kl"] if args.kl_estimate == "sample" else gaussian_kl(actor_k, actor, x)
    params, static = eqx.partition(actor, eqx.is_array)
    opt, weight = optax.adam(args.policy_lr), ppo_weight(logp_old, data.behaviour_logp)
    ppo_args = (x, data.action, logp_old, data.learning_signal, nu, args.clip_coef, weight)

    def grad(loss_fn, actor, *loss_args):  # loss_fn(actor, *loss_args): its (loss, aux) and gradient on the actor
        out, grads = eqx.filter_value_and_grad(loss_fn, has_aux=True)(actor, *loss_args)
        # Sec. 4.2's sigma is a constant: with --no-learn-std no gradient reaches it, so no Adam step moves it
        return out, grads if args.learn_std else eqx.tree_at(lambda t: t.log_std, grads, replace_fn=jnp.zeros_like)

    def summed(actor, xq, params, opt_state):  # --mix sum, Eq. 36 as written: one loss, one Adam
        sum_args = (x, data.action, logp_old, data.learning_signal, xq, nu, b, args.clip_coef, args.action_l2, weight)
        (loss, aux), grads = grad(policy_loss, actor, critic, *sum_args)
        return loss, aux, opt.update(grads, opt_state, params), None  # --kl-stop both only (resolve_args)

    def mixed(actor, xq, params, opt_state):  # --mix update
        (ppo, aux), g_ppo = grad(ppo_loss, actor, *ppo_args)
        (q, q_aux), g_q = grad(q_loss, actor, critic, xq, args.action_l2)
        updates, new_state, q_only = mixed_update(opt, opt_state, params, g_ppo, g_q, nu, b)
        return (1 - nu) * ppo + b * q, aux | q_aux, (updates, new_state), q_only

    update = summed if args.mix == "sum" else mixed

    def step(carry, qs):
        params, opt_state, stopped = carry
        actor = eqx.combine(params, static)
        loss, aux, (updates, new_state), q_only = update(actor, net_input(norm, *qs), params, opt_state)
        stopped = stopped | ((kl_of(actor, aux) > args.target_kl) & (nu < 1))
        new = (eqx.apply_updates(params, updates), new_state)
        halted = (params, opt_state) if args.kl_stop == "both" else (eqx.apply_updates(params, q_only[0]), q_only[1])
        params, opt_state = jax.tree.map(lambda h, n: jnp.where(stopped, h, n), halted, new)
        return (params, opt_state, stopped), (loss, aux, ~stopped)

    def step_or_skip(carry, qs):  # once the KL stop has halted both terms, a step moves nothing: skip its compute
        skipped = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(step, carry, qs)[1])
        return lax.cond(carry[2], lambda carry, _: (carry, skipped), step, carry, qs)

    body = step_or_skip if args.kl_stop == "both" else step
    (params, opt_state, _), (loss, aux, active) = lax.scan(body, (params, opt_state, jnp.array(False)), (q_obs, q_goal))
    n = active.sum()
    stats = {k: jnp.sum(v * active) / jnp.maximum(n, 1) for k, v in aux.items()}
    actor = eqx.combine(params, static)  # approx_kl: KL(pi_theta_k || pi_theta) of the policy the phase returns
    stats |= dict(approx_kl=kl_of(actor, ppo_loss(actor, *ppo_args)[1]), policy_loss=loss[0], pi_iters=n)
    return actor, opt_state, stats


@eqx.filter_jit
def grad_norms(actor, critic, norm, data: OnPolicyBatch, q_obs, q_goal, nu, args: Args):
    """Which term of Eq. 36 drives the policy: the norm of each term's gradient on the mean network at theta_k,
    the Q term's on the policy phase's first draw of M states. A kernel of its own: computed inside policy_phase,
    they change how XLA compiles the phase's steps, and the curve moves in its last bits (measured with --mix sum)."""
    x = net_input(norm, data.obs, data.goal)
    logp = actor.log_prob(x, data.action)
    ppo_args = (x, data.action, logp, data.learning_signal, nu, args.clip_coef, ppo_weight(logp, data.behaviour_logp))
    g_ppo, _ = eqx.filter_grad(ppo_loss, has_aux=True)(actor, *ppo_args)
    g_q, _ = eqx.filter_grad(q_loss, has_aux=True)(actor, critic, net_input(norm, q_obs, q_goal), args.action_l2)
    mean_norm = lambda g: optax.tree.norm(eqx.filter(g.mean, eqx.is_array))  # the mean network's part
    return dict(grad_norm_ppo=mean_norm(g_ppo), grad_norm_q=mean_norm(g_q))


# ---------------------------------------------------------------- on-policy critic V_u (Alg. 2 line 22, Eq. 32)
@eqx.filter_jit
def value_phase(value, opt_state, norm, obs, goal, returns, args: Args):
    """v_iters full-batch steps of MSE to the discounted returns-to-go; the loss returned is the first step's."""
    x, (params, static) = net_input(norm, obs, goal), eqx.partition(value, eqx.is_array)
    opt, loss_fn = optax.adam(args.vf_lr), eqx.filter_value_and_grad(lambda v: jnp.mean((v(x) - returns) ** 2))

    def step(carry, _):
        params, opt_state = carry
        loss, grads = loss_fn(eqx.combine(params, static))
        updates, opt_state = opt.update(grads, opt_state, params)
        return (eqx.apply_updates(params, updates), opt_state), loss

    (params, opt_state), losses = lax.scan(step, (params, opt_state), None, length=args.v_iters)
    return eqx.combine(params, static), opt_state, losses[0]


# ---------------------------------------------------------------- training (Alg. 2 with HER, Sec. 5.3)
class Learner(NamedTuple):
    """Everything Alg. 2 learns: with B, the RNG and the envs' states, what a checkpoint holds."""

    actor: Actor
    critic: Critic
    critic_target: Critic
    value: Value
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    value_opt: optax.OptState
    obs_stats: RunningStats
    goal_stats: RunningStats


def init_learner(args: Args, obs_dim, goal_dim, act_dim) -> Learner:
    """theta, w = w', u at their initialisation (seeded by --seed), their Adam states and empty normaliser stats."""
    sizes = (args.critic_width, args.critic_depth), (args.policy_width, args.policy_depth)
    key = jax.random.PRNGKey(args.seed)
    actor, critic, value = build_models(obs_dim, goal_dim, act_dim, args.policy_std, key, *sizes)
    init = lambda lr, net: optax.adam(lr).init(eqx.filter(net, eqx.is_array))  # the kernels' Adam states
    actor_opt = init(args.policy_lr, actor) if args.mix == "sum" else (init(args.policy_lr, actor),) * 2  # a term each
    opts = actor_opt, init(args.critic_lr, critic), init(args.vf_lr, value)
    return Learner(actor, critic, critic, value, *opts, RunningStats.init(obs_dim), RunningStats.init(goal_dim))


def nu_at(epoch, args) -> float:
    """Sec. 6.3.5 annealing: hold nu for nu_hold_epochs, then move it by nu_step every nu_step_every epochs."""
    if args.nu_end is None or epoch < args.nu_hold_epochs:
        return args.nu
    k = (epoch - args.nu_hold_epochs) // args.nu_step_every + 1
    if args.nu_end < args.nu:
        return max(args.nu_end, args.nu - k * args.nu_step)
    return min(args.nu_end, args.nu + k * args.nu_step)


def train(args: Args, run):
    """Algorithm 2 with an HER buffer; `run` (below the fence) keeps the logs and checkpoints."""
    E, T = args.episodes_per_cycle, gym.spec(args.env_id).max_episode_steps
    num_cycles = args.total_timesteps // (E * T)
    # Fixed 50-step episodes, all envs reset together: no autoreset. The env processes fork before JAX starts.
    mode = gym.vector.AutoresetMode.DISABLED
    envs, _ = make_vector_env(args.env_id, args.num_envs, args.seed, mode)
    eval_envs, _ = make_vector_env(args.env_id, args.num_envs, args.seed + EVAL_SEED_OFFSET, mode, args.capture_video)
    eval_env = make_env(args.env_id)()  # evaluation's episodes are this env's in a row; eval_envs play them
    eval_env.reset(seed=args.seed + EVAL_SEED_OFFSET)
    compute_reward = eval_env.unwrapped.compute_reward  # stateless, vectorised over a batch
    (obs_dim, goal_dim), act_dim = env_dims(envs.single_observation_space), envs.single_action_space.shape[0]
    L = init_learner(args, obs_dim, goal_dim, act_dim)
    buf = run.allocate(buffer_init, args.buffer_size // T, T, obs_dim, goal_dim, act_dim)  # in full: it never grows
    mib, capacity = sum(x.nbytes for x in buf[:5]) / 2**20, len(buf.rewards)
    print(f"replay buffer: {mib:.1f} MiB for {capacity} episodes ({capacity * T} transitions)", file=sys.stderr)
    rng = np.random.default_rng(args.seed)
    decoupled = args.ppo_correction == "decoupled"
    explore = (args.random_eps, args.noise_eps) if args.strong_exploration else None  # App. A.5
    future_p = 1 - 1 / (1 + args.her_k) if args.her else 0.0  # Alg. 1: the share of relabelled transitions
    start, restored = 0, run.begin(num_cycles * E * T, (L, buf))
    if restored:
        (L, buf), host = restored
        rng_of = lambda s: s.get("rng", s)  # a checkpoint of an older version holds each env's whole state
        envs.set_attr("rng", [rng_of(s) for s in host["envs"]])
        eval_env.rng = rng_of(host.get("eval_env") or host["eval_envs"][0])
        rng.bit_generator.state, start = host["rng"], host["cycle"]

    for cycle in range(start, num_cycles):
        epoch, global_step, clock = cycle // args.cycles_per_epoch, (cycle + 1) * E * T, [time.time()]
        nu = nu_at(epoch, args)
        # Alg. 2 line 8: D, E episodes of the behaviour policy: pi_theta_k, or App. A.5's mixture about its mean
        space, norm = envs.single_action_space, norm_of(vars(args), L.obs_stats, L.goal_stats)
        ep = run_episodes(envs, make_policy(L.actor, norm, rng, space, explore), E, T)
        actor_k, norm_k = L.actor, norm
        clock.append(time.time())

        # Alg. 2 line 9: B = B u D; then App. A.4: the normaliser, from this cycle's states and HER-sampled goals
        buf = buffer_add(buf, ep.obs, ep.ag, np.repeat(ep.goal[:, None], T, 1), ep.action, ep.reward)
        newest = (buf.ptr - E + np.arange(E)) % len(buf.rewards)
        fresh = her_sample(buf, rng.choice(newest, E * T), rng.integers(0, T, E * T), rng, future_p)  # goals only
        if args.normalise:  # else the stats stay at mean 0, std 1: inputs raw but for the clips to +-200, +-norm-clip
            L = L._replace(obs_stats=L.obs_stats.update(ep.obs), goal_stats=L.goal_stats.update(fresh.goal))
        norm = norm_of(vars(args), L.obs_stats, L.goal_stats)  # App. A.4

        # Alg. 2 lines 10-11: critic_iters steps on HER minibatches from B, then the Polyak update
        mbs = sample_batches(buf, rng, args.critic_iters, args.batch_size, future_p, compute_reward)
        critic, target, opt, qstats = critic_phase(L.critic, L.critic_target, L.critic_opt, L.actor, norm, mbs, args)
        L = L._replace(critic=critic, critic_target=target, critic_opt=opt)
        clock.append(time.time())

        # Alg. 2 line 12: GAE on D with V_u (the original goals and rewards: no hindsight for PPO)
        adv, ret = advantages(L.value, norm, ep.obs, ep.goal, ep.reward, args.gamma, args.gae_lambda)
        # Alg. 2 lines 13-19 without the control variate: l = A_hat, b = nu (b stays an argument of policy_phase
        # for the control variate's b = 1, Alg. 2 line 16, as in ppgi_cv.py)
        obs, goal, action = ep.obs[:, :-1].reshape(E * T, -1), np.repeat(ep.goal, T, 0), ep.action.reshape(E * T, -1)
        # --ppo-correction decoupled: b(a|s) of the behaviour policy that sampled D (before this cycle's updates)
        logp_b = behaviour_logp(actor_k, norm_k, obs, goal, action, space, explore) if decoupled else None
        data = OnPolicyBatch(obs, goal, action, adv.T.reshape(-1), logp_b)
        # Alg. 2 lines 20-21: pi_iters steps on Eq. 36, each with M states (and goals only) from B drawn by eta
        q = sample_batches(buf, rng, args.pi_iters, args.policy_batch_size, future_p, recent=args.eta == "recent")
        nu_j = jnp.asarray(nu, jnp.float32)  # an array, not a static value: annealing never recompiles
        gnorms = grad_norms(L.actor, L.critic, norm, data, q.obs[0], q.goal[0], nu_j, args)  # at theta_k
        actor, opt, pstats = policy_phase(L.actor, L.actor_opt, L.critic, norm, data, q.obs, q.goal, nu_j, nu_j, args)
        L = L._replace(actor=actor, actor_opt=opt)
        clock.append(time.time())

        # Alg. 2 line 22: V_u on the returns-to-go of D
        value, opt, v_loss = value_phase(L.value, L.value_opt, norm, obs, goal, ret.T.reshape(-1), args)
        L = L._replace(value=value, value_opt=opt)
        clock.append(time.time())

        # Bookkeeping: the NaN guard, an evaluation every epoch, the logs, a checkpoint when due
        losses = {f"losses/{k}": float(v) for k, v in (qstats | dict(value_loss=v_loss) | gnorms | pstats).items()}
        run.check_finite(global_step, {"observations": ep.obs, "achieved goals": ep.ag} | losses | L._asdict())
        epoch_end = (cycle + 1) % args.cycles_per_epoch == 0
        is_eval = epoch_end or cycle == num_cycles - 1
        frames = [] if is_eval and args.capture_video else None
        starts = episode_starts(eval_env, args.n_eval_episodes) if is_eval else None
        ev = evaluate(eval_envs, L.actor, norm, args.n_eval_episodes, T, frames, starts) if is_eval else {}
        run.save_video(frames, global_step, eval_envs.metadata.get("render_fps", 25))
        row = dict(global_step=global_step, epoch=epoch, cycle=cycle) | {"charts/nu": nu} | losses
        row |= {"charts/episodic_return": ep.reward.sum(1).mean(), "charts/success_rate": ep.success.mean()}
        row |= {"charts/success_rate_any": ep.success_any.mean(), "charts/policy_std": np.exp(L.actor.log_std).mean()}
        row |= {"charts/lifted": lifted(ep)}
        mu = host_mean(L.actor)(net_input(jax.tree.map(np.asarray, norm), obs, goal, np))  # where a runaway shows first
        out_of_box = np.mean((mu < space.low) | (mu > space.high))
        row |= {"charts/mu_abs_mean": np.abs(mu).mean(), "charts/mu_out_of_box": out_of_box}
        row |= {f"eval/{k}": ev.get(k, "") for k in EVAL_KEYS}
        run.log(row | dict(zip(["time/rollout", "time/critic", "time/policy", "time/value"], np.diff(clock))))
        model = (L.actor, L.critic, L.obs_stats, L.goal_stats)
        # every cycle and evaluation episode begins with a reset, which wipes the simulation: the RNGs are the envs'
        envs_state = lambda: dict(envs=envs.get_attr("rng"), eval_env=eval_env.rng)  # whole state at a cycle's end
        snapshot = lambda: ((L, filled(buf)), dict(cycle=cycle + 1, rng=rng.bit_generator.state) | envs_state(), model)
        run.end_round(global_step, epoch, epoch_end, snapshot)

    if args.save_model:
        run.save_model(model)
    envs.close()
    eval_envs.close()
    eval_env.close()


# ---- run plumbing: nothing below this line changes what is learned ----
# The same text in all three scripts. It reaches the algorithm only through Args, POSITIVE, NON_NEGATIVE, FRACTIONS,
# ROUND, NOTICES, UsageError, SIGNALS, steps_per_round, cli_defaults, resolve_env_id, resolve_args, make_env,
# model_like, evaluate_model and train; nothing above uses a name defined below.
SCRIPT, CHECKPOINT = os.path.basename(__file__), "checkpoint.ckpt"  # a renamed copy reports its own name
SHOWN = ("charts/episodic_return", "charts/success_rate", "eval/episodic_return", "eval/success_rate", "charts/nu")


class Stopped(Exception): ...  # Stopped(message, exit code): stopped early (a signal, NaN/inf); one line on stderr


def exit_now(signum, frame=None):
    """Exit at once on a signal; the env workers first (left behind, each would print a traceback)."""
    for child in multiprocessing.active_children():
        child.kill()
    os._exit(128 + signum)


def check_seed(seed):
    if not 0 <= seed < 2**32:  # JAX keys hold 32 bits: larger seeds would collide
        raise UsageError(f"--seed must be in [0, 2^32), got {seed}")


def check_args(args: Args) -> Args:
    """The range tables, the script's own checks and defaults (resolve_args), then what the extras need."""
    NOTICES.clear()
    ranges = {"positive": lambda v: v > 0, ">= 0": lambda v: v >= 0, "in [0, 1]": lambda v: 0 <= v <= 1}
    for names, what in (POSITIVE, "positive"), (NON_NEGATIVE, ">= 0"), (FRACTIONS, "in [0, 1]"):
        for name, v in ((name, getattr(args, name)) for name in names):
            if v is not None and not (math.isfinite(v) and ranges[what](v)):  # inf is no size, nan no fraction
                raise UsageError(
                    f"--{name.replace('_', '-')} must be {what}{'' if math.isfinite(v) else ' and finite'}, got {v}"
                )
    check_seed(args.seed)
    if not re.fullmatch(r"[\w.+-]{1,64}", args.exp_name) or set(args.exp_name) == {"."}:  # one folder name
        raise UsageError(
            f"--exp-name must be 1-64 letters, digits or ._+- (it names the run folder), got {args.exp_name!r}"
        )
    args = resolve_args(args)
    if args.capture_video:  # render a frame and load the encoder in a forked child: EGL made here would hang the envs
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless: EGL (a GPU, or Mesa's CPU renderer); or osmesa
        ours, theirs = multiprocessing.Pipe()
        proc = multiprocessing.get_context("fork").Process(target=render_check, args=(args.env_id, theirs))
        proc.start()
        proc.join()
        err = ours.recv() if ours.poll() else f"the check died with exit code {proc.exitcode}"
        if err:
            raise UsageError(f"--capture-video cannot render or encode (MUJOCO_GL={os.environ['MUJOCO_GL']}): {err}")
    if args.track and importlib.util.find_spec("wandb") is None:
        raise UsageError("--track needs Weights & Biases: pip install wandb")
    return args


def render_check(env_id, conn):
    os.dup2(os.open(os.devnull, os.O_WRONLY), 2)  # a failed GL context's __del__ noise; the error goes through conn
    try:
        with make_env(env_id, render=True)() as env:
            env.reset(seed=0)
            env.render()
        importlib.import_module("imageio_ffmpeg")  # writes the mp4 files
        conn.send("")
    except Exception as e:
        conn.send(f"{type(e).__name__}: {e}".splitlines()[0])


def write_atomic(path, write, mode="wb"):
    """Written beside, fsynced and renamed: a kill at any moment leaves the old file or the new one, never half."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(f"{path}.tmp", mode) as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(f"{path}.tmp", path)


def read_number(path, key=None):
    """The number a file holds, or the one on its `key value` line; None if absent or not a number ("max")."""
    with contextlib.suppress(OSError, ValueError, IndexError, StopIteration), open(path) as f:
        return int(next(line.split()[1 if key else 0] for line in f if key is None or line.split()[0] == key))
    return None


def free_memory(proc="/proc"):
    """The bytes a process may take without swap or the OOM killer: Linux's MemAvailable, or less where a memory
    cgroup holding this process (a container's, a Slurm job's), or one above it, leaves less: its limit less what is
    charged to it, its page cache counted free (the kernel reclaims it first). None where nothing is read."""
    kib, groups, mounts = read_number(f"{proc}/meminfo", "MemAvailable:"), {}, {}
    free = [] if kib is None else [1024 * kib]
    with contextlib.suppress(OSError, ValueError, IndexError), open(f"{proc}/self/cgroup") as f:
        for _, controllers, path in (line.rstrip("\n").split(":", 2) for line in f):  # v2 "0::/a"; v1 "4:memory:/a"
            groups |= {"v2": path} if not controllers else {"v1": path} if "memory" in controllers.split(",") else {}
    with contextlib.suppress(OSError, ValueError, IndexError), open(f"{proc}/self/mountinfo") as f:
        for fs in map(str.split, f):  # ID PARENT DEV ROOT POINT ... - TYPE SOURCE OPTIONS: ROOT is the cgroup at POINT
            kind, options = fs[fs.index("-") + 1], fs[fs.index("-") + 3].split(",")
            v = "v2" if kind == "cgroup2" else "v1" if kind == "cgroup" and "memory" in options else None
            if v:
                mounts.setdefault(v, (fs[3], fs[4]))
    names = dict(v1=("limit_in_bytes", "usage_in_bytes", "total_"), v2=("max", "current", ""))
    for v, path in groups.items():
        (root, point), (limit, used, stat) = mounts.get(v, ("", "")), names[v]
        rel = os.path.relpath(path, root) if root and ".." not in path.split("/") else ".."  # "..": another namespace's
        if rel.split("/")[0] == "..":  # not under the mount (or no mount): its limits cannot be read
            continue
        d = os.path.normpath(os.path.join(point, rel))
        while True:  # this cgroup and each above it to the mount's root: every limit on the way binds
            limit_b, used_b = read_number(f"{d}/memory.{limit}"), read_number(f"{d}/memory.{used}")
            cache = sum(read_number(f"{d}/memory.stat", f"{stat}{k}_file") or 0 for k in ("active", "inactive"))
            if limit_b is not None and used_b is not None:
                free.append(max(0, limit_b - used_b + cache))
            up = os.path.dirname(d)  # v1's use_hierarchy 0 (kernels before 5.x): a parent does not count its children
            if d == point or (v == "v1" and read_number(f"{up}/memory.use_hierarchy") == 0):
                break
            d = up
    return min(free, default=None)


def put_arrays(arrays, like):
    """A checkpoint's arrays in the structure of `like`; a replay buffer's, saved to its filled rows, padded with 0.
    Each is popped from `arrays` and freed as it is placed, before a device copy is made: beside `like`, the buffer is
    held once, and one leaf twice on the way."""
    leaves, static = eqx.partition(like, eqx.is_array_like)
    flat, treedef = jax.tree.flatten(leaves)
    specs = [(np.shape(x), x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype) for x in flat]
    # the same dtype and trailing shape, and no more rows (tuples compare their first differing entry)
    fits = lambda a, s: a.dtype == s[1] and a.ndim == len(s[0]) and a.shape[1:] == s[0][1:] and a.shape <= s[0]
    if len(arrays) != len(flat) or not all(map(fits, arrays, specs)):
        raise UsageError("the checkpoint's arrays do not fit this run's networks and buffer")

    def place(x, shape, dtype):
        a = arrays.pop(0)  # its last reference (an argument's would be the caller's too, to the return)
        if a.shape != shape:  # numpy's zeros: the rows past the saved ones are backed as they fill
            a, saved = np.zeros(shape, dtype), a
            a[: len(saved)] = saved
            del saved  # held on through jnp.asarray, these rows would be held three times
        return jnp.asarray(a) if isinstance(x, jax.Array) else a if isinstance(x, np.ndarray) else a.item()

    placed = [place(x, *spec) for x, spec in zip(flat, specs, strict=True)]
    return eqx.combine(jax.tree.unflatten(treedef, placed), static)


class Run(contextlib.ExitStack):
    """For train(): buffer memory, a run folder (config, logs, checkpoint, models/, videos/), bar, signals, NaN stop."""

    def __init__(self, args: Args, run_dir=None, saved=None):
        super().__init__()
        self.args, self.saved, self.signum = args, saved, None
        name = f"{args.env_id.split(':')[-1]}__{args.exp_name}__{args.seed}__{int(time.time())}"
        self.dir = run_dir or os.path.join("runs", name)
        self.path, self.per_round = os.path.join(self.dir, CHECKPOINT), steps_per_round(args)
        self.ckpt_step, self.columns = (saved["global_step"], saved["columns"]) if saved else (None, None)
        self.step = self.ckpt_step or 0
        self.at = lambda step: f"at step {step} ({ROUND} {step // self.per_round - 1})"

    def allocate(self, init, size, *dims):
        """init(size, *dims), a replay buffer held in full, once its host part (all of it on a CPU backend) is known
        to fit the memory free: numpy's zeros are backed lazily, so one too large would be killed later, without a
        word, as it fills. Resumed, its JAX arrays count twice: begin() puts the checkpoint's copy beside them before
        they are dropped. A buffer past a GPU's own memory is XLA's RESOURCE_EXHAUSTED, at once."""
        on_host = lambda x: isinstance(x, np.ndarray) or jax.default_backend() == "cpu"
        copies = lambda x: 2 if self.saved and isinstance(x, jax.Array) and on_host(x) else 1
        kinds, shapes = jax.tree.leaves(init(1, *dims)), jax.tree.leaves(jax.eval_shape(lambda: init(size, *dims)))
        need = sum(s.size * s.dtype.itemsize * copies(k) for k, s in zip(kinds, shapes, strict=True) if on_host(k))
        free, resumed = free_memory(), " (resumed: with the checkpoint's copy)" if max(map(copies, kinds)) > 1 else ""
        if free is not None and need > free:
            text = f"the replay buffer needs {need / 2**20:,.0f} MiB{resumed}, {free / 2**20:,.0f} MiB are free"
            raise UsageError(f"out of memory: {text} (--buffer-size sets it)")
        return init(size, *dims)

    def begin(self, total_steps, like):
        """Open the logs, bar and signals; resuming, cut progress.csv back and return (tree like `like`, host state)."""
        a, s, self.total, csv_path = self.args, self.saved, total_steps, os.path.join(self.dir, "progress.csv")
        # popped: kept in self.saved, the checkpoint's copy of the buffer would stay beside its own to the end
        restored = (put_arrays(s.pop("arrays"), like), s["host"]) if s else None
        self.write_config()  # now that train() has built all it holds, and a checkpoint (resumed) fits it
        for sig in SIGNALS:  # first in, so restored last: a second signal while the logs close exits quietly
            self.callback(signal.signal, sig, signal.signal(sig, self.on_signal))
        if s:
            os.truncate(csv_path, s["progress_bytes"])  # rows logged after the checkpoint are redone, identically
        if a.track:
            wandb, name = importlib.import_module("wandb"), os.path.basename(self.dir)  # checked in check_args
            kw = dict(project=a.wandb_project_name, entity=a.wandb_entity, name=name, id=name, resume="allow")
            wandb.init(**kw, sync_tensorboard=True, config=asdict(a), save_code=True)
            self.callback(wandb.finish)
        self.writer = self.enter_context(SummaryWriter(self.dir, purge_step=self.step + 1 if s else None))
        if not s:
            table = "\n".join(f"|{k}|{v}|" for k, v in asdict(a).items())
            self.writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")
        self.csv = self.enter_context(open(csv_path, "a" if s else "w", newline=""))
        text = f"{a.env_id}: {total_steps // self.per_round} {ROUND}s x {self.per_round} steps, {a.num_envs} envs"
        text += f", nu={a.nu}, run folder {self.dir}" + (f", resumed at step {self.step}" if s else "")
        print(*NOTICES, text, sep="\n", file=sys.stderr)  # the notices of check_args, now that the run starts
        self.bar = self.enter_context(tqdm(total=total_steps, initial=self.step, disable=not sys.stderr.isatty()))
        self.start = time.time() - (s["elapsed"] if s else 0.0)
        return restored

    def write_config(self):
        """config.json: every resolved argument; resumed, the same, or with a larger --total-timesteps."""
        config = asdict(self.args) | dict(script=SCRIPT)
        try:
            os.makedirs(self.dir, exist_ok=bool(self.saved))
            write_atomic(os.path.join(self.dir, "config.json"), lambda f: json.dump(config, f, indent=2), "w")
        except OSError as e:
            raise UsageError(f"cannot create run folder {self.dir}: {e.strerror}") from None

    def on_signal(self, signum, frame):
        """The first SIGINT/SIGTERM stops the run at the end of this round, after a checkpoint; a second at once."""
        if self.signum is not None:
            name = signal.Signals(signum).name
            print(f"{SCRIPT}: second {name}: stopped at once; the last checkpoint is kept", file=sys.stderr)
            exit_now(signum)
        self.signum = signum

    def check_finite(self, step, named):
        """A NaN or inf stops the run before its round is logged or checkpointed: the last checkpoint stays good."""
        for name, x in named.items():
            if not all(np.isfinite(leaf).all() for leaf in jax.tree.leaves(eqx.filter(x, eqx.is_array_like))):
                kept = f"the last good checkpoint is {self.path} (step {self.ckpt_step})"
                msg = f"error: NaN or inf in the {name} {self.at(step)}; stopped, nothing saved from this {ROUND}"
                raise Stopped(f"{msg}; {kept if self.ckpt_step else 'no checkpoint was written'}", 1)

    def save_video(self, frames, step, fps):
        if frames:
            imageio = importlib.import_module("imageio")  # only --capture-video writes videos
            path = os.path.join(self.dir, "videos", f"eval_{step:09d}.mp4")
            os.makedirs(os.path.dirname(path), exist_ok=True)
            with warnings.catch_warnings():  # ffmpeg starts by fork + exec, which JAX's fork warning cannot tell apart
                warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
                imageio.mimwrite(f"{path}.tmp.mp4", frames, fps=fps)
            os.replace(f"{path}.tmp.mp4", path)

    def log(self, row):
        """One row of progress.csv and of TensorBoard scalars (the keys with a slash), and the progress bar."""
        wall = time.time() - self.start
        row = {k: v.item() if isinstance(v, np.generic | np.ndarray | jax.Array) else v for k, v in row.items()}
        row |= {"wall_time": round(wall, 3), "charts/SPS": int(row["global_step"] / wall)}
        for k in (k for k in row if "/" in k and row[k] != ""):
            self.writer.add_scalar(k, row[k], row["global_step"])
        if self.columns is None:
            self.columns = list(row)
            csv.DictWriter(self.csv, self.columns).writeheader()
        csv.DictWriter(self.csv, self.columns, extrasaction="ignore").writerow(row)  # resumed: the run's columns
        self.csv.flush()
        self.bar.update(row["global_step"] - self.step)
        self.step, shown = row["global_step"], {k: row[k] for k in SHOWN if row.get(k, "") != ""}
        self.bar.set_postfix({k.split("/")[-1]: f"{v:.3g}" for k, v in shown.items()} | {"SPS": row["charts/SPS"]})
        if self.bar.disable and any(k.startswith("eval/") and v != "" for k, v in row.items()):
            text = " ".join(f"{k}={v:.3f}" for k, v in shown.items()) + f" SPS={row['charts/SPS']}"
            print(f"{ROUND} {self.step // self.per_round - 1} step {self.step}: {text}", file=sys.stderr)

    def end_round(self, step, epoch, epoch_end, snapshot):
        """Checkpoint when due, at the end and on a signal (then stop the run); snapshot() -> (tree, host, model)."""
        every, last = self.args.checkpoint_every, step >= self.total
        if self.signum or (every and (last or (epoch_end and (epoch + 1) % every == 0))):
            tree, host, model = snapshot()
            arrays = [np.asarray(x) for x in jax.tree.leaves(eqx.filter(tree, eqx.is_array_like))]
            state = dict(script=SCRIPT, config=asdict(self.args), global_step=step, elapsed=time.time() - self.start)
            state |= dict(progress_bytes=os.path.getsize(self.csv.name), columns=self.columns, host=host, arrays=arrays)
            self.writer.flush()  # resumed, TensorBoard purges the steps past this checkpoint: those before it go now
            os.fsync(self.csv.fileno())
            write_atomic(self.path, lambda f: pickle.dump(state, f, protocol=pickle.HIGHEST_PROTOCOL))
            self.ckpt_step = step
            if self.args.keep_checkpoints:
                path = os.path.join(self.dir, "models", f"model_{step:09d}.eqx")
                write_atomic(path, lambda f: eqx.tree_serialise_leaves(f, model))
        if self.signum and not last:
            resume = f"checkpoint written; resume with: python {SCRIPT} --resume {self.dir}"
            raise Stopped(f"{signal.Signals(self.signum).name} {self.at(step)}: {resume}", 128 + self.signum)

    def save_model(self, model):
        """model.eqx, and in model.json the evaluation that --eval-model repeats to the bit in a fresh process."""
        a, n, path = self.args, self.args.n_eval_episodes, os.path.join(self.dir, "model.eqx")
        write_atomic(path, lambda f: eqx.tree_serialise_leaves(f, model))
        # eval_seed, the env's: --eval-model then does not take an older file (its env seeded `seed`) for this one
        at = dict(seed=a.seed, eval_seed=a.seed + EVAL_SEED_OFFSET, n_eval_episodes=n)
        result = at | evaluate_model(a.env_id, asdict(a), model, a.seed, n)
        write_atomic(path[:-4] + ".json", lambda f: json.dump(result, f, indent=2), "w")
        print(f"model saved to {path}", file=sys.stderr)


# Args fields added since runs were first written: the value that reproduces a run without one, or None where none
# does. ppgi_her.py's Q-term states M were --batch-size's N before --policy-batch-size (a config with her_k is its);
# ppgi.py and ppgi_cv.py have always had the flag, so theirs is never filled.
ADDED = dict(policy_batch_size=lambda cfg: cfg.get("batch_size") if "her_k" in cfg else None)


def with_added(cfg) -> dict:
    """A config or checkpoint written before some of Args' fields existed, with the values that reproduce it."""
    names, added = {f.name for f in fields(Args)}, {k: f(cfg) for k, f in ADDED.items()}
    return {k: v for k, v in added.items() if k in names and k not in cfg and v is not None} | cfg


def read_config(run_dir) -> dict:
    """A run folder's config.json, which must be a run of this script."""
    path = os.path.join(run_dir, "config.json")
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError), open(path) as f:  # missing, not a JSON dict
        cfg = json.load(f)
        if cfg["script"] == SCRIPT and "env_id" in cfg:
            return with_added(cfg)
    raise UsageError(f"{path} is missing or is not the config of a {SCRIPT} run")


def load_run(args: Args, given):
    """--resume RUN_DIR [--total-timesteps N]: its config and checkpoint, all checked first; a larger N extends it."""
    run_dir, extend = args.resume, "--total-timesteps" in given
    others = [g for g in given if g not in ("--resume", "--total-timesteps")]
    if others:
        own = "--resume continues a run with its own config.json (--total-timesteps may extend it)"
        raise UsageError(f"{own}; drop {others[0]}")
    if not os.path.isdir(run_dir):
        raise UsageError(f"no run folder {run_dir}")
    cfg, path, names = read_config(run_dir), os.path.join(run_dir, CHECKPOINT), [f.name for f in fields(Args)]
    missing = [k for k in names if k not in cfg]
    if missing:
        raise UsageError(f"{run_dir}/config.json has no {missing[0]}: it was written by another version of {SCRIPT}")
    if not os.path.isfile(path):
        raise UsageError(f"no checkpoint in {run_dir}: nothing to resume (see --checkpoint-every)")
    try:
        with open(path, "rb") as f:
            saved = pickle.load(f)  # a pickle (the locomotion envs' MjData too): load only checkpoints you trust
        script, theirs, progress_bytes = saved["script"], with_added(saved["config"]), saved["progress_bytes"]
    except Exception:
        raise UsageError(f"cannot read {path}: it is truncated or not a checkpoint") from None
    if script != SCRIPT:
        raise UsageError(f"{path} was written by {script}, not {SCRIPT}")
    k = next((k for k in names if k != "total_timesteps" and theirs.get(k) != cfg[k]), None)
    if k:
        why = f"its {k} is {theirs.get(k)!r}, config.json says {cfg[k]!r}"
        raise UsageError(f"{path} is another run's checkpoint: {why}")
    total = args.total_timesteps if extend else cfg["total_timesteps"]
    args = check_args(Args(**{k: cfg[k] for k in names} | dict(total_timesteps=total)))
    k = next((k for k in names if k != "total_timesteps" and getattr(args, k) != cfg[k]), None)
    if k:  # resolved again, a config gives itself back, unless a default has moved since: that would change the run
        moved = f"its {k} {cfg[k]!r} now resolves to {getattr(args, k)!r}"
        raise UsageError(f"{run_dir}/config.json was written by another version of {SCRIPT}: {moved}")
    progress = os.path.join(run_dir, "progress.csv")  # cut back to the checkpoint's rows on resume: they must be there
    if not os.path.isfile(progress) or os.path.getsize(progress) < progress_bytes:
        raise UsageError(f"{progress} is missing or shorter than its checkpoint: the rows it continues are lost")
    step, end = saved["global_step"], args.total_timesteps // steps_per_round(args) * steps_per_round(args)
    if step >= end:
        more = f"--total-timesteps {total} does not extend {run_dir}, which is at step {step} already"
        done = f"{run_dir} has finished ({step} steps); nothing to resume (a larger --total-timesteps extends it)"
        raise UsageError(more if extend else done)
    return args, run_dir, saved


def evaluate_saved(args: Args, given):
    """--eval-model PATH: the saved model of a run (its config.json beside it) evaluated with --seed."""
    ignored = [g for g in given if g not in ("--eval-model", "--seed", "--n-eval-episodes")]
    if ignored:
        own = "--eval-model uses its run's config.json (only --seed, --n-eval-episodes apply)"
        raise UsageError(f"{own}; drop {ignored[0]}")
    path, n = args.eval_model, args.n_eval_episodes
    check_seed(args.seed)
    if not os.path.isfile(path):
        raise UsageError(f"no saved model at {path}")
    if not n > 0:
        raise UsageError(f"--n-eval-episodes must be positive, got {n}")
    folder = os.path.dirname(os.path.abspath(path))  # the run folder, or its models/ (--keep-checkpoints)
    cfg = read_config(os.path.dirname(folder) if os.path.basename(folder) == "models" else folder)
    saved = {}  # the evaluation written at save time (model.json), if it used the same seed and episodes
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError), open(path[:-4] + ".json") as f:
        record = json.load(f)
        saved = record if (record["eval_seed"], record["n_eval_episodes"]) == (args.seed + EVAL_SEED_OFFSET, n) else {}
    env_id = resolve_env_id(cfg["env_id"])
    try:
        model = eqx.tree_deserialise_leaves(path, model_like(env_id, cfg))
    except Exception as e:  # a truncated or foreign file
        raise UsageError(f"cannot load {path}: {type(e).__name__}: {e}".splitlines()[0]) from None
    result = evaluate_model(env_id, cfg, model, args.seed, n)
    text = lambda r: " ".join(f"{k}={r[k]:.3f}" for k in result)
    print(f"{env_id} {path}: {text(result)} over {n} episodes" + (f" (at save time: {text(saved)})" if saved else ""))
    return result


def main():
    args = tyro.cli(Args, default=cli_defaults(sys.argv[1:]))
    given = [a.split("=")[0] for a in sys.argv[1:] if a.startswith("--")]  # the flags on the command line
    try:
        for flag in ("--eval-model", "--resume"):
            if flag in given and getattr(args, flag[2:].replace("-", "_")) is None:
                raise UsageError(f"{flag} needs a path (tyro reads None as no path)")
        if args.eval_model:
            return evaluate_saved(args, given)
        args, run_dir, saved = load_run(args, given) if args.resume else (check_args(args), None, None)
        with Run(args, run_dir, saved) as run:
            train(args, run)
    except (UsageError, Stopped) as e:
        failed = (f"error: {e}", 2) if isinstance(e, UsageError) else e.args
    except (MemoryError, jax.errors.JaxRuntimeError) as e:  # numpy's, or XLA's RESOURCE_EXHAUSTED: sizes too large
        if not isinstance(e, MemoryError) and "RESOURCE_EXHAUSTED" not in str(e):
            raise
        why = (str(e) or type(e).__name__).splitlines()[0]
        failed = (f"error: out of memory: {why} (--buffer-size and the batch sizes set this)", 2)
    else:
        failed = None
    finally:  # past the run, a signal in the exit's clean-up (env workers, JAX) ends the process at once, quietly
        for sig in SIGNALS:
            signal.signal(sig, exit_now)
    if failed:  # printed once the handlers above are in: a second Ctrl-C while it prints cannot raise
        print(f"{SCRIPT}: {failed[0]}", file=sys.stderr)
        sys.exit(failed[1])


if __name__ == "__main__":
    main()
