"""Training on the CPU backend: the paper's Algorithm 1 on PEBBLE's schedule.

collect (EnvPool) -> at episode ends keep path, frame, camera -> every ``num_interact`` steps:
select pairs, label (scripted teacher or VLM), drop -1, train the reward model with the VARP
objective, relabel the replay buffer -> fused SAC updates. PEBBLE's unsupervised (state-entropy)
pre-training runs between the seed steps and the first feedback session.

One idea a module, each importing only those above it in this list (settings travel down, once):

* :mod:`~varp_jax.train.settings`: :func:`resolve` (a :class:`RunConfig` with its presets ->
  :class:`Resolved`), :func:`with_labeller`, the seeds and worker counts derived from them;
* :mod:`~varp_jax.train.seeds`: several seeds and devices (their fused SAC updates and actions);
* :mod:`~varp_jax.train.progress`: the progress bar;
* :mod:`~varp_jax.train.phases`, :mod:`~varp_jax.train.evaluation`,
  :mod:`~varp_jax.train.checkpointing`: one seed's phases (feedback session, reward update, relabel,
  SAC losses), evaluations, checkpoints;
* :mod:`~varp_jax.train.loop`: the step loop (:func:`~varp_jax.train.loop.step_loop`, Algorithm 1's
  steps in order) of a :class:`~varp_jax.train.loop.RunGroup`, the runs one process trains together
  (their shared pool, one dict of stage timers, each run's envs in the pool); one run alone is a
  group of one;
* :mod:`~varp_jax.train.learner`: :class:`Trainer` (one run, built from the parts above; the public
  methods the loop calls) and :class:`MultiSeedTrainer` (several seeds as one group).

The names below are this package's public face (``from varp_jax.train import resolve, Trainer``).
"""

from varp_jax.train.learner import MultiSeedTrainer, Trainer
from varp_jax.train.seeds import seed_devices, update_on_devices
from varp_jax.train.settings import Resolved, env_seeds, eval_workers, pool_workers, resolve, with_labeller

__all__ = ["MultiSeedTrainer", "Resolved", "Trainer", "env_seeds", "eval_workers", "pool_workers", "resolve",
           "seed_devices", "update_on_devices", "with_labeller"]
