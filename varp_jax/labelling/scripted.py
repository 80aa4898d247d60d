"""B-Pref simulated teachers (Lee et al. 2021, "B-Pref"), on true per-step rewards.

Semantics (applied in this order, as B-Pref ``get_label``), with ``S = sum_t r_t`` the true return:

1. skip: if ``max(S_a, S_b) <= thres_skip`` (both segments poor) the query gets -1.
2. equal: if ``|S_a - S_b| < thres_equal`` (undiscounted) the label is 0.5 (B-Pref trains these
   with a 0.5 soft target).
3. myopic: the compared returns are ``S^gamma = sum_t gamma^(T-1-t) r_t`` (later steps weigh more).
4. rational (``beta <= 0`` or ``inf``): ``y = 1`` iff ``S^gamma_a < S^gamma_b`` (ties -> 0, as B-Pref);
   stochastic (``beta > 0``): ``y ~ Bernoulli(sigmoid(beta * (S^gamma_b - S^gamma_a)))``.
5. mistake: each 0/1 label is flipped with probability ``eps_mistake``.

Thresholds: B-Pref sets ``thres = eps * margin`` with ``margin = mean true episode return *
segment_length / episode_length`` (the average return of a segment-length piece of a recent
episode). Call :meth:`ScriptedTeacher.set_margin` with that; if it was never set, the margin is the
mean over the labelled batch of ``(|S_a| + |S_b|) / 2`` (our choice, documented fallback).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from varp_jax.labelling.base import EQUAL, NO_PREFERENCE, QueryPair


@dataclass
class ScriptedTeacher:
    """A Labeller over ``QueryPair.true_rewards_*`` (see module docstring for the semantics)."""

    beta: float = -1.0
    """Rationality; ``<= 0`` or ``inf`` means perfectly rational (B-Pref ``teacher_beta = -1``)."""
    gamma: float = 1.0
    """Myopia discount; weight of step t in a T-step segment is ``gamma^(T-1-t)``."""
    eps_mistake: float = 0.0
    """Probability of flipping a 0/1 label."""
    eps_skip: float = 0.0
    """Skip threshold = ``eps_skip * margin``; 0 disables skipping."""
    eps_equal: float = 0.0
    """Equal threshold = ``eps_equal * margin``; 0 disables 'equal'."""
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    """Explicit generator for the stochastic / mistake draws."""
    name: str = "scripted"
    needs_images: str | None = None
    margin: float | None = None
    """B-Pref's margin (see ``set_margin``); ``None`` -> per-batch fallback."""

    def set_margin(self, mean_episode_return: float, segment_length: int, episode_length: int) -> None:
        """B-Pref: ``margin = mean_episode_return * segment_length / episode_length``."""
        self.margin = float(mean_episode_return) * segment_length / episode_length

    def label(self, pairs: Sequence[QueryPair]) -> np.ndarray:
        """``[N]`` labels in {0, 1, 0.5, -1} for ``pairs`` (requires true rewards)."""
        return self.label_rewards([p.true_rewards_a for p in pairs], [p.true_rewards_b for p in pairs])

    def label_rewards(self, rewards_a: Sequence[np.ndarray], rewards_b: Sequence[np.ndarray]) -> np.ndarray:
        """Same as ``label`` on lists of per-step true rewards (segments may differ in length)."""
        n = len(rewards_a)
        if n == 0:
            return np.zeros(0, np.float32)
        sa = np.array([np.sum(r) for r in rewards_a], np.float64)
        sb = np.array([np.sum(r) for r in rewards_b], np.float64)
        margin = self.margin if self.margin is not None else float(np.mean((np.abs(sa) + np.abs(sb)) / 2))
        ga = np.array([self._discounted(r) for r in rewards_a])
        gb = np.array([self._discounted(r) for r in rewards_b])
        if self.beta is not None and 0 < self.beta < np.inf:
            z = np.clip(self.beta * (gb - ga), -60, 60)
            y = (self.rng.random(n) < 1.0 / (1.0 + np.exp(-z))).astype(np.float32)
        else:
            y = (ga < gb).astype(np.float32)
        flip = self.rng.random(n) < self.eps_mistake
        y[flip] = 1.0 - y[flip]
        if self.eps_equal > 0:
            y[np.abs(sa - sb) < self.eps_equal * margin] = EQUAL
        if self.eps_skip > 0:
            y[np.maximum(sa, sb) <= self.eps_skip * margin] = NO_PREFERENCE
        return y

    def _discounted(self, r: np.ndarray) -> float:
        r = np.asarray(r, np.float64).reshape(-1)
        if self.gamma == 1.0:
            return float(r.sum())
        return float(np.sum(r * self.gamma ** np.arange(len(r) - 1, -1, -1)))


PRESETS: dict[str, dict] = {
    "oracle": {},
    "stochastic": {"beta": 1.0},
    "mistake": {"eps_mistake": 0.1},
    "skip": {"eps_skip": 0.1},
    "equal": {"eps_equal": 0.1},
    "myopic": {"gamma": 0.9},
}
"""B-Pref's teachers (README of rll-research/BPref): Oracle, Noisy (beta=1), Mistake, Skip, Equal, Myopic."""


def make_teacher(kind: str, seed: int = 0, **overrides) -> ScriptedTeacher:
    """A named preset ``oracle|stochastic|mistake|skip|equal|myopic`` with its own seeded generator."""
    if kind not in PRESETS:
        raise ValueError(f"unknown teacher {kind!r}; choose from {sorted(PRESETS)}")
    kw = {**PRESETS[kind], **overrides}
    return ScriptedTeacher(rng=np.random.default_rng(seed), name=f"scripted-{kind}", **kw)
