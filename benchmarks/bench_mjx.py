"""MJX backend throughput: env steps/s of the batched MJX environments alone, and of the whole
jitted collect-and-learn chunk (policy, MJX step, reward prediction, ring insertion, SAC updates).

``python -m benchmarks.bench_mjx`` (CPU-sized: 8 and 32 environments) or ``--full`` (1024 and 4096,
for the GPU machine). Rows: ``env`` = ``lax.scan`` of ``task.step`` with random actions;
``loop`` = :func:`varp_jax.mjx.loop.run_chunks` with the DMC SAC preset at the MJX ``utd`` (1/16),
learned-reward prediction on. Compile time is reported separately and excluded from the rates.
The constraint solver runs a run's iterations (``--solver NEWTON/LINESEARCH``, default a run's
10/8); before 12-19 this benchmark ran 4/8, which the README's 12-17 MJX table used, and runs ran
10/20. Writes ``runs/benchmarks/bench_mjx.json``. Never asserts a time.
"""

from __future__ import annotations

import argparse
import itertools
import time

import jax
import jax.numpy as jnp
from jax.tree_util import Partial

from benchmarks.common import exclusive, print_table, write_json
from varp_jax import reward_model as rm
from varp_jax import sac
from varp_jax.config import RunConfig
from varp_jax.mjx.buffers import init_carry
from varp_jax.mjx.chunks import run_chunks
from varp_jax.mjx.envs import make_mjx_task, max_resets, stagger_offsets
from varp_jax.presets import MJX


def parse_solver(v: str) -> tuple[int, int]:
    """``NEWTON/LINESEARCH`` (e.g. ``10/8``) as two ints: the ``type`` of a ``--solver`` option."""
    parts = v.split("/")
    if len(parts) != 2 or not all(x.strip().isdigit() for x in parts):
        raise argparse.ArgumentTypeError(f"a NEWTON/LINESEARCH pair such as 10/8, not {v!r}")
    return int(parts[0]), int(parts[1])


def solver_of(task) -> str:
    """The task's solver caps as ``NEWTON/LINESEARCH`` (a row's ``solver`` field)."""
    return f"{task.mj_model.opt.iterations}/{task.mj_model.opt.ls_iterations}"


def random_roll(task, b: int, steps: int):
    """A jitted ``(state, key) -> (state, mean rewards)``: ``steps`` batched control steps of ``b``
    environments with uniform random actions (also used by ``scripts/mjx_solver_diag.py``)."""

    @jax.jit
    def roll(state, key):
        def body(s, k):
            k1, k2 = jax.random.split(k)
            a = jax.random.uniform(k1, (b, task.act_dim), minval=-1, maxval=1)
            s, out = task.step(s, a, k2)
            return s, out.reward.mean()

        return jax.lax.scan(body, state, jax.random.split(key, steps))

    return roll


def bench_env(task, b: int, steps: int, lock: str | None = None) -> dict:
    roll = random_roll(task, b, steps)
    state = jax.jit(task.reset, static_argnums=1)(jax.random.key(0), b)
    t0 = time.perf_counter()
    state, r = jax.block_until_ready(roll(state, jax.random.key(1)))
    compile_s = time.perf_counter() - t0
    with exclusive(lock):
        t0 = time.perf_counter()
        state, r = jax.block_until_ready(roll(state, jax.random.key(2)))
        dt = time.perf_counter() - t0
    return {
        "task": task.name,
        "what": "env",
        "solver": solver_of(task),
        "num_envs": b,
        "steps": steps * b,
        "compile_s": compile_s,
        "env_steps_per_s": steps * b / dt,
    }


def bench_loop(task, b: int, chunks: int, k: int = 50, lock: str | None = None, stagger: bool = True) -> dict:
    """The whole loop; ``stagger``: a run's staggered episodes (the default), else the aligned batch."""
    cfg = sac.sac_preset(task.domain)
    n_upd = max(1, round(MJX["utd"] * k * b))
    st = sac.init(jax.random.key(0), task.obs_dim, task.act_dim, cfg)
    rs = rm.init(jax.random.key(1), task.obs_dim, task.act_dim, rm.RewardConfig())
    cap = (1_000_000 // b) * b
    T = task.max_episode_steps
    offsets = stagger_offsets(b, T) if stagger else None
    carry = init_carry(task, jax.random.key(2), b, cap, b if stagger else min(b, 64), st, rs.params,
                       None if offsets is None else jnp.asarray(offsets))
    predict = Partial(rm.predict)
    kw = dict(k_steps=k, n_updates=n_upd, seed_steps=0, phase="learned", cfg=cfg, predict=predict,
              n_fresh=max_resets(offsets, k, T) if stagger else 0)
    t0 = time.perf_counter()
    carry, _ = run_chunks(task, carry, jnp.asarray(1, jnp.int32), **kw)
    jax.block_until_ready(carry.step)
    compile_s = time.perf_counter() - t0
    with exclusive(lock):
        t0 = time.perf_counter()
        carry, m = run_chunks(task, carry, jnp.asarray(chunks, jnp.int32), **kw)
        jax.block_until_ready(carry.step)
        dt = time.perf_counter() - t0
    steps = chunks * k * b
    return {
        "task": task.name,
        "what": "loop" if stagger else "loop (aligned)",
        "solver": solver_of(task),
        "num_envs": b,
        "steps": steps,
        "sac_updates": chunks * n_upd,
        "compile_s": compile_s,
        "env_steps_per_s": steps / dt,
        "sac_updates_per_s": chunks * n_upd / dt,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--full", action="store_true", help="1024 and 4096 environments (GPU sizes)")
    p.add_argument("--tasks", nargs="+", default=["walker", "cheetah"])
    p.add_argument("--envs", type=int, nargs="*", default=None)
    p.add_argument("--no-loop", action="store_true", help="environment steps only")
    p.add_argument("--no-stagger", action="store_true",
                   help="time the loop with the aligned batch (--no-mjx-stagger), not a run's staggered one")
    p.add_argument("--lock", default=None,
                   help="a lock file shared by benchmarks started side by side: they compile in "
                        "parallel and time one at a time")
    p.add_argument("--name", default="bench_mjx", help="JSON file name under runs/benchmarks/")
    p.add_argument("--solver", nargs="+", type=parse_solver,
                   default=[(RunConfig.mjx_solver_iterations, RunConfig.mjx_ls_iterations)],
                   help="NEWTON/LINESEARCH: the constraint solver's iterations, at most; several "
                        "give rows each (default: a run's)")
    args = p.parse_args()
    envs = args.envs or ([1024, 4096] if args.full else [8, 32])
    steps = 200 if args.full else 20
    rows = []
    for name, (it, ls) in itertools.product(args.tasks, args.solver):
        task = make_mjx_task(name, solver_iterations=it, ls_iterations=ls)
        for b in envs:
            rows.append(bench_env(task, b, steps, lock=args.lock))
            print_table(rows[-1:])
            write_json(args.name, rows, full=args.full, utd=MJX["utd"])  # after each row
            if not args.no_loop:
                rows.append(bench_loop(task, b, chunks=2 if args.full else 1, k=50 if args.full else 5,
                                       lock=args.lock, stagger=not args.no_stagger))
                print_table(rows[-1:])
                write_json(args.name, rows, full=args.full, utd=MJX["utd"])
    print_table(rows)


if __name__ == "__main__":
    main()
