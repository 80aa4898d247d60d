"""The networks' layer initialisers (``--sac-init``, ``--reward-init``): flax's default, B-Pref's SAC
(orthogonal weights, zero biases) and PyTorch's ``nn.Linear`` default (B-Pref's reward model)."""

from __future__ import annotations

import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from varp_jax import reward_model as rm
from varp_jax import sac
from varp_jax.config import RunConfig
from varp_jax.networks import INITS, MLP

pytestmark = pytest.mark.unit


class _PlainMLP(nn.Module):
    """The MLP as it was before it took an initialiser: flax Dense layers at their defaults."""

    @nn.compact
    def __call__(self, x):
        for h in (64, 64):
            x = nn.relu(nn.Dense(h)(x))
        return nn.Dense(3)(x)


def _kernels(params):
    return [params["params"][n]["kernel"] for n in sorted(params["params"])]


def _biases(params):
    return [params["params"][n]["bias"] for n in sorted(params["params"])]


def test_the_default_draws_what_flax_dense_draws():
    x, key = jnp.zeros((1, 10)), jax.random.PRNGKey(3)
    ours = MLP((64, 64), 3).init(key, x)
    plain = _PlainMLP().init(key, x)
    assert jax.tree.structure(ours) == jax.tree.structure(plain)
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(plain), strict=True):
        np.testing.assert_array_equal(a, b)


def test_torch_init_is_uniform_in_one_over_sqrt_fan_in_for_weights_and_biases():
    fan_in = 300
    params = MLP((512,), 512, initializer="torch").init(jax.random.PRNGKey(0), jnp.zeros((1, fan_in)))
    (w0, w1), (b0, b1) = _kernels(params), _biases(params)
    for w, b, n in ((w0, b0, fan_in), (w1, b1, 512)):
        bound = 1 / np.sqrt(n)
        assert float(jnp.max(jnp.abs(w))) <= bound and float(jnp.max(jnp.abs(b))) <= bound
        # uniform in [-bound, bound]: std bound / sqrt(3); the largest draw near the bound
        assert float(jnp.std(w)) == pytest.approx(bound / np.sqrt(3), rel=0.02)
        assert float(jnp.max(jnp.abs(w))) > 0.99 * bound
        assert float(jnp.std(b)) == pytest.approx(bound / np.sqrt(3), rel=0.15)


def test_orthogonal_init_has_orthonormal_weights_and_zero_biases():
    params = MLP((256, 256), 4, initializer="orthogonal").init(jax.random.PRNGKey(1), jnp.zeros((1, 24)))
    w_in, w_mid, w_out = _kernels(params)
    np.testing.assert_allclose(w_in @ w_in.T, np.eye(24), atol=1e-5)  # [24, 256]: orthonormal rows
    np.testing.assert_allclose(w_mid.T @ w_mid, np.eye(256), atol=1e-5)
    np.testing.assert_allclose(w_out.T @ w_out, np.eye(4), atol=1e-5)  # [256, 4]: orthonormal columns
    assert all(float(jnp.max(jnp.abs(b))) == 0.0 for b in _biases(params))


def test_sac_and_the_reward_ensemble_draw_with_their_configs_initialiser():
    cfg = sac.SACConfig(hidden=(32, 32), init="orthogonal")
    st = sac.init(jax.random.PRNGKey(0), 5, 2, cfg)
    actor_w = st.actor_params["params"]["MLP_0"]["Dense_1"]["kernel"]
    np.testing.assert_allclose(actor_w.T @ actor_w, np.eye(32), atol=1e-5)
    critic_w = st.critic_params["params"]["VmapMLP_0"]["Dense_1"]["kernel"]  # [2, 32, 32]: two critics
    for q in critic_w:
        np.testing.assert_allclose(q.T @ q, np.eye(32), atol=1e-5)
    assert not np.allclose(critic_w[0], critic_w[1])
    # the same key at the default draws other parameters; acting and updating take either
    lecun = sac.init(jax.random.PRNGKey(0), 5, 2, dataclasses.replace(cfg, init="lecun"))
    assert not np.allclose(lecun.actor_params["params"]["MLP_0"]["Dense_1"]["kernel"], actor_w)
    with pytest.raises(ValueError, match="init must be one of"):
        sac.SACConfig(init="xavier")

    rcfg = rm.RewardConfig(hidden=(16, 16), init="torch")
    state = rm.init(jax.random.PRNGKey(0), 5, 2, rcfg)
    b0 = state.params["params"]["Dense_0"]["bias"]  # [E, 16]: a member each
    assert b0.shape == (3, 16) and float(jnp.max(jnp.abs(b0))) <= 1 / np.sqrt(7)
    assert float(jnp.min(jnp.abs(b0))) > 0 and not np.allclose(b0[0], b0[1])
    plain = rm.init(jax.random.PRNGKey(0), 5, 2, dataclasses.replace(rcfg, init="lecun"))
    assert float(jnp.max(jnp.abs(plain.params["params"]["Dense_0"]["bias"]))) == 0.0
    with pytest.raises(ValueError, match="invalid choice 'xavier' for RewardConfig.init"):
        rm.RewardConfig(init="xavier")
    assert set(INITS) == {"lecun", "orthogonal", "torch"}


def test_run_config_sets_both_initialisers(tmp_path):
    from varp_jax.train import resolve

    r = resolve(RunConfig(task="cheetah", method="pebble", small=True, sac_init="orthogonal",
                          reward_init="torch", out=str(tmp_path / "a")))
    assert r.sac.init == "orthogonal" and r.reward.init == "torch"
    default = resolve(RunConfig(task="cheetah", method="pebble", small=True, out=str(tmp_path / "b")))
    assert default.sac.init == "lecun" and default.reward.init == "lecun"
    # bfloat16 layers keep the initialiser: the factory builds torch-initialised members
    bf = resolve(RunConfig(task="cheetah", method="pebble", small=True, reward_dtype="bfloat16",
                           reward_init="torch", out=str(tmp_path / "c")))
    assert bf.reward.net().initializer == "torch" and bf.reward.net().dtype == jnp.bfloat16
    with pytest.raises(ValueError, match="invalid choice 'xavier'"):
        RunConfig(sac_init="xavier")
    from varp_jax.launch import train as launch_train

    with pytest.raises(ValueError, match="reward_init='torch' applies to the built-in reward MLP"):
        launch_train(RunConfig(task="cheetah", method="pebble", small=True, reward_init="torch",
                               out=str(tmp_path / "d")), reward_net=functools.partial(rm.make_net, (8,)))
    assert not (tmp_path / "d").exists()
