"""Run groups against one run: the wall clock of a group of K runs (``experiments.run --seeds ...
--lams ... --agent-terms ...``, one process) against one run of the same settings, measured alongside.

    python -m benchmarks.bench_group [--ks 1 4 20] [--task cheetah] [--steps 2000] [--backend cpu]
        [--full] [--out results/speed] [--name NAME]

The K runs are the locomotion study's group: PEBBLE, the paper, penalise and relative forms (at the
study's lams), cycled over as many seeds as K needs (K = 4: one seed of each; K = 20: five seeds).
Quick size: ``--small`` networks (2 environments a run). ``--full``: the study's sizes (the DMC
preset networks; on CPU environments the locomotion study's 16 environments a run, 1/8 update per
step, the host actor and asynchronous evaluations; 20,000 steps unless ``--steps``, so one feedback
session, at 16,000), for the GPU machine. Each K is measured once, right after one run alone of the
same settings, both as fresh processes (their compilation included; the persistent compilation cache
is off). Each measurement is written to ``<out>/group-<name>-k<K>.json`` with ``runs``, ``steps``,
``wall_s`` (the group's process), ``wall_s_one`` (the lone run's), ``loop_s`` / ``loop_s_one`` (the
training loops', from summary.json), ``ratio`` (wall_s / wall_s_one), ``stages_s`` /
``stages_s_one`` (the loops' stage timers: act, env, store, sac, feedback, eval, checkpoint),
``backend``, ``hardware``, ``commit`` and ``date``.
Times are measured, never judged.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: (name, lam, form) of the locomotion study's PEBBLE cell and its three agent-term cells
VARIANTS = (("pebble", 0.0, "paper"), ("paper", 0.001, "paper"), ("penalise", 0.001, "penalise"),
            ("relative", 0.01, "relative"))


def group_args(k: int) -> list[str]:
    """The ``experiments.run`` flags of a group of ``k`` runs: the variants cycled over seeds."""
    n_var = min(k, len(VARIANTS))
    if k % n_var:
        raise SystemExit(f"error: K = {k}: a group is variants x seeds; use 1, 2, 3, or a multiple of 4")
    seeds = ",".join(str(s) for s in range(k // n_var))
    v = VARIANTS[:n_var]
    return ["--seeds", seeds, "--lams", ",".join(str(x[1]) for x in v),
            "--agent-terms", ",".join(x[2] for x in v), "--run-names", ",".join(x[0] for x in v)]


def timed(argv: list[str], out: Path) -> tuple[float, float, dict[str, float]]:
    """Wall seconds of one ``experiments.run`` process, its longest loop ``wall_s`` (summary.json) and
    the loop's stage timers (``time_*``: the runs of one process share them, so any run's)."""
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "experiments.run", *argv, "--out", str(out)], cwd=REPO,
                       capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        tail = f"{r.stdout[-2000:]}\n{r.stderr[-2000:]}"
        raise SystemExit(f"error: experiments.run failed ({r.returncode}):\n{tail}")
    sums = [json.loads(p.read_text()) for p in sorted(out.rglob("summary.json"))]
    loops = [x.get("wall_s", float("nan")) for x in sums]
    stages = {k.removeprefix("time_"): round(float(v), 2) for k, v in (sums[0] if sums else {}).items()
              if k.startswith("time_")}
    return wall, max(loops, default=float("nan")), stages


def commit() -> str:
    if os.environ.get("VARP_JAX_COMMIT"):
        return os.environ["VARP_JAX_COMMIT"]
    r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True)
    return r.stdout.strip() or "unknown"


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ks", type=int, nargs="+", default=[1, 4, 20])
    ap.add_argument("--task", default="cheetah")
    ap.add_argument("--steps", type=int, default=None, help="default: 2,000 (quick) or 20,000 (--full)")
    ap.add_argument("--backend", choices=("cpu", "mjx"), default="cpu")
    ap.add_argument("--full", action="store_true", help="the locomotion study's sizes (for the GPU)")
    ap.add_argument("--out", default="results/speed")
    ap.add_argument("--name", default=None, help="default: <task>-<backend>-<quick|full>")
    a = ap.parse_args(argv)
    steps = a.steps or (20_000 if a.full else 2_000)
    base = ["--task", a.task, "--method", "pebble", "--labeller", "scripted", "--steps", str(steps),
            "--backend", a.backend, "--no-progress", "--compile-cache", "", "--eval-episodes", "2",
            "--eval-every", str(steps)]
    if a.full:
        base += ["--log-every", str(steps // 4)]
        if a.backend == "cpu":  # studies/locomotion.toml's schedule on CPU environments
            base += ["--num-envs", "16", "--utd", "0.125", "--host-actor", "True", "--async-eval"]
    else:
        base += ["--small", "--log-every", str(steps // 4), "--checkpoint-every", str(steps)]
    sys.path.insert(0, str(REPO))
    from experiments.study import hardware

    hw = hardware()
    name = a.name or f"{a.task}-{a.backend}-{'full' if a.full else 'quick'}"
    outdir = Path(a.out)
    outdir.mkdir(parents=True, exist_ok=True)
    rows = []
    for k in a.ks:
        gargs = group_args(k)
        with tempfile.TemporaryDirectory(prefix="bench_group_") as tmp:
            one = Path(tmp) / "one"
            wall_one, loop_one, st_one = timed([*base, "--lam", "0.01", "--agent-term", "relative"], one)
            shutil.rmtree(one)
            wall_k, loop_k, st_k = timed([*base, *gargs], Path(tmp) / "group")
        row = dict(name=name, runs=k, steps=steps, wall_s=round(wall_k, 2), wall_s_one=round(wall_one, 2),
                   loop_s=round(loop_k, 2), loop_s_one=round(loop_one, 2), ratio=round(wall_k / wall_one, 3),
                   stages_s=st_k, stages_s_one=st_one,
                   backend=a.backend, size="full" if a.full else "quick", task=a.task, group=gargs,
                   hardware=dict(hw, card=hw.get("jax_device_kind")), commit=commit(),
                   date=dt.datetime.now(dt.UTC).isoformat(timespec="seconds"))
        (outdir / f"group-{name}-k{k}.json").write_text(json.dumps(row, indent=2) + "\n")
        rows.append(row)
        print(f"K = {k:>2}: group {wall_k:7.1f} s (loop {loop_k:7.1f} s), one run {wall_one:7.1f} s "
              f"(loop {loop_one:7.1f} s): {wall_k / wall_one:.2f}x the wall clock of one run", flush=True)
    return rows


if __name__ == "__main__":
    main()
