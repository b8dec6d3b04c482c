"""PPGI with the control variate on MuJoCo locomotion (thesis Sec. 5.2, Algorithm 2 with useCV, Eq. 35, 37).

Each epoch the Gaussian policy collects 4000 steps (D) into a replay buffer B, an off-policy critic Q_w is fitted
on B DDPG-style, and the policy follows

    (1 - nu) * PPO-clip(A_hat - A_w)  +  1 * mean_j Q_w(s_j, mu_theta(s_j))     (Eq. 36 with Eq. 35's CV)

with the control variate A_w(s, a) = Q_w(s, a) - E_e[Q_w(s, mu(s) + e sigma)] (Eq. 37): the critic's estimate of
the advantage leaves the PPO signal; the Q term adds it back to the mean network only (sigma is not in mu(s)).

Sections in Alg. 2's order, train() last, run plumbing below the fence. Usage: python ppgi_cv.py --env-id Ant-v5
"""

import atexit
import contextlib
import csv
import importlib.util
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
import mujoco
import numpy as np
import optax
import tyro
from jax import lax
from tensorboardX import SummaryWriter
from tqdm import tqdm


def unset(metavar, default):  # --help for a None default: what the run makes of it, not "None"
    return tyro.conf.arg(metavar=metavar, help_behavior_hint=f"(default: {default})")


@dataclass(frozen=True)  # hashable: the jitted kernels take it as a static argument
class Args:
    exp_name: str = "ppgi_cv"
    """the name of this experiment (part of the run folder's name)"""
    seed: int = 1
    """seed of the experiment (envs, sampling and network initialisation)"""
    env_id: str = "HalfCheetah-v5"
    """a flat-observation MuJoCo task: HalfCheetah, Ant, Hopper, Walker2d, Reacher, Inverted(Double)Pendulum, as -v5"""
    total_timesteps: int = 1_000_000
    """total environment steps of training (whole epochs: rounded down to a multiple of steps-per-epoch)"""
    num_envs: Annotated[int | None, unset("INT", "per CPU count")] = None
    """env processes stepped in parallel: the largest divisor of steps-per-epoch <= the CPU count"""
    save_model: bool = False
    """save policy and critic to the run folder (`model.eqx`) at the end"""
    eval_model: Annotated[str | None, unset("PATH", "none")] = None
    """path of a saved `model.eqx`: evaluate it (deterministic mean action) and exit without training"""
    resume: Annotated[str | None, unset("RUN_DIR", "none")] = None
    """folder of an interrupted run: continue it from its checkpoint, with that folder's config.json"""
    checkpoint_every: int = 25
    """epochs between checkpoints (about a minute of training); each replaces the last; 0: only when stopped"""
    keep_checkpoints: bool = False
    """also keep the policy and critic of every checkpoint as models/model_STEP.eqx (for plots over training)"""
    capture_video: bool = False
    """record the first episode of each evaluation to videos/ in the run folder (headless MuJoCo rendering)"""
    track: bool = False
    """log to Weights & Biases (`pip install wandb`), CleanRL-style: the TensorBoard scalars are synced"""
    wandb_project_name: str = "ppgi"
    """the W&B project"""
    wandb_entity: Annotated[str | None, unset("STR", "yours")] = None
    """the W&B team or user"""

    # Algorithm 2
    nu: float = 0.2
    """interpolation nu in [0, 1]: the PPO term's weight is 1 - nu; the Q term's is 1 with the CV (Alg. 2 line 16)"""
    nu_end: Annotated[float | None, unset("FLOAT", "none: nu stays")] = None
    """nu annealing (Sec. 6.3.5): if set, hold nu for nu-hold-epochs, then step it toward nu-end"""
    nu_hold_epochs: int = 100
    """annealing: epochs at the start value of nu"""
    nu_step: float = 0.2
    """annealing: size of each change of nu"""
    nu_step_every: int = 50
    """annealing: epochs between two changes of nu"""
    eta: Literal["random", "recent"] = "random"
    """how the policy's Q-term states are drawn from B (Alg. 2 line 20, Sec. 6.2.2): uniformly, or the newest M"""
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    steps_per_epoch: int = 4000
    """env steps in D per epoch (4 episodes x 1000 steps in the thesis), split over the envs"""
    buffer_size: int = 1_000_000
    """replay buffer capacity in transitions"""
    critic_iters: int = 1000
    """critic minibatch steps per epoch: App. A.3's 4000 over its 4 MPI workers (the original code divides them)"""
    batch_size: int = 256
    """off-policy batch N of each critic step: 4 workers x 64, the single-learner equivalent of those runs"""
    policy_batch_size: int = 4000
    """M: Q-term states from B, drawn afresh each policy step (Fig. 6 caption); --eta recent: the newest M, always"""
    critic_lr: float = 1e-3
    """Adam learning rate of the off-policy critic Q_w"""
    polyak: float = 0.999
    """target network w' <- rho w' + (1 - rho) w, after every critic step (DDPG-style; Alg. 2 line 11)"""
    mix: Literal["sum", "update"] = "sum"
    # `update` (not in the thesis): the step (1 - nu) Adam(grad PPO) + b Adam(grad Q), b = 1 (Alg. 2 line 16)
    """Eq. 36's two terms: `sum`, one loss and one Adam (the thesis); `update`, an Adam each, their steps mixed"""
    policy_lr: float = 3e-4
    """Adam learning rate of the policy"""
    pi_iters: int = 80
    """full-batch policy steps per epoch (thesis A.3)"""
    clip_coef: float = 0.2
    """PPO clip epsilon"""
    target_kl: float = 0.01
    """early-stop the policy steps when approx. KL > 1.5 x target-kl (spinningup's rule; only if nu < 1)"""
    vf_lr: float = 1e-3
    """Adam learning rate of the on-policy critic V_u"""
    v_iters: int = 80
    """full-batch V steps per epoch (thesis A.3)"""
    policy_std: float = math.exp(-0.5)
    """initial std (the original code's log-std -0.5), trained by the PPO term as there; Sec. 4.2 keeps it constant"""
    critic_width: int = 100
    """hidden units per layer of the off-policy critic Q_w (the thesis 100; DDPG+HER 256, TQC 512)"""
    critic_depth: int = 2
    """hidden layers of Q_w (the thesis 2; DDPG+HER and TQC 3)"""
    policy_width: int = 64
    """hidden units per layer of the policy's tanh mean network (the thesis 64; DDPG+HER 256, TQC 512)"""
    policy_depth: int = 2
    """hidden layers of the policy's mean network (the thesis 2; DDPG+HER and TQC 3)"""
    n_eval_episodes: int = 10
    """evaluation episodes with the deterministic mean action, at the end and every eval-every epochs"""
    eval_every: int = 10
    """epochs between two evaluations (0: only at the end)"""
    cv_samples: int = 1
    """draws e ~ N(0, I) for the expectation of Eq. 37 (Qbar), each an antithetic pair (e, -e): 2 critic calls"""
    cv_order: Literal["normalise-then-subtract", "subtract-then-normalise"] = "normalise-then-subtract"
    """l = A_hat - A_w: normalise A_hat over D, then subtract A_w (the thesis' code), or normalise the difference"""


NOTICES = []  # resolve_env_id's notices (an env id that runs as another), printed once the run starts


class UsageError(Exception): ...  # bad input: one line on stderr and exit code 2, with nothing written


# Range tables (checked first), and the update round of Alg. 2
POSITIVE = """total_timesteps steps_per_epoch buffer_size critic_iters batch_size policy_batch_size pi_iters v_iters
    n_eval_episodes nu_step_every num_envs critic_lr policy_lr vf_lr policy_std clip_coef target_kl nu_step
    critic_width critic_depth policy_width policy_depth cv_samples""".split()
NON_NEGATIVE = ["eval_every", "checkpoint_every", "nu_hold_epochs"]
FRACTIONS = ["nu", "nu_end", "gamma", "gae_lambda", "polyak"]
ROUND, steps_per_round = "epoch", lambda args: args.steps_per_epoch


def cli_defaults(argv) -> Args:
    """The defaults the command line starts from: the thesis' MuJoCo settings."""
    return Args()


def resolve_args(args: Args) -> Args:
    """The env id that runs, the number of envs and the checks that need them."""
    env_id, steps = resolve_env_id(args.env_id), args.steps_per_epoch
    num_envs = args.num_envs or max(d for d in range(1, min(steps, os.cpu_count() or 1) + 1) if steps % d == 0)
    epochs = args.total_timesteps // steps  # Sec. 6.3.5's schedule begins after nu-hold-epochs, if the run gets there
    held = f"nu is held {args.nu_hold_epochs} epochs, the run has {epochs}"
    for bad, msg in [
        (steps % num_envs, f"--steps-per-epoch ({steps}) must be a multiple of --num-envs ({num_envs})"),
        (args.total_timesteps < steps, f"--total-timesteps {args.total_timesteps} is below one epoch ({steps} steps)"),
        (args.buffer_size < steps, f"--buffer-size {args.buffer_size} must hold one epoch ({steps} transitions)"),
        (args.nu_end is not None and args.nu_hold_epochs >= epochs, f"--nu-end never takes effect: {held}"),
    ]:
        if bad:
            raise UsageError(msg)
    return replace(args, env_id=env_id, num_envs=num_envs)


# ---------------------------------------------------------------- the env
def resolve_env_id(env_id: str) -> str:
    """Map older versions of the thesis' tasks to -v5 (v2/v3 need mujoco-py, which does not install)."""
    m = re.fullmatch(r"(HalfCheetah|Ant|Hopper|Walker2d|Reacher|Inverted(?:Double)?Pendulum)-v(\d+)", env_id)
    if m and int(m.group(2)) < 5:
        NOTICES.append(f"notice: {env_id} runs as {m.group(1)}-v5 (the maintained MuJoCo-bindings version)")
        env_id = f"{m.group(1)}-v5"
    if env_id.startswith(("Fetch", "HandManipulate", "HandReach")):
        raise UsageError(f"{env_id} is a goal task; use ppgi_her.py for goal tasks (hindsight PPGI)")
    module = env_id.split(":")[0] + ":" if ":" in env_id else ""  # gymnasium's "module:Env-v0": your own env
    try:
        with warnings.catch_warnings():  # gymnasium's "Using Hopper-v5" for a bare name, which is refused below
            warnings.simplefilter("ignore")
            env = gym.make(env_id)  # imports `module`, which registers the env
            spec = gym.spec(env_id[len(module) :])
    except gym.error.Error as e:
        raise UsageError(f"unknown env id {env_id!r}: {e}") from None
    except ImportError as e:
        raise UsageError(f"cannot import the module of {env_id!r}: {e}") from None
    env.close()  # its spaces stay readable
    space, box = env.observation_space, gym.spaces.Box
    if isinstance(space, gym.spaces.Dict):
        raise UsageError(f"{env_id} has dict (goal) observations; use ppgi_her.py for goal tasks")
    if not (isinstance(space, box) and len(space.shape) == 1 and isinstance(env.action_space, box)):
        raise UsageError(f"{env_id} needs a flat Box observation and a Box action space")
    if not isinstance(getattr(env.unwrapped, "data", None), mujoco.MjData):  # what Resumable checkpoints
        raise UsageError(f"{env_id} is not a MuJoCo env: this script's checkpoints hold MuJoCo's simulator state")
    return module + spec.id  # the module stays: a resumed run or --eval-model imports it again


SIGNALS, VIDEO_SIZE = (signal.SIGINT, signal.SIGTERM), 240  # pixels: CPU rendering costs ~25 ms a frame at 240
EVAL_SEED_OFFSET = 10_000  # evaluation's envs are seeded seed + 10_000, training's seed + i: no episode in common


class Resumable(gym.Wrapper):
    """An env whose whole state (MjData, time-limit counter, RNG) reads and writes as `state`: resumed bit for bit."""

    @property
    def state(self):  # MjData as its pickle: an unpickled MjData leaks a copy of its MjModel; only a resume loads one
        u, elapsed = self.env.unwrapped, self.env.get_wrapper_attr("_elapsed_steps")
        return dict(data=pickle.dumps(u.data), elapsed=elapsed, rng=u.np_random.bit_generator.state)

    @state.setter
    def state(self, s):
        data = s["data"] if isinstance(s["data"], mujoco.MjData) else pickle.loads(s["data"])  # older: an MjData
        mujoco.mj_copyData(self.env.unwrapped.data, self.env.unwrapped.model, data)
        self.env.set_wrapper_attr("_elapsed_steps", s["elapsed"])
        self.env.unwrapped.np_random.bit_generator.state = s["rng"]


def make_env(env_id: str, render=False):
    kw = dict(render_mode="rgb_array", width=VIDEO_SIZE, height=VIDEO_SIZE) if render else {}
    return lambda: Resumable(gym.make(env_id, **kw))  # Resumable: checkpoints hold the env's whole state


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


# ---------------------------------------------------------------- networks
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
    """Off-policy critic Q_w(s, a): a ReLU MLP, 100x100 by default (the thesis)."""

    net: eqx.nn.MLP

    def __init__(self, in_dim, act_dim, key, width=100, depth=2):
        self.net = eqx.nn.MLP(in_dim + act_dim, "scalar", width, depth, activation=jax.nn.relu, key=key)

    def __call__(self, x, a):
        return jax.vmap(self.net)(jnp.concatenate([x, a], -1))


class Value(eqx.Module):
    """On-policy critic V_u(s): 64x64 tanh."""

    net: eqx.nn.MLP

    def __init__(self, in_dim, key):
        self.net = eqx.nn.MLP(in_dim, "scalar", 64, 2, activation=jax.nn.tanh, key=key)

    def __call__(self, x):
        return jax.vmap(self.net)(x)


def build_models(obs_dim, act_dim, policy_std, key, critic_size=(100, 2), policy_size=(64, 2)):
    ka, kc, kv = jax.random.split(key, 3)
    actor = Actor(obs_dim, act_dim, policy_std, ka, *policy_size)
    return actor, Critic(obs_dim, act_dim, kc, *critic_size), Value(obs_dim, kv)


# ---------------------------------------------------------------- rollouts (Alg. 2 line 8) and evaluation
class Rollout(NamedTuple):
    """D, time-major [S, N, ...] for S vector steps of N envs."""

    obs: np.ndarray
    action: np.ndarray  # the sample a ~ pi, stored in B (Alg. 2 lines 8-9); the env gets clip(a)
    reward: np.ndarray
    next_obs: np.ndarray  # the final observation where an episode ended (never the reset observation)
    terminated: np.ndarray
    done: np.ndarray  # terminated or truncated: the GAE recursion stops here


def collect(envs, policy, obs, S, ep_ret, ep_len):
    """S vector steps from `obs`; SAME_STEP autoreset: no stored transition crosses a reset. Returns D, the next obs
    and the (return, length) of finished episodes; ep_ret / ep_len carry the running episodes across epochs."""
    n, obs_dim = obs.shape
    act_dim, low, high = envs.single_action_space.shape[0], envs.single_action_space.low, envs.single_action_space.high
    f32 = lambda *shape: np.zeros((S, n, *shape), np.float32)
    d, finished = Rollout(f32(obs_dim), f32(act_dim), f32(), f32(obs_dim), f32(), f32()), []
    for t in range(S):
        obs = obs.astype(np.float32)  # float64 -> float32 at the boundary
        d.obs[t], d.action[t] = obs, policy(obs)
        obs, rew, term, trunc, info = envs.step(np.clip(d.action[t], low, high))
        d.reward[t], d.terminated[t], d.done[t], d.next_obs[t] = rew, term, term | trunc, obs
        ep_ret += rew
        ep_len += 1
        for i in np.flatnonzero(term | trunc):
            d.next_obs[t, i] = info["final_obs"][i]
            finished.append((float(ep_ret[i]), int(ep_len[i])))
            ep_ret[i], ep_len[i] = 0.0, 0
    return d, obs.astype(np.float32), finished


def host_mean(actor):
    """The mean network's forward in numpy, for acting on the host: ~20 us a call against 150-300 us jitted."""
    layers = [(np.asarray(layer.weight), np.asarray(layer.bias)) for layer in actor.mean.layers]

    def mean(x):
        for i, (weight, bias) in enumerate(layers):
            x = x @ weight.T + bias
            x = np.tanh(x) if i < len(layers) - 1 else x  # the Actor's tanh hidden layers, linear output
        return x

    return mean


def make_policy(actor, rng, deterministic=False):
    """Behaviour policy on the host: one mean forward per vector step for all envs, the noise from numpy."""
    mean, std = host_mean(actor), np.exp(np.asarray(actor.log_std))
    if deterministic:
        return mean
    return lambda obs: mean(obs) + std * rng.standard_normal((len(obs), len(std))).astype(np.float32)


def evaluate(env, actor, n_episodes, frames=None):
    """Mean return and length of n episodes of the deterministic mean action; `frames` gets the first one's frames."""
    mean, episodes, low, high = host_mean(actor), [], env.action_space.low, env.action_space.high
    for i in range(n_episodes):
        o, _ = env.reset()
        done, ret, length = False, 0.0, 0
        while not done:
            if frames is not None and i == 0:
                frames.append(env.render())
            o, r, term, trunc, _ = env.step(np.clip(mean(o[None].astype(np.float32))[0], low, high))
            done, ret, length = term or trunc, ret + float(r), length + 1
        episodes.append((ret, length))
    returns, lengths = zip(*episodes)
    return dict(episodic_return=float(np.mean(returns)), episodic_length=float(np.mean(lengths)))


def model_like(env_id, config):
    """What --save-model writes: policy and critic, shaped for env_id (to load a saved model into)."""
    with make_env(env_id)() as env:
        obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    size = lambda net, w, d: (config.get(f"{net}_width", w), config.get(f"{net}_depth", d))  # older: the thesis'
    return build_models(obs_dim, act_dim, 1.0, jax.random.PRNGKey(0), size("critic", 100, 2), size("policy", 64, 2))[:2]


def evaluate_model(env_id, config, model, seed, n_episodes):
    """What --save-model records and --eval-model repeats: `seed`'s evaluation episodes (config: unused here)."""
    with make_env(env_id)() as env:
        env.reset(seed=seed + EVAL_SEED_OFFSET)
        return evaluate(env, model[0], n_episodes)


# ---------------------------------------------------------------- replay buffer B, kept on the device
class Transition(NamedTuple):
    obs: jax.Array
    action: jax.Array  # the sampled a ~ pi (the env saw clip(a)): Q_w is fitted around mu, where Eq. 36 asks it
    reward: jax.Array
    next_obs: jax.Array  # the true next state, the final observation where an episode ended
    terminated: jax.Array  # 1 only for a true terminal state: no bootstrap in the Q target


class Buffer(NamedTuple):
    data: Transition  # fixed capacity, so the kernels that read it never recompile
    ptr: jax.Array
    size: jax.Array


def buffer_init(capacity, obs_dim, act_dim) -> Buffer:
    z = lambda *shape: jnp.zeros((capacity, *shape), jnp.float32)
    return Buffer(Transition(z(obs_dim), z(act_dim), z(), z(obs_dim), z()), jnp.int32(0), jnp.int32(0))


@eqx.filter_jit(donate="all")
def buffer_add(buf: Buffer, batch: Transition) -> Buffer:
    """Alg. 2 line 9: B = B u D, in place (donated), overwriting the oldest transitions when full."""
    capacity, n = buf.data.reward.shape[0], batch.reward.shape[0]
    idx = (buf.ptr + jnp.arange(n)) % capacity
    data = jax.tree.map(lambda d, x: d.at[idx].set(x), buf.data, batch)
    return Buffer(data, (buf.ptr + n) % capacity, jnp.minimum(buf.size + n, capacity))


def filled(buf: Buffer) -> Buffer:
    """The transitions B holds: what a checkpoint keeps of it."""
    return buf._replace(data=jax.tree.map(lambda x: x[: int(buf.size)], buf.data))


def sample_indices(key, buf: Buffer, n, recent=False):
    """eta = random: n indices uniform over the filled part of B; eta = recent: the newest n transitions."""
    if recent:  # while B holds fewer than n, all it holds, each as often (within one) as the others
        return (buf.ptr - jnp.minimum(n, buf.size) + jnp.arange(n) % jnp.minimum(n, buf.size)) % len(buf.data.reward)
    return jax.random.randint(key, (n,), 0, buf.size)


# ---------------------------------------------------------------- critic Q_w (Alg. 2 lines 10-11)
def q_target(critic_target, actor, mb: Transition, gamma):
    """Alg. 2 line 10 as written: y = r + gamma (1 - terminated) Q_w'(s', mu_theta_k(s')) with the CURRENT
    policy mean, no target actor. A truncated transition bootstraps; only a true terminal does not."""
    return mb.reward + gamma * (1 - mb.terminated) * critic_target(mb.next_obs, actor(mb.next_obs))


@eqx.filter_jit
def critic_phase(critic, critic_target, opt_state, actor, buf: Buffer, key, args: Args):
    """Alg. 2 lines 10-11: critic_iters Adam steps on uniform minibatches from B, each then a Polyak update (DDPG)."""
    params, static = eqx.partition(critic, eqx.is_array)
    opt, polyak = optax.adam(args.critic_lr), args.polyak

    def step(carry, k):
        (params, target, opt_state), idx = carry, sample_indices(k, buf, args.batch_size)  # N transitions from B
        mb = jax.tree.map(lambda d: d[idx], buf.data)
        y = lax.stop_gradient(q_target(eqx.combine(target, static), actor, mb, args.gamma))
        td_loss = lambda c: jnp.mean((c(mb.obs, mb.action) - y) ** 2)  # Eq. 27
        loss, grads = eqx.filter_value_and_grad(td_loss)(eqx.combine(params, static))
        updates, opt_state = opt.update(grads, opt_state, params)
        params = eqx.apply_updates(params, updates)
        target = jax.tree.map(lambda t, w: polyak * t + (1 - polyak) * w, target, params)  # Alg. 2 line 11
        return (params, target, opt_state), (loss, y.mean(), y.max())

    init = (params, eqx.filter(critic_target, eqx.is_array), opt_state)
    (params, target, opt_state), (loss, y_mean, y_max) = lax.scan(step, init, jax.random.split(key, args.critic_iters))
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


def normalised(x):
    return (x - x.mean()) / (x.std() + 1e-8)


@eqx.filter_jit
def advantages(value, d, gamma, lam, normalise=True):
    """GAE over D (time-major [S, N] per env; the epoch's last step bootstraps as a truncation), with the
    advantages normalised over the batch if `normalise`. Returns flat [S*N] advantages and returns-to-go."""
    S, N = d.reward.shape
    v, nv = (value(x.reshape(S * N, -1)).reshape(S, N) for x in (d.obs, d.next_obs))
    adv, ret = gae(d.reward, v, nv, d.terminated, d.done.at[-1].set(1.0), gamma, lam)  # the epoch ends as a truncation
    return (normalised(adv) if normalise else adv).reshape(-1), ret.reshape(-1)


# ---------------------------------------------------------------- learning signals (Alg. 2 lines 13-19, Eq. 37)
def cv_learning_signal(adv, a_w, normalised_first):
    """Alg. 2 lines 13-19: l = A_hat - A_w. By default, the thesis' MuJoCo code (ipg_ppo), what its figures measured:
    A_hat normalised over D (by `advantages`), then A_w (reward units) subtracted, so Eq. 35's cancellation against the
    Q term holds only up to A_hat's scale. The other order normalises the difference."""
    return adv - a_w if normalised_first else normalised(adv - a_w)


def q_bar(critic, actor, obs, key, n_samples):
    """Eq. 37: Qbar(s) = E_{e~N(0,I)}[Q_w(s, mu(s) + e sigma)], over n_samples antithetic pairs (e, -e): exact
    for the part of Q_w odd in e (a linear critic's); for the part even in e, a pair is worth one draw, not two."""
    mu, sigma = actor(obs), jnp.exp(actor.log_std)
    eps = jax.random.normal(key, (n_samples, *mu.shape))
    return jnp.mean(jax.vmap(lambda e: (critic(obs, mu + e * sigma) + critic(obs, mu - e * sigma)) / 2)(eps), 0)


@eqx.filter_jit
def control_variate(critic, actor, obs, action, key, n_samples):
    """Alg. 2 lines 14-15: A_w = Q_w(s, a) - Qbar(s), a constant of the policy update (no gradient flows
    through it). `action` is the unclipped sample, drawn from the same Gaussian Qbar averages over, so that
    E_{a~pi}[A_w] = 0; Q_w sees actions beyond the bounds only as far as that Gaussian reaches."""
    return lax.stop_gradient(critic(obs, action) - q_bar(critic, actor, obs, key, n_samples))


# ---------------------------------------------------------------- policy (Alg. 2 lines 20-21, Eq. 36 with Eq. 35's CV)
class OnPolicyBatch(NamedTuple):
    """D flattened to [steps, ...]: obs, the unclipped sampled action, the learning signal."""

    obs: jax.Array
    action: jax.Array
    learning_signal: jax.Array  # Alg. 2 lines 13-19: A_hat - A_w with the control variate


def ppo_loss(actor, x, a, logp_old, learning_signal, nu, clip_coef):
    """Eq. 36's first term as a loss, -PPO-clip(l), and its diagnostics."""
    logp = actor.log_prob(x, a)
    # nu = 1 has no PPO term: its log-ratio is masked, else exp overflows and 0 * inf is NaN in every gradient.
    # The clamp keeps exp finite for nu < 1 too; a ratio past e^+-20 loses its gradient (far past any KL-stopped step).
    ratio = jnp.exp(jnp.clip(jnp.where(nu < 1, logp - logp_old, 0.0), -20.0, 20.0))
    clipped = jnp.clip(ratio, 1 - clip_coef, 1 + clip_coef)
    ppo = jnp.mean(jnp.minimum(ratio * learning_signal, clipped * learning_signal))
    aux = dict(approx_kl=jnp.mean(logp_old - logp), clipfrac=jnp.mean(jnp.abs(ratio - 1) > clip_coef))
    return -ppo, aux | dict(ppo_objective=ppo)


def q_loss(actor, critic, xq):
    """Eq. 36's second term as a loss, -mean_j Q_w(s_j, mu_theta(s_j)). Q_w is not differentiated (only `actor`
    is), and the Q term reaches the mean network only: log-std does not enter mu."""
    q = jnp.mean(critic(xq, actor(xq)))
    return -q, dict(q_objective=q)


def policy_loss(actor, critic, x, a, logp_old, learning_signal, xq, nu, b, clip_coef):
    """Eq. 36 as one loss (--mix sum): -(1 - nu) * PPO-clip(l) - b * mean_j Q_w(s_j, mu_theta(s_j))."""
    ppo, aux = ppo_loss(actor, x, a, logp_old, learning_signal, nu, clip_coef)
    q, q_aux = q_loss(actor, critic, xq)
    return (1 - nu) * ppo + b * q, aux | q_aux


def q_term_states(buf: Buffer, key, args: Args):
    """Alg. 2 line 20: M states from B for the Q term, drawn by eta (uniformly, or the newest M)."""
    return buf.data.obs[sample_indices(key, buf, args.policy_batch_size, args.eta == "recent")]


def mixed_update(opt, opt_state, params, g_ppo, g_q, nu, b):
    """--mix update: each term of Eq. 36 its own Adam, their steps mixed by its weights. Adam's normalisation of the
    summed gradient would give the larger term the step, whatever nu says; so each takes the step its weight gives it,
    (1 - nu) PPO's and b = 1 the Q term's (Alg. 2 line 16). Returns the step and the two Adam states."""
    u_ppo, s_ppo = opt.update(g_ppo, opt_state[0], params)
    u_q, s_q = opt.update(g_q, opt_state[1], params)
    # a term of weight 0 keeps its Adam state: nu annealed down from 1 starts PPO's Adam afresh, not from moments
    # decayed by the hold's zero gradients (and a bias correction long gone)
    keep = lambda w, new, old: jax.tree.map(lambda n, o: jnp.where(w > 0, n, o), new, old)
    s_ppo, s_q = keep(1 - nu, s_ppo, opt_state[0]), keep(b, s_q, opt_state[1])
    return jax.tree.map(lambda u, v: (1 - nu) * u + b * v, u_ppo, u_q), (s_ppo, s_q)


@eqx.filter_jit
def policy_phase(actor, opt_state, critic, data: OnPolicyBatch, buf: Buffer, key, nu, b, args: Args):
    """Alg. 2 lines 20-21: pi_iters full-batch Adam steps on Eq. 36, M states from B per step by eta (random: a fresh
    draw each step; recent: the newest M, the same each step). Early stop when approx. KL > 1.5 x target (if nu < 1)."""
    logp_old = lax.stop_gradient(actor.log_prob(data.obs, data.action))
    params, static = eqx.partition(actor, eqx.is_array)
    opt, grad = optax.adam(args.policy_lr), lambda f: eqx.filter_value_and_grad(f, has_aux=True)
    ppo_args = (data.obs, data.action, logp_old, data.learning_signal, nu, args.clip_coef)

    def summed(actor, xq, params, opt_state):  # --mix sum, Eq. 36 as written: one loss, one Adam
        (loss, aux), grads = grad(policy_loss)(actor, critic, *ppo_args[:4], xq, nu, b, args.clip_coef)
        return loss, aux, opt.update(grads, opt_state, params)

    def mixed(actor, xq, params, opt_state):  # --mix update
        (ppo, aux), g_ppo = grad(ppo_loss)(actor, *ppo_args)
        (q, q_aux), g_q = grad(q_loss)(actor, critic, xq)
        return (1 - nu) * ppo + b * q, aux | q_aux, mixed_update(opt, opt_state, params, g_ppo, g_q, nu, b)

    update = summed if args.mix == "sum" else mixed

    def step(carry, k):
        params, opt_state, stopped = carry
        actor, xq = eqx.combine(params, static), q_term_states(buf, k, args)
        loss, aux, (updates, new_state) = update(actor, xq, params, opt_state)
        stopped = stopped | ((aux["approx_kl"] > 1.5 * args.target_kl) & (nu < 1))
        new = (eqx.apply_updates(params, updates), new_state)
        params, opt_state = jax.tree.map(lambda old, new: jnp.where(stopped, old, new), (params, opt_state), new)
        return (params, opt_state, stopped), (loss, aux, ~stopped)

    def step_or_skip(carry, k):  # once the KL stop has halted the update, a step moves nothing: skip its compute
        skipped = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(step, carry, k)[1])
        return lax.cond(carry[2], lambda carry, _: (carry, skipped), step, carry, k)

    keys = jax.random.split(key, args.pi_iters)
    (params, opt_state, _), (loss, aux, active) = lax.scan(step_or_skip, (params, opt_state, jnp.array(False)), keys)
    n = active.sum()
    stats = {k: jnp.sum(v * active) / jnp.maximum(n, 1) for k, v in aux.items()}
    actor = eqx.combine(params, static)  # approx_kl: KL(pi_theta_k || pi_theta) of the policy the phase returns
    stats |= dict(approx_kl=ppo_loss(actor, *ppo_args)[1]["approx_kl"], policy_loss=loss[0], pi_iters=n)
    return actor, opt_state, stats


@eqx.filter_jit
def grad_norms(actor, critic, data: OnPolicyBatch, buf: Buffer, key, nu, args: Args):
    """Which term of Eq. 36 drives the policy: the norm of each term's gradient on the mean network at theta_k,
    the Q term's on the policy phase's first draw of M states. A kernel of its own: computed inside policy_phase,
    they change how XLA compiles the phase's steps, and the curve moves in its last bits (measured with --mix sum)."""
    ppo_args = (data.obs, data.action, actor.log_prob(data.obs, data.action), data.learning_signal, nu, args.clip_coef)
    xq = q_term_states(buf, jax.random.split(key, args.pi_iters)[0], args)
    g_ppo, _ = eqx.filter_grad(ppo_loss, has_aux=True)(actor, *ppo_args)
    g_q, _ = eqx.filter_grad(q_loss, has_aux=True)(actor, critic, xq)
    mean_norm = lambda g: optax.tree.norm(eqx.filter(g.mean, eqx.is_array))  # the mean network's part
    return dict(grad_norm_ppo=mean_norm(g_ppo), grad_norm_q=mean_norm(g_q))


# ---------------------------------------------------------------- on-policy critic V_u (Alg. 2 line 22, Eq. 32)
@eqx.filter_jit
def value_phase(value, opt_state, obs, returns, args: Args):
    """v_iters full-batch steps of MSE to the discounted returns-to-go; the loss returned is the first step's."""
    params, static = eqx.partition(value, eqx.is_array)
    opt, loss_fn = optax.adam(args.vf_lr), eqx.filter_value_and_grad(lambda v: jnp.mean((v(obs) - returns) ** 2))

    def step(carry, _):
        params, opt_state = carry
        loss, grads = loss_fn(eqx.combine(params, static))
        updates, opt_state = opt.update(grads, opt_state, params)
        return (eqx.apply_updates(params, updates), opt_state), loss

    (params, opt_state), losses = lax.scan(step, (params, opt_state), None, length=args.v_iters)
    return eqx.combine(params, static), opt_state, losses[0]


# ---------------------------------------------------------------- training (Algorithm 2)
class Learner(NamedTuple):
    """Everything Alg. 2 learns: with B, the RNGs and the envs' states, what a checkpoint holds."""

    actor: Actor
    critic: Critic
    critic_target: Critic
    value: Value
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    value_opt: optax.OptState
    key: jax.Array  # the kernels' draws: minibatches, Q-term states and Qbar's noise e (Eq. 37)


def nu_at(epoch, args) -> float:
    """Sec. 6.3.5 annealing: hold nu for nu_hold_epochs, then move it by nu_step every nu_step_every epochs."""
    if args.nu_end is None or epoch < args.nu_hold_epochs:
        return args.nu
    k = (epoch - args.nu_hold_epochs) // args.nu_step_every + 1
    if args.nu_end < args.nu:
        return max(args.nu_end, args.nu - k * args.nu_step)
    return min(args.nu_end, args.nu + k * args.nu_step)


def train(args: Args, run):
    """Algorithm 2; `run` (below the fence) keeps the logs and checkpoints."""
    S, num_epochs = args.steps_per_epoch // args.num_envs, args.total_timesteps // args.steps_per_epoch
    # SAME_STEP autoreset: the final obs of an episode comes in info["final_obs"]. The env processes fork first.
    envs, obs = make_vector_env(args.env_id, args.num_envs, args.seed, gym.vector.AutoresetMode.SAME_STEP)
    eval_env = make_env(args.env_id, render=args.capture_video)()
    eval_env.reset(seed=args.seed + EVAL_SEED_OFFSET)
    obs_dim, act_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
    rng = np.random.default_rng(args.seed)
    key, model_key = jax.random.split(jax.random.PRNGKey(args.seed))
    sizes = (args.critic_width, args.critic_depth), (args.policy_width, args.policy_depth)
    actor, critic, value = build_models(obs_dim, act_dim, args.policy_std, model_key, *sizes)
    init = lambda lr, net: optax.adam(lr).init(eqx.filter(net, eqx.is_array))  # the kernels' Adam states
    actor_opt = init(args.policy_lr, actor) if args.mix == "sum" else (init(args.policy_lr, actor),) * 2  # a term each
    opts = actor_opt, init(args.critic_lr, critic), init(args.vf_lr, value)
    L = Learner(actor, critic, critic, value, *opts, key)  # the target critic starts as Q_w
    buf = run.allocate(buffer_init, args.buffer_size, obs_dim, act_dim)  # allocated in full: it never grows
    mib = sum(x.nbytes for x in buf.data) / 2**20
    print(f"replay buffer: {mib:.1f} MiB for {args.buffer_size} transitions", file=sys.stderr)
    start, ep_ret, ep_len = 0, np.zeros(args.num_envs), np.zeros(args.num_envs, np.int64)
    restored = run.begin(num_epochs * args.steps_per_epoch, (L, buf))
    if restored:
        (L, buf), host = restored
        envs.set_attr("state", host["envs"])
        eval_env.state, rng.bit_generator.state = host["eval_env"], host["rng"]
        obs, ep_ret, ep_len, start = (host[k] for k in ("obs", "ep_ret", "ep_len", "epoch"))
    flat = lambda x: x.reshape(S * args.num_envs, *x.shape[2:])  # [S, N, ...] -> [S*N, ...]

    for epoch in range(start, num_epochs):
        global_step, nu, clock = (epoch + 1) * args.steps_per_epoch, nu_at(epoch, args), [time.time()]
        # Alg. 2 line 8: D, steps_per_epoch steps of the stochastic policy pi_theta_k
        d, obs, finished = collect(envs, make_policy(L.actor, rng), obs, S, ep_ret, ep_len)
        clock.append(time.time())

        # Alg. 2 line 9: B = B u D
        buf = buffer_add(buf, Transition(*map(flat, (d.obs, d.action, d.reward, d.next_obs, d.terminated))))
        # Alg. 2 lines 10-11: critic_iters steps on minibatches from B, Polyak after each
        key, kq, kp, kc = jax.random.split(L.key, 4)
        critic, target, opt, qstats = critic_phase(L.critic, L.critic_target, L.critic_opt, L.actor, buf, kq, args)
        L = L._replace(critic=critic, critic_target=target, critic_opt=opt, key=key)
        clock.append(time.time())

        # Alg. 2 line 12: GAE on D with V_u; lines 13-19: the learning signal l = A_hat - A_w, b = 1
        first = args.cv_order == "normalise-then-subtract"
        adv, ret = advantages(L.value, d, args.gamma, args.gae_lambda, normalise=first)
        a_w = control_variate(L.critic, L.actor, flat(d.obs), flat(d.action), kc, args.cv_samples)
        data = OnPolicyBatch(flat(d.obs), flat(d.action), cv_learning_signal(adv, a_w, first))
        # Alg. 2 lines 20-21: pi_iters steps on Eq. 36, each with M states from B drawn by eta (fresh, or the newest M)
        nu_j = jnp.asarray(nu, jnp.float32)  # an array, not a static value: annealing never recompiles
        b = jnp.float32(1.0)  # with the control variate the Q term's weight is 1 (Alg. 2 line 16)
        gnorms = grad_norms(L.actor, L.critic, data, buf, kp, nu_j, args)  # at theta_k
        actor, opt, pstats = policy_phase(L.actor, L.actor_opt, L.critic, data, buf, kp, nu_j, b, args)
        L = L._replace(actor=actor, actor_opt=opt)
        clock.append(time.time())

        # Alg. 2 line 22: V_u on the returns-to-go of D
        value, opt, v_loss = value_phase(L.value, L.value_opt, data.obs, ret, args)
        L = L._replace(value=value, value_opt=opt)
        clock.append(time.time())

        # Bookkeeping: the NaN guard, an evaluation every eval_every epochs, the logs, a checkpoint when due
        stats = qstats | dict(cv_abs_mean=jnp.abs(a_w).mean(), value_loss=v_loss) | gnorms | pstats
        losses = {f"losses/{k}": float(v) for k, v in stats.items()}
        run.check_finite(global_step, {"observations": d.next_obs, "rewards": d.reward} | losses | L._asdict())
        is_eval = epoch == num_epochs - 1 or (args.eval_every and (epoch + 1) % args.eval_every == 0)
        frames = [] if is_eval and args.capture_video else None
        ev = evaluate(eval_env, L.actor, args.n_eval_episodes, frames) if is_eval else {}
        run.save_video(frames, global_step, eval_env.metadata["render_fps"])
        returns, lengths = (np.mean(x) for x in zip(*finished)) if finished else ("", "")  # of the episodes that ended
        row = dict(global_step=global_step, epoch=epoch) | {"charts/nu": nu, "charts/episodes": len(finished)} | losses
        row |= {"charts/episodic_return": returns, "eval/episodic_return": ev.get("episodic_return", "")}
        row |= {"charts/episodic_length": lengths, "charts/policy_std": np.exp(np.asarray(L.actor.log_std)).mean()}
        mu, box = host_mean(L.actor)(data.obs), envs.single_action_space  # where a runaway shows first
        row |= {"charts/mu_abs_mean": abs(mu).mean(), "charts/mu_out_of_box": np.mean((mu < box.low) | (mu > box.high))}
        run.log(row | dict(zip(["time/rollout", "time/critic", "time/policy", "time/value"], np.diff(clock))))
        host = dict(epoch=epoch + 1, rng=rng.bit_generator.state, obs=obs, ep_ret=ep_ret, ep_len=ep_len)
        envs_state = lambda: dict(envs=envs.get_attr("state"), eval_env=eval_env.state)
        snapshot = lambda: ((L, filled(buf)), host | envs_state(), (L.actor, L.critic))
        run.end_round(global_step, epoch, True, snapshot)

    if args.save_model:
        run.save_model((L.actor, L.critic))
    envs.close()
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
