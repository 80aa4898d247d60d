"""Soft Actor-Critic in pure JAX/Flax (linen): the inner RL loop of PEBBLE/VARP.

Pure functions over a :class:`SACState` pytree; ``cfg`` (a hashable frozen :class:`SACConfig`) is
always static. ``update`` is one gradient step on a given batch; ``update_many`` runs ``K`` steps in
one device call (``lax.scan``), sampling the ``K`` batches on the device from :class:`ReplayData`.
Both share :func:`_sample_and_update`, so K calls of ``update`` with ``sample_batch`` and the same
key splitting give the same result as one ``update_many`` call. Everything vmaps over a leading
seed axis of the state (and of the keys).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from varp_jax.networks import INITS, MLP, concat


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Hyper-parameters of SAC (hashable; pass as a static argument).

    Attributes:
        hidden: hidden layer sizes of the actor and of each of the two critics.
        batch_size: transitions per gradient step.
        actor_lr: Adam learning rate of the actor.
        critic_lr: Adam learning rate of the twin critic.
        alpha_lr: Adam learning rate of ``log_alpha`` (the temperature).
        init_temperature: initial temperature ``alpha``.
        tau: soft target update rate, ``target <- tau * online + (1 - tau) * target``.
        gamma: discount.
        actor_update_freq: update actor and temperature every this many steps.
        target_update_freq: soft-update the target critic every this many steps.
        log_std_min: lower bound of the actor's log-std (tanh rescaled into [min, max]).
        log_std_max: upper bound of the actor's log-std.
        target_entropy: entropy target of the temperature update; ``None`` means ``-act_dim``.
        scan_unroll: ``lax.scan`` unroll factor of ``update_many`` (speed only: the same updates,
            equal up to float rounding; ``benchmarks.bench_sac --unroll`` measures it).
        compute_dtype: dtype of the networks' layer arithmetic in the update (``"float32"`` or
            ``"bfloat16"``: bfloat16 matmul inputs, float32 parameters, optimiser state, outputs and
            losses). Acting (``act``) always runs in float32 on the same parameters. ``bfloat16`` is
            ours (B-Pref trains in float32); ``benchmarks.bench_sac --group`` measures its speed.
        init: the networks' layer initialiser (:data:`varp_jax.networks.INITS`): ``lecun`` (flax's
            default, ours) or ``orthogonal`` (B-Pref's ``utils.weight_init``: orthogonal weights, zero
            biases); only :func:`init` reads it.
    """

    hidden: tuple[int, ...] = (256, 256, 256)
    batch_size: int = 512
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 1e-4
    init_temperature: float = 0.1
    tau: float = 0.005
    gamma: float = 0.99
    actor_update_freq: int = 1
    target_update_freq: int = 2
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    target_entropy: float | None = None
    scan_unroll: int = 1
    compute_dtype: str = "float32"
    init: str = "lecun"

    def __post_init__(self) -> None:
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"compute_dtype must be 'float32' or 'bfloat16', got {self.compute_dtype!r}")
        if self.init not in INITS:
            raise ValueError(f"init must be one of {INITS}, got {self.init!r}")

    @classmethod
    def metaworld(cls) -> SACConfig:
        """B-Pref/PEBBLE Meta-World SAC (rll-research/BPref ``config/agent/sac_metaworld.yaml`` and
        ``scripts/*/run_PEBBLE.sh`` overrides): 3x256, batch 512, actor/critic lr 3e-4, alpha lr 1e-4,
        init temperature 0.1, tau 0.005, gamma 0.99, actor every step, target every 2 steps."""
        return cls()

    @classmethod
    def dmc(cls, domain: str = "walker") -> SACConfig:
        """B-Pref/PEBBLE DeepMind-Control SAC (rll-research/BPref ``config/agent/sac.yaml``): 2x1024,
        batch 1024, alpha lr 1e-4, init temperature 0.1, tau 0.005, target every 2 steps. Actor/critic
        lr from the run scripts: walker 5e-4 (``scripts/walker_walk``), quadruped 1e-4
        (``scripts/quadruped_walk``); cheetah 5e-4 (BPref has no cheetah script; 5e-4 is what
        BPref-derived cheetah_run scripts use, matching walker)."""
        lrs = {"walker": 5e-4, "cheetah": 5e-4, "quadruped": 1e-4}
        if domain not in lrs:
            raise ValueError(f"unknown DMC domain {domain!r}; known: {sorted(lrs)}")
        lr = lrs[domain]
        return cls(hidden=(1024, 1024), batch_size=1024, actor_lr=lr, critic_lr=lr)


def sac_preset(task_family_or_domain: str) -> SACConfig:
    """Preset by name: ``"metaworld"`` (or any ``metaworld_*``/``*-v2``/``*-v3`` task), or a DMC domain
    / task such as ``"walker"``, ``"walker_walk"``, ``"cheetah_run"``, ``"quadruped_walk"``."""
    name = task_family_or_domain.lower()
    if name.startswith("metaworld") or name.endswith(("-v2", "-v3")):
        return SACConfig.metaworld()
    return SACConfig.dmc(name.split("_")[0].split("-")[0])


class Batch(NamedTuple):
    """One training batch (float32). ``terminated`` is 1 only at true terminal states (not time-outs)."""

    obs: jax.Array  # [B, obs_dim]
    act: jax.Array  # [B, act_dim]
    reward: jax.Array  # [B]
    next_obs: jax.Array  # [B, obs_dim]
    terminated: jax.Array  # [B]


class ReplayData(NamedTuple):
    """Device-resident replay storage: rows ``[0, size)`` of the ``[C, ...]`` arrays are valid."""

    obs: jax.Array  # [C, obs_dim]
    act: jax.Array  # [C, act_dim]
    reward: jax.Array  # [C]
    next_obs: jax.Array  # [C, obs_dim]
    terminated: jax.Array  # [C]
    size: jax.Array  # [] int32


class SACMetrics(NamedTuple):
    """Scalars of one step (``update``) or means over the K steps (``update_many``).

    ``actor_loss`` is 0 on steps without an actor update; ``entropy`` is the policy's entropy estimate
    ``-E[log pi(a'|s')]`` on the batch's next observations (always computed)."""

    critic_loss: jax.Array
    actor_loss: jax.Array
    alpha: jax.Array
    entropy: jax.Array
    q_mean: jax.Array


class Actor(nn.Module):
    """Diagonal Gaussian before tanh: ``[B, obs_dim]`` -> mean ``[B, A]``, log-std ``[B, A]``."""

    hidden: tuple[int, ...]
    act_dim: int
    log_std_min: float
    log_std_max: float
    dtype: Any = None  # layer compute dtype (None: float32); the output is float32 either way
    initializer: str = "lecun"  # SACConfig.init (only init reads it)

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = MLP(self.hidden, 2 * self.act_dim, initializer=self.initializer, dtype=self.dtype)(obs)
        mean, log_std = jnp.split(out, 2, axis=-1)
        log_std = jnp.tanh(log_std)  # rescale into [min, max] smoothly (as B-Pref does)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (log_std + 1.0)
        return mean, log_std


class TwinQ(nn.Module):
    """Two independent Q MLPs evaluated as one vmapped net: ``[B, d], [B, A]`` -> ``[2, B]``."""

    hidden: tuple[int, ...]
    dtype: Any = None  # layer compute dtype (None: float32); the output is float32 either way
    initializer: str = "lecun"  # SACConfig.init (only init reads it)

    @nn.compact
    def __call__(self, obs: jax.Array, act: jax.Array) -> jax.Array:
        qs = nn.vmap(MLP, variable_axes={"params": 0}, split_rngs={"params": True},
                     in_axes=None, out_axes=0, axis_size=2)(self.hidden, 1, initializer=self.initializer,
                                                            dtype=self.dtype)
        return qs(concat(obs, act))[..., 0]


class SACState(struct.PyTreeNode):
    """All learnable state of one SAC agent (a pytree; stack along axis 0 for several seeds)."""

    actor_params: dict
    critic_params: dict
    target_critic_params: dict
    log_alpha: jax.Array  # []
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    alpha_opt: optax.OptState
    step: jax.Array  # [] int32, number of updates done
    actor_spec: tuple = struct.field(pytree_node=False, default=())  # (hidden, act_dim, lo, hi)


def _nets(act_dim: int, cfg: SACConfig) -> tuple[Actor, TwinQ]:
    """The update's networks, in ``cfg.compute_dtype`` (parameters are float32 either way, so the same
    parameters serve float32 acting)."""
    dtype = jnp.bfloat16 if cfg.compute_dtype == "bfloat16" else None
    return (Actor(cfg.hidden, act_dim, cfg.log_std_min, cfg.log_std_max, dtype=dtype, initializer=cfg.init),
            TwinQ(cfg.hidden, dtype=dtype, initializer=cfg.init))


def _opts(cfg: SACConfig) -> tuple[optax.GradientTransformation, ...]:
    return optax.adam(cfg.actor_lr), optax.adam(cfg.critic_lr), optax.adam(cfg.alpha_lr)


@functools.partial(jax.jit, static_argnames=("obs_dim", "act_dim", "cfg"))
def init(key: jax.Array, obs_dim: int, act_dim: int, cfg: SACConfig) -> SACState:
    """Fresh agent: random actor/critic, target = critic, ``log_alpha = log(init_temperature)``.
    One jitted program (the same parameters as op by op, bit for bit on the CPU): run op by op, the
    initialisers compiled dozens of small programs, 3.4 s at DMC sizes on the 2-core CPU against
    1.3 s."""
    actor, critic = _nets(act_dim, cfg)
    k_actor, k_critic = jax.random.split(key)
    obs, act = jnp.zeros((1, obs_dim), jnp.float32), jnp.zeros((1, act_dim), jnp.float32)
    actor_params = actor.init(k_actor, obs)
    critic_params = critic.init(k_critic, obs, act)
    log_alpha = jnp.asarray(jnp.log(cfg.init_temperature), jnp.float32)
    a_opt, c_opt, t_opt = _opts(cfg)
    return SACState(actor_params=actor_params, critic_params=critic_params,
                    target_critic_params=jax.tree.map(jnp.copy, critic_params), log_alpha=log_alpha,
                    actor_opt=a_opt.init(actor_params), critic_opt=c_opt.init(critic_params),
                    alpha_opt=t_opt.init(log_alpha), step=jnp.zeros((), jnp.int32),
                    actor_spec=(cfg.hidden, act_dim, cfg.log_std_min, cfg.log_std_max))


def sample_action(actor: Actor, params: dict, obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Reparameterised tanh-Gaussian sample ``[B, A]`` and its log-probability ``[B]``."""
    mean, log_std = actor.apply(params, obs)
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
    a = jnp.tanh(u)
    log_normal = -0.5 * (((u - mean) / jnp.exp(log_std)) ** 2 + 2 * log_std + jnp.log(2 * jnp.pi))
    # log|d tanh(u)/du| = 2 (log 2 - u - softplus(-2u)), numerically stable
    log_det = 2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    return a, jnp.sum(log_normal - log_det, axis=-1)


@functools.partial(jax.jit, static_argnames=("deterministic",))
def act(state: SACState, obs: jax.Array, key: jax.Array, deterministic: bool = False) -> jax.Array:
    """Actions ``[B, act_dim]`` in [-1, 1] for ``obs [B, obs_dim]``; deterministic = ``tanh(mean)``."""
    actor = Actor(*state.actor_spec)
    if deterministic:
        return jnp.tanh(actor.apply(state.actor_params, obs)[0])
    return sample_action(actor, state.actor_params, obs, key)[0]


def critic_target(state: SACState, batch: Batch, key: jax.Array,
                  cfg: SACConfig) -> tuple[jax.Array, jax.Array]:
    """TD target ``r + gamma (1 - terminated) (min_i Q'_i(s', a') - alpha log pi(a'|s'))`` ``[B]``
    and ``log pi(a'|s')`` ``[B]``. Truncation is not terminal: time-outs bootstrap."""
    actor, critic = _nets(batch.act.shape[-1], cfg)
    next_a, next_logp = sample_action(actor, state.actor_params, batch.next_obs, key)
    next_q = jnp.min(critic.apply(state.target_critic_params, batch.next_obs, next_a), axis=0)
    next_v = next_q - jnp.exp(state.log_alpha) * next_logp
    target = batch.reward + cfg.gamma * (1.0 - batch.terminated) * next_v
    return jax.lax.stop_gradient(target), next_logp


def gradient_step(state: SACState, batch: Batch, key: jax.Array,
                  cfg: SACConfig) -> tuple[SACState, SACMetrics]:
    """One SAC step: critic; then (every ``actor_update_freq``) actor + temperature; then (every
    ``target_update_freq``) the soft target update. Order and schedule follow B-Pref's SACAgent."""
    act_dim = batch.act.shape[-1]
    actor, critic = _nets(act_dim, cfg)
    a_opt, c_opt, t_opt = _opts(cfg)
    target_entropy = -float(act_dim) if cfg.target_entropy is None else cfg.target_entropy
    k_target, k_actor = jax.random.split(key)
    step = state.step + 1

    target, next_logp = critic_target(state, batch, k_target, cfg)

    def critic_loss_fn(params: dict) -> tuple[jax.Array, jax.Array]:
        q = critic.apply(params, batch.obs, batch.act)  # [2, B]
        return jnp.sum(jnp.mean((q - target[None]) ** 2, axis=-1)), jnp.mean(q)

    (c_loss, q_mean), c_grads = jax.value_and_grad(critic_loss_fn, has_aux=True)(state.critic_params)
    c_updates, critic_opt = c_opt.update(c_grads, state.critic_opt, state.critic_params)
    critic_params = optax.apply_updates(state.critic_params, c_updates)

    def actor_step(s: SACState) -> tuple[dict, optax.OptState, jax.Array, optax.OptState, jax.Array]:
        alpha = jnp.exp(s.log_alpha)

        def actor_loss_fn(params: dict) -> tuple[jax.Array, jax.Array]:
            a, logp = sample_action(actor, params, batch.obs, k_actor)
            q = jnp.min(critic.apply(critic_params, batch.obs, a), axis=0)
            return jnp.mean(alpha * logp - q), logp

        (a_loss, logp), a_grads = jax.value_and_grad(actor_loss_fn, has_aux=True)(s.actor_params)
        a_updates, actor_opt = a_opt.update(a_grads, s.actor_opt, s.actor_params)
        gap = jax.lax.stop_gradient(-logp - target_entropy)  # entropy minus target, [B]
        t_grad = jax.grad(lambda la: jnp.mean(jnp.exp(la) * gap))(s.log_alpha)
        t_updates, alpha_opt = t_opt.update(t_grad, s.alpha_opt, s.log_alpha)
        return (optax.apply_updates(s.actor_params, a_updates), actor_opt,
                optax.apply_updates(s.log_alpha, t_updates), alpha_opt, a_loss)

    def no_actor_step(s: SACState) -> tuple[dict, optax.OptState, jax.Array, optax.OptState, jax.Array]:
        return s.actor_params, s.actor_opt, s.log_alpha, s.alpha_opt, jnp.zeros((), jnp.float32)

    if cfg.actor_update_freq == 1:  # static: no cond (XLA:GPU usually reads its predicate on the host)
        actor_params, actor_opt, log_alpha, alpha_opt, a_loss = actor_step(state)
    else:
        actor_params, actor_opt, log_alpha, alpha_opt, a_loss = jax.lax.cond(
            step % cfg.actor_update_freq == 0, actor_step, no_actor_step, state)

    tau = jnp.where(step % cfg.target_update_freq == 0, cfg.tau, 0.0)
    target_params = optax.incremental_update(critic_params, state.target_critic_params, tau)

    new_state = state.replace(actor_params=actor_params, critic_params=critic_params,
                              target_critic_params=target_params, log_alpha=log_alpha,
                              actor_opt=actor_opt, critic_opt=critic_opt, alpha_opt=alpha_opt, step=step)
    metrics = SACMetrics(critic_loss=c_loss, actor_loss=a_loss, alpha=jnp.exp(log_alpha),
                         entropy=-jnp.mean(next_logp), q_mean=q_mean)
    return new_state, metrics


@functools.partial(jax.jit, static_argnames=("cfg",))
def update(state: SACState, batch: Batch, key: jax.Array, cfg: SACConfig) -> tuple[SACState, SACMetrics]:
    """One jitted, pure gradient step on ``batch`` (see ``gradient_step``)."""
    return gradient_step(state, batch, key, cfg)


def sample_batch(data: ReplayData, key: jax.Array, batch_size: int) -> Batch:
    """``batch_size`` transitions drawn uniformly (with replacement) from rows ``[0, data.size)``."""
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(data.size, 1))
    return Batch(obs=data.obs[idx], act=data.act[idx], reward=data.reward[idx],
                 next_obs=data.next_obs[idx], terminated=data.terminated[idx])


TRACE_COUNT = {"sample_and_update": 0}  # incremented at trace time (tests check compile-once)


def _sample_and_update(state: SACState, data: ReplayData, key: jax.Array,
                       cfg: SACConfig) -> tuple[SACState, SACMetrics]:
    """The fused step: ``k_sample, k_update = split(key)``; sample a batch; ``gradient_step``."""
    TRACE_COUNT["sample_and_update"] += 1
    k_sample, k_update = jax.random.split(key)
    return gradient_step(state, sample_batch(data, k_sample, cfg.batch_size), k_update, cfg)


def update_many_fn(state: SACState, data: ReplayData, key: jax.Array, cfg: SACConfig,
                   num_steps: int) -> tuple[SACState, SACMetrics]:
    """Un-jitted ``update_many`` (to wrap in your own ``jit``/``vmap``). Step ``i`` uses
    ``jax.random.split(key, num_steps)[i]``; metrics are means over the steps."""
    keys = jax.random.split(key, num_steps)
    state, metrics = jax.lax.scan(lambda s, k: _sample_and_update(s, data, k, cfg), state, keys,
                                  unroll=max(1, min(cfg.scan_unroll, num_steps)))
    return state, jax.tree.map(lambda m: jnp.mean(m, axis=0), metrics)


@functools.partial(jax.jit, static_argnames=("cfg", "num_steps"), donate_argnums=(0,))
def update_many(state: SACState, data: ReplayData, key: jax.Array, cfg: SACConfig,
                num_steps: int = 1) -> tuple[SACState, SACMetrics]:
    """``num_steps`` fused steps in one device call, batches sampled on the device from ``data``.
    The input ``state`` is DONATED (don't reuse it). Metrics are means over the steps."""
    return update_many_fn(state, data, key, cfg, num_steps)
