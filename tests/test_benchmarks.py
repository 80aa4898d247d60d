"""Every benchmark script runs (``benchmarks.all --tiny``) and writes its JSON. No time is asserted."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.all import BENCHES

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> tuple[subprocess.CompletedProcess, Path]:
    out = tmp_path_factory.mktemp("bench")
    proc = subprocess.run([sys.executable, "-m", "benchmarks.all", "--tiny", "--out", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=1200)
    return proc, out


def test_all_exits_zero(tiny_run):
    proc, out = tiny_run
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    assert "benchmarks (tiny size)" in proc.stdout
    summary = json.loads((out / "all.json").read_text())
    assert {r["benchmark"] for r in summary["results"]} == {b.name for b in BENCHES}
    assert all(r["status"] == "ok" for r in summary["results"])


@pytest.mark.parametrize("bench", BENCHES, ids=lambda b: b.name)
def test_json_written(tiny_run, bench):
    _, out = tiny_run
    path = out / f"{bench.json_name(full=False)}.json"
    assert path.exists(), f"{path} missing"
    doc = json.loads(path.read_text())
    assert doc["benchmark"] == bench.json_name(full=False)
    assert doc["rows"] and all(isinstance(r, dict) for r in doc["rows"])
    hw = doc["hardware"]
    for key in ("cpu", "cpu_count", "jax_backend", "jax", "python"):
        assert key in hw
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True)
    if head.returncode == 0:  # the code that ran, though each script ran in a scratch directory
        assert doc["code"]["commit"] == head.stdout.strip() and doc["code"]["dirty"] in (True, False)


def test_nothing_left_behind(tiny_run):
    _, out = tiny_run
    assert not (out / ".scratch").exists()


def test_failure_is_reported(tmp_path):
    """A crashing script makes ``benchmarks.all`` exit non-zero (the script is made to fail via argv)."""
    code = ("import sys, benchmarks.all as a; "
            "a.BENCHES = (a.Bench('pool', tiny=('--tasks', 'no-such-task'), takes_out=True),); "
            f"sys.argv = ['all', '--tiny', '--out', {str(tmp_path)!r}]; sys.exit(a.main())")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 1, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "FAILED" in proc.stdout


@pytest.mark.unit
def test_exclusive_lock_blocks_a_second_holder(tmp_path):
    import fcntl

    from benchmarks.common import exclusive

    lock = tmp_path / "bench.lock"
    with exclusive(lock):
        with open(lock, "a") as other, pytest.raises(BlockingIOError):
            fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
    with open(lock, "a") as other:  # released on exit
        fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
    with exclusive(None):  # no lock file: a no-op
        pass


def test_tree_rss_sums_the_children(tmp_path):
    """The end-to-end benchmark's memory figure counts every worker: a child holding 200 MB adds
    about 200 MB to the tree's resident memory (ru_maxrss of the parent would not see it)."""
    import os
    import time

    from benchmarks.common import PeakTreeRSS, tree_rss_mb

    alone = tree_rss_mb(os.getpid())
    code = "import numpy as np, time; a = np.ones(200 * 2**20 // 8); print('ok', flush=True); time.sleep(30)"
    with PeakTreeRSS(0.05) as mem:
        child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
        try:
            assert child.stdout.readline().strip() == "ok"
            time.sleep(0.3)
            with_child = tree_rss_mb(os.getpid())
        finally:
            child.kill()
            child.wait()
    assert with_child - alone > 190, (alone, with_child)
    assert mem.peak_mb >= with_child - 5


def test_end_to_end_full_runs_the_real_presets(tmp_path):
    """``--full`` children train the presets' networks (they used to fall back to ``--small``: the
    child re-derived it from a ``--full`` it was never given)."""
    from benchmarks.bench_end_to_end import main

    main(["--full", "--tasks", "cheetah", "--steps", "200", "--eval-episodes", "1", "--keep",
          "--out", str(tmp_path)])
    cfg = json.loads((tmp_path / "end_to_end_runs" / "cheetah-auto-run" / "config.json").read_text())
    assert cfg["run"]["small"] is False and cfg["num_envs"] == 16
    assert "1024" in str(cfg["sac"]["hidden"])  # DMC's 2x1024, not --small's 32x32
    rows = json.loads((tmp_path / "bench_end_to_end.json").read_text())["rows"]
    # the workers count: the tree's peak is above the trainer's own (ru_maxrss, rss_self_mb, is not a
    # fair comparison: the child inherits this test process's high-water mark)
    assert rows[0]["small"] is False and rows[0]["rss_tree_peak_mb"] > rows[0]["rss_trainer_peak_mb"] + 100


def test_update_flops_follow_the_network_and_batch_sizes():
    """``bench_sac.update_flops`` (XLA's count for one fused step) is at least the critics' forward
    matmuls, and doubles with the batch (the matmuls dominate)."""
    import dataclasses

    import jax

    from benchmarks.bench_sac import _data, update_flops
    from varp_jax import sac

    def flops(hidden: int, batch: int) -> float:
        cfg = dataclasses.replace(sac.sac_preset("metaworld"), hidden=(hidden, hidden), batch_size=batch)
        state = sac.init(jax.random.key(0), 39, 4, cfg)
        return update_flops(cfg, state, _data(jax.random.key(1), 39, 4, 1000))

    base = flops(128, 64)
    # two critics, one forward each on (obs, act), 2 flops per multiply-add
    assert base > 2 * 2 * 64 * (43 * 128 + 128 * 128 + 128)
    assert 1.7 < flops(128, 128) / base < 2.3
    assert flops(256, 64) / base > 2.5  # the 128x128 layer quadruples


def test_surf_bench_counts_the_unlabelled_minibatch_and_times_a_group(capsys):
    """``bench_reward.bench_surf`` (SURF's reward step): XLA's FLOP count of one run's step covers at
    least the forward matmuls of every member over the labelled AND the ``mu`` times larger unlabelled
    minibatch (both segments, every step of them), and a group of 2 runs is timed in one call."""
    from benchmarks.bench_reward import bench_surf

    rows = bench_surf(runs=(1, 2), variants=("float32",), labelled=130, unlabelled=256, t=20,
                      hidden=(16,), epochs=1, repeats=1, progress=True)
    assert [r["runs"] for r in rows] == [1, 2]
    lines = [x for x in capsys.readouterr().out.splitlines() if x.startswith("[surf] ")]
    assert [x.split(" ms")[0] for x in lines] == [  # a line a row, printed as it is measured
        f"[surf] float32, {r['runs']} run(s): {r['ms_per_step']:.2f}" for r in rows]
    assert all(r["steps"] == 2 and r["ms_per_step"] > 0 for r in rows)  # ceil(130 / 128) minibatches
    members, bs, mu, obs_act = 3, 128, 4, 30
    rows_per_step = members * (bs + mu * bs) * 2 * 20
    assert rows[0]["gflop_per_run_step"] * 1e9 > rows_per_step * 2 * (obs_act * 16 + 16)


def test_bench_sac_group_rows():
    """``bench_sac.bench_group``: one row per (variant, R) with the run-updates it measured, R = 1 the
    reference of its variant, and XLA's FLOP count the same for every R of a variant."""
    import dataclasses

    from benchmarks.bench_sac import bench_group
    from varp_jax import sac

    cfg = dataclasses.replace(sac.sac_preset("walker"), hidden=(16, 16), batch_size=8)
    out = bench_group(cfg, 24, 6, [1, 2], k=3, variants=["f32", "bf16"], capacity=50, repeats=1)
    rows = out["rows"]
    assert [(r["variant"], r["runs"]) for r in rows] == [("f32", 1), ("f32", 2), ("bf16", 1), ("bf16", 2)]
    assert all(r["run_updates_per_s"] > 0 and r["K"] == 3 for r in rows)
    assert [r["vs_1_run"] for r in rows if r["runs"] == 1] == [1.0, 1.0]
    assert rows[0]["mflop_per_update"] == rows[1]["mflop_per_update"]
    assert out["profile"] is None
