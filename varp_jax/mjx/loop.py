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

Episodes of a batch are aligned (no early terminations in walker/cheetah), so calls end at episode
boundaries or inside an episode, never across one, and the host reads each finished episode once.
The run directory, ``metrics.jsonl``/``eval.jsonl``, TensorBoard events, ``labels.jsonl`` and the
checkpoints are those of the CPU backend (:class:`varp_jax.train.Trainer` is reused for everything
but collection).
"""

import functools
import math
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.tree_util import Partial

from varp_jax import reward_model as rm
from varp_jax import sac
from varp_jax.entropy import knn_distance
from varp_jax.mjx.envs import EnvState, MJXTask, make_mjx_task, set_state
from varp_jax.run_io import GracefulStop, NonFiniteError
from varp_jax.train import (
    Resolved,
    Trainer,
    _act_deterministic,
    _host,
    _progress,
    _stop_if_asked,
    with_labeller,
)


class Ring(NamedTuple):
    """Device replay ``[L, B, ...]`` (time-major); row ``t * B + b`` of the flat view is env ``b`` at
    ring time ``t``. ``filled`` time rows are valid."""

    obs: jax.Array
    act: jax.Array
    next_obs: jax.Array
    true_reward: jax.Array
    reward: jax.Array  # learned (or, in the unsupervised phase, state-entropy) reward
    ptr: jax.Array
    filled: jax.Array


class EpisodeBuf(NamedTuple):
    """The running episode of the first ``M`` environments (what the host's episode store gets)."""

    obs: jax.Array  # [T, M, d]
    act: jax.Array  # [T, M, a]
    reward: jax.Array  # [T, M]
    track: jax.Array  # [T + 1, M, 3] torso positions: reset state, then after every step
    qpos: jax.Array  # [M, nq] final state (to render the last frame)
    qvel: jax.Array  # [M, nv]


class Carry(NamedTuple):
    env: EnvState
    ring: Ring
    ep: EpisodeBuf
    sac: sac.SACState
    reward_params: Any
    key: jax.Array
    step: jax.Array  # [] int32 environment steps done (all envs)
    ep_return: jax.Array  # [B] running true return
    last_return: jax.Array  # [B] true return of each env's last finished episode


def _ring_data(ring: Ring, use_true: bool | jax.Array) -> sac.ReplayData:
    flat = lambda x: x.reshape(-1, *x.shape[2:])
    b = ring.obs.shape[1]
    rew = jnp.where(use_true, ring.true_reward, ring.reward)
    return sac.ReplayData(
        obs=flat(ring.obs),
        act=flat(ring.act),
        reward=flat(rew),
        next_obs=flat(ring.next_obs),
        terminated=jnp.zeros(rew.size, jnp.float32),
        size=ring.filled * b,
    )


@functools.partial(jax.jit, static_argnames=("task", "num_envs", "capacity", "m_eps"))
def init_carry(
    task: MJXTask,
    key: jax.Array,
    num_envs: int,
    capacity: int,
    m_eps: int,
    sac_state: sac.SACState,
    reward_params: Any,
) -> Carry:
    k_env, k_run = jax.random.split(key)
    env = task.reset(k_env, num_envs)
    L = capacity // num_envs
    d, a, B, T = task.obs_dim, task.act_dim, num_envs, task.max_episode_steps
    z = lambda *s: jnp.zeros(s, jnp.float32)
    ring = Ring(
        z(L, B, d),
        z(L, B, a),
        z(L, B, d),
        z(L, B),
        z(L, B),
        jnp.zeros((), jnp.int32),
        jnp.zeros((), jnp.int32),
    )
    ep = EpisodeBuf(
        z(T, m_eps, d),
        z(T, m_eps, a),
        z(T, m_eps),
        z(T + 1, m_eps, 3),
        z(m_eps, task.mj_model.nq),
        z(m_eps, task.mj_model.nv),
    )
    ep = ep._replace(track=ep.track.at[0].set(task.track_point(env.data)[:m_eps]))
    return Carry(env, ring, ep, sac_state, reward_params, k_run, jnp.zeros((), jnp.int32), z(B), z(B))


def _env_step(task: MJXTask, carry: Carry, seed_steps: int, predict: Any) -> Carry:
    key, k_act, k_rand, k_reset = jax.random.split(carry.key, 4)
    env = carry.env
    B = env.obs.shape[0]
    policy = sac.act(carry.sac, env.obs, k_act)
    rand = jax.random.uniform(k_rand, policy.shape, minval=-1.0, maxval=1.0)
    action = jnp.where(carry.step < seed_steps, rand, policy)
    new_env, out = task.step(env, action, k_reset)
    learned = jnp.zeros(B, jnp.float32) if predict is None else predict(carry.reward_params, env.obs, action)
    r = carry.ring
    p = r.ptr
    ring = Ring(
        r.obs.at[p].set(env.obs),
        r.act.at[p].set(action),
        r.next_obs.at[p].set(out.next_obs),
        r.true_reward.at[p].set(out.reward),
        r.reward.at[p].set(learned),
        (p + 1) % r.obs.shape[0],
        jnp.minimum(r.filled + 1, r.obs.shape[0]),
    )
    m = carry.ep.obs.shape[1]
    t = env.t
    e = carry.ep
    ep = EpisodeBuf(
        e.obs.at[t].set(env.obs[:m]),
        e.act.at[t].set(action[:m]),
        e.reward.at[t].set(out.reward[:m]),
        e.track.at[t + 1].set(out.track[:m]),
        jnp.where(out.truncated, out.qpos[:m], e.qpos),
        jnp.where(out.truncated, out.qvel[:m], e.qvel),
    )
    ret = carry.ep_return + out.reward
    last = jnp.where(out.truncated, ret, carry.last_return)
    ret = jnp.where(out.truncated, 0.0, ret)
    return carry._replace(
        env=new_env, ring=ring, ep=ep, key=key, step=carry.step + B, ep_return=ret, last_return=last
    )


def _entropy_relabel(ring: Ring, key: jax.Array) -> Ring:
    """PEBBLE's state-entropy reward (kNN distance, k=5, to 10k stored next-states, scaled by its std
    on 2048 of them) written into ``ring.reward`` -- what the CPU backend does before each update."""
    data = _ring_data(ring, True)
    k1, _ = jax.random.split(key)
    idx = jax.random.randint(k1, (10_000,), 0, jnp.maximum(data.size, 1))
    full = data.next_obs[idx]
    scale = jnp.maximum(jnp.std(knn_distance(full[:2048], full, k=5)), 1e-8)
    # the filled rows in blocks (one [N, 4096] distance tile is N * 32 kB: 33 GB at 1M rows); the rows
    # not yet written keep their reward (they are never sampled), so the cost grows with the fill
    q = data.next_obs
    n, blk = q.shape[0], min(ENTROPY_BLOCK, q.shape[0])
    nb = -(-n // blk)
    q = jnp.pad(q, ((0, nb * blk - n), (0, 0)))
    out = jnp.pad(ring.reward.reshape(-1), (0, nb * blk - n))

    def block(i, out):
        x = jax.lax.dynamic_slice_in_dim(q, i * blk, blk)
        return jax.lax.dynamic_update_slice_in_dim(out, knn_distance(x, full, k=5) / scale, i * blk, 0)

    ent = jax.lax.fori_loop(0, jnp.minimum(-(-data.size // blk), nb), block, out)[:n]
    return ring._replace(reward=ent.reshape(ring.reward.shape))


ENTROPY_BLOCK = 8192  # ring rows per k-NN block of the entropy relabel (temp memory ~ 8192 x 4102 x 4 B)


# the mjx.Data fields a checkpoint holds: the state, the Newton solver's warm start (the next step's
# starting point) and the physics time; everything else is recomputed from them on restore
ENV_FIELDS = ("qpos", "qvel", "qacc_warmstart", "time")
PHASES = ("true", "learned", "entropy")  # which reward the SAC updates of a chunk learn from


def run_chunks(
    task: MJXTask,
    carry: Carry,
    n_chunks: jax.Array,
    *,
    k_steps: int,
    n_updates: int,
    seed_steps: int,
    phase: str,
    cfg: sac.SACConfig,
    predict: Any,
) -> tuple[Carry, sac.SACMetrics]:
    """``n_chunks`` (a traced count: one compilation for every count) chunks of ``k_steps`` batched env
    steps + ``n_updates`` SAC updates (see the module doc). ``phase``: ``"true"`` (SAC on the true
    reward), ``"learned"`` or ``"entropy"``; it is passed to the device as a number, so a preference
    run's unsupervised and learned phases share one compilation. ``predict``: the reward model's
    function of ``(params, obs, act)`` (hashable; ``None`` skips the prediction, for SAC on the true
    reward). Returns the metrics of the last chunk."""
    if phase not in PHASES:
        raise ValueError(f"phase must be one of {PHASES}, got {phase!r}")
    return _run_chunks(task, carry, n_chunks, jnp.asarray(PHASES.index(phase), jnp.int32), k_steps=k_steps,
                       n_updates=n_updates, seed_steps=seed_steps, cfg=cfg, predict=predict)


@functools.partial(
    jax.jit,
    static_argnames=("task", "k_steps", "n_updates", "seed_steps", "cfg", "predict"),
    donate_argnums=(1,),
)
def _run_chunks(
    task: MJXTask,
    carry: Carry,
    n_chunks: jax.Array,
    phase_id: jax.Array,
    *,
    k_steps: int,
    n_updates: int,
    seed_steps: int,
    cfg: sac.SACConfig,
    predict: Any,
) -> tuple[Carry, sac.SACMetrics]:
    def chunk(_, cm):
        c, _m = cm
        c = jax.lax.fori_loop(0, k_steps, lambda _, x: _env_step(task, x, seed_steps, predict), c)
        key, k_ent, k_upd = jax.random.split(c.key, 3)
        ring = c.ring._replace(reward=jax.lax.cond(phase_id == PHASES.index("entropy"),
                                                   lambda: _entropy_relabel(c.ring, k_ent).reward,
                                                   lambda: c.ring.reward))
        data = _ring_data(ring, phase_id == PHASES.index("true"))

        def update(s):
            return sac.update_many_fn(s, data, k_upd, cfg, n_updates)

        def skip(s):
            return s, _zero_metrics(s)

        st, m = jax.lax.cond(c.step >= seed_steps, update, skip, c.sac)
        return c._replace(ring=ring, sac=st, key=key), m

    return jax.lax.fori_loop(0, n_chunks, chunk, (carry, _zero_metrics(carry.sac)))


def _zero_metrics(s: sac.SACState) -> sac.SACMetrics:
    zero = jnp.zeros((), jnp.float32)
    return sac.SACMetrics(zero, zero, jnp.exp(s.log_alpha).astype(jnp.float32), zero, zero)


@functools.partial(jax.jit, static_argnames=("predict",), donate_argnums=(0,))
def relabel_ring(ring: Ring, params: Any, predict: Any) -> Ring:
    """Every ring row's learned reward recomputed with ``params`` (on the device, in 64k-row chunks)."""
    L, B = ring.reward.shape
    obs, act = ring.obs.reshape(L * B, -1), ring.act.reshape(L * B, -1)
    return ring._replace(reward=predict(params, obs, act).reshape(L, B))


@functools.partial(jax.jit, static_argnames=("task", "n"))
def eval_rollout(task: MJXTask, state: sac.SACState, key: jax.Array, n: int) -> jax.Array:
    """True returns ``[n]`` of one episode each with the deterministic policy."""
    k_reset, k_run = jax.random.split(key)
    env = task.reset(k_reset, n)

    def body(c, k):
        e, ret = c
        a = sac.act(state, e.obs, k, deterministic=True)
        data, r = jax.vmap(task._step_one)(e.data, a)
        e = EnvState(data, jax.vmap(task.observe)(data), e.t + 1)
        return (e, ret + r), None

    (_, ret), _ = jax.lax.scan(body, (env, jnp.zeros(n)), jax.random.split(k_run, task.max_episode_steps))
    return ret


_PREDICT = Partial(rm.predict)


class _RingReplay:
    """What :meth:`Trainer.feedback_session` needs of a replay buffer, over the device ring."""

    def __init__(self, trainer: "MJXTrainer"):
        self.t = trainer

    def relabel(self, reward_fn: Partial) -> None:
        c = self.t.carry
        ring = relabel_ring(c.ring, reward_fn.args[0], self.t._predict_static)
        # a copy: the carry is donated to the next device call, the trainer's reward state is not
        params = jax.tree.map(jnp.copy, reward_fn.args[0])
        self.t.carry = c._replace(ring=ring, reward_params=params)


class MJXTrainer(Trainer):
    """:class:`~varp_jax.train.Trainer` with collection on the device (see the module docstring)."""

    def __init__(self, r: Resolved, labeller: Any = None):  # noqa: D107 -- Trainer's state, no pool
        if labeller is not None:
            r = with_labeller(r, labeller)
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
        self.out = Path(r.out)
        self.pref_based = r.run.method != "sac"
        self._own_pool = False
        self.pool = None
        d, a = self.task.obs_dim, self.task.act_dim
        self.obs_dim, self.act_dim = d, a
        self.key = jax.random.PRNGKey(r.run.seed)
        self.key, k1, k2, k3 = jax.random.split(self.key, 4)
        self.reward_state = rm.init(k2, d, a, r.reward)
        net = r.reward.net
        # one object per network, so jit's cache (keyed on it) is shared by trainers in a process
        self._predict_static = _PREDICT if net is None else Partial(rm.predict, net=net)
        self.capacity = max(r.num_envs, (min(1_000_000, max(r.steps, 1000)) // r.num_envs) * r.num_envs)
        self.m_eps = min(r.num_envs, 64)
        self._device = jax.devices()[0]
        self.carry = init_carry(
            self.task,
            k3,
            r.num_envs,
            self.capacity,
            self.m_eps,
            sac.init(k1, d, a, r.sac),
            jax.tree.map(jnp.copy, self.reward_state.params),
        )
        self.replay = _RingReplay(self)
        self._init_host_side(labeller, store_size=max(100, self.m_eps))
        self._env_snap_error: str | None = None  # (the evaluation pool's snapshot checks it)
        self._render_env = None

    # sac_state lives in the carry (Trainer's feedback/reset/evaluate code reads and writes it)
    @property
    def sac_state(self) -> sac.SACState:
        return self.carry.sac

    @sac_state.setter
    def sac_state(self, value: sac.SACState) -> None:
        self.carry = self.carry._replace(sac=value)

    # ------------------------------------------------------------------ checkpoints
    def jax_state(self, env_fields: tuple[str, ...] = ENV_FIELDS) -> dict[str, Any]:
        c = self.carry
        env = {f: getattr(c.env.data, f) for f in env_fields}
        return {"carry": c._replace(env={**env, "t": c.env.t}), "reward": self.reward_state, "key": self.key}

    def _restore_like(self, host: dict[str, Any]) -> dict[str, Any]:
        """The ring keeps the capacity it was created with (``--steps`` may grow on ``--resume``)."""
        # checkpoints before 12-17 hold qpos/qvel only: restore those (the solver's warm start and the
        # physics time then start again from zero, so such a resume is close, not exact)
        fields = tuple(host.get("env_fields", ("qpos", "qvel")))
        cap = int(host.get("capacity", self.capacity))
        if cap != self.capacity:
            self.capacity = cap
            c = self.carry
            self.carry = init_carry(
                self.task, self.key, self.r.num_envs, cap, self.m_eps, c.sac, c.reward_params
            )
        return self.jax_state(fields)

    def host_state(self) -> dict[str, Any]:
        return {**self._host_side_state(), "capacity": self.capacity, "env_fields": list(ENV_FIELDS)}

    def load(self, jax_state: dict[str, Any], host: dict[str, Any]) -> None:
        c = jax_state["carry"]
        extra = {f: jnp.asarray(v) for f, v in c.env.items() if f not in ("qpos", "qvel", "t")}
        env = set_state(self.task, c.env["qpos"], c.env["qvel"], **extra)
        self.carry = Carry(env._replace(t=jnp.asarray(c.env["t"], jnp.int32)), *c[1:])
        self.reward_state, self.key = jax_state["reward"], jax_state["key"]
        self._load_host_side(host)

    # ------------------------------------------------------------------ host side of episodes
    def _frame(self, qpos: np.ndarray, qvel: np.ndarray) -> tuple[np.ndarray, Any]:
        """The final frame and its camera, rendered by MuJoCo on the host from an MJX state."""
        if self._render_env is None:
            from varp_jax.envs.registry import make_env

            self._render_env = make_env(
                self.r.task, width=self.r.run.image_size, height=self.r.run.image_size
            )
        env = self._render_env
        env.mj_data.qpos[:], env.mj_data.qvel[:] = qpos, qvel
        import mujoco

        mujoco.mj_forward(env.mj_model, env.mj_data)
        return env.render(), env.camera()

    def _pull_episodes(self) -> None:
        """At an episode boundary: the finished episodes of the first ``M`` environments go to the
        episode store (with the torso path, and the final frame when the labeller needs images)."""
        ep = jax.device_get(self.carry.ep)
        last = np.asarray(self.carry.last_return)
        self.episodes += self.r.num_envs
        for j in range(self.m_eps):
            extras: dict[str, Any] = {"track": ep.track[:, j].astype(np.float64)}
            if self.r.images is not None:
                extras["frame"], extras["camera"] = self._frame(ep.qpos[j], ep.qvel[j])
            self.store.add(ep.obs[:, j], ep.act[:, j], ep.reward[:, j], False, extras)
        flat = lambda x: jnp.asarray(x.reshape(-1, x.shape[-1]))
        learned = np.asarray(self._predict(self.reward_state.params, flat(ep.obs), flat(ep.act)))
        learned = learned.reshape(ep.reward.shape).sum(0)
        for j in range(min(self.m_eps, 20)):
            self.recent.append(
                {"return": float(last[j]), "success": None, "learned_return": float(learned[j])}
            )
        self.recent = self.recent[-20:]
        # the next episode's path starts at its reset state
        c = self.carry
        track0 = self.task.track_point(c.env.data)[: self.m_eps]
        self.carry = c._replace(ep=c.ep._replace(track=c.ep.track.at[0].set(track0)))

    def evaluate(self) -> dict[str, float]:
        """``--mjx-eval host`` (default): the CPU backend's evaluation (dm_control envs in worker
        processes, the deterministic policy on a host copy of the parameters); ``device``: one
        jitted MJX rollout of ``eval_episodes`` environments."""
        if self.r.run.mjx_eval == "host":
            return super().evaluate()
        ret = eval_rollout(self.task, self.carry.sac, self._split(), self.r.run.eval_episodes)
        return {"eval_return": float(jnp.mean(ret))}

    def _eval_policy(self) -> Any:
        """The deterministic policy of this step on the host CPU: a copy of the actor's parameters
        (the carry holding them is donated to the next device call, and --async-eval evaluates while
        that call runs)."""
        params = jax.device_put(self.carry.sac.actor_params, _host(), may_alias=False)
        spec = self.carry.sac.actor_spec
        return lambda obs: np.asarray(_act_deterministic(params, obs, spec))

    # ------------------------------------------------------------------ main loop
    def _run(self) -> dict[str, Any]:
        r = self.r
        self.maybe_resume()
        t0, s0 = time.time(), self.step
        bar = _progress(r.steps, s0, r.run.progress)
        info: dict[str, float] = {}
        events = [r.run.log_every, r.eval_every, r.checkpoint_every]
        try:
            with GracefulStop(self.resume_hint) as stop:  # SIGINT/SIGTERM: checkpoint after the call in
                self._stop = stop  # flight, then stop
                info = self._loop(t0, s0, bar, events, stop)
        finally:
            bar.close()
        return {"steps": self.step, "wall_s": time.time() - t0, **self._row(info, 0.0)}

    def _loop(self, t0: float, s0: int, bar: Any, events: list[int], stop: GracefulStop) -> dict[str, float]:
        r = self.r
        B, K, T = r.num_envs, self.k_steps, self.task.max_episode_steps
        per_chunk = B * K
        info: dict[str, float] = {}
        first = True  # this process's first run_chunks call: it compiles, unless the cache has it
        while self.step < r.steps:
            t_ep = (self.step // B) % T  # control step inside the current episode
            left_ep = (T - t_ep) // K
            gap = min(e - self.step % e for e in events)
            if self.pref_based and self.schedule.total_feedback < r.feedback.max_feedback:
                gap = min(gap, max(1, self.schedule.next_step - self.step))
            if self.step < r.seed_steps + r.unsup_steps:
                gap = min(gap, r.seed_steps + r.unsup_steps - self.step)
            n = max(1, min(left_ep, -(-gap // per_chunk), -(-(r.steps - self.step) // per_chunk)))
            if first:
                print(f"first MJX device call at step {self.step:,}: compiling the loop unless the "
                      f"compilation cache has it ({B} envs, {n} chunks of {K} steps)", flush=True)
            tc = time.perf_counter()
            # every leaf committed to the device: a carry mixing committed leaves (restored, or set by
            # the host between calls) with uncommitted ones is a new signature to jit and recompiles
            self.carry = jax.device_put(self.carry, self._device)
            with self._doing(f"the device call for steps {self.step:,} to {self.step + n * per_chunk:,}"):
                self.carry, m = run_chunks(
                    self.task,
                    self.carry,
                    jnp.asarray(n, jnp.int32),
                    k_steps=K,
                    n_updates=self.n_updates,
                    seed_steps=r.seed_steps,
                    phase=self._phase_reward(),
                    cfg=r.sac,
                    predict=self._predict_static if self.pref_based else None,
                )
                m = jax.device_get(m)
            sec = self._timed("device_loop", tc)
            prev = self.step
            self.step += n * per_chunk
            if first:
                first = False
                print(f"first MJX device call done in {sec:.1f} s (compilation and {n * per_chunk:,} env "
                      f"steps)", flush=True)
                self.log.write("events", {"step": self.step, "event": "first_device_call",
                                          "seconds": round(sec, 2)})
            if (self.step // B) % T == 0:
                tc = time.perf_counter()
                self._pull_episodes()
                self._timed("episodes", tc)
            info = {k: float(v) for k, v in m._asdict().items()}
            if not all(np.isfinite(v) for v in info.values()):
                raise NonFiniteError(f"SAC loss is not finite at step {self.step} ({self.out}): {info}")
            bar.update(self.step - prev)
            self.after_step(info, t0, s0, bar, prev=prev)
            _stop_if_asked([self], stop)
        return info

    def close(self) -> None:
        if self._render_env is not None:
            self._render_env.close()
        super().close()
