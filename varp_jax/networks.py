"""Small Flax (linen) building blocks shared by SAC and the reward model."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Literal, get_args

import flax.linen as nn
import jax
import jax.numpy as jnp

Init = Literal["lecun", "orthogonal", "torch"]
#: The layer initialisers of :class:`MLP` (its ``initializer``): ``lecun`` is flax's default (lecun-normal
#: weights, zero biases); ``orthogonal`` is B-Pref's SAC networks' (``utils.weight_init``: orthogonal
#: weights of gain 1, zero biases); ``torch`` is PyTorch's ``nn.Linear`` default, which B-Pref's reward
#: model keeps (weights and biases uniform in +-1/sqrt(fan_in)).
INITS: tuple[str, ...] = get_args(Init)


def layer_init(kind: str, fan_in: int) -> tuple[Callable, Callable]:
    """``(kernel_init, bias_init)`` of a Dense layer with ``fan_in`` inputs under the initialiser
    ``kind`` (:data:`INITS`)."""
    if kind == "lecun":
        return nn.initializers.lecun_normal(), nn.initializers.zeros_init()
    if kind == "orthogonal":
        return nn.initializers.orthogonal(), nn.initializers.zeros_init()
    if kind == "torch":  # kaiming_uniform(a=sqrt(5)) of the weight: bound sqrt(6 / (6 fan_in))
        bound = 1.0 / float(fan_in) ** 0.5

        def bias(key: jax.Array, shape: Sequence[int], dtype: Any = jnp.float32) -> jax.Array:
            return jax.random.uniform(key, shape, dtype, -bound, bound)

        return nn.initializers.variance_scaling(1 / 3, "fan_in", "uniform"), bias
    raise ValueError(f"unknown layer initialiser {kind!r}; expected one of {INITS}")


class MLP(nn.Module):
    """A plain MLP: ``len(hidden)`` Dense+activation layers, then a Dense output of ``out_dim``.

    Input ``[..., in_dim]`` -> output ``[..., out_dim]``.
    """

    hidden: Sequence[int]
    out_dim: int
    activation: Callable[[jax.Array], jax.Array] = nn.relu
    output_activation: Callable[[jax.Array], jax.Array] | None = None
    initializer: str = "lecun"
    """The layers' initialiser (:data:`INITS`): only the initial parameters depend on it."""
    dtype: Any = None
    """Compute dtype of the layers (e.g. ``jnp.bfloat16``); parameters stay float32 and the output is
    cast back to float32 before ``output_activation``. ``None``: float32 throughout."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        widths = (*self.hidden, self.out_dim)
        for i, features in enumerate(widths):
            kernel, bias = layer_init(self.initializer, x.shape[-1])
            x = nn.Dense(features, kernel_init=kernel, bias_init=bias, dtype=self.dtype)(x)
            if i < len(widths) - 1:
                x = self.activation(x)
        if self.dtype is not None:
            x = x.astype(jnp.float32)
        if self.output_activation is not None:
            x = self.output_activation(x)
        return x


def concat(obs: jax.Array, act: jax.Array) -> jax.Array:
    """``[..., obs_dim]`` and ``[..., act_dim]`` -> ``[..., obs_dim + act_dim]``."""
    return jnp.concatenate([obs, act], axis=-1)
