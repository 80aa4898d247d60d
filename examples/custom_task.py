"""Define your own MuJoCo task at run time, register it, and train VARP or PEBBLE on it.

    python examples/custom_task.py --method pebble --steps 20000
    python examples/custom_task.py --tiny            # 1000 steps, tiny networks (CI)

The task: a point mass on a plane that should reach a green disc (reward: minus the distance;
success: within 0.1). The :class:`varp_jax.Env` subclass gives the MJCF model, reset/step, the
track point (a site on the mass) and the camera of its sketches. It is defined at the top level
of this script, so the environment pool's worker processes (started with ``spawn``) can unpickle
it: the pool sends them the registered class. Without an API key the labeller is the scripted
oracle; with a VLM, build the labeller with your own goal text and pass it to ``train``::

    lab = varp_jax.make_vlm_labeller("preference", "sketch", "point-mass", goal="Move the red ball ...")
    varp_jax.run_training(cfg, labeller=lab)
"""

from __future__ import annotations

# importing varp_jax.envs first picks a headless GL backend (mujoco fixes it when first imported)
import varp_jax.envs  # isort: skip # noqa: F401

import argparse
import json
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

import varp_jax

XML = """
<mujoco model="point-mass">
  <option timestep="0.02"/>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="1 1 0.05" rgba="0.8 0.8 0.8 1"/>
    <site name="goal" pos="0.5 0.5 0.01" size="0.08" rgba="0 0.8 0 1"/>
    <body name="mass" pos="0 0 0.05">
      <joint name="x" type="slide" axis="1 0 0" damping="0.5"/>
      <joint name="y" type="slide" axis="0 1 0" damping="0.5"/>
      <geom type="sphere" size="0.05" mass="0.1" rgba="1 0 0 1" contype="0" conaffinity="0"/>
      <site name="track" size="0.01"/>
    </body>
    <camera name="top" pos="0 -1.5 2" xyaxes="1 0 0 0 0.8 0.6"/>
  </worldbody>
  <actuator>
    <motor joint="x" ctrlrange="-1 1" ctrllimited="true"/>
    <motor joint="y" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>
</mujoco>
"""


class PointMass(varp_jax.Env):
    """Reach the green disc in 50 steps. Observation: position and velocity ``[4]``; action ``[2]``."""

    name = "point-mass"
    obs_dim, act_dim, max_episode_steps = 4, 2, 50
    has_success = True
    default_camera = varp_jax.CameraSpec(kind="fixed", name="top")  # the model's camera

    def __init__(self, width: int = 224, height: int = 224, camera: varp_jax.CameraSpec | None = None,
                 shadows: bool = False):
        self._model = mujoco.MjModel.from_xml_string(XML)
        self._data = mujoco.MjData(self._model)
        self._track = mujoco.mj_name2id(self._model, mujoco.mjtObj.mjOBJ_SITE, "track")
        self._goal = self._model.site("goal").pos[:2].copy()
        self._rng, self._t = np.random.default_rng(), 0
        super().__init__(width, height, camera, shadows)

    @property
    def mj_model(self) -> mujoco.MjModel:
        return self._model

    @property
    def mj_data(self) -> mujoco.MjData:
        return self._data

    def _obs(self) -> np.ndarray:
        return np.concatenate([self._data.qpos, self._data.qvel]).astype(np.float32)

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:  # the same seed gives the same episode
            self._rng = np.random.default_rng(seed)
        mujoco.mj_resetData(self._model, self._data)
        self._data.qpos[:] = self._rng.uniform(-0.5, 0.5, 2)
        mujoco.mj_forward(self._model, self._data)
        self._t = 0
        return self._obs()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self._data.ctrl[:] = np.clip(action, -1.0, 1.0)
        for _ in range(2):
            mujoco.mj_step(self._model, self._data)
        self._t += 1
        dist = float(np.linalg.norm(self._data.qpos - self._goal))
        return self._obs(), -dist, False, self._t >= self.max_episode_steps, {"success": float(dist < 0.1)}

    def track_point(self) -> np.ndarray:
        return self._data.site_xpos[self._track].copy()


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--method", choices=("varp", "pebble"), default="varp")
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--out", default="runs/point-mass")
    p.add_argument("--tiny", action="store_true", help="1000 steps, tiny networks, one eval episode (CI)")
    a = p.parse_args(argv)
    varp_jax.register("point-mass", PointMass, overwrite=True)
    env = varp_jax.make_env("point-mass", width=128, height=128)  # check it before training on it
    env.reset(seed=0)
    uv, visible = varp_jax.project(env.track_point()[None], env.camera())
    print(f"track point at pixel {np.asarray(uv[0]).round(1)} (visible: {bool(visible[0])})")
    env.close()
    cfg = varp_jax.RunConfig(task="point-mass", method=a.method, labeller="scripted", out=a.out,
                             steps=1000 if a.tiny else a.steps, small=a.tiny, progress=not a.tiny,
                             eval_episodes=1 if a.tiny else 10, log_every=500 if a.tiny else 5000,
                             num_interact=400 if a.tiny else None)
    summary = varp_jax.run_training(cfg)
    Path(a.out, "summary.json").write_text(json.dumps(summary, default=float, indent=1))
    print(f"{a.method} on point-mass: {summary['steps']} steps, {summary.get('labels_used', 0)} labels, "
          f"recent return {summary.get('episode_return', float('nan')):.2f} -> {a.out}")
    return summary


if __name__ == "__main__":
    main()
