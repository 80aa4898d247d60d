"""The training loop: the paper's Algorithm 1 on PEBBLE's schedule.

collect (EnvPool) -> at episode ends keep path, frame, camera -> every ``num_interact`` steps:
select pairs, label (scripted teacher or VLM), drop -1, train the reward model with the VARP
objective, relabel the replay buffer -> fused SAC updates. PEBBLE's unsupervised (state-entropy)
pre-training runs between the seed steps and the first feedback session.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.tree_util import Partial

from varp_jax import reward_model as rm
from varp_jax import sac
from varp_jax.config import RunConfig
from varp_jax.entropy import knn_distance
from varp_jax.envs import canonical_name, family
from varp_jax.envs.pool import EnvPool
from varp_jax.labelling.cache import label_cached
from varp_jax.labelling.factory import make_labeller
from varp_jax.metrics import misalignment, preference_accuracy
from varp_jax.preferences import (
    EpisodeStore,
    FeedbackConfig,
    FeedbackSchedule,
    PreferenceBuffer,
    select_queries,
)
from varp_jax.presets import MJX, MJX_TASKS, preset
from varp_jax.replay import ReplayBuffer
from varp_jax.run_io import (
    Checkpointer,
    GracefulStop,
    MetricsLog,
    NonFiniteError,
    RunInterrupted,
)

SCRIPTED = ("scripted", "oracle", "stochastic", "mistake", "skip", "equal", "myopic")


@dataclasses.dataclass(frozen=True)
class Resolved:
    """A :class:`RunConfig` with every preset filled in (written to ``config.json``)."""

    run: RunConfig
    task: str
    family: str
    out: str
    labeller: str
    lam: float
    steps: int
    num_envs: int
    seed_steps: int
    unsup_steps: int
    images: str | None
    labeller_kind: str | None
    eval_every: int
    checkpoint_every: int
    sac: sac.SACConfig
    reward: rm.RewardConfig
    feedback: FeedbackConfig
    reward_epochs: int
    utd: float = 1.0
    backend: str = "cpu"
    host_actor: bool = False

    def to_json(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self), default=str))


def _sac_config(task: str, fam: str) -> sac.SACConfig:
    """SAC preset: MetaWorld's for MetaWorld and custom tasks, walker's for gymnasium tasks; the domain's
    for dm_control, and for a domain without its own preset (e.g. ``hopper-hop``) B-Pref's DMC settings
    with walker's lr."""
    if fam == "custom":
        return sac.SACConfig.metaworld()
    if fam == "gym":  # gymnasium MuJoCo tasks: locomotion-sized, as dm_control's
        return sac.SACConfig.dmc("walker")
    if fam == "metaworld":
        return sac.sac_preset(task)
    try:
        return sac.sac_preset(task.split("-")[0])
    except ValueError:
        return sac.SACConfig.dmc("walker")


def resolve(cfg: RunConfig) -> Resolved:
    """Fill the presets in and check the combination; raises ``ValueError`` with what to change."""
    task = canonical_name(cfg.task)
    fam = family(task)
    p = preset(fam, cfg.method, cfg.small)
    pick = lambda v, k: p[k] if v is None else v
    labeller = cfg.labeller
    vlm_methods = ("varp", "rlvlmf", "vlm-score")
    if cfg.method == "sac":
        labeller = "none"
    elif labeller == "auto":
        labeller = "vlm" if cfg.method in vlm_methods and os.environ.get(cfg.api_key_env) else "scripted"
    if labeller == "vlm" and cfg.method not in vlm_methods:
        raise ValueError(f"--labeller vlm needs a VLM method (varp, rlvlmf, vlm-score), not {cfg.method!r}")
    if cfg.reward_epochs is not None and cfg.reward_epochs < 1:
        raise ValueError(f"--reward-epochs must be >= 1, got {cfg.reward_epochs}")
    if cfg.reward_minibatches is not None and cfg.reward_minibatches < 1:
        raise ValueError(f"--reward-minibatches must be >= 1, got {cfg.reward_minibatches}")
    images = p["images"] if labeller == "vlm" else None
    sac_cfg = _sac_config(task, fam)
    r_cfg = rm.RewardConfig(lam=pick(cfg.lam, "lam"), agent_term=cfg.agent_term,
                            session_minibatches=cfg.reward_minibatches)
    if cfg.small:
        sac_cfg = dataclasses.replace(sac_cfg, hidden=p["sac_hidden"], batch_size=p["sac_batch"])
        r_cfg = dataclasses.replace(r_cfg, hidden=p["reward_hidden"], batch_size=p["reward_batch_size"],
                                    agent_num_segments=8)
    if cfg.reward_dtype == "bfloat16":
        r_cfg = dataclasses.replace(r_cfg, net=rm.bf16_net(tuple(r_cfg.hidden)))
    seg = p["segment"] if cfg.segment == "auto" else cfg.segment
    seed_steps = pick(cfg.seed_steps, "seed_steps")
    unsup = pick(cfg.unsup_steps, "unsup_steps") if p["unsup"] else 0
    fb = FeedbackConfig(num_interact=pick(cfg.num_interact, "num_interact"),
                        first_query_step=seed_steps + unsup,
                        reward_batch=pick(cfg.reward_batch, "reward_batch"),
                        max_feedback=pick(cfg.max_feedback, "max_feedback"),
                        segment_kind=seg or "window",
                        selection="uniform" if cfg.selection == "auto" else cfg.selection)
    backend = dict(utd=1.0, num_envs=p["num_envs"])
    if cfg.backend == "mjx":
        if task not in MJX_TASKS:
            raise ValueError(f"--backend mjx has {', '.join(MJX_TASKS)}; {task!r} runs on the CPU "
                             f"backend (drop --backend mjx)")
        backend = MJX
    utd = backend["utd"] if cfg.utd is None else float(cfg.utd)
    num_envs = backend["num_envs"] if cfg.num_envs is None else cfg.num_envs
    if utd <= 0:
        raise ValueError(f"--utd must be > 0, got {utd}")
    if cfg.num_workers is not None and cfg.num_workers < 1:
        raise ValueError(f"--num-workers must be >= 1, got {cfg.num_workers}")
    if cfg.eval_workers is not None and cfg.eval_workers < 1:
        raise ValueError(f"--eval-workers must be >= 1, got {cfg.eval_workers}")
    host_actor = (jax.default_backend() != "cpu") if cfg.host_actor is None else cfg.host_actor
    if cfg.backend == "mjx":
        host_actor = False  # the MJX loop acts inside its own device call
    if cfg.mjx_eval not in ("host", "device"):
        raise ValueError(f"--mjx-eval must be 'host' or 'device', got {cfg.mjx_eval!r}")
    if cfg.async_eval and cfg.backend == "mjx" and cfg.mjx_eval == "device":
        raise ValueError("--async-eval runs evaluations on the host beside the device loop: use it with "
                         "--mjx-eval host (the default), not device")
    if cfg.async_eval and cfg.backend != "mjx" and not host_actor:
        raise ValueError("--async-eval evaluates the host actor's copy of the policy: add --host-actor")
    tag = "-mjx" if cfg.backend == "mjx" else ""
    out = cfg.out or f"runs/{task.replace(':', '_').replace('/', '_')}-{cfg.method}{tag}-s{cfg.seed}"
    return Resolved(run=cfg, task=task, family=fam, out=out, labeller=labeller, lam=r_cfg.lam,
                    steps=pick(cfg.steps, "steps"), num_envs=num_envs,
                    seed_steps=seed_steps, unsup_steps=unsup, images=images,
                    labeller_kind=p["labeller_kind"], eval_every=pick(cfg.eval_every, "eval_every"),
                    checkpoint_every=pick(cfg.checkpoint_every, "checkpoint_every"), sac=sac_cfg,
                    reward=r_cfg, feedback=fb, reward_epochs=pick(cfg.reward_epochs, "reward_epochs"),
                    utd=utd, backend=cfg.backend, host_actor=host_actor)


def _segment_keys(seg: dict[str, np.ndarray]) -> list[tuple[int, int, int]]:
    """``(episode id, start, length)`` of each segment: the preference buffer stores a segment once."""
    lengths = seg["mask"].sum(axis=1).astype(int)
    return [(int(e), int(s), int(n)) for e, s, n in zip(seg["ep"], seg["start"], lengths, strict=True)]


@jax.jit
def _entropy_reward(full_obs: jax.Array, scale: jax.Array, obs: jax.Array, act: jax.Array) -> jax.Array:
    """PEBBLE's state-entropy reward of ``obs`` against a fixed sample of stored states."""
    return knn_distance(obs, full_obs, k=5) / scale


class Trainer:
    """Holds a run's state; :meth:`run` trains to ``steps`` (resuming from a checkpoint if asked)."""

    device: jax.Device | None = None  # see __init__; subclasses that skip __init__ keep the default

    def __init__(self, r: Resolved, pool: EnvPool | None = None, labeller: Any = None,
                 device: jax.Device | None = None):
        """``pool``: a pool shared with other seeds (see :class:`MultiSeedTrainer`); ``None``
        makes this run's own pool of ``num_envs`` environments.

        ``device``: where this run's SAC and reward states, replay mirror and preference arrays live
        and its device calls run (:meth:`on_device`); ``None``: JAX's default device. ``--seeds``
        on several local devices gives each seed one (:func:`seed_devices`).

        ``labeller``: your own :class:`~varp_jax.labelling.base.Labeller` (any object with ``name``,
        ``needs_images`` and ``label(pairs) -> labels``) instead of the one ``r.labeller`` names;
        it needs a preference-based method. Its ``needs_images`` (``"sketch"``, ``"final"`` or
        ``None``) decides what the pool renders for it. Labellers with ``needs_images=None`` have
        their answers stored in ``labels.jsonl`` (keyed by ``name`` and the pair) and re-used on resume.
        """
        if labeller is not None:
            r = with_labeller(r, labeller)
        self.r = r
        self.device = device
        self.out = Path(r.out)
        self.pref_based = r.run.method != "sac"
        self._own_pool = pool is None
        self.pool = pool if pool is not None else _make_pool([r])
        d, a = self.pool.obs_dim, self.pool.act_dim
        self.obs_dim, self.act_dim = d, a
        with self.on_device():
            self.key = jax.random.PRNGKey(r.run.seed)
            self.key, k1, k2 = jax.random.split(self.key, 3)
            self.sac_state = sac.init(k1, d, a, r.sac)
            self.reward_state = rm.init(k2, d, a, r.reward)
        self.replay = ReplayBuffer(d, a, capacity=min(1_000_000, max(r.steps, 1000)))
        self._init_host_side(labeller)
        # the training envs this run owns in ``pool`` (set by run_learners), the snapshots of their
        # episodes in progress that a checkpoint held, and the pool steps collected since the last SAC call
        self.env_ids: range | None = None
        self._env_snaps: list[dict[str, Any]] | None = None
        self._env_snap_error: str | None = None
        self.pending = 0
        self.resumed = False  # set by maybe_resume: whether a checkpoint was loaded
        if r.host_actor:  # the host actor's own key stream (its sampling noise), on the CPU
            self.act_key = jax.device_put(jax.random.fold_in(jax.random.PRNGKey(r.run.seed), 1), _host())
            self._refresh_host_actor()

    def _init_host_side(self, labeller: Any, store_size: int = 100) -> None:
        """Preference data, schedule, RNG streams, counters, labeller, reward-model functions, logs
        and checkpointer: everything a trainer holds besides environments, replay and agent (shared
        with :class:`varp_jax.mjx.loop.MJXTrainer`)."""
        r = self.r
        self.store = EpisodeStore(max_size=store_size)
        self.prefs = PreferenceBuffer(capacity=max(r.feedback.max_feedback, 1))
        self.schedule = FeedbackSchedule(r.feedback)
        self.rng = np.random.default_rng(r.run.seed)
        # metrics draw their pairs from their own stream, so --log-every never changes the training run
        self.metrics_rng = np.random.default_rng([r.run.seed, 1])
        self.step = 0
        self.episodes = 0
        self.recent: list[dict[str, Any]] = []
        self.labeller = labeller if labeller is not None else (make_labeller(r, self.out) if self.pref_based
                                                               else None)
        # the reward model's functions of params, bound to a custom network when one is configured
        net = r.reward.net
        self._predict = rm.predict if net is None else functools.partial(rm.predict, net=net)
        self._pref_probs = rm.pref_probs if net is None else functools.partial(rm.pref_probs, net=net)
        self.ckpt = Checkpointer(self.out / "checkpoints")
        self.log = MetricsLog(self.out, tensorboard=True)
        self.last_reward_info: dict[str, float] = {}
        self._eval_pool: EnvPool | None = None
        self._eval_obs: np.ndarray | None = None
        self._eval_resets = 0  # resets of the evaluation pool so far (each with new seeds)
        self._eval_snaps: list[dict[str, Any]] | None = None  # a checkpoint's evaluation envs, to restore
        self._eval_exec: ThreadPoolExecutor | None = None  # --async-eval: the evaluation thread
        self._eval_future: tuple[int, Future] | None = None  # (step, result) of the evaluation in flight
        self._eval_owed: int | None = None  # --async-eval: a step evaluated after its checkpoint
        self._stop: GracefulStop | None = None  # the running loop's signal handler (names long work)
        self.timers: dict[str, float] = {}
        self.sac_info: dict[str, float] = {}  # the losses of the last SAC call that was checked
        self._sac_pending: Any = None  # the metrics of a SAC call still on the device (not checked)
        self.act_key: jax.Array | None = None  # host actor only
        self.actor_host: Any = None  # host actor only: the CPU copy of the policy's parameters
        self.actor_host_step = 0

    def on_device(self) -> contextlib.AbstractContextManager:
        """``jax.default_device(self.device)`` (nothing when ``device`` is ``None``): arrays made and
        calls run inside it land on this run's device. Placement only: an array that strays to
        another device is copied back when used, never wrong."""
        return _on(self.device)

    # ------------------------------------------------------------------ state for checkpoints
    def jax_state(self) -> dict[str, Any]:
        return {"sac": self.sac_state, "reward": self.reward_state, "key": self.key}

    def host_state(self) -> dict[str, Any]:
        """Everything on the host a checkpoint holds. The big arrays are VIEWS of the live buffers
        (no transient copy of up to 2 GB at checkpoint time): pickle it before the run goes on."""
        return {**self._host_side_state(), "replay": self.replay.state_dict(copy=False),
                "envs": self._env_snapshot(), "pending": self.pending}

    def _eval_snapshot(self) -> dict[str, Any]:
        """Where the evaluation pool stands between two evaluations (a checkpoint waits for the one in
        flight): a resume continues from there, so its evaluations are those of the uninterrupted run.
        ``envs`` is ``None`` before the first evaluation, when the next one resets the pool anyway, or
        for a task without ``Env.get_state``."""
        envs, pool = None, self._eval_pool
        if pool is not None and not pool.closed and self._eval_obs is not None and not self._env_snap_error:
            try:
                envs = pool.snapshot()
            except NotImplementedError:
                pass  # a task without Env.get_state: the resumed run's next evaluation resets the pool
        return {"resets": self._eval_resets, "envs": envs}

    def _env_snapshot(self) -> list[dict[str, Any]] | None:
        """The episodes in progress in this run's training envs (``None`` for a task without
        ``Env.get_state``: a resume from this checkpoint resets them)."""
        if self.env_ids is None or self._env_snap_error is not None or self.pool.closed:
            return None  # (closed: the run has ended, after its last checkpoint)
        try:
            return self.pool.snapshot(list(self.env_ids))
        except NotImplementedError as e:
            self._env_snap_error = str(e)
            print(f"checkpoints hold no environment states: {e}")
            return None

    def load(self, jax_state: dict[str, Any], host: dict[str, Any]) -> None:
        self.sac_state, self.reward_state, self.key = jax_state["sac"], jax_state["reward"], jax_state["key"]
        self.replay.load_state_dict(host["replay"])
        self._load_host_side(host)
        self._env_snaps = host.get("envs")  # absent in checkpoints written before they were saved
        self.pending = int(host.get("pending", 0))
        if self.r.host_actor:
            if host.get("act_key") is not None:  # absent when the run was written without the host actor
                self.act_key = jax.device_put(np.asarray(host["act_key"]), _host())
            self._refresh_host_actor()

    def _host_side_state(self) -> dict[str, Any]:
        """What :meth:`_init_host_side` set up, as it stands (for checkpoints)."""
        return {"step": self.step, "episodes": self.episodes, "store": self.store.state_dict(),
                "prefs": self.prefs.state_dict(copy=False), "schedule": self.schedule.state_dict(),
                "rng": self.rng.bit_generator.state, "metrics_rng": self.metrics_rng.bit_generator.state,
                "recent": self._recent_on_host()[-100:],
                "act_key": None if self.act_key is None else np.asarray(self.act_key),
                "eval_owed": self._eval_owed, "eval": self._eval_snapshot()}

    def _load_host_side(self, host: dict[str, Any]) -> None:
        self.step, self.episodes = int(host["step"]), int(host["episodes"])
        self.store.load_state_dict(host["store"])
        self.prefs.load_state_dict(host["prefs"])
        self.schedule.load_state_dict(host["schedule"])
        self.rng.bit_generator.state = host["rng"]
        if "metrics_rng" in host:  # absent in checkpoints written before it existed
            self.metrics_rng.bit_generator.state = host["metrics_rng"]
        self.recent = list(host["recent"])
        self._eval_owed = host.get("eval_owed")  # absent in checkpoints written before --async-eval
        ev = host.get("eval") or {}  # where the evaluation pool stood (absent in older checkpoints)
        self._eval_resets, self._eval_snaps = int(ev.get("resets", 0)), ev.get("envs")

    def _recent_on_host(self) -> list[dict[str, Any]]:
        """``recent`` with the learned returns (device scalars until needed, so that an episode's end
        does not wait for the device) as floats."""
        for e in self.recent:
            e["learned_return"] = float(e["learned_return"])
        return self.recent

    def _refresh_host_actor(self) -> None:
        """The host actor's parameters <- the current policy's (waits for the SAC call that made them)."""
        if self.r.host_actor:
            # a copy even where the host IS the default device: SAC calls donate their state
            self.actor_host = jax.device_put(self.sac_state.actor_params, _host(), may_alias=False)
            self.actor_host_step = int(self.sac_state.step)  # the SAC updates the host actor has seen

    def collect_updates(self) -> None:
        """Wait for the SAC call still on the device (if any), check its losses (a non-finite one
        stops the run) and bring the host actor up to date."""
        m, self._sac_pending = self._sac_pending, None
        if m is None:
            return
        info = {k: float(v) for k, v in m._asdict().items()}
        if not all(np.isfinite(v) for v in info.values()):
            raise NonFiniteError(f"SAC loss is not finite at step {self.step} ({self.out}): {info}")
        self.sac_info = info
        self._refresh_host_actor()

    def _timed(self, name: str, t0: float) -> float:
        """Add the seconds since ``t0`` to timer ``name``; returns them."""
        sec = time.perf_counter() - t0
        self.timers[name] = self.timers.get(name, 0.0) + sec
        return sec

    def _split(self) -> jax.Array:
        self.key, k = jax.random.split(self.key)
        return k

    # ------------------------------------------------------------------ phases
    def _phase_reward(self) -> str:
        """Which reward SAC learns from now: ``true`` (SAC), ``entropy`` (PEBBLE's unsupervised
        phase) or ``learned``. The unsupervised phase lasts the seed and unsupervised steps, and after
        them until the first feedback session: that session waits for finished episodes (walker's
        come at step ``1000 * num_envs``), and until it the reward model is untrained."""
        if not self.pref_based:
            return "true"
        if self.schedule.sessions == 0 and (
            self.step < self.r.seed_steps + self.r.unsup_steps
            or self.r.feedback.max_feedback > 0
        ):
            return "entropy"
        return "learned"

    def _relabel_entropy(self) -> None:
        n = self.replay.size
        idx = self.rng.choice(n, size=min(n, 10_000), replace=False)
        full = jnp.asarray(self.replay.get(idx)["next_obs"])
        sample = knn_distance(full[:2048], full, k=5)
        scale = jnp.maximum(jnp.std(sample), 1e-8)
        self.replay.relabel(Partial(_entropy_reward, full, scale))

    def _images(self, extras: dict[str, Any]) -> np.ndarray | None:
        if self.r.images is None or extras.get("frame") is None:
            return None
        if self.r.images == "final":
            return extras["frame"]
        from varp_jax.sketch import sketch_episode

        return sketch_episode(extras["frame"], extras["track"], extras["camera"])

    def feedback_session(self) -> None:
        """Select, label, store, train the reward model, relabel the buffer (Algorithm 1, steps 2-4)."""
        r = self.r
        n = self.schedule.num_queries()
        rule = self.schedule.rule()
        prob_fn = None if rule == "uniform" else Partial(self._pref_probs, self.reward_state.params)
        pairs = select_queries(self.store, n, r.feedback, self.rng, prob_fn=prob_fn, rule=rule)
        queries = pairs.query_pairs(r.task, self.store)
        for q in queries:
            q.image_a, q.image_b = self._images(q.meta["extras_a"]), self._images(q.meta["extras_b"])
        labels = label_cached(self.labeller, queries, pairs, self.out)
        ret_a, ret_b = pairs.a["true_rewards"].sum(1), pairs.b["true_rewards"].sum(1)
        stored = self.prefs.add(pairs.a["obs"], pairs.a["act"], pairs.b["obs"], pairs.b["act"], labels,
                                mask_a=pairs.a["mask"], mask_b=pairs.b["mask"], labeller=self.labeller.name,
                                true_return_a=ret_a, true_return_b=ret_b, key_a=_segment_keys(pairs.a),
                                key_b=_segment_keys(pairs.b))
        self.schedule.record(self.step, n, stored)
        policy = None
        if r.lam > 0:
            policy = self.store.policy_segments(256, r.reward.agent_segment_length, 10, self.rng)
        if len(self.prefs) > 0:
            pairs_dev, n_pairs = self.prefs.device_arrays()
            self.reward_state, info = rm.train(self.reward_state, pairs_dev, policy, self._split(),
                                               r.reward, epochs=r.reward_epochs, n_valid=n_pairs)
            if not np.isfinite(float(info["loss"])):
                raise NonFiniteError(f"reward-model loss is {info['loss']} at step {self.step}")
            self.last_reward_info = {k: float(v) for k, v in info.items()}
        self.replay.relabel(Partial(self._predict, self.reward_state.params))
        if self.schedule.sessions == 1:  # PEBBLE: forget the critic learnt on the intrinsic reward
            self._reset_critic()
        self.last_reward_info.update(session_queries=float(n), session_labelled=float(stored),
                                     label_accuracy=preference_accuracy(labels, ret_a, ret_b))

    def _reset_critic(self) -> None:
        fresh = sac.init(self._split(), self.obs_dim, self.act_dim, self.r.sac)
        self.sac_state = self.sac_state.replace(critic_params=fresh.critic_params,
                                                target_critic_params=fresh.target_critic_params,
                                                critic_opt=fresh.critic_opt)

    def reward_metrics(self) -> dict[str, float]:
        """Reward-model accuracy on 64 freshly drawn pairs of stored episodes (held-out pairs, not
        held-out episodes) and misalignment on pairs of the 10 most recent episodes."""
        if not self.pref_based or len(self.store) < 4:
            return {}
        pred = Partial(self._predict, self.reward_state.params)
        out = {}
        length = self.r.feedback.segment_length if self.r.feedback.segment_kind == "window" else None
        for name, lo in (("reward_acc_heldout", 0), ("misalignment", max(0, len(self.store) - 10))):
            rng = self.metrics_rng
            ia, ib = rng.integers(lo, len(self.store), 64), rng.integers(lo, len(self.store), 64)
            sa, sb = self.store._segments(ia, length, rng), self.store._segments(ib, length, rng)
            mis = misalignment(pred, (sa["obs"], sa["act"], sa["mask"]), (sb["obs"], sb["act"], sb["mask"]),
                               (sa["true_rewards"].sum(1), sb["true_rewards"].sum(1)))
            out[name] = 1.0 - mis if name == "reward_acc_heldout" else mis
        return out

    def evaluate(self) -> dict[str, float]:
        """``eval_episodes`` episodes with the deterministic policy in a separate pool."""
        self.finish_eval()  # an evaluation in flight (--async-eval) uses the pool: it goes first
        self.collect_updates()  # no evaluation of a policy whose losses were not checked
        self._ensure_eval_pool()
        return self._eval_episodes(self._eval_policy())

    def start_eval(self) -> None:
        """``--async-eval``: start :meth:`evaluate` of the current policy in the evaluation thread; its
        row is written by :meth:`finish_eval` (at a later step, or when a checkpoint or the end needs it)."""
        self.finish_eval()
        self.collect_updates()  # the host actor is now the policy of this step
        self._ensure_eval_pool()
        if self._eval_exec is None:
            self._eval_exec = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"eval-{self.r.run.seed}")
        self._eval_future = (self.step, self._eval_exec.submit(self._eval_episodes, self._eval_policy()))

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
            return lambda obs: np.asarray(_act_deterministic(params, obs, spec))
        return lambda obs: np.asarray(sac.act(self.sac_state, jnp.asarray(obs), self._split(),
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

    # ------------------------------------------------------------------ main loop
    def run(self) -> dict[str, Any]:
        """Train to ``steps``; the environment pools, logs and labeller are closed however it ends
        (also on :class:`NonFiniteError` or Ctrl-C, so no worker processes are left behind)."""
        try:
            return self._run()
        except KeyboardInterrupt as e:
            if not isinstance(e, RunInterrupted):  # stopped at once: no waiting for an evaluation
                self.abandon_eval()
            raise
        finally:
            self.close()

    def _run(self) -> dict[str, Any]:
        return run_learners([self], self.pool)[0]

    def abandon_eval(self) -> None:
        """A run stopped at once (a second Ctrl-C): drop the evaluation in flight (--async-eval) and
        kill its pool's workers, so that closing does not wait for its episodes (the evaluation
        thread then ends on the broken pipe; its error is not reported)."""
        if self._eval_future is None:
            return
        self._eval_future = None
        if self._eval_pool is not None:
            self._eval_pool.kill()

    def close(self) -> None:
        """Close the pools, the TensorBoard writer and the labeller (idempotent)."""
        if self._eval_future is not None:  # a finished evaluation is kept; one that failed is not
            step = self._eval_future[0]
            try:
                self.finish_eval()
            except Exception as e:  # closing, maybe after another error: report it and go on
                print(f"the evaluation at step {step:,} failed: {e!r}")
        if self._eval_exec is not None:
            self._eval_exec.shutdown(wait=True)
            self._eval_exec = None
        if self._own_pool:
            self.pool.close()
        if self._eval_pool is not None:
            self._eval_pool.close()
        self.log.close()
        if self.labeller is not None and hasattr(self.labeller, "close"):
            self.labeller.close()

    def _restore_like(self, host: dict[str, Any]) -> dict[str, Any]:
        """The structure of :meth:`jax_state` that the checkpoint with ``host`` state restores into."""
        return self.jax_state()

    def maybe_resume(self) -> None:
        if not self.r.run.resume:
            return
        resumed = self.resumed = self.ckpt.latest() is not None
        if resumed:
            self.load(*self.ckpt.restore(self._restore_like))
            print(f"resumed from step {self.step:,} ({self.out / 'checkpoints'})")
        else:
            print(f"no checkpoint under {self.out / 'checkpoints'}; starting from step 0")
        # rows logged after the checkpoint (or all rows, without one) are re-logged by this run
        self.log.truncate_after(self.step)
        if resumed:
            self.log.write("events", {"step": self.step, "event": "resumed"})
        owed, self._eval_owed = self._eval_owed, None
        if owed is not None and owed not in {row["step"] for row in self.log.read("eval")}:
            self.log.write("eval", {"step": owed, **self.evaluate()})  # it was in flight when the run died

    def after_step(self, sac_info: dict[str, float], t0: float, s0: int, bar,
                   prev: int | None = None) -> None:
        """Feedback, logging, evaluation and checkpointing due at the current step; ``prev``: the step
        before the last advance (default: one pool step, ``num_envs``, earlier)."""
        r = self.r
        n = self.step - prev if prev is not None else r.num_envs
        if self.pref_based and self.schedule.due(self.step) and len(self.store) >= 2:
            tc = time.perf_counter()
            with self._doing(f"the feedback session at step {self.step:,}"):
                self.feedback_session()
            self._timed("feedback", tc)
        last = self.step >= r.steps
        if self.step // r.run.log_every != (self.step - n) // r.run.log_every or last:
            row = self._row(sac_info, (self.step - s0) / max(time.time() - t0, 1e-9))
            self.log.write("metrics", row)
            if bar is not None:
                bar.set_postfix_str(_postfix(row))
        self.finish_eval(wait=False)  # --async-eval: the row of an evaluation that has finished
        eval_due = self.step // r.eval_every != (self.step - n) // r.eval_every or last
        ckpt_due = self.step // r.checkpoint_every != (self.step - n) // r.checkpoint_every or last
        if eval_due and r.run.async_eval and not last:
            if ckpt_due:  # first, so that the evaluation overlaps the steps after it
                self._eval_owed = self.step  # held by the checkpoint: a resume from it evaluates again
                self.checkpoint_now()
                self._eval_owed = None
            tc = time.perf_counter()
            self.start_eval()
            self._timed("eval", tc)
            return
        if eval_due:
            tc = time.perf_counter()
            with self._doing(f"the evaluation at step {self.step:,}"):
                self.log.write("eval", {"step": self.step, **self.evaluate()})
            self._timed("eval", tc)
        if ckpt_due:
            self.checkpoint_now()

    def _doing(self, what: str) -> contextlib.AbstractContextManager:
        """Names long work for a first SIGINT/SIGTERM's message (:meth:`GracefulStop.doing`)."""
        return self._stop.doing(what) if self._stop is not None else contextlib.nullcontext()

    def resume_hint(self) -> str:
        """Where ``--resume`` would continue this run now (for a stop without a checkpoint)."""
        latest = self.ckpt.latest()
        if latest is None:
            return "nothing: no checkpoint has been written yet (the run starts over)"
        return f"the checkpoint at step {int(latest.name.removeprefix('step_')):,}"

    def checkpoint_now(self) -> Path:
        """Write a checkpoint at the current step unless the latest one is already there."""
        tc = time.perf_counter()
        self.finish_eval()  # the eval rows of earlier steps are written before it
        self._timed("eval", tc)
        self.collect_updates()  # a checkpoint holds no unchecked SAC state (the NaN guard)
        latest = self.ckpt.latest()
        if latest is not None and latest.name == f"step_{self.step:09d}":
            return latest
        tc = time.perf_counter()
        path = self.ckpt.save(self.step, self.jax_state(), self.host_state())
        self._timed("checkpoint", tc)
        return path

    def _end_episode(self, rec) -> None:
        extras = {"track": rec.track}
        if rec.frame is not None:
            extras.update(frame=rec.frame, camera=rec.camera)
        self.store.add(rec.extras["obs"][:-1], rec.extras["actions"], rec.rewards,
                       bool(rec.success), extras)
        obs, act = jnp.asarray(rec.extras["obs"][:-1]), jnp.asarray(rec.extras["actions"])
        learned = self._predict(self.reward_state.params, obs, act).sum()  # a float when logged
        self.recent.append({"return": rec.true_return, "success": rec.success, "learned_return": learned})
        self.recent = self.recent[-20:]
        self.episodes += 1

    def _row(self, sac_info: dict[str, float], sps: float) -> dict[str, Any]:
        rec = self._recent_on_host()[-10:]
        row: dict[str, Any] = {"step": self.step, "episodes": self.episodes, "steps_per_s": sps}
        if rec:
            row["episode_return"] = float(np.mean([e["return"] for e in rec]))
            row["learned_return"] = float(np.mean([e["learned_return"] for e in rec]))
            if rec[0]["success"] is not None:
                row["success"] = float(np.mean([bool(e["success"]) for e in rec]))
        if self.pref_based:
            row.update(labels_used=len(self.prefs), queries=self.schedule.total_feedback,
                       **self.last_reward_info, **self.reward_metrics())
            stats = getattr(self.labeller, "stats", None)
            if callable(stats):
                st = stats()
                row.update(vlm_cost_usd=float(st.get("cost_usd", 0.0)), vlm_requests=st.get("requests", 0))
        row.update({f"sac_{k}": v for k, v in sac_info.items()})
        row.update({f"time_{k}": v for k, v in self.timers.items()})
        return row


def env_seeds(r: Resolved) -> list[int]:
    """Training env ``i`` of run seed ``s`` is reset with ``s * 10_000 + i`` (evaluation envs with
    ``s * 10_000 + 5_000 + i``), so runs of different seeds never share environment seeds."""
    return [r.run.seed * 10_000 + i for i in range(r.num_envs)]


def pool_workers(r: Resolved, total_envs: int) -> int:
    """``--num-workers``, else one worker per environment up to the machine's cores."""
    if r.run.num_workers is not None:
        return min(r.run.num_workers, total_envs)
    return max(1, min(total_envs, os.cpu_count() or 1))


def eval_workers(r: Resolved) -> int:
    """``--eval-workers``, else one worker per evaluation episode, up to the CPU cores less one (the
    one that runs the policy between pool steps) but never fewer than 4 (the fixed count before 12-18).
    An evaluation is ``max_episode_steps`` pool steps, each a policy call then every env's step, so on
    many cores one env per worker is fastest. The floor of 4: on few cores, with --async-eval, more
    workers take a larger share of the CPU from the training pool (the 2-core timings are in the
    README's pipeline section)."""
    n = r.run.eval_episodes
    if r.run.eval_workers is not None:
        return min(r.run.eval_workers, n)
    return max(1, min(n, max(4, (os.cpu_count() or 1) - 1)))


def _make_pool(rs: list[Resolved]) -> EnvPool:
    r, n = rs[0], rs[0].num_envs * len(rs)
    return EnvPool(r.task, n, seed=[x for q in rs for x in env_seeds(q)], num_workers=pool_workers(r, n),
                   render_final=r.images is not None, width=r.run.image_size, height=r.run.image_size)


def _stack(trees: list[Any]) -> Any:
    return jax.tree.map(lambda *x: jnp.stack(x), *trees)


def _unstack(tree: Any, n: int) -> list[Any]:
    return [jax.tree.map(lambda x, i=i: x[i], tree) for i in range(n)]


@jax.jit
def _act_and_split(state: sac.SACState, obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``sac.act`` with the learner's key split inside the same device call: exactly what
    ``key, k = split(key); act(state, obs, k)`` gives, in one dispatch instead of four (the split and
    its two index ops: ~76 of ~410 us per policy call at 16 envs on the 2-core CPU)."""
    key, k = jax.random.split(key)
    return sac.act(state, obs, k), key


@functools.partial(jax.jit, static_argnames=("cfg", "num_steps"), donate_argnums=(0,))
def _update_seeds(states: list[sac.SACState], datas: list[sac.ReplayData], keys: jax.Array,
                  cfg: sac.SACConfig, num_steps: int) -> tuple[list[sac.SACState], sac.SACMetrics]:
    """``sac.update_many`` for S seeds in one device call, each seed sampling from its OWN buffer:
    per step the S batches are gathered (``[S, batch]`` rows) and one vmapped ``_update`` runs on
    them. Unlike stacking the replay data and vmapping ``update_many`` (a copy of every seed's
    whole buffer at each call: 1.7 GB for 5 MetaWorld seeds at 1M transitions), nothing but the
    batches moves. The states are stacked and unstacked inside the call. Same keys and results as S calls
    of ``sac.update_many``; metrics are ``[S]``. One device: the seeds' arrays must be on one
    device (``--seeds`` over several devices makes one call per device, :func:`seed_devices`)."""
    n = len(states)
    stacked = _stack(states)
    step_keys = jnp.swapaxes(jax.vmap(lambda k: jax.random.split(k, num_steps))(keys), 0, 1)  # [K, S]

    def body(st: sac.SACState, ks: jax.Array) -> tuple[sac.SACState, sac.SACMetrics]:
        k_sample, k_update = jnp.swapaxes(jax.vmap(jax.random.split)(ks), 0, 1)
        batch = _stack([sac.sample_batch(datas[i], k_sample[i], cfg.batch_size) for i in range(n)])
        return jax.vmap(lambda s_, b, k: sac._update(s_, b, k, cfg))(st, batch, k_update)

    stacked, metrics = jax.lax.scan(body, stacked, step_keys)
    return _unstack(stacked, n), jax.tree.map(lambda m: jnp.mean(m, axis=0), metrics)


@functools.partial(jax.jit, static_argnames=("spec",))
def _act_and_split_seeds(actor_params: list[dict], obs: jax.Array, keys: list[jax.Array],
                         spec: tuple) -> tuple[jax.Array, list[jax.Array]]:
    """:func:`_act_and_split` for S seeds in one dispatch: actions ``[S, N, A]`` and the S new keys.
    Takes only the actors' parameters (not S whole SAC states: fewer arguments to dispatch, nothing
    stacked on the host side)."""
    actor = sac.Actor(*spec)
    acts, new_keys = [], []
    for p, o, key in zip(actor_params, obs, keys, strict=True):
        key, k = jax.random.split(key)
        acts.append(sac._sample_action(actor, p, o, k)[0])
        new_keys.append(key)
    return jnp.stack(acts), new_keys


@functools.partial(jax.jit, static_argnames=("spec",))
def _act_deterministic(actor_params: dict, obs: jax.Array, spec: tuple) -> jax.Array:
    """``sac.act(..., deterministic=True)`` from the actor's parameters (the host actor's evaluation)."""
    return jnp.tanh(sac.Actor(*spec).apply(actor_params, obs)[0])


@functools.cache
def _host() -> jax.Device:
    """The host CPU device (the host actor's)."""
    return jax.devices("cpu")[0]


def seed_devices(num_seeds: int) -> list[jax.Device] | None:
    """The device of each of ``num_seeds`` seeds: seed ``i`` on local device ``i % D`` (D local
    devices); ``None`` with one device or one seed (everything on the default device)."""
    devices = jax.local_devices()
    if len(devices) < 2 or num_seeds < 2:
        return None
    return [devices[i % len(devices)] for i in range(num_seeds)]


def _by_device(devices: list[jax.Device | None]) -> list[list[int]]:
    """Indices grouped by device, in order of first appearance."""
    groups: dict[Any, list[int]] = {}
    for i, dev in enumerate(devices):
        groups.setdefault(dev, []).append(i)
    return list(groups.values())


def _on(device: jax.Device | None) -> contextlib.AbstractContextManager:
    return contextlib.nullcontext() if device is None else jax.default_device(device)


def update_on_devices(states: list[sac.SACState], datas: list[sac.ReplayData], keys: list[jax.Array],
                      devices: list[jax.Device | None], cfg: sac.SACConfig, num_steps: int
                      ) -> tuple[list[sac.SACState], list[sac.SACMetrics]]:
    """``num_steps`` fused SAC updates of S seeds, seed ``i`` (its state and its own replay data) on
    ``devices[i]`` (``None``: the default device). One call per device: ``sac.update_many`` for a
    seed alone there, else :func:`_update_seeds` (vmapped, each seed sampling from its own buffer);
    every call is dispatched before any result is read, so several devices run at the same time.
    The seeds are independent, so no call communicates with another device. Donates the states."""
    out: list[Any] = [None] * len(states)
    metrics: list[Any] = [None] * len(states)
    for g in _by_device(devices):
        with _on(devices[g[0]]):
            if len(g) == 1:
                (i,) = g
                out[i], metrics[i] = sac.update_many(states[i], datas[i], keys[i], cfg, num_steps)
                continue
            new, m = _update_seeds([states[i] for i in g], [datas[i] for i in g],
                                   jnp.stack([keys[i] for i in g]), cfg, num_steps)
            for i, st, mi in zip(g, new, _unstack(m, len(g)), strict=True):
                out[i], metrics[i] = st, mi
    return out, metrics


def _act_all(learners: list[Trainer], obs: np.ndarray) -> np.ndarray:
    """Actions ``[S, N, A]`` for observations ``[S, N, d]``: random during the seed steps, else
    the policy (one vmapped call for several seeds)."""
    r = learners[0].r
    if learners[0].step < r.seed_steps:
        return np.stack([L.rng.uniform(-1, 1, (r.num_envs, L.act_dim)).astype(np.float32) for L in learners])
    if r.host_actor:  # on the CPU: committed params and key put the call there; obs go as numpy
        act, keys = _act_and_split_seeds([L.actor_host for L in learners], obs, [L.act_key for L in learners],
                                         learners[0].sac_state.actor_spec)
        for L, k in zip(learners, keys, strict=True):
            L.act_key = k
        return np.asarray(act)
    if len(learners) == 1:
        L = learners[0]
        act, L.key = _act_and_split(L.sac_state, jnp.asarray(obs[0]), L.key)
        return np.asarray(act)[None]
    spec = learners[0].sac_state.actor_spec
    out = np.empty((len(learners), *obs.shape[1:-1], learners[0].act_dim), np.float32)
    groups = _by_device([L.device for L in learners])
    acts = []
    for g in groups:  # one call per device, all dispatched before any is read
        with learners[g[0]].on_device():
            act, keys = _act_and_split_seeds([learners[i].sac_state.actor_params for i in g],
                                             jnp.asarray(obs[g]), [learners[i].key for i in g], spec)
        for i, k in zip(g, keys, strict=True):
            learners[i].key = k
        acts.append(act)
    for g, act in zip(groups, acts, strict=True):
        out[g] = np.asarray(act)
    return out


def _update_all(learners: list[Trainer], k_steps: int) -> None:
    """One fused SAC call of ``k_steps`` updates per device for the seeds there (vmapped when
    several, :func:`update_on_devices`). Waits for it and checks its losses
    (:meth:`Trainer.collect_updates`), or with ``async_updates`` leaves it running and checks the
    call before instead."""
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
    states, metrics = update_on_devices([L.sac_state for L in learners], datas, keys,
                                        [L.device for L in learners], learners[0].r.sac, k_steps)
    for L, st, mi in zip(learners, states, metrics, strict=True):
        L.sac_state = st
        L._sac_pending = mi
        if wait:
            L.collect_updates()


def run_learners(learners: list[Trainer], pool: EnvPool) -> list[dict[str, Any]]:
    """Algorithm 1 for one or several seeds sharing ``pool`` (seed ``s`` owns envs
    ``[s * N, (s + 1) * N)``); every seed's SAC state is updated in one vmapped device call."""
    r = learners[0].r
    S, n = len(learners), r.num_envs
    for L in learners:
        with L.on_device():
            L.maybe_resume()
    if len({L.step for L in learners}) != 1:
        raise RuntimeError(f"seeds resumed at different steps {[L.step for L in learners]}; resume them "
                           f"one by one")
    for s, L in enumerate(learners):
        L.env_ids = range(s * n, (s + 1) * n)
    obs = _start_episodes(learners, pool).reshape(S, n, -1)
    k_steps = max(1, int(r.run.update_every * n * r.utd))
    t0, s0 = time.time(), learners[0].step
    bar = _progress(r.steps, s0, r.run.progress)
    try:
        with GracefulStop(learners[0].resume_hint) as stop:  # SIGINT/SIGTERM: checkpoint at the
            for L in learners:  # next safe step, then stop
                L._stop = stop
            _loop(learners, pool, obs, k_steps, t0, s0, bar, stop)
        for L in learners:
            L.collect_updates()
    finally:
        bar.close()
    wall = time.time() - t0
    return [{"steps": L.step, "wall_s": wall, **L._row(L.sac_info, 0.0)} for L in learners]


def _start_episodes(learners: list[Trainer], pool: EnvPool) -> np.ndarray:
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


def _stop_if_asked(learners: list[Trainer], stop: GracefulStop) -> None:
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


def _loop(learners: list[Trainer], pool: EnvPool, obs: np.ndarray, k_steps: int, t0: float, s0: int, bar,
          stop: GracefulStop) -> None:
    """The environment loop of :func:`run_learners`."""
    r = learners[0].r
    S, n = len(learners), r.num_envs
    lead = learners[0]
    pending = lead.pending  # restored by a resume: updates fall on the same steps as without it
    while lead.step < r.steps:
        tc = time.perf_counter()
        act = _act_all(learners, obs)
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
        obs = res.obs.reshape(S, n, -1)
        pending += n
        for L in learners:
            L.step += n
        if lead.step >= r.seed_steps and pending >= r.run.update_every * n:
            tc = time.perf_counter()
            _update_all(learners, k_steps)
            lead._timed("sac", tc)
            pending = 0
        bar.update(n)
        for L in learners:
            L.pending = pending  # a checkpoint holds it
            if L is not lead:
                L.timers = lead.timers
            with L.on_device():
                L.after_step(L.sac_info, t0, s0, bar if L is lead else None)
        if pending == 0 or lead.step < r.seed_steps:  # safe point: no SAC updates owed to past steps
            _stop_if_asked(learners, stop)


class MultiSeedTrainer:
    """Several seeds of one configuration in one process: one pool with every seed's environments,
    the SAC states updated in one ``jax.vmap``-ed call per device (each seed on its own device when
    there are several, :func:`seed_devices`); one run directory per seed."""

    def __init__(self, rs: list[Resolved]):
        self.rs = rs
        self.pool = _make_pool(rs)
        devices = seed_devices(len(rs)) or [None] * len(rs)
        self.learners = [Trainer(r, pool=self.pool, device=dev) for r, dev in zip(rs, devices, strict=True)]

    def run(self) -> list[dict[str, Any]]:
        try:
            return run_learners(self.learners, self.pool)
        except KeyboardInterrupt as e:
            if not isinstance(e, RunInterrupted):  # stopped at once (see Trainer.run)
                for L in self.learners:
                    L.abandon_eval()
            raise
        finally:
            for L in self.learners:
                L.close()
            self.pool.close()


def _progress(total: int, start: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=start, disable=not enabled, unit="step", unit_scale=True,
                dynamic_ncols=True, mininterval=2.0)


def _postfix(row: dict[str, Any]) -> str:
    parts = [f"ret {row['episode_return']:.1f}" if "episode_return" in row else "",
             f"succ {row['success']:.2f}" if "success" in row else "",
             f"labels {row['labels_used']}" if "labels_used" in row else "",
             f"${row['vlm_cost_usd']:.2f}" if "vlm_cost_usd" in row else ""]
    return " ".join(p for p in parts if p)


def with_labeller(r: Resolved, labeller: Any) -> Resolved:
    """``r`` set up for a user's ``labeller`` object: its ``name`` and ``needs_images`` replace the
    resolved labeller name and image mode. Raises ``ValueError`` when it cannot be used."""
    from varp_jax.labelling.base import Labeller

    if not isinstance(labeller, Labeller):
        raise ValueError(f"a labeller needs `name`, `needs_images` and `label(pairs)`; got {labeller!r}")
    if r.run.method == "sac":
        raise ValueError("method 'sac' learns from the true reward and asks no labeller; pick a "
                         "preference-based method (varp, rlvlmf, vlm-score, pebble)")
    if labeller.needs_images not in (None, "sketch", "final"):
        raise ValueError(f"labeller.needs_images must be None, 'sketch' or 'final', got "
                         f"{labeller.needs_images!r}")
    return dataclasses.replace(r, labeller=str(labeller.name), images=labeller.needs_images)
