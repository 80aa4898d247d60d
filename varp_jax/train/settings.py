"""A run's settings, resolved once: :func:`resolve` fills the presets of a :class:`RunConfig` in and
checks the combination; everything below reads the :class:`Resolved` it returns (and
:func:`with_labeller` swaps a user's labeller in). The few numbers other parts derive from it (the
environments' seeds, the worker counts) are here too, beside the settings they read."""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

import jax

from varp_jax import reward_model as rm
from varp_jax import sac
from varp_jax.config import RunConfig
from varp_jax.envs import canonical_name, family
from varp_jax.preferences import FeedbackConfig
from varp_jax.presets import MJX, MJX_TASKS, preset

LOG_EVERY = 5000  # steps between metrics rows unless --log-every or the --small preset says otherwise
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
    reset_updates: int = 0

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
    p = preset(fam, cfg.method, cfg.small, cfg.scale)
    pick = lambda v, k: p[k] if v is None else v
    labeller = cfg.labeller
    vlm_methods = ("varp", "rlvlmf", "vlm-score")
    if cfg.method == "sac":
        labeller = "none"
    elif labeller == "auto":  # never a paid labeller unasked: --labeller vlm is the opt-in
        labeller = "scripted"
    if labeller == "vlm" and cfg.method not in vlm_methods:
        raise ValueError(f"--labeller vlm needs a VLM method (varp, rlvlmf, vlm-score), not {cfg.method!r}")
    if cfg.reward_epochs is not None and cfg.reward_epochs < 1:
        raise ValueError(f"--reward-epochs must be >= 1, got {cfg.reward_epochs}")
    if cfg.reset_updates is not None and cfg.reset_updates < 0:
        raise ValueError(f"--reset-updates must be >= 0, got {cfg.reset_updates}")
    if cfg.reward_minibatches is not None and cfg.reward_minibatches < 1:
        raise ValueError(f"--reward-minibatches must be >= 1, got {cfg.reward_minibatches}")
    images = p["images"] if labeller == "vlm" else None
    sac_cfg = _sac_config(task, fam)
    r_cfg = rm.RewardConfig(lam=pick(cfg.lam, "lam"), agent_term=cfg.agent_term,
                            session_minibatches=cfg.reward_minibatches)
    if cfg.scale == "cpu":
        sac_cfg = dataclasses.replace(sac_cfg, hidden=p["sac_hidden"], batch_size=p["sac_batch"])
        r_cfg = dataclasses.replace(r_cfg, hidden=p["reward_hidden"], batch_size=p["reward_batch_size"])
    if cfg.small:
        sac_cfg = dataclasses.replace(sac_cfg, hidden=p["sac_hidden"], batch_size=p["sac_batch"])
        r_cfg = dataclasses.replace(r_cfg, hidden=p["reward_hidden"], batch_size=p["reward_batch_size"],
                                    agent_num_segments=8)
    if cfg.sac_dtype != "float32":
        sac_cfg = dataclasses.replace(sac_cfg, compute_dtype=cfg.sac_dtype)
    sac_cfg = dataclasses.replace(sac_cfg, init=cfg.sac_init)
    r_cfg = dataclasses.replace(r_cfg, init=cfg.reward_init)
    if cfg.reward_dtype == "bfloat16":
        r_cfg = dataclasses.replace(r_cfg, net=rm.bf16_net(tuple(r_cfg.hidden), r_cfg.init))
    seg = p["segment"] if cfg.segment == "auto" else cfg.segment
    seed_steps = pick(cfg.seed_steps, "seed_steps")
    unsup = pick(cfg.unsup_steps, "unsup_steps") if p["unsup"] else 0
    fb = FeedbackConfig(num_interact=pick(cfg.num_interact, "num_interact"),
                        first_query_step=seed_steps + unsup,
                        reward_batch=pick(cfg.reward_batch, "reward_batch"),
                        max_feedback=pick(cfg.max_feedback, "max_feedback"),
                        segment_kind=seg or "window",
                        selection="uniform" if cfg.selection == "auto" else cfg.selection)
    r_cfg = _with_surf(cfg, p, r_cfg, fb)
    backend = dict(utd=p.get("utd", 1.0), num_envs=p["num_envs"])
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
    if cfg.async_feedback and cfg.backend == "mjx":
        raise ValueError("--async-feedback overlaps the host's environment steps with the reward training: "
                         "it applies to the CPU backend (the MJX loop steps its environments on the device)")
    if cfg.log_every is None:  # written into the run's config (r.run.log_every is what the loop reads)
        cfg = dataclasses.replace(cfg, log_every=p.get("log_every", LOG_EVERY))
    if cfg.vlm_max_retries < 0:
        raise ValueError(f"--vlm-max-retries must be >= 0, got {cfg.vlm_max_retries}")
    if cfg.vlm_max_failures < 0:
        raise ValueError(f"--vlm-max-failures must be >= 0 (0: never stop), got {cfg.vlm_max_failures}")
    if cfg.log_every < 1:
        raise ValueError(f"--log-every must be >= 1, got {cfg.log_every}")
    steps = pick(cfg.steps, "steps")
    check_horizon_settings(cfg, r_cfg.lam, steps, num_envs)
    tag = "-mjx" if cfg.backend == "mjx" else ""
    out = cfg.out or f"runs/{task.replace(':', '_').replace('/', '_')}-{cfg.method}{tag}-s{cfg.seed}"
    return Resolved(run=cfg, task=task, family=fam, out=out, labeller=labeller, lam=r_cfg.lam,
                    steps=steps, num_envs=num_envs,
                    seed_steps=seed_steps, unsup_steps=unsup, images=images,
                    labeller_kind=p["labeller_kind"], eval_every=pick(cfg.eval_every, "eval_every"),
                    checkpoint_every=pick(cfg.checkpoint_every, "checkpoint_every"), sac=sac_cfg,
                    reward=r_cfg, feedback=fb, reward_epochs=pick(cfg.reward_epochs, "reward_epochs"),
                    utd=utd, backend=cfg.backend, host_actor=host_actor,
                    reset_updates=pick(cfg.reset_updates, "reset_updates") if p["unsup"] else 0)


#: control steps of an MJX episode (walker-walk and cheetah-run: dm_control's 1,000, no action repeat)
MJX_EPISODE_STEPS = 1000


def check_horizon_settings(cfg: RunConfig, lam: float, steps: int, num_envs: int) -> None:
    """Refuse, before anything is written, settings no run can train: ``--steps`` below 1, a negative
    ``lam``, and on MJX more steps in one device call (``num_envs`` x the update interval) than the run
    has."""
    if steps < 1:
        raise ValueError(f"--steps must be >= 1, got {steps}")
    if not lam >= 0:
        raise ValueError(f"--lam must be >= 0 (0: no agent term), got {lam:g}")
    if cfg.backend == "mjx":
        import math

        k = math.gcd(max(1, cfg.update_every), MJX_EPISODE_STEPS)
        if num_envs * k > steps:
            raise ValueError(f"--backend mjx steps {num_envs} environments x {k} control steps = "
                             f"{num_envs * k:,} steps a device call, more than --steps {steps:,}: raise "
                             f"--steps to at least {num_envs * k:,} or lower --num-envs")


SURF_FIELDS = ("threshold_u", "mu", "lambda_u", "inv_label_ratio", "crop_range", "dataaug_window")


def _with_surf(cfg: RunConfig, p: dict[str, Any], r_cfg: rm.RewardConfig, fb: FeedbackConfig
               ) -> rm.RewardConfig:
    """``--method surf``: SURF's settings (flags over the preset) in the reward config, and no early
    stop (SURF's training runs all its minibatches). Other methods refuse SURF's flags."""
    from varp_jax.surf import SurfConfig

    given = [f for f in SURF_FIELDS if getattr(cfg, f) is not None]
    if cfg.method != "surf":
        if given:
            flags = ", ".join("--" + f.replace("_", "-") for f in given)
            raise ValueError(f"{flags} set SURF's reward training: add --method surf")
        return r_cfg
    vals = {f: p[f] if getattr(cfg, f) is None else getattr(cfg, f) for f in SURF_FIELDS}
    seg = None if fb.segment_kind == "episode" else fb.segment_length
    return dataclasses.replace(r_cfg, early_stop_acc=1.0, surf=SurfConfig(**vals, segment_length=seg))


def with_labeller(r: Resolved, labeller: Any) -> Resolved:
    """``r`` set up for a user's ``labeller`` object: its ``name`` and ``needs_images`` replace the
    resolved labeller name and image mode. Raises ``ValueError`` when it cannot be used."""
    from varp_jax.labelling.base import Labeller

    if not isinstance(labeller, Labeller):
        raise ValueError(f"a labeller needs `name`, `needs_images` and `label(pairs)`; got {labeller!r}")
    if r.run.method == "sac":
        raise ValueError("method 'sac' learns from the true reward and asks no labeller; pick a "
                         "preference-based method (varp, rlvlmf, vlm-score, pebble, surf)")
    if labeller.needs_images not in (None, "sketch", "final"):
        raise ValueError(f"labeller.needs_images must be None, 'sketch' or 'final', got "
                         f"{labeller.needs_images!r}")
    return dataclasses.replace(r, labeller=str(labeller.name), images=labeller.needs_images)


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
