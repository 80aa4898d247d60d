"""``experiments/sweep.py``: grid expansion and validation (fast, no Ray) and a two-trial sweep on a
local Ray (needs Ray: ``pip install -e '.[sweep]'``)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from experiments import sweep


def write_config(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_grid_expansion_from_toml(tmp_path: Path) -> None:
    cfg = write_config(tmp_path / "grid.toml", f"""
name = "grid"
tasks = ["soccer", "drawer-open"]
methods = ["varp", "pebble"]
seeds = [0, 1, 2]
lams = [0.0, 0.01]
gpus_per_trial = 0.25
cpus_per_trial = 4
out = "{tmp_path / 'sw'}"

[base]
steps = 100000
small = false
""")
    spec = sweep.load_spec(cfg)
    trials = sweep.expand(spec)
    # varp: 2 lams x 3 seeds, pebble: its preset lam x 3 seeds; per task
    assert len(trials) == 2 * (2 * 3 + 3)
    names = [t.name for t in trials]
    assert names[:7] == ["soccer-varp-lam0-s0", "soccer-varp-lam0-s1", "soccer-varp-lam0-s2",
                         "soccer-varp-lam0.01-s0", "soccer-varp-lam0.01-s1", "soccer-varp-lam0.01-s2",
                         "soccer-pebble-lam0-s0"]
    t = trials[4]
    assert (t.task, t.method, t.lam, t.seed) == ("soccer-v3", "varp", 0.01, 1)
    assert t.cfg.steps == 100_000 and t.cfg.small is False and t.cfg.lam == 0.01 and t.cfg.progress is False
    assert t.out == tmp_path / "sw" / "soccer-varp-lam0.01-s1"
    assert all(x.cfg.lam is None for x in trials if x.method == "pebble")  # preset lam
    env = sweep.trial_env(spec)
    assert env["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false" and "JAX_PLATFORMS" not in env
    # nothing ran, so every trial is to do; a dry run of the CLI prints the grid and exits 0
    assert len(sweep.plan(trials, resume=False)) == len(trials)
    assert sweep.main(sweep.SweepArgs(config=str(cfg), dry_run=True)) == 0
    assert not (tmp_path / "sw").exists()


def test_json_config_and_base_lam(tmp_path: Path) -> None:
    cfg = write_config(tmp_path / "s.json", json.dumps({
        "name": "j", "tasks": ["cheetah"], "methods": ["varp", "sac"], "seeds": [3],
        "base": {"lam": 0.5, "small": True}, "out": str(tmp_path / "o")}))
    trials = sweep.expand(sweep.load_spec(cfg))
    assert [t.name for t in trials] == ["cheetah-varp-lam0.5-s3", "cheetah-sac-lam0.5-s3"]
    assert sweep.trial_env(sweep.load_spec(cfg))["JAX_PLATFORMS"] == "cpu"  # no GPU asked for


@pytest.mark.parametrize("raw, message", [
    ({"tasks": ["cheetahh"]}, "cheetahh"),  # a typo in a task name
    ({"methods": ["pebbel"]}, "unknown method 'pebbel'"),
    ({"base": {"stpes": 10}}, "no field 'stpes'"),
    ({"base": {"steps": "10"}}, "base.steps"),
    ({"base": {"seed": 1}}, "set by the sweep"),
    ({"lams": [0.1], "base": {"lam": 0.2}}, "not both"),
    ({"seeds": [0, 0]}, "twice"),
    ({"gpu_per_trial": 1}, "unknown sweep key"),
    ({"imports": ["no_such_module_xyz"]}, "cannot import"),
])
def test_bad_config_fails_before_ray(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, raw: dict,
                                     message: str) -> None:
    def no_ray():
        raise AssertionError("Ray was started for an invalid sweep")

    monkeypatch.setattr(sweep, "_import_ray", no_ray)
    good = {"name": "bad", "tasks": ["cheetah"], "methods": ["pebble"], "seeds": [0],
            "out": str(tmp_path / "o")}
    with pytest.raises(SystemExit, match=message) as e:
        sweep.run_sweep(sweep.parse_spec({**good, **raw}))
    assert str(e.value.code).startswith("error:")
    assert not (tmp_path / "o").exists()


def test_imports_make_custom_tasks_known(tmp_path: Path) -> None:
    from tests.test_extensions import TASK

    spec = sweep.parse_spec({"name": "c", "tasks": [TASK], "methods": ["pebble"], "out": str(tmp_path),
                             "imports": ["tests.test_extensions"]})
    (t,) = sweep.expand(spec)
    assert t.task == TASK and t.name == f"{TASK}-pebble-lam0-s0"


def test_existing_run_needs_resume(tmp_path: Path) -> None:
    spec = sweep.parse_spec({"name": "x", "tasks": ["cheetah"], "methods": ["pebble"], "seeds": [0, 1],
                             "out": str(tmp_path)})
    trials = sweep.expand(spec)
    trials[0].out.mkdir()
    old = {"task": "cheetah-run", "run": {"method": "pebble"}}
    (trials[0].out / "config.json").write_text(json.dumps(old))
    with pytest.raises(SystemExit, match="--resume"):
        sweep.plan(trials, resume=False)
    todo = sweep.plan(trials, resume=True)  # the started trial continues, the new one starts
    assert [(t.seed, t.cfg.resume) for t in todo] == [(0, True), (1, False)]


def test_missing_ray_message(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(__import__("sys").modules, "ray", None)  # makes `import ray` fail
    with pytest.raises(SystemExit, match=r"pip install -e '\.\[sweep\]'"):
        sweep._import_ray()


def test_two_trial_sweep_on_local_ray(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    try:
        import ray
    except ImportError:
        pytest.fail("Ray is not installed; the sweep tests need it: pip install -e '.[sweep]'")
    cfg = write_config(tmp_path / "tiny.json", json.dumps({
        "name": "tiny", "tasks": ["cheetah"], "methods": ["pebble"], "seeds": [0, 1],
        "base": {"small": True, "steps": 2000, "eval_episodes": 1},
        "cpus_per_trial": 1, "gpus_per_trial": 0, "out": str(tmp_path / "sweep")}))
    spec = sweep.load_spec(cfg)
    try:
        res = sweep.run_sweep(spec, num_cpus=2, init_kwargs={"include_dashboard": False})
    finally:
        if ray.is_initialized():
            ray.shutdown()
    assert res["errors"] == {}
    out = tmp_path / "sweep"
    for s in (0, 1):
        summary = json.loads((out / f"cheetah-pebble-lam0-s{s}" / "summary.json").read_text())
        assert summary["steps"] >= 2000
    with (out / "results.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["seed"]) for r in rows] == [0, 1]
    assert all(r["status"] == "done" and r["task"] == "cheetah-run" and r["method"] == "pebble"
               and float(r["eval_return"]) >= 0 and int(r["labels_used"]) > 0 for r in rows)
    with (out / "summary.csv").open() as f:
        (group,) = list(csv.DictReader(f))
    assert group["seeds"] == "2" and group["eval_return_std"] != ""
    md = (out / "results.md").read_text()
    assert "Mean ± std over seeds" in md and "cheetah-run" in md
    assert (out / "plots" / "return.png").exists()

    # --resume on a finished sweep runs nothing (Ray is not even started) and rewrites the tables
    def no_ray():
        raise AssertionError("Ray started although every trial is done")

    monkeypatch.setattr(sweep, "_import_ray", no_ray)
    (out / "results.csv").unlink()
    again = sweep.run_sweep(spec, resume=True)
    assert again["todo"] == [] and len(again["rows"]) == 2 and (out / "results.csv").exists()
