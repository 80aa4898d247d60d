"""Ensemble reward model r_nu(s, a) trained with the VARP objective (PEBBLE/B-Pref when ``lam = 0``).

This module trains it: :func:`init`, :func:`update` (one Adam step of every member) and :func:`train`
(a feedback session's epochs or fixed minibatch budget in one device call). Its config, arrays,
network, objective and predictions are :mod:`varp_jax.reward_objective`, re-exported here, so
``varp_jax.reward_model.RewardConfig``, ``.varp_loss``, ``.predict``, ... are where they always were
(and checkpoints that name them still load).

Shapes: ``E`` ensemble members, ``B`` pairs, ``T`` steps per segment, ``M`` policy segments,
``d`` obs dim, ``a`` action dim. Labels follow :mod:`varp_jax.labelling.base`: ``y`` is the index
of the preferred segment (0 = a, 1 = b, 0.5 = equal) and the BCE target for ``sigmoid(R_b - R_a)``.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from varp_jax.reward_methods import method_of, stats_of
from varp_jax.reward_objective import (
    AGENT_TERMS,
    AgentTerm,
    PrefBatch,
    PrefTable,
    RewardConfig,
    RewardState,
    Segments,
    accuracy,
    agent_term_value,
    as_table,
    bf16_net,
    loss_terms,
    make_net,
    member_predict,
    pad_size,
    predict,
    pref_probs,
    segment_returns,
    step_rewards,
    varp_loss,
)
from varp_jax.reward_objective import _net_from_params as _net_from_params  # for tests of the network

__all__ = ["AGENT_TERMS", "AgentTerm", "PrefBatch", "PrefTable", "REPORT_WINDOW", "RewardConfig",
           "RewardState", "RunSession", "Segments", "accuracy", "agent_term_value", "as_table",
           "batched_by_default", "bf16_net",
           "init", "loss_terms", "make_net", "member_predict", "pad_size", "predict", "pref_probs",
           "segment_returns", "step_rewards", "train", "train_runs", "train_session", "update", "varp_loss",
           "why_not_shared"]


def _optimizer(cfg: RewardConfig) -> optax.GradientTransformation:
    # Adam is element-wise, so one Adam over the stacked params == an independent Adam per member.
    return optax.adam(cfg.lr)


@partial(jax.jit, static_argnames=("obs_dim", "act_dim", "cfg"))
def init(key: jax.Array, obs_dim: int, act_dim: int, cfg: RewardConfig) -> RewardState:
    """Initialise ``cfg.ensemble_size`` members from independent keys; params stacked on axis 0.
    The members are ``cfg.net()`` when a custom network is given, else ``make_net(cfg.hidden)``.
    Jitted, as :func:`varp_jax.sac.init` is (1.5 s op by op at the 3x256 preset on the 2-core CPU,
    0.65 s jitted)."""
    net = make_net(cfg.hidden, init=cfg.init) if cfg.net is None else cfg.net()
    dummy = jnp.zeros((1, obs_dim + act_dim), jnp.float32)
    params = jax.vmap(net.init, in_axes=(0, None))(jax.random.split(key, cfg.ensemble_size), dummy)
    return RewardState(params=params, opt_state=_optimizer(cfg).init(params), step=jnp.zeros((), jnp.int32))


def _step(state: RewardState, prefs_e: PrefBatch, pol_e: Segments | None, cfg: RewardConfig,
          unl: Any = None, mix: Mix | None = None) -> tuple[RewardState, dict]:
    """One Adam step of all members; ``prefs_e``/``pol_e`` leaves carry a leading member axis ``E``.
    The member loss is the config's method's (:func:`varp_jax.reward_methods.method_of`: PEBBLE's, or
    SURF's with its unlabelled minibatch cut from the session's inputs ``unl``); the metrics' ``"stats"``
    are the method's diagnostics summed over the members. ``mix = (lam, form weights)``: traced values
    instead of ``cfg.lam`` and ``cfg.agent_term``
    (:func:`train_runs`)."""
    lam, form = (cfg.lam, cfg.agent_term) if mix is None else mix
    method = method_of(cfg)
    extra, extra_axes = method.step_args(state, unl, cfg)
    args = (state.params, prefs_e, pol_e, lam, cfg.normalise_by_length, *extra)
    in_axes = (0, 0, None if pol_e is None else 0, None, None, *extra_axes)
    (loss, aux), grads = jax.vmap(method.grad_fn(cfg, form), in_axes=in_axes)(*args)
    updates, opt_state = _optimizer(cfg).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    hard = (prefs_e.label != 0.5) & (prefs_e.weight > 0)
    correct = jnp.sum(((aux["logits"] > 0) == (prefs_e.label > 0.5)) & hard, axis=-1)  # [E]
    metrics = {"loss": loss, "bt": aux["bt"], "agent": aux["agent"], "correct": correct,
               "n_hard": jnp.sum(hard, axis=-1), "stats": stats_of(method, aux)}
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


Mix = tuple[jax.Array, jax.Array]
"""``(lam, form weights over AGENT_TERMS)`` of one run, traced (:func:`train_runs`)."""

REPORT_WINDOW = 10
"""Minibatches whose accuracy and loss a fixed-budget session reports (when no stop window is set)."""


def _train_budget(state: RewardState, prefs: PrefTable, n_valid: jax.Array, policy: Segments | None,
                  key: jax.Array, cfg: RewardConfig, unl: Any = None, mix: Mix | None = None
                  ) -> tuple[RewardState, dict]:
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
        state, mt = _step(state, prefs_e, pol_e, cfg, unl, mix)
        row = jnp.stack([jnp.sum(mt["correct"]), jnp.sum(mt["n_hard"]), jnp.sum(mt["loss"]) / e])
        return state, j + 1, ring.at[j % win].set(row.astype(jnp.float32)), su + mt["stats"]

    def window_acc(ring):
        return jnp.sum(ring[:, 0]) / jnp.maximum(jnp.sum(ring[:, 1]), 1)

    def cond(carry):
        _, j, ring, _ = carry
        go = j < steps
        if cfg.session_stop_window is not None:  # a full window first, as B-Pref checks whole epochs
            go &= (j < win) | (window_acc(ring) <= cfg.early_stop_acc)
        return go

    ring, su = jnp.zeros((win, 3), jnp.float32), jnp.zeros(method_of(cfg).n_stats, jnp.float32)
    state, j, ring, su = jax.lax.while_loop(cond, body, (state, jnp.zeros((), jnp.int32), ring, su))
    filled = jnp.minimum(j, win)
    loss = jnp.sum(ring[:, 2]) / jnp.maximum(filled, 1)
    passes = j * jnp.minimum(bs, n_valid) / n_valid.astype(jnp.float32)
    return state, {"minibatches": j, "epochs": passes,
                   "train_acc": window_acc(ring), "loss": loss, **method_of(cfg).summary(su)}


def _train_core(state: RewardState, prefs: PrefTable, n_valid: jax.Array, policy: Segments | None,
                key: jax.Array, cfg: RewardConfig, epochs: jax.Array, unl_table: PrefTable | None = None,
                n_unl: jax.Array | None = None, mix: Mix | None = None) -> tuple[RewardState, dict]:
    method = method_of(cfg)
    unl = method.session(cfg, unl_table, n_unl, key, state.step)  # e.g. SURF's unlabelled pairs
    if cfg.session_minibatches is not None:
        return _train_budget(state, prefs, n_valid, policy, key, cfg, unl, mix)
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

        # A while over the session's ``nb`` minibatches, not a scan over all ``nb_max`` with the padded
        # ones skipped by a cond: under ``vmap`` (a run group, :func:`train_runs`) a cond on a batched
        # predicate computes both branches, so the scan would pay for every padded minibatch; a
        # batched while runs until the run with the most minibatches is done (a group's runs share
        # the schedule, so all have the same ``nb``). Sums are carried instead of stacked.
        def minibatch(c):
            state, j, corr, nh, loss, su = c
            prefs_e = prefs.pairs(idx[j])
            prefs_e = prefs_e._replace(weight=prefs_e.weight * ok[j][None].astype(prefs_e.weight.dtype))
            pol_e = None if pol_idx is None else jax.tree.map(lambda x: x[pol_idx[j]], policy)
            state, mt = _step(state, prefs_e, pol_e, cfg, unl, mix)
            return (state, j + 1, corr + jnp.sum(mt["correct"]), nh + jnp.sum(mt["n_hard"]),
                    loss + jnp.sum(mt["loss"]), su + mt["stats"])

        zi = jnp.zeros((), jnp.int32)
        c0 = (state, zi, zi, zi, jnp.zeros((), jnp.float32), jnp.zeros(method.n_stats, jnp.float32))
        state, _, corr, nh, loss, su = jax.lax.while_loop(lambda c: c[1] < nb, minibatch, c0)
        acc = corr / jnp.maximum(nh, 1)
        return state, key, ep + 1, acc, loss / (nb * e), carry[5] + su

    def cond(carry):
        return (carry[2] < epochs) & (carry[3] <= cfg.early_stop_acc)

    zero = jnp.zeros((), jnp.float32)
    carry = (state, key, jnp.zeros((), jnp.int32), zero, zero, jnp.zeros(method.n_stats, jnp.float32))
    state, _, ep, acc, loss, su = jax.lax.while_loop(cond, epoch, carry)
    return state, {"epochs": ep, "train_acc": acc, "loss": loss, **method.summary(su)}


_train = jax.jit(_train_core, static_argnames=("cfg",))


def _check_budget(cfg: RewardConfig) -> None:
    if cfg.session_minibatches is not None and cfg.session_minibatches < 1:
        raise ValueError(f"session_minibatches must be >= 1 or None, got {cfg.session_minibatches}")
    if cfg.session_stop_window is not None and cfg.session_stop_window < 1:
        raise ValueError(f"session_stop_window must be >= 1 or None, got {cfg.session_stop_window}")


def train(state: RewardState, pref_buffer_arrays: PrefBatch | PrefTable, policy_segments: Segments | None,
          key: jax.Array, cfg: RewardConfig, epochs: int | None = None, n_valid: int | None = None,
          unlabelled: tuple[PrefTable, int] | None = None) -> tuple[RewardState, dict]:
    """B-Pref ``train_reward`` epochs in ONE device call: ``while`` over epochs (stops early when the
    training accuracy exceeds ``cfg.early_stop_acc``) of a ``while`` over the labelled minibatches of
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
    _check_budget(cfg)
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
    method = method_of(cfg)
    if method.takes_unlabelled != (unlabelled is not None):
        raise ValueError(f"{method.name}'s training takes "
                         + ("the unlabelled pairs (unlabelled=(table, n))" if method.takes_unlabelled
                            else "no unlabelled pairs") + " (SURF: cfg.surf; PEBBLE: none)")
    unl_table, n_unl = (None, None) if unlabelled is None else (unlabelled[0], jnp.asarray(unlabelled[1]))
    return _train(state, prefs, jnp.asarray(n), policy_segments, key, cfg, jnp.asarray(epochs),
                  unl_table, n_unl)


@dataclasses.dataclass(frozen=True)
class RunSession:
    """One run's share of a run group's feedback session: what :func:`train` takes for that run."""
    state: RewardState
    prefs: PrefTable
    n_valid: int
    policy: Segments | None
    key: jax.Array
    cfg: RewardConfig
    unlabelled: tuple[PrefTable, int] | None = None


def train_session(s: RunSession, epochs: int | None = None) -> tuple[RewardState, dict]:
    """One run's session (:class:`RunSession`) trained alone: :func:`train` on its padded pairs."""
    return train(s.state, s.prefs, s.policy, s.key, s.cfg, epochs=epochs, n_valid=s.n_valid,
                 unlabelled=s.unlabelled)


def _shapes(tree: Any) -> Any:
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return treedef, [(np.shape(x), str(getattr(x, "dtype", np.asarray(x).dtype))) for x in leaves]


def why_not_shared(sessions: list[RunSession]) -> str | None:
    """Why these runs' sessions cannot train in one call of :func:`train_runs` (None: they can). They
    must differ only in ``lam`` and the agent term's form, and their arrays must have the same shapes
    (the same number of padded labelled pairs, policy segments, unlabelled pairs)."""
    if len(sessions) < 2:
        return "one run"
    base = lambda c: dataclasses.replace(c, lam=0.0, agent_term="paper")
    if len({base(s.cfg) for s in sessions}) > 1:
        return "reward configs differ in more than lam and the agent term"
    if any(s.n_valid < 1 for s in sessions):
        return "a run has no labelled pairs"
    first = sessions[0]
    if any(_shapes((s.state, s.prefs)) != _shapes((first.state, first.prefs)) for s in sessions):
        return "the runs' reward states or labelled pairs differ in shape"
    pols = [s.policy for s in sessions if s.policy is not None]
    if pols and any(_shapes(p) != _shapes(pols[0]) for p in pols):
        return "the runs' policy segments differ in shape"
    if len({s.unlabelled is None for s in sessions}) > 1 or (
            first.unlabelled is not None
            and any(_shapes(s.unlabelled[0]) != _shapes(first.unlabelled[0]) for s in sessions)):
        return "the runs' unlabelled pairs differ"
    devices = {d for s in sessions for x in jax.tree_util.tree_leaves(s.state.params)
               if isinstance(x, jax.Array) for d in x.devices()}
    if len(devices) > 1:
        return "the runs' reward models live on different devices"
    return None


@partial(jax.jit, static_argnames=("cfg", "batched"))
def _train_many(states: RewardState, prefs: PrefTable, n_valid: jax.Array, policy: Segments | None,
                keys: jax.Array, cfg: RewardConfig, epochs: jax.Array, unl_table: PrefTable | None,
                n_unl: jax.Array | None, lam: jax.Array, form_w: jax.Array,
                batched: bool = True) -> tuple[RewardState, dict]:
    def one(st, pr, nv, po, k, ut, nu, lm, w):
        return _train_core(st, pr, nv, po, k, cfg, epochs, ut, nu, (lm, w))

    args = (states, prefs, n_valid, policy, keys, unl_table, n_unl, lam, form_w)
    if batched:
        return jax.vmap(one)(*args)
    return jax.lax.map(lambda a: one(*a), args)


def batched_by_default() -> bool:
    """How :func:`train_runs` trains a group's runs when not told: vmapped (side by side) on an
    accelerator, one after another inside the one call on a CPU. On a CPU the training is
    compute-bound, so vmapping saves no arithmetic, and under ``vmap`` every run is computed until the
    slowest run's early stop; in sequence each run stops at its own epoch."""
    return jax.default_backend() != "cpu"


def train_runs(sessions: list[RunSession], epochs: int | None = None, *,
               batched: bool | None = None) -> list[tuple[RewardState, dict]]:
    """The feedback sessions of a run group's runs (each as :func:`train` with ``n_valid`` would train
    it) in ONE device call: :func:`train`'s program over a leading run axis, each run with its
    own labelled pairs, policy segments, key, ``lam`` and agent-term form (traced: the form as one-hot
    weights over :data:`AGENT_TERMS`, see :func:`agent_term_value`). ``batched``: the runs vmapped
    (side by side), or ``False`` mapped one after another inside the call (``lax.map``); ``None``:
    :func:`batched_by_default` (vmapped on an accelerator, in sequence on a CPU). Each run's early
    stop is its own: under ``vmap`` the epoch loop runs until every run has stopped, and a run that
    stopped keeps its state (but is still computed); in sequence each run's loop ends at its own stop.
    A run without an agent term (``policy=None``) gets another run's policy segments at lam 0,
    which adds exactly nothing to its loss. Runs that cannot share a call (:func:`why_not_shared`)
    train one after another, as :func:`train`. The results agree with run-by-run training to float
    rounding (the vmapped matrix products round differently in the last bits)."""
    if why_not_shared(sessions) is not None:
        return [train_session(s, epochs) for s in sessions]
    cfg = sessions[0].cfg
    _check_budget(cfg)
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *xs)
    given = next((s.policy for s in sessions if s.policy is not None), None)
    policy = None if given is None else stack([given if s.policy is None else s.policy for s in sessions])
    lam = jnp.asarray([s.cfg.lam if s.policy is not None else 0.0 for s in sessions], jnp.float32)
    form_w = jnp.asarray([[float(s.cfg.agent_term == f) for f in AGENT_TERMS] for s in sessions], jnp.float32)
    unl_table = n_unl = None
    if sessions[0].unlabelled is not None:
        unl_table = stack([s.unlabelled[0] for s in sessions])
        n_unl = jnp.asarray([s.unlabelled[1] for s in sessions])
    tables = [s.prefs if isinstance(s.prefs, PrefTable) else as_table(s.prefs) for s in sessions]
    states, info = _train_many(stack([s.state for s in sessions]), stack(tables),
                               jnp.asarray([s.n_valid for s in sessions]), policy,
                               stack([s.key for s in sessions]), cfg,
                               jnp.asarray(cfg.epochs if epochs is None else epochs), unl_table, n_unl,
                               lam, form_w, batched_by_default() if batched is None else bool(batched))
    return [(jax.tree.map(lambda x, i=i: x[i], states), jax.tree.map(lambda x, i=i: x[i], info))
            for i in range(len(sessions))]
