"""Hindsight PPGI: Proximal Policy Gradient Interpolation with Hindsight Experience Replay.

Thesis "Proximal Policy Gradient Interpolation", Sec. 5.3: Algorithm 2 (PPGI) whose replay buffer B
holds HER-relabelled transitions (Algorithm 1, `future` strategy). Each cycle the policy collects 50
episodes, an off-policy critic Q_w is fit on hindsight transitions, and the policy follows

    (1 - nu) * PPO-clip(A_hat)  +  nu * mean_j Q_w(s_j, g_j, mu_theta(s_j, g_j))      (Eq. 36)

`nu = 0` is exactly PPO (HER has no effect); `nu = 1` is the "DDPG variant" of Sec. 5.2.1.
Usage: python ppgi_her.py --env-id FetchPush-v2 --nu 0.8
"""
import contextlib
import csv
import io
import json
import math
import os
import re
import sys
import time
from dataclasses import asdict, dataclass
from typing import Literal, NamedTuple, Optional

import equinox as eqx
import gymnasium as gym
import jax
import jax.numpy as jnp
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


def make_env(env_id: str):
    def thunk():
        _register_robotics()
        return gym.make(env_id)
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


def run_episodes(envs, policy, n_episodes, T) -> Episodes:
    """Fixed-length episodes on all envs at once, all reset together (no transition crosses a reset).
    `policy(obs, goal) -> action` is called once per vector step for all envs."""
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


def evaluate(envs, actor, norm, n_episodes, T):
    ep = run_episodes(envs, make_policy(actor, norm, None, None, deterministic=True), n_episodes, T)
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
    return Args(**asdict(args) | dict(
        env_id=env_id, num_envs=num_envs,
        nu=args.nu if args.nu is not None else (0.4 if reach else 0.8),
        batch_size=args.batch_size or (256 if reach else 1024),
        cycles_per_epoch=args.cycles_per_epoch or (10 if reach else 16)))


def make_vector_env(env_id, num_envs, seed):
    fns = [make_env(env_id) for _ in range(num_envs)]
    mode = gym.vector.AutoresetMode.DISABLED  # we reset all envs together after each fixed-length episode
    envs = (gym.vector.SyncVectorEnv(fns, autoreset_mode=mode) if num_envs == 1
            else gym.vector.AsyncVectorEnv(fns, autoreset_mode=mode, context="fork"))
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


def evaluate_saved(args: Args):
    """--eval-model: rebuild the networks from the run's config.json, load the weights and evaluate."""
    path = args.eval_model
    cfg_path = os.path.join(os.path.dirname(os.path.abspath(path)), "config.json")
    if not os.path.isfile(path):
        raise UsageError(f"no saved model at {path}")
    check_positive(args, ("n_eval_episodes", "num_envs"))
    try:
        with open(cfg_path) as f:
            cfg = json.load(f)
        env_id = cfg["env_id"]
        assert cfg["script"] == SCRIPT
    except (OSError, ValueError, KeyError, AssertionError):
        raise UsageError(f"{cfg_path} is missing or is not the config of a {SCRIPT} run") from None
    env_id = resolve_env_id(env_id)
    num_envs = args.num_envs or math.gcd(args.n_eval_episodes, os.cpu_count() or 1)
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
          f"episodic_return={res['episodic_return']:.2f} over {args.n_eval_episodes} episodes")
    return res


# ---------------------------------------------------------------- training loop (Alg. 2 with HER, Sec. 5.3)
def train(args: Args):
    E, T = args.episodes_per_cycle, gym.spec(args.env_id).max_episode_steps
    steps_per_cycle = E * T
    num_cycles = args.total_timesteps // steps_per_cycle
    run_name = f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = os.path.join("runs", run_name)
    try:
        os.makedirs(run_dir)
    except OSError as e:
        raise UsageError(f"cannot create run folder {run_dir}: {e.strerror}") from None
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(asdict(args) | dict(script=SCRIPT, episode_steps=T), f, indent=2)

    envs = make_vector_env(args.env_id, args.num_envs, args.seed)  # fork the workers before JAX starts threads
    compute_reward = make_env(args.env_id)().unwrapped.compute_reward  # vectorised over a batch
    sp = envs.single_observation_space
    od, gd, ad = sp["observation"].shape[0], sp["desired_goal"].shape[0], envs.single_action_space.shape[0]
    rng = np.random.default_rng(args.seed)
    actor, critic, value = build_models(od, gd, ad, args.policy_std, jax.random.PRNGKey(args.seed))
    critic_target = critic
    pi_opt, q_opt, v_opt = optax.adam(args.policy_lr), optax.adam(args.critic_lr), optax.adam(args.vf_lr)
    pi_state, q_state, v_state = (o.init(eqx.filter(m, eqx.is_array)) for o, m in
                                  ((pi_opt, actor), (q_opt, critic), (v_opt, value)))
    buf = EpisodeBuffer(args.buffer_size // T, T, od, gd, ad)
    obs_stats, goal_stats = stats_init(od), stats_init(gd)
    future_p = 1 - 1 / (1 + args.her_k) if args.her else 0.0

    from tensorboardX import SummaryWriter  # noqa: PLC0415 - only a training run writes events
    from tqdm import tqdm  # noqa: PLC0415
    writer = SummaryWriter(run_dir)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in asdict(args).items()))
    csv_file = open(os.path.join(run_dir, "progress.csv"), "w", newline="")
    csv_writer = None
    print(f"{args.env_id}: {num_cycles} cycles x {steps_per_cycle} steps, {args.num_envs} envs, nu={args.nu}, "
          f"run folder {run_dir}", file=sys.stderr)
    bar = tqdm(total=num_cycles * steps_per_cycle, unit="step", disable=not sys.stderr.isatty(), dynamic_ncols=True)
    start, global_step, last_eval = time.time(), 0, {}

    for cycle in range(num_cycles):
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

        is_eval = (cycle + 1) % args.cycles_per_epoch == 0 or cycle == num_cycles - 1
        if is_eval:
            last_eval = evaluate(envs, actor, norm, args.n_eval_episodes, T)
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
        if not bar.disable:
            continue
        if is_eval:
            print(f"epoch {epoch} step {global_step}: eval/success_rate={last_eval['success_rate']:.3f} "
                  f"charts/success_rate={row['charts/success_rate']:.3f} SPS={int(sps)}", file=sys.stderr)

    bar.close()
    if args.save_model:
        save_model(os.path.join(run_dir, "model.eqx"), actor, critic, obs_stats, goal_stats)
        print(f"model saved to {os.path.join(run_dir, 'model.eqx')}", file=sys.stderr)
    writer.close()
    csv_file.close()
    envs.close()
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
        return evaluate_saved(args) if args.eval_model else train(resolve_args(args))
    except UsageError as e:
        print(f"{SCRIPT}: error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
