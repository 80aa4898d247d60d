"""SAC update throughput: one jitted step per call vs. K fused steps per call (``update_many``).

``python -m benchmarks.bench_sac`` (tiny nets, < 1 min on 2 CPU cores) or ``--full`` (MetaWorld
3x256 / batch 512, obs 39, act 4 and DMC walker 2x1024 / batch 1024, obs 24, act 6; K = 1, 10, 100,
1000). ``--ks`` overrides the K list. Prints a table and writes ``runs/benchmarks/bench_sac.json``.
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp

from benchmarks.common import print_table, timeit, write_json
from varp_jax import sac


def _data(key: jax.Array, obs_dim: int, act_dim: int, capacity: int) -> sac.ReplayData:
    k = jax.random.split(key, 4)
    return sac.ReplayData(obs=jax.random.normal(k[0], (capacity, obs_dim)),
                          act=jax.random.uniform(k[1], (capacity, act_dim), minval=-1, maxval=1),
                          reward=jax.random.normal(k[2], (capacity,)),
                          next_obs=jax.random.normal(k[3], (capacity, obs_dim)),
                          terminated=jnp.zeros((capacity,)), size=jnp.asarray(capacity, jnp.int32))


def bench_setting(name: str, cfg: sac.SACConfig, obs_dim: int, act_dim: int, ks: list[int],
                  repeats: int) -> list[dict]:
    data = _data(jax.random.key(0), obs_dim, act_dim, capacity=100_000)
    state = sac.init(jax.random.key(1), obs_dim, act_dim, cfg)
    key = jax.random.key(2)
    holder = {"state": state}
    rows = []
    # baseline: one jitted batch sampling + one jitted ``update`` per gradient step
    k_base = min(ks[-1], 20)
    sample = jax.jit(sac.sample_batch, static_argnames=("batch_size",))

    def single_steps() -> None:
        s = holder["state"]
        for step_key in jax.random.split(key, k_base):
            ks_, ku = jax.random.split(step_key)
            s, _ = sac.update(s, sample(data, ks_, batch_size=cfg.batch_size), ku, cfg)
        holder["state"] = jax.block_until_ready(s)

    t = timeit(single_steps, repeats=repeats)
    rows.append({"setting": name, "mode": "sample+update x K calls", "K": k_base,
                 "ms_per_update": 1e3 * t / k_base, "updates_per_s": k_base / t})
    for k in ks:
        def fused(k: int = k) -> None:
            s, _ = sac.update_many(holder["state"], data, key, cfg, num_steps=k)
            holder["state"] = jax.block_until_ready(s)

        t = timeit(fused, repeats=repeats)
        rows.append({"setting": name, "mode": "update_many", "K": k, "ms_per_update": 1e3 * t / k,
                     "updates_per_s": k / t})
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--full", action="store_true", help="real network/batch sizes, K up to 1000")
    p.add_argument("--ks", type=int, nargs="*", default=None, help="fused step counts K")
    p.add_argument("--settings", nargs="*", default=None, help="subset of setting names")
    args = p.parse_args()
    if args.full:
        settings = {"metaworld": (sac.sac_preset("metaworld"), 39, 4),
                    "dmc_walker": (sac.sac_preset("walker"), 24, 6)}
        ks, repeats = args.ks or [1, 10, 100, 1000], 2
    else:
        tiny = dataclasses.replace(sac.sac_preset("metaworld"), hidden=(64, 64), batch_size=128)
        settings = {"tiny_metaworld_dims": (tiny, 39, 4)}
        ks, repeats = args.ks or [1, 10, 100], 3
    rows = []
    for name, (cfg, o, a) in settings.items():
        if args.settings and name not in args.settings:
            continue
        rows += bench_setting(name, cfg, o, a, ks, repeats)
        print_table(rows, "SAC updates/s (best of repeats, after warm-up)")
    write_json("bench_sac", rows, full=args.full)


if __name__ == "__main__":
    main()
