"""MetaWorld v3 single tasks behind the :class:`~varp_jax.envs.base.Env` interface.

Facts (metaworld 3.1.1, checked in tests): 500 steps then ``truncated=True`` (never
``terminated``); ``info["success"]`` is 0/1 and does not end the episode; the goal (and object
positions) are re-sampled at every reset from the task's random reset space using the
environment's own seeded RNG, so ``reset(seed)`` is deterministic; the goal is in the
observation (``obs[-3:]``, the MT1 setting ``partially_observable=False``). The track point is the
gripper's tool-centre point ``tcp_center`` (between the fingertips).
"""

from __future__ import annotations

import pickle
import re
from typing import Any

import mujoco
import numpy as np

from varp_jax.envs.base import CameraSpec, Env, attrs_restore, attrs_snapshot, mj_restore, mj_snapshot

# Per-task sketch cameras: free cameras placed so that the arm, the object, the goal and the
# gripper's workspace stay in view (the stock ``corner`` cameras crop the goal of soccer and the
# hole of sweep-into). Chosen by looking at rendered frames; see docs/tasks.md.
_TASK_CAMERAS: dict[str, CameraSpec] = {
    "drawer-open-v3": CameraSpec(kind="free", lookat=(0.0, 0.7, 0.15), distance=1.35, azimuth=135.0,
                                 elevation=-30.0),
    "soccer-v3": CameraSpec(kind="free", lookat=(0.0, 0.72, 0.05), distance=1.35, azimuth=150.0,
                            elevation=-40.0),
    "sweep-into-v3": CameraSpec(kind="free", lookat=(0.05, 0.68, 0.05), distance=1.2, azimuth=140.0,
                                elevation=-45.0),
}
_GENERIC_CAMERA = CameraSpec(kind="free", lookat=(0.0, 0.7, 0.1), distance=1.4, azimuth=140.0,
                             elevation=-35.0)


def metaworld_names() -> list[str]:
    """All MetaWorld v3 single-task names (e.g. ``"soccer-v3"``)."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return sorted(ALL_V3_ENVIRONMENTS)


def _expert_policy(env_name: str):
    """MetaWorld's scripted expert for ``env_name``, or ``None`` if none matches by name."""
    import metaworld.policies as pol

    key = re.sub(r"[^a-z0-9]", "", env_name.lower())
    for attr in dir(pol):
        if attr.startswith("Sawyer") and attr.endswith("Policy"):
            cand = re.sub(r"[^a-z0-9]", "", attr.lower()[len("sawyer"):-len("policy")])
            if cand == key:
                return getattr(pol, attr)()
    return None


class MetaWorldEnv(Env):
    """One MetaWorld v3 task (``env_name`` like ``"soccer-v3"``)."""

    has_success = True

    def __init__(self, env_name: str, width: int = 224, height: int = 224,
                 camera: CameraSpec | None = None, shadows: bool = False):
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS
        from metaworld.types import Task

        cls = ALL_V3_ENVIRONMENTS[env_name]
        self.name = env_name
        self.default_camera = _TASK_CAMERAS.get(env_name, _GENERIC_CAMERA)
        super().__init__(width, height, camera, shadows)
        self._env = cls(render_mode=None)
        env = self._env
        # A task with the goal in the observation (MT1 setting), then un-freeze the random vector
        # so that every reset samples a new goal from the env's own (seeded) RNG.
        rand_vec = np.random.default_rng(0).uniform(env._random_reset_space.low,
                                                    env._random_reset_space.high)
        env.set_task(Task(env_name=env_name, data=pickle.dumps(
            {"env_cls": cls, "rand_vec": rand_vec, "partially_observable": False})))
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        self.max_episode_steps = int(env.max_path_length)
        self.obs_dim = int(env.observation_space.shape[0])
        self.act_dim = int(env.action_space.shape[0])
        self._expert = _expert_policy(env_name)
        self._steps = 0
        self._last_obs: np.ndarray | None = None

    @property
    def mj_model(self) -> mujoco.MjModel:
        return self._env.model

    @property
    def mj_data(self) -> mujoco.MjData:
        return self._env.data

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:
            self._env.seed(int(seed))
        obs, _ = self._env.reset()
        self._steps = 0
        self._last_obs = obs.astype(np.float32)
        return self._last_obs

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
        obs, reward, terminated, truncated, info = self._env.step(action)
        self._steps += 1
        info = {"success": float(info["success"])}
        self._last_obs = obs.astype(np.float32)
        return self._last_obs, float(reward), bool(terminated), bool(truncated), info

    def get_state(self) -> dict[str, Any]:
        """MjData state (with warmstart and the derived positions the last step left), every plain
        attribute of the MetaWorld env (``curr_path_length``, ``_last_rand_vec``, ``_target_pos``,
        ``_prev_obs``, ... and its ``np_random`` state), our step counter and last observation."""
        return {"mjdata": mj_snapshot(self._env.model, self._env.data), "env": attrs_snapshot(self._env),
                "steps": self._steps,
                "obs": None if getattr(self, "_last_obs", None) is None else self._last_obs.copy()}

    def set_state(self, state: dict[str, Any]) -> np.ndarray:
        mj_restore(self._env.model, self._env.data, state["mjdata"])
        attrs_restore(self._env, state["env"])
        self._steps = int(state["steps"])
        obs = state["obs"]
        self._last_obs = (self._env._get_obs().astype(np.float32) if obs is None
                          else np.array(obs, np.float32))
        return self._last_obs.copy()

    def track_point(self) -> np.ndarray:
        return np.asarray(self._env.tcp_center, np.float64).copy()

    def expert_action(self, obs: np.ndarray) -> np.ndarray | None:
        if self._expert is None:
            return None
        return np.clip(self._expert.get_action(np.asarray(obs, np.float64)), -1, 1).astype(np.float32)

    def close(self) -> None:
        super().close()
        self._env.close()
