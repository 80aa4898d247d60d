"""Pinhole cameras read from MuJoCo, in one place, with one set of conventions.

Conventions (tested in ``tests/test_camera.py`` and by the marker test in ``tests/test_sketch.py``):

* World -> camera: ``x_cam = R @ x_world + t``. The rows of ``R`` are the camera's x (right),
  y (up) and z (backward) axes in world coordinates, as MuJoCo defines them: a camera looks
  along its **-z** axis with **+y up**.
* Camera -> pixel: ``u = cx + fx * x_cam / (-z_cam)``, ``v = cy - fy * y_cam / (-z_cam)``.
  ``u`` is the column, ``v`` the row, rows grow downward (row 0 is the top of the image, as
  :meth:`mujoco.Renderer.render` returns it), integer coordinates are pixel centres, so the
  principal point of a centred camera is ``((W - 1) / 2, (H - 1) / 2)``.
* ``fx = fy = 0.5 * H / tan(fovy / 2)``: MuJoCo's ``fovy`` is the vertical field of view and
  pixels are square.

A ``Camera`` describes exactly the frame it came with: if an environment rotates a frame
(e.g. MetaWorld's ``corner`` cameras, rolled 180 degrees), it rotates the camera too
(:meth:`Camera.rotated_180`).
"""

from __future__ import annotations

import flax.struct
import jax.numpy as jnp
import mujoco
import numpy as np


@flax.struct.dataclass
class Camera:
    """Intrinsics and extrinsics of one rendered frame. A JAX pytree (vmap-able over cameras).

    Attributes:
        fx, fy: focal lengths in pixels, ``[]`` (or ``[C]`` when stacked).
        cx, cy: principal point in pixels.
        R: ``[3, 3]`` world-to-camera rotation (rows: camera x, y, z axes in world coordinates).
        t: ``[3]`` world-to-camera translation (``t = -R @ camera_position``).
        width, height: image size in pixels (static).
    """

    fx: jnp.ndarray
    fy: jnp.ndarray
    cx: jnp.ndarray
    cy: jnp.ndarray
    R: jnp.ndarray
    t: jnp.ndarray
    width: int = flax.struct.field(pytree_node=False, default=224)
    height: int = flax.struct.field(pytree_node=False, default=224)

    @property
    def position(self) -> np.ndarray:
        """``[3]`` camera centre in world coordinates."""
        return -np.asarray(self.R).T @ np.asarray(self.t)

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the usual name of the intrinsic matrix
        """``[3, 3]`` intrinsic matrix for the OpenCV-style convention (z forward, y down).

        With ``x_cv = diag(1, -1, -1) @ x_cam``, ``[u, v, 1] ~ K @ x_cv``.
        """
        return np.array([[float(self.fx), 0.0, float(self.cx)], [0.0, float(self.fy), float(self.cy)],
                         [0.0, 0.0, 1.0]])

    @staticmethod
    def from_pose(position: np.ndarray, forward: np.ndarray, up: np.ndarray, fovy_deg: float,
                  width: int, height: int) -> Camera:
        """Build a camera from its centre, viewing direction, up vector and vertical fov (degrees)."""
        forward = np.asarray(forward, np.float64)
        forward = forward / np.linalg.norm(forward)
        up = np.asarray(up, np.float64)
        up = up - forward * (up @ forward)
        up = up / np.linalg.norm(up)
        right = np.cross(forward, up)
        rot = np.stack([right, up, -forward])  # rows: camera x, y, z in world
        f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2.0)
        return Camera(fx=jnp.float32(f), fy=jnp.float32(f), cx=jnp.float32((width - 1) / 2.0),
                      cy=jnp.float32((height - 1) / 2.0), R=jnp.asarray(rot, jnp.float32),
                      t=jnp.asarray(-rot @ np.asarray(position, np.float64), jnp.float32),
                      width=width, height=height)

    @staticmethod
    def from_mujoco(model: mujoco.MjModel, data: mujoco.MjData, cam: mujoco.MjvCamera | str | int,
                    width: int, height: int) -> Camera:
        """The camera MuJoCo's renderer uses for ``cam`` (a named/fixed camera or an ``MjvCamera``).

        The pose is read through ``mujoco.mjv_updateCamera``, i.e. exactly the OpenGL camera the
        renderer draws with (fixed, free and tracking cameras alike), at the state in ``data``.
        """
        mjv_cam = as_mjv_camera(model, cam)
        scene = mujoco.MjvScene(model, maxgeom=1)
        mujoco.mjv_updateCamera(model, data, mjv_cam, scene)
        gl0, gl1 = scene.camera[0], scene.camera[1]
        pos = (np.asarray(gl0.pos) + np.asarray(gl1.pos)) / 2.0
        forward, up = np.asarray(gl0.forward), np.asarray(gl0.up)
        if mjv_cam.type == mujoco.mjtCamera.mjCAMERA_FIXED:
            fovy = float(model.cam_fovy[mjv_cam.fixedcamid])
        else:
            fovy = float(model.vis.global_.fovy)
        return Camera.from_pose(pos, forward, up, fovy, width, height)

    def rotated_180(self) -> Camera:
        """The camera of the same frame rotated by 180 degrees in the image plane.

        ``frame[::-1, ::-1]`` maps pixel (u, v) to (W-1-u, H-1-v); negating the camera's x and y
        axes does the same to projections (the principal point is centred, so it is unchanged
        only when it lies at the image centre, which holds for MuJoCo cameras).
        """
        flip = jnp.asarray(np.diag([-1.0, -1.0, 1.0]), jnp.float32)
        return self.replace(R=flip @ self.R, t=flip @ self.t,
                            cx=jnp.float32(self.width - 1) - self.cx,
                            cy=jnp.float32(self.height - 1) - self.cy)

    def up_is_world_up(self) -> bool:
        """Whether the camera's +y axis points (weakly) along world +z, i.e. the frame is upright."""
        return float(np.asarray(self.R)[1, 2]) >= 0.0


def as_mjv_camera(model: mujoco.MjModel, cam: mujoco.MjvCamera | str | int) -> mujoco.MjvCamera:
    """A name or id of a model camera -> a fixed ``MjvCamera``; an ``MjvCamera`` is returned as is."""
    if isinstance(cam, mujoco.MjvCamera):
        return cam
    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam) if isinstance(cam, str) else int(cam)
    if cid < 0:
        names = [model.camera(i).name for i in range(model.ncam)]
        raise ValueError(f"unknown camera {cam!r}; the model has {names}")
    c = mujoco.MjvCamera()
    c.type = mujoco.mjtCamera.mjCAMERA_FIXED
    c.fixedcamid = cid
    return c


def stack_cameras(cams: list[Camera]) -> Camera:
    """Stack cameras of one image size on a leading axis (for ``jax.vmap`` over cameras)."""
    import jax

    sizes = {(c.width, c.height) for c in cams}
    if len(sizes) != 1:
        raise ValueError(f"cameras must share one image size to be stacked, got {sorted(sizes)}")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *cams)
