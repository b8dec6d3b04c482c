"""PPGI with the control variate on MuJoCo locomotion (thesis Sec. 5.2, Algorithm 2 with useCV, Eq. 35, 37).

Each epoch the Gaussian policy collects 4000 steps (D), stores them in a replay buffer B, an off-policy critic
Q_w is fit on B DDPG-style (one critic step per env step), and the policy follows

    (1 - nu) * PPO-clip(A_hat - A_w)  +  1 * mean_j Q_w(s_j, mu_theta(s_j))              (Eq. 35)

with the control variate A_w(s, a) = Q_w(s, a) - E_e[Q_w(s, mu(s) + e sigma)] (Eq. 37): the critic's estimate
of the advantage is taken out of the PPO signal and added back, analytically in the mean, by the Q term.
Usage: python ppgi_cv.py --env-id Ant-v5
"""
import atexit
import contextlib
import csv
import io
import json
import math
import os
import pickle
import re
import signal
import sys
import time
import warnings
from dataclasses import asdict, dataclass, fields
from typing import Literal, NamedTuple, Optional

import equinox as eqx
import gymnasium as gym
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import optax
import tyro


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
    log_std_init: float = -0.5
    """initial log-std of the Gaussian policy (the original MuJoCo code's value)"""
    n_eval_episodes: int = 10
    """evaluation episodes with the deterministic mean action, at the end and every eval-every epochs"""
    eval_every: int = 10
    """epochs between two evaluations (0: only at the end)"""
    cv_samples: int = 1
    """draws e ~ N(0, I) for the expectation of Eq. 37 (Qbar), each an antithetic pair (e, -e): 2 critic calls"""


SCRIPT = "ppgi_cv.py"  # the name in messages and in the saved config


class UsageError(Exception):
    """Bad input: reported as one line on stderr with a non-zero exit."""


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
        spec = gym.spec(env_id[len(module):])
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
    """An env whose whole state reads and writes as `state`: MuJoCo's MjData (positions, velocities, warm
    start, derived quantities), the time-limit counter and the env's RNG. A run resumed from a checkpoint thus
    continues every episode bit for bit; vector envs reach `state` with get_attr / set_attr."""

    @property
    def state(self):
        u = self.env.unwrapped
        return dict(data=u.data, elapsed=self.env.get_wrapper_attr("_elapsed_steps"), rng=u.np_random.bit_generator.state)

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

    def __init__(self, in_dim, act_dim, log_std, key):
        self.mean = eqx.nn.MLP(in_dim, act_dim, 64, 2, activation=jax.nn.tanh, key=key)
        self.log_std = jnp.full(act_dim, log_std, jnp.float32)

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


def log_prob(actor, x, a):
    mu, log_std = actor(x), actor.log_std
    return jnp.sum(-0.5 * ((a - mu) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * math.log(2 * math.pi), -1)


# ---------------------------------------------------------------- replay buffer B, kept on the device
class Transition(NamedTuple):
    obs: jax.Array
    action: jax.Array      # the executed action clip(a, low, high): what the env saw, what Q_w is fit on
    reward: jax.Array
    next_obs: jax.Array    # the true next state, the final observation where an episode ended
    terminated: jax.Array  # 1 only for a true terminal state: no bootstrap in the Q target


class Buffer(NamedTuple):
    data: Transition  # fixed capacity, so the kernels that read it never recompile
    ptr: jax.Array
    size: jax.Array


def buffer_init(capacity, obs_dim, act_dim) -> Buffer:
    z = lambda *s: jnp.zeros((capacity, *s), jnp.float32)
    return Buffer(Transition(z(obs_dim), z(act_dim), z(), z(obs_dim), z()), jnp.int32(0), jnp.int32(0))


@eqx.filter_jit(donate="all")
def buffer_add(buf: Buffer, batch: Transition) -> Buffer:
    """Alg. 2 line 9: B = B u D, in place (donated), overwriting the oldest transitions when full."""
    capacity, n = buf.data.reward.shape[0], batch.reward.shape[0]
    idx = (buf.ptr + jnp.arange(n)) % capacity
    data = jax.tree.map(lambda d, x: d.at[idx].set(x), buf.data, batch)
    return Buffer(data, (buf.ptr + n) % capacity, jnp.minimum(buf.size + n, capacity))


def sample_indices(key, buf: Buffer, n, recent=False):
    """eta = random: n indices uniform over the filled part of B; eta = recent: the newest n transitions."""
    capacity = buf.data.reward.shape[0]
    if recent:
        return (buf.ptr - jnp.minimum(n, buf.size) + jnp.arange(n) % jnp.minimum(n, buf.size)) % capacity
    return jax.random.randint(key, (n,), 0, buf.size)


# ---------------------------------------------------------------- GAE and returns (Alg. 2 line 12, Eq. 32)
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


# ---------------------------------------------------------------- jitted update kernels: one lax.scan per phase
def _tree_where(cond, a, b):
    return jax.tree.map(lambda x, y: jnp.where(cond, x, y), a, b)


def q_loss(critic, x, a, y):
    return jnp.mean((critic(x, a) - y) ** 2)  # Eq. 27


def q_target(critic_target, actor, b: Transition, gamma):
    """Alg. 2 line 10 as written: y = r + gamma (1 - terminated) Q_w'(s', mu_theta_k(s')) with the CURRENT
    policy mean, no target actor. A truncated transition bootstraps; only a true terminal does not."""
    return b.reward + gamma * (1 - b.terminated) * critic_target(b.next_obs, actor(b.next_obs))


@eqx.filter_jit
def critic_phase(critic, critic_target, opt_state, actor, buf: Buffer, key, iters, batch_size, gamma, polyak, opt):
    """Alg. 2 lines 10-11: `iters` Adam steps on minibatches drawn uniformly from B, with a Polyak update of
    the target after every step (DDPG-style)."""
    params, static = eqx.partition(critic, eqx.is_array)

    def step(carry, k):
        params, target, opt_state = carry
        b = jax.tree.map(lambda d: d[sample_indices(k, buf, batch_size)], buf.data)
        y = q_target(eqx.combine(target, static), actor, b, gamma)
        loss, grads = eqx.filter_value_and_grad(q_loss)(eqx.combine(params, static), b.obs, b.action,
                                                        jax.lax.stop_gradient(y))
        updates, opt_state = opt.update(grads, opt_state, params)
        params = eqx.apply_updates(params, updates)
        target = jax.tree.map(lambda t, w: polyak * t + (1 - polyak) * w, target, params)  # Alg. 2 line 11
        return (params, target, opt_state), loss

    init = (params, eqx.filter(critic_target, eqx.is_array), opt_state)
    (params, target, opt_state), losses = jax.lax.scan(step, init, jax.random.split(key, iters))
    return eqx.combine(params, static), eqx.combine(target, static), opt_state, losses.mean()


class OnPolicyBatch(NamedTuple):
    """D flattened to [steps, ...]: obs, the unclipped sampled action, the learning signal l."""
    obs: jax.Array
    action: jax.Array
    signal: jax.Array


def policy_loss(actor, critic, x, a, logp_old, signal, xq, nu, b, clip_coef):
    """Eq. 36: -(1 - nu) * PPO-clip(l) - b * mean_j Q_w(s_j, mu_theta(s_j)). Q_w is not differentiated
    (only `actor` is), and the Q term reaches the mean network only: log-std does not enter mu."""
    logp = log_prob(actor, x, a)
    ratio = jnp.exp(logp - logp_old)
    ppo = jnp.mean(jnp.minimum(ratio * signal, jnp.clip(ratio, 1 - clip_coef, 1 + clip_coef) * signal))
    q = jnp.mean(critic(xq, actor(xq)))
    aux = dict(approx_kl=jnp.mean(logp_old - logp), clipfrac=jnp.mean(jnp.abs(ratio - 1) > clip_coef),
               ppo_objective=ppo, q_objective=q)
    return -(1 - nu) * ppo - b * q, aux


@eqx.filter_jit
def policy_phase(actor, opt_state, critic, data: OnPolicyBatch, buf: Buffer, key, nu, b, iters, m, recent,
                 clip_coef, target_kl, opt):
    """Alg. 2 lines 20-21: `iters` full-batch Adam steps, a fresh draw of M states from B per step by eta.
    Early stop when approx. KL > 1.5 x target (only if nu < 1)."""
    logp_old = jax.lax.stop_gradient(log_prob(actor, data.obs, data.action))
    params, static = eqx.partition(actor, eqx.is_array)

    def step(carry, k):
        params, opt_state, stopped = carry
        xq = buf.data.obs[sample_indices(k, buf, m, recent)]
        (loss, aux), grads = eqx.filter_value_and_grad(policy_loss, has_aux=True)(
            eqx.combine(params, static), critic, data.obs, data.action, logp_old, data.signal, xq, nu, b, clip_coef)
        stopped = stopped | ((aux["approx_kl"] > 1.5 * target_kl) & (nu < 1))
        updates, new_opt_state = opt.update(grads, opt_state, params)
        params, opt_state = _tree_where(stopped, (params, opt_state), (eqx.apply_updates(params, updates), new_opt_state))
        return (params, opt_state, stopped), (loss, aux, ~stopped)

    init = (params, opt_state, jnp.array(False))
    (params, opt_state, _), (loss, aux, active) = jax.lax.scan(step, init, jax.random.split(key, iters))
    n = active.sum()
    stats = {k: jnp.sum(v * active) / jnp.maximum(n, 1) for k, v in aux.items()} | dict(
        approx_kl=aux["approx_kl"][jnp.minimum(n, len(active) - 1)], policy_loss=loss[0], pi_iters=n)  # the KL that stopped it
    return eqx.combine(params, static), opt_state, stats


@eqx.filter_jit
def value_phase(value, opt_state, obs, returns, iters, opt):
    """Alg. 2 line 22, Eq. 32: `iters` full-batch steps of MSE to the discounted returns-to-go."""
    params, static = eqx.partition(value, eqx.is_array)

    def step(carry, _):
        params, opt_state = carry
        loss, grads = eqx.filter_value_and_grad(lambda v: jnp.mean((v(obs) - returns) ** 2))(eqx.combine(params, static))
        updates, opt_state = opt.update(grads, opt_state, params)
        return (eqx.apply_updates(params, updates), opt_state), loss

    (params, opt_state), losses = jax.lax.scan(step, (params, opt_state), None, length=iters)
    return eqx.combine(params, static), opt_state, losses[0]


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


def nu_at(epoch, args) -> float:
    """Sec. 6.3.5 annealing: hold nu for nu_hold_epochs, then move it by nu_step every nu_step_every epochs."""
    if args.nu_end is None or epoch < args.nu_hold_epochs:
        return args.nu
    k = (epoch - args.nu_hold_epochs) // args.nu_step_every + 1
    return max(args.nu_end, args.nu - k * args.nu_step) if args.nu_end < args.nu else min(args.nu_end, args.nu + k * args.nu_step)


# ---------------------------------------------------------------- rollouts and evaluation (CPU MuJoCo)
class Rollout(NamedTuple):
    """D, time-major [S, N, ...] for S vector steps of N envs."""
    obs: np.ndarray
    action: np.ndarray       # the sample, for the PPO ratio
    action_exec: np.ndarray  # clip(sample, low, high), sent to the env and stored in B
    reward: np.ndarray
    next_obs: np.ndarray     # the final observation where an episode ended (never the reset observation)
    terminated: np.ndarray
    done: np.ndarray         # terminated or truncated: the GAE recursion stops here


def collect(envs, policy, obs, S, ep_ret, ep_len, finished):
    """S vector steps from `obs`. The envs reset in the same step an episode ends (SAME_STEP autoreset), so
    no stored transition crosses a reset; finished episodes' (return, length) go to `finished`."""
    n, od = obs.shape
    ad = envs.single_action_space.shape[0]
    low, high = envs.single_action_space.low, envs.single_action_space.high
    f32 = lambda *s: np.zeros((S, n, *s), np.float32)
    d = Rollout(f32(od), f32(ad), f32(ad), f32(), f32(od), f32(), f32())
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
    return d, obs


def host_mean(actor):
    """The mean network's forward in numpy, for acting on the host. One call per vector step costs about
    20 us against 150-300 us for a jitted call (measured on 2 cores); the envs wait for it at every step."""
    layers = [(np.asarray(layer.weight), np.asarray(layer.bias)) for layer in actor.mean.layers]

    def mean(x):
        for i, (w, b) in enumerate(layers):
            x = x @ w.T + b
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
    """Mean return and length of n episodes with the deterministic mean action, on a separate env. With a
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


# ---------------------------------------------------------------- set-up, checks, saving
def check_positive(args, names):
    """One line for the first of `names` that is set (not None) and not positive."""
    for name in names:
        v = getattr(args, name)
        if v is not None and not v > 0:
            raise UsageError(f"--{name.replace('_', '-')} must be positive, got {v}")


def resolve_args(args: Args) -> Args:
    """Validate the input and fill the defaults that depend on the machine."""
    def check(ok, msg):
        if not ok:
            raise UsageError(msg)
    check_positive(args, ("total_timesteps", "steps_per_epoch", "buffer_size", "critic_iters", "batch_size",
                          "policy_batch_size", "pi_iters", "v_iters", "n_eval_episodes", "nu_step_every",
                          "num_envs", "critic_lr", "policy_lr", "vf_lr", "clip_coef", "target_kl", "nu_step"))
    check_positive(args, ("cv_samples",))
    check(args.eval_every >= 0, f"--eval-every must be >= 0, got {args.eval_every}")
    for name in ("nu", "nu_end", "gamma", "gae_lambda", "polyak"):
        v = getattr(args, name)
        check(v is None or 0.0 <= v <= 1.0, f"--{name.replace('_', '-')} must be in [0, 1], got {v}")
    env_id = resolve_env_id(args.env_id)
    S = args.steps_per_epoch
    num_envs = args.num_envs or max(d for d in range(1, min(S, os.cpu_count() or 1) + 1) if S % d == 0)
    check(S % num_envs == 0, f"--steps-per-epoch ({S}) must be a multiple of --num-envs ({num_envs})")
    check(args.total_timesteps >= S, f"--total-timesteps {args.total_timesteps} is below one epoch; "
          f"the minimum is steps-per-epoch = {S}")
    check(args.buffer_size >= S, f"--buffer-size {args.buffer_size} must hold one epoch ({S} transitions)")
    check(args.checkpoint_every >= 0, f"--checkpoint-every must be >= 0, got {args.checkpoint_every}")
    check_extras(args, env_id)
    return Args(**asdict(args) | dict(env_id=env_id, num_envs=num_envs))


def render_check(env_id, conn):
    """Render one frame and load the mp4 encoder; sends "" or the error. Runs in a child process: an EGL
    context made in the main process would hang the env processes forked after it."""
    try:
        env = make_env(env_id, render=True)()
        env.reset(seed=0)
        env.render()
        env.close()
        import imageio_ffmpeg  # noqa: F401, PLC0415 - writes the mp4 files
        conn.send("")
    except Exception as e:
        conn.send(f"{type(e).__name__}: {e}".splitlines()[0])


def check_extras(args, env_id):
    """--capture-video and --track need more than training does: check them before anything is written."""
    if args.capture_video:
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless: EGL (a GPU, or Mesa's CPU renderer); or osmesa
        import multiprocessing  # noqa: PLC0415
        ctx = multiprocessing.get_context("fork")
        ours, theirs = ctx.Pipe()
        proc = ctx.Process(target=render_check, args=(env_id, theirs))
        proc.start()
        proc.join()
        err = ours.recv() if ours.poll() else f"the check died with exit code {proc.exitcode}"
        if err:
            raise UsageError(f"--capture-video cannot render or encode (MUJOCO_GL={os.environ['MUJOCO_GL']}): "
                             f"{err}; README: Videos")
    if args.track:
        import importlib.util  # noqa: PLC0415
        if importlib.util.find_spec("wandb") is None:
            raise UsageError("--track needs Weights & Biases: pip install wandb")


def make_vector_env(env_id, num_envs, seed):
    fns = [make_env(env_id) for _ in range(num_envs)]
    mode = gym.vector.AutoresetMode.SAME_STEP  # the final obs comes in info["final_obs"], the reset obs as obs
    # The env processes ignore SIGINT / SIGTERM (a Ctrl-C reaches the whole process group): the main process
    # alone decides when to stop, at the end of an epoch, after writing a checkpoint.
    handlers = [signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)]
    envs = (gym.vector.SyncVectorEnv(fns, autoreset_mode=mode) if num_envs == 1
            else gym.vector.AsyncVectorEnv(fns, autoreset_mode=mode, context="fork"))
    for sig, h in zip((signal.SIGINT, signal.SIGTERM), handlers):
        signal.signal(sig, h)
    atexit.register(envs.close)  # on every way out: multiprocessing's own exit would SIGTERM them, and wait
    obs, _ = envs.reset(seed=seed)  # seeds env i with seed + i
    return envs, obs.astype(np.float32)


def build_models(obs_dim, act_dim, log_std_init, key):
    ka, kc, kv = jax.random.split(key, 3)
    return Actor(obs_dim, act_dim, log_std_init, ka), Critic(obs_dim, act_dim, kc), Value(obs_dim, kv)


def save_model(path, actor, critic):
    tmp = path + ".tmp"
    eqx.tree_serialise_leaves(tmp, (actor, critic))
    os.replace(tmp, path)  # atomic: no half-written model survives a kill


# ---------------------------------------------------------------- checkpoints, interrupts, divergence
CHECKPOINT = "checkpoint.ckpt"


class Stopped(Exception):
    """Training stopped before its end (a signal, or NaN/inf): one line on stderr and exit with `code`."""

    def __init__(self, msg, code):
        super().__init__(msg)
        self.code = code


class Interrupts:
    """SIGINT / SIGTERM only set `signum`: the loop finishes its epoch, writes a checkpoint and stops.
    A second signal exits at once, keeping the last checkpoint written."""

    def __init__(self):
        self.signum = None
        self.previous = {sig: signal.signal(sig, self.handle) for sig in (signal.SIGINT, signal.SIGTERM)}

    def handle(self, signum, frame):
        if self.signum is not None:
            print(f"{SCRIPT}: second {signal.Signals(signum).name}: stopped at once; the last checkpoint is kept",
                  file=sys.stderr)
            os._exit(128 + signum)
        self.signum = signum

    def restore(self):
        for sig, h in self.previous.items():
            signal.signal(sig, h)


def save_checkpoint(path, header, learner, buf: Buffer, env_states):
    """Everything a run needs to continue bit for bit, in one file replaced atomically (written beside,
    fsynced, renamed: a kill at any moment leaves the previous checkpoint or the new one, never half of one).
    Layout: a JSON header line, then .npy records: the learner's arrays in leaf order, the filled rows of B
    and the pickled env states."""
    n = int(buf.size)
    arrays = [np.asarray(x) for x in jax.tree_util.tree_leaves(eqx.filter(learner, eqx.is_array))]
    arrays += [np.asarray(x)[:n] for x in buf.data]
    arrays.append(np.frombuffer(pickle.dumps(env_states), np.uint8))
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as f:
        f.write(json.dumps(header | dict(script=SCRIPT, n_arrays=len(arrays), buffer_ptr=int(buf.ptr),
                                         buffer_size=n)).encode() + b"\n")
        for a in arrays:
            np.save(f, a, allow_pickle=False)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_checkpoint(path):
    """The header and the arrays of a checkpoint file; a truncated or foreign file is one clear line."""
    try:
        with open(path, "rb") as f:
            header = json.loads(f.readline())
            arrays = [np.load(f, allow_pickle=False) for _ in range(header["n_arrays"])]
        return header, arrays
    except (OSError, ValueError, KeyError, TypeError, EOFError):
        raise UsageError(f"cannot read {path}: it is truncated or not a checkpoint") from None


def restore_checkpoint(header, arrays, learner, buf: Buffer):
    """Put the checkpoint's arrays into the fresh learner and buffer (same shapes, or one clear line)."""
    params, static = eqx.partition(learner, eqx.is_array)
    like, treedef = jax.tree_util.tree_flatten(params)
    n, k = header["buffer_size"], len(like)
    ok = len(arrays) == k + len(buf.data) + 1 and all(
        a.shape == x.shape and a.dtype == x.dtype for a, x in zip(arrays[:k], like)) and all(
        a.shape == (n, *x.shape[1:]) for a, x in zip(arrays[k:-1], buf.data)) and n <= buf.data.reward.shape[0]
    if not ok:
        raise UsageError("the checkpoint's arrays do not fit this run's networks and buffer")
    learner = eqx.combine(jax.tree_util.tree_unflatten(treedef, [jnp.asarray(a) if isinstance(x, jax.Array) else a
                                                            for a, x in zip(arrays[:k], like)]), static)
    data = Transition(*(x.at[:n].set(a) for x, a in zip(buf.data, arrays[k:-1])))
    return learner, Buffer(data, jnp.int32(header["buffer_ptr"]), jnp.int32(n)), pickle.loads(arrays[-1].tobytes())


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
    header, arrays = read_checkpoint(path)
    if header.get("script") != SCRIPT:
        raise UsageError(f"{path} was written by {header.get('script')}, not {SCRIPT}")
    theirs = header.get("config", {})
    for k in (f.name for f in fields(Args)):
        if theirs.get(k) != cfg[k]:
            raise UsageError(f"{path} is another run's checkpoint: its {k} is {theirs.get(k)!r}, "
                             f"config.json says {cfg[k]!r}")
    args = resolve_args(Args(**{f.name: cfg[f.name] for f in fields(Args)}))
    if header["global_step"] >= args.total_timesteps // args.steps_per_epoch * args.steps_per_epoch:
        raise UsageError(f"{run_dir} has finished ({header['global_step']} steps); nothing to resume")
    return args, run_dir, (header, arrays)


def first_nonfinite(named: dict):
    """The name of the first quantity (a number or a pytree of arrays) holding a NaN or inf, else None."""
    for name, x in named.items():
        for leaf in jax.tree_util.tree_leaves(x):
            if isinstance(leaf, (float, np.ndarray, jax.Array)) and not np.isfinite(leaf).all():
                return name
    return None


def truncate_progress(path, step):
    """A resumed run continues the interrupted one's progress.csv: rows logged after the checkpoint's step
    are dropped (the run redoes them, identically). Returns the columns, or None if nothing was logged."""
    if not os.path.isfile(path):
        return None
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return None
    tmp = f"{path}.tmp"
    with open(tmp, "w", newline="") as f:
        csv.writer(f).writerows([rows[0]] + [r for r in rows[1:] if int(r[0]) <= step])
    os.replace(tmp, path)
    return rows[0]


def save_json(path, obj):
    with open(f"{path}.tmp", "w") as f:
        json.dump({k: v.item() if isinstance(v, np.generic) else v for k, v in obj.items()}, f, indent=2)
    os.replace(f"{path}.tmp", path)


def write_video(path, frames, fps):
    import imageio  # noqa: PLC0415 - only --capture-video writes videos
    tmp = f"{path}.tmp.mp4"
    with warnings.catch_warnings():  # ffmpeg starts by fork + exec, which JAX's fork warning cannot tell apart
        warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
        imageio.mimwrite(tmp, frames, fps=fps)
    os.replace(tmp, path)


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


def evaluate_saved(args: Args):
    """--eval-model: rebuild the networks from the run's config.json, load the weights and evaluate."""
    path = args.eval_model
    if not os.path.isfile(path):
        raise UsageError(f"no saved model at {path}")
    check_positive(args, ("n_eval_episodes", "num_envs"))
    folder = os.path.dirname(os.path.abspath(path))  # the run folder, or its models/ (--keep-checkpoints)
    cfg = read_config(os.path.dirname(folder) if os.path.basename(folder) == "models" else folder)
    try:  # the evaluation written at save time (model.json), if it used the same seed and episodes
        with open(path[:-4] + ".json") as f:
            saved = json.load(f)
        saved = saved if (saved["seed"], saved["n_eval_episodes"]) == (args.seed, args.n_eval_episodes) else {}
    except (OSError, ValueError, KeyError, TypeError):
        saved = {}
    env_id = cfg["env_id"]
    env = gym.make(resolve_env_id(env_id))
    env.reset(seed=args.seed)
    actor, critic, _ = build_models(env.observation_space.shape[0], env.action_space.shape[0], 0.0,
                                    jax.random.PRNGKey(0))
    try:
        actor, critic = eqx.tree_deserialise_leaves(path, (actor, critic))
    except Exception as e:  # a truncated or foreign file
        raise UsageError(f"cannot load {path}: {type(e).__name__}: {e}".splitlines()[0]) from None
    res = evaluate(env, actor, args.n_eval_episodes)
    env.close()
    print(f"{env_id} {path}: episodic_return={res['episodic_return']:.2f} "
          f"episodic_length={res['episodic_length']:.1f} over {args.n_eval_episodes} episodes"
          + (f" (at save time, same seeds: episodic_return={saved['episodic_return']:.2f})" if saved else ""))
    return res


# ---------------------------------------------------------------- training loop (Algorithm 2)
def train(args: Args, run_dir=None, checkpoint=None):
    """Algorithm 2 in a new run folder, or, with `run_dir` and `checkpoint` (from load_run), the continuation
    of an interrupted run in its own folder, bit for bit."""
    S = args.steps_per_epoch // args.num_envs  # vector steps per epoch
    num_epochs = args.total_timesteps // args.steps_per_epoch
    if run_dir is None:
        run_name = f"{args.env_id.split(':')[-1]}__{args.exp_name}__{args.seed}__{int(time.time())}"  # no module: prefix
        run_dir = os.path.join("runs", run_name)
        try:
            os.makedirs(run_dir)
            with open(os.path.join(run_dir, "config.json"), "w") as f:
                json.dump(asdict(args) | dict(script=SCRIPT), f, indent=2)
        except OSError as e:
            raise UsageError(f"cannot create run folder {run_dir}: {e.strerror}") from None
    ckpt_path = os.path.join(run_dir, CHECKPOINT)

    envs, obs = make_vector_env(args.env_id, args.num_envs, args.seed)  # fork before JAX starts threads
    eval_env = make_env(args.env_id, render=args.capture_video)()
    eval_env.reset(seed=args.seed + 10_000)
    od, ad = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
    rng = np.random.default_rng(args.seed)
    key, model_key = jax.random.split(jax.random.PRNGKey(args.seed))
    actor, critic, value = build_models(od, ad, args.log_std_init, model_key)
    pi_opt, q_opt, v_opt = optax.adam(args.policy_lr), optax.adam(args.critic_lr), optax.adam(args.vf_lr)
    pi_state, q_state, v_state = (o.init(eqx.filter(m, eqx.is_array)) for o, m in
                                  ((pi_opt, actor), (q_opt, critic), (v_opt, value)))
    learner = (actor, critic, critic, value, pi_state, q_state, v_state, key)  # critic twice: the target starts equal
    buf = buffer_init(args.buffer_size, od, ad)
    print(f"replay buffer: {sum(x.nbytes for x in buf.data) / 2**20:.1f} MiB for {args.buffer_size} transitions",
          file=sys.stderr)  # allocated in full here: its size never changes during the run
    ep_ret, ep_len, finished = np.zeros(args.num_envs), np.zeros(args.num_envs, np.int64), []
    start_epoch, global_step, elapsed, last_return, ckpt_step = 0, 0, 0.0, float("nan"), None
    if checkpoint is not None:
        header, arrays = checkpoint
        learner, buf, env_states = restore_checkpoint(header, arrays, learner, buf)
        envs.set_attr("state", env_states["train"])
        eval_env.state = env_states["eval"]
        rng.bit_generator.state = header["rng"]
        obs, ep_ret, ep_len = (np.asarray(header[k], dt) for k, dt in (("obs", np.float32), ("ep_ret", np.float64),
                                                                       ("ep_len", np.int64)))
        start_epoch, global_step, elapsed, last_return = (header[k] for k in ("epoch", "global_step", "elapsed",
                                                                              "last_return"))
        ckpt_step = global_step
    actor, critic, critic_target, value, pi_state, q_state, v_state, key = learner

    if args.track:
        import wandb  # noqa: PLC0415 - optional; checked in resolve_args
        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True,
                   config=asdict(args), name=os.path.basename(run_dir), id=os.path.basename(run_dir),
                   resume="allow", save_code=True)
    from tensorboardX import SummaryWriter  # noqa: PLC0415 - only a training run writes events
    from tqdm import tqdm  # noqa: PLC0415
    writer = SummaryWriter(run_dir, purge_step=global_step + 1 if checkpoint else None)  # drop events past the checkpoint
    if checkpoint is None:
        writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in asdict(args).items()))
    columns = truncate_progress(os.path.join(run_dir, "progress.csv"), global_step) if checkpoint else None
    csv_file = open(os.path.join(run_dir, "progress.csv"), "a" if columns else "w", newline="")
    csv_writer = csv.DictWriter(csv_file, fieldnames=columns) if columns else None
    print(f"{args.env_id}: {num_epochs} epochs x {args.steps_per_epoch} steps, {args.num_envs} envs, nu={args.nu}, "
          f"run folder {run_dir}" + (f", resumed at step {global_step}" if checkpoint else ""), file=sys.stderr)
    bar = tqdm(total=num_epochs * args.steps_per_epoch, initial=global_step, unit="step",
               disable=not sys.stderr.isatty(), dynamic_ncols=True)
    interrupts = Interrupts()
    start = time.time() - elapsed
    try:
        for epoch in range(start_epoch, num_epochs):
            nu = nu_at(epoch, args)
            t0 = time.time()
            n_done = len(finished)
            d, obs = collect(envs, make_policy(actor, rng), obs, S, ep_ret, ep_len, finished)  # Alg. 2 line 8
            global_step += args.steps_per_epoch
            t_rollout = time.time() - t0

            flat = lambda x: x.reshape(S * args.num_envs, *x.shape[2:])
            buf = buffer_add(buf, Transition(flat(d.obs), flat(d.action_exec), flat(d.reward), flat(d.next_obs),
                                             flat(d.terminated)))  # Alg. 2 line 9
            t0 = time.time()
            key, kq, kp, kc = jax.random.split(key, 4)
            critic, critic_target, q_state, qf_loss = critic_phase(critic, critic_target, q_state, actor, buf, kq,
                                                                   args.critic_iters, args.batch_size, args.gamma,
                                                                   args.polyak, q_opt)
            qf_loss = float(qf_loss)
            t_critic = time.time() - t0

            t0 = time.time()
            adv, ret = advantages(value, d, args.gamma, args.gae_lambda)
            nu_j = jnp.asarray(nu, jnp.float32)  # an array, not a static value: annealing never recompiles
            # Alg. 2 lines 12-16 in SPEC's order: A_hat is normalised over D, then A_w (reward units) is subtracted.
            # The two are in different units, so Eq. 35's cancellation against the b = 1 Q term is only approximate.
            a_w = control_variate(critic, actor, flat(d.obs), flat(d.action), kc, args.cv_samples)
            data = OnPolicyBatch(flat(d.obs), flat(d.action), adv - a_w)  # Alg. 2 line 16: l = A_hat - A_w, b = 1
            actor, pi_state, pstats = policy_phase(actor, pi_state, critic, data, buf, kp, nu_j, jnp.float32(1.0),
                                                   args.pi_iters, args.policy_batch_size, args.eta == "recent",
                                                   args.clip_coef, args.target_kl, pi_opt)
            pstats = {k: float(v) for k, v in pstats.items()}
            t_policy = time.time() - t0

            t0 = time.time()
            value, v_state, v_loss = value_phase(value, v_state, data.obs, ret, args.v_iters, v_opt)
            v_loss = float(v_loss)
            t_value = time.time() - t0

            # A NaN or inf stops the run before it is logged or checkpointed: the last checkpoint stays good.
            bad = first_nonfinite({"observations": d.next_obs, "rewards": d.reward, "critic loss": qf_loss,
                                   "policy loss": pstats["policy_loss"], "value loss": v_loss,
                                   "critic parameters": critic, "policy parameters": actor, "value parameters": value})
            if bad:
                kept = f"the last good checkpoint is {ckpt_path} (step {ckpt_step})" if ckpt_step else "no checkpoint was written"
                raise Stopped(f"error: NaN or inf in the {bad} at step {global_step} (epoch {epoch}); "
                              f"stopped, nothing saved from this epoch; {kept}", 1)

            is_eval = epoch == num_epochs - 1 or (args.eval_every and (epoch + 1) % args.eval_every == 0)
            frames = [] if is_eval and args.capture_video else None
            ev = evaluate(eval_env, actor, args.n_eval_episodes, frames) if is_eval else {}
            if frames:
                os.makedirs(os.path.join(run_dir, "videos"), exist_ok=True)
                write_video(os.path.join(run_dir, "videos", f"eval_{global_step:09d}.mp4"), frames,
                            eval_env.metadata["render_fps"])
            new = finished[n_done:]
            if new:
                last_return = float(np.mean([r for r, _ in new]))
            sps = global_step / (time.time() - start)
            row = {"global_step": global_step, "epoch": epoch, "wall_time": round(time.time() - start, 3),
                   "charts/nu": nu, "charts/episodic_return": last_return if new else "",
                   "charts/episodic_length": float(np.mean([n for _, n in new])) if new else "",
                   "charts/episodes": len(new),
                   "eval/episodic_return": ev.get("episodic_return", ""),
                   "losses/qf_loss": qf_loss, "losses/cv_abs_mean": float(jnp.abs(a_w).mean()),
                   "losses/value_loss": v_loss,
                   **{f"losses/{k}": v for k, v in pstats.items()},
                   "charts/policy_std": float(np.exp(np.asarray(actor.log_std)).mean()), "charts/SPS": int(sps),
                   "time/rollout": t_rollout, "time/critic": t_critic, "time/policy": t_policy, "time/value": t_value}
            for k, v in row.items():
                if k not in ("global_step", "epoch", "wall_time") and v != "":
                    writer.add_scalar(k, v, global_step)
            if csv_writer is None:
                csv_writer = csv.DictWriter(csv_file, fieldnames=list(row))
                csv_writer.writeheader()
            csv_writer.writerow(row)
            csv_file.flush()
            bar.update(args.steps_per_epoch)
            bar.set_postfix(dict(SPS=int(sps), ret=f"{last_return:.1f}", nu=nu))
            if bar.disable and (is_eval or epoch % 10 == 0):
                print(f"epoch {epoch} step {global_step}: charts/episodic_return={last_return:.1f} "
                      + (f"eval/episodic_return={ev['episodic_return']:.1f} " if ev else "") + f"SPS={int(sps)}",
                      file=sys.stderr)

            last = epoch == num_epochs - 1
            if interrupts.signum or (args.checkpoint_every and ((epoch + 1) % args.checkpoint_every == 0 or last)):
                learner = (actor, critic, critic_target, value, pi_state, q_state, v_state, key)
                header = dict(config=asdict(args), global_step=global_step, epoch=epoch + 1,
                              elapsed=time.time() - start, last_return=last_return, rng=rng.bit_generator.state,
                              obs=obs.tolist(), ep_ret=ep_ret.tolist(), ep_len=ep_len.tolist())
                save_checkpoint(ckpt_path, header, learner, buf,
                                dict(train=envs.get_attr("state"), eval=eval_env.state))
                ckpt_step = global_step
                if args.keep_checkpoints:
                    os.makedirs(os.path.join(run_dir, "models"), exist_ok=True)
                    save_model(os.path.join(run_dir, "models", f"model_{global_step:09d}.eqx"), actor, critic)
            if interrupts.signum and not last:
                name = signal.Signals(interrupts.signum).name
                raise Stopped(f"{name} at step {global_step} (epoch {epoch}): checkpoint written; "
                              f"resume with: python {SCRIPT} --resume {run_dir}", 128 + interrupts.signum)

        if args.save_model:
            path = os.path.join(run_dir, "model.eqx")
            save_model(path, actor, critic)
            eval_env.reset(seed=args.seed)  # the evaluation that --eval-model repeats, to the bit, in a fresh process
            save_json(path[:-4] + ".json", dict(seed=args.seed, n_eval_episodes=args.n_eval_episodes)
                      | evaluate(eval_env, actor, args.n_eval_episodes))
            print(f"model saved to {path}", file=sys.stderr)
    finally:
        interrupts.restore()
        bar.close()
        writer.close()
        csv_file.close()
        envs.close()
        eval_env.close()
        if args.track:
            wandb.finish()
    return run_dir


def parse_args(argv=None) -> Args:
    """tyro's parser, with its boxed error message condensed to one line on stderr."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return tyro.cli(Args, args=argv)
    except SystemExit as e:
        if e.code:
            lines = [ln.strip("│╭╮╰╯─ ") for ln in err.getvalue().splitlines()[1:]]
            msg = " ".join(ln for ln in lines[:next((i for i, ln in enumerate(lines) if ln.startswith("──") or not ln), len(lines))])
            print(f"{SCRIPT}: error: {msg}", file=sys.stderr)
        raise


def main(argv=None):
    args = parse_args(argv)
    try:
        if args.eval_model:
            return evaluate_saved(args)
        if args.resume:
            return train(*load_run(args, sys.argv[1:] if argv is None else argv))
        return train(resolve_args(args))
    except UsageError as e:
        print(f"{SCRIPT}: error: {e}", file=sys.stderr)
        sys.exit(2)
    except Stopped as e:
        print(f"{SCRIPT}: {e}", file=sys.stderr)
        sys.exit(e.code)


if __name__ == "__main__":
    main()
