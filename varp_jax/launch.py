"""Start training: pick the trainer of a resolved config's backend and run it.

It stands above both backends (:mod:`varp_jax.train`, the CPU environment pool, and
:mod:`varp_jax.mjx.loop`, the jitted MJX loop, which builds on the first), so the CPU trainer's
module no longer imports the MJX loop to pick it. :func:`train` is the library
entry point (``varp_jax.run_training``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from varp_jax.config import RunConfig
from varp_jax.run_io import run_dir_lock
from varp_jax.train.learner import Trainer
from varp_jax.train.settings import Resolved, resolve


def train(cfg: RunConfig, *, labeller: Any = None, reward_net: Any = None) -> dict[str, Any]:
    """Resolve ``cfg``, train, and return a summary (the library entry point).

    Extension points (both default to what ``cfg`` asks for):

    * ``labeller``: your own :class:`~varp_jax.labelling.base.Labeller` object (see
      :class:`Trainer`), e.g. a VLM labeller built with
      :func:`~varp_jax.labelling.vlm.make_vlm_labeller` and a custom goal text.
    * ``reward_net``: a zero-argument factory of a ``flax.linen.Module`` mapping
      ``[..., obs_dim + act_dim] -> [..., 1]``, used for every reward-model member instead of the
      MLP (:attr:`~varp_jax.reward_model.RewardConfig.net`).

    The run directory is locked for the run (:func:`~varp_jax.run_io.run_dir_lock`): while another
    process writes it, this raises :class:`~varp_jax.run_io.RunDirBusy` before anything is written.
    """
    if reward_net is not None and cfg.reward_dtype != "float32":
        raise ValueError(f"reward_dtype={cfg.reward_dtype!r} applies to the built-in reward MLP; set the "
                         "dtype inside your own reward_net instead")
    r = resolve(cfg)
    if reward_net is not None:
        r = dataclasses.replace(r, reward=dataclasses.replace(r.reward, net=reward_net))
    with run_dir_lock([r.out]):  # RunDirBusy if another process is writing this run directory
        return make_trainer(r, labeller=labeller).run()


def make_trainer(r: Resolved, labeller: Any = None) -> Trainer:
    """The trainer of ``r.backend``: :class:`Trainer` (CPU pools) or
    :class:`varp_jax.mjx.loop.MJXTrainer` (the jitted MJX loop)."""
    if r.backend == "mjx":
        from varp_jax.mjx.loop import MJXTrainer  # imported when used: MJX adds ~0.7 s to the import

        return MJXTrainer(r, labeller=labeller)
    return Trainer(r, labeller=labeller)
