"""Update kernels: each fused phase (one jitted lax.scan) against the same update run as one jitted call per
iteration, compile time of each phase, and phase time against batch size and iteration count.

The per-iteration version is the same kernel called with iters = 1 in a Python loop, so the two differ only
in how the loop runs (XLA's scan vs Python dispatch per step), not in the update itself.

    python benchmarks/kernels.py            # HalfCheetah-v5 shapes (obs 17, act 6), ppgi.py's kernels
"""

import dataclasses
import math
import os
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from cli import Parser, usage_errors  # noqa: E402

import ppgi  # noqa: E402

OD, AD = 17, 6


def timed(fn, repeat=3):
    """(first-call seconds, best steady seconds) of fn(), blocking on its outputs."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return first, best


def setup(n_buffer=100_000, steps=4000):
    actor, critic, value = ppgi.build_models(OD, AD, math.exp(-0.5), jax.random.PRNGKey(0))
    k = jax.random.split(jax.random.PRNGKey(1), 4)
    buf = ppgi.buffer_init(1_000_000, OD, AD)
    buf = ppgi.buffer_add(
        buf,
        ppgi.Transition(
            jax.random.normal(k[0], (n_buffer, OD)),
            jax.random.uniform(k[1], (n_buffer, AD)),
            jax.random.normal(k[2], (n_buffer,)),
            jax.random.normal(k[3], (n_buffer, OD)),
            jnp.zeros(n_buffer),
        ),
    )
    data = ppgi.OnPolicyBatch(
        np.asarray(buf.data.obs[:steps]), np.asarray(buf.data.action[:steps]), np.asarray(buf.data.reward[:steps])
    )
    return actor, critic, value, buf, data


def with_(**kw):
    """ppgi.py's defaults (Adam 1e-3 / 3e-4 / 1e-3, gamma 0.99, polyak 0.999, clip 0.2, target KL 0.01, eta
    random) with these iteration counts and batch sizes: the kernels' static argument."""
    return dataclasses.replace(ppgi.Args(), **kw)


def critic_fn(actor, critic, buf, iters, batch, per_iter):
    args = with_(critic_iters=iters, batch_size=batch)
    state = optax.adam(args.critic_lr).init(eqx.filter(critic, eqx.is_array))
    keys = jax.random.split(jax.random.PRNGKey(2), iters)

    def fused():
        return ppgi.critic_phase(critic, critic, state, actor, buf, keys[0], args)

    def looped():
        one = with_(critic_iters=1, batch_size=batch)
        c, t, s = critic, critic, state
        for k in keys:
            c, t, s, loss = ppgi.critic_phase(c, t, s, actor, buf, k, one)
        return c, loss

    return looped if per_iter else fused


def policy_fn(actor, critic, buf, data, iters, m, per_iter, nu=1.0, target_kl=0.01):
    args = with_(pi_iters=iters, policy_batch_size=m, target_kl=target_kl)
    state = optax.adam(args.policy_lr).init(eqx.filter(actor, eqx.is_array))
    nu = jnp.float32(nu)  # nu = 1 (the default here): no KL early stop, every iteration runs

    def fused():
        return ppgi.policy_phase(actor, state, critic, data, buf, jax.random.PRNGKey(3), nu, nu, args)

    def looped():
        one = with_(pi_iters=1, policy_batch_size=m)
        a, s = actor, state
        for k in jax.random.split(jax.random.PRNGKey(3), iters):
            a, s, st = ppgi.policy_phase(a, s, critic, data, buf, k, nu, nu, one)
        return a, st

    return looped if per_iter else fused


def value_fn(value, data, iters, per_iter):
    args = with_(v_iters=iters)
    state = optax.adam(args.vf_lr).init(eqx.filter(value, eqx.is_array))

    def fused():
        return ppgi.value_phase(value, state, data.obs, data.learning_signal, args)

    def looped():
        one = with_(v_iters=1)
        v, s = value, state
        for _ in range(iters):
            v, s, loss = ppgi.value_phase(v, s, data.obs, data.learning_signal, one)
        return v, loss

    return looped if per_iter else fused


def main():
    ap = Parser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--critic-iters", type=int, default=4000)
    ap.add_argument("--pi-iters", type=int, default=80)
    with usage_errors("kernels.py"):
        a = ap.parse_args()
    actor, critic, value, buf, data = setup()
    print(
        f"machine: {os.cpu_count()} cores, jax {jax.__version__} on {jax.devices()[0].platform}; ppgi.py kernels, "
        f"HalfCheetah shapes (obs {OD}, act {AD})\n"
    )
    print(
        "| phase | iterations | fused s (compile s) | per-iteration s | fused us/iter | per-iteration us/iter "
        "| speed-up |"
    )
    print("|---|---|---|---|---|---|---|")
    phases = [
        ("critic (batch 64)", a.critic_iters, lambda p: critic_fn(actor, critic, buf, a.critic_iters, 64, p)),
        ("policy (D 4000, M 4000)", a.pi_iters, lambda p: policy_fn(actor, critic, buf, data, a.pi_iters, 4000, p)),
        ("V (D 4000, --pi-iters steps)", a.pi_iters, lambda p: value_fn(value, data, a.pi_iters, p)),
    ]
    for name, iters, make in phases:
        f_first, f = timed(make(False))
        _, p = timed(make(True), repeat=1)
        print(
            f"| {name} | {iters} | {f:.3f} ({f_first - f:.2f}) | {p:.3f} | {1e6 * f / iters:.0f} | "
            f"{1e6 * p / iters:.0f} | {p / f:.1f}x |",
            flush=True,
        )

    print("\nCritic phase (fused) against batch size and iterations:\n")
    print("| batch | iterations | s | us/iter | us/iter/sample |")
    print("|---|---|---|---|---|")
    for batch, iters in [
        (64, 1000),
        (64, 4000),
        (256, 1000),
        (1024, 1000),
        (4096, 1000),
        (256, 40),
        (1024, 40),
        (4096, 40),
    ]:
        _, t = timed(critic_fn(actor, critic, buf, iters, batch, False))
        print(f"| {batch} | {iters} | {t:.3f} | {1e6 * t / iters:.0f} | {1e6 * t / iters / batch:.2f} |", flush=True)

    print("\nPolicy phase (fused, 80 iterations) against M (the Q-term batch):\n")
    print("| M | s | us/iter |")
    print("|---|---|---|")
    for m in (256, 1024, 4000):
        _, t = timed(policy_fn(actor, critic, buf, data, 80, m, False))
        print(f"| {m} | {t:.3f} | {1e6 * t / 80:.0f} |", flush=True)

    print(
        "\nPolicy phase (fused, 80 iterations, M 4000, nu = 0.5) against where the KL stop halts it (the steps after"
        " it are skipped by lax.cond, not computed and discarded; target KL -1 halts it at the first step):\n"
    )
    print("| target KL | steps taken | s |")
    print("|---|---|---|")
    for target_kl in (1e9, 1e-3, -1.0):
        fn = policy_fn(actor, critic, buf, data, 80, 4000, False, 0.5, target_kl)
        _, t = timed(fn)
        print(f"| {target_kl:g} | {int(fn()[2]['pi_iters'])} | {t:.3f} |", flush=True)


if __name__ == "__main__":
    main()
