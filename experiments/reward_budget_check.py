"""A CPU learning check of the two reward-training speed options on the example point mass.

    python -m experiments.reward_budget_check [--minibatches 20] [--seeds 0 1 2 3 4]
        [--out results/reward_budget_pointmass]

The speed issue's options change what the reward model is trained with, so each needs a learning check
besides its timing: ``--reward-minibatches N`` (a fixed number of minibatches per feedback session
instead of epochs over every label) and ``--reward-dtype bfloat16``. Each runs PEBBLE on the schedule of
``experiments.agent_term_check`` (the point mass, 30k steps, 200 oracle labels in sessions of 20,
``--small`` networks: at most 3 epochs of minibatches of 16, so up to 6 minibatches in the first
session and 39 in the tenth), all seeds in one process, against PEBBLE with today's epochs. Writes
``summary.json`` and ``table.md`` under ``--out`` (the same columns as the agent-term check).
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from experiments.agent_term_check import SCHEDULE, run_method, save


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minibatches", type=int, default=20, help="--reward-minibatches of the budget variant")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--steps", type=int, default=SCHEDULE["steps"])
    ap.add_argument("--out", default="results/reward_budget_pointmass", help="summary.json and table.md")
    ap.add_argument("--runs", default="runs/reward_budget_pointmass", help="the run directories")
    a = ap.parse_args(argv)
    if a.minibatches < 1:
        raise SystemExit(f"error: --minibatches must be >= 1, got {a.minibatches}")
    runs = Path(a.runs)
    if runs.exists():
        shutil.rmtree(runs)
    variants = [("pebble", {}),
                (f"pebble, {a.minibatches} minibatches a session", dict(reward_minibatches=a.minibatches)),
                ("pebble, bfloat16 reward", dict(reward_dtype="bfloat16"))]
    rows = []
    for i, (name, over) in enumerate(variants):
        row = run_method(f"v{i}", "paper", 0.0, a.seeds, runs, steps=a.steps, **over)
        rows.append({**row, "method": name, "overrides": over})
    save(rows, Path(a.out), a.steps)
    return rows


if __name__ == "__main__":
    main()
