"""Any gymnasium environment built on MuJoCo behind the :class:`~varp_jax.envs.base.Env` interface.

``from_gymnasium("Hopper-v5")`` (or the task name ``"gym:Hopper-v5"``) wraps ``gymnasium.make(env_id)``:

* Observations: the env's, flattened to float32 (``gymnasium.spaces.flatten`` for dict/tuple spaces).
* Actions: the pipeline's ``[-1, 1]^act_dim`` mapped linearly onto the env's ``Box`` bounds (as the
  dm_control adapter does; Pusher's ``[-2, 2]`` for example); dimensions without finite bounds are
  passed through.
* Rewards, ``terminated`` and ``truncated``: the env's own (``terminated`` when Hopper falls,
  ``truncated`` at gymnasium's time limit, ``spec.max_episode_steps``; an env without one is cut at
  1000 steps, or ``max_episode_steps=`` given to ``gymnasium.make``).
* Success: ``info["success"]`` or ``info["is_success"]`` when the env gives one (checked with one
  step at construction), else ``has_success`` is False (gymnasium's own MuJoCo tasks have none).
* Track point: the world position of body ``track`` (its frame's origin, ``data.xpos``). Default:
  gymnasium's arm tasks' end effector (the gripper ``r_wrist_roll_link`` for Pusher, ``fingertip`` for
  Reacher), else ``torso`` when the model has one, else the first body under the worldbody.
* Camera: ``camera=`` (any :class:`CameraSpec`: a model camera by name, a free or a tracking camera),
  else one made from the model: a tracking camera following the track body from the side when the
  body's kinematic tree can move in the world (a free or slide joint at its root: Hopper, Walker2d,
  Ant, HalfCheetah, ...), else a fixed free camera over all non-plane geoms (Pusher, Reacher). Either
  way the camera is read from the env's own ``MjModel``/``MjData``, so sketches project exactly.

States for checkpoints (:meth:`GymEnv.get_state`) hold the MuJoCo state, the plain attributes of the
unwrapped env (its ``np_random`` included) and of every wrapper (``TimeLimit``'s step count, ...).
"""

from __future__ import annotations

import difflib
import functools
from typing import Any

import mujoco
import numpy as np

from varp_jax.envs.base import (
    CameraSpec,
    Env,
    UnknownTaskError,
    attrs_restore,
    attrs_snapshot,
    mj_restore,
    mj_snapshot,
)

PREFIX = "gym:"
DEFAULT_MAX_STEPS = 1000
# End effectors of gymnasium's fixed-base arm tasks (their first body is a shoulder that barely moves):
# Pusher's gripper (its origin lies on its palm; tips_arm's is the same point) and Reacher's fingertip.
_DEFAULT_TRACK = {"Pusher": "r_wrist_roll_link", "Reacher": "fingertip"}
_SUCCESS_KEYS = ("success", "is_success")
# Attributes of gymnasium wrappers that describe the env rather than the episode.
_WRAPPER_SKIP = ("_saved_kwargs", "_metadata", "_cached_spec", "_action_space", "_observation_space")


def gym_mujoco_ids() -> list[str]:
    """gymnasium's own MuJoCo environment ids (``Ant-v5``, ``Hopper-v5``, ...)."""
    import gymnasium

    return sorted(k for k, s in gymnasium.envs.registry.items()
                  if isinstance(s.entry_point, str) and s.entry_point.startswith("gymnasium.envs.mujoco"))


def _accepted() -> str:
    latest = [k for k in gym_mujoco_ids() if k.endswith("-v5")]
    return (f"gym:<id> takes the id of a gymnasium environment built on MuJoCo (its unwrapped env has a "
            f"MuJoCo model and data), e.g. gymnasium's own: {', '.join(latest)}; your own env registered "
            f"with gymnasium.register, or 'gym:your_module:YourEnv-v0' (gymnasium imports your_module)")


def _import_module_of(env_id: str) -> None:
    """``"module:Env-v0"`` -> import ``module`` (which registers the id), as ``gymnasium.make`` does."""
    if ":" in env_id:
        import importlib

        module = env_id.split(":", 1)[0]
        try:
            importlib.import_module(module)
        except ImportError as e:
            raise UnknownTaskError(f"gym:{env_id}: cannot import module {module!r} ({e}). "
                                   f"{_accepted()}") from e


@functools.cache
def check_gym_id(env_id: str) -> str:
    """Raise :class:`~varp_jax.envs.base.UnknownTaskError` unless ``env_id`` is a registered
    gymnasium environment built on MuJoCo; returns ``env_id``. gymnasium's own environments are
    judged by their entry point, others are made once (per process) and looked at."""
    import gymnasium

    if not env_id:
        raise UnknownTaskError(f"empty gymnasium id in {PREFIX!r}. {_accepted()}")
    _import_module_of(env_id)
    bare = env_id.split(":", 1)[-1]
    reg = gymnasium.envs.registry
    if bare not in reg:
        close = difflib.get_close_matches(bare, list(reg), n=3)
        hint = f" (did you mean {', '.join('gym:' + c for c in close)}?)" if close else ""
        raise UnknownTaskError(f"unknown gymnasium environment id {bare!r}{hint}. {_accepted()}")
    entry = reg[bare].entry_point
    if isinstance(entry, str) and entry.startswith("gymnasium.envs."):
        if not entry.startswith("gymnasium.envs.mujoco"):
            raise UnknownTaskError(f"gym:{env_id} is not a MuJoCo environment (entry point {entry}). "
                                   f"{_accepted()}")
        return env_id
    try:
        env = gymnasium.make(env_id)
    except Exception as e:  # noqa: BLE001 - whatever the env's constructor raises, said with the id
        raise UnknownTaskError(f"gym:{env_id} cannot be made: {type(e).__name__}: {str(e).rstrip('.')}. "
                               f"{_accepted()}") from e
    try:
        _mujoco_of(env, env_id)
    finally:
        env.close()
    return env_id


def _mujoco_of(env: Any, env_id: str) -> tuple[mujoco.MjModel, mujoco.MjData]:
    u = env.unwrapped
    model, data = getattr(u, "model", None), getattr(u, "data", None)
    if not isinstance(model, mujoco.MjModel) or not isinstance(data, mujoco.MjData):
        raise UnknownTaskError(f"gym:{env_id} is not a MuJoCo environment: its unwrapped env "
                               f"{type(u).__name__} has no MuJoCo model/data. {_accepted()}")
    return model, data


def body_names(model: mujoco.MjModel) -> list[str]:
    """Names of the model's bodies, the worldbody (id 0) left out; unnamed ones as ``#<id>``."""
    return [model.body(i).name or f"#{i}" for i in range(1, model.nbody)]


def default_track_body(env_id: str, model: mujoco.MjModel) -> str:
    """The body whose path is sketched by default (see the module docstring)."""
    names = body_names(model)
    base = env_id.split(":", 1)[-1].split("-v")[0].split("/")[-1]
    if base in _DEFAULT_TRACK and _DEFAULT_TRACK[base] in names:
        return _DEFAULT_TRACK[base]
    if "torso" in names:
        return "torso"
    if not names:
        raise ValueError(f"gym:{env_id}: the model has no body besides the worldbody to track")
    return names[0]


def _body_id(model: mujoco.MjModel, name: str) -> int:
    if name.startswith("#") and name[1:].isdigit() and 0 < int(name[1:]) < model.nbody:
        return int(name[1:])
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) if name else -1
    return bid if bid > 0 else -1


def _tree_moves(model: mujoco.MjModel, body: int) -> bool:
    """Whether the kinematic tree of ``body`` has a free or slide joint at its root (it travels)."""
    root = int(model.body_rootid[body])
    moving = (mujoco.mjtJoint.mjJNT_FREE, mujoco.mjtJoint.mjJNT_SLIDE)
    for j in range(model.njnt):
        if int(model.jnt_bodyid[j]) == root and model.jnt_type[j] in moving:
            return True
    return False


def _geom_box(model: mujoco.MjModel, data: mujoco.MjData, root: int | None) -> tuple[np.ndarray, np.ndarray]:
    """World bounding box (lo, hi) of the non-plane geoms (of tree ``root`` only, if given), from each
    geom's local box (``geom_aabb``) at its current pose."""
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for g in range(model.ngeom):
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
            continue
        if root is not None and int(model.body_rootid[int(model.geom_bodyid[g])]) != root:
            continue
        centre, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
        corners = data.geom_xpos[g] + (centre + signs * half) @ data.geom_xmat[g].reshape(3, 3).T
        lo, hi = np.minimum(lo, corners.min(0)), np.maximum(hi, corners.max(0))
    if not np.isfinite(lo).all():
        c, r = np.asarray(model.stat.center, np.float64), float(model.stat.extent) / 2
        lo, hi = c - r, c + r
    return lo, hi


def default_camera(model: mujoco.MjModel, data: mujoco.MjData, track_body: str) -> CameraSpec:
    """The sketch camera made from the model at the state in ``data`` (see the module docstring)."""
    bid = _body_id(model, track_body)
    half_fov = np.tan(np.deg2rad(float(model.vis.global_.fovy)) / 2)
    if _tree_moves(model, bid) and model.body(bid).name:  # (a tracking camera needs a body name)
        lo, hi = _geom_box(model, data, int(model.body_rootid[bid]))
        size = float(max(hi[0] - lo[0], hi[2] - lo[2], 0.3))
        z_body = float(data.xpos[bid][2])
        # look at the point halfway between the body and the robot's lowest point (the ground in view)
        drop = -0.5 * max(z_body - float(lo[2]), 0.0)
        dist = 1.8 * size / (2 * half_fov)  # the robot spans about half the frame height
        return CameraSpec(kind="tracking", body=model.body(bid).name, lookat=(0.0, 0.0, round(drop, 3)),
                          distance=round(float(dist), 3), azimuth=90.0, elevation=-15.0)
    lo, hi = _geom_box(model, data, None)
    centre = (lo + hi) / 2
    size = float(np.max(hi - lo))
    dist = 1.2 * size / (2 * half_fov) + 0.5 * size  # the whole scene in view
    return CameraSpec(kind="free", lookat=tuple(round(float(x), 3) for x in centre),
                      distance=round(float(dist), 3), azimuth=90.0, elevation=-55.0)


class GymEnv(Env):
    """One gymnasium MuJoCo environment; see the module docstring. Build it with :func:`from_gymnasium`."""

    def __init__(self, env_id: str, *, track: str | None = None, camera: CameraSpec | None = None,
                 width: int = 224, height: int = 224, shadows: bool = False, **make_kwargs: Any):
        import gymnasium

        env_id = env_id[len(PREFIX):] if env_id.startswith(PREFIX) else env_id
        check_gym_id(env_id)
        self.env_id = env_id
        self.name = PREFIX + env_id
        self._make_kwargs = dict(make_kwargs)
        self._env = gymnasium.make(env_id, **make_kwargs)
        model, data = _mujoco_of(self._env, env_id)
        if self._env.spec is None or self._env.spec.max_episode_steps is None:
            self._env = gymnasium.wrappers.TimeLimit(self._env, DEFAULT_MAX_STEPS)
        self.max_episode_steps = int(self._env.spec.max_episode_steps if self._env.spec is not None and
                                     self._env.spec.max_episode_steps else DEFAULT_MAX_STEPS)
        asp, osp = self._env.action_space, self._env.observation_space
        if not isinstance(asp, gymnasium.spaces.Box):
            raise ValueError(f"{self.name}: the action space must be a Box (continuous), got {asp}")
        self.act_dim = int(np.prod(asp.shape))
        self._act_shape, self._act_dtype = asp.shape, asp.dtype
        lo, hi = np.asarray(asp.low, np.float64).ravel(), np.asarray(asp.high, np.float64).ravel()
        self._bounded = np.isfinite(lo) & np.isfinite(hi)
        self._lo, self._hi = np.where(self._bounded, lo, -1.0), np.where(self._bounded, hi, 1.0)
        self._obs_space = osp
        self._box_obs = isinstance(osp, gymnasium.spaces.Box)
        self.obs_dim = int(gymnasium.spaces.flatdim(osp))

        names = body_names(model)
        self._track_name = default_track_body(env_id, model) if track is None else track
        self._track_id = _body_id(model, self._track_name)
        if self._track_id < 0:
            raise ValueError(f"{self.name} has no body {self._track_name!r} to track; its bodies: "
                             f"{', '.join(names)}")
        # one reset and step at construction: the success key of info, and the state the camera is made at
        self._env.reset(seed=0)
        _, _, _, _, info = self._env.step(np.zeros(asp.shape, asp.dtype))
        self._success_key = next((k for k in _SUCCESS_KEYS if k in info), None)
        self.has_success = self._success_key is not None
        self._env.reset(seed=0)
        self.default_camera = default_camera(model, data, self._track_name)
        super().__init__(width, height, camera, shadows)
        self._last_obs: np.ndarray | None = None

    @property
    def track_body(self) -> str:
        """The name of the body whose world position is the track point."""
        return self._track_name

    @property
    def gym_env(self) -> Any:
        """The wrapped ``gymnasium.Env`` (with its wrappers)."""
        return self._env

    @property
    def mj_model(self) -> mujoco.MjModel:
        return self._env.unwrapped.model

    @property
    def mj_data(self) -> mujoco.MjData:
        return self._env.unwrapped.data

    def _flat(self, obs: Any) -> np.ndarray:
        if self._box_obs:
            return np.asarray(obs, np.float32).ravel()
        import gymnasium

        return np.asarray(gymnasium.spaces.flatten(self._obs_space, obs), np.float32)

    def reset(self, seed: int | None = None) -> np.ndarray:
        obs, _ = self._env.reset(seed=None if seed is None else int(seed))
        self._last_obs = self._flat(obs)
        return self._last_obs

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = np.clip(np.asarray(action, np.float64).ravel(), -1.0, 1.0)
        a = np.where(self._bounded, self._lo + (a + 1.0) * 0.5 * (self._hi - self._lo),
                     np.asarray(action, np.float64).ravel())
        obs, reward, terminated, truncated, info = self._env.step(a.reshape(self._act_shape).astype(
            self._act_dtype))
        self._last_obs = self._flat(obs)
        out = {"success": float(info[self._success_key])} if self._success_key is not None else {}
        return self._last_obs, float(reward), bool(terminated), bool(truncated), out

    def track_point(self) -> np.ndarray:
        return np.asarray(self.mj_data.xpos[self._track_id], np.float64).copy()

    def _wrappers(self) -> list[Any]:
        out, w = [], self._env
        while hasattr(w, "env"):
            out.append(w)
            w = w.env
        return out

    def get_state(self) -> dict[str, Any]:
        """MuJoCo state (with warmstart and derived positions), the plain attributes of the unwrapped
        env (its ``np_random`` state included) and of each wrapper, and the last observation."""
        u = self._env.unwrapped
        return {"mj": mj_snapshot(u.model, u.data), "env": attrs_snapshot(u),
                "wrappers": [attrs_snapshot(w, skip=_WRAPPER_SKIP) for w in self._wrappers()],
                "obs": None if self._last_obs is None else self._last_obs.copy()}

    def set_state(self, state: dict[str, Any]) -> np.ndarray:
        u = self._env.unwrapped
        mj_restore(u.model, u.data, state["mj"])
        attrs_restore(u, state["env"])
        wrappers = self._wrappers()
        if len(wrappers) != len(state["wrappers"]):
            raise ValueError(f"{self.name}: the snapshot has {len(state['wrappers'])} wrappers, this env "
                             f"{len(wrappers)} (made with other gymnasium.make arguments?)")
        for w, s in zip(wrappers, state["wrappers"], strict=True):
            attrs_restore(w, s)
        obs = state["obs"]
        if obs is None:
            obs = self._flat(u._get_obs()) if hasattr(u, "_get_obs") else np.zeros(self.obs_dim, np.float32)
        self._last_obs = np.array(obs, np.float32)
        return self._last_obs.copy()

    def close(self) -> None:
        super().close()
        self._env.close()


def from_gymnasium(env_id: str, *, track: str | None = None, camera: CameraSpec | None = None,
                   width: int = 224, height: int = 224, shadows: bool = False, **make_kwargs: Any) -> GymEnv:
    """Wrap ``gymnasium.make(env_id, **make_kwargs)`` (an env built on MuJoCo) as an :class:`Env`.

    Args:
        env_id: a gymnasium id (``"Hopper-v5"``; a leading ``"gym:"`` is allowed; ``"module:Id-v0"``
            imports ``module`` first, as ``gymnasium.make`` does).
        track: the body whose world position is sketched (default: see the module docstring).
        camera: the sketch/render camera (default: one made from the model, see the module docstring).
        width, height, shadows: render size and shadows, as for every :class:`Env`.
        **make_kwargs: passed to ``gymnasium.make`` (``max_episode_steps=``, the env's own arguments).

    Raises:
        UnknownTaskError: ``env_id`` is not registered with gymnasium, or is not MuJoCo-based.
        ValueError: ``track`` names no body of the model (the message lists them).

    To use it under a task name of your own (e.g. with another track body), register a
    ``functools.partial`` of it: ``register("my-hopper", functools.partial(from_gymnasium,
    "Hopper-v5", track="foot"))`` -- picklable, so the env pool's workers can build it.
    """
    return GymEnv(env_id, track=track, camera=camera, width=width, height=height, shadows=shadows,
                  **make_kwargs)
