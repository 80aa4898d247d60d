"""A pool of environments stepping in parallel worker processes, with automatic reset.

``EnvPool(task, num_envs, seed)`` runs the envs in ``num_workers`` processes (default: one
per env; ``backend="process"``, the default for ``num_envs > 1``), each stepping a contiguous
block of envs, or all in this process (``backend="sync"``). Env ``i`` is reset
with seed ``seed + i`` (or ``seed[i]`` for a list) first and then keeps its own RNG, so a pool
gives exactly what ``num_envs`` sequential environments with those seeds give (tested). When an
episode ends the env is reset
automatically and the finished episode is returned as an :class:`EpisodeRecord` (its track-point
path, true rewards, success, observations and actions, and -- with ``render_final=True`` -- its
final frame and that frame's camera).

Workers talk over pipes: a step sends ``[act_dim]`` floats and receives one small tuple, which
measured faster than shared memory needs to be at these sizes (see the README's pool table).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import traceback
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from varp_jax.envs.base import EpisodeRecord
from varp_jax.envs.registry import canonical_name, make_env, register, registered


@dataclass
class StepResult:
    """One batched step.

    Attributes:
        obs: ``[N, obs_dim]`` observation to act on next (a fresh reset's where an episode ended).
        next_obs: ``[N, obs_dim]`` the step's true next observation (for the replay buffer).
        reward: ``[N]`` true reward. terminated, truncated: ``[N]`` bool. success: ``[N]`` float
            (``nan`` for tasks without success).
        episodes: ``(env_index, EpisodeRecord)`` for every episode that ended at this step.
    """

    obs: np.ndarray
    next_obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    success: np.ndarray
    episodes: list[tuple[int, EpisodeRecord]]


class _EpisodeRunner:
    """One env plus the bookkeeping of its current episode (used in workers and in sync mode)."""

    def __init__(self, task: str, env_kwargs: dict[str, Any], render_final: bool, keep_obs: bool):
        self.env = make_env(task, **env_kwargs)
        self.render_final, self.keep_obs = render_final, keep_obs
        self.has_success = self.env.has_success

    def reset(self, seed: int | None) -> np.ndarray:
        obs = self.env.reset(seed)
        self._seed = seed
        self._track = [self.env.track_point()]
        self._rewards: list[float] = []
        self._succ: list[float] = []
        self._obs = [obs] if self.keep_obs else []
        self._acts: list[np.ndarray] = []
        return obs

    def step(self, action: np.ndarray):
        next_obs, r, term, trunc, info = self.env.step(action)
        self._track.append(self.env.track_point())
        self._rewards.append(r)
        succ = float(info.get("success", np.nan))
        self._succ.append(succ)
        if self.keep_obs:
            self._obs.append(next_obs)
            self._acts.append(np.asarray(action, np.float32))
        record = None
        obs = next_obs
        if term or trunc:
            record = self._finish()
            obs = self.reset(None)
        return obs, next_obs, r, term, trunc, succ, record

    def snapshot(self, _: Any = None) -> dict[str, Any]:
        """The env's state (:meth:`Env.get_state`) and this episode's bookkeeping so far."""
        return {"env": self.env.get_state(), "seed": self._seed, "track": list(self._track),
                "rewards": list(self._rewards), "succ": list(self._succ), "obs": list(self._obs),
                "acts": list(self._acts)}

    def restore(self, snap: dict[str, Any]) -> np.ndarray:
        """Continue the episode of a :meth:`snapshot` (of an env of the same task); returns its obs."""
        obs = self.env.set_state(snap["env"])
        self._seed = snap["seed"]
        self._track, self._rewards = list(snap["track"]), list(snap["rewards"])
        self._succ = list(snap["succ"])
        self._obs, self._acts = list(snap["obs"]), list(snap["acts"])
        return obs

    def _finish(self) -> EpisodeRecord:
        succ = np.asarray(self._succ)
        rec = EpisodeRecord(
            track=np.asarray(self._track), rewards=np.asarray(self._rewards, np.float32),
            success=bool(np.nanmax(succ) > 0) if self.has_success else None,
            final_success=bool(succ[-1] > 0) if self.has_success else None, seed=self._seed)
        if self.keep_obs:
            rec.extras["obs"] = np.asarray(self._obs, np.float32)
            rec.extras["actions"] = np.asarray(self._acts, np.float32)
        if self.render_final:
            rec.frame = self.env.render()
            rec.camera = self.env.camera()
        return rec


def _worker(conn, task: str, env_kwargs: dict[str, Any], render_final: bool, keep_obs: bool,
            count: int, constructor: Any = None) -> None:
    # Its own process group: Ctrl-C in a terminal and coreutils `timeout` signal the run's whole group,
    # and the run handles that (a checkpoint at its next safe step, then it closes the pool); a worker
    # killed by the same signal would break the pool under the steps before that safe step. close()
    # and multiprocessing's exit still stop a worker with SIGTERM, and one whose parent is gone sees
    # EOF and returns.
    os.setpgid(0, 0)
    try:
        if constructor is not None:  # a task registered at run time in the parent (spawn: fresh registry)
            register(task, constructor, overwrite=True)
        runners = [_EpisodeRunner(task, env_kwargs, render_final, keep_obs) for _ in range(count)]
        e = runners[0].env
        conn.send(("ok", (e.obs_dim, e.act_dim, e.max_episode_steps, e.has_success)))
        while True:
            cmd, args = conn.recv()
            if cmd == "close":
                for r in runners:
                    r.env.close()
                conn.send(("ok", None))
                return
            if cmd == "some":  # (cmd, local indices, args): a few runners only
                cmd, which, args = args
                try:
                    out = [getattr(runners[i], cmd)(a) for i, a in zip(which, args, strict=True)]
                except NotImplementedError as e:  # a task without snapshots: the worker lives on
                    conn.send(("notimpl", str(e)))
                    continue
                conn.send(("ok", out))
                continue
            conn.send(("ok", [getattr(r, cmd)(a) for r, a in zip(runners, args, strict=True)]))
    except (EOFError, KeyboardInterrupt):
        return
    except Exception:  # noqa: BLE001 - sent to the parent, which raises it with the traceback
        conn.send(("error", traceback.format_exc()))


def _sendable_constructor(task: str) -> Any:
    """The registered constructor of a custom ``task`` for the spawned workers (``None`` for
    built-in tasks); raises a ``ValueError`` saying what to do when it cannot be pickled."""
    try:
        constructor = registered(canonical_name(task))
    except ValueError:
        return None  # unknown task: the worker raises the registry's message
    if constructor is None or isinstance(constructor, str):
        return constructor
    try:
        pickle.dumps(constructor)
    except Exception as e:  # noqa: BLE001 - pickling errors have several types
        raise ValueError(
            f"task {task!r} is registered with {constructor!r}, which cannot be sent to the env worker "
            f"processes (they start with 'spawn'): {e}. Register a class or function defined at the top "
            f"level of a module or script, or a 'module:attr' string, or use backend='sync'.") from e
    return constructor


class EnvPool:
    """``num_envs`` copies of ``task`` stepping together; see the module docstring."""

    def __init__(self, task: str, num_envs: int, seed: int | Sequence[int], *, render_final: bool = False,
                 keep_obs: bool = True, backend: str | None = None, num_workers: int | None = None,
                 **env_kwargs: Any):
        if num_envs < 1:
            raise ValueError("num_envs must be >= 1")
        if not isinstance(seed, int) and len(seed) != num_envs:
            raise ValueError(f"got {len(seed)} seeds for {num_envs} envs")
        self.task, self.num_envs, self.seed = task, num_envs, seed
        self.backend = backend or ("sync" if num_envs == 1 else "process")
        if self.backend not in ("sync", "process"):
            raise ValueError(f"backend must be 'sync' or 'process', got {self.backend!r}")
        self._closed = False
        if self.backend == "sync":
            self._runners = [_EpisodeRunner(task, env_kwargs, render_final, keep_obs)
                             for _ in range(num_envs)]
            e = self._runners[0].env
            info = (e.obs_dim, e.act_dim, e.max_episode_steps, e.has_success)
        else:
            constructor = _sendable_constructor(task)
            ctx = mp.get_context("spawn")
            workers = min(num_workers or num_envs, num_envs)
            # contiguous blocks of envs per worker: env i lives in worker i // ceil(N / workers)
            per = -(-num_envs // workers)
            self._counts = [min(per, num_envs - k) for k in range(0, num_envs, per)]
            self._conns, self._procs = [], []
            for count in self._counts:
                parent, child = ctx.Pipe()
                p = ctx.Process(target=_worker, args=(child, task, env_kwargs, render_final, keep_obs,
                                                      count, constructor), daemon=True)
                p.start()
                child.close()
                self._conns.append(parent)
                self._procs.append(p)
            info = [self._recv(i) for i in range(len(self._conns))][0]
        self.obs_dim, self.act_dim, self.max_episode_steps, self.has_success = info

    def _recv(self, i: int):
        try:
            status, payload = self._conns[i].recv()
        except EOFError as e:
            hints = ["workers are spawned processes that import your main script again, so a script "
                     "must start its pool or training under `if __name__ == \"__main__\":`"]
            if registered(self.task) is not None:
                hints.append("a task registered at run time must be importable in a spawned process: define "
                             "its constructor at the top level of a module or script file, or register a "
                             "'module:attr' string")
            raise RuntimeError(f"env worker {i} of {self.task!r} died (its error is above, on stderr). "
                               f"Common causes: {'; '.join(hints)}.") from e
        if status == "error":
            raise RuntimeError(f"env worker {i} of {self.task!r} failed:\n{payload}")
        if status == "notimpl":
            raise NotImplementedError(payload)
        return payload

    def _call(self, cmd: str, args: list[Any]) -> list[Any]:
        if self.backend == "sync":
            return [getattr(r, cmd)(a) for r, a in zip(self._runners, args, strict=True)]
        k = 0
        for c, n in zip(self._conns, self._counts, strict=True):
            c.send((cmd, args[k:k + n]))
            k += n
        return [x for i in range(len(self._conns)) for x in self._recv(i)]

    @property
    def closed(self) -> bool:
        return self._closed

    def env_seeds(self) -> list[int]:
        """The reset seed of each env: ``seed + i``, or ``seed[i]`` when a list was given."""
        if isinstance(self.seed, int):
            return [self.seed + i for i in range(self.num_envs)]
        return [int(x) for x in self.seed]

    def reset(self, seeds: Sequence[int] | None = None, indices: Sequence[int] | None = None) -> np.ndarray:
        """Reset env ``i`` with its seed (:meth:`env_seeds`, or ``seeds[i]``); returns ``[N, obs_dim]``.
        With ``indices``, only those envs are reset (``seeds`` then holds one seed per index, default
        their :meth:`env_seeds`), the others are left as they are, and the result is
        ``[len(indices), obs_dim]``."""
        idx = list(range(self.num_envs) if indices is None else indices)
        if seeds is None:
            own = self.env_seeds()
            seeds = [own[i] for i in idx]
        if len(seeds) != len(idx):
            raise ValueError(f"got {len(seeds)} seeds for {len(idx)} envs")
        if indices is None:
            return np.stack(self._call("reset", [int(x) for x in seeds]))
        out = self._call_some("reset", {i: int(x) for i, x in zip(idx, seeds, strict=True)})
        return np.stack([out[i] for i in idx])

    def snapshot(self, indices: Sequence[int] | None = None) -> list[dict[str, Any]]:
        """A picklable snapshot of each env's episode in progress (env ``i`` for ``i`` in ``indices``,
        default all): its state and what its :class:`EpisodeRecord` has so far. Raises
        ``NotImplementedError`` for a task without :meth:`~varp_jax.envs.base.Env.get_state`."""
        idx = set(range(self.num_envs) if indices is None else indices)
        out = self._call_some("snapshot", {i: None for i in idx})
        return [out[i] for i in sorted(idx)]

    def restore(self, snaps: Sequence[dict[str, Any]], indices: Sequence[int] | None = None) -> np.ndarray:
        """Continue the episodes of a :meth:`snapshot` (of a pool of the same task) in envs ``indices``
        (default all); returns ``[len(snaps), obs_dim]``, the observations to act on next."""
        idx = list(range(self.num_envs) if indices is None else indices)
        if len(idx) != len(snaps):
            raise ValueError(f"got {len(snaps)} snapshots for {len(idx)} envs")
        out = self._call_some("restore", dict(zip(idx, snaps, strict=True)))
        return np.stack([out[i] for i in idx])

    def _call_some(self, cmd: str, args: dict[int, Any]) -> dict[int, Any]:
        """``cmd`` on the runners of envs ``args`` (keys) only; others are not touched."""
        if self.backend == "sync":
            return {i: getattr(self._runners[i], cmd)(a) for i, a in args.items()}
        starts = np.cumsum([0, *self._counts])
        asked = []
        for w, c in enumerate(self._conns):
            mine = [i for i in sorted(args) if starts[w] <= i < starts[w + 1]]
            if mine:
                c.send(("some", (cmd, [int(i - starts[w]) for i in mine], [args[i] for i in mine])))
                asked.append((w, mine))
        out, missing = {}, None
        for w, mine in asked:  # every reply is read, so the pipes stay in step even when one raises
            try:
                out.update(zip(mine, self._recv(w), strict=True))
            except NotImplementedError as e:
                missing = e
        if missing is not None:
            raise missing
        return out

    def step(self, actions: np.ndarray) -> StepResult:
        """Step every env with ``actions[N, act_dim]`` (in ``[-1, 1]``)."""
        actions = np.asarray(actions, np.float32)
        if actions.shape != (self.num_envs, self.act_dim):
            raise ValueError(f"actions must be [{self.num_envs}, {self.act_dim}], got {actions.shape}")
        out = self._call("step", list(actions))
        obs, nobs, r, te, tr, su, recs = zip(*out, strict=True)
        return StepResult(obs=np.stack(obs), next_obs=np.stack(nobs), reward=np.asarray(r, np.float32),
                          terminated=np.asarray(te), truncated=np.asarray(tr),
                          success=np.asarray(su, np.float32),
                          episodes=[(i, rec) for i, rec in enumerate(recs) if rec is not None])

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.backend == "sync":
            for r in self._runners:
                r.env.close()
            return
        for c in self._conns:
            try:
                c.send(("close", None))
                c.recv()
            except (OSError, EOFError):
                pass
        for p in self._procs:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()

    def kill(self) -> None:
        """Stop the worker processes at once (SIGKILL), without the orderly ``close`` handshake: for a
        run stopped at once while another thread is stepping this pool (its call then fails on the
        broken pipe). A ``sync`` pool has no workers to kill: it is left for :meth:`close`."""
        if self._closed or self.backend == "sync":
            return
        self._closed = True
        for p in self._procs:
            p.kill()
        for p in self._procs:
            p.join(timeout=5)

    def __enter__(self) -> EnvPool:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass
