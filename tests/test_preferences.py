"""Tests for PreferenceBuffer, EpisodeStore, query selection and the feedback schedule."""

import numpy as np
import pytest

from varp_jax.preferences import (
    EpisodeStore,
    FeedbackConfig,
    FeedbackSchedule,
    PreferenceBuffer,
    select_queries,
    selection_scores,
)


def _pairs(n, t=4, d=3, a=2, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, t, d)), rng.normal(size=(n, t, a)), rng.normal(size=(n, t, d)),
            rng.normal(size=(n, t, a)))


def test_buffer_never_stores_no_preference():
    buf = PreferenceBuffer(10)
    oa, aa, ob, ab = _pairs(5)
    stored = buf.add(oa, aa, ob, ab, np.array([0, -1, 1, 0.5, -1]), labeller="oracle",
                     true_return_a=np.arange(5.0), true_return_b=np.zeros(5))
    assert stored == 3 and len(buf) == 3
    arr = buf.arrays()
    np.testing.assert_array_equal(arr.label, [0, 1, 0.5])
    np.testing.assert_allclose(arr.obs_a, oa[[0, 2, 3]], rtol=1e-6)
    np.testing.assert_array_equal(buf.true_returns()[0], [0, 2, 3])
    assert -1 not in buf.arrays().label
    assert buf.add(oa, aa, ob, ab, -np.ones(5)) == 0 and len(buf) == 3
    with pytest.raises(ValueError):
        buf.add(oa, aa, ob, ab, np.array([0, 1, 2, 0, 0]))


def test_buffer_ring_pad_and_state_dict():
    buf = PreferenceBuffer(4)
    buf.add(*_pairs(3), np.zeros(3))
    oa, aa, ob, ab = _pairs(3, t=2, seed=1)  # shorter segments: zero-padded with mask 0
    buf.add(oa, aa, ob, ab, np.ones(3))
    assert len(buf) == 4 and buf.full
    arr = buf.arrays()
    assert arr.obs_a.shape == (4, 4, 3)
    np.testing.assert_array_equal(arr.mask_a[0], [1, 1, 0, 0])  # slot 0 overwritten by the 4th pair
    other = PreferenceBuffer(1)
    other.load_state_dict(buf.state_dict())
    np.testing.assert_array_equal(other.arrays().obs_b, arr.obs_b)
    assert other.index == buf.index and len(other) == 4


def _store(n_eps=5, t=20, seed=0):
    rng = np.random.default_rng(seed)
    st = EpisodeStore(max_size=4)
    for i in range(n_eps):
        st.add(rng.normal(size=(t, 3)), rng.normal(size=(t, 2)), np.full(t, float(i)), success=i > 2,
               extras={"i": i})
    return st


def test_episode_store_ring_and_segments():
    st = _store(n_eps=6)
    assert len(st) == 4 and st.first_id == 2 and st.get(5).extras == {"i": 5}
    rng = np.random.default_rng(1)
    pairs = st.sample_pairs(8, 5, rng)
    assert pairs.a["obs"].shape == (8, 5, 3) and pairs.a["mask"].all()
    ep = pairs.a["ep"]
    np.testing.assert_array_equal(pairs.a["true_rewards"][:, 0], ep.astype(float))  # reward = episode id
    whole = st.sample_pairs(3, None, rng)
    assert whole.b["obs"].shape == (3, 20, 3)
    qp = pairs.query_pairs("cheetah", st)
    assert qp[0].true_return_a == pytest.approx(5 * ep[0]) and qp[0].meta["extras_a"] == {"i": ep[0]}
    seg = st.policy_segments(10, 5, recent_episodes=2, rng=rng)
    assert seg.obs.shape == (10, 5, 3)
    other = EpisodeStore()
    other.load_state_dict(st.state_dict())
    assert len(other) == 4 and other.get(3).success


def test_policy_segments_come_from_recent_episodes():
    st = EpisodeStore(10)
    for i in range(6):
        st.add(np.full((10, 1), float(i)), np.zeros((10, 1)), np.zeros(10))
    seg = st.policy_segments(50, 4, recent_episodes=2, rng=np.random.default_rng(0))
    assert set(np.unique(seg.obs)) == {4.0, 5.0}


def test_whole_episodes_variable_length_masked():
    st = EpisodeStore()
    st.add(np.ones((5, 1)), np.ones((5, 1)), np.ones(5))
    st.add(np.ones((8, 1)), np.ones((8, 1)), np.ones(8))
    p = st.sample_pairs(20, None, np.random.default_rng(0))
    assert p.a["obs"].shape[1] == 8
    np.testing.assert_array_equal(p.a["mask"].sum(1), p.a["true_rewards"].sum(1))


def test_selection_rules_on_constructed_case():
    probs = np.array([[0.5, 0.9, 0.1, 0.5],
                      [0.5, 0.9, 0.9, 0.6],
                      [0.5, 0.9, 0.5, 0.4]])
    # pair 0: all members unsure (max entropy, zero std); pair 2: members disagree most.
    assert np.argmax(selection_scores("disagreement", probs)) == 2
    assert np.argmax(selection_scores("entropy", probs)) == 0
    assert np.argmin(selection_scores("entropy", probs)) == 1


def test_select_queries_picks_top_candidates():
    st = _store(n_eps=4)
    cfg = FeedbackConfig(segment_length=5, large_batch_factor=10)
    # a fake ensemble whose disagreement is the sum of a's true-reward episode id
    def prob_fn(oa, aa, ma, ob, ab, mb):
        d = oa[:, 0, 0]
        return np.stack([0.5 + 0.01 * d, 0.5 - 0.01 * d])
    rng = np.random.default_rng(0)
    sel = select_queries(st, 5, cfg, rng, prob_fn, rule="disagreement")
    cand = st.sample_pairs(50, 5, np.random.default_rng(0))
    s = np.abs(cand.a["obs"][:, 0, 0])
    assert len(sel) == 5
    np.testing.assert_allclose(np.sort(np.abs(sel.a["obs"][:, 0, 0])), np.sort(s)[-5:], rtol=1e-6)
    assert len(select_queries(st, 7, cfg, rng)) == 7  # uniform needs no model
    with pytest.raises(ValueError):
        select_queries(st, 3, cfg, rng, None, rule="entropy")


def test_feedback_schedule_budget_and_resume():
    cfg = FeedbackConfig(num_interact=100, first_query_step=50, reward_batch=30, max_feedback=70,
                         selection="entropy")
    s = FeedbackSchedule(cfg)
    assert not s.due(49) and s.due(50) and s.rule() == "uniform"
    asked = []
    for step in range(0, 1000, 10):
        if s.due(step):
            n = s.num_queries()
            asked.append((step, n))
            s.record(step, n, n - 1)
    assert asked == [(50, 30), (150, 30), (250, 10)]
    assert s.total_feedback == 70 and s.total_labelled == 67 and s.rule() == "entropy"
    r = FeedbackSchedule(cfg)
    r.load_state_dict(s.state_dict())
    assert not r.due(10_000) and r.num_queries() == 0


def test_sample_pairs_never_pairs_an_episode_with_itself():
    store = EpisodeStore(max_size=10)
    for k in range(2):
        store.add(np.full((5, 3), k, np.float32), np.zeros((5, 2), np.float32), np.full(5, k, np.float32))
    pairs = store.sample_pairs(200, None, np.random.default_rng(0))
    assert np.all(pairs.a["ep"] != pairs.b["ep"])
    assert set(pairs.a["ep"]) == {0, 1}


def test_device_arrays_track_the_host_ring_incrementally():
    """The device copy equals the host pairs padded to a power of two after every add (growth,
    partial sessions with discarded labels, ring wrap-around, reload), and training on it gives
    exactly what training on the host arrays gives."""
    import jax

    from varp_jax import reward_model as rm

    buf = PreferenceBuffer(6)
    with pytest.raises(ValueError, match="empty"):
        buf.device_arrays()
    rng = np.random.default_rng(3)

    def check():
        dev, n = buf.device_arrays()
        host = buf.arrays()
        assert n == len(buf) and dev.label.shape[0] == 1 << (n - 1).bit_length()
        for got, want in zip(dev, host, strict=True):
            got = np.asarray(got)
            np.testing.assert_array_equal(got[:n], want)
            assert not np.any(got[n:])  # padding rows stay zero (weight 0)
        return dev, n

    sizes = [(1, [0]), (2, [1, -1]), (3, [0, 0.5, 1]), (3, [-1, 1, 0])]  # 1, 2, 5, 7 -> wraps at 6
    for i, (m, lab) in enumerate(sizes):
        buf.add(*_pairs(m, seed=10 + i), np.array(lab, np.float32),
                true_return_a=rng.normal(size=m), true_return_b=rng.normal(size=m))
        dev, n = check()
    assert buf.full and buf.index == 1
    dev, n = check()  # no new pairs: the same device copy, nothing uploaded
    assert dev is buf.device_arrays()[0]

    cfg = rm.RewardConfig(hidden=(8,), batch_size=4)
    state = rm.init(jax.random.key(0), 3, 2, cfg)
    a, _ = rm.train(state, buf.arrays(), None, jax.random.key(1), cfg, epochs=3)
    b, _ = rm.train(state, dev, None, jax.random.key(1), cfg, epochs=3, n_valid=n)
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    with pytest.raises(ValueError, match="n_valid"):
        rm.train(state, dev, None, jax.random.key(1), cfg, n_valid=dev.label.shape[0] + 1)

    saved = buf.state_dict()
    assert saved["data"]["obs_a"].shape[0] == len(buf)  # rows, not the whole ring
    views = buf.state_dict(copy=False)["data"]
    assert np.shares_memory(views["obs_a"], buf.data["obs_a"])
    assert not np.shares_memory(saved["data"]["obs_a"], buf.data["obs_a"])
    np.testing.assert_array_equal(views["obs_a"], saved["data"]["obs_a"])
    other = PreferenceBuffer(1)
    other.load_state_dict(saved)
    other.add(*_pairs(1, seed=99), np.array([1.0]))
    buf.add(*_pairs(1, seed=99), np.array([1.0]))
    np.testing.assert_array_equal(np.asarray(other.device_arrays()[0].obs_a),
                                  np.asarray(buf.device_arrays()[0].obs_a))


def test_state_dict_of_a_partly_filled_ring_loads_at_full_capacity():
    buf = PreferenceBuffer(8)
    buf.add(*_pairs(3), np.zeros(3))
    other = PreferenceBuffer(1)
    other.load_state_dict(buf.state_dict())
    assert other.data["obs_a"].shape[0] == 8 and len(other) == 3
    other.add(*_pairs(6, seed=2), np.ones(6))  # wraps inside the restored capacity
    assert len(other) == 8 and other.index == 1
