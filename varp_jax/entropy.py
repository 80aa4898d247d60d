"""PEBBLE unsupervised pre-training: k-NN state-entropy intrinsic reward with running-std scaling.

``r_int(s) = ||s - s^{(k)}||_2`` where ``s^{(k)}`` is the k-th nearest neighbour of ``s`` among a
larger set of states (B-Pref ``compute_state_entropy``: ``topk(k+1, smallest)[:, -1]``, i.e. the
zero self-distance counts as the 0-th neighbour when ``batch`` is drawn from ``full``). PEBBLE then
divides by the running std of the intrinsic reward.
"""

from __future__ import annotations

from functools import partial

import flax.struct
import jax
import jax.numpy as jnp


@partial(jax.jit, static_argnames=("k", "chunk"))
def knn_distance(batch: jax.Array, full: jax.Array, k: int = 5, chunk: int = 4096) -> jax.Array:
    """``[B,d]``, ``[N,d]`` -> ``[B]``: the ``(k+1)``-th smallest distance from each batch row to
    ``full`` (index ``k`` of the sorted distances, so a batch row present in ``full`` skips itself).

    ``full`` is scanned in chunks of ``chunk`` rows keeping a running top-(k+1), so memory is
    ``O(B * (chunk + k))``. Requires ``N >= k + 1``.
    """
    n, d = full.shape
    nc = -(-n // chunk)
    padded = jnp.pad(full, ((0, nc * chunk - n), (0, 0))).reshape(nc, chunk, d)
    valid = (jnp.arange(nc * chunk) < n).reshape(nc, chunk)
    b2 = jnp.sum(batch * batch, axis=-1, keepdims=True)

    def body(best, xs):
        f, v = xs
        d2 = b2 - 2.0 * batch @ f.T + jnp.sum(f * f, axis=-1)[None]
        d2 = jnp.where(v[None], jnp.maximum(d2, 0.0), jnp.inf)
        neg, _ = jax.lax.top_k(-jnp.concatenate([best, d2], axis=1), k + 1)
        return -neg, None

    init = jnp.full((batch.shape[0], k + 1), jnp.inf, batch.dtype)
    best, _ = jax.lax.scan(body, init, (padded, valid))
    return jnp.sqrt(best[:, k])


@flax.struct.dataclass
class RunningMeanStd:
    """Running mean/variance (parallel-update formula, initial count ``1e-4`` as in PEBBLE)."""

    mean: jax.Array
    var: jax.Array
    count: jax.Array

    @classmethod
    def create(cls) -> RunningMeanStd:
        return cls(jnp.zeros(()), jnp.ones(()), jnp.asarray(1e-4))

    def update(self, x: jax.Array) -> RunningMeanStd:
        bm, bv, bn = jnp.mean(x), jnp.var(x), x.size
        delta, tot = bm - self.mean, self.count + bn
        m2 = self.var * self.count + bv * bn + delta**2 * self.count * bn / tot
        return RunningMeanStd(self.mean + delta * bn / tot, m2 / tot, tot)

    @property
    def std(self) -> jax.Array:
        return jnp.sqrt(self.var)


@partial(jax.jit, static_argnames=("k", "chunk"))
def intrinsic_reward(stats: RunningMeanStd, batch: jax.Array, full: jax.Array, k: int = 5,
                     chunk: int = 4096) -> tuple[jax.Array, RunningMeanStd]:
    """PEBBLE's normalised state-entropy reward ``[B]`` and the updated running statistics."""
    r = knn_distance(batch, full, k=k, chunk=chunk)
    stats = stats.update(r)
    return r / jnp.maximum(stats.std, 1e-8), stats
