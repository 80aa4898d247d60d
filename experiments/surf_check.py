"""A CPU check of SURF's feedback efficiency on the example point mass: PEBBLE against SURF at a small
label budget.

    python -m experiments.surf_check [--labels 50] [--seeds 0 1 2 3 4] [--out results/surf_pointmass]

The task and schedule are :mod:`experiments.agent_term_check`'s (``examples/custom_task.py``'s point
mass, 30k steps, oracle labels, ``--small`` networks, all seeds in one process) with a smaller label
budget: ``--labels`` (default 50) in sessions of ``--per-session`` (10) every 1,000 steps. PEBBLE runs
``--method pebble``, SURF ``--method surf`` at its preset (the MetaWorld command of SURF's README:
threshold_u 0.99, mu 4, inv_label_ratio 10; crop_range 5, dataaug_window 5; no early stop), both at
``--small``'s 3 reward epochs per session. For each: the final return (mean of a seed's last three
evaluations), the last evaluation's success, the misalignment, and for SURF the last session's
fraction of unlabelled pairs kept and its pseudo-labels' accuracy against the scripted teacher; mean,
95 % t-interval and spread over seeds, in ``summary.json``, ``table.md`` and ``metrics.jsonl`` (one
row per seed and method) under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np

from experiments.agent_term_check import SCHEDULE, TASK, CheckPointMass, interval

METHODS = ("pebble", "surf")


def _mean_ci(x: list[float]) -> dict[str, float]:
    ok = [v for v in x if np.isfinite(v)]
    if not ok:
        return {"mean": float("nan"), "ci95": float("nan"), "sd": float("nan")}
    m, hw, sd = interval(ok)
    return {"mean": m, "ci95": hw, "sd": sd}


def run_method(method: str, seeds: list[int], runs: Path, schedule: dict) -> tuple[dict, list[dict]]:
    """Train ``method`` on every seed (one process) and summarise each seed's final figures."""
    import varp_jax
    from experiments.run import main

    cfg = varp_jax.RunConfig(task=TASK, method=method, labeller="scripted", out=str(runs / method),
                             seeds=",".join(map(str, seeds)), **schedule)
    t0 = time.time()
    main(cfg)
    per_seed = []
    for s in seeds:
        d = runs / method / f"s{s}"
        ev = [json.loads(x) for x in (d / "eval.jsonl").read_text().splitlines()]
        rows = [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines()]
        last = rows[-1]
        final = float(np.mean([r["eval_return"] for r in ev[-3:]]))
        per_seed.append(dict(method=method, seed=s, final_return=final,
                             success=float(ev[-1].get("eval_success", float("nan"))),
                             misalignment=float(last.get("misalignment", float("nan"))),
                             labels_used=int(last["labels_used"]),
                             surf_kept=float(last.get("surf_kept", float("nan"))),
                             surf_pseudo_acc=float(last.get("surf_pseudo_acc", float("nan"))),
                             unlabelled_pairs=float(last.get("unlabelled_pairs", float("nan"))),
                             steps=int(ev[-1]["step"])))
    col = lambda k: [r[k] for r in per_seed]
    summary = dict(method=method, seeds=seeds, wall_s=round(time.time() - t0, 1),
                   labels_used=col("labels_used"), steps=per_seed[0]["steps"],
                   **{k: {**_mean_ci(col(k)), "values": col(k)}
                      for k in ("final_return", "success", "misalignment", "surf_kept", "surf_pseudo_acc")})
    return summary, per_seed


def fmt(c: dict, digits: int = 1) -> str:
    if not np.isfinite(c["mean"]):
        return "-"
    return f"{c['mean']:.{digits}f} ± {c['ci95']:.{digits}f} ({c['sd']:.{digits}f})"


def table(rows: list[dict]) -> str:
    lines = ["| method | labels | final return: mean ± 95 % CI (sd) | success, last eval | misalignment | "
             "unlabelled pairs kept, last session | pseudo-label accuracy vs the teacher, last session | "
             "seeds | steps |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['method']} | {max(r['labels_used'])} | {fmt(r['final_return'])} | "
                     f"{fmt(r['success'], 2)} | {fmt(r['misalignment'], 2)} | {fmt(r['surf_kept'], 2)} | "
                     f"{fmt(r['surf_pseudo_acc'], 3)} | {len(r['seeds'])} | {r['steps']:,} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--labels", type=int, default=50, help="the label budget (max_feedback)")
    ap.add_argument("--per-session", type=int, default=10, help="queries per feedback session")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--steps", type=int, default=SCHEDULE["steps"])
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--out", default="results/surf_pointmass", help="summary.json, table.md, metrics.jsonl")
    ap.add_argument("--runs", default="runs/surf_pointmass", help="the run directories")
    a = ap.parse_args(argv)
    schedule = {**SCHEDULE, "steps": a.steps, "max_feedback": a.labels, "reward_batch": a.per_session}
    runs = Path(a.runs)
    if runs.exists():
        shutil.rmtree(runs)
    rows, seeds_rows = [], []
    for m in a.methods:
        s, per = run_method(m, a.seeds, runs, schedule)
        rows.append(s)
        seeds_rows += per
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    task = f"examples/custom_task.py PointMass ({CheckPointMass.max_episode_steps}-step episodes)"
    (out / "summary.json").write_text(json.dumps(dict(rows=rows, schedule=schedule, task=task,
                                                      hardware="2-core CPU"), indent=2))
    (out / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in seeds_rows))
    (out / "table.md").write_text(table(rows))
    print(table(rows))
    return rows


if __name__ == "__main__":
    main()
