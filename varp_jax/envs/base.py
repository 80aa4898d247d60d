"""The one interface every task implements, and the episode record the pool returns."""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from varp_jax.envs._gl import ensure_gl

if TYPE_CHECKING:  # imported where used: env workers that never render stay free of JAX (~170 MB each)
    from varp_jax.camera import Camera


@dataclass(frozen=True)
class CameraSpec:
    """How to point the sketch/render camera.

    ``kind="fixed"``: the model camera ``name``. ``kind="free"``: a free camera looking at
    ``lookat`` from ``distance``, ``azimuth`` and ``elevation`` (degrees). ``kind="tracking"``:
    like free, but looking at body ``body``'s current position (plus ``lookat`` as an offset), so
    its pose is known exactly at every frame. (MuJoCo's own tracking camera is smoothed over
    successive updates, which a camera rebuilt per frame does not have; hence a free camera.)
    """

    kind: str = "free"
    name: str = ""
    lookat: tuple[float, float, float] = (0.0, 0.0, 0.0)
    distance: float = 1.5
    azimuth: float = 90.0
    elevation: float = -30.0
    body: str = ""

    def to_mjv(self, model: mujoco.MjModel, data: mujoco.MjData | None = None) -> mujoco.MjvCamera:
        """The ``MjvCamera`` for this spec at the state in ``data`` (needed for ``tracking``)."""
        if self.kind == "fixed":
            from varp_jax.camera import as_mjv_camera

            return as_mjv_camera(model, self.name)
        if self.kind not in ("free", "tracking"):
            raise ValueError(f"camera kind must be fixed, free or tracking, got {self.kind!r}")
        c = mujoco.MjvCamera()
        c.type = mujoco.mjtCamera.mjCAMERA_FREE
        c.lookat[:] = self.lookat
        if self.kind == "tracking":
            bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, self.body)
            if bid < 0:
                raise ValueError(f"unknown body {self.body!r} for a tracking camera")
            if data is None:
                raise ValueError("a tracking camera needs the MjData of the frame")
            c.lookat[:] = np.asarray(data.xpos[bid]) + np.asarray(self.lookat)
        c.distance, c.azimuth, c.elevation = self.distance, self.azimuth, self.elevation
        return c


@dataclass
class EpisodeRecord:
    """What the pool keeps of a finished episode.

    Attributes:
        track: ``[T + 1, 3]`` world positions of the track point (reset state and after each step).
        rewards: ``[T]`` true rewards.
        success: whether the task reported success at any step (``None`` if the task has none).
        final_success: success at the last step (``None`` if the task has none).
        frame: ``[H, W, 3]`` uint8 final frame when rendering was asked for, else ``None``.
        camera: the :class:`Camera` of ``frame`` (``None`` without a frame).
        seed: the seed of the reset that started the episode (``None`` if it continued an RNG).
    """

    track: np.ndarray
    rewards: np.ndarray
    success: bool | None
    final_success: bool | None
    frame: np.ndarray | None = None
    camera: Camera | None = None
    seed: int | None = None
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def true_return(self) -> float:
        return float(np.sum(self.rewards))

    @property
    def length(self) -> int:
        return int(len(self.rewards))


class Env(abc.ABC):
    """A task: MuJoCo simulation with a true reward, a track point and a camera.

    Actions are in ``[-1, 1]^act_dim``. Observations are float32 vectors.
    """

    name: str
    obs_dim: int
    act_dim: int
    max_episode_steps: int
    has_success: bool
    default_camera: CameraSpec

    def __init__(self, width: int = 224, height: int = 224, camera: CameraSpec | None = None,
                 shadows: bool = False):
        self.width, self.height = width, height
        self.camera_spec = camera or self.default_camera
        self._shadows = shadows
        self._renderer: mujoco.Renderer | None = None

    # --- simulation -----------------------------------------------------------------------
    @abc.abstractmethod
    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start an episode; the same seed gives the same episode. Returns ``[obs_dim]``."""

    @abc.abstractmethod
    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Returns ``(obs, true_reward, terminated, truncated, info)``; ``info["success"]`` if defined."""

    @abc.abstractmethod
    def track_point(self) -> np.ndarray:
        """``[3]`` world position whose path the sketch draws."""

    @property
    @abc.abstractmethod
    def mj_model(self) -> mujoco.MjModel: ...

    @property
    @abc.abstractmethod
    def mj_data(self) -> mujoco.MjData: ...

    def expert_action(self, obs: np.ndarray) -> np.ndarray | None:
        """A scripted expert's action when the task has one (MetaWorld), else ``None``."""
        return None

    # --- rendering ------------------------------------------------------------------------
    def _flip(self, spec: CameraSpec) -> bool:
        from varp_jax.camera import Camera

        cam = Camera.from_mujoco(self.mj_model, self.mj_data, spec.to_mjv(self.mj_model, self.mj_data), 8, 8)
        return not cam.up_is_world_up()

    def camera(self, spec: CameraSpec | None = None, width: int | None = None,
               height: int | None = None) -> Camera:
        """The :class:`Camera` of the frame :meth:`render` returns now with the same arguments."""
        from varp_jax.camera import Camera

        spec = spec or self.camera_spec
        w, h = width or self.width, height or self.height
        cam = Camera.from_mujoco(self.mj_model, self.mj_data, spec.to_mjv(self.mj_model, self.mj_data), w, h)
        return cam.rotated_180() if not cam.up_is_world_up() else cam

    def render(self, spec: CameraSpec | None = None, width: int | None = None,
               height: int | None = None) -> np.ndarray:
        """``[H, W, 3]`` uint8 RGB frame, upright (a camera rolled upside down is rotated back)."""
        spec = spec or self.camera_spec
        w, h = width or self.width, height or self.height
        r = self._get_renderer(w, h)
        mjv = spec.to_mjv(self.mj_model, self.mj_data)
        r.update_scene(self.mj_data, camera=mjv)
        frame = r.render().copy()
        if self._flip(spec):
            frame = frame[::-1, ::-1].copy()
        return frame

    def _get_renderer(self, w: int, h: int) -> mujoco.Renderer:
        if self._renderer is None or (self._renderer.width, self._renderer.height) != (w, h):
            ensure_gl()
            if self._renderer is not None:
                self._renderer.close()
            m = self.mj_model
            m.vis.global_.offwidth = max(m.vis.global_.offwidth, w)
            m.vis.global_.offheight = max(m.vis.global_.offheight, h)
            if not self._shadows:
                m.vis.quality.shadowsize = 0
            self._renderer = mujoco.Renderer(m, height=h, width=w)
        return self._renderer

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
