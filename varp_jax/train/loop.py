"""The step loop of Algorithm 1 for one or several seeds sharing one pool of environments:
:func:`step_loop` reads as the algorithm (roll out the policy and keep the episodes, the feedback
session when due -- query, update the reward, relabel --, SAC updates), :func:`run_learners` starts
and ends it (resume, signals, progress bar). The learners are :class:`~varp_jax.train.learner.Trainer`
objects; the MJX loop (:mod:`varp_jax.mjx.loop`) shares :func:`resume_together` and
:func:`stop_if_asked`."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import jax.numpy as jnp
import numpy as np
from jax.tree_util import Partial

from varp_jax.envs.pool import EnvPool
from varp_jax.run_io import GracefulStop, RunInterrupted
from varp_jax.train import seeds
from varp_jax.train.evaluation import evaluate_runs
from varp_jax.train.phases import feedback_sessions
from varp_jax.train.progress import progress_bar
from varp_jax.train.seeds import act_and_split, act_and_split_seeds, by_device
from varp_jax.train.settings import Resolved, env_seeds, pool_workers

# a learner: a varp_jax.train.learner.Trainer (not imported here: the learner's module imports this one)
Trainer = Any


def make_pool(rs: list[Resolved]) -> EnvPool:
    r, n = rs[0], rs[0].num_envs * len(rs)
    return EnvPool(r.task, n, seed=[x for q in rs for x in env_seeds(q)], num_workers=pool_workers(r, n),
                   render_final=r.images is not None, width=r.run.image_size, height=r.run.image_size)


def run_learners(learners: list[Trainer], pool: EnvPool) -> list[dict[str, Any]]:
    """Algorithm 1 for one or several seeds sharing ``pool`` (seed ``s`` owns envs
    ``[s * N, (s + 1) * N)``); every seed's SAC state is updated in one vmapped device call."""
    r = learners[0].r
    S, n = len(learners), r.num_envs
    resume_together(learners)
    for s, L in enumerate(learners):
        L.env_ids = range(s * n, (s + 1) * n)
    obs = start_episodes(learners, pool).reshape(S, n, -1)
    k_steps = max(1, int(r.run.update_every * n * r.utd))
    t0, s0 = time.time(), learners[0].step
    for L in learners:
        L.loop_t0 = t0
    bar = progress_bar(r.steps, s0, r.run.progress)
    try:
        with GracefulStop(learners[0].resume_hint) as stop:  # SIGINT/SIGTERM: checkpoint at the
            for L in learners:  # next safe step, then stop
                L._stop = stop
            step_loop(learners, pool, obs, k_steps, t0, s0, bar, stop)
        for L in learners:
            L.collect_updates()
            L.settle_reward()
    finally:
        bar.close()
    return [L.summary(L.sac_info, s0) for L in learners]


def run_then_close(learners: list[Trainer], body: Callable[[], Any], *,
                   also: Callable[[], None] | None = None) -> Any:
    """``body()`` for several seeds' learners, then every learner closed (and ``also``, e.g. the shared
    pool), whatever happened. A stop at once (a ``KeyboardInterrupt`` that is not the checkpointed
    :class:`RunInterrupted`) first abandons the learners' pending evaluations (see ``Trainer.run``)."""
    try:
        return body()
    except KeyboardInterrupt as e:
        if not isinstance(e, RunInterrupted):
            for L in learners:
                L.abandon_eval()
        raise
    finally:
        for L in learners:
            L.close()
        if also is not None:
            also()


def start_episodes(learners: list[Trainer], pool: EnvPool) -> np.ndarray:
    """The observations ``[S * N, d]`` to act on first: a resumed run continues the episodes that were
    in progress at its checkpoint (:meth:`EnvPool.restore`); a new run, or a checkpoint without
    environment states (older, or a task without ``Env.get_state``/``set_state``), resets the envs.
    Seed by seed: with ``--seeds``, a seed whose checkpoint holds no states resets only its own envs."""
    resumed = [L.resumed for L in learners]
    snaps = [L._env_snaps for L in learners]
    for L in learners:
        L._env_snaps = None
    if not any(resumed):
        return pool.reset()
    step = learners[0].step
    ok = [s is not None and len(s) == len(L.env_ids) for s, L in zip(snaps, learners, strict=True)]
    rows: dict[int, np.ndarray] = {}
    why = "the checkpoint holds no environment states"
    kept = [i for L, good in zip(learners, ok, strict=True) if good for i in L.env_ids]
    if kept:
        try:
            got = pool.restore([x for sn, good in zip(snaps, ok, strict=True) if good for x in sn], kept)
            rows.update(zip(kept, got, strict=True))
        except NotImplementedError as e:
            why, ok = str(e), [False] * len(learners)
    for L, good in zip(learners, ok, strict=True):
        if good:
            L.log.write("events", {"step": step, "event": "episodes_restored", "num_envs": len(L.env_ids)})
        else:
            L.log.write("events", {"step": step, "event": "episodes_reset", "reason": why})
    back = [i for L, good in zip(learners, ok, strict=True) if not good for i in L.env_ids]
    if back:
        rows.update(zip(back, pool.reset(indices=back), strict=True))
    n_kept = pool.num_envs - len(back)
    if n_kept:
        print(f"restored the {n_kept} episodes in progress at step {step:,} (their records and "
              f"environment states)")
    if back:
        which = f"the other {len(back)} episodes" if n_kept else "the episodes"
        print(f"{which} in progress at step {step:,} were reset: {why}")
    return np.stack([rows[i] for i in range(pool.num_envs)])


def step_loop(learners: list[Trainer], pool: EnvPool, obs: np.ndarray, k_steps: int, t0: float, s0: int,
              bar: Any, stop: GracefulStop) -> None:
    """Algorithm 1 for every seed at once, one pool step a turn (``obs``: ``[S, N, d]``), to ``steps``:
    roll the policy out (:func:`collect`); every ``update_every`` steps, SAC on the learned reward
    (:func:`update_sac`); then, when the schedule says so, the feedback session -- query the labeller,
    update the reward model, relabel the buffer -- and the logs, evaluations and checkpoints due
    (:func:`after_step`); at a safe step, stop if a signal asked to (:func:`stop_if_asked`)."""
    lead, r = learners[0], learners[0].r
    pending = lead.pending  # restored by a resume: updates fall on the same steps as without it
    while lead.step < r.steps:
        obs = collect(learners, pool, obs)
        pending += r.num_envs
        if lead.step >= r.seed_steps and pending >= r.run.update_every * r.num_envs:
            update_sac(learners, k_steps)
            pending = 0
        bar.update(r.num_envs)
        after_step(learners, pending, t0, s0, bar)
        if pending == 0 or lead.step < r.seed_steps:  # safe point: no SAC updates owed to past steps
            stop_if_asked(learners, stop)


def collect(learners: list[Trainer], pool: EnvPool, obs: np.ndarray) -> np.ndarray:
    """Algorithm 1's roll-out, one pool step of every seed's ``N`` environments: act (:func:`act_all`),
    step the pool, add the transitions to each seed's replay buffer and each finished episode (its
    path, final frame and camera) to its seed's episode store. Returns the next observations."""
    S, n, lead = len(learners), learners[0].r.num_envs, learners[0]
    tc = time.perf_counter()
    act = act_all(learners, obs)
    lead._timed("act", tc)
    tc = time.perf_counter()
    res = pool.step(act.reshape(S * n, -1))
    lead._timed("env", tc)
    tc = time.perf_counter()
    for s, L in enumerate(learners):
        sl = slice(s * n, (s + 1) * n)
        L.replay.add(obs[s], act[s], res.next_obs[sl], res.reward[sl], res.terminated[sl],
                     res.truncated[sl])
    for i, rec in res.episodes:
        with learners[i // n].on_device():
            learners[i // n]._end_episode(rec)
    lead._timed("store", tc)
    for L in learners:
        L.step += n
    return res.obs.reshape(S, n, -1)


def after_step(learners: list[Trainer], pending: int, t0: float, s0: int, bar: Any) -> None:
    """What is due at this step, seed by seed (:meth:`Trainer.after_step`: the feedback session, then
    logs, evaluations, checkpoints); ``pending``: the pool steps since the last SAC call. When every
    run's session is due, the runs' reward models train in one call first (:func:`feedback_sessions`)."""
    lead = learners[0]
    feedback_sessions(learners)  # a group's runs: their reward models trained in one call
    infos = [L.sac_info for L in learners]  # the rows' SAC losses: those before the evaluation's check
    evaluate_runs(learners)  # a group's evaluations due now, side by side
    for L, info in zip(learners, infos, strict=True):
        L.pending = pending  # a checkpoint holds it
        if L is not lead:
            L.timers = lead.timers
        with L.on_device():
            L.after_step(info, t0, s0, bar if L is lead else None)


def act_all(learners: list[Trainer], obs: np.ndarray) -> np.ndarray:
    """Actions ``[S, N, A]`` for observations ``[S, N, d]``: random during the seed steps, else
    the policy (one vmapped call for several seeds)."""
    r = learners[0].r
    if learners[0].step < r.seed_steps:
        return np.stack([L.rng.uniform(-1, 1, (r.num_envs, L.act_dim)).astype(np.float32) for L in learners])
    if r.host_actor:  # on the CPU: committed params and key put the call there; obs go as numpy
        act, keys = act_and_split_seeds([L.actor_host for L in learners], obs, [L.act_key for L in learners],
                                         learners[0].sac_state.actor_spec)
        for L, k in zip(learners, keys, strict=True):
            L.act_key = k
        return np.asarray(act)
    if len(learners) == 1:
        L = learners[0]
        act, L.key = act_and_split(L.sac_state, jnp.asarray(obs[0]), L.key)
        return np.asarray(act)[None]
    spec = learners[0].sac_state.actor_spec
    out = np.empty((len(learners), *obs.shape[1:-1], learners[0].act_dim), np.float32)
    groups = by_device([L.device for L in learners])
    acts = []
    for g in groups:  # one call per device, all dispatched before any is read
        with learners[g[0]].on_device():
            act, keys = act_and_split_seeds([learners[i].sac_state.actor_params for i in g],
                                             jnp.asarray(obs[g]), [learners[i].key for i in g], spec)
        for i, k in zip(g, keys, strict=True):
            learners[i].key = k
        acts.append(act)
    for g, act in zip(groups, acts, strict=True):
        out[g] = np.asarray(act)
    return out


def update_sac(learners: list[Trainer], k_steps: int) -> None:
    """Algorithm 1's policy update: the reward SAC learns from brought up to date (PEBBLE's state
    entropy in the unsupervised phase; after it, ``r_hat(s, a)`` for the transitions added since the
    last update), then one fused SAC call of ``k_steps`` updates per device for the seeds there
    (vmapped when several, :func:`~varp_jax.train.seeds.update_on_devices`). Waits for it and checks
    its losses (:meth:`Trainer.collect_updates`), or with ``async_updates`` leaves it running and
    checks the call before instead."""
    tc = time.perf_counter()
    wait = not learners[0].r.run.async_updates
    for L in learners:
        L.collect_updates()  # async: the call before (usually done by now); sync: nothing pending
    datas, keys = [], []
    for L in learners:
        with L.on_device():
            phase = L._phase_reward()
            if phase == "entropy":
                L._relabel_entropy()
            elif phase == "learned":  # the transitions added since the last update get r_hat(s, a)
                L.replay.label_new(Partial(L._predict, L.reward_state.params))
            datas.append(L.replay.data(use_true_reward=not L.pref_based))
            keys.append(L._split())
    states, metrics = seeds.update_on_devices([L.sac_state for L in learners], datas, keys,
                                              [L.device for L in learners], learners[0].r.sac, k_steps)
    for L, st, mi in zip(learners, states, metrics, strict=True):
        L.sac_state = st
        L._sac_pending = mi
        if wait:
            L.collect_updates()
    learners[0]._timed("sac", tc)


def resume_together(learners: list[Trainer]) -> None:
    """Each learner resumes from its latest checkpoint if ``--resume`` asks it to
    (:meth:`Trainer.maybe_resume`); seeds that run together must resume at one step."""
    for L in learners:
        with L.on_device():
            L.maybe_resume()
    if len({L.step for L in learners}) != 1:
        raise RuntimeError(f"seeds resumed at different steps {[L.step for L in learners]}; resume them "
                           f"one by one")


def stop_if_asked(learners: list[Trainer], stop: GracefulStop) -> None:
    """After a signal (see :class:`GracefulStop`): checkpoint every learner and raise."""
    if stop.signame is None:
        return
    paths = []
    for L in learners:
        with L.on_device():
            paths.append(str(L.checkpoint_now()))
    for L in learners:
        L.log.write("events", {"step": L.step, "event": "interrupted", "signal": stop.signame})
    raise RunInterrupted(learners[0].step, stop.signame, paths)
