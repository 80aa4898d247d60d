"""Long learning tests (``pytest -m slow``; deselected by default): the whole preference pipeline
(Algorithm 1 with PEBBLE's schedule, oracle labels, the reward model, SAC on the learned reward)
learns a small task on a CPU in about two minutes."""

from __future__ import annotations

# importing varp_jax.envs first picks a headless GL backend (mujoco fixes it when first imported)
import varp_jax.envs  # isort: skip # noqa: F401

import json
import sys
from pathlib import Path

import numpy as np
import pytest

import varp_jax

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from examples.custom_task import PointMass  # noqa: E402

TASK = "slow-point-mass"


class SlowPointMass(PointMass):
    """The example's point mass under this module's name (a top-level class: workers import it)."""

    name = TASK


varp_jax.register(TASK, SlowPointMass, overwrite=True)


def _random_return(episodes: int = 50) -> float:
    env, rng, total = SlowPointMass(width=32, height=32), np.random.default_rng(0), 0.0
    for ep in range(episodes):
        env.reset(seed=ep)
        done = False
        while not done:
            _, r, term, trunc, _ = env.step(rng.uniform(-1, 1, 2))
            total, done = total + r, term or trunc
    env.close()
    return total / episodes


@pytest.mark.slow
def test_pebble_with_oracle_labels_learns_the_point_mass(tmp_path: Path) -> None:
    """5 seeds in one process, 30k steps, 200 oracle labels: the mean return of the last three
    evaluations must clear a random policy's by 8. Measured on the 2-core CPU: -27.6 (uniform random
    actions -40.1, SAC on the true reward -6.6); -47.1 before new transitions got the learned reward."""
    from experiments.run import main

    cfg = varp_jax.RunConfig(task=TASK, method="pebble", labeller="scripted", out=str(tmp_path / "pm"),
                             steps=30_000, small=True, progress=False, eval_episodes=10, log_every=2500,
                             eval_every=2500, num_interact=1000, reward_batch=20, max_feedback=200,
                             seed_steps=500, unsup_steps=500, compile_cache="", seeds="0,1,2,3,4")
    main(cfg)
    last = []
    for s in range(5):
        rows = [json.loads(x) for x in (tmp_path / "pm" / f"s{s}" / "eval.jsonl").read_text().splitlines()]
        assert rows[-1]["step"] == 30_000
        last += [r["eval_return"] for r in rows[-3:]]
    random_ret, learned = _random_return(), float(np.mean(last))
    print(f"random {random_ret:.1f}, PEBBLE (mean of the last 3 evals, 5 seeds) {learned:.1f}")
    assert random_ret < -30
    assert learned > random_ret + 8


@pytest.mark.slow
def test_agent_term_forms_on_the_point_mass(tmp_path: Path) -> None:
    """``experiments.agent_term_check``: PEBBLE and each agent-term form at the lam the diagnostic chose
    (``results/agent_term_diag/choice.json``), 5 seeds, 30k steps, about 10 minutes on 2 cores.
    Measured (``results/agent_term_pointmass/``): final return PEBBLE -19.5 ± 4.9, paper -33.2 ± 37.4,
    penalise -32.6 ± 37.0, relative -34.4 ± 36.5 (one seed of every form ends near -86); medians -17.2,
    -23.6, -22.3, -23.0; learned reward per step 0.04-0.08 (the tanh ceiling is 1)."""
    from experiments.agent_term_check import main

    rows = {r["method"]: r for r in main(["--out", str(tmp_path / "out"), "--runs", str(tmp_path / "runs")])}
    assert set(rows) == {"pebble", "paper", "penalise", "relative"}
    random_ret = _random_return()
    peb = rows["pebble"]
    for name, r in rows.items():
        assert r["steps"] == 30_000 and len(r["final_return"]) == 5, name
        # at the chosen lam no form drives the learned reward to the tanh ceiling
        assert r["learned_per_step_mean"] < 0.5, (name, r["learned_per_step_mean"])
        # most seeds of every method learn: the median clears a random policy's return by 8
        assert float(np.median(r["final_return"])) > random_ret + 8, (name, r["final_return"])
        # and no form is told apart from PEBBLE: the means lie within the two 95 % intervals
        gap = abs(r["return_mean"] - peb["return_mean"])
        assert name == "pebble" or gap < r["return_ci95"] + peb["return_ci95"], (name, gap)
    assert (tmp_path / "out" / "table.md").is_file()
