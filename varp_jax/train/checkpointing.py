"""One seed's checkpoints: what a checkpoint holds (:meth:`Checkpointing.jax_state`,
:meth:`Checkpointing.host_state`), writing one, and resuming from the latest (the files themselves:
:class:`varp_jax.run_io.Checkpointer`).

:class:`Checkpointing` is a part of :class:`~varp_jax.train.learner.Trainer` (the MJX trainer overrides
what its device state adds); its methods use the state that ``Trainer.__init__`` sets up."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from varp_jax.run_io import holds_run_dir
from varp_jax.train.seeds import host_device


class Checkpointing:
    """A seed's checkpoints (see the module doc)."""

    def jax_state(self) -> dict[str, Any]:
        return {"sac": self.sac_state, "reward": self.reward_state, "key": self.key}

    def host_state(self) -> dict[str, Any]:
        """Everything on the host a checkpoint holds. The big arrays are VIEWS of the live buffers
        (no transient copy of up to 2 GB at checkpoint time): pickle it before the run goes on."""
        return {**self._host_side_state(), "replay": self.replay.state_dict(copy=False),
                "envs": self._env_snapshot(), "pending": self.pending}

    def _eval_snapshot(self) -> dict[str, Any]:
        """Where the evaluation pool stands between two evaluations (a checkpoint waits for the one in
        flight): a resume continues from there, so its evaluations are those of the uninterrupted run.
        ``envs`` is ``None`` before the first evaluation, when the next one resets the pool anyway, or
        for a task without ``Env.get_state``."""
        envs, pool = None, self._eval_pool
        if pool is not None and not pool.closed and self._eval_obs is not None and not self._env_snap_error:
            try:
                envs = pool.snapshot()
            except NotImplementedError:
                pass  # a task without Env.get_state: the resumed run's next evaluation resets the pool
        return {"resets": self._eval_resets, "envs": envs}

    def _env_snapshot(self) -> list[dict[str, Any]] | None:
        """The episodes in progress in this run's training envs (``None`` for a task without
        ``Env.get_state``: a resume from this checkpoint resets them)."""
        if self.env_ids is None or self._env_snap_error is not None or self.pool.closed:
            return None  # (closed: the run has ended, after its last checkpoint)
        try:
            return self.pool.snapshot(list(self.env_ids))
        except NotImplementedError as e:
            self._env_snap_error = str(e)
            print(f"checkpoints hold no environment states: {e}")
            return None

    def load(self, jax_state: dict[str, Any], host: dict[str, Any]) -> None:
        self.sac_state, self.reward_state, self.key = jax_state["sac"], jax_state["reward"], jax_state["key"]
        self.replay.load_state_dict(host["replay"])
        self._load_host_side(host)
        self.env_snaps = host.get("envs")  # absent in checkpoints written before they were saved
        self.pending = int(host.get("pending", 0))
        if self.r.host_actor:
            if host.get("act_key") is not None:  # absent when the run was written without the host actor
                self.act_key = jax.device_put(np.asarray(host["act_key"]), host_device())
            self._refresh_host_actor()

    def _host_side_state(self) -> dict[str, Any]:
        """What :meth:`_init_host_side` set up, as it stands (for checkpoints)."""
        return {"step": self.step, "episodes": self.episodes, "store": self.store.state_dict(),
                "prefs": self.prefs.state_dict(copy=False), "schedule": self.schedule.state_dict(),
                "rng": self.rng.bit_generator.state, "metrics_rng": self.metrics_rng.bit_generator.state,
                "recent": self._recent_on_host()[-100:],
                "act_key": None if self.act_key is None else np.asarray(self.act_key),
                "eval_owed": self._eval_owed, "eval": self._eval_snapshot(), "sac_info": dict(self.sac_info),
                "unlabelled": None if self.unlabelled is None else self.unlabelled.state_dict(copy=False),
                "wall_s": self.loop_seconds()}

    def _load_host_side(self, host: dict[str, Any]) -> None:
        self.step, self.episodes = int(host["step"]), int(host["episodes"])
        self.wall_before = float(host.get("wall_s", 0.0))  # absent in checkpoints written before it
        self.store.load_state_dict(host["store"])
        self.prefs.load_state_dict(host["prefs"])
        if self.unlabelled is not None and host.get("unlabelled") is not None:  # --method surf
            self.unlabelled.load_state_dict(host["unlabelled"])
        self.schedule.load_state_dict(host["schedule"])
        self.rng.bit_generator.state = host["rng"]
        if "metrics_rng" in host:  # absent in checkpoints written before it existed
            self.metrics_rng.bit_generator.state = host["metrics_rng"]
        self.recent = list(host["recent"])
        self._eval_owed = host.get("eval_owed")  # absent in checkpoints written before --async-eval
        # the last SAC losses, shown by the rows before the resumed run's first SAC call (absent in older)
        self.sac_info = dict(host.get("sac_info") or {})
        ev = host.get("eval") or {}  # where the evaluation pool stood (absent in older checkpoints)
        self._eval_resets, self._eval_snaps = int(ev.get("resets", 0)), ev.get("envs")

    def _recent_on_host(self) -> list[dict[str, Any]]:
        """``recent`` with the learned returns (device scalars until needed, so that an episode's end
        does not wait for the device) as floats."""
        for e in self.recent:
            e["learned_return"] = float(e["learned_return"])
        return self.recent

    def _restore_like(self, host: dict[str, Any]) -> dict[str, Any]:
        """The structure of :meth:`jax_state` that the checkpoint with ``host`` state restores into."""
        return self.jax_state()

    def maybe_resume(self) -> None:
        """``--resume``: remove what unfinished checkpoints left, restore the newest checkpoint that is
        whole (a damaged one is skipped with a warning and a ``checkpoint_skipped`` event; see
        :meth:`Checkpointer.restore`) and drop the rows logged after it."""
        if not self.r.run.resume:
            return
        # no save of this run is under way; holding the run directory, no other process writes one
        gone = self.ckpt.remove_stale(everyone=holds_run_dir(self.out), own=True)
        if gone:
            print(f"removed {len(gone)} unfinished checkpoint folder(s): {', '.join(t.name for t in gone)}")
        resumed = self.resumed = bool(self.ckpt.candidates())
        if resumed:
            self.load(*self.ckpt.restore(self._restore_like))
            print(f"resumed from step {self.step:,} ({self.ckpt.restored})")
        else:
            print(f"no checkpoint under {self.out / 'checkpoints'}; starting from step 0")
        # rows logged after the checkpoint (or all rows, without one) are re-logged by this run
        self.log.truncate_after(self.step)
        for path, why in self.ckpt.skipped:
            self.log.write("events", {"step": self.step, "event": "checkpoint_skipped",
                                      "checkpoint": path.name, "reason": why})
        if resumed:
            self.log.write("events", {"step": self.step, "event": "resumed"})
        owed, self._eval_owed = self._eval_owed, None
        if owed is not None and owed not in {row["step"] for row in self.log.read("eval")}:
            self.log.write("eval", {"step": owed, **self.evaluate()})  # it was in flight when the run died

    def resume_hint(self) -> str:
        """Where ``--resume`` would continue this run now (for a stop without a checkpoint)."""
        latest = self.ckpt.latest()
        if latest is None:
            return "nothing: no checkpoint has been written yet (the run starts over)"
        return f"the checkpoint at step {int(latest.name.removeprefix('step_')):,}"

    def checkpoint_now(self) -> Path:
        """Write a checkpoint at the current step unless the latest one is already there."""
        tc = time.perf_counter()
        self.finish_eval()  # the eval rows of earlier steps are written before it
        self.timed("eval", tc)
        self.collect_updates()  # a checkpoint holds no unchecked SAC state (the NaN guard)
        self.settle_reward()  # nor an unchecked reward model; the rows before it are written
        latest = self.ckpt.latest()
        if latest is not None and latest.name == f"step_{self.step:09d}":
            return latest
        tc = time.perf_counter()
        path = self.ckpt.save(self.step, self.jax_state(), self.host_state())
        self.timed("checkpoint", tc)
        return path
