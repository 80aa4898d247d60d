"""Run every benchmark and print one summary table: ``python -m benchmarks.all [--full|--tiny]``.

Quick size (default) suits a 2-core CPU (a few minutes in all); ``--full`` passes ``--full`` to every
script (real sizes; hours on a CPU); ``--tiny`` is a smoke-test size for the tests (smallest
arguments each script accepts). Each script runs in its own subprocess with its output shown as it
goes; its JSON lands in ``--out`` (default ``runs/benchmarks``). The scripts that have no ``--out``
write to ``runs/benchmarks`` under their working directory, so they run in a scratch directory
under ``--out`` and their JSON is moved up. ``--only sac pool`` runs a subset.

Exit code 1 when a script failed or wrote no JSON, else 0. Times are never judged.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmarks.common import print_table

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Bench:
    name: str  # benchmarks.bench_<name>
    tiny: tuple[str, ...] = ()
    takes_out: bool = False
    json_full: str = ""  # the JSON's name under --full where the script names it differently

    def json_name(self, full: bool) -> str:
        return (full and self.json_full) or f"bench_{self.name}"


BENCHES = (
    Bench("sac", tiny=("--ks", "1", "10")),
    Bench("replay"),
    Bench("reward", tiny=("--tiny",), json_full="bench_reward_full"),
    Bench("sketch"),
    Bench("pool", tiny=("--tasks", "cheetah", "--workers", "1", "--steps", "20", "--no-render"),
          takes_out=True),
    Bench("end_to_end", tiny=("--tasks", "cheetah", "--steps", "400"), takes_out=True),
)


def _headline(name: str, doc: dict[str, Any]) -> str:
    """One number per benchmark for the summary (the JSON holds everything)."""
    rows = doc.get("rows", [])
    best = lambda key: max((r[key] for r in rows if isinstance(r.get(key), int | float)), default=None)
    if name == "sac" and best("updates_per_s") is not None:
        return f"best {best('updates_per_s'):,.0f} SAC updates/s"
    if name == "pool" and best("env_steps_per_s") is not None:
        return f"best {best('env_steps_per_s'):,.0f} env steps/s"
    if name == "end_to_end":
        return ", ".join(f"{r['task']} {r['steps_per_s']:,.0f} steps/s" for r in rows)
    if name == "sketch" and best("project_Mpts_per_s") is not None:
        return f"project up to {best('project_Mpts_per_s'):,.1f} Mpts/s"
    if name == "reward" and best("transitions_per_s") is not None:
        return f"up to {best('transitions_per_s'):,.0f} transitions/s"
    if name == "replay" and best("steps_per_s") is not None:
        return f"add up to {best('steps_per_s'):,.0f} steps/s"
    return ""


def run_one(b: Bench, mode: str, out: Path) -> dict[str, Any]:
    scratch = out / ".scratch" / b.name
    shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir(parents=True)
    args = ["--full"] if mode == "full" else list(b.tiny) if mode == "tiny" else []
    if b.takes_out:
        args += ["--out", str(out)]
    cmd = [sys.executable, "-m", f"benchmarks.bench_{b.name}", *args]
    json_path = out / f"{b.json_name(mode == 'full')}.json"
    json_path.unlink(missing_ok=True)  # so a stale file from an earlier run never counts
    print(f"\n##### {' '.join(cmd[1:])}", flush=True)
    path = os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))
    env = dict(os.environ, PYTHONPATH=path)
    t0 = time.perf_counter()
    rc = subprocess.run(cmd, cwd=scratch, env=env).returncode
    wall = time.perf_counter() - t0
    for f in (scratch / "runs" / "benchmarks").glob("*.json"):  # scripts without --out
        shutil.move(str(f), out / f.name)
    shutil.rmtree(scratch, ignore_errors=True)
    row: dict[str, Any] = {"benchmark": b.name, "exit": rc, "wall_s": wall, "rows": 0, "json": "missing",
                           "headline": ""}
    if json_path.exists():
        try:
            doc = json.loads(json_path.read_text())
            row.update(rows=len(doc.get("rows", [])), json=str(json_path))
            row["headline"] = _headline(b.name, doc)
        except (ValueError, KeyError, TypeError) as e:
            row["json"] = f"unreadable ({e})"
    row["status"] = "ok" if rc == 0 and row["rows"] > 0 else "FAILED"
    return row


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    size = p.add_mutually_exclusive_group()
    size.add_argument("--full", action="store_true", help="real sizes (pass --full to every script)")
    size.add_argument("--tiny", action="store_true", help="smoke-test sizes (used by the tests)")
    p.add_argument("--out", default="runs/benchmarks", help="directory of every benchmark's JSON")
    p.add_argument("--only", nargs="*", default=None, choices=[b.name for b in BENCHES])
    args = p.parse_args()
    mode = "full" if args.full else "tiny" if args.tiny else "quick"
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results = [run_one(b, mode, out) for b in BENCHES if not args.only or b.name in args.only]
    shutil.rmtree(out / ".scratch", ignore_errors=True)
    total = time.perf_counter() - t0
    print_table(results, f"benchmarks ({mode} size), {total:.0f} s in all")
    (out / "all.json").write_text(json.dumps({"mode": mode, "total_s": total, "results": results}, indent=2))
    failed = [r["benchmark"] for r in results if r["status"] != "ok"]
    if failed:
        print(f"FAILED: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
