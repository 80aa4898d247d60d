"""One seed's evaluations: the deterministic policy in a separate pool of environments, in the loop
or (``--async-eval``) in a thread beside it. A run group's evaluations that fall in the loop run side
by side (:func:`evaluate_runs`).

:class:`Evaluation` is a part of :class:`~varp_jax.train.learner.Trainer` (and of the MJX trainer): its
methods use the state that ``Trainer._init_host_side`` sets up (``_eval_*``)."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax.numpy as jnp
import numpy as np

from varp_jax import sac
from varp_jax.envs.pool import EnvPool
from varp_jax.train.seeds import act_deterministic
from varp_jax.train.settings import eval_workers


class Evaluation:
    """A seed's evaluations (see the module doc)."""

    def evaluate(self) -> dict[str, float]:
        """``eval_episodes`` episodes with the deterministic policy in a separate pool."""
        return self._eval_episodes(self._policy_to_evaluate())

    def start_eval(self) -> None:
        """``--async-eval``: start :meth:`evaluate` of the current policy in the evaluation thread; its
        row is written by :meth:`finish_eval` (at a later step, or when a checkpoint or the end needs it)."""
        policy = self._policy_to_evaluate()
        if self._eval_exec is None:
            self._eval_exec = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"eval-{self.r.run.seed}")
        self._eval_future = (self.step, self._eval_exec.submit(self._eval_episodes, policy))

    def _policy_to_evaluate(self) -> Callable[[np.ndarray], np.ndarray]:
        """What every evaluation does first: the evaluation in flight (--async-eval, it uses the pool)
        finished, the last SAC call's losses checked (so the host actor is the policy of this step), the
        pool made; returns the deterministic policy of this step (:meth:`_eval_policy`)."""
        self.finish_eval()
        self.collect_updates()
        self._ensure_eval_pool()
        return self._eval_policy()

    def finish_eval(self, wait: bool = True) -> None:
        """Write the row of the evaluation in flight (``--async-eval``) once it is done (``wait=False``:
        only if it is done already). An error in it is raised here."""
        if self._eval_future is None or (not wait and not self._eval_future[1].done()):
            return
        (step, fut), self._eval_future = self._eval_future, None
        self.log.write("eval", {"step": step, **fut.result()})

    def _ensure_eval_pool(self) -> None:
        if self._eval_pool is None:  # one pool for the whole run; seeds differ from training's
            n = self.r.run.eval_episodes
            self._eval_pool = EnvPool(self.r.task, n, seed=self.r.run.seed * 10_000 + 5_000, keep_obs=False,
                                      num_workers=eval_workers(self.r))
            if self._eval_snaps is not None:  # resumed: the evaluation episodes as the checkpoint left them
                self._eval_obs = self._eval_pool.restore(self._eval_snaps)
                self._eval_snaps = None

    def _eval_policy(self) -> Callable[[np.ndarray], np.ndarray]:
        """The deterministic policy as it is now: the host actor's parameters of this step (a
        snapshot: later SAC calls replace ``actor_host``, they do not change it), else the device's."""
        if self.r.host_actor:  # collect_updates brought it up to date
            params, spec = self.actor_host, self.sac_state.actor_spec
            return lambda obs: np.asarray(act_deterministic(params, obs, spec))
        return lambda obs: np.asarray(sac.act(self.sac_state, jnp.asarray(obs), self.next_key(),
                                              deterministic=True))

    def _eval_episodes(self, policy: Callable[[np.ndarray], np.ndarray]) -> dict[str, float]:
        """``eval_episodes`` episodes of ``policy`` in the evaluation pool (only this touches it)."""
        n, pool = self.r.run.eval_episodes, self._eval_pool
        if self._eval_obs is None:  # new seeds at each reset, so evaluations do not repeat initial states
            obs = pool.reset([s + 7919 * self._eval_resets for s in pool.env_seeds()])
            self._eval_resets += 1
        else:
            obs = self._eval_obs
        done: dict[int, Any] = {}
        while len(done) < n:
            act = policy(obs)
            res = pool.step(act)
            for i, rec in res.episodes:
                done.setdefault(i, rec)
            obs = res.obs
        # pools auto-reset: if every episode ended on this last step, the next evaluation starts on the
        # fresh ones; an env that ended earlier (a task with terminations) is already into its next
        # episode, so the next evaluation resets the pool rather than count a partial episode
        self._eval_obs = obs if len(res.episodes) == n else None
        recs = list(done.values())
        out = {"eval_return": float(np.mean([e.true_return for e in recs]))}
        if recs[0].success is not None:
            out["eval_success"] = float(np.mean([e.success for e in recs]))
        return out

    def abandon_eval(self) -> None:
        """A run stopped at once (a second Ctrl-C): drop the evaluation in flight (--async-eval) and
        kill its pool's workers, so that closing does not wait for its episodes (the evaluation
        thread then ends on the broken pipe; its error is not reported)."""
        if self._eval_future is None:
            return
        self._eval_future = None
        if self._eval_pool is not None:
            self._eval_pool.kill()


def eval_threads(runs: int) -> int:
    """How many of a group's ``runs`` evaluate at once (:func:`evaluate_runs`): half the CPU cores, so
    that each evaluating run has a core for its policy calls beside its pool's workers; 1 (one run
    after another) below 4 cores, where the runs' evaluations only compete for the same two cores."""
    cores = os.cpu_count() or 1
    return 1 if cores < 4 else max(1, min(runs, cores // 2))


def evaluate_runs(learners: list[Any]) -> bool:
    """A run group's evaluations at this step, side by side: each run's episodes in its own evaluation
    pool, as alone, but the runs' evaluations in threads at once instead of one after another (the
    policy calls release the GIL and the environments are worker processes). Only for evaluations
    the loop would wait for: every run's is due now, no feedback session is still due, and the
    evaluation is not ``--async-eval``'s in-thread one (that one already runs beside the loop). Each
    run's result waits in ``_eval_done`` for its own :meth:`Trainer.evaluate_and_checkpoint`, which
    writes the row where the run alone would. At most :func:`eval_threads` runs evaluate at once; with
    fewer than two (a 2-core machine, whose cores the evaluations' work fills anyway) the runs evaluate
    one after another as before. Returns whether it ran."""
    width = eval_threads(len(learners))
    if width < 2 or len({L.device for L in learners}) > 1:
        return False
    lead, r = learners[0], learners[0].r
    if lead.step < r.steps and r.run.async_eval:
        return False
    if any(L.session_due() for L in learners):
        return False
    if not all(L._due(L.r.eval_every, L.r.num_envs) for L in learners):
        return False
    tc = time.perf_counter()
    with lead.doing(f"the evaluations at step {lead.step:,}"):
        policies = [L._policy_to_evaluate() for L in learners]  # run by run, as Evaluation.evaluate
        ex = ThreadPoolExecutor(max_workers=width, thread_name_prefix="eval-group")
        try:
            futures = [ex.submit(L._eval_episodes, p) for L, p in zip(learners, policies, strict=True)]
            results = [f.result() for f in futures]
        except BaseException:  # a failed evaluation, or a stop at once: the other threads end on the
            for L in learners:  # broken pipes of their killed pools instead of finishing their episodes
                if L._eval_pool is not None:
                    L._eval_pool.kill()
            raise
        finally:
            ex.shutdown(wait=False)
    for L, res in zip(learners, results, strict=True):
        L._eval_done = (L.step, res)
    lead.timed("eval", tc)
    return True
