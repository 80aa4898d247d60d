"""Environments: the task registry, MetaWorld v3, dm_control and gymnasium MuJoCo tasks, the worker pool.

Importing this package chooses a headless ``MUJOCO_GL`` backend when none is set (MuJoCo,
MetaWorld and dm_control fix their GL backend when first imported, so it must happen first).
"""

from varp_jax.envs._gl import ensure_gl

ensure_gl()

from varp_jax.envs.base import CameraSpec, Env, EpisodeRecord  # noqa: E402
from varp_jax.envs.gym_env import from_gymnasium  # noqa: E402
from varp_jax.envs.registry import (  # noqa: E402
    PAPER_TASKS,
    UnknownTaskError,
    canonical_name,
    family,
    make_env,
    register,
)

__all__ = ["CameraSpec", "Env", "EpisodeRecord", "PAPER_TASKS", "UnknownTaskError", "canonical_name",
           "family", "from_gymnasium", "make_env", "register", "ensure_gl"]
