"""Hindsight PPGI: Proximal Policy Gradient Interpolation with Hindsight Experience Replay.

Thesis "Proximal Policy Gradient Interpolation", Sec. 5.3: Algorithm 2 (PPGI) whose replay buffer B
holds HER-relabelled transitions (Algorithm 1, `future` strategy). Each cycle the policy collects 50
episodes, an off-policy critic Q_w is fit on hindsight transitions, and the policy follows

    (1 - nu) * PPO-clip(A_hat)  +  nu * mean_j Q_w(s_j, g_j, mu_theta(s_j, g_j))      (Eq. 36)

`nu = 0` is exactly PPO (HER has no effect); `nu = 1` is the "DDPG variant" of Sec. 5.2.1.
Usage: python ppgi_her.py --env-id FetchPush-v2 --nu 0.8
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
    exp_name: str = "ppgi_her"
    """the name of this experiment (part of the run folder's name)"""
    seed: int = 1
    """seed of the experiment (envs, sampling and network initialisation)"""
    env_id: str = "FetchPush-v4"
    """a gymnasium-robotics goal task: FetchReach, FetchPush, FetchPickAndPlace or FetchSlide (-v2/-v3 run as -v4)"""
    total_timesteps: int = 2_000_000
    """total environment steps of training (whole cycles: rounded down to a multiple of one cycle)"""
    num_envs: Optional[int] = None
    """env processes stepped in parallel; default: the largest divisor of episodes-per-cycle <= CPU count"""
    save_model: bool = False
    """save policy, critic and normaliser to the run folder (`model.eqx`) at the end"""
    eval_model: Optional[str] = None
    """path of a saved `model.eqx`: evaluate it (deterministic mean action) and exit without training"""
    resume: Optional[str] = None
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
    wandb_entity: Optional[str] = None
    """the W&B team or user; default: yours"""

    # Algorithm 2 / Sec. 5.3
    nu: Optional[float] = None
    """interpolation nu in [0, 1] (0 = PPO); default per env: 0.4 FetchReach (Fig. 8a), 0.8 others (Fig. 12)"""
    nu_end: Optional[float] = None
    """nu annealing (Sec. 6.3.5): if set, hold nu for nu-hold-epochs, then step it toward nu-end"""
    nu_hold_epochs: int = 400
    """annealing: epochs at the start value of nu (the thesis holds nu = 1 for 400 epochs)"""
    nu_step: float = 0.2
    """annealing: size of each change of nu"""
    nu_step_every: int = 100
    """annealing: epochs between two changes of nu"""
    eta: Literal["random", "recent"] = "random"
    """how the policy's Q-term states are drawn from B (Alg. 2 line 20): uniformly, or the newest M"""
    her: bool = True
    """relabel the replay buffer with hindsight goals (Alg. 1, future strategy); --no-her for Fig. 8b"""
    her_k: int = 8
    """future goals per transition K: a sampled transition is relabelled with probability 1 - 1/(1+K)"""
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float = 0.95
    """GAE lambda (thesis A.3; the original HER code used 0.97)"""
    episodes_per_cycle: int = 50
    """episodes E collected per cycle (Sec. 5.3: 50 x 50 steps = 2500 transitions for PPO)"""
    cycles_per_epoch: Optional[int] = None
    """cycles per epoch (evaluation every epoch); default 10 for FetchReach (Fig. 8), 16 otherwise"""
    buffer_size: int = 1_000_000
    """replay buffer capacity in transitions"""
    critic_iters: int = 40
    """critic minibatch steps per cycle (Sec. 5.3; Appendix A.3 says 80, the original code used 40)"""
    batch_size: Optional[int] = None
    """off-policy batch N (critic) = M (policy Q term); default 256 FetchReach, 1024 otherwise (Sec. 6.3.3)"""
    critic_lr: float = 1e-3
    """Adam learning rate of the off-policy critic Q_w"""
    polyak: float = 0.95
    """target network w' <- rho w' + (1 - rho) w, once per cycle (Alg. 2 line 11)"""
    clip_target: bool = False
    """clip the critic target to [-1/(1-gamma), 0] (not in the thesis; off by default)"""
    policy_lr: float = 3e-4
    """Adam learning rate of the policy"""
    pi_iters: int = 40
    """full-batch policy steps per cycle (the original HER code used 40; Appendix A.3 says 80)"""
    clip_coef: float = 0.2
    """PPO clip epsilon"""
    target_kl: float = 0.01
    """early-stop the policy steps when approx. KL > 1.5 x target-kl (spinningup's rule; only if nu < 1)"""
    vf_lr: float = 1e-3
    """Adam learning rate of the on-policy critic V_u"""
    v_iters: int = 40
    """full-batch V steps per cycle (the original HER code used 40; Appendix A.3 says 80)"""
    policy_std: float = 0.4
    """initial std of the Gaussian policy (Sec. 6.3.3 found 0.4 best; the original code started at exp(-0.9))"""
    strong_exploration: bool = False
    """Appendix A.5: with probability 0.2 a uniform random action, else a Gaussian sample with std 0.6"""
    n_eval_episodes: int = 10
    """evaluation episodes with the deterministic mean action, every epoch and at the end"""


SCRIPT = "ppgi_her.py"  # the name in messages and in the saved config


class UsageError(Exception):
    """Bad input: reported as one line on stderr with a non-zero exit."""


FETCH_TASKS = ("FetchReach", "FetchPush", "FetchPickAndPlace", "FetchSlide")


def _register_robotics():
    with contextlib.redirect_stderr(io.StringIO()):  # its import prints a notice about Adroit envs
        import gymnasium_robotics  # noqa: PLC0415
        gym.register_envs(gymnasium_robotics)


def resolve_env_id(env_id: str) -> str:
    """Map Fetch -v1/-v2/-v3 to -v4 (the same task; gymnasium-robotics 1.4 builds only -v4, -v1 needs mujoco-py)."""
    m = re.fullmatch(r"(Fetch\w+?)(Dense)?-v(\d+)", env_id)
    if m and m.group(3) in ("1", "2", "3"):
        new = f"{m.group(1)}{m.group(2) or ''}-v4"
        print(f"notice: {env_id} runs as {new} (the same task; gymnasium-robotics 1.4 builds only -v4)", file=sys.stderr)
        env_id = new
    _register_robotics()
    try:
        spec = gym.spec(env_id)
    except gym.error.Error as e:
        raise UsageError(f"unknown env id {env_id!r}: {e}") from None
    if not any(env_id.startswith(t) for t in FETCH_TASKS):
        raise UsageError(f"{env_id} is not a Fetch goal task; ppgi_her.py needs one of {', '.join(FETCH_TASKS)} "
                         "(use ppgi.py for flat-observation tasks)")
    try:
        gym.make(env_id).close()
    except Exception as e:  # e.g. the bare AssertionError of every Fetch env under mujoco >= 3.12
        raise UsageError(f"cannot build {env_id}: {type(e).__name__} {e} (Fetch needs mujoco < 3.12)".strip()) from None
    return spec.id


class Resumable(gym.Wrapper):
    """An env whose whole state reads and writes as `state`: MuJoCo's MjData (positions, velocities, warm
    start, derived quantities), the time-limit counter and the env's RNG. A run resumed from a checkpoint thus
    continues bit for bit (checkpoints fall between episodes, so the goal is not kept); vector envs reach `state` with get_attr / set_attr."""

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
        _register_robotics()
        kw = dict(render_mode="rgb_array", width=VIDEO_SIZE, height=VIDEO_SIZE) if render else {}
        return Resumable(gym.make(env_id, **kw))
    return thunk


# ---------------------------------------------------------------- networks (UVFA inputs, Sec. 2.12.2)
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
    """Off-policy critic Q_w(s, g, a): 100x100 ReLU."""
    net: eqx.nn.MLP

    def __init__(self, in_dim, act_dim, key):
        self.net = eqx.nn.MLP(in_dim + act_dim, "scalar", 100, 2, activation=jax.nn.relu, key=key)

    def __call__(self, x, a):
        return jax.vmap(self.net)(jnp.concatenate([x, a], -1))


class Value(eqx.Module):
    """On-policy critic V_u(s, g): 64x64 tanh."""
    net: eqx.nn.MLP

    def __init__(self, in_dim, key):
        self.net = eqx.nn.MLP(in_dim, "scalar", 64, 2, activation=jax.nn.tanh, key=key)

    def __call__(self, x):
        return jax.vmap(self.net)(x)


def log_prob(actor, x, a):
    mu, log_std = actor(x), actor.log_std
    return jnp.sum(-0.5 * ((a - mu) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * math.log(2 * math.pi), -1)


# ---------------------------------------------------------------- normaliser (Appendix A.4)
CLIP_RAW, CLIP_NORM, STD_EPS = 200.0, 5.0, 0.01


class RunningStats(NamedTuple):
    """Running mean/variance of one input (obs or goal) over all data seen, in float64 on the host."""
    count: np.ndarray
    mean: np.ndarray
    var: np.ndarray


def stats_init(dim):
    return RunningStats(np.zeros(()), np.zeros(dim), np.ones(dim))


def stats_update(s: RunningStats, x) -> RunningStats:
    """Merge a batch [n, dim] (raw values clipped to +-200) into the running stats (Chan et al.)."""
    x = np.clip(np.asarray(x, np.float64).reshape(-1, s.mean.shape[0]), -CLIP_RAW, CLIP_RAW)
    n = s.count + len(x)
    delta = x.mean(0) - s.mean
    mean = s.mean + delta * len(x) / n
    m2 = s.var * s.count + x.var(0) * len(x) + delta**2 * s.count * len(x) / n
    return RunningStats(n, mean, m2 / n)


class Norm(NamedTuple):
    """Float32 normaliser parameters handed to the kernels: mean and std (floored at 0.01) per feature."""
    obs_mean: jax.Array
    obs_std: jax.Array
    goal_mean: jax.Array
    goal_std: jax.Array


def norm_params(obs_stats: RunningStats, goal_stats: RunningStats) -> Norm:
    f = lambda s: (jnp.asarray(s.mean, jnp.float32), jnp.asarray(np.maximum(np.sqrt(s.var), STD_EPS), jnp.float32))
    return Norm(*f(obs_stats), *f(goal_stats))


def normalize(x, mean, std):
    """Clip raw values to +-200, standardise, clip to +-5. Array methods: works on numpy and jax arrays."""
    return ((x.clip(-CLIP_RAW, CLIP_RAW) - mean) / std).clip(-CLIP_NORM, CLIP_NORM)


def net_input(norm: Norm, obs, goal):
    """[normalised obs, normalised goal]: the input of every network."""
    return jnp.concatenate([normalize(obs, norm.obs_mean, norm.obs_std),
                            normalize(goal, norm.goal_mean, norm.goal_std)], -1)


# ---------------------------------------------------------------- replay buffer of whole episodes + HER (Alg. 1)
class Transition(NamedTuple):
    obs: np.ndarray
    goal: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray


class EpisodeBuffer:
    """Circular buffer of whole episodes; relabelling happens at sample time (equivalent in expectation to
    Alg. 1's K stored duplicates). `ag` and `obs` hold T+1 entries: index t+1 is the state after step t."""

    def __init__(self, capacity_episodes, T, obs_dim, goal_dim, act_dim):
        c = capacity_episodes
        self.obs = np.zeros((c, T + 1, obs_dim), np.float32)
        self.ag = np.zeros((c, T + 1, goal_dim), np.float32)
        self.g = np.zeros((c, T, goal_dim), np.float32)
        self.actions = np.zeros((c, T, act_dim), np.float32)
        self.rewards = np.zeros((c, T), np.float32)
        self.capacity, self.T, self.ptr, self.size, self.n_added = c, T, 0, 0, 0

    def add(self, obs, ag, g, actions, rewards):
        """Store a batch of episodes (Alg. 2 line 9); the oldest are overwritten when full."""
        idx = (self.ptr + np.arange(len(obs))) % self.capacity
        self.obs[idx], self.ag[idx], self.g[idx], self.actions[idx], self.rewards[idx] = obs, ag, g, actions, rewards
        self.ptr = int((self.ptr + len(obs)) % self.capacity)
        self.size = min(self.size + len(obs), self.capacity)
        self.n_added += len(obs)

    def random_indices(self, rng, n):
        """n transitions (episode slot, step) uniformly over the filled part of B."""
        return rng.integers(0, self.size, n), rng.integers(0, self.T, n)

    def recent_indices(self, n):
        """The newest n transitions of B, each once (eta = recent)."""
        flat = self.n_added * self.T - n + np.arange(n)
        flat = np.maximum(flat, self.n_added * self.T - self.size * self.T)  # never older than what is held
        return (flat // self.T) % self.capacity, flat % self.T


def her_sample(buf: EpisodeBuffer, ep, t, rng, future_p, compute_reward) -> Transition:
    """Alg. 1 / Eq. 38, `future`: with probability future_p the goal becomes the achieved goal after a step
    t' >= t of the same episode, and the reward is recomputed; otherwise the env's goal and reward are kept."""
    relabel = rng.random(len(ep)) < future_p
    future = t + 1 + (rng.random(len(ep)) * (buf.T - t)).astype(np.int64)  # ag index t'+1, t' uniform in [t, T)
    goal = np.where(relabel[:, None], buf.ag[ep, future], buf.g[ep, t])
    reward = buf.rewards[ep, t].copy()
    if relabel.any():
        reward[relabel] = compute_reward(buf.ag[ep[relabel], t[relabel] + 1], goal[relabel], None)
    return Transition(buf.obs[ep, t], goal, buf.actions[ep, t], reward.astype(np.float32), buf.obs[ep, t + 1])


def sample_batches(buf, rng, n_batches, batch_size, future_p, compute_reward, recent=False) -> Transition:
    """n_batches fresh HER minibatches, drawn in one vectorised call and shaped [n_batches, batch_size, ...]
    as one lax.scan input. eta = recent: the same newest transitions each time, relabelled afresh."""
    if recent:
        ep, t = (np.tile(i, n_batches) for i in buf.recent_indices(batch_size))
    else:
        ep, t = buf.random_indices(rng, n_batches * batch_size)
    tr = her_sample(buf, ep, t, rng, future_p, compute_reward)
    return Transition(*(x.reshape(n_batches, batch_size, *x.shape[1:]) for x in tr))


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


@eqx.filter_jit
def critic_phase(critic, critic_target, opt_state, actor, norm, batches: Transition, gamma, polyak, clip_target, opt):
    """Alg. 2 lines 10-11: critic_iters Adam steps on HER minibatches, then one Polyak update."""
    params, static = eqx.partition(critic, eqx.is_array)

    def step(carry, b):
        params, opt_state = carry
        x, x_next = net_input(norm, b.obs, b.goal), net_input(norm, b.next_obs, b.goal)
        # Alg. 2 line 10 as written: the CURRENT policy mean mu_theta_k(s'), no target actor. Fetch never
        # terminates (episodes only truncate), so the target always bootstraps.
        y = b.reward + gamma * critic_target(x_next, actor(x_next))
        if clip_target:  # a static flag: returns lie in [-1/(1-gamma), 0] for rewards in {-1, 0}
            y = jnp.clip(y, -1.0 / (1.0 - gamma), 0.0)
        loss, grads = eqx.filter_value_and_grad(q_loss)(eqx.combine(params, static), x, b.action,
                                                        jax.lax.stop_gradient(y))
        updates, opt_state = opt.update(grads, opt_state, params)
        return (eqx.apply_updates(params, updates), opt_state), loss

    (params, opt_state), losses = jax.lax.scan(step, (params, opt_state), batches)
    target = jax.tree.map(lambda t, w: polyak * t + (1 - polyak) * w,
                          eqx.filter(critic_target, eqx.is_array), params)  # Alg. 2 line 11
    return eqx.combine(params, static), eqx.combine(target, static), opt_state, losses.mean()


class OnPolicyBatch(NamedTuple):
    """D flattened to [E*T, ...]: raw obs/goal, the unclipped sampled action, normalised advantage."""
    obs: jax.Array
    goal: jax.Array
    action: jax.Array
    adv: jax.Array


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
def policy_phase(actor, opt_state, critic, norm, data: OnPolicyBatch, q_obs, q_goal, nu, b, clip_coef, target_kl, opt):
    """Alg. 2 lines 20-21: pi_iters full-batch Adam steps, a fresh draw of M states from B per step
    (q_obs/q_goal are [pi_iters, M, ...]). Early stop when approx. KL > 1.5 x target (only if nu < 1)."""
    x = net_input(norm, data.obs, data.goal)
    # pi_theta_k is evaluated here with the normaliser of this update, so the first ratio is exactly 1.
    logp_old = jax.lax.stop_gradient(log_prob(actor, x, data.action))
    params, static = eqx.partition(actor, eqx.is_array)

    def step(carry, qs):
        params, opt_state, stopped = carry
        xq = net_input(norm, *qs)
        (loss, aux), grads = eqx.filter_value_and_grad(policy_loss, has_aux=True)(
            eqx.combine(params, static), critic, x, data.action, logp_old, data.adv, xq, nu, b, clip_coef)
        stopped = stopped | ((aux["approx_kl"] > 1.5 * target_kl) & (nu < 1))
        updates, new_opt_state = opt.update(grads, opt_state, params)
        params, opt_state = _tree_where(stopped, (params, opt_state), (eqx.apply_updates(params, updates), new_opt_state))
        return (params, opt_state, stopped), (loss, aux, ~stopped)

    (params, opt_state, _), (loss, aux, active) = jax.lax.scan(step, (params, opt_state, jnp.array(False)), (q_obs, q_goal))
    n = active.sum()
    stats = {k: jnp.sum(v * active) / jnp.maximum(n, 1) for k, v in aux.items()} | dict(
        approx_kl=aux["approx_kl"][jnp.minimum(n, len(active) - 1)], policy_loss=loss[0], pi_iters=n)  # the KL that stopped it
    return eqx.combine(params, static), opt_state, stats


@eqx.filter_jit
def value_phase(value, opt_state, norm, obs, goal, returns, iters, opt):
    """Alg. 2 line 22, Eq. 32: `iters` full-batch steps of MSE to the discounted returns-to-go."""
    x = net_input(norm, obs, goal)
    params, static = eqx.partition(value, eqx.is_array)

    def step(carry, _):
        params, opt_state = carry
        loss, grads = eqx.filter_value_and_grad(lambda v: jnp.mean((v(x) - returns) ** 2))(eqx.combine(params, static))
        updates, opt_state = opt.update(grads, opt_state, params)
        return (eqx.apply_updates(params, updates), opt_state), loss

    (params, opt_state), losses = jax.lax.scan(step, (params, opt_state), None, length=iters)
    return eqx.combine(params, static), opt_state, losses[0]


@eqx.filter_jit
def advantages(value, norm, obs, goal, rewards, gamma, lam):
    """GAE over D: obs [E, T+1], one goal per episode [E], rewards [E, T]; every episode is truncated at T
    and none terminates. Advantages are normalised over the batch; all outputs are time-major [T, E]."""
    E, T1 = obs.shape[:2]
    v = value(net_input(norm, obs.reshape(E * T1, -1), jnp.repeat(goal, T1, 0))).reshape(E, T1)
    zeros = jnp.zeros((T1 - 1, E))
    done = zeros.at[-1].set(1.0)  # truncation at T: bootstrap with V(s_T) of the final observation
    adv, ret = gae(rewards.T, v[:, :-1].T, v[:, 1:].T, zeros, done, gamma, lam)
    return (adv - adv.mean()) / (adv.std() + 1e-8), ret, v[:, :-1].T


def nu_at(epoch, args) -> float:
    """Sec. 6.3.5 annealing: hold nu for nu_hold_epochs, then move it by nu_step every nu_step_every epochs."""
    if args.nu_end is None or epoch < args.nu_hold_epochs:
        return args.nu
    k = (epoch - args.nu_hold_epochs) // args.nu_step_every + 1
    return max(args.nu_end, args.nu - k * args.nu_step) if args.nu_end < args.nu else min(args.nu_end, args.nu + k * args.nu_step)


# ---------------------------------------------------------------- rollouts and evaluation (CPU MuJoCo)
class Episodes(NamedTuple):
    obs: np.ndarray          # [E, T+1, obs_dim]
    ag: np.ndarray           # [E, T+1, goal_dim]
    goal: np.ndarray         # [E, goal_dim]: the desired goal, fixed within a Fetch episode
    action: np.ndarray       # [E, T, act_dim]: the sample, for the PPO ratio
    action_exec: np.ndarray  # [E, T, act_dim]: clip(sample, low, high), sent to the env and stored in B
    reward: np.ndarray       # [E, T]
    success: np.ndarray      # [E]: info["is_success"] at the final step
    success_any: np.ndarray  # [E]: success at any step (what the original code counted)


def run_episodes(envs, policy, n_episodes, T, frames=None) -> Episodes:
    """Fixed-length episodes on all envs at once, all reset together (no transition crosses a reset).
    `policy(obs, goal) -> action` is called once per vector step for all envs. With a `frames` list, the
    first episode of env 0 is rendered into it."""
    n = envs.num_envs
    rounds = -(-n_episodes // n)
    sp = envs.single_observation_space
    od, gd, ad = sp["observation"].shape[0], sp["desired_goal"].shape[0], envs.single_action_space.shape[0]
    low, high = envs.single_action_space.low, envs.single_action_space.high
    E = rounds * n
    out = Episodes(np.zeros((E, T + 1, od), np.float32), np.zeros((E, T + 1, gd), np.float32),
                   np.zeros((E, gd), np.float32), np.zeros((E, T, ad), np.float32), np.zeros((E, T, ad), np.float32),
                   np.zeros((E, T), np.float32), np.zeros(E, bool), np.zeros(E, bool))
    for r in range(rounds):
        i = slice(r * n, (r + 1) * n)
        o, _ = envs.reset()
        out.goal[i] = o["desired_goal"]
        for t in range(T):
            if frames is not None and r == 0:
                frames.append(envs.render()[0])
            out.obs[i, t], out.ag[i, t] = o["observation"], o["achieved_goal"]  # float64 -> float32 here
            a = policy(out.obs[i, t], out.goal[i])
            out.action[i, t], out.action_exec[i, t] = a, np.clip(a, low, high)
            o, rew, _, _, info = envs.step(out.action_exec[i, t])
            out.reward[i, t] = rew
            out.success_any[i] |= info["is_success"] > 0
        out.obs[i, T], out.ag[i, T] = o["observation"], o["achieved_goal"]
        out.success[i] = info["is_success"] > 0
    return Episodes(*(x[:n_episodes] for x in out))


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


def make_policy(actor, norm, rng, act_space, strong_exploration=False, deterministic=False):
    """Behaviour policy on the host: one mean forward per vector step for all envs, the noise from numpy."""
    mean, std, n = host_mean(actor), np.exp(np.asarray(actor.log_std)), Norm(*map(np.asarray, norm))

    def policy(obs, goal):
        mu = mean(np.concatenate([normalize(obs, n.obs_mean, n.obs_std), normalize(goal, n.goal_mean, n.goal_std)], -1))
        if deterministic:
            return mu
        if not strong_exploration:
            return mu + std * rng.standard_normal(mu.shape).astype(np.float32)
        # Appendix A.5: w.p. 0.2 a uniform action, else a Gaussian sample with std 0.6 (the thesis' reading
        # of HER's exploration). The PPO ratio still uses pi_theta_k, as the original code did.
        a = mu + 0.6 * rng.standard_normal(mu.shape).astype(np.float32)
        uniform = rng.uniform(act_space.low, act_space.high, mu.shape).astype(np.float32)
        return np.where(rng.random((len(mu), 1)) < 0.2, uniform, a)
    return policy


def evaluate(envs, actor, norm, n_episodes, T, frames=None):
    ep = run_episodes(envs, make_policy(actor, norm, None, None, deterministic=True), n_episodes, T, frames)
    return dict(success_rate=ep.success.mean(), success_rate_any=ep.success_any.mean(),
                episodic_return=ep.reward.sum(1).mean())


# ---------------------------------------------------------------- set-up, checks, saving
def check_positive(args, names):
    """One line for the first of `names` that is set (not None) and not positive."""
    for name in names:
        v = getattr(args, name)
        if v is not None and not v > 0:
            raise UsageError(f"--{name.replace('_', '-')} must be positive, got {v}")


def resolve_args(args: Args) -> Args:
    """Validate the input and fill the per-task defaults of SPEC section 4."""
    def check(ok, msg):
        if not ok:
            raise UsageError(msg)
    check_positive(args, ("total_timesteps", "episodes_per_cycle", "buffer_size", "critic_iters", "pi_iters",
                          "v_iters", "n_eval_episodes", "nu_step_every", "cycles_per_epoch", "batch_size",
                          "num_envs", "critic_lr", "policy_lr", "vf_lr", "policy_std", "clip_coef", "target_kl",
                          "nu_step"))
    check(args.her_k >= 0, f"--her-k must be >= 0, got {args.her_k}")
    for name in ("nu", "nu_end", "gamma", "gae_lambda", "polyak"):
        v = getattr(args, name)
        check(v is None or 0.0 <= v <= 1.0, f"--{name.replace('_', '-')} must be in [0, 1], got {v}")
    check(not (args.clip_target and args.gamma >= 1), "--clip-target needs --gamma below 1")
    env_id = resolve_env_id(args.env_id)
    reach = env_id.startswith("FetchReach")
    E, T = args.episodes_per_cycle, gym.spec(env_id).max_episode_steps
    num_envs = args.num_envs or max(d for d in range(1, min(E, os.cpu_count() or 1) + 1) if E % d == 0)
    check(E % num_envs == 0, f"--episodes-per-cycle ({E}) must be a multiple of --num-envs ({num_envs})")
    check(args.total_timesteps >= E * T, f"--total-timesteps {args.total_timesteps} is below one cycle; "
          f"the minimum is episodes-per-cycle x {T} = {E * T}")
    check(args.buffer_size >= E * T, f"--buffer-size {args.buffer_size} must hold one cycle ({E * T} transitions)")
    check(args.checkpoint_every >= 0, f"--checkpoint-every must be >= 0, got {args.checkpoint_every}")
    check_extras(args, env_id)
    return Args(**asdict(args) | dict(
        env_id=env_id, num_envs=num_envs,
        nu=args.nu if args.nu is not None else (0.4 if reach else 0.8),
        batch_size=args.batch_size or (256 if reach else 1024),
        cycles_per_epoch=args.cycles_per_epoch or (10 if reach else 16)))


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


def make_vector_env(env_id, num_envs, seed, render=False):
    fns = [make_env(env_id, render) for _ in range(num_envs)]
    mode = gym.vector.AutoresetMode.DISABLED  # we reset all envs together after each fixed-length episode
    # The env processes ignore SIGINT / SIGTERM (a Ctrl-C reaches the whole process group): the main process
    # alone decides when to stop, at the end of a cycle, after writing a checkpoint.
    handlers = [signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)]
    envs = (gym.vector.SyncVectorEnv(fns, autoreset_mode=mode) if num_envs == 1
            else gym.vector.AsyncVectorEnv(fns, autoreset_mode=mode, context="fork"))
    for sig, h in zip((signal.SIGINT, signal.SIGTERM), handlers):
        signal.signal(sig, h)
    atexit.register(envs.close)  # on every way out: multiprocessing's own exit would SIGTERM them, and wait
    envs.reset(seed=seed)  # seeds env i with seed + i; later resets continue each env's own stream
    return envs


def build_models(obs_dim, goal_dim, act_dim, policy_std, key):
    ka, kc, kv = jax.random.split(key, 3)
    in_dim = obs_dim + goal_dim
    return Actor(in_dim, act_dim, policy_std, ka), Critic(in_dim, act_dim, kc), Value(in_dim, kv)


def save_model(path, actor, critic, obs_stats, goal_stats):
    tmp = path + ".tmp"
    eqx.tree_serialise_leaves(tmp, (actor, critic, obs_stats, goal_stats))
    os.replace(tmp, path)  # atomic: no half-written model survives a kill


# ---------------------------------------------------------------- checkpoints, interrupts, divergence
CHECKPOINT = "checkpoint.ckpt"


class Stopped(Exception):
    """Training stopped before its end (a signal, or NaN/inf): one line on stderr and exit with `code`."""

    def __init__(self, msg, code):
        super().__init__(msg)
        self.code = code


class Interrupts:
    """SIGINT / SIGTERM only set `signum`: the loop finishes its cycle, writes a checkpoint and stops.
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


def save_checkpoint(path, header, learner, buf: EpisodeBuffer, env_states):
    """Everything a run needs to continue bit for bit, in one file replaced atomically (written beside,
    fsynced, renamed: a kill at any moment leaves the previous checkpoint or the new one, never half of one).
    Layout: a JSON header line, then .npy records: the learner's arrays in leaf order, the filled rows of B
    and the pickled env states."""
    n = buf.size
    arrays = [np.asarray(x) for x in jax.tree_util.tree_leaves(eqx.filter(learner, eqx.is_array))]
    arrays += [x[:n] for x in buffer_arrays(buf)]
    arrays.append(np.frombuffer(pickle.dumps(env_states), np.uint8))
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as f:
        f.write(json.dumps(header | dict(script=SCRIPT, n_arrays=len(arrays), buffer_ptr=buf.ptr, buffer_size=n,
                                         buffer_added=buf.n_added)).encode() + b"\n")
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


def buffer_arrays(buf: EpisodeBuffer):
    return buf.obs, buf.ag, buf.g, buf.actions, buf.rewards


def restore_checkpoint(header, arrays, learner, buf: EpisodeBuffer):
    """Put the checkpoint's arrays into the fresh learner and buffer (same shapes, or one clear line)."""
    params, static = eqx.partition(learner, eqx.is_array)
    like, treedef = jax.tree_util.tree_flatten(params)
    n, k = header["buffer_size"], len(like)
    ok = len(arrays) == k + len(buffer_arrays(buf)) + 1 and all(
        a.shape == x.shape and a.dtype == x.dtype for a, x in zip(arrays[:k], like)) and all(
        a.shape == (n, *x.shape[1:]) for a, x in zip(arrays[k:-1], buffer_arrays(buf))) and n <= buf.capacity
    if not ok:
        raise UsageError("the checkpoint's arrays do not fit this run's networks and buffer")
    learner = eqx.combine(jax.tree_util.tree_unflatten(treedef, [jnp.asarray(a) if isinstance(x, jax.Array) else a
                                                            for a, x in zip(arrays[:k], like)]), static)
    for x, a in zip(buffer_arrays(buf), arrays[k:-1]):
        x[:n] = a
    buf.ptr, buf.size, buf.n_added = header["buffer_ptr"], n, header["buffer_added"]
    return learner, buf, pickle.loads(arrays[-1].tobytes())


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
    steps_per_cycle = args.episodes_per_cycle * gym.spec(args.env_id).max_episode_steps
    if header["global_step"] >= args.total_timesteps // steps_per_cycle * steps_per_cycle:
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
    env_id = resolve_env_id(cfg["env_id"])
    num_envs = args.num_envs or saved.get("num_envs") or math.gcd(args.n_eval_episodes, os.cpu_count() or 1)
    envs = make_vector_env(env_id, num_envs, args.seed)
    sp = envs.single_observation_space
    od, gd, ad = sp["observation"].shape[0], sp["desired_goal"].shape[0], envs.single_action_space.shape[0]
    actor, critic, _ = build_models(od, gd, ad, cfg["policy_std"], jax.random.PRNGKey(0))
    try:
        actor, critic, obs_stats, goal_stats = eqx.tree_deserialise_leaves(
            path, (actor, critic, stats_init(od), stats_init(gd)))
    except Exception as e:  # a truncated or foreign file
        raise UsageError(f"cannot load {path}: {type(e).__name__}: {e}".splitlines()[0]) from None
    res = evaluate(envs, actor, norm_params(obs_stats, goal_stats), args.n_eval_episodes, gym.spec(env_id).max_episode_steps)
    envs.close()
    print(f"{env_id} {path}: success_rate={res['success_rate']:.3f} success_rate_any={res['success_rate_any']:.3f} "
          f"episodic_return={res['episodic_return']:.2f} over {args.n_eval_episodes} episodes"
          + (f" (at save time, same seeds: success_rate={saved['success_rate']:.3f} "
             f"episodic_return={saved['episodic_return']:.2f})" if saved and saved["num_envs"] == num_envs else ""))
    return res


# ---------------------------------------------------------------- training loop (Alg. 2 with HER, Sec. 5.3)
def train(args: Args, run_dir=None, checkpoint=None):
    """Algorithm 2 with HER in a new run folder, or, with `run_dir` and `checkpoint` (from load_run), the
    continuation of an interrupted run in its own folder, bit for bit."""
    E, T = args.episodes_per_cycle, gym.spec(args.env_id).max_episode_steps
    steps_per_cycle = E * T
    num_cycles = args.total_timesteps // steps_per_cycle
    if run_dir is None:
        run_name = f"{args.env_id.split(':')[-1]}__{args.exp_name}__{args.seed}__{int(time.time())}"  # no module: prefix
        run_dir = os.path.join("runs", run_name)
        try:
            os.makedirs(run_dir)
            with open(os.path.join(run_dir, "config.json"), "w") as f:
                json.dump(asdict(args) | dict(script=SCRIPT, episode_steps=T), f, indent=2)
        except OSError as e:
            raise UsageError(f"cannot create run folder {run_dir}: {e.strerror}") from None
    ckpt_path = os.path.join(run_dir, CHECKPOINT)

    envs = make_vector_env(args.env_id, args.num_envs, args.seed, args.capture_video)  # fork before JAX threads
    compute_reward = make_env(args.env_id)().unwrapped.compute_reward  # vectorised over a batch
    sp = envs.single_observation_space
    od, gd, ad = sp["observation"].shape[0], sp["desired_goal"].shape[0], envs.single_action_space.shape[0]
    rng = np.random.default_rng(args.seed)
    actor, critic, value = build_models(od, gd, ad, args.policy_std, jax.random.PRNGKey(args.seed))
    pi_opt, q_opt, v_opt = optax.adam(args.policy_lr), optax.adam(args.critic_lr), optax.adam(args.vf_lr)
    pi_state, q_state, v_state = (o.init(eqx.filter(m, eqx.is_array)) for o, m in
                                  ((pi_opt, actor), (q_opt, critic), (v_opt, value)))
    learner = (actor, critic, critic, value, pi_state, q_state, v_state, stats_init(od), stats_init(gd))
    buf = EpisodeBuffer(args.buffer_size // T, T, od, gd, ad)
    print(f"replay buffer: {sum(x.nbytes for x in buffer_arrays(buf)) / 2**20:.1f} MiB for {buf.capacity} episodes "
          f"({buf.capacity * T} transitions)", file=sys.stderr)  # allocated in full here: it never grows
    start_cycle, global_step, elapsed, last_eval, ckpt_step = 0, 0, 0.0, {}, None
    if checkpoint is not None:
        header, arrays = checkpoint
        learner, buf, env_states = restore_checkpoint(header, arrays, learner, buf)
        envs.set_attr("state", env_states["train"])
        rng.bit_generator.state = header["rng"]
        start_cycle, global_step, elapsed, last_eval = (header[k] for k in ("cycle", "global_step", "elapsed",
                                                                            "last_eval"))
        ckpt_step = global_step
    actor, critic, critic_target, value, pi_state, q_state, v_state, obs_stats, goal_stats = learner
    future_p = 1 - 1 / (1 + args.her_k) if args.her else 0.0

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
    print(f"{args.env_id}: {num_cycles} cycles x {steps_per_cycle} steps, {args.num_envs} envs, nu={args.nu}, "
          f"run folder {run_dir}" + (f", resumed at step {global_step}" if checkpoint else ""), file=sys.stderr)
    bar = tqdm(total=num_cycles * steps_per_cycle, initial=global_step, unit="step",
               disable=not sys.stderr.isatty(), dynamic_ncols=True)
    interrupts = Interrupts()
    start = time.time() - elapsed
    try:
        for cycle in range(start_cycle, num_cycles):
            epoch = cycle // args.cycles_per_epoch
            nu = nu_at(epoch, args)
            t0 = time.time()
            norm = norm_params(obs_stats, goal_stats)
            ep = run_episodes(envs, make_policy(actor, norm, rng, envs.single_action_space, args.strong_exploration), E, T)
            global_step += steps_per_cycle
            t_rollout = time.time() - t0

            buf.add(ep.obs, ep.ag, np.repeat(ep.goal[:, None], T, 1), ep.action_exec, ep.reward)  # Alg. 2 line 9
            # Appendix A.4: update the normaliser once per cycle from this cycle's states and HER-sampled goals.
            slots = (buf.ptr - E + np.arange(E)) % buf.capacity
            fresh = her_sample(buf, rng.choice(slots, steps_per_cycle), rng.integers(0, T, steps_per_cycle), rng,
                               future_p, compute_reward)
            obs_stats, goal_stats = stats_update(obs_stats, ep.obs), stats_update(goal_stats, fresh.goal)
            norm = norm_params(obs_stats, goal_stats)

            t0 = time.time()
            batches = sample_batches(buf, rng, args.critic_iters, args.batch_size, future_p, compute_reward)
            critic, critic_target, q_state, qf_loss = critic_phase(critic, critic_target, q_state, actor, norm, batches,
                                                                   args.gamma, args.polyak, args.clip_target, q_opt)
            qf_loss = float(qf_loss)
            t_critic = time.time() - t0

            t0 = time.time()
            adv, ret, _ = advantages(value, norm, ep.obs, ep.goal, ep.reward, args.gamma, args.gae_lambda)
            obs_flat, goal_flat = ep.obs[:, :-1].reshape(E * T, od), np.repeat(ep.goal, T, 0)
            data = OnPolicyBatch(obs_flat, goal_flat, ep.action.reshape(E * T, ad), adv.T.reshape(-1))
            qb = sample_batches(buf, rng, args.pi_iters, args.batch_size, future_p, compute_reward, args.eta == "recent")
            nu_j = jnp.asarray(nu, jnp.float32)  # an array, not a static value: annealing never recompiles
            actor, pi_state, pstats = policy_phase(actor, pi_state, critic, norm, data, qb.obs, qb.goal, nu_j, nu_j,
                                                   args.clip_coef, args.target_kl, pi_opt)  # Alg. 2 line 18: b = nu
            pstats = {k: float(v) for k, v in pstats.items()}
            t_policy = time.time() - t0

            t0 = time.time()
            value, v_state, v_loss = value_phase(value, v_state, norm, obs_flat, goal_flat, ret.T.reshape(-1),
                                                 args.v_iters, v_opt)
            v_loss = float(v_loss)
            t_value = time.time() - t0

            # A NaN or inf stops the run before it is logged or checkpointed: the last checkpoint stays good.
            bad = first_nonfinite({"observations": ep.obs, "achieved goals": ep.ag, "critic loss": qf_loss,
                                   "policy loss": pstats["policy_loss"], "value loss": v_loss,
                                   "critic parameters": critic, "policy parameters": actor, "value parameters": value})
            if bad:
                kept = f"the last good checkpoint is {ckpt_path} (step {ckpt_step})" if ckpt_step else "no checkpoint was written"
                raise Stopped(f"error: NaN or inf in the {bad} at step {global_step} (cycle {cycle}); "
                              f"stopped, nothing saved from this cycle; {kept}", 1)

            is_eval = (cycle + 1) % args.cycles_per_epoch == 0 or cycle == num_cycles - 1
            if is_eval:
                frames = [] if args.capture_video else None
                last_eval = evaluate(envs, actor, norm, args.n_eval_episodes, T, frames)
                if frames:
                    os.makedirs(os.path.join(run_dir, "videos"), exist_ok=True)
                    write_video(os.path.join(run_dir, "videos", f"eval_{global_step:09d}.mp4"), frames,
                                envs.metadata.get("render_fps", 25))
            sps = global_step / (time.time() - start)
            row = {"global_step": global_step, "epoch": epoch, "cycle": cycle, "wall_time": round(time.time() - start, 3),
                   "charts/nu": nu, "charts/episodic_return": float(ep.reward.sum(1).mean()),
                   "charts/success_rate": float(ep.success.mean()), "charts/success_rate_any": float(ep.success_any.mean()),
                   "eval/success_rate": last_eval["success_rate"] if is_eval else "",
                   "eval/success_rate_any": last_eval["success_rate_any"] if is_eval else "",
                   "eval/episodic_return": last_eval["episodic_return"] if is_eval else "",
                   "losses/qf_loss": qf_loss, "losses/value_loss": v_loss,
                   **{f"losses/{k}": v for k, v in pstats.items()},
                   "charts/policy_std": float(np.exp(np.asarray(actor.log_std)).mean()), "charts/SPS": int(sps),
                   "time/rollout": t_rollout, "time/critic": t_critic, "time/policy": t_policy, "time/value": t_value}
            for k, v in row.items():
                if k not in ("global_step", "epoch", "cycle", "wall_time") and v != "":
                    writer.add_scalar(k, v, global_step)
            if csv_writer is None:
                csv_writer = csv.DictWriter(csv_file, fieldnames=list(row))
                csv_writer.writeheader()
            csv_writer.writerow(row)
            csv_file.flush()
            bar.update(steps_per_cycle)
            bar.set_postfix(dict(SPS=int(sps), success=f"{row['charts/success_rate']:.2f}",
                                 eval=f"{last_eval.get('success_rate', float('nan')):.2f}", nu=nu))
            if bar.disable and is_eval:
                print(f"epoch {epoch} step {global_step}: eval/success_rate={last_eval['success_rate']:.3f} "
                      f"charts/success_rate={row['charts/success_rate']:.3f} SPS={int(sps)}", file=sys.stderr)

            last = cycle == num_cycles - 1
            every = args.checkpoint_every * args.cycles_per_epoch
            if interrupts.signum or (every and ((cycle + 1) % every == 0 or last)):
                learner = (actor, critic, critic_target, value, pi_state, q_state, v_state, obs_stats, goal_stats)
                header = dict(config=asdict(args), global_step=global_step, cycle=cycle + 1,
                              elapsed=time.time() - start, last_eval={k: float(v) for k, v in last_eval.items()},
                              rng=rng.bit_generator.state)
                save_checkpoint(ckpt_path, header, learner, buf, dict(train=envs.get_attr("state")))
                ckpt_step = global_step
                if args.keep_checkpoints:
                    os.makedirs(os.path.join(run_dir, "models"), exist_ok=True)
                    save_model(os.path.join(run_dir, "models", f"model_{global_step:09d}.eqx"), actor, critic,
                               obs_stats, goal_stats)
            if interrupts.signum and not last:
                name = signal.Signals(interrupts.signum).name
                raise Stopped(f"{name} at step {global_step} (cycle {cycle}): checkpoint written; "
                              f"resume with: python {SCRIPT} --resume {run_dir}", 128 + interrupts.signum)

        if args.save_model:
            path = os.path.join(run_dir, "model.eqx")
            save_model(path, actor, critic, obs_stats, goal_stats)
            envs.reset(seed=args.seed)  # the evaluation that --eval-model repeats, to the bit, in a fresh process
            save_json(path[:-4] + ".json", dict(seed=args.seed, num_envs=args.num_envs, n_eval_episodes=args.n_eval_episodes)
                      | evaluate(envs, actor, norm_params(obs_stats, goal_stats), args.n_eval_episodes, T))
            print(f"model saved to {path}", file=sys.stderr)
    finally:
        interrupts.restore()
        bar.close()
        writer.close()
        csv_file.close()
        envs.close()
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
