"""dm_control suite tasks behind the :class:`~varp_jax.envs.base.Env` interface.

Facts (dm_control 1.0.28): episodes are 1000 physics-control steps; the last step is a time
limit (``truncated=True``, never ``terminated``); observations are the task's dict flattened in
key order; the reward of a repeated action is the sum over the repeats (episode length becomes
``1000 // action_repeat``). The track point is the torso body's world position (body 1 if a
domain has no ``torso``). The default camera is a tracking camera that follows the torso from
the side, so its pose is known at every frame (the stock ``side``/``back`` cameras also move).
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from varp_jax.envs.base import CameraSpec, Env, attrs_restore, attrs_snapshot, mj_restore, mj_snapshot

_DOMAIN_CAMERAS: dict[str, CameraSpec] = {
    "walker": CameraSpec(kind="tracking", body="torso", lookat=(0.0, 0.0, -0.3), distance=6.0, azimuth=90.0,
                         elevation=-10.0),
    "cheetah": CameraSpec(kind="tracking", body="torso", lookat=(0.0, 0.0, -0.2), distance=6.0, azimuth=90.0,
                          elevation=-10.0),
}


def dmc_names() -> list[str]:
    """All dm_control suite tasks as ``"domain-task"`` (e.g. ``"walker-walk"``)."""
    from dm_control import suite

    return sorted(f"{d}-{t}" for d, t in suite.ALL_TASKS)


class DMCEnv(Env):
    """One dm_control suite task (``domain``, ``task``)."""

    has_success = False

    def __init__(self, domain: str, task: str, width: int = 224, height: int = 224,
                 camera: CameraSpec | None = None, shadows: bool = False, action_repeat: int = 1):
        from dm_control import suite

        self.name = f"{domain}-{task}"
        self.domain, self.task = domain, task
        self._suite = suite
        self._env = suite.load(domain, task, task_kwargs={"random": 0})
        physics = self._env.physics
        names = [physics.model.id2name(i, "body") for i in range(physics.model.nbody)]
        self._track_body = "torso" if "torso" in names else names[1]
        self.default_camera = _DOMAIN_CAMERAS.get(
            domain, CameraSpec(kind="tracking", body=self._track_body, distance=4.0, azimuth=90.0,
                               elevation=-15.0))
        super().__init__(width, height, camera, shadows)
        self.action_repeat = int(action_repeat)
        spec = self._env.action_spec()
        self._lo, self._hi = spec.minimum.astype(np.float64), spec.maximum.astype(np.float64)
        self.act_dim = int(spec.shape[0])
        self.obs_dim = int(sum(int(np.prod(v.shape)) for v in self._env.observation_spec().values()))
        limit = self._env._step_limit  # 1000 control steps for the suite's default time limit
        self.max_episode_steps = int(np.ceil(limit / self.action_repeat))
        self._last_obs: np.ndarray | None = None

    @property
    def mj_model(self) -> mujoco.MjModel:
        return self._env.physics.model.ptr

    @property
    def mj_data(self) -> mujoco.MjData:
        return self._env.physics.data.ptr

    @staticmethod
    def _flat(obs: dict) -> np.ndarray:
        return np.concatenate([np.asarray(v, np.float32).ravel() for v in obs.values()])

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:
            # dm_control draws initial states from the task's RandomState: reseed it in place.
            self._env.task._random = np.random.RandomState(int(seed))
        ts = self._env.reset()
        self._last_obs = self._flat(ts.observation)
        return self._last_obs

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
        a = self._lo + (a + 1.0) * 0.5 * (self._hi - self._lo)
        reward, ts = 0.0, None
        for _ in range(self.action_repeat):
            ts = self._env.step(a)
            reward += float(ts.reward or 0.0)
            if ts.last():
                break
        terminated = bool(ts.last() and ts.discount == 0.0)
        truncated = bool(ts.last() and not terminated)
        self._last_obs = self._flat(ts.observation)
        return self._last_obs, reward, terminated, truncated, {}

    def get_state(self) -> dict[str, Any]:
        """MuJoCo state and warmstart, dm_control's step counter and reset flag, the task's
        ``RandomState`` and other plain attributes, and the last observation."""
        e = self._env
        return {"physics": mj_snapshot(e.physics.model.ptr, e.physics.data.ptr),
                "env": {"step_count": e._step_count, "reset_next_step": e._reset_next_step},
                "task": attrs_snapshot(e.task),
                "obs": None if getattr(self, "_last_obs", None) is None else self._last_obs.copy()}

    def set_state(self, state: dict[str, Any]) -> np.ndarray:
        e = self._env
        mj_restore(e.physics.model.ptr, e.physics.data.ptr, state["physics"])
        e._step_count = state["env"]["step_count"]
        e._reset_next_step = state["env"]["reset_next_step"]
        attrs_restore(e.task, state["task"])
        obs = state["obs"]
        self._last_obs = (self._flat(e.task.get_observation(e.physics)) if obs is None
                          else np.array(obs, np.float32))
        return self._last_obs.copy()

    def track_point(self) -> np.ndarray:
        return np.asarray(self._env.physics.named.data.xpos[self._track_body], np.float64).copy()
