"""``experiments/study.py`` and ``experiments/study_report.py``: the ci_small study end to end (two
cells, two seeds, ``--small``), the resume decisions, harvesting, the statistics and verdict rules on
hand-made numbers, and the errors for bad study files."""

from __future__ import annotations

import datetime as dt
import json
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from experiments import study as st
from experiments import study_report as rep
from experiments import study_stats as ss
from experiments.study_check import check_seed
from varp_jax.run_io import read_jsonl

ROOT = Path(__file__).resolve().parents[1]
CI_SMALL = ROOT / "studies" / "ci_small.toml"


# ---------------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def ci_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    tmp = tmp_path_factory.mktemp("study")
    lines: list[str] = []
    t0 = time.time()
    rc = st.run_study(st.load_study(CI_SMALL), small=True, jobs=2, results=tmp / "results", runs=tmp / "runs",
                      log=lines.append)  # --jobs 2: both cells at once
    wall = time.time() - t0
    print(f"ci_small study run: {wall:.1f} s")
    return dict(tmp=tmp, rc=rc, lines=lines, wall=wall, results=tmp / "results" / "ci_small",
                runs=tmp / "runs" / "ci_small")


def test_ci_small_results_tree(ci_run: dict) -> None:
    assert ci_run["rc"] == 0, "\n".join(ci_run["lines"])
    res: Path = ci_run["results"]
    study = st.load_study(CI_SMALL)
    assert sorted(p.name for p in res.iterdir()) == sorted(study.cell_names)
    for cell in study.cell_names:
        assert sorted(p.name for p in (res / cell).iterdir()) == ["seed0", "seed1"]
        for s in (0, 1):
            d = res / cell / f"seed{s}"
            assert sorted(p.name for p in d.iterdir()) == sorted(st.HARVEST_FILES)
            conf = json.loads((d / "config.json").read_text())
            assert conf["run"]["seed"] == s and conf["run"]["small"] is True
            info = conf["study"]
            assert info["status"] == "done" and info["steps_reached"] == 1000
            proc = info["processes"][-1]
            assert re.fullmatch(r"[0-9a-f]{40}", proc["commit"]) and isinstance(proc["dirty"], bool)
            assert proc["returncode"] == 0 and "--seeds 0,1" in proc["command"]
            assert proc["hardware"]["cpu_count"] >= 1 and proc["hardware"]["jax_platform"] == "cpu"
            assert read_jsonl(d / "eval.jsonl")[-1]["step"] == 1000
    assert not list(res.rglob("checkpoints")) and not list(res.rglob("step_*"))
    assert list((ci_run["runs"] / "cheetah-sac" / "s0" / "checkpoints").glob("step_*"))  # left in runs/
    starts = [x for x in ci_run["lines"] if x.startswith("[start]")]
    assert len(starts) == 2 and all("seeds 0,1 (new)" in x for x in starts)


def test_second_run_does_nothing(ci_run: dict) -> None:
    lines: list[str] = []
    rc = st.run_study(st.load_study(CI_SMALL), small=True, results=ci_run["tmp"] / "results",
                      runs=ci_run["tmp"] / "runs", log=lines.append)
    assert rc == 0 and "nothing to run" in lines[-1]
    assert not any(x.startswith("[start]") for x in lines)


def _table_row(md: str, heading: str, cell: str) -> list[str]:
    section = md.split(f"### {heading}", 1)[1]
    row = next(x for x in section.splitlines() if x.startswith(f"| `{cell}`"))
    return [c.strip() for c in row.strip("|").split("|")]


def test_ci_small_report(ci_run: dict) -> None:
    out = ci_run["tmp"] / "report"
    path = rep.write_report(st.load_study(CI_SMALL), ci_run["results"], out)
    md = path.read_text()
    for cell in ("cheetah-sac", "cheetah-pebble"):
        finals = [read_jsonl(ci_run["results"] / cell / f"seed{s}" / "eval.jsonl")[-1]["eval_return"]
                  for s in (0, 1)]
        row = _table_row(md, "cheetah: return", cell)
        assert row[1] == f"{np.mean(finals):.4g}"
        e = ss.estimate(finals)
        lo, hi = e.mean_ci
        assert row[2] == f"[{lo:.4g}, {hi:.4g}]†" and min(finals) <= lo <= hi <= max(finals)
        assert row[4:6] == ["2/2", "1,000"]
    for link in re.findall(r"!\[[^]]*\]\(([^)]+)\)", md):
        assert (out / link).is_file() and not Path(link).is_absolute()
    assert "cheetah-return.png" in md
    # the claims table: a verdict for the return claim, none for the misalignment claim (no rows)
    claims = md.split("## Claims", 1)[1]
    assert "**no data: no verdict**" in claims
    assert re.search(r"\*\*(within|below|above|undecided)\*\*", claims)
    again = rep.write_report(st.load_study(CI_SMALL), ci_run["results"], out).read_text()
    assert again == md  # deterministic


# ---------------------------------------------------------------------------------- resume decisions


def _study(tmp: Path, text: str) -> st.Study:
    p = tmp / "s.toml"
    p.write_text(text)
    return st.load_study(p)


TWO_CELLS = """
name = "t"
seeds = [0, 1, 2, 3, 4]
min_seeds = 3
[defaults]
task = "cheetah"
steps = 1000
[[cells]]
name = "a"
method = "pebble"
lam = 0.0
[[cells]]
name = "b"
method = "sac"
"""


def _fake_run(d: Path, *, steps: int = 0, ckpt: int | None = None, done: bool = False) -> None:
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"task": "cheetah-run", "run": {"method": "pebble"}}))
    rows = [{"step": s, "eval_return": float(s)} for s in range(500, steps + 1, 500)]
    (d / "eval.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (d / "metrics.jsonl").write_text("".join(json.dumps({"step": r["step"]}) + "\n" for r in rows))
    if ckpt is not None:
        (d / "checkpoints" / f"step_{ckpt:09d}").mkdir(parents=True)
        (d / "checkpoints" / f"step_{ckpt:09d}" / "host.pkl").write_bytes(b"x")
    if done:
        (d / "summary.json").write_text(json.dumps({"steps": steps}))


def test_resume_decisions(tmp_path: Path) -> None:
    s = _study(tmp_path, TWO_CELLS)
    paths = st.Paths(tmp_path / "results" / "t", tmp_path / "runs" / "t")
    a = s.cell("a")
    _fake_run(paths.result("a", 0), steps=1000, done=True)  # complete in results
    _fake_run(paths.run("a", 1), steps=1000, ckpt=1000, done=True)  # finished, never harvested
    _fake_run(paths.run("a", 2), steps=500, ckpt=500)  # killed after its first checkpoint
    _fake_run(paths.run("a", 3))  # killed before any checkpoint
    states = st.seed_states(paths, a, s.seeds)
    assert [(x.state, x.step) for x in states] == [("done", 0), ("harvest", 0), ("resume", 500),
                                                   ("resume", 0), ("new", 0)]
    ls = st.launches(paths, a, states)
    # seeds at different steps cannot share one lockstep process: one process per step, furthest first
    assert [(x.seeds, x.resume, x.step) for x in ls] == [((2,), True, 500), ((3, 4), True, 0)]
    for x, seeds in zip(ls, ("2", "3,4"), strict=True):
        argv = x.argv
        assert argv[1:3] == ["-m", "experiments.run"] and "--resume" in argv
        assert argv[argv.index("--seeds") + 1] == seeds
        assert argv[argv.index("--out") + 1] == str(paths.cell_run("a"))
        assert argv[argv.index("--lam") + 1] == "0.0" and argv[argv.index("--steps") + 1] == "1000"
    # a cell that never ran: one process for every seed, no --resume
    fresh = st.launches(paths, s.cell("b"), st.seed_states(paths, s.cell("b"), s.seeds))
    assert len(fresh) == 1 and fresh[0].seeds == s.seeds and "--resume" not in fresh[0].argv
    # the dry run harvests nothing and runs nothing
    lines: list[str] = []
    assert st.run_study(s, dry_run=True, results=tmp_path / "results", runs=tmp_path / "runs",
                        log=lines.append) == 0
    assert not paths.result("a", 1).exists()
    assert any("--seeds 3,4" in x and "--resume" in x for x in lines)


def test_harvest_partial_and_provenance(tmp_path: Path) -> None:
    s = _study(tmp_path, TWO_CELLS)
    paths = st.Paths(tmp_path / "results" / "t", tmp_path / "runs" / "t")
    _fake_run(paths.run("a", 2), steps=1500, ckpt=1000)
    run = paths.run("a", 2)
    t0 = 1_798_000_000.0
    for n in ("eval.jsonl", "metrics.jsonl"):  # rows written at t0 + step / 100 s
        rows = [dict(r, time=t0 + r["step"] / 100) for r in read_jsonl(run / n)]
        (run / n).write_text("".join(json.dumps(r) + "\n" for r in rows))
    date = lambda t: dt.datetime.fromtimestamp(t, dt.UTC).isoformat(timespec="seconds")
    prov = {"commit": "0" * 40, "dirty": False, "command": "x", "returncode": 130, "date": date(t0),
            "wall_s": 20.0, "hardware": {"jax_device_kind": "cpu"}}
    assert st.harvest(paths, s.cell("a"), [2, 3], prov) == ["seed 2: partial at step 1,500"]
    d = paths.result("a", 2)
    assert sorted(p.name for p in d.iterdir()) == ["config.json", "eval.jsonl", "metrics.jsonl"]
    info = json.loads((d / "config.json").read_text())["study"]
    assert info["status"] == "partial" and info["steps_reached"] == 1500
    assert info["processes"] == [dict(prov, first_step=500, last_step=1500, rows_written=6, card="cpu")]
    # the resumed process (from the checkpoint at 1,000: rows past it rewritten) finishes it: the history
    # appends it with the steps it wrote, summary.json arrives
    for n in ("eval.jsonl", "metrics.jsonl"):
        rows = [r for r in read_jsonl(run / n) if r["step"] <= 1000]
        rows += [{"step": st_, "eval_return": 1.0, "time": t0 + 100 + st_ / 100} for st_ in (1500, 2000)]
        (run / n).write_text("".join(json.dumps(r) + "\n" for r in rows))
    (run / "summary.json").write_text("{}")
    st.harvest(paths, s.cell("a"), [2], dict(prov, returncode=0, date=date(t0 + 100)))
    info = json.loads((d / "config.json").read_text())["study"]
    assert info["status"] == "done" and [p["returncode"] for p in info["processes"]] == [130, 0]
    assert [(p["first_step"], p["last_step"]) for p in info["processes"]] == [(500, 1500), (1500, 2000)]
    assert check_seed(d).complete  # every row covered by the two records
    assert (d / "summary.json").exists() and not (d / "checkpoints").exists()
    # the results folder lost (a fresh copy of the tree): a harvest without a process of its own
    # still records both from the run directory
    shutil.rmtree(paths.results)
    assert st.harvest(paths, s.cell("a"), [2], None) == ["seed 2: done at step 2,000"]
    info = json.loads((d / "config.json").read_text())["study"]
    assert [p["returncode"] for p in info["processes"]] == [130, 0]


def test_a_run_waits_for_an_earlier_process_still_writing_its_run_dirs(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A command cut short leaves its runs checkpointing: the next ``study run`` waits for them before
    it plans (else it would launch into a locked directory and fail, or plan from a checkpoint
    being written)."""
    import threading

    from varp_jax.run_io import run_dir_holder

    monkeypatch.setattr(st.Runner, "run", lambda self, jobs: pytest.fail("a process was launched"))
    s = _study(tmp_path, TWO_CELLS)
    paths = st.Paths(tmp_path / "results" / "t", tmp_path / "runs" / "t")
    a = s.cell("a")
    d = paths.run("a", 1)
    hold = ("import sys; from varp_jax.run_io import run_dir_lock\n"  # holds it until told to let go
            "with run_dir_lock([sys.argv[1]]):\n"
            "    print('held', flush=True); sys.stdin.readline()")
    p = subprocess.Popen([sys.executable, "-c", hold, str(d)], cwd=ROOT, stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True)
    assert p.stdin is not None and p.stdout is not None

    def release() -> None:
        p.stdin.write("\n")
        p.stdin.flush()

    try:
        assert p.stdout.readline().strip() == "held"
        assert run_dir_holder(d) == p.pid and st.busy_runs(paths, [a], s.seeds) == {d: p.pid}
        lines: list[str] = []
        # no waiting: refused before anything is planned or launched
        assert st.run_study(s, cells=["a"], results=tmp_path / "results", runs=tmp_path / "runs",
                            log=lines.append, wait=0) == 1
        assert any("still in use" in x and str(p.pid) in x for x in lines), lines
        assert st.wait_for_runs(paths, [a], s.seeds, wait_s=0.2, log=lines.append) == {d: p.pid}
        lines.clear()
        threading.Timer(1.0, release).start()
        t0 = time.time()
        assert st.wait_for_runs(paths, [a], s.seeds, wait_s=60, log=lines.append, poll_s=0.1) == {}
        assert time.time() - t0 > 0.9  # it waited for the holder to let go
        assert str(p.pid) in lines[0] and "exited" in lines[-1], lines
        p.wait(timeout=30)
    finally:
        p.kill()
        p.wait()
    assert run_dir_holder(d) is None  # released: the lock file names nobody
    (d / ".lock").write_text(f"{p.pid}\n")  # a holder killed before its release: a dead pid
    assert run_dir_holder(d) is None and st.busy_runs(paths, [a], s.seeds) == {}


@pytest.mark.slow
def test_killed_cell_resumes(tmp_path: Path) -> None:
    """A real SIGTERM to ``study run`` mid-cell, then the same command: the seeds resume."""
    cmd = [sys.executable, "-m", "experiments.study", "run", str(CI_SMALL), "--small", "--cells",
           "cheetah-sac", "--results", str(tmp_path / "results"), "--runs", str(tmp_path / "runs")]
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ck = tmp_path / "runs" / "ci_small" / "cheetah-sac" / "s0" / "checkpoints"
    t0 = time.time()
    while not list(ck.glob("step_*")) and time.time() - t0 < 300:
        time.sleep(0.2)
    p.send_signal(signal.SIGTERM)
    out, _ = p.communicate(timeout=300)
    assert p.returncode == 130, out
    first = json.loads((tmp_path / "results/ci_small/cheetah-sac/seed0/config.json").read_text())["study"]
    assert first["status"] == "partial"
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and "(resume from step" in r.stdout, r.stdout + r.stderr
    info = json.loads((tmp_path / "results/ci_small/cheetah-sac/seed0/config.json").read_text())["study"]
    assert info["status"] == "done" and [x["returncode"] for x in info["processes"]] == [130, 0]
    assert "--resume" in info["processes"][1]["command"]
    # each process records the steps it wrote; the resumed one starts after the first one's checkpoint
    first_proc, resumed = info["processes"]
    assert first_proc["first_step"] <= resumed["first_step"] <= resumed["last_step"] == 1000


# ---------------------------------------------------------------------------------- statistics


@pytest.mark.unit
def test_bootstrap_on_hand_made_numbers() -> None:
    assert rep.bootstrap_mean([3.0, 3.0, 3.0]) == (3.0, 3.0, 3.0)  # identical seeds: zero width
    m, lo, hi = rep.bootstrap_mean([1.0, 2.0, 3.0, 4.0])
    assert m == 2.5 and 1.0 <= lo < 2.5 < hi <= 4.0
    assert rep.bootstrap_mean([1.0, 2.0, 3.0, 4.0]) == (m, lo, hi)  # fixed RNG seed: deterministic
    assert rep.bootstrap_mean([5.0]) == (5.0, None, None)
    # two seeds: the resampled means are 1, 1.5 or 2 with probabilities 1/4, 1/2, 1/4
    assert rep.bootstrap_mean([1.0, 2.0])[1:] == (1.0, 2.0)
    with pytest.raises(ValueError):
        rep.bootstrap_mean([])


@pytest.mark.unit
def test_seed_values() -> None:
    """Finals: the last final_evals evaluations; misalignment from the metrics rows at their steps."""
    s = rep.SeedResult(0, {}, eval=[{"step": 1, "eval_success": 0.2}, {"step": 2, "eval_success": 0.8},
                                    {"step": 3, "eval_success": 0.4}, {"step": 4, "eval_success": 0.6}],
                       metrics=[{"step": 1, "misalignment": 0.5}, {"step": 2},
                                {"step": 3, "misalignment": 0.1}, {"step": 4, "misalignment": 0.3},
                                {"step": 5, "misalignment": 0.9}],
                       finished=True)
    assert rep.seed_value(s, "success") == 0.6
    assert rep.seed_value(s, "success", final_evals=2) == pytest.approx(0.5)
    assert rep.seed_value(s, "success_drop") == pytest.approx(0.4)  # 0.8 -> 0.4
    # at the evaluations' steps 3 and 4, not the last metrics rows (step 5's 0.9)
    assert rep.seed_value(s, "misalignment", final_evals=2) == pytest.approx(0.2)
    assert rep.seed_value(s, "misalignment") == pytest.approx(0.3) and rep.seed_value(s, "return") is None
    # step 2 has no misalignment: the last row before it (step 1) stands in
    assert rep.seed_value(s, "misalignment", final_evals=1, horizon=2) == 0.5
    assert rep.seed_value(s, "success", final_evals=2, horizon=3) == pytest.approx(0.6)  # steps 2, 3


def test_report_with_missing_and_few_seeds(tmp_path: Path) -> None:
    """Hand-made results: cell a has 2 finished seeds (min_seeds 3) and a partial one, b none."""
    s = _study(tmp_path, TWO_CELLS + """
[[claims]]
kind = "relative_gain"
text = "a beats b"
treatment = "a"
baseline = "b"
metric = "return"
low = 0.2
[[claims]]
kind = "less_than"
text = "a's misalignment is low"
cell = "a"
metric = "misalignment"
value = 0.5
""")
    res = tmp_path / "results" / "t"
    for seed, (ret, mis) in enumerate([(10.0, 0.2), (20.0, 0.4)]):
        d = res / "a" / f"seed{seed}"
        _fake_run(d, steps=1000, done=True)
        (d / "eval.jsonl").write_text(json.dumps({"step": 500, "eval_return": 1.0}) + "\n"
                                      + json.dumps({"step": 1000, "eval_return": ret}) + "\n")
        (d / "metrics.jsonl").write_text(json.dumps({"step": 1000, "misalignment": mis}) + "\n")
    _fake_run(res / "a" / "seed2", steps=500)
    md = rep.write_report(s, res, tmp_path / "out").read_text()
    row = _table_row(md, "cheetah: return", "a")
    assert row[1] == "15" and row[4] == "2/5" and "n < min_seeds" in row[2] and row[6] == "seed 2 at 500"
    assert "†" in row[2]  # 2 seeds: the interval is called unreliable
    # the sensitivity view: all three seeds at step 500, the partial one's 500.0 beside the finished 1.0s
    sens = md.split("Sensitivity (return)", 1)[1].split("###", 1)[0]
    row = next(x for x in sens.splitlines() if x.startswith("| `a`"))
    assert "| 500 |" in row and f"{(1.0 + 1.0 + 500.0) / 3:.4g} [" in row and "(n=3)" in row
    assert _table_row(md, "cheetah: return", "b")[1] == "not run"
    claims = md.split("## Claims", 1)[1]
    assert "b: not run" in claims and "**not run**" in claims
    assert "misalignment 0.3" in claims and "**n < min_seeds: no verdict**" in claims
    assert (tmp_path / "out" / "cheetah-misalignment.png").is_file()
    assert (tmp_path / "out" / "cheetah-return.png").is_file()


# ---------------------------------------------------------------------------------- study files


@pytest.mark.unit
@pytest.mark.parametrize("name", ["ci_small", "locomotion", "manipulation", "speed_check", "pebble",
                                  "pebble_init", "locomotion_bpref"])
def test_checked_in_studies_parse(name: str) -> None:
    s = st.load_study(ROOT / "studies" / f"{name}.toml")
    assert s.name == name and len(set(s.cell_names)) == len(s.cells)
    st.validate_cells(s, s.cells)
    if name == "manipulation":
        assert [c.task for c in s.cells[:5]] == ["drawer-open"] * 5 and s.cells[-1].task == "sweep-into"
        assert s.cell_names[:3] == ["drawer-open-sac", "drawer-open-pebble", "drawer-open-pebble-form"]
    if name == "locomotion":
        assert s.seeds == (0, 1, 2, 3, 4) and s.min_seeds == 3 and len(s.cells) == 14
        assert {c.fields.get("agent_term") for c in s.cells} == {None, "paper", "penalise", "relative"}
    if name == "locomotion_bpref":  # locomotion.toml's cells and claims at pebble.toml's schedule
        old = st.load_study(ROOT / "studies" / "locomotion.toml")
        assert s.cell_names == old.cell_names and s.claims == old.claims
        sched = {"num_envs": 10, "utd": 1.0, "eval_every": 25000, "selection": "uniform"}
        for c, o in zip(s.cells, old.cells, strict=True):
            assert {k: c.fields.get(k) for k in sched} == sched
            assert {k: v for k, v in c.fields.items() if k not in sched} == {
                k: v for k, v in o.fields.items() if k not in sched}
    if name == "pebble_init":  # the two cells differ only in the initialisers
        a, b = (c.fields for c in s.cells)
        assert {k for k in set(a) | set(b) if a.get(k) != b.get(k)} == {"reward_init", "sac_init"}
    if name == "speed_check":  # the two cells differ only in the reward-training options
        a, b = (c.fields for c in s.cells)
        assert {k for k in set(a) | set(b) if a.get(k) != b.get(k)} == {
            "reward_minibatches", "reward_dtype", "async_feedback"}


@pytest.mark.unit
@pytest.mark.parametrize("patch, message", [
    ("colour = 1\n", "unknown study key(s) colour"),
    ("[[cells]]\nname = \"a\"\nmethod = \"sac\"\n", "two cells are named 'a'"),
    ("[[cells]]\nname = \"c\"\nmethod = \"sac\"\nlamda = 0.1\n", "RunConfig has no field 'lamda'"),
    ("[[cells]]\nname = \"c\"\nmethod = \"sac\"\nseed = 3\n", "set by the study runner"),
    ("[[cells]]\nname = \"c\"\nmethod = \"sac\"\nsteps = \"many\"\n", "does not fit the field's type"),
    ("[[cells]]\nname = \"c/d\"\nmethod = \"sac\"\n", "a folder name"),
    ("[[claims]]\nkind = \"relative_gain\"\ntreatment = \"a\"\nbaseline = \"zz\"\nmetric = \"return\"\n"
     "low = 0.2\n", "'zz' is not a cell of the study"),
    ("[[claims]]\nkind = \"bigger\"\ncell = \"a\"\nmetric = \"return\"\n", "known kinds: relative_gain"),
    ("[[claims]]\nkind = \"less_than\"\ncell = \"a\"\nmetric = \"speed\"\nvalue = 1\n", "known: return"),
    ("[[claims]]\nkind = \"value\"\ncell = \"a\"\nmetric = \"return\"\n", "(value) needs high, low"),
])
def test_bad_study_files(tmp_path: Path, patch: str, message: str) -> None:
    text = TWO_CELLS.replace('name = "t"\n', 'name = "t"\n' + patch) if patch.startswith("colour") else (
        TWO_CELLS + patch)
    with pytest.raises(st.StudyError) as e:
        _study(tmp_path, text)
    assert str(e.value.code).startswith("error:") and message in str(e.value.code)


@pytest.mark.unit
def test_bad_requests(tmp_path: Path) -> None:
    with pytest.raises(st.StudyError, match="no study file"):
        st.load_study(tmp_path / "nope.toml")
    (tmp_path / "broken.toml").write_text("name = [")
    with pytest.raises(st.StudyError, match="does not parse as TOML"):
        st.load_study(tmp_path / "broken.toml")
    s = _study(tmp_path, TWO_CELLS)
    with pytest.raises(st.StudyError, match="unknown cell\\(s\\) zz in study t; its cells: a, b"):
        st.run_study(s, cells=["zz"], dry_run=True, results=tmp_path / "r", runs=tmp_path / "u")
    with pytest.raises(st.StudyError, match="--seeds takes comma-separated integers"):
        st.run_study(s, seeds="0,x", dry_run=True, results=tmp_path / "r", runs=tmp_path / "u")
    bad = _study(tmp_path, TWO_CELLS.replace('task = "cheetah"', 'task = "no-such-task"'))
    with pytest.raises(st.StudyError, match="cell a: "):
        st.run_study(bad, dry_run=True, results=tmp_path / "r", runs=tmp_path / "u")


@pytest.mark.slow
def test_ray_dispatch(tmp_path: Path) -> None:
    """--ray: the seeds go through Ray tasks (experiments/study_ray.py) and are harvested the same way
    (slow: a local Ray takes about 20 s to start on 2 cores)."""
    pytest.importorskip("ray")
    lines: list[str] = []
    rc = st.run_study(st.load_study(CI_SMALL), cells=["cheetah-sac"], seeds="0", small=True, ray=True,
                      results=tmp_path / "results", runs=tmp_path / "runs", log=lines.append)
    assert rc == 0, "\n".join(lines)
    conf = json.loads((tmp_path / "results/ci_small/cheetah-sac/seed0/config.json").read_text())
    assert conf["study"]["status"] == "done" and conf["study"]["processes"][0]["via"] == "ray"


def test_git_info_prefers_the_named_commit(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # a `git archive` copy unpacked inside another checkout: git would answer for the enclosing one
    monkeypatch.delenv("VARP_JAX_COMMIT", raising=False)
    assert st.git_info(ROOT)["commit"] == subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    monkeypatch.setenv("VARP_JAX_COMMIT", "abc1234")
    assert st.git_info(ROOT) == {"commit": "abc1234", "dirty": None, "commit_from": "VARP_JAX_COMMIT"}
