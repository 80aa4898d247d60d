"""Re-records the fixtures of ``tests/test_pipeline.py``'s recorded-run tests (run from the repo root:
``python tests/data/record_small_runs.py``). Only for a deliberate change of the training run's numbers:
the fixtures pin what the code gave when they were written.

* ``small_runs.jsonl``: the metrics and evaluation rows of the ``--small`` cheetah runs of
  ``test_pipeline.small_cfg`` (pebble and varp, scripted teacher, seed 0, CPU), without the wall-clock
  keys (``time``, ``steps_per_s``, ``time_*``).
* ``recorded_on.json``: the machine they were recorded on (CPU model, vector units, jax version); the
  floats are compared only on a machine like it.
* ``old_checkpoint/``: the run directory of a varp run of 2,500 steps as it stood at its checkpoint at
  step 2,000 (after the first feedback session), and ``old_checkpoint_rows.jsonl``: the rows that the
  uninterrupted run wrote, to the end.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
CKPT_STEPS, CKPT_AT = 2500, 2000


def main() -> None:
    sys.path.insert(0, str(REPO))
    from experiments import run as run_cli
    from tests.test_pipeline import machine, rows_of, small_cfg

    (HERE / "recorded_on.json").write_text(json.dumps(machine()) + "\n")
    with tempfile.TemporaryDirectory() as tmp:
        rows = []
        for method in ("pebble", "varp"):
            out = Path(tmp) / method
            run_cli.main(small_cfg(out, method))
            rows += rows_of(out, method=method)
        (HERE / "small_runs.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))

        out = Path(tmp) / "ckpt"
        run_cli.main(small_cfg(out, "varp", steps=CKPT_STEPS, checkpoint_every=CKPT_AT))
        (HERE / "old_checkpoint_rows.jsonl").write_text(
            "".join(json.dumps(r) + "\n" for r in rows_of(out)))
        dst = HERE / "old_checkpoint"
        shutil.rmtree(dst, ignore_errors=True)
        (dst / "checkpoints").mkdir(parents=True)
        name = f"step_{CKPT_AT:09d}"
        shutil.copytree(out / "checkpoints" / name, dst / "checkpoints" / name)
        (dst / "checkpoints" / "LATEST").write_text(name)
        for f in ("config.json", "labels.jsonl", "metrics.jsonl", "eval.jsonl"):
            lines = [x for x in (out / f).read_text().splitlines()
                     if f == "config.json" or json.loads(x).get("step", 0) <= CKPT_AT]
            (dst / f).write_text("".join(x + "\n" for x in lines))


if __name__ == "__main__":
    main()
