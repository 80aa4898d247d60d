"""Whole training loop throughput: env steps/s, per-stage time breakdown and peak host memory.

Runs ``experiments.run`` (``varp_jax.train.Trainer``) with the scripted teacher (ground-truth
preferences, no API calls) once per task, each in its own subprocess so compile caches and memory
never mix. Quick default: ``--small`` nets for 2,000 steps on cheetah and soccer (about a minute on
2 CPU cores); ``--full``: the real presets of every paper task (drawer-open, soccer, sweep-into,
walker, cheetah) for 100,000 steps. ``--tasks``, ``--steps``, ``--method`` override. ``--modes``
runs each task once per way of acting and updating (``device``: the policy acts on JAX's default
device and every SAC call is waited for; ``host``: a CPU copy of the policy acts; ``async``: host actor
and SAC calls left running while the next pool steps are collected; ``async-eval``: that, and the
evaluations in a background thread; ``auto``: the run's default), so one command gives their ratios
on one machine. ``--eval-every`` sets the evaluations' interval (default: the preset's, so short
runs evaluate only at their end).

Per task it reports the loop's ``steps_per_s`` (the trainer's own figure from its last metrics row:
steps since the loop started over wall time, so start-up is excluded), the subprocess wall time
(including imports, pool start and compilation), the stage times ``time_act``, ``time_env``,
``time_store``, ``time_sac``, ``time_feedback``, ``time_eval``, ``time_checkpoint`` of the whole run
(from ``summary.json``, which includes the final evaluation and checkpoint) as seconds and as a
share of the loop's wall time, and peak resident memory: ``rss_tree_peak_mb``, the largest sum of the
resident memory of the trainer and all its processes (env and evaluation workers), sampled every
0.5 s from ``/proc`` (shown as ``peak_rss_all_mb``), ``rss_trainer_peak_mb``, the trainer alone,
sampled the same way, and from ``resource.getrusage`` the ``ru_maxrss`` of the trainer and of its
largest finished child (which start from the high-water mark of the process that started them:
Linux keeps it across fork and exec). Prints a table and writes
``bench_end_to_end.json`` (``--out``). Never asserts a time.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.common import PeakTreeRSS, print_table, write_json

PAPER_TASKS = ("drawer-open", "soccer", "sweep-into", "walker", "cheetah")
STAGES = ("act", "env", "store", "sac", "feedback", "eval", "checkpoint")
MODES = {"auto": dict(host_actor=None), "device": dict(host_actor=False), "host": dict(host_actor=True),
         "async": dict(host_actor=True, async_updates=True),
         "async-eval": dict(host_actor=True, async_updates=True, async_eval=True)}


def _child(task: str, method: str, steps: int, small: bool, eval_episodes: int, run_dir: str,
           result: str, mode: str = "auto", num_workers: int | None = None,
           eval_every: int | None = None) -> None:
    """Run one training in this process and write what the parent reports to ``result``."""
    from experiments.run import main as run_main
    from varp_jax.config import RunConfig

    cfg = RunConfig(task=task, method=method, labeller="scripted", steps=steps, small=small,
                    out=run_dir, progress=False, eval_episodes=eval_episodes,
                    log_every=max(steps // 4, 1), num_workers=num_workers, eval_every=eval_every,
                    **MODES[mode])
    t0 = time.perf_counter()
    with PeakTreeRSS(0.5) as mem:
        summary = run_main(cfg)
    wall = time.perf_counter() - t0
    rows = [json.loads(line) for line in (Path(run_dir) / "metrics.jsonl").read_text().splitlines()
            if line.strip()]
    config = json.loads((Path(run_dir) / "config.json").read_text())
    self_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    child_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    Path(result).write_text(json.dumps({
        "summary": summary, "last_metrics": rows[-1] if rows else {}, "wall_s": wall,
        "num_envs": config.get("num_envs"), "task": config.get("task"),
        "host_actor": config.get("host_actor"),
        "rss_self_mb": self_kb / 1024, "rss_max_child_mb": child_kb / 1024, "rss_tree_peak_mb": mem.peak_mb,
        "rss_trainer_peak_mb": mem.peak_root_mb},
        default=str))


def run_task(task: str, method: str, steps: int, small: bool, eval_episodes: int,
             work: Path, mode: str = "auto", num_workers: int | None = None,
             eval_every: int | None = None) -> dict[str, Any]:
    run_dir, result = work / f"{task}-{mode}-run", work / f"{task}-{mode}.json"
    shutil.rmtree(run_dir, ignore_errors=True)  # a --keep rerun starts a fresh run, not a resume
    cmd = [sys.executable, "-m", "benchmarks.bench_end_to_end", "--child", task, "--method", method,
           "--steps", str(steps), "--eval-episodes", str(eval_episodes), "--run-dir", str(run_dir),
           "--result", str(result), "--modes", mode, "--small" if small else "--no-small"] \
        + ([] if num_workers is None else ["--num-workers", str(num_workers)]) \
        + ([] if eval_every is None else ["--eval-every", str(eval_every)])
    print(f"-- {task}: {' '.join(cmd[1:])}", flush=True)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd)
    process_wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"end-to-end run of {task} failed with exit code {proc.returncode}")
    res = json.loads(result.read_text())
    summ, last = res["summary"], res["last_metrics"]
    loop_wall = float(summ.get("wall_s", 0.0)) or 1e-9
    row: dict[str, Any] = {"task": res["task"], "mode": mode, "method": method, "small": small,
                           "steps": summ["steps"], "host_actor": res.get("host_actor"),
                           "num_envs": res["num_envs"], "steps_per_s": float(last.get("steps_per_s", 0.0)),
                           "loop_wall_s": loop_wall, "process_wall_s": process_wall}
    for s in STAGES:
        row[f"time_{s}"] = float(summ.get(f"time_{s}", 0.0))
    row["time_other"] = max(loop_wall - sum(row[f"time_{s}"] for s in STAGES), 0.0)
    for s in (*STAGES, "other"):
        row[f"pct_{s}"] = 100 * row[f"time_{s}"] / loop_wall
    row.update(rss_self_mb=res["rss_self_mb"], rss_max_child_mb=res["rss_max_child_mb"],
               rss_peak_mb=res["rss_self_mb"] + res["rss_max_child_mb"],
               rss_tree_peak_mb=res["rss_tree_peak_mb"], rss_trainer_peak_mb=res["rss_trainer_peak_mb"],
               labels_used=summ.get("labels_used"), episode_return=summ.get("episode_return"))
    return row


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--full", action="store_true", help="real presets, all paper tasks, 100k steps")
    p.add_argument("--tasks", nargs="*", default=None)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--method", default="varp", help="varp, pebble, rlvlmf, ... (scripted teacher)")
    p.add_argument("--small", action="store_true", default=None, help="tiny nets (default unless --full)")
    p.add_argument("--no-small", dest="small", action="store_false", help="the real presets' nets")
    p.add_argument("--eval-episodes", type=int, default=None)
    p.add_argument("--num-workers", type=int, default=None,
                   help="env worker processes of the training pool (default: the run's, one per core)")
    p.add_argument("--eval-every", type=int, default=None, help="steps between evaluations (default: preset)")
    p.add_argument("--modes", nargs="*", default=["auto"], choices=list(MODES),
                   help="ways of acting/updating to run each task with (see the module docstring)")
    p.add_argument("--out", default="runs/benchmarks", help="directory of bench_end_to_end.json")
    p.add_argument("--keep", action="store_true", help="keep the run directories (under --out)")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    p.add_argument("--run-dir", default=None, help=argparse.SUPPRESS)
    p.add_argument("--result", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    small = (not args.full) if args.small is None else args.small
    steps = args.steps or (100_000 if args.full else 2_000)
    episodes = args.eval_episodes or (10 if args.full else 1)
    if args.child:
        _child(args.child, args.method, steps, small, episodes, args.run_dir, args.result, args.modes[0],
               args.num_workers, args.eval_every)
        return
    tasks = args.tasks or (list(PAPER_TASKS) if args.full else ["cheetah", "soccer"])
    Path(args.out).mkdir(parents=True, exist_ok=True)
    if args.keep:
        work = Path(args.out) / "end_to_end_runs"
        work.mkdir(exist_ok=True)
        rows = [run_task(t, args.method, steps, small, episodes, work, m, args.num_workers, args.eval_every)
                for t in tasks for m in args.modes]
    else:
        with tempfile.TemporaryDirectory(prefix="varp_e2e_") as tmp:
            rows = [run_task(t, args.method, steps, small, episodes, Path(tmp), m, args.num_workers,
                             args.eval_every) for t in tasks for m in args.modes]
    brief = [{k: r[k] for k in ("task", "mode", "num_envs", "steps", "steps_per_s", "process_wall_s")}
             | {f"%{s}": r[f"pct_{s}"] for s in (*STAGES, "other")}
             | {"peak_rss_all_mb": r["rss_tree_peak_mb"]} for r in rows]
    print_table(brief, f"whole loop, method {args.method}, scripted teacher, "
                       f"{'--small' if small else 'real presets'}, {steps:,} steps "
                       f"(stage shares in % of the loop's wall time)")
    write_json("bench_end_to_end", rows, out_dir=args.out, full=args.full, method=args.method,
               small=small, steps=steps, modes=args.modes, eval_every=args.eval_every)


if __name__ == "__main__":
    main()
