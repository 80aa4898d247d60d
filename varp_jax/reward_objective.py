"""The reward model's definitions and objective: its config, the labelled-pair and segment arrays,
the member network, segment returns, the VARP loss (PEBBLE/B-Pref's when ``lam = 0``, with the agent
term's forms) and the ensemble's predictions. Training it is :mod:`varp_jax.reward_model`, which
re-exports every public name of this module (import them from there).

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
from varp_jax.networks import MLP, Init, concat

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
    init: Init = "lecun"
    """The members' layer initialiser (:data:`varp_jax.networks.INITS`) when ``net`` is ``None``:
    ``lecun`` (flax's default, ours) or ``torch`` (PyTorch's ``nn.Linear`` default, which B-Pref's
    reward model keeps: weights and biases uniform in +-1/sqrt(fan_in))."""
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


def make_net(hidden: tuple[int, ...], dtype: Any = None, init: str = "lecun") -> MLP:
    """The member network: ``[..., d + a] -> [..., 1]`` in ``[-1, 1]``. ``dtype``: the layers' compute
    dtype (``jnp.bfloat16`` for ``--reward-dtype bfloat16``; parameters stay float32); ``init``: the
    layers' initialiser (``RewardConfig.init``)."""
    return MLP(hidden=tuple(hidden), out_dim=1, activation=nn.leaky_relu, output_activation=jnp.tanh,
               initializer=init, dtype=dtype)


@cache
def bf16_net(hidden: tuple[int, ...], init: str = "lecun") -> Callable[[], MLP]:
    """The ``RewardConfig.net`` factory of ``--reward-dtype bfloat16``: :func:`make_net` with bf16
    layers. Cached, so every config of one width holds the same factory: ``net`` and ``cfg`` are
    static arguments of the jitted functions, and a fresh ``partial`` per config (one per seed of
    ``--seeds``) would compile each of them again."""
    return partial(make_net, tuple(hidden), jnp.bfloat16, init)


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


def agent_term_value(form: str | jax.Array, params: dict, prefs: PrefBatch, policy_segments: Segments,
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

    ``form`` may also be weights ``[len(AGENT_TERMS)]`` over the forms (a traced array): the weighted
    sum of the three values. A run group trains runs of different forms in one vmapped call this way,
    each run's weights one-hot (:func:`varp_jax.reward_model.train_runs`).
    """
    if not isinstance(form, str):  # weights over AGENT_TERMS (a run group: each run's form one-hot)
        w = jnp.asarray(form)
        return sum(w[i] * agent_term_value(f, params, prefs, policy_segments, normalise, net)
                   for i, f in enumerate(AGENT_TERMS))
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
               form: str | jax.Array = "paper") -> tuple[jax.Array, dict]:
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


def pad_size(n: int) -> int:
    """Rows ``train`` pads ``n`` labelled pairs to: the next power of two (so it compiles log2(N)
    times as the buffer grows). The preference buffer's device copy uses the same size."""
    return max(1 << (int(n) - 1).bit_length(), 1)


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
