"""The MJX loop's episodes on the host: after a device call, the whole episodes that the recorded
environments finished go to the episode store (with their torso paths, and the final frames a VLM
needs, rendered by MuJoCo from the MJX states).

:class:`EpisodeReader` is a part of :class:`~varp_jax.mjx.loop.MJXTrainer`."""

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from varp_jax.mjx.buffers import finished_episodes


class EpisodeReader:
    """Reads the finished episodes out of the device buffers (see the module doc)."""

    def _frame(self, qpos: np.ndarray, qvel: np.ndarray) -> tuple[np.ndarray, Any]:
        """The final frame and its camera, rendered by MuJoCo on the host from an MJX state."""
        if self._render_env is None:
            from varp_jax.envs.registry import make_env

            self._render_env = make_env(
                self.r.task, width=self.r.run.image_size, height=self.r.run.image_size
            )
        env = self._render_env
        env.mj_data.qpos[:], env.mj_data.qvel[:] = qpos, qvel
        import mujoco

        mujoco.mj_forward(env.mj_model, env.mj_data)
        return env.render(), env.camera()

    def pull_episodes(self) -> None:
        """After a device call: the whole episodes the recorded environments finished in it go to
        the episode store in the order they ended (with the torso path, and the final frame when the
        labeller needs images), and their returns to the logged ones. A first episode cut short by
        staggering (it started at a control step past 0) is not stored: compared with whole episodes
        its return would only say that it is shorter, and a window of it is no different from one
        of a whole episode only while it is as long as the window (documented in docs/mjx.md)."""
        shared = (self._carry if self._batch is None else self._batch.carry).ep  # counters: no seed axis
        count = np.asarray(shared.count, np.int64)
        new = np.flatnonzero(count > self._seen)
        if not len(new):
            return
        ep = self._part("ep")
        if np.any(count - self._seen > 1):
            raise RuntimeError("an environment finished two episodes in one device call (the call is "
                               "longer than an episode)")
        slots = (count[new] - 1) % 2
        start, ended = np.asarray(ep.start)[slots, new], np.asarray(ep.ended)[slots, new]
        self._seen = count
        keep = start == 0
        new, slots, ended = new[keep], slots[keep], ended[keep]
        order = np.lexsort((new, ended))  # by the step they ended at, then environment
        new, slots = new[order], slots[order]
        self.episodes += len(new) * self.r.num_envs // self.m_eps  # aligned: the unrecorded ones too
        new, slots = new[-self.store.max_size:], slots[-self.store.max_size:]  # what the store keeps
        if not len(new):
            return
        got = jax.device_get(finished_episodes(ep, jnp.asarray(slots), jnp.asarray(new)))
        for j in range(len(new)):
            extras: dict[str, Any] = {"track": got["track"][j].astype(np.float64)}
            if self.r.images is not None:
                extras["frame"], extras["camera"] = self._frame(got["qpos"][j], got["qvel"][j])
            self.store.add(got["obs"][j], got["act"][j], got["reward"][j], False, extras)
        T = self.task.max_episode_steps
        flat = lambda x: jnp.asarray(x[-20:].reshape(-1, x.shape[-1]))
        learned = np.asarray(self._predict(self.reward_state.params, flat(got["obs"]), flat(got["act"])))
        learned = learned.reshape(-1, T).sum(1)
        returns = got["reward"][-20:].sum(1)
        for ret, lr in zip(returns, learned, strict=True):
            self.recent.append({"return": float(ret), "success": None, "learned_return": float(lr)})
        self.recent = self.recent[-20:]
