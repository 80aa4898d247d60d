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

``--seeds``: :class:`MJXSeedsTrainer` runs the seeds' loops as one vmapped program (:data:`SEED_AXES`).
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
from varp_jax.mjx.envs import EnvState, MJXTask, make_mjx_task, max_resets, set_state, stagger_offsets
from varp_jax.run_io import GracefulStop, NonFiniteError, RunInterrupted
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
    """The episodes of the first ``M`` environments (what the host's episode store gets), in two
    slots per environment: the episode running in slot ``count % 2``, the last finished one in the
    other (kept until the host reads it: a device call is at most one episode long, so no
    environment finishes twice in one)."""

    obs: jax.Array  # [2, T, M, d]
    act: jax.Array  # [2, T, M, a]
    reward: jax.Array  # [2, T, M]
    track: jax.Array  # [2, T + 1, M, 3] torso positions: reset state, then after every step
    qpos: jax.Array  # [2, M, nq] final state (to render the last frame)
    qvel: jax.Array  # [2, M, nv]
    count: jax.Array  # [M] int32 episodes each environment has finished
    start: jax.Array  # [2, M] int32 control step the slot's episode started at (0: a whole episode)
    ended: jax.Array  # [2, M] int32 env steps (all envs) done when the slot's episode ended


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
    t0: jax.Array | None = None,
) -> Carry:
    """The carry of a new run; ``t0`` ``[B]``: each environment's first control step (default 0:
    aligned episodes; :func:`~varp_jax.mjx.envs.stagger_offsets` staggers them)."""
    k_env, k_run = jax.random.split(key)
    env = task.reset(k_env, num_envs)
    if t0 is not None:
        env = env._replace(t=jnp.asarray(t0, jnp.int32))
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
    zi = lambda *s: jnp.zeros(s, jnp.int32)
    ep = EpisodeBuf(
        z(2, T, m_eps, d),
        z(2, T, m_eps, a),
        z(2, T, m_eps),
        z(2, T + 1, m_eps, 3),
        z(2, m_eps, task.mj_model.nq),
        z(2, m_eps, task.mj_model.nv),
        zi(m_eps),
        zi(2, m_eps).at[0].set(env.t[:m_eps]),
        zi(2, m_eps),
    )
    ep = ep._replace(track=ep.track.at[0, 0].set(task.track_point(env.data)[:m_eps]))
    return Carry(env, ring, ep, sac_state, reward_params, k_run, jnp.zeros((), jnp.int32), z(B), z(B))


def _env_step(task: MJXTask, carry: Carry, seed_steps: int, predict: Any,
              fresh: tuple[EnvState, jax.Array] | None = None) -> Carry:
    """One control step of every environment; ``fresh``: ``(states, env indices)`` for
    :meth:`MJXTask.step_staggered`, ``None``: the aligned batch's :meth:`MJXTask.step`."""
    key, k_act, k_rand, k_reset = jax.random.split(carry.key, 4)
    env = carry.env
    B = env.obs.shape[0]
    policy = sac.act(carry.sac, env.obs, k_act)
    rand = jax.random.uniform(k_rand, policy.shape, minval=-1.0, maxval=1.0)
    action = jnp.where(carry.step < seed_steps, rand, policy)
    if fresh is None:
        new_env, out = task.step(env, action, k_reset)
    else:
        new_env, out = task.step_staggered(env, action, *fresh)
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
    e = carry.ep
    m = e.obs.shape[2]
    t, j = env.t[:m], jnp.arange(m)
    slot = e.count % 2
    done = out.truncated[:m]
    # the slot each write goes to, or 2 (past the end: dropped) for the environments it is not for
    fin = jnp.where(done, slot, 2)
    nxt = jnp.where(done, 1 - slot, 2)
    step = carry.step + B
    ep = EpisodeBuf(
        e.obs.at[slot, t, j].set(env.obs[:m]),
        e.act.at[slot, t, j].set(action[:m]),
        e.reward.at[slot, t, j].set(out.reward[:m]),
        e.track.at[slot, t + 1, j].set(out.track[:m]).at[nxt, 0, j].set(
            task.track_point(new_env.data)[:m], mode="drop"),
        e.qpos.at[fin, j].set(out.qpos[:m], mode="drop"),
        e.qvel.at[fin, j].set(out.qvel[:m], mode="drop"),
        e.count + done.astype(jnp.int32),
        e.start.at[nxt, j].set(0, mode="drop"),
        e.ended.at[fin, j].set(step, mode="drop"),
    )
    ret = carry.ep_return + out.reward
    last = jnp.where(out.truncated, ret, carry.last_return)
    ret = jnp.where(out.truncated, 0.0, ret)
    return carry._replace(
        env=new_env, ring=ring, ep=ep, key=key, step=step, ep_return=ret, last_return=last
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
    n_fresh: int = 0,
    seeds: bool = False,
) -> tuple[Carry, sac.SACMetrics]:
    """``n_chunks`` (a traced count: one compilation for every count) chunks of ``k_steps`` batched env
    steps + ``n_updates`` SAC updates (see the module doc). ``phase``: ``"true"`` (SAC on the true
    reward), ``"learned"`` or ``"entropy"``; it is passed to the device as a number, so a preference
    run's unsupervised and learned phases share one compilation. ``predict``: the reward model's
    function of ``(params, obs, act)`` (hashable; ``None`` skips the prediction, for SAC on the true
    reward). ``n_fresh``: 0 for an aligned batch; for staggered episodes the fresh states drawn at
    each chunk's start (:func:`~varp_jax.mjx.envs.max_resets`). ``seeds``: ``carry`` holds several
    seeds on a leading axis (:data:`SEED_AXES`, :func:`stack_seeds`), run as one vmapped program.
    Returns the metrics of the last chunk (``[S]`` leaves with ``seeds``)."""
    if phase not in PHASES:
        raise ValueError(f"phase must be one of {PHASES}, got {phase!r}")
    fn = _run_chunks_seeds if seeds else _run_chunks
    return fn(task, carry, n_chunks, jnp.asarray(PHASES.index(phase), jnp.int32), k_steps=k_steps,
              n_updates=n_updates, seed_steps=seed_steps, cfg=cfg, predict=predict, n_fresh=n_fresh)


_STATIC = ("task", "k_steps", "n_updates", "seed_steps", "cfg", "predict", "n_fresh")


def _chunks(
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
    n_fresh: int = 0,
) -> tuple[Carry, sac.SACMetrics]:
    def chunk(_, cm):
        c, _m = cm
        fresh = None
        if n_fresh:  # staggered: the environments whose time limit falls in this chunk, and their states
            key, k_fresh = jax.random.split(c.key)
            sel = jax.lax.top_k(c.env.t, n_fresh)[1]
            fresh = (task.reset(k_fresh, n_fresh), sel)
            c = c._replace(key=key)
        c = jax.lax.fori_loop(0, k_steps, lambda _, x: _env_step(task, x, seed_steps, predict, fresh), c)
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


_run_chunks = jax.jit(_chunks, static_argnames=_STATIC, donate_argnums=(1,))

# Several seeds in one program: the leaves that depend only on the step count (the same for every
# seed: the control steps of the episodes, the ring's write position, the episode counters) have no
# seed axis, so the branches on them (the aligned batch's reset, the seed steps) stay branches under
# vmap and the writes keep one index; everything else has the seeds on axis 0.
SEED_AXES = Carry(
    env=EnvState(data=0, obs=0, t=None),
    ring=Ring(obs=0, act=0, next_obs=0, true_reward=0, reward=0, ptr=None, filled=None),
    ep=EpisodeBuf(obs=0, act=0, reward=0, track=0, qpos=0, qvel=0, count=None, start=None, ended=None),
    sac=0,
    reward_params=0,
    key=0,
    step=None,
    ep_return=0,
    last_return=0,
)


def _chunks_seeds(task: MJXTask, carry: Carry, n_chunks: jax.Array, phase_id: jax.Array, *, k_steps: int,
                  n_updates: int, seed_steps: int, cfg: sac.SACConfig, predict: Any,
                  n_fresh: int = 0) -> tuple[Carry, sac.SACMetrics]:
    """:func:`_chunks` of ``S`` seeds at once (``carry`` stacked by :func:`stack_seeds`)."""
    def one(c: Carry) -> tuple[Carry, sac.SACMetrics]:
        return _chunks(task, c, n_chunks, phase_id, k_steps=k_steps, n_updates=n_updates,
                       seed_steps=seed_steps, cfg=cfg, predict=predict, n_fresh=n_fresh)

    return jax.vmap(one, in_axes=(SEED_AXES,), out_axes=(SEED_AXES, 0))(carry)


_run_chunks_seeds = jax.jit(_chunks_seeds, static_argnames=_STATIC, donate_argnums=(1,))


def _is_none(x: Any) -> bool:
    return x is None


def stack_seeds(carries: list[Carry]) -> Carry:
    """One carry of ``S`` seeds (:data:`SEED_AXES`); the shared leaves must be equal across seeds."""
    def stack(axis, *xs):
        if axis is None:
            for x in xs[1:]:
                if not all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(xs[0]), jax.tree.leaves(x),
                                                                strict=True)):
                    raise ValueError("the seeds' carries differ in a leaf they share (step counters)")
            return xs[0]
        return jax.tree.map(lambda *a: jnp.stack(a), *xs)

    return jax.tree.map(stack, SEED_AXES, *carries, is_leaf=_is_none)


def seed_of(batch: Carry, i: int, part: str | None = None) -> Any:
    """Seed ``i``'s carry (or its field ``part``) from a stacked one."""
    axes, tree = (SEED_AXES, batch) if part is None else (getattr(SEED_AXES, part), getattr(batch, part))
    # the shared leaves copied too: the seed's carry may be donated (e.g. to relabel_ring)
    return jax.tree.map(lambda a, x: jax.tree.map(jnp.copy if a is None else (lambda y: y[i]), x), axes, tree,
                        is_leaf=_is_none)


@functools.partial(jax.jit, donate_argnums=(0,))
def _set_row(b: Any, i: jax.Array, x: Any) -> Any:
    return jax.tree.map(lambda b, x: b.at[i].set(x), b, x)


def set_seed(batch: Carry, i: int, value: Any, part: str | None = None) -> Carry:
    """``batch`` with seed ``i``'s carry (or field ``part``) replaced by ``value`` (DONATES the
    replaced leaves of ``batch``; the shared leaves keep the batch's)."""
    axes = SEED_AXES if part is None else getattr(SEED_AXES, part)
    tree = batch if part is None else getattr(batch, part)

    def put(a, b, x):
        return b if a is None else _set_row(b, jnp.asarray(i, jnp.int32), x)

    new = jax.tree.map(put, axes, tree, value, is_leaf=_is_none)
    return new if part is None else batch._replace(**{part: new})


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
        ring = relabel_ring(self.t._part("ring"), reward_fn.args[0], self.t._predict_static)
        # a copy: the carry is donated to the next device call, the trainer's reward state is not
        params = jax.tree.map(jnp.copy, reward_fn.args[0])
        self.t._set_part("ring", ring)
        self.t._set_part("reward_params", params)


@jax.jit
def _finished(ep: EpisodeBuf, slots: jax.Array, envs: jax.Array) -> dict[str, jax.Array]:
    """The finished episodes of environments ``envs`` (in slots ``slots``), environment-major."""
    return {"obs": ep.obs[slots, :, envs], "act": ep.act[slots, :, envs], "reward": ep.reward[slots, :, envs],
            "track": ep.track[slots, :, envs], "qpos": ep.qpos[slots, envs], "qvel": ep.qvel[slots, envs]}


class _SeedBatch:
    """The stacked carry of several seeds (:func:`stack_seeds`) that their trainers read and write."""

    def __init__(self, carries: list[Carry]):
        self.carry = stack_seeds(carries)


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
        # staggered (the default): every environment's episodes are recorded for the episode store,
        # which keeps B-Pref's 100; aligned: the first 64 (they all end together), and the store
        # holds at least one batch of them
        self.stagger = bool(r.run.mjx_stagger)
        B = r.num_envs
        self.offsets = stagger_offsets(B, T) if self.stagger else np.zeros(B, np.int32)
        self.n_fresh = max_resets(self.offsets, self.k_steps, T) if self.stagger else 0
        self.m_eps = B if self.stagger else min(B, 64)
        self._device = jax.devices()[0]
        self._batch: _SeedBatch | None = None  # set when this trainer is one seed of a vmapped batch
        self._seed_index = 0
        self._carry: Carry | None = init_carry(
            self.task,
            k3,
            r.num_envs,
            self.capacity,
            self.m_eps,
            sac.init(k1, d, a, r.sac),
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
        """After a device call: the whole episodes the recorded environments finished in it go to
        the episode store in the order they ended (with the torso path, and the final frame when the
        labeller needs images), and their returns to the logged ones. A first episode cut short by
        staggering (it started at a control step past 0) is not stored: compared with whole episodes
        its return would only say that it is shorter, and a window of it is no different from one
        of a whole episode only while it is as long as the window (documented in docs/mjx.md)."""
        shared = (self._carry if self._batch is None else self._batch.carry).ep  # counters: no seed axis
        count = np.asarray(shared.count, np.int64)
        new = np.flatnonzero(count > self._seen)
        if not len(new):
            return
        ep = self._part("ep")
        if np.any(count - self._seen > 1):
            raise RuntimeError("an environment finished two episodes in one device call (the call is "
                               "longer than an episode)")
        slots = (count[new] - 1) % 2
        start, ended = np.asarray(ep.start)[slots, new], np.asarray(ep.ended)[slots, new]
        self._seen = count
        keep = start == 0
        new, slots, ended = new[keep], slots[keep], ended[keep]
        order = np.lexsort((new, ended))  # by the step they ended at, then environment
        new, slots = new[order], slots[order]
        self.episodes += len(new) * self.r.num_envs // self.m_eps  # aligned: the unrecorded ones too
        new, slots = new[-self.store.max_size:], slots[-self.store.max_size:]  # what the store keeps
        if not len(new):
            return
        got = jax.device_get(_finished(ep, jnp.asarray(slots), jnp.asarray(new)))
        for j in range(len(new)):
            extras: dict[str, Any] = {"track": got["track"][j].astype(np.float64)}
            if self.r.images is not None:
                extras["frame"], extras["camera"] = self._frame(got["qpos"][j], got["qvel"][j])
            self.store.add(got["obs"][j], got["act"][j], got["reward"][j], False, extras)
        T = self.task.max_episode_steps
        flat = lambda x: jnp.asarray(x[-20:].reshape(-1, x.shape[-1]))
        learned = np.asarray(self._predict(self.reward_state.params, flat(got["obs"]), flat(got["act"])))
        learned = learned.reshape(-1, T).sum(1)
        returns = got["reward"][-20:].sum(1)
        for ret, lr in zip(returns, learned, strict=True):
            self.recent.append({"return": float(ret), "success": None, "learned_return": float(lr)})
        self.recent = self.recent[-20:]

    def evaluate(self) -> dict[str, float]:
        """``--mjx-eval host`` (default): the CPU backend's evaluation (dm_control envs in worker
        processes, the deterministic policy on a host copy of the parameters); ``device``: one
        jitted MJX rollout of ``eval_episodes`` environments."""
        if self.r.run.mjx_eval == "host":
            return super().evaluate()
        ret = eval_rollout(self.task, self.sac_state, self._split(), self.r.run.eval_episodes)
        return {"eval_return": float(jnp.mean(ret))}

    def _eval_policy(self) -> Any:
        """The deterministic policy of this step on the host CPU: a copy of the actor's parameters
        (the carry holding them is donated to the next device call, and --async-eval evaluates while
        that call runs)."""
        state = self.sac_state
        params = jax.device_put(state.actor_params, _host(), may_alias=False)
        spec = state.actor_spec
        return lambda obs: np.asarray(_act_deterministic(params, obs, spec))

    # ------------------------------------------------------------------ main loop
    def _run(self) -> dict[str, Any]:
        return run_mjx([self])[0]

    def _chunks_now(self, events: list[int]) -> int:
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


def run_mjx(learners: list[MJXTrainer]) -> list[dict[str, Any]]:
    """Train one MJX run, or several seeds of one configuration as one vmapped program (their carries
    stacked, :func:`stack_seeds`; one run directory each, the host side of each seed as a lone run's).
    The seeds resume together: their checkpoints must be at one step."""
    lead = learners[0]
    r = lead.r
    for L in learners:
        L.maybe_resume()
    if len({L.step for L in learners}) != 1:
        raise RuntimeError(f"seeds resumed at different steps {[L.step for L in learners]}; resume them "
                           f"one by one")
    batch = None
    if len(learners) > 1:
        batch = _SeedBatch([L.carry for L in learners])
        for i, L in enumerate(learners):
            L.attach(batch, i)
    t0, s0 = time.time(), lead.step
    bar = _progress(r.steps, s0, r.run.progress)
    info: list[dict[str, float]] = [{} for _ in learners]
    try:
        with GracefulStop(lead.resume_hint) as stop:  # SIGINT/SIGTERM: checkpoint after the call in
            for L in learners:  # flight, then stop
                L._stop = stop
            info = _mjx_loop(learners, batch, t0, s0, bar, stop)
    finally:
        bar.close()
    wall = time.time() - t0
    return [{"steps": L.step, "wall_s": wall, **L._row(i, 0.0)} for L, i in zip(learners, info, strict=True)]


def _mjx_loop(learners: list[MJXTrainer], batch: _SeedBatch | None, t0: float, s0: int, bar: Any,
              stop: GracefulStop) -> list[dict[str, float]]:
    lead = learners[0]
    r = lead.r
    per_chunk = r.num_envs * lead.k_steps
    events = [r.run.log_every, r.eval_every, r.checkpoint_every]
    info: list[dict[str, float]] = [{} for _ in learners]
    first = True  # this process's first run_chunks call: it compiles, unless the cache has it
    while lead.step < r.steps:
        plans = {L._chunks_now(events) for L in learners}
        phases = {L._phase_reward() for L in learners}
        if len(plans) != 1 or len(phases) != 1:  # the seeds share one schedule: they cannot part
            raise RuntimeError(f"the seeds' device calls differ at step {lead.step:,}: {plans}, {phases}")
        n = plans.pop()
        if first:
            seeds = f", {len(learners)} seeds vmapped" if batch is not None else ""
            print(f"first MJX device call at step {lead.step:,}: compiling the loop unless the "
                  f"compilation cache has it ({r.num_envs} envs{seeds}, {n} chunks of {lead.k_steps} steps)",
                  flush=True)
        tc = time.perf_counter()
        # every leaf committed to the device: a carry mixing committed leaves (restored, or set by
        # the host between calls) with uncommitted ones is a new signature to jit and recompiles
        kw = dict(k_steps=lead.k_steps, n_updates=lead.n_updates, seed_steps=r.seed_steps,
                  phase=phases.pop(), cfg=r.sac, predict=lead._predict_static if lead.pref_based else None,
                  n_fresh=lead.n_fresh)
        with lead._doing(f"the device call for steps {lead.step:,} to {lead.step + n * per_chunk:,}"):
            if batch is None:
                lead.carry = jax.device_put(lead.carry, lead._device)
                lead.carry, m = run_chunks(lead.task, lead.carry, jnp.asarray(n, jnp.int32), **kw)
                ms = [jax.device_get(m)]
            else:
                batch.carry = jax.device_put(batch.carry, lead._device)
                batch.carry, m = run_chunks(lead.task, batch.carry, jnp.asarray(n, jnp.int32), seeds=True,
                                            **kw)
                m = jax.device_get(m)
                ms = [jax.tree.map(lambda x, i=i: x[i], m) for i in range(len(learners))]
        sec = lead._timed("device_loop", tc)
        prev = lead.step
        for L, m_i, k in zip(learners, ms, range(len(learners)), strict=True):
            if L is not lead:
                L.timers = lead.timers
            L.step = prev + n * per_chunk
            if first:
                L.log.write("events", {"step": L.step, "event": "first_device_call",
                                       "seconds": round(sec, 2)})
            tc = time.perf_counter()
            L._pull_episodes()
            L._timed("episodes", tc)
            info[k] = {key: float(v) for key, v in m_i._asdict().items()}
            if not all(np.isfinite(v) for v in info[k].values()):
                raise NonFiniteError(f"SAC loss is not finite at step {L.step} ({L.out}): {info[k]}")
        if first:
            first = False
            print(f"first MJX device call done in {sec:.1f} s (compilation and "
                  f"{n * per_chunk * len(learners):,} env steps)", flush=True)
        bar.update(lead.step - prev)
        for L, i in zip(learners, info, strict=True):
            L.after_step(i, t0, s0, bar if L is lead else None, prev=prev)
        _stop_if_asked(learners, stop)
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
        try:
            return run_mjx(self.learners)
        except KeyboardInterrupt as e:
            if not isinstance(e, RunInterrupted):  # stopped at once (see Trainer.run)
                for L in self.learners:
                    L.abandon_eval()
            raise
        finally:
            for L in self.learners:
                L.close()
