"""Replay buffer design benchmark: host numpy vs. device-resident vs. the hybrid ``ReplayBuffer``.

Measures (obs 39, act 4, MetaWorld-sized): ``add`` throughput with B = 8 and 16 envs per step; the
cost of a ``data()`` view for ``update_many`` after 500 env steps; relabelling with a PEBBLE-sized
reward model (ensemble of 3 x MLP 3x256, tanh output) on the device mirror vs. a host-resident
buffer (chunks shipped to the device and back). Default: capacity and relabel sizes of 100k (< 1
min on 2 cores); ``--full``: 1M. Prints tables, writes ``runs/benchmarks/bench_replay.json``.
"""

from __future__ import annotations

import argparse
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.tree_util import Partial

from benchmarks.common import print_table, timeit, write_json
from varp_jax.networks import MLP, concat
from varp_jax.replay import ReplayBuffer

OBS, ACT = 39, 4


def make_reward_fn(key: jax.Array, ensemble: int = 3) -> Partial:
    """PEBBLE-like reward ensemble ``r(obs [N, d], act [N, a]) -> [N]`` (mean of members)."""
    net = MLP((256, 256, 256), 1, output_activation=jnp.tanh)
    params = jax.vmap(lambda k: net.init(k, jnp.zeros((1, OBS + ACT))))(jax.random.split(key, ensemble))

    def apply(p, obs, act):
        return jnp.mean(jax.vmap(lambda q: net.apply(q, concat(obs, act))[:, 0])(p), axis=0)

    return Partial(jax.jit(apply), params)


def _rows(rng: np.random.Generator, b: int) -> dict[str, np.ndarray]:
    return dict(obs=rng.standard_normal((b, OBS), np.float32),
                act=rng.uniform(-1, 1, (b, ACT)).astype(np.float32),
                next_obs=rng.standard_normal((b, OBS), np.float32), true_reward=np.ones(b, np.float32),
                terminated=np.zeros(b, np.float32), truncated=np.zeros(b, np.float32))


@functools.partial(jax.jit, donate_argnums=(0,))
def _dev_add(dev: dict, idx: jax.Array, rows: dict) -> dict:
    return {k: dev[k].at[idx].set(rows[k]) for k in dev}


def bench_add(capacity: int, steps: int) -> list[dict]:
    rng, out = np.random.default_rng(0), []
    for b in (8, 16):
        batches = [_rows(rng, b) for _ in range(64)]
        buf = ReplayBuffer(OBS, ACT, capacity)
        for i in range(200):  # warm-up
            buf.add(**batches[i % 64])
        t0 = time.perf_counter()
        for i in range(steps):
            buf.add(**batches[i % 64])
        t = time.perf_counter() - t0
        out.append({"design": "host numpy (ReplayBuffer.add)", "B": b, "steps_per_s": steps / t,
                    "us_per_step": 1e6 * t / steps})
        dev = {k: jnp.zeros((capacity, *v.shape[1:])) for k, v in batches[0].items()}
        dev = _dev_add(dev, jnp.arange(b), batches[0])  # compile
        t0 = time.perf_counter()
        for i in range(steps):
            dev = _dev_add(dev, jnp.asarray((i * b + np.arange(b)) % capacity), batches[i % 64])
        jax.block_until_ready(dev)
        t = time.perf_counter() - t0
        out.append({"design": "device-resident (jitted scatter per step)", "B": b, "steps_per_s": steps / t,
                    "us_per_step": 1e6 * t / steps})
    return out


def bench_data(capacity: int) -> list[dict]:
    rng, out = np.random.default_rng(1), []
    buf = ReplayBuffer(OBS, ACT, capacity)
    chunk = _rows(rng, 10_000)
    for _ in range(capacity // 10_000):
        buf.add(**chunk)
    jax.block_until_ready(buf.data())  # first call: full upload

    def hybrid() -> None:
        for _ in range(500):
            buf.add(**{k: v[:16] for k, v in chunk.items()})
        t0 = time.perf_counter()
        jax.block_until_ready(buf.data())
        holder.append(time.perf_counter() - t0)

    holder: list[float] = []
    for _ in range(4):
        hybrid()
    out.append({"design": "hybrid: push 500x16 new rows", "capacity": capacity, "ms": 1e3 * min(holder[1:])})
    host = buf._host
    t = timeit(lambda: jax.block_until_ready([jnp.array(host[k]) for k in host]), repeats=3)
    out.append({"design": "host numpy: full upload per data()", "capacity": capacity, "ms": 1e3 * t})
    return out


def bench_relabel(sizes: list[int]) -> list[dict]:
    fn, rng, out = make_reward_fn(jax.random.key(0)), np.random.default_rng(2), []
    for n in sizes:
        buf = ReplayBuffer(OBS, ACT, n)
        chunk = _rows(rng, 10_000)
        for _ in range(n // 10_000):
            buf.add(**chunk)
        jax.block_until_ready(buf.data())
        t = timeit(lambda buf=buf: (buf.relabel(fn, chunk_size=100_000), jax.block_until_ready(buf.data())),
                   repeats=2)
        out.append({"design": "device mirror (ReplayBuffer.relabel)", "N": n, "ms": 1e3 * t})
        host = buf._host

        def host_relabel(host=host, n=n) -> None:
            for s in range(0, n, 100_000):
                host["learned_reward"][s:s + 100_000] = np.asarray(
                    fn(jnp.asarray(host["obs"][s:s + 100_000]), jnp.asarray(host["act"][s:s + 100_000])))

        out.append({"design": "host numpy (chunks to device and back)", "N": n,
                    "ms": 1e3 * timeit(host_relabel, repeats=2)})
        del buf
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--full", action="store_true", help="1M capacity and relabel of 100k and 1M")
    args = p.parse_args()
    capacity = 1_000_000 if args.full else 100_000
    add_rows = bench_add(capacity, steps=2000)
    print_table(add_rows, f"add throughput (capacity {capacity:,})")
    data_rows = bench_data(capacity)
    print_table(data_rows, "cost of a data() view for update_many every 500 env steps")
    relabel_rows = bench_relabel([100_000, 1_000_000] if args.full else [20_000, 100_000])
    print_table(relabel_rows, "relabel, reward ensemble 3 x MLP(3x256)")
    write_json("bench_replay", add_rows + data_rows + relabel_rows, full=args.full)


if __name__ == "__main__":
    main()
