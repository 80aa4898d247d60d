"""The whole collect-and-learn loop on the device, for the MJX backend (``--backend mjx``).

One jitted call runs ``n`` *chunks* under ``lax.scan``; a chunk is ``K = update_every`` control steps
of all ``B`` environments (policy sampling, MJX step, reward-model prediction of the new transitions,
insertion into a device ring ``[L, B, ...]``, the torso path of the episode) followed by
``U = utd * K * B`` fused SAC updates on the ring. The host only runs between calls: preference
queries at the schedule's steps (the finished episodes of ``M`` environments come back to the host's
:class:`~varp_jax.preferences.EpisodeStore`, and the final frames a VLM needs are rendered there by
MuJoCo from the MJX states), reward-model training (the same jitted ``reward_model.train``), the
relabelling of the ring (on the device), logging, evaluation (by default in dm_control on the host,
like the CPU backend's; ``--mjx-eval device``: a jitted MJX rollout) and checkpoints.

Episodes are staggered by default (``--mjx-stagger``): environment ``j`` of ``B`` starts at control
step ``j * T // B`` of its first episode, so about ``B / T`` episodes end at every control step and
every feedback session has episodes that ended since the last one, as on the CPU backend. A call is at
most one episode long, and each recorded environment keeps its last finished episode beside the
running one, so the host reads every finished episode once, after the call it ended in. The first
episodes, cut short, are transitions like any other for SAC (a time limit: bootstrapped, never a
termination) but are not stored for preferences. ``--no-mjx-stagger``: the batch's episodes start and
end together (calls end at episode boundaries or inside an episode).

``--seeds``: :class:`MJXSeedsTrainer` runs the seeds' loops as one vmapped program
(:data:`~varp_jax.mjx.buffers.SEED_AXES`). The run directory, ``metrics.jsonl``/``eval.jsonl``,
TensorBoard events, ``labels.jsonl`` and the checkpoints are those of the CPU backend
(:class:`varp_jax.train.Trainer` and its phases are reused for everything but collection). The loop
steps a :class:`~varp_jax.train.loop.RunGroup` of its trainers, as the CPU loop does (one run alone
is a group of one; no shared pool): the group's resume, stage timers (one dict for every run), signal
handling, summaries and closing are those of :mod:`varp_jax.train.loop`.

Here: the trainer and its loop. The device state (ring, episode buffers, carry, stacked seeds) is
:mod:`varp_jax.mjx.buffers`, the device programs :mod:`varp_jax.mjx.chunks`, the reading of finished
episodes back to the host :mod:`varp_jax.mjx.episodes`.
"""

import math
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.tree_util import Partial

from varp_jax import reward_model as rm
from varp_jax import sac
from varp_jax.mjx.buffers import Carry, init_carry, relabel_ring, seed_of, set_seed, stack_seeds
from varp_jax.mjx.chunks import eval_rollout, run_chunks
from varp_jax.mjx.envs import make_mjx_task, max_resets, set_state, stagger_offsets
from varp_jax.mjx.episodes import EpisodeReader
from varp_jax.run_io import GracefulStop, NonFiniteError
from varp_jax.train.learner import Trainer
from varp_jax.train.loop import RunGroup
from varp_jax.train.phases import feedback_sessions
from varp_jax.train.progress import progress_bar
from varp_jax.train.seeds import act_deterministic, host_device
from varp_jax.train.settings import Resolved

# the mjx.Data fields a checkpoint holds: the state, the Newton solver's warm start (the next step's
# starting point) and the physics time; everything else is recomputed from them on restore
ENV_FIELDS = ("qpos", "qvel", "qacc_warmstart", "time")


_PREDICT = Partial(rm.predict)


class _RingReplay:
    """What :meth:`Trainer.feedback_session` needs of a replay buffer, over the device ring."""

    def __init__(self, trainer: "MJXTrainer"):
        self.t = trainer

    def relabel(self, reward_fn: Partial) -> None:
        ring = relabel_ring(self.t._part("ring"), reward_fn.args[0], self.t.predict_static)
        # a copy: the carry is donated to the next device call, the trainer's reward state is not
        params = jax.tree.map(jnp.copy, reward_fn.args[0])
        self.t._set_part("ring", ring)
        self.t._set_part("reward_params", params)


class _SeedBatch:
    """The stacked carry of several seeds (:func:`stack_seeds`) that their trainers read and write."""

    def __init__(self, carries: list[Carry]):
        self.carry = stack_seeds(carries)


class MJXTrainer(EpisodeReader, Trainer):
    """:class:`~varp_jax.train.Trainer` with collection on the device (see the module docstring)."""

    def __init__(self, r: Resolved, labeller: Any = None):
        """A trainer's state (:class:`~varp_jax.train.learner.Trainer`) without an environment pool: the
        environments, replay ring and agent live in the device carry. ``labeller``: as ``Trainer``'s."""
        self.r = r
        self.task = make_mjx_task(
            r.task,
            solver_iterations=r.run.mjx_solver_iterations,
            ls_iterations=r.run.mjx_ls_iterations,
        )
        T = self.task.max_episode_steps
        self.k_steps = math.gcd(max(1, r.run.update_every), T)
        if r.num_envs * self.k_steps > r.steps:
            raise ValueError(
                f"--num-envs {r.num_envs} x update_every {self.k_steps} is more than --steps "
                f"{r.steps}; lower --num-envs"
            )
        self.n_updates = max(1, int(round(r.utd * self.k_steps * r.num_envs)))
        # staggered (the default): every environment's episodes are recorded for the episode store,
        # which keeps B-Pref's 100; aligned: the first 64 (they all end together), and the store
        # holds at least one batch of them
        self.stagger = bool(r.run.mjx_stagger)
        B = r.num_envs
        self.offsets = stagger_offsets(B, T) if self.stagger else np.zeros(B, np.int32)
        self.n_fresh = max_resets(self.offsets, self.k_steps, T) if self.stagger else 0
        self.m_eps = B if self.stagger else min(B, 64)
        self.out = Path(r.out)
        self.pref_based = r.run.method != "sac"
        self._own_pool = False
        self.pool = None
        d, a = self.task.obs_dim, self.task.act_dim
        self.obs_dim, self.act_dim = d, a
        self.key = jax.random.PRNGKey(r.run.seed)
        self.key, k1, k2, k3 = jax.random.split(self.key, 4)
        sac_state = sac.init(k1, d, a, r.sac)
        self.reward_state = rm.init(k2, d, a, r.reward)
        net = r.reward.net
        # the reward model's prediction the device loop calls: one object per network, so jit's cache
        # (keyed on it) is shared by trainers in a process
        self.predict_static = _PREDICT if net is None else Partial(rm.predict, net=net)
        self.capacity = max(r.num_envs, (min(1_000_000, max(r.steps, 1000)) // r.num_envs) * r.num_envs)
        self.carry_device = jax.devices()[0]  # where the carry lives and the device calls run
        self._batch: _SeedBatch | None = None  # set when this trainer is one seed of a vmapped batch
        self._seed_index = 0
        self._carry: Carry | None = init_carry(
            self.task,
            k3,
            r.num_envs,
            self.capacity,
            self.m_eps,
            sac_state,
            jax.tree.map(jnp.copy, self.reward_state.params),
            jnp.asarray(self.offsets),
        )
        self._seen = np.zeros(self.m_eps, np.int64)  # episodes of each recorded env the host has read
        self.replay = _RingReplay(self)
        self._init_host_side(labeller, store_size=100 if self.stagger else max(100, self.m_eps))
        self._env_snap_error: str | None = None  # (the evaluation pool's snapshot checks it)
        self._render_env = None

    # ------------------------------------------------------------------ the carry (own or a seed's row)
    @property
    def carry(self) -> Carry:
        """This run's device state (with ``--seeds``, a copy of its row of the batch)."""
        return self._carry if self._batch is None else seed_of(self._batch.carry, self._seed_index)

    @carry.setter
    def carry(self, value: Carry) -> None:
        if self._batch is None:
            self._carry = value
        else:
            self._batch.carry = set_seed(self._batch.carry, self._seed_index, value)

    def _part(self, name: str) -> Any:
        """One field of :attr:`carry` (with ``--seeds``, only that field is copied out of the batch)."""
        if self._batch is None:
            return getattr(self._carry, name)
        return seed_of(self._batch.carry, self._seed_index, name)

    def _set_part(self, name: str, value: Any) -> None:
        if self._batch is None:
            self._carry = self._carry._replace(**{name: value})
        else:
            self._batch.carry = set_seed(self._batch.carry, self._seed_index, value, name)

    def attach(self, batch: _SeedBatch, index: int) -> None:
        """Make this trainer seed ``index`` of ``batch`` (its own carry is dropped)."""
        self._batch, self._seed_index, self._carry = batch, index, None

    # sac_state lives in the carry (Trainer's feedback/reset/evaluate code reads and writes it)
    @property
    def sac_state(self) -> sac.SACState:
        return self._part("sac")

    @sac_state.setter
    def sac_state(self, value: sac.SACState) -> None:
        self._set_part("sac", value)

    # ------------------------------------------------------------------ checkpoints
    def jax_state(self, env_fields: tuple[str, ...] = ENV_FIELDS) -> dict[str, Any]:
        c = self.carry
        env = {f: getattr(c.env.data, f) for f in env_fields}
        return {"carry": c._replace(env={**env, "t": c.env.t}), "reward": self.reward_state, "key": self.key}

    def _restore_like(self, host: dict[str, Any]) -> dict[str, Any]:
        """The ring keeps the capacity it was created with (``--steps`` may grow on ``--resume``)."""
        if "stagger" not in host:
            raise ValueError(f"{self.out / 'checkpoints'} was written before the MJX episode buffers held "
                             f"two slots per environment (12-20); it cannot be resumed by this version")
        if bool(host["stagger"]) != self.stagger:
            flag = "--mjx-stagger" if host["stagger"] else "--no-mjx-stagger"
            raise ValueError(f"{self.out} was started with {flag}; resume it with the same flag")
        # checkpoints before 12-17 hold qpos/qvel only: restore those (the solver's warm start and the
        # physics time then start again from zero, so such a resume is close, not exact)
        fields = tuple(host.get("env_fields", ("qpos", "qvel")))
        cap = int(host.get("capacity", self.capacity))
        if cap != self.capacity:
            self.capacity = cap
            c = self.carry
            self.carry = init_carry(
                self.task, self.key, self.r.num_envs, cap, self.m_eps, c.sac, c.reward_params,
                jnp.asarray(self.offsets),
            )
        return self.jax_state(fields)

    def host_state(self) -> dict[str, Any]:
        return {**self._host_side_state(), "capacity": self.capacity, "env_fields": list(ENV_FIELDS),
                "stagger": self.stagger, "episodes_seen": self._seen.copy()}

    def load(self, jax_state: dict[str, Any], host: dict[str, Any]) -> None:
        c = jax_state["carry"]
        extra = {f: jnp.asarray(v) for f, v in c.env.items() if f not in ("qpos", "qvel", "t")}
        env = set_state(self.task, c.env["qpos"], c.env["qvel"], **extra)
        self.carry = Carry(env._replace(t=jnp.asarray(c.env["t"], jnp.int32)), *c[1:])
        self.reward_state, self.key = jax_state["reward"], jax_state["key"]
        self._seen = np.asarray(host["episodes_seen"], np.int64).copy()
        self._load_host_side(host)

    # ------------------------------------------------------------------ host side of episodes
    def evaluate(self) -> dict[str, float]:
        """``--mjx-eval host`` (default): the CPU backend's evaluation (dm_control envs in worker
        processes, the deterministic policy on a host copy of the parameters); ``--mjx-eval device``:
        one jitted MJX rollout of ``eval_episodes`` environments."""
        if self.r.run.mjx_eval == "host":
            return super().evaluate()
        ret = eval_rollout(self.task, self.sac_state, self.next_key(), self.r.run.eval_episodes)
        return {"eval_return": float(jnp.mean(ret))}

    def _eval_policy(self) -> Any:
        """The deterministic policy of this step on the host CPU: a copy of the actor's parameters
        (the carry holding them is donated to the next device call, and --async-eval evaluates while
        that call runs)."""
        state = self.sac_state
        params = jax.device_put(state.actor_params, host_device(), may_alias=False)
        spec = state.actor_spec
        return lambda obs: np.asarray(act_deterministic(params, obs, spec))

    # ------------------------------------------------------------------ main loop
    def _run(self, group: RunGroup) -> dict[str, Any]:
        return run_mjx(group)[0]

    def chunks_now(self, events: list[int]) -> int:
        """How many chunks the next device call runs: up to the next event (log, evaluation,
        checkpoint, feedback session, end of the unsupervised phase, end of the run) and at most one
        episode (aligned: to the episodes' end), so no environment finishes twice in a call."""
        r = self.r
        B, K, T = r.num_envs, self.k_steps, self.task.max_episode_steps
        per_chunk = B * K
        t_ep = (self.step // B) % T if not self.stagger else 0  # aligned: control step in the episodes
        left_ep = (T - t_ep) // K
        gap = min(e - self.step % e for e in events)
        if self.pref_based and self.schedule.total_feedback < r.feedback.max_feedback:
            gap = min(gap, max(1, self.schedule.next_step - self.step))
        if self.step < r.seed_steps + r.unsup_steps:
            gap = min(gap, r.seed_steps + r.unsup_steps - self.step)
        return max(1, min(left_ep, -(-gap // per_chunk), -(-(r.steps - self.step) // per_chunk)))

    def close(self) -> None:
        if self._render_env is not None:
            self._render_env.close()
        super().close()


def run_mjx(group: RunGroup) -> list[dict[str, Any]]:
    """Train the MJX runs of ``group`` (no pool): one run, or several seeds of one configuration as
    one vmapped program (their carries stacked, :func:`stack_seeds`; one run directory each, the host
    side of each seed as a lone run's). The seeds resume together: their checkpoints must be at one
    step. Returns each run's summary."""
    r = group.r
    group.resume()
    batch = None
    if group.size > 1:
        batch = _SeedBatch([L.carry for L in group.runs])
        for i, L in enumerate(group.runs):
            L.attach(batch, i)
    t0, s0 = group.start_clock()
    bar = progress_bar(r.steps, s0, r.run.progress)
    info: list[dict[str, float]] = [{} for _ in group.runs]
    try:
        with GracefulStop(group.lead.resume_hint) as stop:  # SIGINT/SIGTERM: checkpoint after the call
            group.handle_signals(stop)  # in flight, then stop
            info = _mjx_loop(group, batch, t0, s0, bar)
    finally:
        bar.close()
    return group.summaries(s0, info)


def _mjx_loop(group: RunGroup, batch: _SeedBatch | None, t0: float, s0: int, bar: Any
              ) -> list[dict[str, float]]:
    lead, runs = group.lead, group.runs
    r = lead.r
    per_chunk = r.num_envs * lead.k_steps
    events = [r.run.log_every, r.eval_every, r.checkpoint_every]
    info: list[dict[str, float]] = [{} for _ in runs]
    first = True  # this process's first run_chunks call: it compiles, unless the cache has it
    while lead.step < r.steps:
        plans = {L.chunks_now(events) for L in runs}
        phases = {L.reward_phase() for L in runs}
        if len(plans) != 1 or len(phases) != 1:  # the seeds share one schedule: they cannot part
            raise RuntimeError(f"the seeds' device calls differ at step {lead.step:,}: {plans}, {phases}")
        n = plans.pop()
        if first:
            seeds = f", {len(runs)} seeds vmapped" if batch is not None else ""
            print(f"first MJX device call at step {lead.step:,}: compiling the loop unless the "
                  f"compilation cache has it ({r.num_envs} envs{seeds}, {n} chunks of {lead.k_steps} steps)",
                  flush=True)
        tc = time.perf_counter()
        # every leaf committed to the device: a carry mixing committed leaves (restored, or set by
        # the host between calls) with uncommitted ones is a new signature to jit and recompiles
        kw = dict(k_steps=lead.k_steps, n_updates=lead.n_updates, seed_steps=r.seed_steps,
                  phase=phases.pop(), cfg=r.sac, predict=lead.predict_static if lead.pref_based else None,
                  n_fresh=lead.n_fresh)
        with group.doing(f"the device call for steps {lead.step:,} to {lead.step + n * per_chunk:,}"):
            if batch is None:
                lead.carry = jax.device_put(lead.carry, lead.carry_device)
                lead.carry, m = run_chunks(lead.task, lead.carry, jnp.asarray(n, jnp.int32), **kw)
                ms = [jax.device_get(m)]
            else:
                batch.carry = jax.device_put(batch.carry, lead.carry_device)
                batch.carry, m = run_chunks(lead.task, batch.carry, jnp.asarray(n, jnp.int32), seeds=True,
                                            **kw)
                m = jax.device_get(m)
                ms = [jax.tree.map(lambda x, i=i: x[i], m) for i in range(len(runs))]
        sec = group.timed("device_loop", tc)
        prev = lead.step
        for L, m_i, k in zip(runs, ms, range(len(runs)), strict=True):
            L.step = prev + n * per_chunk
            if first:
                L.log.write("events", {"step": L.step, "event": "first_device_call",
                                       "seconds": round(sec, 2)})
            tc = time.perf_counter()
            L.pull_episodes()
            group.timed("episodes", tc)
            info[k] = {key: float(v) for key, v in m_i._asdict().items()}
            if not all(np.isfinite(v) for v in info[k].values()):
                raise NonFiniteError(f"SAC loss is not finite at step {L.step} ({L.out}): {info[k]}")
        if first:
            first = False
            print(f"first MJX device call done in {sec:.1f} s (compilation and "
                  f"{n * per_chunk * len(runs):,} env steps)", flush=True)
        bar.update(lead.step - prev)
        feedback_sessions(runs)  # a group's runs: their reward models trained in one call
        for L, i in zip(runs, info, strict=True):
            L.after_step(i, t0, s0, bar if L is lead else None, prev=prev)
        group.stop_if_asked()
    return info


class MJXSeedsTrainer:
    """``--seeds`` on the MJX backend: the seeds' device loops as one vmapped program (:func:`run_mjx`),
    one :class:`MJXTrainer` per seed for everything on the host (run directory, logs, episode store,
    labels, reward model, evaluations, checkpoints)."""

    def __init__(self, rs: list[Resolved]):
        self.learners: list[MJXTrainer] = []
        try:
            for r in rs:
                self.learners.append(MJXTrainer(r))
        except BaseException:
            for L in self.learners:
                L.close()
            raise

    def run(self) -> list[dict[str, Any]]:
        group = RunGroup(self.learners)
        return group.run_then_close(lambda: run_mjx(group))
