"""A trained policy, loaded from a run directory: :func:`load_policy` (``varp_jax.load_policy``).

Any run directory works, whoever made it (``experiments.run``, ``varp_jax.run_training``, a study's
runs): it reads the run's ``config.json`` (the task and the actor's sizes) and the actor's parameters
of one checkpoint (``checkpoints/step_<N>``), and only those (not the replay buffer, not the critic).
``python -m experiments.evaluate RUN_DIR`` evaluates and films it.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np


def checkpoint_steps(run_dir: str | Path) -> list[int]:
    """The steps of the complete checkpoints of ``run_dir`` (a run keeps its last two), ascending."""
    root = Path(run_dir) / "checkpoints"
    done = [p for p in root.glob("step_*") if (p / "host.pkl").exists() and (p / "jax").is_dir()]
    return sorted(int(p.name.removeprefix("step_")) for p in done if p.name.removeprefix("step_").isdigit())


def _paths_to(tree: Any, key: str, at: tuple = ()) -> Iterator[tuple]:
    """The paths of the entries named ``key`` in a nested dict/list tree (orbax's metadata)."""
    if isinstance(tree, dict):
        for k, v in tree.items():
            if k == key:
                yield (*at, k)
            else:
                yield from _paths_to(v, key, (*at, k))
    elif isinstance(tree, list | tuple):
        for i, v in enumerate(tree):
            yield from _paths_to(v, key, (*at, i))


def _restore_actor(path: Path) -> dict[str, Any]:
    """The actor's parameters (numpy arrays) of the checkpoint directory ``path``, restored alone."""
    import jax
    import orbax.checkpoint as ocp

    ckptr = ocp.PyTreeCheckpointer()
    jax_dir = (path / "jax").absolute()
    meta = ckptr.metadata(jax_dir)
    tree = getattr(meta, "item_metadata", meta)
    tree = getattr(tree, "tree", tree)
    found = list(_paths_to(tree, "actor_params"))
    if len(found) != 1:
        raise ValueError(f"{path} holds {len(found)} actor parameter sets, not one; is it a checkpoint "
                         f"of one seed's run?")
    sub = tree
    for k in found[0]:
        sub = sub[k]
    spec = jax.tree.map(lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype), sub)
    item: Any = spec
    for k in reversed(found[0]):
        item = {k: item}
    restore_args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), item)
    out = ckptr.restore(jax_dir, args=ocp.args.PyTreeRestore(item=item, restore_args=restore_args,
                                                            partial_restore=True))
    for k in found[0]:
        out = out[k]
    return out


class Policy:
    """A run's policy: ``policy(obs) -> action`` in [-1, 1] for ``obs [obs_dim]`` or ``[B, obs_dim]``
    (numpy in, numpy out). ``deterministic=True`` (the default): ``tanh`` of the Gaussian's mean, the
    action the run's evaluations take; ``False``: a sample, as in training, from a key stream seeded
    with ``seed``. Attributes: ``run_dir``, ``step`` (of the checkpoint), ``task``, ``obs_dim``,
    ``act_dim``, ``config`` (the run's ``config.json``)."""

    def __init__(self, run_dir: Path, step: int, config: dict[str, Any], actor_params: dict[str, Any],
                 deterministic: bool = True, seed: int = 0):
        import jax
        import jax.numpy as jnp

        from varp_jax.sac import Actor

        self.run_dir, self.step, self.config = run_dir, step, config
        self.task: str = config["task"]
        self.deterministic = deterministic
        layers = []  # (the layer's path, its kernel), in the order of the layers (Dense_10 after Dense_9)
        for path, leaf in jax.tree_util.tree_leaves_with_path(actor_params):
            names = [str(getattr(k, "key", k)) for k in path]
            if names[-1] == "kernel":
                layers.append(([int(n.rsplit("_", 1)[-1]) if n.rsplit("_", 1)[-1].isdigit() else n
                                for n in names[:-1]], leaf))
        kernels = [k for _, k in sorted(layers, key=lambda x: [str(n).zfill(9) for n in x[0]])]
        self.obs_dim, self.act_dim = int(kernels[0].shape[0]), int(kernels[-1].shape[-1]) // 2
        sc = config["sac"]
        actor = Actor(tuple(sc["hidden"]), self.act_dim, float(sc["log_std_min"]), float(sc["log_std_max"]))
        self.actor_params = jax.tree.map(jnp.asarray, actor_params)

        def mean(params, obs):
            return jnp.tanh(actor.apply(params, obs)[0])

        def sample(params, obs, key):
            mu, log_std = actor.apply(params, obs)
            return jnp.tanh(mu + jnp.exp(log_std) * jax.random.normal(key, mu.shape, mu.dtype))

        self._mean, self._sample = jax.jit(mean), jax.jit(sample)
        self._key = jax.random.key(seed)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        import jax

        obs = np.asarray(obs, np.float32)
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(f"the policy of {self.run_dir} takes observations of {self.obs_dim} numbers "
                             f"({self.task}), got shape {obs.shape}")
        batch = obs if obs.ndim == 2 else obs[None]
        if self.deterministic:
            act = self._mean(self.actor_params, batch)
        else:
            self._key, k = jax.random.split(self._key)
            act = self._sample(self.actor_params, batch, k)
        act = np.asarray(act)
        return act if obs.ndim == 2 else act[0]

    def make_env(self, **kwargs: Any):
        """``varp_jax.make_env`` of the run's task (a task you registered yourself must be registered
        in this process first)."""
        from varp_jax.envs import make_env

        return make_env(self.task, **kwargs)

    def __repr__(self) -> str:
        kind = "deterministic" if self.deterministic else "sampled"
        return f"Policy({str(self.run_dir)!r}, step={self.step}, task={self.task!r}, {kind})"


def load_policy(run_dir: str | Path, step: int | None = None, *, deterministic: bool = True,
                seed: int = 0) -> Policy:
    """The policy of ``run_dir``'s checkpoint at ``step`` (default: the latest) as a callable
    ``obs -> action`` (:class:`Policy`). Raises ``FileNotFoundError`` when the directory holds no run
    (``config.json``) or no checkpoint at that step (the message lists the steps it has)."""
    from varp_jax.run_io import Checkpointer

    run_dir = Path(run_dir)
    if not (run_dir / "config.json").exists():
        seeds = sorted(p.parent.name for p in run_dir.glob("*/config.json"))
        more = f"; the runs in it: {', '.join(seeds)}" if seeds else ""
        raise FileNotFoundError(f"{run_dir} holds no run (no config.json){more}")
    config = json.loads((run_dir / "config.json").read_text())
    steps = checkpoint_steps(run_dir)
    if step is None:
        latest = Checkpointer(run_dir / "checkpoints").latest()
        if latest is None:
            raise FileNotFoundError(f"{run_dir} has no checkpoint yet (they are written every "
                                    f"{config.get('checkpoint_every')} steps and at the end)")
        path = latest
    else:
        path = run_dir / "checkpoints" / f"step_{int(step):09d}"
        if int(step) not in steps:
            raise FileNotFoundError(f"{run_dir} has no checkpoint at step {step:,}; it has: "
                                    f"{', '.join(f'{s:,}' for s in steps) or 'none'}")
    return Policy(run_dir, int(path.name.removeprefix("step_")), config, _restore_actor(path),
                  deterministic=deterministic, seed=seed)
