"""The MJX backend: environments against dm_control, and the jitted loop end to end (CPU JAX, tiny).

The one-step test copies dm_control states (after a random number of random steps, so some are in
contact with the floor) into MJX and compares the next observation and reward.
"""

from __future__ import annotations

# before mujoco: importing varp_jax.envs picks a headless GL backend (mujoco fixes it on import)
import varp_jax.envs  # isort: skip # noqa: F401

import dataclasses
import functools
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from experiments import run as run_cli
from varp_jax.config import RunConfig
from varp_jax.mjx import buffers as mjx_buffers
from varp_jax.mjx import chunks as mjx_chunks
from varp_jax.mjx import loop as mjx_loop
from varp_jax.mjx.envs import dm_control_states, make_mjx_task, set_state
from varp_jax.train import loop as cpu_loop

pytestmark = pytest.mark.heavy  # MJX, --seeds and subprocess runs: scripts/test.sh runs these beside the rest

OBS_TOL = 1e-3  # float32 MJX vs float64 MuJoCo after one control step (measured: ~1.2e-5)
REWARD_TOL = 1e-4


@functools.partial(jax.jit, static_argnums=(0, 2))
def _reset(task, key: jax.Array, n: int):
    """``task.reset(key, n)``, compiled once per (task, n) in this process: the tests below share
    their cheetah resets (4 and 8 environments of one task; each compile of its 200 settling steps
    takes ~20 s on 2 cores)."""
    return task.reset(key, n)


def _cpu_states(domain: str, task: str, n: int):
    """One control step from ``n`` dm_control states (0-79 random actions from a reset, seed 0)."""
    s = dm_control_states(domain, task, n)
    return s.qpos, s.qvel, s.obs, s.acts[:, 0], s.next_obs[:, 0], s.rewards[:, 0]


@pytest.mark.parametrize("name", ["walker", "cheetah"])
def test_one_step_matches_dm_control(name):
    task = make_mjx_task(name)
    domain, tk = task.name.split("-")
    qpos, qvel, obs, acts, next_obs, rewards = _cpu_states(domain, tk, 6)
    st = set_state(task, qpos, qvel)
    assert np.abs(np.asarray(st.obs) - obs).max() < OBS_TOL
    _, out = jax.jit(task.step)(st, jnp.asarray(acts, jnp.float32), jax.random.key(0))
    assert out.next_obs.shape == (6, task.obs_dim) == next_obs.shape
    assert np.abs(np.asarray(out.next_obs) - next_obs).max() < OBS_TOL
    assert np.abs(np.asarray(out.reward) - rewards).max() < REWARD_TOL
    assert rewards.std() > 0  # the states differ: the comparison is not of six copies of one number


def test_too_few_solver_iterations_are_visible():
    """The cap on solver iterations matters (it is why the default is 10, not 4): with one
    iteration a walker state in contact drifts from dm_control's."""
    qpos, qvel, _, acts, next_obs, _ = _cpu_states("walker", "walk", 6)
    task = make_mjx_task("walker", solver_iterations=1, ls_iterations=1)
    _, out = jax.jit(task.step)(
        set_state(task, qpos, qvel), jnp.asarray(acts, jnp.float32), jax.random.key(0)
    )
    assert np.abs(np.asarray(out.next_obs) - next_obs).max() > OBS_TOL


def test_com_velocity_equals_mujoco_sensor():
    task = make_mjx_task("walker")
    m = task.mj_model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(1)
    d.qpos[:] = rng.uniform(-0.3, 0.3, m.nq)
    d.qvel[:] = rng.normal(size=m.nv)
    mujoco.mj_forward(m, d)
    st = set_state(task, d.qpos[None], d.qvel[None])
    v = jax.vmap(task._com_velocity)(st.data)[0]
    np.testing.assert_allclose(np.asarray(v), d.sensordata[:3], atol=1e-4)


def test_reset_distributions():
    walker = make_mjx_task("walker")
    st = jax.jit(walker.reset, static_argnums=1)(jax.random.key(0), 256)
    q = np.asarray(st.data.qpos)
    m = walker.mj_model
    rooty = q[:, m.jnt_qposadr[2]]
    assert rooty.min() < -2.5 and rooty.max() > 2.5  # unlimited hinge: uniform in [-pi, pi]
    for j in np.flatnonzero(m.jnt_limited):
        lo, hi = m.jnt_range[j]
        v = q[:, m.jnt_qposadr[j]]
        assert lo - 1e-6 <= v.min() and v.max() <= hi + 1e-6 and v.std() > 0.1 * (hi - lo)
    assert np.all(q[:, 0] == 0) and np.all(q[:, 1] == 0)  # slide joints are not randomised
    cheetah = make_mjx_task("cheetah", action_repeat=250)  # the reset does not depend on the repeat
    st = _reset(cheetah, jax.random.key(0), 4)
    assert np.all(np.asarray(st.data.time) == 0)  # after the 200 settling steps, as dm_control
    assert np.abs(np.asarray(st.data.qvel)).max() < 5.0
    assert len({tuple(np.round(x, 4)) for x in np.asarray(st.obs)}) == 4


def test_time_limit_resets_the_batch():
    task = make_mjx_task("cheetah", action_repeat=250)  # 4 control steps per episode
    assert task.max_episode_steps == 4
    st = _reset(task, jax.random.key(0), 4)
    step = jax.jit(task.step)
    for i in range(4):
        st, out = step(st, jnp.zeros((4, task.act_dim)), jax.random.key(i + 1))
        assert out.truncated.tolist() == [i == 3] * 4
    assert st.t.tolist() == [0, 0, 0, 0]
    assert not np.allclose(np.asarray(st.obs), np.asarray(out.next_obs))  # next_obs is the last state


def test_stagger_offsets_spread_the_episode_ends():
    """Staggered, the episode ends of B environments cover the T control steps of an episode evenly
    (aligned, all B end at one step), and a chunk needs at most ceil(B * K / T) fresh states."""
    from varp_jax.mjx.envs import max_resets, stagger_offsets

    assert stagger_offsets(4, 1000).tolist() == [0, 250, 500, 750]
    for B, T, K in ((512, 1000, 50), (4, 1000, 50), (2048, 1000, 50), (8, 4, 2)):
        o = stagger_offsets(B, T)
        ends = np.bincount((T - o) % T, minlength=T)  # control step (mod T) each env's episodes end at
        assert ends.sum() == B and ends.max() - ends.min() <= 1  # every step ends B/T of them, rounded
        per_chunk = ends.reshape(-1, K).sum(1)
        assert per_chunk.max() - per_chunk.min() <= 1
        assert max_resets(o, K, T) == -(-B * K // T) >= per_chunk.max()
    assert max_resets(np.zeros(512, np.int32), 50, 1000) == 512  # aligned: the whole batch at once
    with pytest.raises(ValueError, match="divide"):
        max_resets(stagger_offsets(8, 1000), 30, 1000)


def test_staggered_step_resets_only_the_environments_at_their_time_limit():
    """8 cheetahs, 4 control steps per episode, started at steps 0, 0, 1, 1, 2, 2, 3, 3: at every
    control step two of them reach the time limit and continue from the fresh states drawn for
    their chunk (the top ``max_resets`` by control step), the others go on from where they were."""
    from varp_jax.mjx.envs import max_resets, stagger_offsets

    task = make_mjx_task("cheetah", action_repeat=250)
    T, B, K = task.max_episode_steps, 8, 2
    o = stagger_offsets(B, T)
    R = max_resets(o, K, T)
    st = _reset(task, jax.random.key(0), B)._replace(t=jnp.asarray(o))
    step = jax.jit(task.step_staggered)
    fresh_reset = functools.partial(_reset, task)
    ended = []
    for i in range(2 * T):
        if i % K == 0:
            sel = jax.lax.top_k(st.t, R)[1]
            fresh = fresh_reset(jax.random.key(100 + i), R)
        prev = st
        st, out = step(st, jnp.zeros((B, task.act_dim)), fresh, sel)
        done = np.asarray(out.truncated)
        ended.append(np.flatnonzero(done).tolist())
        np.testing.assert_array_equal(np.asarray(st.t), np.where(done, 0, np.asarray(prev.t) + 1))
        obs, nxt = np.asarray(st.obs), np.asarray(out.next_obs)
        slot = {int(e): k for k, e in enumerate(np.asarray(sel))}
        for e in range(B):
            want = np.asarray(fresh.obs)[slot[e]] if done[e] else nxt[e]
            np.testing.assert_array_equal(obs[e], want)
    assert [len(x) for x in ended] == [2] * (2 * T)
    assert sorted(sum(ended[:T], [])) == list(range(B))  # each env once per episode length
    assert ended[:T] == ended[T:]


@pytest.mark.unit
def test_task_defaults_are_a_runs_solver_settings():
    """A bare task (what bench_mjx and library users build) steps the physics a run steps: before
    12-19 its defaults were 4 Newton / 8 line-search iterations, a run's 10 / 20. (The constants are
    derived from RunConfig's fields, so the comparison that can fail is the built model's ``opt``.)"""
    from varp_jax.mjx.envs import LS_ITERATIONS, SOLVER_ITERATIONS

    opt = make_mjx_task("walker").mj_model.opt
    assert (opt.iterations, opt.ls_iterations) == (SOLVER_ITERATIONS, LS_ITERATIONS) == (10, 8)
    with pytest.raises(ValueError, match="at least 1"):
        make_mjx_task("walker", ls_iterations=0)


@pytest.mark.unit
def test_one_task_per_settings_in_a_process():
    """The task is the device programs' static argument (hashed by identity): the same settings, by
    alias or full name, give the same object, so its programs compile once a process; other settings
    give another task with its own model options."""
    a = make_mjx_task("walker")
    assert make_mjx_task("walker-walk", 1, 10, 8) is a
    b = make_mjx_task("walker", solver_iterations=3)
    assert b is not a and b.mj_model.opt.iterations == 3 and a.mj_model.opt.iterations == 10
    c = make_mjx_task("walker", action_repeat=2)
    assert c is not a and c.max_episode_steps == 500 and a.max_episode_steps == 1000


@pytest.mark.unit
def test_unknown_task_is_refused():
    with pytest.raises(ValueError, match="MJX backend has"):
        make_mjx_task("hopper-hop")
    with pytest.raises(SystemExit, match="mjx"):
        run_cli.check(RunConfig(task="soccer", backend="mjx"))


def _cfg(out: Path, **kw) -> RunConfig:
    """The tests' MJX run. Tests that only build a trainer keep its ``steps`` (the ring's capacity, a
    static argument of ``init_carry``), so they reuse the carry program the shared run compiled."""
    base = dict(
        task="cheetah",
        method="varp",
        labeller="scripted",
        backend="mjx",
        small=True,
        steps=6000,
        num_envs=4,
        num_interact=1000,
        out=str(out),
        eval_episodes=2,
        log_every=2000,
        progress=False,
        compile_cache="",
    )
    base.update(kw)
    return RunConfig(**base)


def record_sessions(mp: pytest.MonkeyPatch) -> dict:
    """Spy on MJX trainers (per run directory): the call-end step each stored episode arrived at and
    its length, and each feedback session's step and its new pairs' episode ids."""
    log: dict = {}
    real_pull, real_in = mjx_loop.MJXTrainer.pull_episodes, mjx_loop.MJXTrainer.session_inputs

    def mine(t) -> dict:  # by run directory name ("s0"), and by "<variant>/s0" for a group's runs
        d = log.setdefault(f"{t.out.parent.name}/{t.out.name}", {"arrived": {}, "length": {}, "sessions": []})
        log.setdefault(t.out.name, d)  # a group's runs share a short name: the first run keeps it
        return d

    def pull(self) -> None:
        n0 = self.store.first_id + len(self.store)
        real_pull(self)
        for e in range(n0, self.store.first_id + len(self.store)):
            mine(self)["arrived"][e] = self.step
            mine(self)["length"][e] = len(self.store.get(e).true_rewards)

    def inputs(self):  # a session's first half (alone and in a group): the pairs it labels
        before = len(self.prefs)
        out = real_in(self)
        keys, pairs = self.prefs._keys, self.prefs.pairs
        eps = [(keys[pairs["seg_a"][i]][0], keys[pairs["seg_b"][i]][0])
               for i in range(before, len(self.prefs))]
        mine(self)["sessions"].append((self.step, eps))
        return out

    mp.setattr(mjx_loop.MJXTrainer, "pull_episodes", pull)
    mp.setattr(mjx_loop.MJXTrainer, "session_inputs", inputs)
    return log


@pytest.fixture(scope="module")
def mjx_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str, int, dict]:
    """One uninterrupted 6000-step MJX VARP run, staggered (its directory, what it printed, the size of
    the loop's jit cache before it, and :func:`record_sessions`' log), shared by the tests below
    (they copy it before changing it)."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("mjx") / "run"
    compiled = mjx_chunks._run_chunks._cache_size()
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed), pytest.MonkeyPatch.context() as mp:
        log = record_sessions(mp)
        run_cli.main(_cfg(out))
    return out, printed.getvalue(), compiled, log["run"]


def test_staggered_sessions_see_episodes_that_ended_since_the_last_one(mjx_run):
    """4 staggered environments start at control steps 0, 250, 500, 750: their whole episodes end at
    control steps 1000, 1250, 1500 (env steps 4000, 5000, 6000), one per feedback session
    (--num-interact 1000), and every session after the first pairs the episode that ended since the
    one before. Only whole episodes are stored (the first episodes cut short are not)."""
    log = mjx_run[3]
    assert sorted(log["arrived"].values()) == [4000, 5000, 6000]
    assert set(log["length"].values()) == {1000}
    steps = [s for s, _ in log["sessions"]]
    assert steps == [5000, 6000]
    for (prev, _), (step, eps) in zip(log["sessions"], log["sessions"][1:], strict=False):
        new = {e for e, at in log["arrived"].items() if prev < at <= step}
        assert new and any(a in new or b in new for a, b in eps), (step, new, eps)
        assert all(log["arrived"][a] <= step and log["arrived"][b] <= step for a, b in eps)


def test_mjx_run_end_to_end_and_resume(mjx_run, tmp_path):
    """A preference run on the jitted loop: feedback sessions happen, the learned reward is trained,
    metrics/eval/checkpoints land in the usual run directory, and --resume continues it (with more
    --steps: the ring keeps its capacity)."""
    import shutil

    src, printed, compiled, _ = mjx_run
    assert "backend: MJX" in printed and "first MJX device call done in" in printed
    out = tmp_path / "run"
    shutil.copytree(src, out)
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["step"] == 6000 and rows[-1]["episodes"] == 3  # whole episodes
    assert (out / "checkpoints" / "LATEST").exists()
    run_cli.main(_cfg(out, steps=8000, resume=True))
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in rows]
    assert steps == sorted(steps) and steps[-1] == 8000
    last = rows[-1]
    assert last["episodes"] == 5  # env 1's at 7000, env 0's second at 8000
    assert last["labels_used"] > 0 and last["queries"] == 32  # 4 sessions of 8
    assert np.isfinite(last["sac_critic_loss"]) and last["sac_critic_loss"] > 0
    assert "time_device_loop" in last
    evals = [json.loads(x) for x in (out / "eval.jsonl").read_text().splitlines()]
    assert evals[-1]["step"] == 8000 and np.isfinite(evals[-1]["eval_return"])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 8000 and summary["resumed_at"] == 6000 and summary["steps_per_s"] > 0
    assert summary["wall_s_total"] > summary["wall_s"] > 0  # the first process's loop seconds included
    firsts = [e for e in map(json.loads, (out / "events.jsonl").read_text().splitlines())
              if e["event"] == "first_device_call"]
    assert [e["step"] > 0 and e["seconds"] > 0 for e in firsts] == [True, True]  # each process's first call
    # the entropy and learned-reward phases, and the resumed run, use one compiled loop
    assert mjx_chunks._run_chunks._cache_size() - compiled <= 1


def _rows(out: Path, name: str) -> list[dict]:
    """``name``.jsonl without its timing columns (the only ones two equal runs may differ in)."""
    rows = [json.loads(x) for x in (out / f"{name}.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if not k.startswith("time") and k != "steps_per_s"} for r in rows]


def _final(o: Path, step: int) -> tuple[dict, list]:
    """The host state and the arrays of the checkpoint at ``step``."""
    import pickle

    import orbax.checkpoint as ocp

    d = o / "checkpoints" / f"step_{step:09d}"
    with open(d / "host.pkl", "rb") as f:
        host = pickle.load(f)
    arrays = ocp.StandardCheckpointer().restore((d / "jax").absolute())
    return host, jax.tree_util.tree_flatten_with_path(arrays)[0]


HOST_KEYS = ("store", "prefs", "schedule", "rng", "episodes", "step", "episodes_seen")


_REAL_STOP = cpu_loop.stop_if_asked


def _stop_at(monkeypatch, step: int) -> None:
    real_stop = _REAL_STOP

    def stop(learners: list, s) -> None:
        if learners[0].step >= step and s.signame is None:
            s.signame = "SIGINT"  # as GracefulStop records a Ctrl-C
        real_stop(learners, s)

    monkeypatch.setattr(cpu_loop, "stop_if_asked", stop)


def test_mjx_resume_mid_episode_equals_the_uninterrupted_run(mjx_run, tmp_path, monkeypatch):
    """Interrupted at step 3000 (750 control steps into env 0's episode, the others' at other steps)
    and resumed, a staggered MJX run logs exactly what the uninterrupted run logs and ends in the
    same state. This needs the constraint solver's warm start in the checkpoint: with qpos/qvel alone
    the runs part from the step after the resume (measured: eval returns differ from the next
    evaluation on)."""
    import pickle

    from varp_jax.run_io import RunInterrupted

    src = mjx_run[0]
    out = tmp_path / "run"
    _stop_at(monkeypatch, 3000)
    with pytest.raises(RunInterrupted):
        run_cli.main(_cfg(out))
    monkeypatch.undo()
    assert (out / "checkpoints" / "step_000003000").exists()
    run_cli.main(_cfg(out, resume=True))
    for name in ("eval", "metrics"):
        assert _rows(out, name) == _rows(src, name), name
    assert [r["step"] for r in _rows(out, "eval")] == [1000, 2000, 3000, 4000, 5000, 6000]
    (ha, ja), (hb, jb) = _final(src, 6000), _final(out, 6000)
    assert hb["env_fields"] == list(mjx_loop.ENV_FIELDS) and hb["stagger"] is True
    for k in HOST_KEYS:
        assert pickle.dumps(ha[k]) == pickle.dumps(hb[k]), k  # the 3 episodes with their paths, labels
    assert [p for p, _ in ja] == [p for p, _ in jb] and len(ja) > 20
    for (path, x), (_, y) in zip(ja, jb, strict=True):  # ring, SAC/reward params, env states, keys
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=jax.tree_util.keystr(path))
    with pytest.raises(ValueError, match="--mjx-stagger"):  # a staggered run resumes staggered
        run_cli.main(_cfg(out, steps=7000, resume=True, mjx_stagger=False))


def _ring(L: int, B: int, d: int, key: jax.Array) -> mjx_buffers.Ring:
    k = jax.random.split(key, 2)
    z = jnp.zeros((L, B))
    return mjx_buffers.Ring(jax.random.normal(k[0], (L, B, d)), jnp.zeros((L, B, 6)),
                         jax.random.normal(k[1], (L, B, d)), z, z, jnp.asarray(0, jnp.int32),
                         jnp.asarray(L, jnp.int32))


def test_entropy_relabel_in_blocks_equals_one_pass(monkeypatch):
    from varp_jax.entropy import knn_distance

    ring, key = _ring(64, 128, 24, jax.random.key(0)), jax.random.key(1)
    monkeypatch.setattr(mjx_chunks, "ENTROPY_BLOCK", 1000)  # does not divide the 8192 rows: a padded block
    got = jax.jit(mjx_chunks._entropy_relabel)(ring, key).reward
    data = mjx_buffers.ring_data(ring, True)
    idx = jax.random.randint(jax.random.split(key)[0], (10_000,), 0, data.size)
    full = data.next_obs[idx]
    want = knn_distance(data.next_obs, full, k=5) / jnp.std(knn_distance(full[:2048], full, k=5))
    np.testing.assert_allclose(np.asarray(got), np.asarray(want).reshape(64, 128), rtol=1e-6)


def test_entropy_relabel_of_a_partly_filled_ring_covers_the_filled_rows_only(monkeypatch):
    """20 of 64 time rows written (2,560 flat rows): those get the one-pass entropy; the blocks past
    them are not computed and keep their reward."""
    from varp_jax.entropy import knn_distance

    ring, key = _ring(64, 128, 24, jax.random.key(2)), jax.random.key(3)
    ring = ring._replace(filled=jnp.asarray(20, jnp.int32), ptr=jnp.asarray(20, jnp.int32),
                         reward=jnp.full((64, 128), -7.0))
    monkeypatch.setattr(mjx_chunks, "ENTROPY_BLOCK", 1000)  # 3 blocks cover the 2,560 rows
    got = np.asarray(jax.jit(mjx_chunks._entropy_relabel)(ring, key).reward).reshape(-1)
    data = mjx_buffers.ring_data(ring, True)
    idx = jax.random.randint(jax.random.split(key)[0], (10_000,), 0, data.size)
    full = data.next_obs[idx]
    want = knn_distance(data.next_obs[:2560], full, k=5) / jnp.std(knn_distance(full[:2048], full, k=5))
    np.testing.assert_allclose(got[:2560], np.asarray(want), rtol=1e-6)
    assert np.all(got[2560:3000] != -7.0) and np.all(got[3000:] == -7.0)


def test_entropy_relabel_memory_stays_small_at_1m_rows():
    """A 1M-row ring (1024 envs) must not need one [1M, 4096] distance tile (33 GB before blocking)."""
    shapes = jax.eval_shape(lambda: _ring(1_000_000 // 1024, 1024, 24, jax.random.key(0)))  # no allocation
    compiled = jax.jit(mjx_chunks._entropy_relabel).lower(shapes, jax.random.key(0)).compile()
    mem = compiled.memory_analysis()
    if mem is None:
        pytest.skip("this backend reports no memory analysis")
    assert mem.temp_size_in_bytes < 2e9, mem.temp_size_in_bytes


def test_checkpoint_without_env_fields_restores_qpos_qvel(tmp_path):
    """A checkpoint written before the warm start was saved (its host state has no ``env_fields``)
    restores into qpos/qvel only; the checkpoints after it hold every field of ``ENV_FIELDS``."""
    from varp_jax.train import resolve

    t = mjx_loop.MJXTrainer(resolve(_cfg(tmp_path / "run")))
    try:
        assert set(t.jax_state()["carry"].env) == {*mjx_loop.ENV_FIELDS, "t"}
        host = t.host_state()
        assert host["env_fields"] == list(mjx_loop.ENV_FIELDS)
        del host["env_fields"]
        old = t._restore_like(host)
        assert set(old["carry"].env) == {"qpos", "qvel", "t"}
        qpos = np.asarray(t.carry.env.data.qpos)
        assert np.any(np.asarray(t.carry.env.data.qacc_warmstart))  # cheetah's 200 settling steps
        t.load(old, host)
        np.testing.assert_array_equal(np.asarray(t.carry.env.data.qpos), qpos)
        assert not np.any(np.asarray(t.carry.env.data.qacc_warmstart))  # not in the checkpoint: zero
        assert t.host_state()["env_fields"] == list(mjx_loop.ENV_FIELDS)
    finally:
        t.close()


def test_host_evaluation_is_the_cpu_backends_and_device_evaluation_still_runs(tmp_path):
    """``--mjx-eval host`` (the default) evaluates an MJX run's policy exactly as the CPU backend
    evaluates the same parameters (its dm_control pool, seeds and deterministic actor); ``device``
    is an MJX rollout, whose returns differ (other initial states, float32 physics) but are finite."""
    from varp_jax.train import Trainer, resolve

    cfg = _cfg(tmp_path / "mjx", method="sac", labeller="auto", eval_episodes=3)
    t = mjx_loop.MJXTrainer(resolve(cfg))
    c = Trainer(resolve(_cfg(tmp_path / "cpu", method="sac", labeller="auto", eval_episodes=3,
                             backend="cpu")))
    try:
        # a policy that is not the initial one: the actor's weights, scaled
        params = jax.tree.map(lambda x: 3.0 * x, t.sac_state.actor_params)
        t.sac_state = t.sac_state.replace(actor_params=params)
        c.sac_state = c.sac_state.replace(actor_params=jax.tree.map(jnp.copy, params))
        first, second = t.evaluate(), t.evaluate()
        assert first != second  # the second evaluation starts new episodes (new seeds)
        want = c.evaluate()
        np.testing.assert_allclose(first["eval_return"], want["eval_return"], rtol=1e-5)
        np.testing.assert_allclose(second["eval_return"], c.evaluate()["eval_return"], rtol=1e-5)
        t.r = dataclasses.replace(t.r, run=dataclasses.replace(t.r.run, mjx_eval="device"))
        dev = t.evaluate()
        assert set(dev) == {"eval_return"} and np.isfinite(dev["eval_return"])
        assert dev["eval_return"] != first["eval_return"]
    finally:
        t.close()
        c.close()
    with pytest.raises(ValueError, match="--mjx-eval host"):
        resolve(dataclasses.replace(cfg, async_eval=True, mjx_eval="device"))


def test_async_evaluation_beside_the_device_loop_logs_the_same_rows(mjx_run, tmp_path):
    """``--async-eval`` on the MJX backend: each evaluation runs on the host while the device loop
    goes on, and eval.jsonl and metrics.jsonl hold what the synchronous run logged."""
    out = tmp_path / "run"
    run_cli.main(_cfg(out, async_eval=True))
    for name in ("eval", "metrics"):
        assert _rows(out, name) == _rows(mjx_run[0], name), name


VMAP_ATOL = 1e-6  # see test_vmapped_chunk_equals_the_lone_program
ENV_RTOL = 1e-5  # the same test's environments and buffers (a 2-core AMD EPYC: 1.2e-7 in cam_xpos)
STRUCTURE = ("step", "episodes", "queries", "labels_used")  # what a vmapped seed logs exactly as alone


@pytest.mark.slow
def test_mjx_seeds_vmapped(mjx_run, tmp_path, monkeypatch):
    """``--seeds 0,1`` on the MJX backend: one vmapped program for both seeds, one run directory
    each. Interrupted at step 3000 and resumed (both seeds checkpoint and resume together), seed 0
    logs the rows of the lone seed-0 run: the same steps, episodes, queries and labels, the same
    feedback sessions pairing the same episodes, evaluations at the same steps; its losses and
    returns are not compared: under vmap the SAC updates round differently in the last bits
    (test_vmapped_chunk_equals_the_lone_program), and the contact dynamics carry that into the
    trajectories within a few chunks. Seed 1 differs; --resume of the finished seeds adds nothing.
    Slow (``bash scripts/test.sh -m slow``): the vmapped program itself is compared with the lone one
    in CI, by ``test_vmapped_chunk_equals_the_lone_program``."""
    from varp_jax.run_io import RunInterrupted

    out = tmp_path / "seeds"
    _stop_at(monkeypatch, 3000)
    with pytest.raises(RunInterrupted):
        run_cli.main(_cfg(out, seeds="0,1"))
    monkeypatch.undo()
    assert (out / "s0" / "checkpoints" / "step_000003000").exists()
    assert (out / "s1" / "checkpoints" / "step_000003000").exists()
    compiled = mjx_chunks._run_chunks_seeds._cache_size()
    with pytest.MonkeyPatch.context() as mp:
        log = record_sessions(mp)
        summaries = run_cli.main(_cfg(out, seeds="0,1", resume=True))
    assert mjx_chunks._run_chunks_seeds._cache_size() - compiled <= 1
    assert [s["steps"] for s in summaries] == [6000, 6000]
    lone = _rows(mjx_run[0], "metrics")
    for name in ("eval", "metrics"):
        got, want = _rows(out / "s0", name), _rows(mjx_run[0], name)
        assert [sorted(r) for r in got] == [sorted(r) for r in want], name
        assert [{k: r[k] for k in STRUCTURE if k in r} for r in got] == \
            [{k: r[k] for k in STRUCTURE if k in r} for r in want], name
        assert all(np.isfinite(v) for r in got for v in r.values() if isinstance(v, float))
    assert lone[-1]["queries"] == 16
    assert log["s0"]["sessions"] == [x for x in mjx_run[3]["sessions"] if x[0] > 3000]
    assert log["s0"]["arrived"] == {e: at for e, at in mjx_run[3]["arrived"].items() if at > 3000}
    assert _rows(out / "s1", "eval") != _rows(out / "s0", "eval")
    assert json.loads((out / "s1" / "config.json").read_text())["run"]["seed"] == 1
    before = {s: (out / s / "metrics.jsonl").read_text() for s in ("s0", "s1")}
    run_cli.main(_cfg(out, seeds="0,1", resume=True))
    assert {s: (out / s / "metrics.jsonl").read_text() for s in ("s0", "s1")} == before


@pytest.mark.slow
def test_mjx_group_run_equals_the_run_alone(mjx_run, tmp_path, monkeypatch):
    """A run group on the MJX backend (``--lams 0.01,0.01 --agent-terms paper,relative``: two runs of
    seed 0, one vmapped device program, their reward models trained in one vmapped call per session),
    interrupted at step 3000 and resumed. The paper-form run logs the lone run's rows (the lone run
    is this fixture's ``--method varp`` run: lam 0.01, the paper form): the same steps, episodes,
    queries and labels, the same sessions pairing the same episodes, evaluations at the same steps
    (losses and returns are not compared, as in ``test_mjx_seeds_vmapped``). The relative-form run is
    its own run: its config says so and its reward losses differ. Slow (two MJX programs compile for
    minutes on a 2-core CPU): ``bash scripts/test.sh -m slow``."""
    from varp_jax import reward_model as rm
    from varp_jax.run_io import RunInterrupted

    out = tmp_path / "group"
    group = dict(lams="0.01,0.01", agent_terms="paper,relative", run_names="paper,relative")
    shared = []
    real_many = rm._train_many
    monkeypatch.setattr(rm, "_train_many", lambda *a, **k: shared.append(len(a[2])) or real_many(*a, **k))
    _stop_at(monkeypatch, 3000)
    with pytest.raises(RunInterrupted):
        run_cli.main(_cfg(out, **group))
    monkeypatch.setattr(cpu_loop, "stop_if_asked", _REAL_STOP)
    for name in ("paper", "relative"):
        assert (out / name / "s0" / "checkpoints" / "step_000003000").exists(), name
    with pytest.MonkeyPatch.context() as mp:
        log = record_sessions(mp)
        run_cli.main(_cfg(out, resume=True, **group))
    assert shared and set(shared) == {2}, shared
    paper, rel = out / "paper" / "s0", out / "relative" / "s0"
    for name in ("eval", "metrics"):
        got, want = _rows(paper, name), _rows(mjx_run[0], name)
        assert [{k: r[k] for k in STRUCTURE if k in r} for r in got] == \
            [{k: r[k] for k in STRUCTURE if k in r} for r in want], name
    assert log["paper/s0"]["sessions"] == [x for x in mjx_run[3]["sessions"] if x[0] > 3000]
    conf = json.loads((rel / "config.json").read_text())
    assert conf["reward"]["agent_term"] == "relative" and conf["lam"] == 0.01
    a, b = _rows(paper, "metrics"), _rows(rel, "metrics")
    assert [r["labels_used"] for r in a] == [r["labels_used"] for r in b] and a[-1]["labels_used"] > 0
    assert [r.get("loss") for r in a] != [r.get("loss") for r in b]


def test_vmapped_chunk_equals_the_lone_program(tmp_path):
    """The device program itself, from a new run's carry: one chunk (the 200 seed steps of random
    actions, then 12 SAC updates, on the entropy reward) of seed 0 alone and as row 0 of a 2-seed
    vmapped batch. The environments, ring and episode buffers are equal bit for bit on most
    machines (their integers always are; on a 2-core AMD EPYC, 2026-12-22, camera positions differed in
    the last bit, 1.2e-7, so their floats are held to ENV_RTOL); the SAC state
    to VMAP_ATOL (measured on this CPU: 2.1e-7; 1.2e-7 on the true reward, a phase no longer run
    here to halve the test's compile time), because under vmap XLA batches the updates' matrix
    products and reductions, which round differently in the last bits. The k-NN reward of the ring
    differs by rounding too (its scale, the std of near-zero distances early in a run, magnifies
    it), and SAC learns from it."""
    from varp_jax.train import resolve

    ts = [mjx_loop.MJXTrainer(resolve(_cfg(tmp_path / f"s{s}", seed=s))) for s in (0, 1)]
    try:
        t = ts[0]
        kw = dict(k_steps=t.k_steps, n_updates=t.n_updates, seed_steps=t.r.seed_steps, cfg=t.r.sac,
                  predict=t.predict_static, n_fresh=t.n_fresh)
        # copies committed to the device, as the loop passes its carry: the lone program is then the
        # one the module's shared run compiled (an uncommitted carry is another signature to jit)
        copy = lambda c: jax.device_put(jax.tree.map(jnp.copy, c), t.carry_device)
        one = jnp.asarray(1, jnp.int32)
        for phase, sac_atol, reward_rtol in (("entropy", VMAP_ATOL, 1e-3),):
            alone, _ = mjx_chunks.run_chunks(t.task, copy(ts[0].carry), one, phase=phase, **kw)
            batch = mjx_buffers.stack_seeds([copy(x.carry) for x in ts])
            batch, _ = mjx_chunks.run_chunks(t.task, batch, one, phase=phase, seeds=True, **kw)
            row = mjx_buffers.seed_of(batch, 0)
            assert int(row.step) == t.k_steps * t.r.num_envs == t.r.seed_steps
            leaves = zip(jax.tree_util.tree_flatten_with_path(alone)[0],
                         jax.tree_util.tree_flatten_with_path(row)[0], strict=True)
            worst, worst_env, off = 0.0, 0.0, []
            for (path, x), (_, y) in leaves:
                name, x, y = jax.tree_util.keystr(path), np.asarray(x), np.asarray(y)
                if name.startswith(".sac"):
                    worst = max(worst, float(np.max(np.abs(x - y), initial=0.0)))
                elif name == ".ring.reward":
                    np.testing.assert_allclose(y, x, rtol=0, atol=reward_rtol * np.abs(x).max())
                elif np.issubdtype(x.dtype, np.floating):  # the physics: equal, or off in the last bits
                    rel = float(np.max(np.abs(x - y) / np.maximum(np.abs(x), 1.0), initial=0.0))
                    worst_env = max(worst_env, rel)
                    if rel:
                        off.append(f"{name} {rel:.2g}")
                else:  # steps, counters, indices, flags: exactly
                    np.testing.assert_array_equal(x, y, err_msg=name)
            print(f"{phase}: vmapped vs alone, largest difference in the SAC state {worst:.2g}, in the "
                  f"environments and buffers {worst_env:.2g} ({', '.join(off) or 'none'})")
            assert worst <= sac_atol, (phase, worst)
            assert worst_env <= ENV_RTOL, (phase, off)
            other = mjx_buffers.seed_of(batch, 1)
            assert not np.allclose(np.asarray(other.ring.obs), np.asarray(row.ring.obs))  # seed 1's own
    finally:
        for x in ts:
            x.close()
