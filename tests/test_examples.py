"""The scripts in examples/ run as they are (at their --tiny size) and write what they promise."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]


def run_example(name: str, *args: str, cwd: Path) -> str:
    env = {k: v for k, v in os.environ.items() if k != "OPENAI_API_KEY"}
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run([sys.executable, str(REPO / "examples" / name), *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, f"{name} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc.stdout


def test_sketch_rollout(tmp_path: Path) -> None:
    out = run_example("sketch_rollout.py", "--tiny", "--out", "sk/cheetah.png", cwd=tmp_path)
    img = cv2.imread(str(tmp_path / "sk" / "cheetah.png"))
    assert img is not None and img.shape == (96, 192, 3)  # frame | sketch side by side
    frame, sketch = img[:, :96].astype(int), img[:, 96:].astype(int)
    assert (np.abs(frame - sketch).sum(-1) > 60).sum() > 20  # the sketch drew something on the frame
    assert "30 steps" in out


def test_reward_from_pairs(tmp_path: Path) -> None:
    out = run_example("reward_from_pairs.py", "all", "--tiny", "--dir", "rw", cwd=tmp_path)
    pairs = np.load(tmp_path / "rw" / "pairs.npz")
    assert pairs["obs_a"].shape == (300, 20, 17) and pairs["act_b"].shape == (300, 20, 6)
    hard = pairs["label"] != 0.5
    # oracle labels: 1 exactly when b's true return is larger
    b_better = pairs["true_return_b"] > pairs["true_return_a"]
    np.testing.assert_array_equal(pairs["label"][hard] == 1, b_better[hard])
    assert cv2.imread(str(tmp_path / "rw" / "heldout_acc.png")) is not None
    acc = json.loads((tmp_path / "rw" / "heldout_acc.json").read_text())["heldout_acc"]
    assert len(acc) == 9 and max(acc[1:]) > 0.6, acc  # chance is 0.5
    assert "held-out accuracy" in out


def test_custom_task(tmp_path: Path) -> None:
    out = run_example("custom_task.py", "--tiny", "--out", "pm", cwd=tmp_path)
    run = tmp_path / "pm"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["steps"] == 1000 and summary["episodes"] == 20 and summary["labels_used"] > 0
    cfg_rows = [json.loads(x) for x in (run / "eval.jsonl").read_text().splitlines()]
    assert cfg_rows and "eval_success" in cfg_rows[-1]
    assert (run / "checkpoints" / "LATEST").exists() and "visible: True" in out
