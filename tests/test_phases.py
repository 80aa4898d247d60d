"""Which reward SAC learns from, step by step (``Trainer.reward_phase``)."""

from types import SimpleNamespace as NS

from varp_jax.train import Trainer


def _trainer(step: int, sessions: int, max_feedback: int = 10, pref_based: bool = True) -> NS:
    r = NS(seed_steps=100, unsup_steps=200, feedback=NS(max_feedback=max_feedback))
    return NS(pref_based=pref_based, r=r, schedule=NS(sessions=sessions), step=step)


def phase(t: NS) -> str:
    return Trainer.reward_phase(t)


def test_sac_learns_from_the_true_reward():
    assert phase(_trainer(50, 0, pref_based=False)) == "true"
    assert phase(_trainer(5000, 3, pref_based=False)) == "true"


def test_unsupervised_phase_lasts_until_the_first_session():
    # seed + unsupervised steps: entropy
    assert phase(_trainer(50, 0)) == "entropy"
    assert phase(_trainer(299, 0)) == "entropy"
    # past them, but no session yet (it waits for finished episodes): the reward model is untrained,
    # so SAC stays on the state entropy
    assert phase(_trainer(300, 0)) == "entropy"
    assert phase(_trainer(500_000, 0)) == "entropy"
    # from the first session on: the learned reward
    assert phase(_trainer(300, 1)) == "learned"
    assert phase(_trainer(500_000, 4)) == "learned"


def test_without_feedback_the_unsupervised_phase_ends_on_schedule():
    assert phase(_trainer(299, 0, max_feedback=0)) == "entropy"
    assert phase(_trainer(300, 0, max_feedback=0)) == "learned"
