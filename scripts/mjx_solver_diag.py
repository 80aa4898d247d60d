"""How the MJX constraint solver's iteration caps trade fidelity to dm_control against physics time.

``python scripts/mjx_solver_diag.py [--states 48] [--horizon 20] [--envs 64]`` (CPU JAX; about 5
minutes on 2 cores). For each NEWTON/LINESEARCH pair it prints:

* one control step from ``--states`` walker states reached by random actions in dm_control (0-400
  steps from a reset, most in floor contact): the largest observation error against dm_control and
  how many states exceed 1e-3 (``tests/test_mjx.py``'s tolerance);
* ``--horizon`` control steps of the same random actions from 32 such states: the median over states
  of the largest observation error after 1 / 5 / 10 / horizon steps, and how many states exceed 1e-2;
* the physics time: seconds per 20 batched control steps of ``--envs`` walkers (median of 8 calls
  after a compile), and that time relative to the last pair given.

It measures; it asserts nothing. The README's MJX section quotes its figures.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.bench_mjx import parse_solver, random_roll
from varp_jax.mjx.envs import dm_control_states, make_mjx_task, set_state


def _rollout(task, qpos, qvel, acts):
    def roll(st, a_seq):
        def body(s, a):
            s, out = task.step(s, a, jax.random.key(0))
            return s, out.next_obs

        return jax.lax.scan(body, st, a_seq)

    _, obs = jax.jit(roll)(set_state(task, qpos, qvel), jnp.asarray(acts.transpose(1, 0, 2), jnp.float32))
    return np.asarray(obs).transpose(1, 0, 2)


def _physics_seconds(task, b: int) -> float:
    roll = random_roll(task, b, 20)
    st = jax.jit(task.reset, static_argnums=1)(jax.random.key(0), b)
    st, _ = jax.block_until_ready(roll(st, jax.random.key(1)))
    times = []
    for i in range(8):
        t0 = time.perf_counter()
        st, _ = jax.block_until_ready(roll(st, jax.random.key(i + 2)))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--solver", nargs="+", type=parse_solver,
                   default=[(1, 1), (4, 8), (6, 12), (10, 8), (10, 20)],
                   help="NEWTON/LINESEARCH pairs; the last is the reference for the time ratio")
    p.add_argument("--states", type=int, default=48)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--envs", type=int, default=64)
    args = p.parse_args()
    one = dm_control_states("walker", "walk", args.states, max_warmup=400, seed=7)
    hor = dm_control_states("walker", "walk", 32, args.horizon, max_warmup=400, seed=11)
    q1, v1, a1, o1, ncon = one.qpos, one.qvel, one.acts, one.next_obs, one.ncon
    qh, vh, ah, oh = hor.qpos, hor.qvel, hor.acts, hor.next_obs
    n_in = sum(c > 0 for c in ncon)
    print(f"{args.states} one-step states: {n_in} in contact (at most {max(ncon)} contacts)")
    marks = sorted({m for m in (0, 4, 9) if m < args.horizon} | {args.horizon - 1})
    rows = []
    for it, ls in args.solver:
        task = make_mjx_task("walker", solver_iterations=it, ls_iterations=ls)
        e1 = np.abs(_rollout(task, q1, v1, a1)[:, 0] - o1[:, 0]).max(1)
        eh = np.abs(_rollout(task, qh, vh, ah) - oh).max(2)
        sec = _physics_seconds(task, args.envs)
        rows.append((it, ls, sec))
        bad = int((~(e1 <= 1e-3)).sum())  # a NaN (a diverged state) counts as above
        print(f"{it}/{ls}: one step: max error {e1.max():.1e}, above 1e-3 {bad}/{len(e1)}; "
              f"{args.horizon} steps: median error after " + "/".join(str(m + 1) for m in marks) + " "
              + " ".join(f"{np.median(eh[:, m]):.1e}" for m in marks)
              + f", above 1e-2 (or NaN) at the end {int((~(eh[:, -1] <= 1e-2)).sum())}/{len(eh)}; "
              f"physics {sec:.3f} s per 20 control steps of {args.envs} envs", flush=True)
    ref = rows[-1][2]
    print("physics time relative to " + f"{rows[-1][0]}/{rows[-1][1]}: "
          + ", ".join(f"{it}/{ls} {sec / ref:.2f}" for it, ls, sec in rows))


if __name__ == "__main__":
    main()
