"""Evaluation episodes of a task whose episodes end at different steps (terminations)."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from varp_jax.envs.base import CameraSpec, Env
from varp_jax.envs.pool import EnvPool
from varp_jax.envs.registry import register
from varp_jax.train import Trainer


class _Uneven(Env):
    """Episode length 2 + seed % 3 (fixed by the seeded reset), or 3 with ``even``; reward = action."""
    name, obs_dim, act_dim, max_episode_steps, has_success = "uneven", 1, 1, 10, False
    default_camera = CameraSpec()
    mj_model = mj_data = None  # type: ignore[assignment]

    def __init__(self, even: bool = False, **kw) -> None:
        super().__init__(**kw)
        self.even, self.length, self.t = even, 3, 0

    def reset(self, seed=None):
        if seed is not None and not self.even:
            self.length = 2 + seed % 3
        self.t = 0
        return np.zeros(1, np.float32)

    def step(self, action):
        self.t += 1
        return np.zeros(1, np.float32), float(action[0]), self.t >= self.length, False, {}

    def track_point(self):
        return np.zeros(3)


def _evaluator(pool: EnvPool) -> SimpleNamespace:
    return SimpleNamespace(r=SimpleNamespace(run=SimpleNamespace(eval_episodes=pool.num_envs)),
                           _eval_pool=pool, _eval_obs=None, _eval_resets=0)


def test_eval_after_uneven_episodes_counts_no_partial_episode() -> None:
    """Lengths 2, 3, 4: when the first evaluation ends, one env is a step into its next episode (taken
    by the old policy). The second evaluation must not count it: every return is that policy's."""
    register("uneven-test", "tests.test_eval_episodes:_Uneven", overwrite=True)
    with EnvPool("uneven-test", 3, seed=0, backend="sync") as pool:
        ev = _evaluator(pool)
        first = Trainer._eval_episodes(ev, lambda obs: np.full((3, 1), 1.0))
        assert first["eval_return"] == 3.0  # mean of the lengths 2, 3, 4 at reward 1
        assert ev._eval_obs is None  # not every episode ended on the last step
        second = Trainer._eval_episodes(ev, lambda obs: np.full((3, 1), 2.0))
        # reset with new seeds 7919..7921: lengths 4, 2, 3, all at reward 2 (a kept partial episode gives 5)
        assert second["eval_return"] == 6.0 and ev._eval_resets == 2


def test_eval_of_aligned_episodes_continues_on_the_fresh_ones() -> None:
    """Episodes that all end together (the paper's tasks): the next evaluation starts on the
    auto-reset episodes (new initial states) without another reset."""
    register("even-test", "tests.test_eval_episodes:_Uneven", overwrite=True)
    with EnvPool("even-test", 3, seed=0, backend="sync", even=True) as pool:
        ev = _evaluator(pool)
        assert Trainer._eval_episodes(ev, lambda obs: np.full((3, 1), 1.0))["eval_return"] == 3.0
        assert ev._eval_obs is not None
        assert Trainer._eval_episodes(ev, lambda obs: np.full((3, 1), 2.0))["eval_return"] == 6.0
        assert ev._eval_resets == 1


def test_pool_reset_with_other_seeds() -> None:
    register("uneven-test", "tests.test_eval_episodes:_Uneven", overwrite=True)
    with EnvPool("uneven-test", 2, seed=0, backend="sync") as pool:
        pool.reset([1, 1])
        lengths = []
        for _ in range(3):
            lengths += [i for i, _ in pool.step(np.ones((2, 1))).episodes]
        assert lengths == [0, 1]  # both length 3 (seed 1), ending together on the third step
        with pytest.raises(ValueError, match="got 1 seeds for 2 envs"):
            pool.reset([1])
