"""MJX against the CPU (dm_control) backend: SAC on the true reward, the same settings, on a CPU.

    python scripts/backend_compare.py [--task walker] [--steps 150000] [--seeds 0 1] [--hidden 256]
        [--batch 256] [--num-envs 16] [--utd 0.25] [--backends cpu mjx] [--method sac]
        [--out runs/backend-compare]

A learning check of the MJX backend that fits this machine's 2 cores: for each seed and backend it runs
SAC on the environment's true reward with a smaller network than the DMC preset (``--hidden`` x 2,
``--batch``), the same number of environments and the same update ratio on both backends, and prints the
deterministic evaluation returns side by side. Each run is an ordinary run directory (``eval.jsonl``,
``metrics.jsonl``), resumable with the same command, so the table can be plotted with
``python -m experiments.plot``. The full-size comparison (the presets, 500k steps) is
``scripts/device/mjx_walker.sh`` on the GPU machine. ``--method varp`` (or ``pebble``) compares the
backends on the learned reward instead, with the scripted teacher and the task's feedback preset.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

from varp_jax.config import RunConfig
from varp_jax.launch import make_trainer
from varp_jax.run_io import read_jsonl
from varp_jax.train import resolve


def _tag(a: argparse.Namespace) -> str:
    """The method in the run directory's name, none for SAC (the directories of earlier comparisons)."""
    return "" if a.method == "sac" else f"-{a.method}"


def run_one(task: str, backend: str, seed: int, a: argparse.Namespace) -> list[dict]:
    out = Path(a.out) / f"{task}{_tag(a)}-{backend}-s{seed}"
    cfg = RunConfig(task=task, method=a.method, backend=backend, seed=seed, steps=a.steps,
                    num_envs=a.num_envs, utd=a.utd, eval_every=a.eval_every,
                    checkpoint_every=a.eval_every, out=str(out), resume=True, progress=False)
    r = resolve(cfg)
    net = dataclasses.replace(r.sac, hidden=(a.hidden, a.hidden), batch_size=a.batch)
    r = dataclasses.replace(r, sac=net)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(r.to_json(), indent=2))
    t0 = time.time()
    make_trainer(r).run()
    print(f"{task} {backend} seed {seed}: {time.time() - t0:.0f} s", flush=True)
    return read_jsonl(out / "eval.jsonl")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="walker")
    ap.add_argument("--steps", type=int, default=150_000)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--backends", nargs="+", default=["cpu", "mjx"])
    ap.add_argument("--method", default="sac", choices=["sac", "pebble", "varp"])
    ap.add_argument("--hidden", type=int, default=256)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--num-envs", type=int, default=16)
    ap.add_argument("--utd", type=float, default=0.25)
    ap.add_argument("--eval-every", type=int, default=25_000)
    ap.add_argument("--out", default="runs/backend-compare")
    a = ap.parse_args()
    table: dict[str, list[tuple[int, float]]] = {}
    for seed in a.seeds:
        for b in a.backends:
            rows = run_one(a.task, b, seed, a)
            table[f"{b} s{seed}"] = [(int(x["step"]), float(x["eval_return"])) for x in rows]
    # the k-th evaluation of each run (MJX evaluates at the first chunk boundary past each --eval-every)
    print("\n| evaluation at step | " + " | ".join(table) + " |\n|---|" + "---|" * len(table))
    for k in range(max(len(v) for v in table.values())):
        steps = sorted({v[k][0] for v in table.values() if k < len(v)})
        vals = [f"{v[k][1]:.0f}" if k < len(v) else "" for v in table.values()]
        print(f"| {' / '.join(f'{s:,}' for s in steps)} | " + " | ".join(vals) + " |")
    (Path(a.out) / f"{a.task}{_tag(a)}_table.json").write_text(json.dumps(table, indent=2))

if __name__ == "__main__":
    main()
