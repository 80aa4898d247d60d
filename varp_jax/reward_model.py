"""Ensemble reward model r_nu(s, a) trained with the VARP objective (PEBBLE/B-Pref when ``lam = 0``).

Shapes: ``E`` ensemble members, ``B`` pairs, ``T`` steps per segment, ``M`` policy segments,
``d`` obs dim, ``a`` action dim. Labels follow :mod:`varp_jax.labelling.base`: ``y`` is the index
of the preferred segment (0 = a, 1 = b, 0.5 = equal) and the BCE target for ``sigmoid(R_b - R_a)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cache, partial
from typing import Any, Literal, NamedTuple

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from varp_jax.choices import check_choices
from varp_jax.networks import MLP, concat

AgentTerm = Literal["paper", "penalise", "relative"]
AGENT_TERMS: tuple[str, ...] = ("paper", "penalise", "relative")


@dataclass(frozen=True)
class RewardConfig:
    """Reward-model hyper-parameters (defaults: B-Pref ``train_PEBBLE.yaml`` / ``reward_model.py``)."""

    ensemble_size: int = 3
    """Number of independently initialised members (B-Pref: 3)."""
    hidden: tuple[int, ...] = (256, 256, 256)
    """Hidden widths; LeakyReLU between layers, tanh on the scalar output (B-Pref ``gen_net``)."""
    lr: float = 3e-4
    """Adam learning rate (B-Pref ``reward_lr``)."""
    batch_size: int = 128
    """Pairs per reward-training minibatch (B-Pref ``train_batch_size = 128``)."""
    epochs: int = 200
    """Max passes over the preference buffer per feedback session (B-Pref ``reward_update``)."""
    early_stop_acc: float = 0.97
    """Stop the epochs early once the ensemble's training accuracy exceeds this (B-Pref: 0.97)."""
    session_minibatches: int | None = None
    """A fixed reward-training budget per feedback session: :func:`train` runs exactly this many
    minibatch steps (``batch_size`` pairs per member, drawn by cycling a per-member permutation of
    the labelled pairs), however many pairs are labelled, so a session's cost stays constant as
    labels accumulate. ``epochs`` is then unused. ``None``: B-Pref's epochs (at most ``epochs``
    passes over all pairs, early stop at ``early_stop_acc``)."""
    session_stop_window: int | None = None
    """With ``session_minibatches``: stop before the budget is spent once the training accuracy of
    the last this-many minibatches exceeds ``early_stop_acc`` (B-Pref's early stop, checked after
    every minibatch instead of every epoch). ``None``: exactly ``session_minibatches`` steps."""
    lam: float = 0.01
    """Weight of the agent term L_agent. The paper gives no value; 0 reproduces PEBBLE exactly."""
    agent_term: AgentTerm = "paper"
    """Form of the agent term (see :func:`agent_term_value`): ``paper`` is the paper's equation
    (eq:agent_loss), ``lam * mean_pi(-sum_t r)``; ``penalise`` the opposite sign,
    ``lam * mean_pi(sum_t r)``; ``relative`` a hinge on the policy's per-step reward against the
    preferred labelled segments', blind to a constant added to ``r``. Every form is 0 at ``lam = 0``."""
    normalise_by_length: bool = False
    """Use per-step mean instead of summed reward as the segment return (see ``varp_loss``)."""
    agent_segment_length: int = 50
    """Length of the policy segments drawn from recent episodes for L_agent."""
    agent_num_segments: int = 32
    """Policy segments per minibatch (per member) for L_agent."""
    predict_chunk: int = 65536
    """Rows per chunk in ``predict``/``member_predict`` (bounds activation memory)."""
    net: Callable[[], nn.Module] | None = None
    """A custom member network: a zero-argument factory (a ``flax.linen.Module`` class, or a
    function / ``functools.partial`` returning a module) whose module maps ``[..., d + a]`` to
    ``[..., 1]``. ``None``: the B-Pref MLP of :func:`make_net` (``hidden``). Keep rewards bounded
    (e.g. a ``tanh`` output) when ``lam > 0``: the agent term pushes them up. Functions that only
    get parameters (``predict``, ``pref_probs``, ``varp_loss``, ...) take the same factory as
    their ``net`` argument."""
    surf: Any = None
    """SURF's settings (a :class:`varp_jax.surf.SurfConfig`): every reward step adds pseudo-labelled
    unlabelled pairs and crops every segment (:func:`train` then needs ``unlabelled``). ``None``:
    PEBBLE/VARP's training."""

    def __post_init__(self) -> None:
        check_choices(self)  # e.g. agent_term="relatve" fails here, not when training starts


class PrefBatch(NamedTuple):
    """Labelled pairs: obs ``[B,T,d]``, act ``[B,T,a]``, masks ``[B,T]``, label ``[B]``, weight ``[B]``."""

    obs_a: jax.Array
    act_a: jax.Array
    mask_a: jax.Array
    obs_b: jax.Array
    act_b: jax.Array
    mask_b: jax.Array
    label: jax.Array
    weight: jax.Array


class PrefTable(NamedTuple):
    """Labelled pairs as indices into a table of distinct segments, each stored once however many
    pairs hold it (whole episodes: about ten pairs each at MetaWorld's schedule). Segments: obs
    ``[S,T,d]``, act ``[S,T,a]``, mask ``[S,T]``; pairs: ``seg_a``/``seg_b`` ``[P]`` (int32 rows of
    the table), label ``[P]``, weight ``[P]``. :meth:`PreferenceBuffer.device_arrays` gives one."""

    obs: jax.Array
    act: jax.Array
    mask: jax.Array
    seg_a: jax.Array
    seg_b: jax.Array
    label: jax.Array
    weight: jax.Array

    def pairs(self, idx: jax.Array) -> PrefBatch:
        """The pairs ``idx`` (any shape) as a :class:`PrefBatch` (gathered from the table)."""
        sa, sb = self.seg_a[idx], self.seg_b[idx]
        return PrefBatch(self.obs[sa], self.act[sa], self.mask[sa], self.obs[sb], self.act[sb],
                         self.mask[sb], self.label[idx], self.weight[idx])


def as_table(prefs: PrefBatch) -> PrefTable:
    """A :class:`PrefBatch` of ``N`` pairs as a :class:`PrefTable` of ``2N`` segments (a's, then b's)."""
    xp = jnp if isinstance(prefs.label, jax.Array) else np
    n = np.shape(prefs.label)[0]
    cat = lambda x, y: xp.concatenate([xp.asarray(x), xp.asarray(y)])
    return PrefTable(cat(prefs.obs_a, prefs.obs_b), cat(prefs.act_a, prefs.act_b),
                     cat(prefs.mask_a, prefs.mask_b), xp.arange(n, dtype=np.int32),
                     xp.arange(n, 2 * n, dtype=np.int32), prefs.label, prefs.weight)


class Segments(NamedTuple):
    """Policy segments: obs ``[M,T,d]``, act ``[M,T,a]``, mask ``[M,T]`` (1 = real step)."""

    obs: jax.Array
    act: jax.Array
    mask: jax.Array


@flax.struct.dataclass
class RewardState:
    """Stacked member parameters (leading axis ``E``), Adam state and number of gradient steps."""

    params: dict
    opt_state: optax.OptState
    step: jax.Array


def make_net(hidden: tuple[int, ...], dtype: Any = None) -> MLP:
    """The member network: ``[..., d + a] -> [..., 1]`` in ``[-1, 1]``. ``dtype``: the layers' compute
    dtype (``jnp.bfloat16`` for ``--reward-dtype bfloat16``; parameters stay float32)."""
    return MLP(hidden=tuple(hidden), out_dim=1, activation=nn.leaky_relu, output_activation=jnp.tanh,
               dtype=dtype)


@cache
def bf16_net(hidden: tuple[int, ...]) -> Callable[[], MLP]:
    """The ``RewardConfig.net`` factory of ``--reward-dtype bfloat16``: :func:`make_net` with bf16
    layers. Cached, so every config of one width holds the same factory: ``net`` and ``cfg`` are
    static arguments of the jitted functions, and a fresh ``partial`` per config (one per seed of
    ``--seeds``) would compile each of them again."""
    return partial(make_net, tuple(hidden), jnp.bfloat16)


def _net_from_params(params: dict) -> MLP:
    """Rebuild the member MLP from the (possibly stacked) parameter shapes."""
    layers = sorted(params["params"], key=lambda n: int(n.split("_")[-1]))
    return make_net(tuple(params["params"][n]["kernel"].shape[-1] for n in layers[:-1]))


def _module(params: dict, net: Callable[[], nn.Module] | None) -> nn.Module:
    return _net_from_params(params) if net is None else net()


def step_rewards(params: dict, obs: jax.Array, act: jax.Array,
                 net: Callable[[], nn.Module] | None = None) -> jax.Array:
    """One member: ``[..., d]``, ``[..., a]`` -> ``[...]`` rewards (in ``[-1, 1]`` for the default
    net). ``net``: the custom network factory of :attr:`RewardConfig.net` (``None``: the MLP)."""
    return _module(params, net).apply(params, concat(obs, act))[..., 0]


def segment_returns(params: dict, obs: jax.Array, act: jax.Array, mask: jax.Array | None = None,
                    normalise: bool = False, net: Callable[[], nn.Module] | None = None) -> jax.Array:
    """One member: ``[N,T,d]``, ``[N,T,a]``, ``[N,T]`` -> ``[N]`` masked sum (or mean) of rewards."""
    r = step_rewards(params, obs, act) if net is None else step_rewards(params, obs, act, net=net)
    mask = jnp.ones(r.shape, r.dtype) if mask is None else mask.astype(r.dtype)
    ret = jnp.sum(r * mask, axis=-1)
    return ret / jnp.maximum(jnp.sum(mask, axis=-1), 1.0) if normalise else ret


def _masked_mean(x: jax.Array, w: jax.Array) -> jax.Array:
    return jnp.sum(x * w) / jnp.maximum(jnp.sum(w), 1.0)


def agent_term_value(form: str, params: dict, prefs: PrefBatch, policy_segments: Segments,
                     normalise: bool = False, net: Callable[[], nn.Module] | None = None) -> jax.Array:
    """The agent term L_agent before its weight ``lam``, for ONE member, in one of three forms.

    With ``R_pi`` the return of a policy segment (summed rewards, or the per-step mean when
    ``normalise``) and ``T_pi`` the policy segments' mean length:

    * ``paper`` (eq:agent_loss): ``mean_pi(-R_pi)``. Minimising it raises ``r`` on the policy's
      states. The Bradley-Terry term is blind to a constant added to ``r``, so nothing holds the
      rise back: ``r`` climbs on everything the network generalises to, up to the ``tanh`` ceiling
      (``scripts/agent_term_diag.py`` measures it).
    * ``penalise``: ``mean_pi(+R_pi)``, the paper's prose ("preventing r_nu from assigning large
      rewards to unsuccessful behaviours"): a conservative term that lowers ``r`` on the policy's own
      states. It is just as blind to a shift: it pushes everything toward the ``tanh`` floor.
    * ``relative``: ``T_pi * relu(m_D - m_pi)``, where ``m_pi`` is the mean per-step reward on the
      policy's segments and ``m_D`` that on the *preferred* segment of each labelled pair in the
      minibatch (the mean of both for an "equal" label; pairs weighted by ``prefs.weight``). Per-step
      means compare segments of different lengths (VARP's pairs are whole episodes, the policy
      segments 50-step windows). Adding ``c`` to every reward adds ``c`` to both means, so the value
      and its gradient are unchanged: the term cannot lift the whole reward. It asks only that the
      policy's states be valued at least as highly per step as the better half of the labelled data,
      and is 0 once they are (a hinge, so it cannot keep pushing the policy's states above the
      labels). While active, its gradient raises ``r`` on the policy's states and lowers it on the
      preferred labelled segments in equal measure. ``T_pi`` puts it in return units, so that
      ``lam`` weighs it as the ``paper`` form's (1 when ``normalise``).
    """
    if form not in AGENT_TERMS:
        raise ValueError(f"unknown agent term {form!r}; known: {', '.join(AGENT_TERMS)}")
    if form != "relative":
        ret = segment_returns(params, policy_segments.obs, policy_segments.act, policy_segments.mask,
                              normalise, net)
        return jnp.mean(-ret) if form == "paper" else jnp.mean(ret)
    per_step = lambda o, a, m: segment_returns(params, o, a, m, True, net)
    m_pi = jnp.mean(per_step(policy_segments.obs, policy_segments.act, policy_segments.mask))
    y = prefs.label.astype(m_pi.dtype)
    pref = ((1 - y) * per_step(prefs.obs_a, prefs.act_a, prefs.mask_a)
            + y * per_step(prefs.obs_b, prefs.act_b, prefs.mask_b))
    m_d = _masked_mean(pref, prefs.weight.astype(m_pi.dtype))
    t_pi = 1.0 if normalise else jnp.mean(jnp.sum(policy_segments.mask.astype(m_pi.dtype), axis=-1))
    return t_pi * jax.nn.relu(m_d - m_pi)


def loss_terms(params: dict, prefs: PrefBatch, policy_segments: Segments | None, lam: float | jax.Array,
               normalise: bool = False, net: Callable[[], nn.Module] | None = None,
               form: str = "paper") -> tuple[jax.Array, dict]:
    """``varp_loss`` plus its parts ``{"bt", "agent", "logits"}`` (for metrics)."""
    logits = (segment_returns(params, prefs.obs_b, prefs.act_b, prefs.mask_b, normalise, net)
              - segment_returns(params, prefs.obs_a, prefs.act_a, prefs.mask_a, normalise, net))
    ce = optax.losses.sigmoid_binary_cross_entropy(logits=logits, labels=prefs.label)
    bt = _masked_mean(ce, prefs.weight.astype(ce.dtype))
    if policy_segments is None:
        agent = jnp.zeros_like(bt)
    else:
        agent = agent_term_value(form, params, prefs, policy_segments, normalise, net)
    return bt + lam * agent, {"bt": bt, "agent": agent, "logits": logits}


def varp_loss(params: dict, prefs: PrefBatch, policy_segments: Segments | None, lam: float | jax.Array,
              normalise: bool = False, net: Callable[[], nn.Module] | None = None,
              form: str = "paper") -> jax.Array:
    """L_VARP = L_VLM + L_agent for ONE member (paper eq:varp_loss), a differentiable scalar.

    * L_VLM (eq:vlm_loss): Bradley-Terry cross-entropy on the summed segment rewards,
      ``BCE(logits = R_b - R_a, labels = y)`` averaged over pairs (weighted by ``prefs.weight``;
      padding pairs have weight 0). Our ``y`` is the index of the preferred segment, so
      ``y_paper = 1 - y`` (the paper writes ``y = 1`` for "a preferred"); ``y = 0.5`` gives the
      "equal" soft target. ``R = sum_t mask_t r_nu(s_t, a_t)`` supports variable-length segments.
    * L_agent: ``lam * agent_term_value(form, ...)``; ``form="paper"`` is eq:agent_loss,
      ``lam * mean_{policy segments}(-sum_t r_nu(s_t, a_t))``. Because r_nu = tanh(.) is in [-1, 1],
      that term lies in ``[-lam*T, lam*T]``: minimising it can only push r_nu toward +1 on the
      policy's states; it is bounded and cannot diverge. :func:`agent_term_value` gives the other
      forms (``penalise``, ``relative``) and why.
    * ``normalise=True`` divides every return by its number of real steps (per-step mean),
      for both terms. ``lam = 0`` gives exactly the PEBBLE/B-Pref loss.

    Args: ``params`` one member's params; ``prefs`` a :class:`PrefBatch` ``[B, T, ...]``;
    ``policy_segments`` :class:`Segments` ``[M, T', ...]`` or ``None`` (no agent term); ``net`` the
    custom network factory the params belong to (:attr:`RewardConfig.net`; ``None``: the MLP);
    ``form`` the agent term's form (:attr:`RewardConfig.agent_term`).
    """
    return loss_terms(params, prefs, policy_segments, lam, normalise, net, form)[0]


def _optimizer(cfg: RewardConfig) -> optax.GradientTransformation:
    # Adam is element-wise, so one Adam over the stacked params == an independent Adam per member.
    return optax.adam(cfg.lr)


@partial(jax.jit, static_argnames=("obs_dim", "act_dim", "cfg"))
def init(key: jax.Array, obs_dim: int, act_dim: int, cfg: RewardConfig) -> RewardState:
    """Initialise ``cfg.ensemble_size`` members from independent keys; params stacked on axis 0.
    The members are ``cfg.net()`` when a custom network is given, else ``make_net(cfg.hidden)``.
    Jitted, as :func:`varp_jax.sac.init` is (1.5 s op by op at the 3x256 preset on the 2-core CPU,
    0.65 s jitted)."""
    net = make_net(cfg.hidden) if cfg.net is None else cfg.net()
    dummy = jnp.zeros((1, obs_dim + act_dim), jnp.float32)
    params = jax.vmap(net.init, in_axes=(0, None))(jax.random.split(key, cfg.ensemble_size), dummy)
    return RewardState(params=params, opt_state=_optimizer(cfg).init(params), step=jnp.zeros((), jnp.int32))


def _step(state: RewardState, prefs_e: PrefBatch, pol_e: Segments | None, cfg: RewardConfig,
          unl: Any = None) -> tuple[RewardState, dict]:
    """One Adam step of all members; ``prefs_e``/``pol_e`` leaves carry a leading member axis ``E``.
    With ``cfg.surf``: SURF's objective, its unlabelled minibatch cut from ``unl`` (:mod:`varp_jax.surf`)."""
    args = (state.params, prefs_e, pol_e, cfg.lam, cfg.normalise_by_length)
    in_axes = (0, 0, None if pol_e is None else 0, None, None)
    if cfg.surf is None:
        grad_fn = jax.value_and_grad(partial(loss_terms, net=cfg.net, form=cfg.agent_term), has_aux=True)
    else:
        from varp_jax import surf

        fn = partial(surf.member_loss, net=cfg.net, form=cfg.agent_term, scfg=cfg.surf)
        grad_fn = jax.value_and_grad(lambda p, pr, po, lam, nm, u, k: fn(p, pr, po, u, k, lam, nm),
                                     has_aux=True)
        args, in_axes = args + surf.step_inputs(state, unl, cfg), in_axes + (0, 0)
    (loss, aux), grads = jax.vmap(grad_fn, in_axes=in_axes)(*args)
    updates, opt_state = _optimizer(cfg).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    hard = (prefs_e.label != 0.5) & (prefs_e.weight > 0)
    correct = jnp.sum(((aux["logits"] > 0) == (prefs_e.label > 0.5)) & hard, axis=-1)  # [E]
    metrics = {"loss": loss, "bt": aux["bt"], "agent": aux["agent"], "correct": correct,
               "n_hard": jnp.sum(hard, axis=-1),
               "surf": jnp.sum(aux["surf"], axis=0) if "surf" in aux else jnp.zeros(4, jnp.float32)}
    return RewardState(params=params, opt_state=opt_state, step=state.step + 1), metrics


@partial(jax.jit, static_argnames=("cfg",))
def update(state: RewardState, pref_batch: PrefBatch, policy_batch: Segments | None, key: jax.Array,
           cfg: RewardConfig) -> tuple[RewardState, dict]:
    """One gradient step on a shared batch ``[B, ...]``; each member sees its own bootstrap resample
    (indices drawn with replacement from ``key``). Returns per-member metrics ``[E]``."""
    n = pref_batch.label.shape[0]
    idx = jax.random.randint(key, (cfg.ensemble_size, n), 0, n)
    prefs_e = jax.tree.map(lambda x: x[idx], pref_batch)
    pol_e = None if policy_batch is None else jax.tree.map(
        lambda x: jnp.broadcast_to(x, (cfg.ensemble_size, *x.shape)), policy_batch)
    return _step(state, prefs_e, pol_e, cfg)


REPORT_WINDOW = 10
"""Minibatches whose accuracy and loss a fixed-budget session reports (when no stop window is set)."""


def _train_budget(state: RewardState, prefs: PrefTable, n_valid: jax.Array, policy: Segments | None,
                  key: jax.Array, cfg: RewardConfig, unl: Any = None) -> tuple[RewardState, dict]:
    """``cfg.session_minibatches`` steps (fewer with ``cfg.session_stop_window``): step ``j`` gives
    member ``i`` the pairs at positions ``j * bs .. j * bs + bs - 1`` (mod ``n_valid``) of its own
    permutation of the labelled pairs, so every pair is seen once per pass and passes follow each
    other without a gap; when fewer than ``bs`` pairs are labelled each step holds each pair once."""
    n_pad = prefs.label.shape[0]
    e, bs = cfg.ensemble_size, min(cfg.batch_size, n_pad)
    steps, m = int(cfg.session_minibatches), cfg.agent_num_segments
    win = REPORT_WINDOW if cfg.session_stop_window is None else int(cfg.session_stop_window)
    key, kp, kq = jax.random.split(key, 3)
    valid = jnp.arange(n_pad) < n_valid
    perm = jnp.argsort(jnp.where(valid[None], jax.random.uniform(kp, (e, n_pad)), 2.0), axis=-1)
    w = (jnp.arange(bs) < n_valid).astype(prefs.weight.dtype)  # duplicates when n_valid < bs
    pol_idx = None if policy is None else jax.random.randint(kq, (steps, e, m), 0, policy.obs.shape[0])

    def body(carry):
        state, j, ring, su = carry
        pos = (j * bs + jnp.arange(bs)) % n_valid
        prefs_e = prefs.pairs(perm[:, pos])
        prefs_e = prefs_e._replace(weight=prefs_e.weight * w[None])
        pol_e = None if policy is None else jax.tree.map(lambda x: x[pol_idx[j]], policy)
        state, mt = _step(state, prefs_e, pol_e, cfg, unl)
        row = jnp.stack([jnp.sum(mt["correct"]), jnp.sum(mt["n_hard"]), jnp.sum(mt["loss"]) / e])
        return state, j + 1, ring.at[j % win].set(row.astype(jnp.float32)), su + mt["surf"]

    def window_acc(ring):
        return jnp.sum(ring[:, 0]) / jnp.maximum(jnp.sum(ring[:, 1]), 1)

    def cond(carry):
        _, j, ring, _ = carry
        go = j < steps
        if cfg.session_stop_window is not None:  # a full window first, as B-Pref checks whole epochs
            go &= (j < win) | (window_acc(ring) <= cfg.early_stop_acc)
        return go

    ring, su = jnp.zeros((win, 3), jnp.float32), jnp.zeros(4, jnp.float32)
    state, j, ring, su = jax.lax.while_loop(cond, body, (state, jnp.zeros((), jnp.int32), ring, su))
    filled = jnp.minimum(j, win)
    loss = jnp.sum(ring[:, 2]) / jnp.maximum(filled, 1)
    passes = j * jnp.minimum(bs, n_valid) / n_valid.astype(jnp.float32)
    return state, {"minibatches": j, "epochs": passes,
                   "train_acc": window_acc(ring), "loss": loss, **_surf_summary(cfg, su)}


def _surf_summary(cfg: RewardConfig, sums: jax.Array) -> dict:
    if cfg.surf is None:
        return {}
    from varp_jax import surf

    return surf.summary(sums)


@partial(jax.jit, static_argnames=("cfg",))
def _train(state: RewardState, prefs: PrefTable, n_valid: jax.Array, policy: Segments | None,
           key: jax.Array, cfg: RewardConfig, epochs: jax.Array, unl_table: PrefTable | None = None,
           n_unl: jax.Array | None = None) -> tuple[RewardState, dict]:
    unl = None
    if cfg.surf is not None:  # the session's unlabelled pairs; PEBBLE's key stream is left as it was
        from varp_jax import surf

        unl = surf.prepare(unl_table, n_unl, jax.random.fold_in(key, 52), cfg, state.step)
    if cfg.session_minibatches is not None:
        return _train_budget(state, prefs, n_valid, policy, key, cfg, unl)
    n_pad = prefs.label.shape[0]
    e, bs = cfg.ensemble_size, min(cfg.batch_size, n_pad)
    nb_max = -(-n_pad // bs)
    nb = (n_valid + bs - 1) // bs
    valid = jnp.arange(n_pad) < n_valid

    def epoch(carry):
        state, key, ep = carry[:3]
        key, kp, kq = jax.random.split(key, 3)
        # Per-member permutation of the valid pairs (B-Pref shuffles per member); invalid sort last.
        u = jnp.where(valid[None], jax.random.uniform(kp, (e, n_pad)), 2.0)
        perm = jnp.argsort(u, axis=-1)
        perm = jnp.pad(perm, ((0, 0), (0, nb_max * bs - n_pad)))  # pads point at invalid slot 0..
        pos_ok = jnp.arange(nb_max * bs) < n_valid
        idx = perm.reshape(e, nb_max, bs).transpose(1, 0, 2)  # [nb, E, bs]
        ok = pos_ok.reshape(nb_max, bs)
        m = cfg.agent_num_segments
        pol_idx = None if policy is None else jax.random.randint(
            kq, (nb_max, e, m), 0, policy.obs.shape[0])

        def minibatch(state, xs):
            j, i, w, pi = xs
            prefs_e = prefs.pairs(i)
            prefs_e = prefs_e._replace(weight=prefs_e.weight * w[None].astype(prefs_e.weight.dtype))
            pol_e = None if policy is None else jax.tree.map(lambda x: x[pi], policy)

            def do(s):
                s2, mt = _step(s, prefs_e, pol_e, cfg, unl)
                return s2, (mt["correct"], mt["n_hard"], mt["loss"], mt["surf"])

            def skip(s):
                zi = jnp.zeros((e,), jnp.int32)
                return s, (zi, zi, jnp.zeros((e,), jnp.float32), jnp.zeros(4, jnp.float32))

            return jax.lax.cond(j < nb, do, skip, state)

        xs = (jnp.arange(nb_max), idx, ok, pol_idx)
        state, (corr, nh, loss, su) = jax.lax.scan(minibatch, state, xs)
        acc = jnp.sum(corr) / jnp.maximum(jnp.sum(nh), 1)
        return state, key, ep + 1, acc, jnp.sum(loss) / (nb * e), carry[5] + jnp.sum(su, axis=0)

    def cond(carry):
        return (carry[2] < epochs) & (carry[3] <= cfg.early_stop_acc)

    zero = jnp.zeros((), jnp.float32)
    carry = (state, key, jnp.zeros((), jnp.int32), zero, zero, jnp.zeros(4, jnp.float32))
    state, _, ep, acc, loss, su = jax.lax.while_loop(cond, epoch, carry)
    return state, {"epochs": ep, "train_acc": acc, "loss": loss, **_surf_summary(cfg, su)}


def pad_size(n: int) -> int:
    """Rows ``train`` pads ``n`` labelled pairs to: the next power of two (so it compiles log2(N)
    times as the buffer grows). The preference buffer's device copy uses the same size."""
    return max(1 << (int(n) - 1).bit_length(), 1)


def train(state: RewardState, pref_buffer_arrays: PrefBatch | PrefTable, policy_segments: Segments | None,
          key: jax.Array, cfg: RewardConfig, epochs: int | None = None, n_valid: int | None = None,
          unlabelled: tuple[PrefTable, int] | None = None) -> tuple[RewardState, dict]:
    """B-Pref ``train_reward`` epochs in ONE device call: ``while`` over epochs (stops early when the
    training accuracy exceeds ``cfg.early_stop_acc``) of a ``scan`` over minibatches of
    ``cfg.batch_size`` pairs, each member on its own permutation of the buffer; each minibatch also
    draws ``cfg.agent_num_segments`` policy segments per member for L_agent (``None``: no agent term).

    The pairs: a :class:`PrefBatch` (both segments of every pair) or a :class:`PrefTable` (pairs as
    rows of a segment table; the same training). ``n_valid=None``: they are exactly the labelled
    pairs (host or device) and are padded to a power of two (weight 0) so recompiles happen only
    log2(N) times. ``n_valid=n``: already padded (the first ``n`` pairs are real), as
    :meth:`varp_jax.preferences.PreferenceBuffer.device_arrays` gives them; nothing is copied.
    Returns the new state and ``{"epochs", "train_acc", "loss"}`` (last epoch).

    With ``cfg.session_minibatches = N`` it runs a fixed budget instead (``epochs`` unused): exactly
    ``N`` minibatch steps (fewer only with ``cfg.session_stop_window``), each member's minibatches
    cut in turn from its own permutation of the labelled pairs and cycled, so the cost does not
    depend on how many pairs are labelled (one program per padded buffer size, as above). It returns
    ``{"minibatches", "epochs"`` (passes over the pairs, fractional)``, "train_acc", "loss"}``, the
    last two over the last ``session_stop_window`` (or :data:`REPORT_WINDOW`) minibatches.

    With ``cfg.surf`` (SURF, :mod:`varp_jax.surf`): ``unlabelled = (table, n)``, the unlabelled pairs
    as :meth:`PreferenceBuffer.device_arrays` gives them; every step adds their pseudo-labelled
    term and crops every segment, and the result adds ``surf_kept`` and ``surf_pseudo_acc``."""
    if cfg.session_minibatches is not None and cfg.session_minibatches < 1:
        raise ValueError(f"session_minibatches must be >= 1 or None, got {cfg.session_minibatches}")
    if cfg.session_stop_window is not None and cfg.session_stop_window < 1:
        raise ValueError(f"session_stop_window must be >= 1 or None, got {cfg.session_stop_window}")
    n = int(np.shape(pref_buffer_arrays.label)[0]) if n_valid is None else int(n_valid)
    if n == 0:
        if cfg.session_minibatches is not None:
            return state, {"minibatches": 0, "epochs": 0.0, "train_acc": float("nan"),
                           "loss": float("nan")}
        return state, {"epochs": 0, "train_acc": float("nan"), "loss": float("nan")}
    if n_valid is None:
        n_pad = pad_size(n)
        pad = lambda x: np.concatenate([np.asarray(x), np.zeros((n_pad - n, *np.shape(x)[1:]),
                                                                np.asarray(x).dtype)])
        if isinstance(pref_buffer_arrays, PrefTable):
            t = pref_buffer_arrays
            prefs = PrefTable(*(jnp.asarray(x) for x in t[:3]), *(jnp.asarray(pad(x)) for x in t[3:]))
        else:
            prefs = as_table(PrefBatch(*(jnp.asarray(pad(x)) for x in pref_buffer_arrays)))
    else:
        if not 0 < n <= np.shape(pref_buffer_arrays.label)[0]:
            raise ValueError(f"n_valid={n} outside 1..{np.shape(pref_buffer_arrays.label)[0]} rows")
        t = pref_buffer_arrays
        prefs = PrefTable(*(jnp.asarray(x) for x in (t if isinstance(t, PrefTable) else as_table(t))))
    if policy_segments is not None:
        policy_segments = Segments(*(jnp.asarray(x) for x in policy_segments))
    epochs = cfg.epochs if epochs is None else epochs
    if (cfg.surf is None) != (unlabelled is None):
        raise ValueError("SURF's training (cfg.surf) takes the unlabelled pairs (unlabelled=(table, n)); "
                         "PEBBLE's takes none")
    unl_table, n_unl = (None, None) if unlabelled is None else (unlabelled[0], jnp.asarray(unlabelled[1]))
    return _train(state, prefs, jnp.asarray(n), policy_segments, key, cfg, jnp.asarray(epochs),
                  unl_table, n_unl)


@partial(jax.jit, static_argnames=("chunk", "net"))
def member_predict(params: dict, obs: jax.Array, act: jax.Array, chunk: int = 65536,
                   net: Callable[[], nn.Module] | None = None) -> jax.Array:
    """Per-member rewards: stacked params, ``[N,d]``, ``[N,a]`` -> ``[E, N]`` (chunked over N)."""
    n = obs.shape[0]
    f = jax.vmap(partial(step_rewards, net=net), in_axes=(0, None, None))
    if n <= chunk:
        return f(params, obs, act)
    k = -(-n // chunk)
    padn = lambda x: jnp.pad(x, ((0, k * chunk - n), (0, 0))).reshape(k, chunk, x.shape[-1])
    r = jax.lax.map(lambda xa: f(params, xa[0], xa[1]), (padn(obs), padn(act)))  # [k, E, chunk]
    return jnp.moveaxis(r, 1, 0).reshape(r.shape[1], k * chunk)[:, :n]


@partial(jax.jit, static_argnames=("net",))
def predict(params: dict, obs: jax.Array, act: jax.Array, net: Callable[[], nn.Module] | None = None
            ) -> jax.Array:
    """Ensemble-mean reward for relabelling: ``[N,d]``, ``[N,a]`` -> ``[N]`` (``net``: see
    :attr:`RewardConfig.net`)."""
    return jnp.mean(member_predict(params, obs, act, net=net), axis=0)


@partial(jax.jit, static_argnames=("net",))
def pref_probs(params: dict, obs_a: jax.Array, act_a: jax.Array, mask_a: jax.Array, obs_b: jax.Array,
               act_b: jax.Array, mask_b: jax.Array, net: Callable[[], nn.Module] | None = None) -> jax.Array:
    """Per-member ``P(b > a) = sigmoid(R_b - R_a)``: segments ``[N,T,...]`` -> ``[E, N]``."""
    def ret(o, a, m):
        n, t = m.shape
        r = member_predict(params, o.reshape(n * t, -1), a.reshape(n * t, -1), net=net).reshape(-1, n, t)
        return jnp.sum(r * m[None], axis=-1)
    return jax.nn.sigmoid(ret(obs_b, act_b, mask_b) - ret(obs_a, act_a, mask_a))


def accuracy(params: dict, prefs: PrefBatch, net: Callable[[], nn.Module] | None = None) -> dict:
    """Accuracy on hard-labelled pairs (label 0/1): ``{"ensemble": mean-prob, "members": [E]}``."""
    p = np.asarray(pref_probs(params, prefs.obs_a, prefs.act_a, prefs.mask_a, prefs.obs_b, prefs.act_b,
                              prefs.mask_b, net=net))
    y = np.asarray(prefs.label)
    hard = y != 0.5
    members = ((p > 0.5) == (y > 0.5))[:, hard].mean(axis=1)
    ens = float(((p.mean(0) > 0.5) == (y > 0.5))[hard].mean())
    return {"ensemble": ens, "members": members}
