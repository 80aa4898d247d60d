"""The record of a timed run, and the stage table made from such records.

``python -m experiments.speed_record record RUN_DIR --name NAME`` writes ``results/speed/NAME.json``: one
object with the run's task, method, steps, ``loop_s`` (the training loop's wall seconds in the process
that finished it, from ``summary.json``, plus those of earlier processes of a resumed run; the loop's
own JIT compiles are inside it, the install, imports and pool start are not), the stage seconds (the
loop's timers), the options that change the speed, the learning figures at the end, the hardware
(card, cores), the commit and the date. Run it on the machine that ran the run, right after it (the
hardware is read there).

``python -m experiments.speed_record table [results/speed]`` prints the markdown stage table of every
record (docs/results.md's speed section is made from it).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import time
from pathlib import Path
from typing import Any

STAGES = ("act", "env", "store", "sac", "feedback", "eval", "checkpoint")
OPTIONS = ("seed", "num_envs", "num_workers", "utd", "update_every", "host_actor", "async_updates",
           "async_eval", "reward_minibatches", "reward_dtype", "reward_epochs", "segment", "lam",
           "agent_term", "labeller")


def _commit() -> str:
    if os.environ.get("VARP_JAX_COMMIT"):
        return os.environ["VARP_JAX_COMMIT"]
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _card() -> str:
    import jax

    d = jax.devices()[0]
    return d.device_kind if d.platform != "cpu" else f"cpu ({d.device_kind})"


def _last(path: Path) -> dict[str, Any]:
    from varp_jax.run_io import read_jsonl

    rows = read_jsonl(path)
    return rows[-1] if rows else {}


def _stages(row: dict[str, Any]) -> dict[str, float]:
    return {k: float(row[f"time_{k}"]) for k in STAGES if f"time_{k}" in row}


def _processes(run_dir: Path, summary: dict[str, Any] | None
               ) -> tuple[dict[str, Any], float, dict[str, float], int]:
    """The run's end figures, and its loop and stage seconds summed over its processes (a run stopped
    and resumed: ``events.jsonl``'s ``resumed`` steps). A process that finished the run is
    ``summary``; any other is its last metrics row: its timers, and its wall time as its steps over
    its ``steps_per_s``, so the steps between that row and the stop (under ``log_every``) are not
    counted. Without ``summary`` (a stop writes none) the last metrics row stands for the run's end,
    marked ``stopped``. Returns ``(end, loop_s, stages, processes)``."""
    from varp_jax.run_io import read_jsonl

    starts = [0] + sorted(int(e["step"]) for e in read_jsonl(run_dir / "events.jsonl")
                          if e.get("event") == "resumed")
    rows = [r for r in read_jsonl(run_dir / "metrics.jsonl") if r.get("steps_per_s")]
    if summary is None:
        if not rows:
            raise SystemExit(f"error: {run_dir} has neither summary.json nor metrics rows: nothing to record")
        end = {**rows[-1], "steps": int(rows[-1]["step"]), "stopped": True}
        starts = [x for x in starts if x < end["steps"]]
        bounds = list(zip(starts, [*starts[1:], end["steps"]], strict=True))
        loop_s, stages = 0.0, {}
    else:
        end = summary
        bounds = list(zip(starts[:-1], starts[1:], strict=True))
        loop_s, stages = float(summary["wall_s"]), _stages(summary)
    for lo, hi in bounds:
        mine = [r for r in rows if lo < int(r["step"]) <= hi]
        if mine:
            loop_s += (int(mine[-1]["step"]) - lo) / float(mine[-1]["steps_per_s"])
            for k, v in _stages(mine[-1]).items():
                stages[k] = stages.get(k, 0.0) + v
    return end, loop_s, {k: stages[k] for k in STAGES if k in stages}, len(starts)


def record(run_dir: str | Path, name: str, out_dir: str | Path = "results/speed", *,
           command: str | None = None, card: str | None = None) -> dict[str, Any]:
    """Build the record of the finished (or stopped) run in ``run_dir`` and write ``out_dir/name.json``."""
    run_dir = Path(run_dir)
    summary_path = run_dir / "summary.json"
    summary, loop_s, stages, processes = _processes(
        run_dir, json.loads(summary_path.read_text()) if summary_path.exists() else None)
    config = json.loads((run_dir / "config.json").read_text())
    run = config.get("run", config)
    resolved = {**run, **{k: v for k, v in config.items() if not isinstance(v, dict)}}  # presets filled in
    last_eval = _last(run_dir / "eval.jsonl")
    steps, target = int(summary["steps"]), int(config.get("steps", run.get("steps") or 0))
    rec: dict[str, Any] = {
        "name": name,
        "task": run.get("task", config.get("task")),
        "method": run.get("method"),
        "steps": steps,
        "steps_target": target,
        "complete": bool(target) and steps >= target and not summary.get("stopped"),
        "loop_s": round(loop_s, 1),
        "steps_per_s": round(steps / loop_s, 1) if loop_s else None,
        "stages_s": {k: round(v, 1) for k, v in stages.items()},
        "processes": processes,
        "options": {k: resolved[k] for k in OPTIONS if k in resolved},
        "learning": {k: summary.get(k) for k in ("episode_return", "success", "labels_used", "misalignment")
                     if summary.get(k) is not None},
        "last_eval": {k: last_eval[k] for k in ("step", "eval_return", "eval_success") if k in last_eval},
        "hardware": {"card": card or _card(), "cores": os.cpu_count()},
        "commit": _commit(),
        "date": time.strftime("%Y-%m-%d"),
    }
    if command:
        rec["command"] = command
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(rec, indent=2) + "\n")
    return rec


def table(records_dir: str | Path = "results/speed") -> str:
    """The markdown stage table of every ``*.json`` record under ``records_dir`` (by name)."""
    recs = [json.loads(p.read_text()) for p in sorted(Path(records_dir).glob("*.json"))]
    if not recs:
        raise SystemExit(f"error: no records under {records_dir}")
    head = ["run", "card", "steps", "loop_s", "steps/s", *STAGES, "commit, date"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in recs:
        loop = r["loop_s"]
        st = r["stages_s"]
        stages = [f"{st[k]:.1f} ({100 * st[k] / loop:.0f} %)" if k in st else "-" for k in STAGES]
        steps = f"{r['steps']:,}" + ("" if r.get("complete") else f" of {r['steps_target']:,}")
        lines.append("| " + " | ".join([r["name"], r["hardware"]["card"], steps, f"{loop:.1f}",
                                        f"{r['steps_per_s']:,.0f}", *stages,
                                        f"`{r['commit'][:7]}`, {r['date']}"]) + " |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record", help="write results/speed/NAME.json for a run directory")
    r.add_argument("run_dir")
    r.add_argument("--name", required=True)
    r.add_argument("--out", default="results/speed")
    r.add_argument("--command", default=None, help="the command that ran it (stored as given)")
    t = sub.add_parser("table", help="print the stage table of the records")
    t.add_argument("records_dir", nargs="?", default="results/speed")
    a = p.parse_args()
    if a.cmd == "record":
        rec = record(a.run_dir, a.name, a.out, command=a.command)
        print(json.dumps(rec, indent=2))
    else:
        print(table(a.records_dir))


if __name__ == "__main__":
    main()
