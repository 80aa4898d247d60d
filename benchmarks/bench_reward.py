"""Reward-model throughput: VARP updates/s and relabel-style ``predict`` throughput.

``python -m benchmarks.bench_reward [--full]``. Default sizes are small (CPU friendly); ``--full``
uses the B-Pref preset net (3 x 256) at 1M-transition relabels. Prints a table and writes JSON.
Also reports the loss/gradient scale of L_VLM for 50- vs 500-step segments, with and without
length normalisation. Never asserts a time.
"""

from __future__ import annotations

import argparse
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import print_table, timeit, write_json
from varp_jax import reward_model as rm

OBS, ACT = 17, 6  # cheetah


def _prefs(rng, b, t):
    f = lambda *s: jnp.asarray(rng.normal(size=s), jnp.float32)
    m = jnp.ones((b, t))
    return rm.PrefBatch(f(b, t, OBS), f(b, t, ACT), m, f(b, t, OBS), f(b, t, ACT), m,
                        jnp.asarray(rng.integers(0, 2, b), jnp.float32), jnp.ones(b))


def _run_updates(state, prefs, pol, cfg, n) -> None:
    for i in range(n):
        state, _ = rm.update(state, prefs, pol, jax.random.key(i), cfg)
    jax.block_until_ready(state.params)


def _run_predict(params, o, a) -> None:
    jax.block_until_ready(rm.predict(params, o, a))


def bench_updates(cfg: rm.RewardConfig, seg_lens, repeats: int) -> list[dict]:
    rows, rng = [], np.random.default_rng(0)
    for t in seg_lens:
        state = rm.init(jax.random.key(0), OBS, ACT, cfg)
        prefs = _prefs(rng, cfg.batch_size, t)
        pol = rm.Segments(*_prefs(rng, cfg.agent_num_segments, t)[:3])
        n = 5
        sec = timeit(partial(_run_updates, state, prefs, pol, cfg, n), repeats=repeats)
        rows.append({"what": "update (VARP)", "T": t, "batch": cfg.batch_size, "per_s": n / sec,
                     "transitions_per_s": n * t * (2 * cfg.batch_size + cfg.agent_num_segments) / sec})
    return rows


def bench_predict(cfg: rm.RewardConfig, sizes, repeats: int) -> list[dict]:
    rows, rng = [], np.random.default_rng(1)
    params = rm.init(jax.random.key(0), OBS, ACT, cfg).params
    for n in sizes:
        o = jnp.asarray(rng.normal(size=(n, OBS)), jnp.float32)
        a = jnp.asarray(rng.normal(size=(n, ACT)), jnp.float32)
        sec = timeit(partial(_run_predict, params, o, a), repeats=repeats)
        rows.append({"what": "predict (relabel)", "T": 1, "batch": n, "per_s": 1 / sec,
                     "transitions_per_s": n / sec})
    return rows


def scale_study(cfg: rm.RewardConfig, seg_lens=(50, 500), pairs: int = 64) -> list[dict]:
    """L_VLM and its gradient norm at init (one member) vs segment length, plain vs normalised."""
    rows, rng = [], np.random.default_rng(2)
    p = jax.tree.map(lambda x: x[0], rm.init(jax.random.key(3), OBS, ACT, cfg).params)
    for t in seg_lens:
        prefs = _prefs(rng, pairs, t)
        for norm in (False, True):
            loss, g = jax.value_and_grad(rm.varp_loss)(p, prefs, None, 0.0, norm)
            gn = float(jnp.sqrt(sum(jnp.sum(x**2) for x in jax.tree.leaves(g))))
            logit = rm.segment_returns(p, prefs.obs_b, prefs.act_b, None, norm) - rm.segment_returns(
                p, prefs.obs_a, prefs.act_a, None, norm)
            pol = rm.Segments(prefs.obs_a, prefs.act_a, prefs.mask_a)
            no_pairs = prefs._replace(weight=0 * prefs.weight)
            ga = jax.grad(rm.varp_loss)(p, no_pairs, pol, 1.0, norm)
            gan = float(jnp.sqrt(sum(jnp.sum(x**2) for x in jax.tree.leaves(ga))))
            rows.append({"T": t, "normalise": norm, "bt_loss": float(loss), "bt_grad_norm": gn,
                         "std_logit": float(jnp.std(logit)), "agent_grad_norm(lam=1)": gan})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--full", action="store_true", help="preset net 3x256, 1M relabel")
    args = ap.parse_args()
    preset = rm.RewardConfig()
    cfg = preset if args.full else rm.RewardConfig(hidden=(64, 64))
    sizes = (100_000, 1_000_000) if args.full else (100_000,)
    rows = bench_updates(cfg, (50, 500), repeats=2) + bench_predict(cfg, sizes, repeats=2)
    print_table(rows, f"reward model, ensemble {cfg.ensemble_size}, hidden {cfg.hidden}, "
                      f"{jax.default_backend()}")
    scale = scale_study(preset)
    print_table(scale, "L_VLM scale at init vs segment length (preset net)")
    write_json("bench_reward" + ("_full" if args.full else ""), rows, scale_study=scale,
               config={"hidden": cfg.hidden, "ensemble": cfg.ensemble_size, "batch": cfg.batch_size})


if __name__ == "__main__":
    main()
