"""A CPU learning check of the agent term's forms on the example point mass: PEBBLE against each form.

    python -m experiments.agent_term_check [--forms paper penalise relative] [--seeds 0 1 2 3 4]
        [--choice results/agent_term_diag/choice.json] [--out results/agent_term_pointmass]

The task is ``examples/custom_task.py``'s point mass (50-step episodes, reward minus the distance to a
disc). Every method runs the same preference schedule as ``tests/test_learning.py``'s PEBBLE check
(30k steps, oracle labels, 200 labels in sessions of 20 every 1,000 steps, ``--small`` networks), all seeds
in one process; the forms add the agent term at the lam that ``scripts/agent_term_diag.py`` chose for them
(``--choice``; ``--lam`` overrides it for every form). For each method it reports the final return (the mean
of the last three evaluations of a seed), the success rate of the last evaluation, the learned reward per
step of the last training episodes and the reward model's misalignment: mean over seeds,
a 95 % interval (t-distribution) and the spread, in ``summary.json`` and ``table.md`` under ``--out``.
"""

from __future__ import annotations

# importing varp_jax.envs first picks a headless GL backend (mujoco fixes it when first imported)
import varp_jax.envs  # isort: skip # noqa: F401

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

import varp_jax
from varp_jax.reward_model import AGENT_TERMS

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from examples.custom_task import PointMass  # noqa: E402

TASK = "check-point-mass"


class CheckPointMass(PointMass):
    """The example's point mass under this module's name (a top-level class: the pool's workers import it)."""

    name = TASK


varp_jax.register(TASK, CheckPointMass, overwrite=True)

#: The schedule of tests/test_learning.py's PEBBLE check.
SCHEDULE = dict(steps=30_000, small=True, progress=False, eval_episodes=10, log_every=2500, eval_every=2500,
                num_interact=1000, reward_batch=20, max_feedback=200, seed_steps=500, unsup_steps=500,
                compile_cache="")


def interval(x: list[float]) -> tuple[float, float, float]:
    """Mean and the half-width of a 95 % t-interval of ``x``, and its standard deviation."""
    from scipy import stats

    a = np.asarray(x, float)
    if len(a) < 2:
        return float(a.mean()), float("nan"), float("nan")
    sd = float(a.std(ddof=1))
    return float(a.mean()), float(stats.t.ppf(0.975, len(a) - 1) * sd / np.sqrt(len(a))), sd


def run_method(name: str, form: str, lam: float, seeds: list[int], out: Path, **overrides) -> dict:
    """Train one method on every seed (one process, ``--seeds``) and summarise its final evaluations."""
    from experiments.run import main

    cfg = varp_jax.RunConfig(task=TASK, method="pebble", labeller="scripted", out=str(out / name), lam=lam,
                             agent_term=form, seeds=",".join(map(str, seeds)), **{**SCHEDULE, **overrides})
    t0 = time.time()
    main(cfg)
    finals, success, learned, misalignment = [], [], [], []
    for s in seeds:
        rows = [json.loads(x) for x in (out / name / f"s{s}" / "eval.jsonl").read_text().splitlines()]
        finals.append(float(np.mean([r["eval_return"] for r in rows[-3:]])))
        success.append(float(rows[-1].get("eval_success", float("nan"))))
        last = [json.loads(x) for x in (out / name / f"s{s}" / "metrics.jsonl").read_text().splitlines()][-1]
        learned.append(float(last["learned_return"]) / CheckPointMass.max_episode_steps)
        misalignment.append(float(last.get("misalignment", float("nan"))))
    m, hw, sd = interval(finals)
    ms, hws, _ = interval(success)
    return dict(method=name, form=form if lam > 0 else None, lam=lam, seeds=seeds, final_return=finals,
                return_mean=m, return_ci95=hw, return_sd=sd, success=success, success_mean=ms,
                success_ci95=hws, learned_per_step=learned, learned_per_step_mean=float(np.mean(learned)),
                misalignment=misalignment, misalignment_mean=float(np.mean(misalignment)),
                steps=int(rows[-1]["step"]), wall_s=round(time.time() - t0, 1))


def table(rows: list[dict]) -> str:
    lines = ["| method | lam | final return: mean ± 95 % CI (sd) | success, last eval: mean ± 95 % CI | "
             "learned reward per step, last training episodes | misalignment | seeds | steps |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['method']} | {r['lam']:g} | {r['return_mean']:.1f} ± {r['return_ci95']:.1f} "
                     f"({r['return_sd']:.1f}) | {r['success_mean']:.2f} ± {r['success_ci95']:.2f} | "
                     f"{r['learned_per_step_mean']:.3f} | {r['misalignment_mean']:.2f} | "
                     f"{len(r['seeds'])} | {r['steps']:,} |")
    return "\n".join(lines) + "\n"


def save(rows: list[dict], out: Path, steps: int) -> None:
    """Write ``summary.json`` (rows, schedule, task) and ``table.md`` under ``out``; print the table."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(dict(rows=rows, schedule={**SCHEDULE, "steps": steps},
                                                      task="examples/custom_task.py PointMass"), indent=2))
    (out / "table.md").write_text(table(rows))
    print(table(rows))


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--forms", nargs="+", default=list(AGENT_TERMS),
                    choices=AGENT_TERMS)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--choice", default="results/agent_term_diag/choice.json",
                    help="the diagnostic's choice of lam per form")
    ap.add_argument("--lam", type=float, default=None, help="one lam for every form (instead of --choice)")
    ap.add_argument("--steps", type=int, default=SCHEDULE["steps"])
    ap.add_argument("--out", default="results/agent_term_pointmass", help="summary.json and table.md")
    ap.add_argument("--runs", default="runs/agent_term_pointmass", help="the run directories")
    a = ap.parse_args(argv)
    if a.lam is None:
        path = Path(a.choice)
        if not path.is_file():
            raise SystemExit(f"error: {path} does not exist: run scripts/agent_term_diag.py first, "
                             f"or give --lam")
        choice = json.loads(path.read_text())["choice"]
        lams = {f: float(choice[f]["lam"]) for f in a.forms}
    else:
        lams = {f: a.lam for f in a.forms}
    runs = Path(a.runs)
    if runs.exists():
        import shutil

        shutil.rmtree(runs)
    rows = [run_method("pebble", "paper", 0.0, a.seeds, runs, steps=a.steps)]
    rows += [run_method(f, f, lams[f], a.seeds, runs, steps=a.steps) for f in a.forms]
    save(rows, Path(a.out), a.steps)
    return rows


if __name__ == "__main__":
    main()
