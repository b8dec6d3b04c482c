"""The replay buffer's memory and the cost of checkpointing it when full.

For each script, a buffer of --buffer-size transitions is allocated as the script allocates it, filled with
random data (so every page is touched), and written as a checkpoint as the script writes one; we report
the buffer's bytes, the process's resident memory before and after, and the checkpoint's size and write and
read times. Usage: python benchmarks/memory.py [--buffer-size 1000000]
"""

import os
import pickle
import sys
import tempfile
import time

import equinox as eqx
import jax
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from cli import Parser, usage_errors  # noqa: E402

import ppgi  # noqa: E402
import ppgi_her  # noqa: E402


def rss_mib():
    with open("/proc/self/status") as f:
        return next(int(ln.split()[1]) for ln in f if ln.startswith("VmRSS")) / 1024


def measure(name, make, fill, save, load):
    r0 = rss_mib()
    buf = make()
    buf = fill(buf)
    r1 = rss_mib()
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "checkpoint.ckpt")
        t = time.time()
        save(path, buf)
        t_write = time.time() - t
        t = time.time()
        load(path)
        t_read = time.time() - t
        size = os.path.getsize(path) / 2**20
    print(
        f"{name}: buffer arrays {buffer_mib(buf):.1f} MiB; resident memory +{r1 - r0:.0f} MiB when full; "
        f"checkpoint {size:.1f} MiB, written in {t_write:.2f} s, read in {t_read:.2f} s"
    )


def buffer_mib(buf):
    arrays = buf[:5] if isinstance(buf, ppgi_her.EpisodeBuffer) else buf.data
    return sum(x.nbytes for x in arrays) / 2**20


def save_checkpoint(script):
    """A checkpoint as the script's Run.end_round writes one, with an empty learner: the buffer cut to its
    filled rows, one pickle written atomically."""

    def save(path, buf):
        tree = ((), script.filled(buf))
        arrays = [np.asarray(x) for x in jax.tree.leaves(eqx.filter(tree, eqx.is_array_like))]
        state = dict(
            script=script.SCRIPT,
            config={},
            global_step=0,
            elapsed=0.0,
            progress_bytes=0,
            columns=None,
            host={},
            arrays=arrays,
        )
        script.write_atomic(path, lambda f: pickle.dump(state, f, protocol=pickle.HIGHEST_PROTOCOL))

    return save


def read_checkpoint(path):
    with open(path, "rb") as f:
        return pickle.load(f)


def main():
    ap = Parser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--buffer-size", type=int, default=1_000_000)
    with usage_errors("memory.py"):
        n = ap.parse_args().buffer_size
    rng = np.random.default_rng(0)

    # ppgi_her.py, FetchPush-v4: obs 25, goal 3, action 4, 50-step episodes
    T = 50

    def her_fill(buf):
        capacity = len(buf.rewards)
        for i in range(0, capacity, 500):
            k = min(500, capacity - i)
            buf = ppgi_her.buffer_add(
                buf,
                rng.random((k, T + 1, 25), np.float32),
                rng.random((k, T + 1, 3), np.float32),
                rng.random((k, T, 3), np.float32),
                rng.random((k, T, 4), np.float32),
                rng.random((k, T), np.float32),
            )
        return buf

    measure(
        f"ppgi_her.py FetchPush-v4, {n} transitions",
        lambda: ppgi_her.buffer_init(n // T, T, 25, 3, 4),
        her_fill,
        save_checkpoint(ppgi_her),
        read_checkpoint,
    )

    # ppgi.py / ppgi_cv.py, HalfCheetah-v5: obs 17, action 6; kept on the device
    def loco_fill(buf):
        for i in range(0, n, 100_000):
            k = min(100_000, n - i)
            batch = ppgi.Transition(
                rng.random((k, 17), np.float32),
                rng.random((k, 6), np.float32),
                rng.random(k, np.float32),
                rng.random((k, 17), np.float32),
                np.zeros(k, np.float32),
            )
            buf = ppgi.buffer_add(buf, batch)
        jax.block_until_ready(buf)
        return buf

    measure(
        f"ppgi.py HalfCheetah-v5, {n} transitions",
        lambda: ppgi.buffer_init(n, 17, 6),
        loco_fill,
        save_checkpoint(ppgi),
        read_checkpoint,
    )


if __name__ == "__main__":
    main()
