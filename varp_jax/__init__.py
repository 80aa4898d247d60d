"""varp-jax: VARP (trajectory sketches + agent-regularised preferences) in JAX/Flax."""

__version__ = "0.1.0"
