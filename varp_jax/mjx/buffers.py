"""The MJX loop's device state: the replay ring ``[L, B, ...]``, the episode buffers of the recorded
environments, the carry that holds them with the agent, and the carry of several seeds stacked
(:data:`SEED_AXES`). The programs that run on it are :mod:`varp_jax.mjx.chunks`."""

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from varp_jax import sac
from varp_jax.mjx.envs import EnvState, MJXTask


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


def ring_data(ring: Ring, use_true: bool | jax.Array) -> sac.ReplayData:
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


@functools.partial(jax.jit, static_argnames=("predict",), donate_argnums=(0,))
def relabel_ring(ring: Ring, params: Any, predict: Any) -> Ring:
    """Every ring row's learned reward recomputed with ``params`` (on the device, in 64k-row chunks)."""
    L, B = ring.reward.shape
    obs, act = ring.obs.reshape(L * B, -1), ring.act.reshape(L * B, -1)
    return ring._replace(reward=predict(params, obs, act).reshape(L, B))


@jax.jit
def finished_episodes(ep: EpisodeBuf, slots: jax.Array, envs: jax.Array) -> dict[str, jax.Array]:
    """The finished episodes of environments ``envs`` (in slots ``slots``), environment-major."""
    return {"obs": ep.obs[slots, :, envs], "act": ep.act[slots, :, envs], "reward": ep.reward[slots, :, envs],
            "track": ep.track[slots, :, envs], "qpos": ep.qpos[slots, envs], "qvel": ep.qvel[slots, envs]}
