"""PPGI with the control variate on MuJoCo locomotion (thesis Sec. 5.2, Algorithm 2 with useCV, Eq. 35, 37).

Each epoch the Gaussian policy collects 4000 steps (D), stores them in a replay buffer B, an off-policy critic
Q_w is fitted on B DDPG-style (one critic step per env step), and the policy follows

    (1 - nu) * PPO-clip(A_hat - A_w)  +  1 * mean_j Q_w(s_j, mu_theta(s_j))              (Eq. 35)

with the control variate A_w(s, a) = Q_w(s, a) - E_e[Q_w(s, mu(s) + e sigma)] (Eq. 37): the critic's estimate
of the advantage is taken out of the PPO signal and added back, analytically in the mean, by the Q term.

The file, top to bottom: Args; the env; the networks; rollouts (Alg. 2 line 8) and evaluation; the replay
buffer (line 9); the updates in Alg. 2's order: critic (lines 10-11), advantages (12), learning signals (13-19),
policy (20-21), V (22); train(). Below the fence line: the run plumbing (run folder, logs, checkpoints,
signals, input checks, --eval-model), the same in all three scripts.

Usage: python ppgi_cv.py --env-id Ant-v5
"""

import atexit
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
from typing import Literal, NamedTuple, Optional

import equinox as eqx
import gymnasium as gym
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import optax
import tyro
from tensorboardX import SummaryWriter
from tqdm import tqdm


@dataclass
class Args:
    exp_name: str = "ppgi_cv"
    """the name of this experiment (part of the run folder's name)"""
    seed: int = 1
    """seed of the experiment (envs, sampling and network initialisation)"""
    env_id: str = "HalfCheetah-v5"
    """a flat-observation MuJoCo task: HalfCheetah, Ant, Hopper, Walker2d, Reacher, InvertedPendulum,
    InvertedDoublePendulum (older versions run as -v5)"""
    total_timesteps: int = 1_000_000
    """total environment steps of training (whole epochs: rounded down to a multiple of steps-per-epoch)"""
    num_envs: Optional[int] = None
    """env processes stepped in parallel; default: the largest divisor of steps-per-epoch <= CPU count"""
    save_model: bool = False
    """save policy and critic to the run folder (`model.eqx`) at the end"""
    eval_model: Optional[str] = None
    """path of a saved `model.eqx`: evaluate it (deterministic mean action) and exit without training"""
    resume: Optional[str] = None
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
    wandb_entity: Optional[str] = None
    """the W&B team or user; default: yours"""

    # Algorithm 2
    nu: float = 0.2
    """interpolation nu in [0, 1]: the PPO term's weight is 1 - nu; the Q term's is 1 with the CV (Alg. 2 line 16)"""
    nu_end: Optional[float] = None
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
    critic_iters: int = 4000
    """critic minibatch steps per epoch: one per env step, as IPG's authors did (Sec. 5.2.1)"""
    batch_size: int = 64
    """off-policy batch N of each critic step"""
    policy_batch_size: int = 4000
    """M: states drawn from B for the policy's Q term, afresh each policy step (Fig. 6 caption)"""
    critic_lr: float = 1e-3
    """Adam learning rate of the off-policy critic Q_w"""
    polyak: float = 0.999
    """target network w' <- rho w' + (1 - rho) w, after every critic step (DDPG-style; Alg. 2 line 11)"""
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
    """initial std of the Gaussian policy (the original MuJoCo code's log-std -0.5)"""
    n_eval_episodes: int = 10
    """evaluation episodes with the deterministic mean action, at the end and every eval-every epochs"""
    eval_every: int = 10
    """epochs between two evaluations (0: only at the end)"""
    cv_samples: int = 1
    """draws e ~ N(0, I) for the expectation of Eq. 37 (Qbar), each an antithetic pair (e, -e): 2 critic calls"""


POSITIVE = (  # range tables, checked before anything else
    "total_timesteps steps_per_epoch buffer_size critic_iters batch_size policy_batch_size pi_iters v_iters"
    " n_eval_episodes nu_step_every num_envs critic_lr policy_lr vf_lr policy_std clip_coef target_kl nu_step cv_samples"
).split()
NON_NEGATIVE = ("eval_every", "checkpoint_every")
FRACTIONS = ("nu", "nu_end", "gamma", "gae_lambda", "polyak")
ROUND = "epoch"  # one update round of Alg. 2


def steps_per_round(args: Args) -> int:
    return args.steps_per_epoch


def resolve_args(args: Args) -> Args:
    """The env id that runs, the number of envs and the checks that need them."""
    env_id = resolve_env_id(args.env_id)
    S = args.steps_per_epoch
    num_envs = args.num_envs or max(d for d in range(1, min(S, os.cpu_count() or 1) + 1) if S % d == 0)
    for ok, msg in (
        (S % num_envs == 0, f"--steps-per-epoch ({S}) must be a multiple of --num-envs ({num_envs})"),
        (
            args.total_timesteps >= S,
            f"--total-timesteps {args.total_timesteps} is below one epoch; the minimum is steps-per-epoch = {S}",
        ),
        (args.buffer_size >= S, f"--buffer-size {args.buffer_size} must hold one epoch ({S} transitions)"),
    ):
        if not ok:
            raise UsageError(msg)
    return replace(args, env_id=env_id, num_envs=num_envs)


# ---------------------------------------------------------------- the env
LOCOMOTION_TASKS = ("HalfCheetah", "Ant", "Hopper", "Walker2d", "Reacher", "InvertedPendulum", "InvertedDoublePendulum")


def resolve_env_id(env_id: str) -> str:
    """Map older versions of the thesis' tasks to -v5 (v2/v3 need mujoco-py, which does not install)."""
    m = re.fullmatch(r"(\w+)-v(\d+)", env_id)
    if m and m.group(1) in LOCOMOTION_TASKS and int(m.group(2)) < 5:
        new = f"{m.group(1)}-v5"
        print(f"notice: {env_id} runs as {new} (the maintained MuJoCo-bindings version)", file=sys.stderr)
        env_id = new
    if env_id.startswith(("Fetch", "HandManipulate", "HandReach")):
        raise UsageError(f"{env_id} is a goal task; use ppgi_her.py for goal tasks (hindsight PPGI)")
    module = env_id.split(":")[0] + ":" if ":" in env_id else ""  # gymnasium's "module:Env-v0": your own env
    try:
        env = gym.make(env_id)  # imports `module`, which registers the env
        spec = gym.spec(env_id[len(module) :])
    except gym.error.Error as e:
        raise UsageError(f"unknown env id {env_id!r}: {e}") from None
    except ImportError as e:
        raise UsageError(f"cannot import the module of {env_id!r}: {e}") from None
    flat = isinstance(env.observation_space, gym.spaces.Box) and len(env.observation_space.shape) == 1
    continuous = isinstance(env.action_space, gym.spaces.Box)
    env.close()
    if isinstance(env.observation_space, gym.spaces.Dict):
        raise UsageError(f"{env_id} has dict (goal) observations; use ppgi_her.py for goal tasks")
    if not (flat and continuous):
        raise UsageError(f"{env_id} needs a flat Box observation and a Box action space")
    return module + spec.id  # the module stays: a resumed run or --eval-model imports it again


class Resumable(gym.Wrapper):
    """An env whose whole state reads and writes as `state`: MuJoCo's MjData (positions, velocities, warm start,
    derived quantities), the time-limit counter and the env's RNG, so that a resumed run continues bit for bit.
    Vector envs reach it with get_attr / set_attr."""

    @property
    def state(self):
        u = self.env.unwrapped
        return dict(
            data=u.data, elapsed=self.env.get_wrapper_attr("_elapsed_steps"), rng=u.np_random.bit_generator.state
        )

    @state.setter
    def state(self, s):
        u = self.env.unwrapped
        mujoco.mj_copyData(u.data, u.model, s["data"])
        self.env.set_wrapper_attr("_elapsed_steps", s["elapsed"])
        u.np_random.bit_generator.state = s["rng"]


VIDEO_SIZE = 240  # pixels; CPU rendering (EGL on Mesa) costs ~25 ms a frame at this size, ~100 ms at 480


def make_env(env_id: str, render=False):
    def thunk():
        kw = dict(render_mode="rgb_array", width=VIDEO_SIZE, height=VIDEO_SIZE) if render else {}
        return Resumable(gym.make(env_id, **kw))

    return thunk


# ---------------------------------------------------------------- networks
class Actor(eqx.Module):
    """Gaussian policy: 64x64 tanh mean network and a state-independent trainable log-std."""

    mean: eqx.nn.MLP
    log_std: jax.Array

    def __init__(self, in_dim, act_dim, std, key):
        self.mean = eqx.nn.MLP(in_dim, act_dim, 64, 2, activation=jax.nn.tanh, key=key)
        self.log_std = jnp.full(act_dim, math.log(std), jnp.float32)

    def __call__(self, x):
        return jax.vmap(self.mean)(x)


class Critic(eqx.Module):
    """Off-policy critic Q_w(s, a): 100x100 ReLU."""

    net: eqx.nn.MLP

    def __init__(self, in_dim, act_dim, key):
        self.net = eqx.nn.MLP(in_dim + act_dim, "scalar", 100, 2, activation=jax.nn.relu, key=key)

    def __call__(self, x, a):
        return jax.vmap(self.net)(jnp.concatenate([x, a], -1))


class Value(eqx.Module):
    """On-policy critic V_u(s): 64x64 tanh."""

    net: eqx.nn.MLP

    def __init__(self, in_dim, key):
        self.net = eqx.nn.MLP(in_dim, "scalar", 64, 2, activation=jax.nn.tanh, key=key)

    def __call__(self, x):
        return jax.vmap(self.net)(x)


def build_models(obs_dim, act_dim, policy_std, key):
    ka, kc, kv = jax.random.split(key, 3)
    return Actor(obs_dim, act_dim, policy_std, ka), Critic(obs_dim, act_dim, kc), Value(obs_dim, kv)


def log_prob(actor, x, a):
    mu, log_std = actor(x), actor.log_std
    return jnp.sum(-0.5 * ((a - mu) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * math.log(2 * math.pi), -1)


# ---------------------------------------------------------------- rollouts (Alg. 2 line 8) and evaluation
class Rollout(NamedTuple):
    """D, time-major [S, N, ...] for S vector steps of N envs."""

    obs: np.ndarray
    action: np.ndarray  # the sample, for the PPO ratio
    action_exec: np.ndarray  # clip(sample, low, high), sent to the env and stored in B
    reward: np.ndarray
    next_obs: np.ndarray  # the final observation where an episode ended (never the reset observation)
    terminated: np.ndarray
    done: np.ndarray  # terminated or truncated: the GAE recursion stops here


def collect(envs, policy, obs, S, ep_ret, ep_len):
    """S vector steps from `obs`. The envs reset in the same step an episode ends (SAME_STEP autoreset), so no
    stored transition crosses a reset. Returns D, the next obs and the (return, length) of finished episodes;
    ep_ret / ep_len carry the running episodes across epochs."""
    n, obs_dim = obs.shape
    act_dim, low, high = envs.single_action_space.shape[0], envs.single_action_space.low, envs.single_action_space.high
    f32 = lambda *shape: np.zeros((S, n, *shape), np.float32)  # noqa: E731
    d, finished = Rollout(f32(obs_dim), f32(act_dim), f32(act_dim), f32(), f32(obs_dim), f32(), f32()), []
    for t in range(S):
        d.obs[t] = obs
        a = policy(obs)
        d.action[t], d.action_exec[t] = a, np.clip(a, low, high)
        obs, rew, term, trunc, info = envs.step(d.action_exec[t])
        obs = obs.astype(np.float32)  # float64 -> float32 at the boundary
        d.reward[t], d.terminated[t], d.done[t] = rew, term, term | trunc
        d.next_obs[t] = obs
        ep_ret += rew
        ep_len += 1
        for i in np.flatnonzero(term | trunc):
            d.next_obs[t, i] = info["final_obs"][i]
            finished.append((float(ep_ret[i]), int(ep_len[i])))
            ep_ret[i], ep_len[i] = 0.0, 0
    return d, obs, finished


def host_mean(actor):
    """The mean network's forward in numpy, for acting on the host. One call per vector step costs about
    20 us against 150-300 us for a jitted call (measured on 2 cores); the envs wait for it at every step."""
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

    def policy(obs):
        mu = mean(obs)
        return mu if deterministic else mu + std * rng.standard_normal(mu.shape).astype(np.float32)

    return policy


def evaluate(env, actor, n_episodes, frames=None):
    """Mean return and length of n episodes with the deterministic mean action, on an env of its own. With a
    `frames` list, the first episode's rendered frames are appended to it."""
    policy, returns, lengths = make_policy(actor, None, deterministic=True), [], []
    low, high = env.action_space.low, env.action_space.high
    for i in range(n_episodes):
        o, _ = env.reset()
        done, ret, length = False, 0.0, 0
        while not done:
            if frames is not None and i == 0:
                frames.append(env.render())
            o, r, term, trunc, _ = env.step(np.clip(policy(o[None].astype(np.float32))[0], low, high))
            done, ret, length = term or trunc, ret + float(r), length + 1
        returns.append(ret)
        lengths.append(length)
    return dict(episodic_return=float(np.mean(returns)), episodic_length=float(np.mean(lengths)))


def model_like(env_id):
    """What --save-model writes: policy and critic, shaped for env_id (to load a saved model into)."""
    env = make_env(env_id)()
    actor, critic, _ = build_models(
        env.observation_space.shape[0], env.action_space.shape[0], 1.0, jax.random.PRNGKey(0)
    )
    env.close()
    return actor, critic


def evaluate_model(env_id, model, seed, n_episodes):
    """A saved model's evaluation on an env of its own seeded `seed`: --save-model records it, --eval-model repeats it."""
    env = make_env(env_id)()
    env.reset(seed=seed)
    result = evaluate(env, model[0], n_episodes)
    env.close()
    return result


# ---------------------------------------------------------------- replay buffer B, kept on the device
class Transition(NamedTuple):
    obs: jax.Array
    action: jax.Array  # the executed action clip(a, low, high): what the env saw, what Q_w is fitted on
    reward: jax.Array
    next_obs: jax.Array  # the true next state, the final observation where an episode ended
    terminated: jax.Array  # 1 only for a true terminal state: no bootstrap in the Q target


class Buffer(NamedTuple):
    data: Transition  # fixed capacity, so the kernels that read it never recompile
    ptr: jax.Array
    size: jax.Array


def buffer_init(capacity, obs_dim, act_dim) -> Buffer:
    z = lambda *shape: jnp.zeros((capacity, *shape), jnp.float32)  # noqa: E731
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
    capacity = buf.data.reward.shape[0]
    if recent:
        return (buf.ptr - jnp.minimum(n, buf.size) + jnp.arange(n) % jnp.minimum(n, buf.size)) % capacity
    return jax.random.randint(key, (n,), 0, buf.size)


# ---------------------------------------------------------------- critic Q_w (Alg. 2 lines 10-11)
def tree_where(cond, a, b):
    return jax.tree.map(lambda x, y: jnp.where(cond, x, y), a, b)


def q_loss(critic, x, a, y):
    return jnp.mean((critic(x, a) - y) ** 2)  # Eq. 27


def q_target(critic_target, actor, mb: Transition, gamma):
    """Alg. 2 line 10 as written: y = r + gamma (1 - terminated) Q_w'(s', mu_theta_k(s')) with the CURRENT
    policy mean, no target actor. A truncated transition bootstraps; only a true terminal does not."""
    return mb.reward + gamma * (1 - mb.terminated) * critic_target(mb.next_obs, actor(mb.next_obs))


@eqx.filter_jit
def critic_phase(critic, critic_target, opt_state, actor, buf: Buffer, key, iters, batch_size, gamma, polyak, opt):
    """Alg. 2 lines 10-11: `iters` Adam steps on minibatches drawn uniformly from B, with a Polyak update of
    the target after every step (DDPG-style)."""
    params, static = eqx.partition(critic, eqx.is_array)

    def step(carry, k):
        params, target, opt_state = carry
        mb = jax.tree.map(lambda d: d[sample_indices(k, buf, batch_size)], buf.data)
        y = q_target(eqx.combine(target, static), actor, mb, gamma)
        loss, grads = eqx.filter_value_and_grad(q_loss)(
            eqx.combine(params, static), mb.obs, mb.action, jax.lax.stop_gradient(y)
        )
        updates, opt_state = opt.update(grads, opt_state, params)
        params = eqx.apply_updates(params, updates)
        target = jax.tree.map(lambda t, w: polyak * t + (1 - polyak) * w, target, params)  # Alg. 2 line 11
        return (params, target, opt_state), loss

    init = (params, eqx.filter(critic_target, eqx.is_array), opt_state)
    (params, target, opt_state), losses = jax.lax.scan(step, init, jax.random.split(key, iters))
    return eqx.combine(params, static), eqx.combine(target, static), opt_state, losses.mean()


# ---------------------------------------------------------------- advantages (Alg. 2 line 12, Eq. 32)
def gae(rewards, values, next_values, terminated, dones, gamma, lam):
    """Time-major [T, B]. next_values[t] = V(s_{t+1}) of the true next state, so a truncated step bootstraps
    with V(s_T) of the final observation; a terminated one does not. Returns (advantages, returns-to-go)."""

    def step(carry, x):
        adv_next, ret_next = carry
        r, v, nv, term, done = x
        delta = r + gamma * (1 - term) * nv - v
        adv = delta + gamma * lam * (1 - done) * adv_next
        ret = r + gamma * (1 - term) * jnp.where(done, nv, ret_next)
        return (adv, ret), (adv, ret)

    init = (jnp.zeros_like(rewards[0]), jnp.zeros_like(rewards[0]))
    _, (adv, ret) = jax.lax.scan(step, init, (rewards, values, next_values, terminated, dones), reverse=True)
    return adv, ret


@eqx.filter_jit
def advantages(value, d, gamma, lam):
    """GAE over D (time-major [S, N] per env; the epoch's last step bootstraps as a truncation), with the
    advantages normalised over the batch. Returns flat [S*N] advantages and returns-to-go."""
    S, N = d.reward.shape
    v = value(d.obs.reshape(S * N, -1)).reshape(S, N)
    nv = value(d.next_obs.reshape(S * N, -1)).reshape(S, N)
    dones = d.done.at[-1].set(1.0)  # the batch ends mid-episode: bootstrap there with V(s')
    adv, ret = gae(d.reward, v, nv, d.terminated, dones, gamma, lam)
    return ((adv - adv.mean()) / (adv.std() + 1e-8)).reshape(-1), ret.reshape(-1)


# ---------------------------------------------------------------- learning signals (Alg. 2 lines 13-19, Eq. 37)
def q_bar(critic, actor, obs, key, n_samples):
    """Eq. 37: Qbar(s) = E_{e~N(0,I)}[Q_w(s, mu(s) + e sigma)], over n_samples antithetic pairs (e, -e): exact
    for a critic linear in the action, and lower variance than 2 n_samples independent draws."""
    mu, sigma = actor(obs), jnp.exp(actor.log_std)
    eps = jax.random.normal(key, (n_samples, *mu.shape))
    return jnp.mean(jax.vmap(lambda e: (critic(obs, mu + e * sigma) + critic(obs, mu - e * sigma)) / 2)(eps), 0)


@eqx.filter_jit
def control_variate(critic, actor, obs, action, key, n_samples):
    """Alg. 2 lines 14-15: A_w = Q_w(s, a) - Qbar(s), a constant of the policy update (no gradient flows
    through it). `action` is the unclipped sample, drawn from the same Gaussian Qbar averages over, so that
    E_{a~pi}[A_w] = 0; Q_w sees actions beyond the bounds only as far as that Gaussian reaches."""
    return jax.lax.stop_gradient(critic(obs, action) - q_bar(critic, actor, obs, key, n_samples))


# ---------------------------------------------------------------- policy (Alg. 2 lines 20-21, Eq. 35)
class OnPolicyBatch(NamedTuple):
    """D flattened to [steps, ...]: obs, the unclipped sampled action, the learning signal."""

    obs: jax.Array
    action: jax.Array
    learning_signal: jax.Array  # Alg. 2 lines 13-19: A_hat - A_w with the control variate


def policy_loss(actor, critic, x, a, logp_old, learning_signal, xq, nu, b, clip_coef):
    """Eq. 36: -(1 - nu) * PPO-clip(l) - b * mean_j Q_w(s_j, mu_theta(s_j)). Q_w is not differentiated
    (only `actor` is), and the Q term reaches the mean network only: log-std does not enter mu."""
    logp = log_prob(actor, x, a)
    ratio = jnp.exp(logp - logp_old)
    clipped = jnp.clip(ratio, 1 - clip_coef, 1 + clip_coef)
    ppo = jnp.mean(jnp.minimum(ratio * learning_signal, clipped * learning_signal))
    q = jnp.mean(critic(xq, actor(xq)))
    aux = dict(
        approx_kl=jnp.mean(logp_old - logp),
        clipfrac=jnp.mean(jnp.abs(ratio - 1) > clip_coef),
        ppo_objective=ppo,
        q_objective=q,
    )
    return -(1 - nu) * ppo - b * q, aux


@eqx.filter_jit
def policy_phase(
    actor, opt_state, critic, data: OnPolicyBatch, buf: Buffer, key, nu, b, iters, m, recent, clip_coef, target_kl, opt
):
    """Alg. 2 lines 20-21: `iters` full-batch Adam steps, a fresh draw of M states from B per step by eta.
    Early stop when approx. KL > 1.5 x target (only if nu < 1)."""
    logp_old = jax.lax.stop_gradient(log_prob(actor, data.obs, data.action))
    params, static = eqx.partition(actor, eqx.is_array)

    def step(carry, k):
        params, opt_state, stopped = carry
        xq = buf.data.obs[sample_indices(k, buf, m, recent)]
        (loss, aux), grads = eqx.filter_value_and_grad(policy_loss, has_aux=True)(
            eqx.combine(params, static),
            critic,
            data.obs,
            data.action,
            logp_old,
            data.learning_signal,
            xq,
            nu,
            b,
            clip_coef,
        )
        stopped = stopped | ((aux["approx_kl"] > 1.5 * target_kl) & (nu < 1))
        updates, new_opt_state = opt.update(grads, opt_state, params)
        params, opt_state = tree_where(
            stopped, (params, opt_state), (eqx.apply_updates(params, updates), new_opt_state)
        )
        return (params, opt_state, stopped), (loss, aux, ~stopped)

    init = (params, opt_state, jnp.array(False))
    (params, opt_state, _), (loss, aux, active) = jax.lax.scan(step, init, jax.random.split(key, iters))
    n = active.sum()
    stats = {k: jnp.sum(v * active) / jnp.maximum(n, 1) for k, v in aux.items()}
    stats |= dict(approx_kl=aux["approx_kl"][jnp.minimum(n, len(active) - 1)], policy_loss=loss[0], pi_iters=n)
    return eqx.combine(params, static), opt_state, stats  # approx_kl: the KL that stopped the loop


# ---------------------------------------------------------------- on-policy critic V_u (Alg. 2 line 22, Eq. 32)
@eqx.filter_jit
def value_phase(value, opt_state, obs, returns, iters, opt):
    """`iters` full-batch steps of MSE to the discounted returns-to-go."""
    params, static = eqx.partition(value, eqx.is_array)

    def step(carry, _):
        params, opt_state = carry
        loss, grads = eqx.filter_value_and_grad(lambda v: jnp.mean((v(obs) - returns) ** 2))(
            eqx.combine(params, static)
        )
        updates, opt_state = opt.update(grads, opt_state, params)
        return (eqx.apply_updates(params, updates), opt_state), loss

    (params, opt_state), losses = jax.lax.scan(step, (params, opt_state), None, length=iters)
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
    key: jax.Array  # the kernels' draws: minibatches and Q-term states


def nu_at(epoch, args) -> float:
    """Sec. 6.3.5 annealing: hold nu for nu_hold_epochs, then move it by nu_step every nu_step_every epochs."""
    if args.nu_end is None or epoch < args.nu_hold_epochs:
        return args.nu
    k = (epoch - args.nu_hold_epochs) // args.nu_step_every + 1
    return (
        max(args.nu_end, args.nu - k * args.nu_step)
        if args.nu_end < args.nu
        else min(args.nu_end, args.nu + k * args.nu_step)
    )


def train(args: Args, run):
    """Algorithm 2; `run` (below the fence) keeps the logs and checkpoints."""
    S, num_epochs = args.steps_per_epoch // args.num_envs, args.total_timesteps // args.steps_per_epoch
    # SAME_STEP autoreset: the final obs of an episode comes in info["final_obs"]. The env processes fork first.
    envs, obs = make_vector_env(args.env_id, args.num_envs, args.seed, gym.vector.AutoresetMode.SAME_STEP)
    obs = obs.astype(np.float32)
    eval_env = make_env(args.env_id, render=args.capture_video)()
    eval_env.reset(seed=args.seed + 10_000)
    obs_dim, act_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
    rng = np.random.default_rng(args.seed)
    key, model_key = jax.random.split(jax.random.PRNGKey(args.seed))
    actor, critic, value = build_models(obs_dim, act_dim, args.policy_std, model_key)
    pi_opt, q_opt, v_opt = optax.adam(args.policy_lr), optax.adam(args.critic_lr), optax.adam(args.vf_lr)
    opt_init = lambda opt, net: opt.init(eqx.filter(net, eqx.is_array))  # noqa: E731
    L = Learner(
        actor, critic, critic, value, opt_init(pi_opt, actor), opt_init(q_opt, critic), opt_init(v_opt, value), key
    )  # the target critic starts as Q_w
    buf = buffer_init(args.buffer_size, obs_dim, act_dim)  # allocated in full: it never grows
    print(
        f"replay buffer: {sum(x.nbytes for x in buf.data) / 2**20:.1f} MiB for {args.buffer_size} transitions",
        file=sys.stderr,
    )
    ep_ret, ep_len = np.zeros(args.num_envs), np.zeros(args.num_envs, np.int64)
    start, last_return = 0, float("nan")
    restored = run.begin(num_epochs * args.steps_per_epoch, (L, buf))
    if restored:
        (L, buf), host = restored
        envs.set_attr("state", host["envs"])
        eval_env.state = host["eval_env"]
        rng.bit_generator.state = host["rng"]
        obs, ep_ret, ep_len, start, last_return = (host[k] for k in ("obs", "ep_ret", "ep_len", "epoch", "last_return"))
    flat = lambda x: x.reshape(S * args.num_envs, *x.shape[2:])  # noqa: E731 - [S, N, ...] -> [S*N, ...]

    for epoch in range(start, num_epochs):
        global_step, nu = (epoch + 1) * args.steps_per_epoch, nu_at(epoch, args)
        # Alg. 2 line 8: D, steps_per_epoch steps of the stochastic policy pi_theta_k
        t0 = time.time()
        d, obs, finished = collect(envs, make_policy(L.actor, rng), obs, S, ep_ret, ep_len)
        t_rollout = time.time() - t0

        # Alg. 2 line 9: B = B u D
        buf = buffer_add(
            buf, Transition(flat(d.obs), flat(d.action_exec), flat(d.reward), flat(d.next_obs), flat(d.terminated))
        )
        # Alg. 2 lines 10-11: critic_iters steps on minibatches from B, Polyak after each
        t0 = time.time()
        key, kq, kp, kc = jax.random.split(L.key, 4)
        critic, critic_target, critic_opt, qf_loss = critic_phase(
            L.critic,
            L.critic_target,
            L.critic_opt,
            L.actor,
            buf,
            kq,
            args.critic_iters,
            args.batch_size,
            args.gamma,
            args.polyak,
            q_opt,
        )
        L = L._replace(critic=critic, critic_target=critic_target, critic_opt=critic_opt, key=key)
        t_critic = time.time() - t0

        # Alg. 2 line 12: GAE on D with V_u
        t0 = time.time()
        adv, ret = advantages(L.value, d, args.gamma, args.gae_lambda)
        # Alg. 2 lines 13-19: l = A_hat - A_w, b = 1. A_hat is normalised over D, then A_w (reward units) is
        # subtracted: the two are in different units, so Eq. 35's cancellation against the Q term is approximate.
        a_w = control_variate(L.critic, L.actor, flat(d.obs), flat(d.action), kc, args.cv_samples)
        data = OnPolicyBatch(flat(d.obs), flat(d.action), adv - a_w)
        # Alg. 2 lines 20-21: pi_iters steps on Eq. 36, each with M fresh states from B drawn by eta
        nu_j = jnp.asarray(nu, jnp.float32)  # an array, not a static value: annealing never recompiles
        actor, actor_opt, pstats = policy_phase(
            L.actor,
            L.actor_opt,
            L.critic,
            data,
            buf,
            kp,
            nu_j,
            jnp.float32(1.0),
            args.pi_iters,
            args.policy_batch_size,
            args.eta == "recent",
            args.clip_coef,
            args.target_kl,
            pi_opt,
        )
        L = L._replace(actor=actor, actor_opt=actor_opt)
        t_policy = time.time() - t0

        # Alg. 2 line 22: V_u on the returns-to-go of D
        t0 = time.time()
        value, value_opt, v_loss = value_phase(L.value, L.value_opt, data.obs, ret, args.v_iters, v_opt)
        L = L._replace(value=value, value_opt=value_opt)
        t_value = time.time() - t0

        # bookkeeping: the NaN guard, evaluation every eval_every epochs, the logs, checkpoints
        losses = {"qf_loss": float(qf_loss), "cv_abs_mean": float(jnp.abs(a_w).mean()), "value_loss": float(v_loss)}
        losses |= {k: float(v) for k, v in pstats.items()}
        run.check_finite(
            global_step,
            {
                "observations": d.next_obs,
                "rewards": d.reward,
                "critic loss": losses["qf_loss"],
                "policy loss": losses["policy_loss"],
                "value loss": losses["value_loss"],
                "critic parameters": L.critic,
                "policy parameters": L.actor,
                "value parameters": L.value,
            },
        )
        is_eval = epoch == num_epochs - 1 or (args.eval_every and (epoch + 1) % args.eval_every == 0)
        frames = [] if is_eval and args.capture_video else None
        ev = evaluate(eval_env, L.actor, args.n_eval_episodes, frames) if is_eval else {}
        run.save_video(frames, global_step, eval_env.metadata["render_fps"])
        last_return = float(np.mean([r for r, _ in finished])) if finished else last_return
        run.log(
            {
                "global_step": global_step,
                "epoch": epoch,
                "charts/nu": nu,
                "charts/episodic_return": last_return if finished else "",
                "charts/episodic_length": float(np.mean([n for _, n in finished])) if finished else "",
                "charts/episodes": len(finished),
                "eval/episodic_return": ev.get("episodic_return", ""),
            }
            | {f"losses/{k}": v for k, v in losses.items()}
            | {
                "charts/policy_std": float(np.exp(np.asarray(L.actor.log_std)).mean()),
                "time/rollout": t_rollout,
                "time/critic": t_critic,
                "time/policy": t_policy,
                "time/value": t_value,
            }
        )
        host = lambda: dict(
            epoch=epoch + 1,
            last_return=last_return,
            rng=rng.bit_generator.state,
            obs=obs,
            ep_ret=ep_ret,  # noqa: E731
            ep_len=ep_len,
            envs=envs.get_attr("state"),
            eval_env=eval_env.state,
        )
        run.end_round(global_step, epoch, True, lambda: ((L, filled(buf)), host(), (L.actor, L.critic)))

    if args.save_model:
        run.save_model((L.actor, L.critic))
    envs.close()
    eval_env.close()


# ---- run plumbing: nothing below this line changes what is learned ----
# The same text in ppgi.py, ppgi_cv.py and ppgi_her.py. It reaches the algorithm only through Args, the range
# tables (POSITIVE, NON_NEGATIVE, FRACTIONS), ROUND, steps_per_round, resolve_env_id, resolve_args, make_env,
# model_like, evaluate_model and train.
SCRIPT = os.path.basename(__file__)  # a renamed copy reports its own name
CHECKPOINT = "checkpoint.ckpt"
SIGNALS = (signal.SIGINT, signal.SIGTERM)
SHOWN = ("charts/episodic_return", "charts/success_rate", "eval/episodic_return", "eval/success_rate", "charts/nu")


class UsageError(Exception):
    """Bad input: one line on stderr and exit code 2, with nothing written."""


class Stopped(Exception):
    """The run stopped before its end (a signal, or NaN/inf): one line on stderr and exit with `code`."""

    def __init__(self, msg, code):
        super().__init__(msg)
        self.code = code


def check_args(args: Args) -> Args:
    """The range tables, the script's own checks and defaults (resolve_args), then what the extras need."""
    tables = (
        (POSITIVE, lambda v: v > 0, "positive"),
        (NON_NEGATIVE, lambda v: v >= 0, ">= 0"),
        (FRACTIONS, lambda v: 0 <= v <= 1, "in [0, 1]"),
    )
    for names, ok, what in tables:
        for name in names:
            v = getattr(args, name)
            if v is not None and not ok(v):
                raise UsageError(f"--{name.replace('_', '-')} must be {what}, got {v}")
    args = resolve_args(args)
    if args.capture_video:
        render_check(args.env_id)
    if args.track and importlib.util.find_spec("wandb") is None:
        raise UsageError("--track needs Weights & Biases: pip install wandb")
    return args


def render_check(env_id):
    """Render one frame and load the mp4 encoder in a forked child: an EGL context made in this process would
    hang the env processes forked after it."""
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless: EGL (a GPU, or Mesa's CPU renderer); or osmesa
    ctx = multiprocessing.get_context("fork")
    ours, theirs = ctx.Pipe()

    def child():
        try:
            env = make_env(env_id, render=True)()
            env.reset(seed=0)
            env.render()
            env.close()
            import imageio_ffmpeg  # noqa: F401, PLC0415 - writes the mp4 files

            theirs.send("")
        except Exception as e:
            theirs.send(f"{type(e).__name__}: {e}".splitlines()[0])

    proc = ctx.Process(target=child)
    proc.start()
    proc.join()
    err = ours.recv() if ours.poll() else f"the check died with exit code {proc.exitcode}"
    if err:
        raise UsageError(f"--capture-video cannot render or encode (MUJOCO_GL={os.environ['MUJOCO_GL']}): {err}")


def make_vector_env(env_id, num_envs, seed, autoreset_mode, render=False):
    """num_envs envs (one: in this process, more: one process each), env i seeded seed + i. The env processes
    ignore SIGINT/SIGTERM, which reach the whole process group: this process alone decides when to stop."""
    fns = [make_env(env_id, render) for _ in range(num_envs)]
    handlers = [signal.signal(sig, signal.SIG_IGN) for sig in SIGNALS]
    envs = (
        gym.vector.SyncVectorEnv(fns, autoreset_mode=autoreset_mode)
        if num_envs == 1
        else gym.vector.AsyncVectorEnv(fns, autoreset_mode=autoreset_mode, context="fork")
    )
    for sig, h in zip(SIGNALS, handlers):
        signal.signal(sig, h)
    atexit.register(envs.close)  # on every way out: multiprocessing's own exit would SIGTERM them, and wait
    obs, _ = envs.reset(seed=seed)
    return envs, obs


def write_atomic(path, write, mode="wb"):
    """Written beside, fsynced and renamed: a kill at any moment leaves the old file or the new one, never half."""
    with open(f"{path}.tmp", mode) as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(f"{path}.tmp", path)


def save_json(path, obj):
    write_atomic(path, lambda f: json.dump(obj, f, indent=2), "w")


def save_model(path, model):
    write_atomic(path, lambda f: eqx.tree_serialise_leaves(f, model))


def put_arrays(arrays, like):
    """A checkpoint's arrays in the structure of `like` (a replay buffer's were saved to its filled rows)."""
    leaves, static = eqx.partition(like, eqx.is_array_like)
    flat, treedef = jax.tree.flatten(leaves)

    def fits(a, x):
        shape = np.shape(x)
        return a.dtype == np.asarray(x).dtype and (
            a.shape == shape or (a.ndim > 0 and a.shape[1:] == shape[1:] and len(a) <= shape[0])
        )

    def put(a, x):
        if a.shape != np.shape(x):
            a = np.concatenate([a, np.zeros((len(x) - len(a), *a.shape[1:]), a.dtype)])
        return jnp.asarray(a) if isinstance(x, jax.Array) else a if isinstance(x, np.ndarray) else a.item()

    if len(arrays) != len(flat) or not all(map(fits, arrays, flat)):
        raise UsageError("the checkpoint's arrays do not fit this run's networks and buffer")
    return eqx.combine(jax.tree.unflatten(treedef, list(map(put, arrays, flat))), static)


class Run:
    """A run folder (config.json, progress.csv, TensorBoard events, checkpoint, models/, videos/), the progress
    bar, SIGINT/SIGTERM and the NaN guard. train() calls begin, check_finite, save_video, log, end_round and
    save_model."""

    def __init__(self, args: Args, run_dir=None, saved=None):
        self.args, self.saved, self.signum = args, saved, None
        self.writer = self.csv = self.bar = self.previous = self.wandb = None
        if run_dir is None:
            name = f"{args.env_id.split(':')[-1]}__{args.exp_name}__{args.seed}__{int(time.time())}"  # no module:
            run_dir = os.path.join("runs", name)
            try:
                os.makedirs(run_dir)
                save_json(
                    os.path.join(run_dir, "config.json"),
                    asdict(args) | dict(script=SCRIPT, steps_per_round=steps_per_round(args)),
                )
            except OSError as e:
                raise UsageError(f"cannot create run folder {run_dir}: {e.strerror}") from None
        self.dir, self.path = run_dir, os.path.join(run_dir, CHECKPOINT)
        self.step = saved["global_step"] if saved else 0
        self.ckpt_step = saved["global_step"] if saved else None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.previous:
            for sig, h in self.previous.items():
                signal.signal(sig, h)
        for x in (self.bar, self.writer, self.csv):
            if x is not None:
                x.close()
        if self.wandb is not None:
            self.wandb.finish()

    def begin(self, total_steps, like):
        """Open the logs and the progress bar and take over SIGINT/SIGTERM. Resuming, return the checkpoint's
        (tree shaped like `like`, host state) and cut progress.csv back to the checkpoint; else None."""
        a, s, self.total = self.args, self.saved, total_steps
        restored = (put_arrays(s["arrays"], like), s["host"]) if s else None
        csv_path = os.path.join(self.dir, "progress.csv")
        if s:
            os.truncate(csv_path, s["progress_bytes"])  # rows logged after the checkpoint are redone, identically
        if a.track:
            import wandb  # noqa: PLC0415 - optional: checked in check_args

            name, self.wandb = os.path.basename(self.dir), wandb
            wandb.init(
                project=a.wandb_project_name,
                entity=a.wandb_entity,
                sync_tensorboard=True,
                config=asdict(a),
                name=name,
                id=name,
                resume="allow",
                save_code=True,
            )
        self.writer = SummaryWriter(self.dir, purge_step=self.step + 1 if s else None)  # drop events past it
        if not s:
            self.writer.add_text(
                "hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in asdict(a).items())
            )
        self.csv = open(csv_path, "a" if s else "w", newline="")
        self.columns = s["columns"] if s else None
        self.rows = csv.DictWriter(self.csv, self.columns) if s else None
        n = steps_per_round(a)
        print(
            f"{a.env_id}: {total_steps // n} {ROUND}s x {n} steps, {a.num_envs} envs, nu={a.nu}, run folder "
            f"{self.dir}" + (f", resumed at step {self.step}" if s else ""),
            file=sys.stderr,
        )
        self.bar = tqdm(
            total=total_steps, initial=self.step, unit="step", disable=not sys.stderr.isatty(), dynamic_ncols=True
        )
        self.previous = {sig: signal.signal(sig, self.on_signal) for sig in SIGNALS}
        self.start = time.time() - (s["elapsed"] if s else 0.0)
        return restored

    def on_signal(self, signum, frame):
        """The first SIGINT/SIGTERM stops the run at the end of this round, after a checkpoint; a second at once."""
        if self.signum is not None:
            print(
                f"{SCRIPT}: second {signal.Signals(signum).name}: stopped at once; the last checkpoint is kept",
                file=sys.stderr,
            )
            os._exit(128 + signum)
        self.signum = signum

    def where(self, step):
        return f"at step {step} ({ROUND} {step // steps_per_round(self.args) - 1})"

    def check_finite(self, step, named):
        """A NaN or inf stops the run before its round is logged or checkpointed: the last checkpoint stays good."""
        for name, x in named.items():
            if not all(np.isfinite(leaf).all() for leaf in jax.tree.leaves(eqx.filter(x, eqx.is_array_like))):
                kept = (
                    f"the last good checkpoint is {self.path} (step {self.ckpt_step})"
                    if self.ckpt_step
                    else "no checkpoint was written"
                )
                raise Stopped(
                    f"error: NaN or inf in the {name} {self.where(step)}; stopped, nothing saved from "
                    f"this {ROUND}; {kept}",
                    1,
                )

    def save_video(self, frames, step, fps):
        if not frames:
            return
        import imageio  # noqa: PLC0415 - only --capture-video writes videos

        os.makedirs(os.path.join(self.dir, "videos"), exist_ok=True)
        path = os.path.join(self.dir, "videos", f"eval_{step:09d}.mp4")
        with warnings.catch_warnings():  # ffmpeg starts by fork + exec, which JAX's fork warning cannot tell apart
            warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
            imageio.mimwrite(f"{path}.tmp.mp4", frames, fps=fps)
        os.replace(f"{path}.tmp.mp4", path)

    def log(self, row):
        """One row of progress.csv and of TensorBoard scalars (the keys with a slash), and the progress bar."""
        wall = time.time() - self.start
        row = row | {"wall_time": round(wall, 3), "charts/SPS": int(row["global_step"] / wall)}
        for k, v in row.items():
            if "/" in k and v != "":
                self.writer.add_scalar(k, v, row["global_step"])
        if self.rows is None:
            self.columns = list(row)
            self.rows = csv.DictWriter(self.csv, self.columns)
            self.rows.writeheader()
        self.rows.writerow(row)
        self.csv.flush()
        self.bar.update(row["global_step"] - self.step)
        self.step = row["global_step"]
        shown = {k: row[k] for k in SHOWN if row.get(k, "") != ""}
        self.bar.set_postfix({k.split("/")[-1]: f"{v:.3g}" for k, v in shown.items()} | {"SPS": row["charts/SPS"]})
        if self.bar.disable and any(k.startswith("eval/") and v != "" for k, v in row.items()):
            print(
                f"{ROUND} {self.step // steps_per_round(self.args) - 1} step {self.step}: "
                + " ".join(f"{k}={v:.3f}" for k, v in shown.items())
                + f" SPS={row['charts/SPS']}",
                file=sys.stderr,
            )

    def end_round(self, step, epoch, epoch_end, snapshot):
        """Checkpoint every checkpoint-every epochs, at the end, and on SIGINT/SIGTERM, which then stops the run.
        `snapshot()` gives (tree of arrays, host state, model) only when a checkpoint is written."""
        every, last = self.args.checkpoint_every, step >= self.total
        if self.signum or (every and (last or (epoch_end and (epoch + 1) % every == 0))):
            tree, host, model = snapshot()
            state = dict(
                script=SCRIPT,
                config=asdict(self.args),
                global_step=step,
                elapsed=time.time() - self.start,
                progress_bytes=os.path.getsize(self.csv.name),
                columns=self.columns,
                host=host,
                arrays=[np.asarray(x) for x in jax.tree.leaves(eqx.filter(tree, eqx.is_array_like))],
            )
            write_atomic(self.path, lambda f: pickle.dump(state, f, protocol=pickle.HIGHEST_PROTOCOL))
            self.ckpt_step = step
            if self.args.keep_checkpoints:
                os.makedirs(os.path.join(self.dir, "models"), exist_ok=True)
                save_model(os.path.join(self.dir, "models", f"model_{step:09d}.eqx"), model)
        if self.signum and not last:
            raise Stopped(
                f"{signal.Signals(self.signum).name} {self.where(step)}: checkpoint written; resume with: "
                f"python {SCRIPT} --resume {self.dir}",
                128 + self.signum,
            )

    def save_model(self, model):
        """model.eqx, and in model.json the evaluation that --eval-model repeats to the bit in a fresh process."""
        path = os.path.join(self.dir, "model.eqx")
        save_model(path, model)
        a = self.args
        result = evaluate_model(a.env_id, model, a.seed, a.n_eval_episodes)
        save_json(path[:-4] + ".json", dict(seed=a.seed, n_eval_episodes=a.n_eval_episodes) | result)
        print(f"model saved to {path}", file=sys.stderr)


def read_config(run_dir) -> dict:
    """A run folder's config.json, which must be a run of this script."""
    path = os.path.join(run_dir, "config.json")
    try:
        with open(path) as f:
            cfg = json.load(f)
        if cfg["script"] == SCRIPT and "env_id" in cfg:
            return cfg
    except (OSError, ValueError, KeyError, TypeError):
        pass
    raise UsageError(f"{path} is missing or is not the config of a {SCRIPT} run")


def load_run(args: Args, argv):
    """--resume RUN_DIR: the run's own config.json and checkpoint, all checked before anything is touched."""
    run_dir = args.resume
    given = [a.split("=")[0] for a in argv if a.startswith("--") and a.split("=")[0] != "--resume"]
    if given:
        raise UsageError(f"--resume continues a run with its own config.json; drop {given[0]}")
    if not os.path.isdir(run_dir):
        raise UsageError(f"no run folder {run_dir}")
    cfg = read_config(run_dir)
    missing = [f.name for f in fields(Args) if f.name not in cfg]
    if missing:
        raise UsageError(f"{run_dir}/config.json has no {missing[0]}: it was written by another version of {SCRIPT}")
    path = os.path.join(run_dir, CHECKPOINT)
    if not os.path.isfile(path):
        raise UsageError(f"no checkpoint in {run_dir}: nothing to resume (see --checkpoint-every)")
    try:
        with open(path, "rb") as f:
            saved = pickle.load(f)  # it holds pickled MjData: load only checkpoints you trust, as any pickle
        script, theirs = saved["script"], saved["config"]
    except Exception:
        raise UsageError(f"cannot read {path}: it is truncated or not a checkpoint") from None
    if script != SCRIPT:
        raise UsageError(f"{path} was written by {script}, not {SCRIPT}")
    for k in (f.name for f in fields(Args)):
        if theirs.get(k) != cfg[k]:
            raise UsageError(
                f"{path} is another run's checkpoint: its {k} is {theirs.get(k)!r}, config.json says {cfg[k]!r}"
            )
    args = check_args(Args(**{f.name: cfg[f.name] for f in fields(Args)}))
    n = steps_per_round(args)
    if saved["global_step"] >= args.total_timesteps // n * n:
        raise UsageError(f"{run_dir} has finished ({saved['global_step']} steps); nothing to resume")
    return args, run_dir, saved


def evaluate_saved(args: Args):
    """--eval-model PATH: the saved model of a run (its config.json beside it) evaluated with --seed."""
    path = args.eval_model
    if not os.path.isfile(path):
        raise UsageError(f"no saved model at {path}")
    if not args.n_eval_episodes > 0:
        raise UsageError(f"--n-eval-episodes must be positive, got {args.n_eval_episodes}")
    folder = os.path.dirname(os.path.abspath(path))  # the run folder, or its models/ (--keep-checkpoints)
    cfg = read_config(os.path.dirname(folder) if os.path.basename(folder) == "models" else folder)
    try:  # the evaluation written at save time (model.json), if it used the same seed and episodes
        with open(path[:-4] + ".json") as f:
            saved = json.load(f)
        saved = saved if (saved["seed"], saved["n_eval_episodes"]) == (args.seed, args.n_eval_episodes) else {}
    except (OSError, ValueError, KeyError, TypeError):
        saved = {}
    env_id = resolve_env_id(cfg["env_id"])
    try:
        model = eqx.tree_deserialise_leaves(path, model_like(env_id))
    except Exception as e:  # a truncated or foreign file
        raise UsageError(f"cannot load {path}: {type(e).__name__}: {e}".splitlines()[0]) from None
    result = evaluate_model(env_id, model, args.seed, args.n_eval_episodes)
    text = lambda r: " ".join(f"{k}={r[k]:.3f}" for k in result)  # noqa: E731
    print(
        f"{env_id} {path}: {text(result)} over {args.n_eval_episodes} episodes"
        + (f" (at save time, same seeds: {text(saved)})" if saved else "")
    )
    return result


def main():
    args = tyro.cli(Args)
    try:
        if args.eval_model:
            evaluate_saved(args)
            return
        args, run_dir, saved = load_run(args, sys.argv[1:]) if args.resume else (check_args(args), None, None)
        with Run(args, run_dir, saved) as run:
            train(args, run)
    except UsageError as e:
        print(f"{SCRIPT}: error: {e}", file=sys.stderr)
        sys.exit(2)
    except Stopped as e:
        print(f"{SCRIPT}: {e}", file=sys.stderr)
        sys.exit(e.code)


if __name__ == "__main__":
    main()
