"""Small Flax (linen) building blocks shared by SAC and the reward model."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp


class MLP(nn.Module):
    """A plain MLP: ``len(hidden)`` Dense+activation layers, then a Dense output of ``out_dim``.

    Input ``[..., in_dim]`` -> output ``[..., out_dim]``.
    """

    hidden: Sequence[int]
    out_dim: int
    activation: Callable[[jax.Array], jax.Array] = nn.relu
    output_activation: Callable[[jax.Array], jax.Array] | None = None
    kernel_init: Callable = nn.initializers.lecun_normal()
    dtype: Any = None
    """Compute dtype of the layers (e.g. ``jnp.bfloat16``); parameters stay float32 and the output is
    cast back to float32 before ``output_activation``. ``None``: float32 throughout."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for h in self.hidden:
            x = self.activation(nn.Dense(h, kernel_init=self.kernel_init, dtype=self.dtype)(x))
        x = nn.Dense(self.out_dim, kernel_init=self.kernel_init, dtype=self.dtype)(x)
        if self.dtype is not None:
            x = x.astype(jnp.float32)
        if self.output_activation is not None:
            x = self.output_activation(x)
        return x


def concat(obs: jax.Array, act: jax.Array) -> jax.Array:
    """``[..., obs_dim]`` and ``[..., act_dim]`` -> ``[..., obs_dim + act_dim]``."""
    return jnp.concatenate([obs, act], axis=-1)
