"""EnvPool throughput: env steps/s against the number of worker processes, with and without rendering.

For a MetaWorld task (soccer, 500-step episodes) and a DMC task (cheetah, 1000-step episodes):

* ``backend="process"`` with one env per worker, ``num_workers`` = 1, 2 (quick) or 1, 2, 4, 8, 16
  (``--full``), with ``render_final`` off and on (quick: on only at the largest count);
* fewer workers than envs (quick: 4 envs on 2 workers; full: 16 envs on 4 workers);
* the in-process ``sync`` backend with the same env counts;
* gymnasium's ``AsyncVectorEnv`` (shared memory, spawn, same-step
  autoreset like the pool; quick: at the largest worker count only)
  over a minimal ``gymnasium.Env`` wrapper of the same env (no episode
  bookkeeping, so it does a little less work than the pool).

Every configuration first runs one whole episode (so each worker's renderer already exists), then
times one episode (quick) or two (``--full``) of pool steps with uniform random actions, so every
env ends an episode inside the timed window and ``render_final=True`` pays its renders there. The
render cost is also measured directly in this process: the first ``render()`` of an env (renderer
creation) and the steady-state one. Prints tables and writes ``bench_pool.json`` (``--out``).
Never asserts a time.
"""

from __future__ import annotations

import argparse
import functools
import time
from typing import Any

import numpy as np

from benchmarks.common import print_table, write_json
from varp_jax.envs.pool import EnvPool
from varp_jax.envs.registry import make_env

try:  # the comparison is skipped (and said so) where gymnasium is missing
    import gymnasium
    from gymnasium import spaces
except ImportError:  # pragma: no cover
    gymnasium = None

TASKS = ("soccer", "cheetah")


if gymnasium is not None:
    class GymWrapper(gymnasium.Env):
        """Our env as a plain ``gymnasium.Env`` (module level so spawned workers can import it)."""

        def __init__(self, task: str):
            self._env = make_env(task)
            obs = np.asarray(self._env.reset(0))
            self.observation_space = spaces.Box(-np.inf, np.inf, obs.shape, obs.dtype)
            self.action_space = spaces.Box(-1.0, 1.0, (self._env.act_dim,), np.float32)

        def reset(self, *, seed: int | None = None, options: dict | None = None):
            return np.asarray(self._env.reset(seed)), {}

        def step(self, action):
            obs, r, term, trunc, _ = self._env.step(action)
            self._env.track_point()  # the pool records it every step too
            return np.asarray(obs), float(r), bool(term), bool(trunc), {}

        def close(self):
            self._env.close()


def _actions(rng: np.random.Generator, steps: int, n: int, act_dim: int) -> np.ndarray:
    return rng.uniform(-1, 1, (steps, n, act_dim)).astype(np.float32)


def _time_pool(task: str, num_envs: int, backend: str, workers: int | None, render: bool,
               warmup: int, steps: int) -> dict[str, Any]:
    t0 = time.perf_counter()
    pool = EnvPool(task, num_envs, seed=0, backend=backend, num_workers=workers, render_final=render)
    pool.reset()
    startup = time.perf_counter() - t0
    try:
        acts = _actions(np.random.default_rng(0), warmup + steps, num_envs, pool.act_dim)
        for a in acts[:warmup]:
            pool.step(a)
        episodes = 0
        t0 = time.perf_counter()
        for a in acts[warmup:]:
            episodes += len(pool.step(a).episodes)
        t = time.perf_counter() - t0
    finally:
        pool.close()
    name = "EnvPool sync" if backend == "sync" else "EnvPool process"
    return _row(task, name, num_envs, workers if backend == "process" else 0, render, startup, steps, t,
                episodes)


def _time_gym(task: str, num_envs: int, warmup: int, steps: int) -> dict[str, Any]:
    t0 = time.perf_counter()
    venv = gymnasium.vector.AsyncVectorEnv([functools.partial(GymWrapper, task)] * num_envs,
                                           shared_memory=True, context="spawn",
                                           autoreset_mode=gymnasium.vector.AutoresetMode.SAME_STEP)
    venv.reset(seed=0)
    startup = time.perf_counter() - t0
    try:
        act_dim = venv.single_action_space.shape[0]
        acts = _actions(np.random.default_rng(0), warmup + steps, num_envs, act_dim)
        for a in acts[:warmup]:
            venv.step(a)
        episodes = 0
        t0 = time.perf_counter()
        for a in acts[warmup:]:
            _, _, term, trunc, _ = venv.step(a)
            episodes += int(np.sum(term | trunc))
        t = time.perf_counter() - t0
    finally:
        venv.close()
    return _row(task, "gymnasium AsyncVectorEnv (shm)", num_envs, num_envs, False, startup, steps, t,
                episodes)


def _row(task, impl, n, workers, render, startup, steps, t, episodes) -> dict[str, Any]:
    return {"task": task, "impl": impl, "envs": n, "workers": workers, "render_final": render,
            "startup_s": startup, "env_steps_per_s": steps * n / t, "ms_per_pool_step": 1e3 * t / steps,
            "episodes_timed": episodes}


def render_cost(task: str, repeats: int) -> dict[str, Any]:
    """Direct per-episode render cost: the first ``render()`` (renderer creation) and later ones."""
    env = make_env(task)
    try:
        env.reset(0)
        t0 = time.perf_counter()
        frame = env.render()
        first = time.perf_counter() - t0
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            env.render()
            best = min(best, time.perf_counter() - t0)
        t0 = time.perf_counter()
        for _ in range(200):
            env.step(np.zeros(env.act_dim, np.float32))
        step = (time.perf_counter() - t0) / 200
        return {"task": task, "frame": "x".join(map(str, frame.shape)), "first_render_ms": 1e3 * first,
                "render_ms": 1e3 * best, "episode_len": env.max_episode_steps,
                "step_us": 1e6 * step, "render_share_of_episode_%": 100 * best / (
                    best + step * env.max_episode_steps)}
    finally:
        env.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--full", action="store_true", help="workers 1..16, 16 envs on 4 workers, 2 episodes")
    p.add_argument("--tasks", nargs="*", default=list(TASKS))
    p.add_argument("--workers", type=int, nargs="*", default=None, help="worker counts (one env each)")
    p.add_argument("--episodes", type=int, default=None, help="episodes timed per configuration")
    p.add_argument("--steps", type=int, default=None,
                   help="override: pool steps timed (and warm-up steps), ignoring episode lengths")
    p.add_argument("--no-render", action="store_true", help="skip the render_final=True rows")
    p.add_argument("--no-gym", action="store_true", help="skip gymnasium's AsyncVectorEnv")
    p.add_argument("--out", default="runs/benchmarks", help="directory of bench_pool.json")
    args = p.parse_args()
    workers = args.workers or ([1, 2, 4, 8, 16] if args.full else [1, 2])
    episodes = args.episodes or (2 if args.full else 1)
    few = (16, 4) if args.full else (4, 2)  # (envs, workers) with several envs per worker
    renders = (False,) if args.no_render else (False, True)

    rows, render_rows = [], []
    for task in args.tasks:
        ep_len = make_env(task).max_episode_steps
        warmup, steps = (args.steps, args.steps) if args.steps else (ep_len, episodes * ep_len)
        run = functools.partial(_time_pool, task, warmup=warmup, steps=steps)
        for w in workers:
            # quick size: render_final=True only at the largest worker count (each pool start costs)
            for render in renders if args.full or w == max(workers) else (False,):
                rows.append(run(w, "process", w, render))
                r = rows[-1]
                print(f"{task}: {r['workers']} workers, render {render}: {r['env_steps_per_s']:,.0f} steps/s",
                      flush=True)
        rows.append(run(few[0], "process", few[1], False))
        for n in sorted({*workers, few[0]}):
            rows.append(run(n, "sync", None, False))
        if gymnasium is not None and not args.no_gym:
            for n in sorted({max(workers), few[0]} if args.full else {max(workers)}):
                rows.append(_time_gym(task, n, warmup, steps))
        if not args.no_render:
            render_rows.append(render_cost(task, repeats=5))
    print_table(rows, "env steps/s of one pool (random actions, after one warm-up episode)")
    if render_rows:
        print_table(render_rows, "render cost per episode (in-process, 224x224)")
    comparison = _compare(rows)
    print_table(comparison, "EnvPool (pipes) vs gymnasium AsyncVectorEnv (shared memory), same env count")
    write_json("bench_pool", rows, out_dir=args.out, render=render_rows, pool_vs_gymnasium=comparison,
               full=args.full, episodes_timed=episodes)


def _compare(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for g in (r for r in rows if r["impl"].startswith("gymnasium")):
        mine = [r for r in rows if r["impl"] == "EnvPool process" and r["task"] == g["task"]
                and r["envs"] == g["envs"] and not r["render_final"]]
        if not mine:
            continue
        best = max(mine, key=lambda r: r["env_steps_per_s"])
        ratio = best["env_steps_per_s"] / g["env_steps_per_s"]
        out.append({"task": g["task"], "envs": g["envs"], "pool_workers": best["workers"],
                    "pool_steps_per_s": best["env_steps_per_s"], "gym_steps_per_s": g["env_steps_per_s"],
                    "pool_over_gym": f"{ratio:.2f}x", "faster": "EnvPool" if ratio >= 1 else "gymnasium"})
    return out


if __name__ == "__main__":
    main()
