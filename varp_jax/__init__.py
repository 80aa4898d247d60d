"""varp-jax: VARP (trajectory sketches + agent-regularised preferences) in JAX/Flax.

The public API is re-exported here and loaded lazily (``import varp_jax`` stays cheap; the
first use of an environment name picks a headless GL backend). Everything not listed in
``__all__`` is internal and may change.

* Environments: :func:`make_env`, :func:`register`, :class:`Env`, :class:`CameraSpec`,
  :class:`EnvPool`, :data:`PAPER_TASKS`, :func:`from_gymnasium` (any gymnasium MuJoCo env; task
  names ``gym:<env_id>``).
* Sketches: :class:`Camera`, :func:`project`, :func:`draw`, :func:`sketch_episode`, :class:`SketchStyle`.
* SAC: :class:`SACConfig`, :class:`SACState`, :func:`sac_init`, :func:`sac_update`,
  :func:`sac_update_many`, :func:`sac_act`, :class:`ReplayBuffer`.
* Reward model: :class:`RewardConfig`, :func:`reward_init`, :func:`varp_loss`, :func:`reward_train`,
  :func:`reward_predict`, :class:`PreferenceBuffer`, :class:`EpisodeStore`, :class:`FeedbackConfig`.
* Labellers: :class:`Labeller`, :class:`QueryPair`, :func:`make_teacher`, :func:`make_vlm_labeller`,
  :class:`VLMConfig`.
* Training: :class:`RunConfig`, :func:`run_training` (``varp_jax.launch.train``; the submodule
  ``varp_jax.train`` has ``resolve`` and ``Trainer``).
* Trained agents: :func:`load_policy` (a run's checkpoint as a :class:`Policy`, ``obs -> action``).

Extension points (no edits to the package needed; ``docs/library.md`` has examples): your
own task with :func:`register` (an :class:`Env` subclass); your own labeller object and reward
network with ``run_training(cfg, labeller=..., reward_net=...)`` (:attr:`RewardConfig.net`); your own
goal text with ``make_vlm_labeller(..., goal=...)`` or ``goal_file=...``.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS: dict[str, tuple[str, str]] = {
    "make_env": ("varp_jax.envs", "make_env"),
    "register": ("varp_jax.envs", "register"),
    "Env": ("varp_jax.envs", "Env"),
    "CameraSpec": ("varp_jax.envs", "CameraSpec"),
    "EpisodeRecord": ("varp_jax.envs", "EpisodeRecord"),
    "PAPER_TASKS": ("varp_jax.envs", "PAPER_TASKS"),
    "UnknownTaskError": ("varp_jax.envs", "UnknownTaskError"),
    "EnvPool": ("varp_jax.envs.pool", "EnvPool"),
    "from_gymnasium": ("varp_jax.envs", "from_gymnasium"),
    "Camera": ("varp_jax.camera", "Camera"),
    "project": ("varp_jax.sketch", "project"),
    "draw": ("varp_jax.sketch", "draw"),
    "sketch_episode": ("varp_jax.sketch", "sketch_episode"),
    "SketchStyle": ("varp_jax.sketch", "SketchStyle"),
    "SACConfig": ("varp_jax.sac", "SACConfig"),
    "SACState": ("varp_jax.sac", "SACState"),
    "sac_init": ("varp_jax.sac", "init"),
    "sac_act": ("varp_jax.sac", "act"),
    "sac_update": ("varp_jax.sac", "update"),
    "sac_update_many": ("varp_jax.sac", "update_many"),
    "ReplayBuffer": ("varp_jax.replay", "ReplayBuffer"),
    "RewardConfig": ("varp_jax.reward_model", "RewardConfig"),
    "reward_init": ("varp_jax.reward_model", "init"),
    "varp_loss": ("varp_jax.reward_model", "varp_loss"),
    "reward_train": ("varp_jax.reward_model", "train"),
    "reward_predict": ("varp_jax.reward_model", "predict"),
    "PreferenceBuffer": ("varp_jax.preferences", "PreferenceBuffer"),
    "EpisodeStore": ("varp_jax.preferences", "EpisodeStore"),
    "FeedbackConfig": ("varp_jax.preferences", "FeedbackConfig"),
    "Labeller": ("varp_jax.labelling.base", "Labeller"),
    "QueryPair": ("varp_jax.labelling.base", "QueryPair"),
    "make_teacher": ("varp_jax.labelling.scripted", "make_teacher"),
    "make_vlm_labeller": ("varp_jax.labelling.vlm", "make_vlm_labeller"),
    "VLMConfig": ("varp_jax.labelling.vlm_client", "VLMConfig"),
    "RunConfig": ("varp_jax.config", "RunConfig"),
    "run_training": ("varp_jax.launch", "train"),
    "load_policy": ("varp_jax.policy", "load_policy"),
    "Policy": ("varp_jax.policy", "Policy"),
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        module, attr = _EXPORTS[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'varp_jax' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

