"""Several seeds in one process: vmapped learners equal separate ones; ``--seeds`` writes a run per seed."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np

from varp_jax import sac
from varp_jax.config import RunConfig
from varp_jax.train import _stack, _unstack, _update_many_seeds


def _data(key, n=256, d=5, a=2):
    k = jax.random.split(key, 4)
    act = jax.random.uniform(k[1], (n, a), minval=-1)
    return sac.ReplayData(obs=jax.random.normal(k[0], (n, d)), act=act,
                          reward=jax.random.normal(k[2], (n,)), next_obs=jax.random.normal(k[3], (n, d)),
                          terminated=jnp.zeros((n,)), size=jnp.asarray(n, jnp.int32))


def test_vmapped_update_equals_per_seed_updates():
    cfg = sac.SACConfig(hidden=(16, 16), batch_size=32)
    keys = jax.random.split(jax.random.PRNGKey(0), 6)
    states = [sac.init(keys[i], 5, 2, cfg) for i in range(2)]
    datas = [_data(keys[2 + i]) for i in range(2)]
    upd_keys = [keys[4], keys[5]]
    singles = []
    for st, dt, k in zip(states, datas, upd_keys, strict=True):
        st2, m = sac.update_many(jax.tree.map(jnp.copy, st), dt, k, cfg, 7)
        singles.append((st2, m))
    stacked, ms = _update_many_seeds(_stack(states), _stack(datas), jnp.stack(upd_keys), cfg, 7)
    for (st2, m), sv, mv in zip(singles, _unstack(stacked, 2), _unstack(ms, 2), strict=True):
        for x, y in zip(jax.tree.leaves(st2), jax.tree.leaves(sv), strict=True):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=2e-4, atol=2e-5)
        np.testing.assert_allclose(float(m.critic_loss), float(mv.critic_loss), rtol=2e-4)
    # the two seeds really are different learners
    a, b = _unstack(stacked, 2)
    assert not np.allclose(np.asarray(jax.tree.leaves(a.actor_params)[0]),
                           np.asarray(jax.tree.leaves(b.actor_params)[0]))


def test_seeds_flag_writes_one_run_per_seed(tmp_path):
    from experiments.run import main

    out = tmp_path / "ms"
    cfg = RunConfig(task="cheetah", method="pebble", small=True, steps=2000, seeds="3,4", out=str(out),
                    progress=False, eval_episodes=1, checkpoint_every=2000, eval_every=2000, compile_cache="")
    summaries = main(cfg)
    assert len(summaries) == 2
    for s in (3, 4):
        run = out / f"s{s}"
        conf = json.loads((run / "config.json").read_text())
        assert conf["run"]["seed"] == s and conf["run"]["seeds"] is None
        rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
        assert rows[-1]["step"] == 2000
        assert (run / "checkpoints" / "LATEST").exists() and (run / "labels.jsonl").exists()
    r3, r4 = (json.loads((out / f"s{s}" / "summary.json").read_text()) for s in (3, 4))
    assert r3["episode_return"] != r4["episode_return"], "two seeds gave identical episodes"


_SHARDED = r'''
import os, sys
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
import jax, jax.numpy as jnp, numpy as np
sys.path.insert(0, os.getcwd())
from tests.test_multiseed import _data
from varp_jax import sac
from varp_jax.train import _stack, _unstack, _update_many_seeds, seed_sharding
assert jax.device_count() == 4
cfg = sac.SACConfig(hidden=(16, 16), batch_size=32)
keys = jax.random.split(jax.random.PRNGKey(1), 12)
states = _stack([sac.init(keys[i], 5, 2, cfg) for i in range(4)])
data = _stack([_data(keys[4 + i]) for i in range(4)])
ukeys = jnp.stack(list(keys[8:12]))
ref, _ = _update_many_seeds(jax.tree.map(jnp.copy, states), data, ukeys, cfg, 5)
sh = seed_sharding(4)
assert sh is not None and sh.mesh.shape["seed"] == 4
out, _ = _update_many_seeds(*jax.device_put((states, data, ukeys), sh), cfg, 5)
leaf = jax.tree.leaves(out.actor_params)[0]
assert len(leaf.sharding.device_set) == 4, leaf.sharding
for x, y in zip(jax.tree.leaves(ref), jax.tree.leaves(out)):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-5)
assert seed_sharding(3).mesh.shape["seed"] == 3 and seed_sharding(2).mesh.shape["seed"] == 2
print("OK sharded", len(leaf.sharding.device_set))
'''


def test_seed_axis_sharded_over_four_host_devices():
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-c", _SHARDED], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "OK sharded 4" in res.stdout


def test_seeds_run_end_to_end_on_four_host_devices(tmp_path):
    """``--seeds`` on 4 CPU devices: the fused SAC call runs with the seed axis sharded 4 ways, and
    no program of the run holds a collective (seeds are independent; the XLA CPU client's in-process
    all-reduce deadlocked CI, on 2 cores with 4 devices, when unstacking indexed the sharded result)."""
    import os
    import subprocess
    import sys

    dump = tmp_path / "hlo"

    code = (
        "import os, sys, json\n"
        f"os.environ['XLA_FLAGS'] = '--xla_force_host_platform_device_count=4 --xla_dump_to={dump}'\n"
        "import jax\n"
        "import varp_jax.train as T\n"
        "seen = []\n"
        "orig = T._update_many_seeds\n"
        "def spy(states, data, keys, cfg, k):\n"
        "    seen.append(len(jax.tree.leaves(states.actor_params)[0].sharding.device_set))\n"
        "    return orig(states, data, keys, cfg, k)\n"
        "T._update_many_seeds = spy\n"
        "from experiments.run import main\n"
        "from varp_jax.config import RunConfig\n"
        f"out = {str(tmp_path / 'sh')!r}\n"
        "main(RunConfig(task='cheetah', method='sac', small=True, steps=1000, seeds='0,1,2,3', out=out,\n"
        "               progress=False, eval_episodes=1, eval_every=1000, checkpoint_every=1000,\n"
        "               num_envs=1, compile_cache=''))\n"
        "assert seen and set(seen) == {4}, seen\n"
        "print('OK', len(seen))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600,
                         cwd=os.getcwd())
    assert res.returncode == 0, res.stderr[-3000:]
    assert "OK" in res.stdout
    for s in range(4):
        assert (tmp_path / "sh" / f"s{s}" / "summary.json").exists()
    texts = [p.read_text() for p in dump.glob("*after_optimizations.txt")]
    assert any("_update_many_seeds" in t for t in texts)  # the dump holds the run's programs
    coll = [p.name for p in dump.glob("*after_optimizations.txt")
            if any(op in p.read_text() for op in (" all-reduce(", " all-gather(", " collective-permute("))]
    assert not coll, coll


def test_update_seeds_from_own_buffers_equals_per_seed_updates():
    """The single-device path: each seed samples from its own buffer (sizes differ), no stacking."""
    from varp_jax.train import _update_seeds

    cfg = sac.SACConfig(hidden=(16, 16), batch_size=32)
    keys = jax.random.split(jax.random.PRNGKey(2), 9)
    states = [sac.init(keys[i], 5, 2, cfg) for i in range(3)]
    datas = [_data(keys[3 + i], n=n) for i, n in enumerate((256, 100, 300))]
    upd = [keys[6], keys[7], keys[8]]
    singles = [sac.update_many(jax.tree.map(jnp.copy, st), dt, k, cfg, 6)
               for st, dt, k in zip(states, datas, upd, strict=True)]
    out, m = _update_seeds([jax.tree.map(jnp.copy, st) for st in states], datas, jnp.stack(upd), cfg, 6)
    assert len(out) == 3 and m.critic_loss.shape == (3,)
    for (st2, m1), sv, mv in zip(singles, out, _unstack(m, 3), strict=True):
        for x, y in zip(jax.tree.leaves(st2), jax.tree.leaves(sv), strict=True):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=2e-4, atol=2e-5)
        np.testing.assert_allclose(float(m1.critic_loss), float(mv.critic_loss), rtol=2e-4)
    # seed 1 samples rows < 100 of its own buffer: poisoning the rows above changes nothing
    bad = datas[1]._replace(obs=datas[1].obs.at[100:].set(1e6), next_obs=datas[1].next_obs.at[100:].set(1e6))
    again, _ = _update_seeds([jax.tree.map(jnp.copy, st) for st in states], [datas[0], bad, datas[2]],
                             jnp.stack(upd), cfg, 6)
    for x, y in zip(jax.tree.leaves(again[1]), jax.tree.leaves(out[1]), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)


def test_act_for_several_seeds_equals_each_seed_alone():
    from varp_jax.train import _act_and_split, _act_and_split_seeds

    cfg = sac.SACConfig(hidden=(16, 16))
    keys = jax.random.split(jax.random.PRNGKey(5), 6)
    states = [sac.init(keys[i], 5, 2, cfg) for i in range(3)]
    obs = np.asarray(jax.random.normal(keys[3], (3, 4, 5)))
    act, new = _act_and_split_seeds([s.actor_params for s in states], jnp.asarray(obs),
                                    [keys[4], keys[5], keys[0]], states[0].actor_spec)
    assert act.shape == (3, 4, 2)
    for i, k in enumerate([keys[4], keys[5], keys[0]]):
        a1, k1 = _act_and_split(states[i], jnp.asarray(obs[i]), k)
        np.testing.assert_allclose(np.asarray(act[i]), np.asarray(a1), rtol=1e-6, atol=1e-7)
        np.testing.assert_array_equal(np.asarray(new[i]), np.asarray(k1))
