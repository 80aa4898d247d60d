"""End-to-end tests of the training pipeline (``experiments/run.py`` + ``varp_jax/train/``).

Runs are tiny (``--small``, DMC cheetah, 3000 steps, one evaluation episode) and run in this process
where possible, with the same shapes, so JAX's compile cache is shared between the tests. With two
environments a cheetah episode (1000 steps) ends at step 2000, where the first feedback session
(``seed_steps + unsup_steps = 400`` has passed) finds two stored episodes to compare.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tyro

from experiments import run as run_cli
from varp_jax import run_io
from varp_jax.config import RunConfig
from varp_jax.labelling.factory import make_labeller
from varp_jax.run_io import Checkpointer, NonFiniteError

pytestmark = pytest.mark.heavy  # MJX, --seeds and subprocess runs: scripts/test.sh runs these beside the rest

REPO = Path(__file__).resolve().parents[1]
STEPS = 3000  # also sizes the replay buffer: keep it equal in every in-process run (shared compiles)
METHODS = ("varp", "rlvlmf", "vlm-score", "pebble", "sac")
PREF_METHODS = ("varp", "rlvlmf", "vlm-score", "pebble")


def small_cfg(out: Path, method: str = "pebble", **kw: Any) -> RunConfig:
    base: dict[str, Any] = dict(task="cheetah", method=method, labeller="scripted", small=True, steps=STEPS,
                                out=str(out), eval_episodes=1, log_every=500, progress=False,
                                compile_cache="")  # hermetic: no compiled programs shared via disk
    if method == "sac":
        base["labeller"] = "auto"
    base.update(kw)
    return RunConfig(**base)


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _env_no_key() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "OPENAI_API_KEY"}
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


# ---------------------------------------------------------------------------------------------- smoke runs
_RUNS: dict[str, tuple[Path, dict[str, Any]]] = {}


@pytest.fixture(scope="module")
def run_method(tmp_path_factory: pytest.TempPathFactory):
    """``run_method(m)``: the directory and summary of one small run of method ``m`` (run once)."""

    def get(method: str) -> tuple[Path, dict[str, Any]]:
        if method not in _RUNS:
            out = tmp_path_factory.mktemp(f"run-{method}")
            summary = run_cli.main(small_cfg(out, method))
            _RUNS[method] = (out, summary)
        return _RUNS[method]

    yield get
    _RUNS.clear()


@pytest.mark.parametrize("method", METHODS)
def test_smoke_run_writes_everything(run_method, method: str) -> None:
    out, summary = run_method(method)
    pref = method in PREF_METHODS

    # config.json: every resolved field, and the presets the method implies
    cfg = json.loads((out / "config.json").read_text())
    import dataclasses

    from varp_jax.train import Resolved

    assert set(cfg) == {f.name for f in dataclasses.fields(Resolved)}
    assert set(cfg["run"]) == {f.name for f in dataclasses.fields(RunConfig)}
    assert cfg["task"] == "cheetah-run" and cfg["run"]["method"] == method and cfg["steps"] == STEPS
    assert cfg["labeller"] == ("scripted" if pref else "none")
    assert cfg["images"] is None  # scripted teacher: nothing is rendered (images only for a VLM labeller)
    if method in ("pebble", "rlvlmf", "vlm-score", "sac"):
        assert cfg["lam"] == 0.0 and cfg["reward"]["lam"] == 0.0
    else:
        assert cfg["lam"] > 0
    if method in ("varp", "rlvlmf", "vlm-score"):
        assert cfg["feedback"]["segment_kind"] == "episode"
    if method == "pebble":
        assert cfg["feedback"]["segment_kind"] == "window"

    # metrics.jsonl: one row per log_every, strictly increasing steps, ending at --steps
    rows = read_jsonl(out / "metrics.jsonl")
    steps = [r["step"] for r in rows]
    assert steps == sorted(set(steps)) and steps[-1] == STEPS and len(steps) == STEPS // 500
    assert all(np.isfinite(r["sac_critic_loss"]) for r in rows if "sac_critic_loss" in r)
    assert rows[-1]["episodes"] == 2 and np.isfinite(rows[-1]["episode_return"])

    ev = read_jsonl(out / "eval.jsonl")
    assert [r["step"] for r in ev] == [1000, 2000, 3000]
    assert all(np.isfinite(r["eval_return"]) for r in ev)

    assert any(p.name.startswith("events.out.tfevents") for p in (out / "tb").iterdir())

    ck = out / "checkpoints"
    latest = (ck / "LATEST").read_text().strip()
    assert latest == f"step_{STEPS:09d}" and (ck / latest / "host.pkl").is_file()
    assert (ck / latest / "jax").is_dir()
    assert not list(ck.glob(".tmp_*"))  # no half-written checkpoint left behind

    s = json.loads((out / "summary.json").read_text())
    assert s["steps"] == STEPS == summary["steps"]
    if pref:
        labels = read_jsonl(out / "labels.jsonl")
        assert s["labels_used"] > 0 and s["queries"] >= s["labels_used"]
        assert len(labels) > 0 and all(r["labeller"] == "scripted" for r in labels)
        assert all(r["label"] in (0.0, 0.5, 1.0, -1.0) for r in labels)
        assert len({r["key"] for r in labels}) == len(labels)
        assert rows[-1]["labels_used"] == s["labels_used"]
        import pickle

        prefs = pickle.loads((ck / latest / "host.pkl").read_bytes())["prefs"]
        n_pairs = len(prefs["pairs"]["label"])
        assert n_pairs == s["labels_used"] and all(k is not None for k in prefs["keys"])  # named segments
        if cfg["feedback"]["segment_kind"] == "episode":  # the run's two episodes, each stored once
            assert len(prefs["refs"]) == 2 and sum(prefs["refs"]) == 2 * n_pairs > 2
    else:
        assert "labels_used" not in s and not (out / "labels.jsonl").exists()


def test_log_frequency_does_not_change_the_run(run_method, tmp_path: Path) -> None:
    """Metrics draw from their own random stream: logging three times less often asks the same
    queries and ends with the same agent."""
    out_a, _ = run_method("pebble")
    out_b = tmp_path / "sparse-log"
    run_cli.main(small_cfg(out_b, "pebble", log_every=1500))
    keys = lambda out: [r["key"] for r in read_jsonl(out / "labels.jsonl")]
    assert keys(out_a) == keys(out_b) and len(keys(out_a)) > 0
    last_a, last_b = read_jsonl(out_a / "metrics.jsonl")[-1], read_jsonl(out_b / "metrics.jsonl")[-1]
    assert last_a["step"] == last_b["step"] == STEPS
    np.testing.assert_allclose(last_a["sac_critic_loss"], last_b["sac_critic_loss"], rtol=1e-4)
    assert read_jsonl(out_a / "eval.jsonl")[-1]["eval_return"] == pytest.approx(
        read_jsonl(out_b / "eval.jsonl")[-1]["eval_return"], rel=1e-4)


def test_async_feedback_gives_the_same_rows(run_method, tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """``--async-feedback`` changes only when the host waits for a session's reward training. Here the
    training is made to look unfinished until something must wait for it (the next session, a
    checkpoint, the end), so every row due meanwhile takes the deferred path: the rows are still
    those of the run without the option."""
    from varp_jax.train import phases

    out_a, _ = run_method("varp")
    deferred = []
    settle = phases.Phases.settle_reward

    def counting(self, wait: bool = True) -> bool:
        done = settle(self, wait)
        deferred.append(not done)
        return done

    monkeypatch.setattr(phases.Phases, "reward_ready", lambda self: False)
    monkeypatch.setattr(phases.Phases, "settle_reward", counting)
    out_b = tmp_path / "async-feedback"
    run_cli.main(small_cfg(out_b, "varp", async_feedback=True))
    assert sum(deferred) > 0
    assert rows_of(out_b) == rows_of(out_a) and len(rows_of(out_a)) > 5


# ---------------------------------------------------------------------------------------------- recorded runs
DATA = Path(__file__).resolve().parent / "data"  # written by tests/data/record_small_runs.py


def clock_free(row: dict[str, Any]) -> dict[str, Any]:
    """``row`` without the keys that measure wall-clock time (``time``, ``steps_per_s``, ``time_*``)."""
    return {k: v for k, v in row.items() if k not in ("time", "steps_per_s") and not k.startswith("time_")}


def rows_of(out: Path, **tag: Any) -> list[dict[str, Any]]:
    """The metrics then evaluation rows of the run in ``out``, without their clocks, tagged."""
    return [{**tag, "kind": kind, **clock_free(r)} for kind in ("metrics", "eval")
            for r in run_io.read_jsonl(out / f"{kind}.jsonl")]


def machine() -> dict[str, Any]:
    """What XLA's CPU code depends on: the CPU model, its widest vector units, the jax version, the XLA
    flags (:func:`xla_flags`). Floats of a run are bit-identical from process to process on one such
    machine, not across them."""
    import platform

    import jax

    info = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    model = next((x.split(":", 1)[1].strip() for x in info.splitlines() if x.startswith("model name")),
                 platform.processor())
    flags = next((x.split(":", 1)[1].split() for x in info.splitlines() if x.startswith("flags")), [])
    return {"cpu": model, "avx512f": "avx512f" in flags, "avx2": "avx2" in flags, "jax": jax.__version__,
            "xla": xla_flags()}


def xla_flags() -> str:
    """``"fast-compile"`` where this process compiles with the suite's flags (tests/conftest.py:
    LLVM's optimisation off, floats rounded otherwise), ``"default"`` elsewhere."""
    from tests.conftest import fast_compile_on

    return "fast-compile" if fast_compile_on() else "default"


def recorded_machine() -> dict[str, Any]:
    """The machine the fixtures were recorded on (``tests/data/recorded_on.json``)."""
    return {"xla": "default", **json.loads((DATA / "recorded_on.json").read_text())}


def like_the_recording_but_flags() -> bool:
    """Whether this is the fixtures' machine but for the XLA flags: there a recorded run is rerun in a
    process with XLA's default flags (:func:`run_at_default_flags`), so that its floats can be compared."""
    here, there = machine(), recorded_machine()
    return here["xla"] != there["xla"] and {**here, "xla": there["xla"]} == there


_IN_A_PROCESS = r'''
import json, sys
from pathlib import Path
sys.path.insert(0, sys.argv[1])
from experiments import run as run_cli
from tests.test_pipeline import small_cfg
run_cli.main(small_cfg(Path(sys.argv[2]), sys.argv[3], **json.loads(sys.argv[4])))
'''


def run_in_a_process(out: Path, method: str, env: dict[str, str] | None = None, **kw: Any) -> dict[str, Any]:
    """``run_cli.main(small_cfg(out, method, **kw))`` in a process of its own (environment ``env``,
    default: this one's without an API key); returns the run's summary (its ``summary.json``)."""
    p = subprocess.run([sys.executable, "-c", _IN_A_PROCESS, str(REPO), str(out), method, json.dumps(kw)],
                       cwd=REPO, env=_env_no_key() if env is None else env, capture_output=True, text=True,
                       timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads((out / "summary.json").read_text())


def run_at_default_flags(out: Path, method: str, **kw: Any) -> dict[str, Any]:
    """:func:`run_in_a_process` with XLA's default flags (the test flags of tests/conftest.py taken out
    of ``XLA_FLAGS``), as the fixtures were recorded."""
    from tests.conftest import FAST_COMPILE_XLA_FLAGS

    env = {**_env_no_key(), "VARP_TESTS_XLA": "default",
           "XLA_FLAGS": os.environ.get("XLA_FLAGS", "").replace(FAST_COMPILE_XLA_FLAGS, "").strip()}
    return run_in_a_process(out, method, env, **kw)


def assert_same_rows(got: list[dict[str, Any]], want: list[dict[str, Any]], xla: str | None = None) -> None:
    """The same rows with the same keys: ints, strings and flags exactly; floats to 1e-6 relative where
    the fixtures were recorded on a machine like this one (``tests/data/recorded_on.json``: there the runs
    are bit-identical from process to process). On another CPU or jax version XLA's code rounds
    otherwise and an RL run's floats drift apart over its 3,000 steps, so there only the finite floats
    are checked (with a warning) and the comparison of the numbers is left to the recording machine."""
    assert [(r["kind"], r["step"]) for r in got] == [(r["kind"], r["step"]) for r in want]
    here = machine() if xla is None else {**machine(), "xla": xla}  # xla: the flags ``got`` ran at
    same = recorded_machine() == here
    if not same:
        import warnings

        warnings.warn(f"the recorded rows were written on {recorded_machine()}, these on {here}: their "
                      f"floats are not compared here", stacklevel=2)
    for g, w in zip(got, want, strict=True):
        assert set(g) == set(w), (w["kind"], w["step"], set(g) ^ set(w))
        for k, v in w.items():
            where = (w["kind"], w["step"], k)
            if isinstance(v, float):
                assert isinstance(g[k], float) and bool(np.isfinite(g[k])) == bool(np.isfinite(v)), where
                assert not same or g[k] == pytest.approx(v, rel=1e-6, abs=1e-12), where
            elif same or k in SCHEDULE_KEYS or not isinstance(v, int):
                assert g[k] == v and type(g[k]) is type(v), where


#: the integers a run's schedule fixes whatever its floats (compared on every machine)
SCHEDULE_KEYS = ("step", "episodes", "labels_used", "queries")


@pytest.mark.parametrize("method", ("pebble", "varp"))
def test_a_small_run_gives_the_recorded_rows(run_method, method: str, tmp_path: Path) -> None:
    """The rows of a ``--small`` run are those recorded before ``varp_jax/train.py`` became a package
    (the same seed, scripted teacher, CPU): the layout changed, the run did not."""
    want = [r for r in run_io.read_jsonl(DATA / "small_runs.jsonl") if r["method"] == method]
    assert {r["kind"] for r in want} == {"metrics", "eval"} and any("loss" in r for r in want)
    xla = None
    if like_the_recording_but_flags():
        out, xla = tmp_path / method, "default"
        run_at_default_flags(out, method)
    else:
        out, _ = run_method(method)
    assert_same_rows(rows_of(out, method=method), want, xla=xla)


def test_a_run_gives_the_same_rows_in_another_process(run_method, tmp_path: Path) -> None:
    """The same ``--small`` PEBBLE run in this process and in a fresh one, at the same XLA flags, writes
    the same rows, floats bit for bit (on every machine, unlike the recorded rows): nothing of a run
    depends on the process (hash seeds, thread timing, what ran before it in the process)."""
    here, _ = run_method("pebble")
    there = tmp_path / "there"
    run_in_a_process(there, "pebble")
    a, b = rows_of(here), rows_of(there)
    assert len(a) == len(b) > 5 and any("loss" in r for r in a)
    for x, y in zip(a, b, strict=True):
        assert x == y, {k: (x.get(k), y.get(k)) for k in set(x) | set(y) if x.get(k) != y.get(k)}


def test_a_checkpoint_of_an_earlier_version_resumes(tmp_path: Path) -> None:
    """A run directory left at its step-2,000 checkpoint by the code before the package split (after the
    first feedback session) resumes, finishes, and writes the rows that the uninterrupted run wrote."""
    import shutil

    out = tmp_path / "run"
    shutil.copytree(DATA / "old_checkpoint", out)
    labels = (out / "labels.jsonl").read_text()
    kw, xla = dict(steps=2500, checkpoint_every=2000, resume=True), None
    if like_the_recording_but_flags():
        xla, summary = "default", run_at_default_flags(out, "varp", **kw)
    else:
        summary = run_cli.main(small_cfg(out, "varp", **kw))
    assert summary["steps"] == 2500 and summary["labels_used"] > 0
    events = [(e["step"], e["event"]) for e in read_jsonl(out / "events.jsonl")]
    assert (2000, "resumed") in events and (2000, "episodes_restored") in events
    assert (out / "checkpoints" / "LATEST").read_text().strip() == "step_000002500"
    assert_same_rows(rows_of(out), run_io.read_jsonl(DATA / "old_checkpoint_rows.jsonl"), xla=xla)
    assert (out / "labels.jsonl").read_text() == labels  # its labels were re-used, none asked again


# ---------------------------------------------------------------------------------------------- resume
def test_resume_after_sigkill(tmp_path: Path) -> None:
    out = tmp_path / "run"
    args = [sys.executable, "-m", "experiments.run", "--task", "cheetah", "--method", "varp", "--labeller",
            "scripted", "--small", "--steps", str(STEPS), "--out", str(out), "--eval-episodes", "1",
            "--log-every", "500", "--checkpoint-every", "500", "--no-progress"]
    log = open(tmp_path / "first.log", "w")
    proc = subprocess.Popen(args, cwd=REPO, env=_env_no_key(), stdout=log, stderr=subprocess.STDOUT)
    latest = out / "checkpoints" / "LATEST"
    # the first feedback session is at step 2000, before that step's checkpoint: wait for it
    deadline = time.monotonic() + 300
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if latest.exists() and latest.read_text().strip() >= "step_000002000":
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the first run ended before it could be killed: " + \
            (tmp_path / "first.log").read_text()[-2000:]
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
        log.close()
    assert proc.returncode == -signal.SIGKILL

    ckpt_step = int((out / "checkpoints" / "LATEST").read_text().strip().removeprefix("step_"))
    assert 2000 <= ckpt_step < STEPS
    before = read_jsonl(out / "labels.jsonl")
    assert len(before) > 0  # labels paid for before the kill
    old_rows = read_jsonl(out / "metrics.jsonl")
    assert old_rows and old_rows[-1]["step"] >= ckpt_step

    # a second run without --resume is refused; with it, it continues from the checkpoint
    with pytest.raises(SystemExit, match="--resume"):
        run_cli.check(small_cfg(out, "varp", checkpoint_every=500))
    from varp_jax.labelling import factory

    asked: list[int] = []
    real_make = factory.make_labeller

    def counting_make(r: Any, o: Path) -> Any:
        teacher = real_make(r, o)
        real_label = teacher.label

        def label(queries: list) -> Any:
            asked.append(len(queries))
            return real_label(queries)

        teacher.label = label
        return teacher

    mp = pytest.MonkeyPatch()
    mp.setattr(factory, "make_labeller", counting_make)  # the trainer builds its labeller here
    try:
        summary = run_cli.main(small_cfg(out, "varp", checkpoint_every=500, resume=True))
    finally:
        mp.undo()
    assert summary["steps"] == STEPS

    rows = read_jsonl(out / "metrics.jsonl")
    steps = [r["step"] for r in rows]
    assert len(steps) == len(set(steps)), f"duplicated metrics steps: {steps}"
    assert steps == sorted(steps) and steps[-1] == STEPS
    new_rows = [r for r in rows if r["time"] > max(x["time"] for x in old_rows if x["step"] <= ckpt_step)]
    assert new_rows and new_rows[0]["step"] > ckpt_step
    assert [r["step"] for r in rows if r["step"] <= ckpt_step] == list(range(500, ckpt_step + 1, 500))
    ev_steps = [r["step"] for r in read_jsonl(out / "eval.jsonl")]
    assert len(ev_steps) == len(set(ev_steps)) and ev_steps[-1] == STEPS

    after = read_jsonl(out / "labels.jsonl")
    keys = [r["key"] for r in after]
    dup = [k for k, c in Counter(keys).items() if c > 1]
    assert not dup, f"{len(dup)} labels were queried twice"
    assert after[: len(before)] == before  # the records from before the kill are kept, unchanged
    assert sum(asked) == len(after) - len(before)  # the teacher was asked only for new pairs
    assert json.loads((out / "summary.json").read_text())["labels_used"] > 0


def test_resume_without_checkpoint_starts_over_cleanly(tmp_path: Path) -> None:
    """Killed before the first checkpoint: --resume starts at step 0 and drops the stale rows."""
    out = tmp_path / "run"
    cfg = small_cfg(out, "sac", steps=STEPS, resume=True)
    r = run_cli.check(cfg)
    out.mkdir()
    (out / "config.json").write_text(json.dumps(r.to_json()))
    stale = "".join(json.dumps({"time": 0, "step": s}) + "\n" for s in (500, 1000))
    (out / "metrics.jsonl").write_text(stale)
    run_cli.main(cfg)
    steps = [x["step"] for x in read_jsonl(out / "metrics.jsonl")]
    assert steps == list(range(500, STEPS + 1, 500))


# ---------------------------------------------------------------------------------------------- NaN guard
def test_nonfinite_loss_stops_and_keeps_last_checkpoint(tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    from varp_jax import sac, train

    out = tmp_path / "run"
    latest = out / "checkpoints" / "LATEST"
    real = sac.update_many

    def poisoned(state, data, key, cfg, num_steps=1):
        state, m = real(state, data, key, cfg, num_steps)
        if latest.exists():  # after the first checkpoint, the critic loss turns NaN
            m = m._replace(critic_loss=m.critic_loss * np.nan)
        return state, m

    monkeypatch.setattr(sac, "update_many", poisoned)  # the one-seed call of update_on_devices
    r = train.resolve(small_cfg(out, "sac", checkpoint_every=1000))
    trainer = train.Trainer(r)
    with pytest.raises(NonFiniteError, match=r"SAC loss is not finite at step \d+.*critic_loss.*nan"):
        trainer.run()
    assert 1000 < trainer.step < STEPS
    assert trainer.pool._closed and trainer._eval_pool is not None and trainer._eval_pool._closed
    assert trainer.log._tb is None  # TensorBoard writer flushed and closed despite the error

    ck = Checkpointer(out / "checkpoints")
    assert latest.read_text().strip() == "step_000001000"
    assert ck.latest() == out / "checkpoints" / "step_000001000"
    jax_state, host = ck.restore(trainer.jax_state())
    assert host["step"] == 1000 and host["replay"] is not None
    import jax

    leaves = jax.tree.leaves(jax_state["sac"])
    assert leaves and all(np.isfinite(np.asarray(x)).all() for x in leaves)
    assert not list((out / "checkpoints").glob(".tmp_*"))


# ---------------------------------------------------------------------------------------------- bad input
@pytest.mark.unit
def test_unknown_task_lists_known_tasks(tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as e:
        run_cli.check(small_cfg(tmp_path / "x", task="cheetha"))
    msg = str(e.value.code)
    assert msg.startswith("error: unknown task 'cheetha'")
    for known in ("soccer", "drawer-open", "walker", "cheetah"):
        assert known in msg
    assert not (tmp_path / "x").exists()


@pytest.mark.unit
def test_unknown_method_rejected_by_tyro(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        tyro.cli(RunConfig, args=["--method", "ppo"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "ppo" in err and "pebble" in err


@pytest.mark.unit
def test_vlm_labeller_needs_vlm_method(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match=r"error: --labeller vlm needs a VLM method .*'pebble'"):
        run_cli.check(small_cfg(tmp_path / "x", "pebble", labeller="vlm"))


@pytest.mark.unit
def test_vlm_labeller_needs_key(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("VARP_TEST_NO_SUCH_KEY", raising=False)
    with pytest.raises(SystemExit) as e:
        run_cli.check(small_cfg(tmp_path / "x", "varp", labeller="vlm", api_key_env="VARP_TEST_NO_SUCH_KEY"))
    msg = str(e.value.code)
    assert "VARP_TEST_NO_SUCH_KEY" in msg and "--labeller scripted" in msg
    # auto falls back to the scripted teacher without a key (no error)
    r = run_cli.check(small_cfg(tmp_path / "x", "varp", labeller="auto", api_key_env="VARP_TEST_NO_SUCH_KEY"))
    assert r.labeller == "scripted"


@pytest.mark.unit
def test_vlm_labeller_of_a_task_without_goal_text_needs_goal(tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """A gymnasium task has no goal file: --labeller vlm is refused before any work unless --goal or
    --goal-file gives the prompt's goal text, which then reaches the labeller's prompt."""
    monkeypatch.setenv("VARP_TEST_KEY", "x")
    kw = dict(task="gym:Hopper-v5", method="varp", labeller="vlm", api_key_env="VARP_TEST_KEY", small=True,
              out=str(tmp_path / "g"))
    with pytest.raises(SystemExit, match=r"no VLM goal text for task 'gym:Hopper-v5'.*--goal TEXT or "
                                         r"--goal-file"):
        run_cli.check(RunConfig(**kw))
    r = run_cli.check(RunConfig(**kw, goal="Hop forward as fast as possible without falling."))
    lab = make_labeller(r, tmp_path / "g")
    assert "Hop forward as fast as possible" in lab.goal
    goal = tmp_path / "goal.txt"
    goal.write_text("Hop forward.\n")
    r = run_cli.check(RunConfig(**kw, goal_file=str(goal)))
    assert make_labeller(r, tmp_path / "g").goal == "Hop forward."


@pytest.mark.unit
def test_out_dir_with_another_run_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "x"
    out.mkdir()
    (out / "config.json").write_text(json.dumps({"task": "cheetah-run", "run": {"method": "pebble"}}))
    assert run_cli.check(small_cfg(out, "pebble")).out == str(out)  # no step recorded yet: not a run
    (out / "metrics.jsonl").write_text('{"step": 500}\n')
    with pytest.raises(SystemExit, match="already holds a run; pass --resume"):
        run_cli.check(small_cfg(out, "pebble"))
    with pytest.raises(SystemExit, match="holds a run of cheetah-run/pebble, not cheetah-run/varp"):
        run_cli.check(small_cfg(out, "varp", resume=True))
    assert run_cli.check(small_cfg(out, "pebble", resume=True)).task == "cheetah-run"


def _hold_lock(d: Path) -> subprocess.Popen:
    """A child process that takes ``d``'s run lock and sleeps (it prints ``locked`` once it holds it)."""
    code = ("import sys, time; from varp_jax.run_io import run_dir_lock\n"
            "with run_dir_lock([sys.argv[1]]):\n    print('locked', flush=True); time.sleep(600)")
    proc = subprocess.Popen([sys.executable, "-c", code, str(d)], cwd=REPO, env=_env_no_key(),
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "locked"
    return proc


def test_a_second_process_in_the_same_run_dir_is_refused(tmp_path: Path) -> None:
    from varp_jax.run_io import RunDirBusy, run_dir_lock

    out = tmp_path / "run"
    proc = _hold_lock(out)
    try:
        busy = rf"error: .*run is in use by another process \(pid {proc.pid}\)"
        with pytest.raises(SystemExit, match=busy):
            run_cli.main(small_cfg(out, "pebble", resume=True))
        assert not (out / "config.json").exists()  # refused before it wrote anything
        import varp_jax

        with pytest.raises(RunDirBusy, match=f"pid {proc.pid}"):  # the library entry point too
            varp_jax.run_training(small_cfg(out, "pebble", resume=True))
        assert not (out / "checkpoints").exists() and not (out / "metrics.jsonl").exists()
        with pytest.raises(RunDirBusy), run_dir_lock([tmp_path / "free", out]):
            pass
        with run_dir_lock([tmp_path / "free"]):  # the lock it took before the refusal was let go
            pass
    finally:
        proc.kill()
        proc.wait(30)
    # the kernel drops a killed holder's lock: no stale lock is left behind
    with run_dir_lock([out]):
        assert (out / ".lock").read_text().strip() == str(os.getpid())
    with run_dir_lock([out]):  # and one process can take it again after letting it go
        pass


def test_a_save_removes_what_a_dead_writer_left(tmp_path: Path) -> None:
    root = tmp_path / "checkpoints"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait(30)
    alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    try:
        left = root / f".tmp_step_000000500_{dead.pid}"
        busy = root / f".tmp_step_000001000_{alive.pid}"
        for d in (left, busy):
            (d / "jax").mkdir(parents=True)
            (d / "host.pkl").write_bytes(b"partial")
        ck = Checkpointer(root)
        path = ck.save(1000, {"w": np.arange(3.0)}, {"step": 1000})
        assert not left.exists()  # its writer is gone: removed
        assert busy.exists()  # a live writer's (another run's, wrongly in this directory): kept
        assert ck.latest() == path == root / "step_000001000"
        assert ck.restore({"w": np.zeros(3)})[1] == {"step": 1000}
    finally:
        alive.kill()
        alive.wait(30)


def test_cli_exit_codes_and_help() -> None:
    env = _env_no_key()
    bad = subprocess.run([sys.executable, "-m", "experiments.run", "--task", "nope", "--small"], cwd=REPO,
                         env=env, capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "error: unknown task 'nope'" in bad.stderr
    h = subprocess.run([sys.executable, "-m", "experiments.run", "--help"], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=120)
    assert h.returncode == 0
    for flag in ("--task", "--method", "--labeller", "--resume", "--checkpoint-every", "--small", "--lam"):
        assert flag in h.stdout
    text = " ".join(h.stdout.split())
    assert "Weight of the agent term" in text and "Continue the run in --out" in text


def test_compile_cache_is_reused_by_the_next_run(tmp_path: Path) -> None:
    """A second run (another process) loads the compiled programs the first one stored."""
    cache = tmp_path / "cache"
    args = [sys.executable, "-m", "experiments.run", "--task", "cheetah", "--method", "sac", "--small",
            "--steps", "1000", "--eval-episodes", "1", "--no-progress", "--compile-cache", str(cache)]
    env = _env_no_key()
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    first = subprocess.run([*args, "--out", str(tmp_path / "a")], cwd=REPO, env=env, capture_output=True,
                           text=True, timeout=300)
    assert first.returncode == 0, first.stderr[-2000:]
    assert f"compilation cache: {cache}" in first.stdout
    stored = sorted(p.name for p in cache.iterdir())
    assert any(name.startswith("jit_update_many") for name in stored), stored
    env["JAX_DEBUG_LOG_MODULES"] = "jax._src.compiler"  # logs each persistent-cache hit
    second = subprocess.run([*args, "--out", str(tmp_path / "b")], cwd=REPO, env=env, capture_output=True,
                            text=True, timeout=300)
    assert second.returncode == 0, second.stderr[-2000:]
    assert "Persistent compilation cache hit for 'jit_update_many'" in second.stdout + second.stderr
    off = subprocess.run([*args[:-2], "--compile-cache", "", "--out", str(tmp_path / "c"), "--steps", "300"],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert off.returncode == 0 and "compilation cache: off" in off.stdout, off.stderr[-2000:]
    assert "Persistent compilation cache hit" not in off.stdout + off.stderr


def test_new_transitions_are_trained_on_the_learned_reward(tmp_path: Path) -> None:
    """Every transition SAC learns from carries r_hat(s, a) of the current reward model, also those
    added after the last feedback session (B-Pref stores r_hat with each new transition); before the
    fix they kept 0 until the next session, and after the label budget ran out, for good."""
    from varp_jax import reward_model as rm
    from varp_jax.launch import make_trainer
    from varp_jax.train import resolve

    # budget spent at the first session (step 2000): 1000 later steps rely on labelling new rows
    trainer = make_trainer(resolve(small_cfg(tmp_path / "run", "pebble", max_feedback=8)))
    summary = trainer.run()
    assert summary["steps"] == STEPS and trainer.schedule.sessions == 1
    buf = trainer.replay
    tail = buf.unlabelled  # rows added after the last SAC update (no update has used them yet)
    assert tail <= trainer.r.run.update_every * trainer.r.num_envs
    data = buf.data()
    want = np.asarray(rm.predict(trainer.reward_state.params, data.obs, data.act))[: buf.size]
    got = np.asarray(data.reward)[: buf.size]
    newest = (buf.state_dict()["ptr"] - tail + np.arange(tail)) % buf.capacity
    labelled = np.setdiff1d(np.arange(buf.size), newest)
    assert labelled.size >= STEPS - tail - 1
    np.testing.assert_allclose(got[labelled], want[labelled], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupt_writes_a_checkpoint_and_resume_continues(tmp_path: Path, sig: int) -> None:
    """Ctrl-C or ``timeout`` (SIGTERM) loses nothing: the run checkpoints at the next safe step (no
    regular checkpoint is due: --checkpoint-every is larger than the run) and exits 130. The signal goes
    to the whole process group, as a terminal's Ctrl-C and coreutils ``timeout`` send it: the env pool's
    workers get it too and must leave the shutdown to the run (on the GPU machine, 12-16, two runs
    under ``timeout`` died of a broken pipe to a worker that the signal had killed)."""
    out = tmp_path / "run"
    args = [sys.executable, "-m", "experiments.run", "--task", "cheetah", "--method", "pebble", "--labeller",
            "scripted", "--small", "--steps", str(STEPS), "--out", str(out), "--eval-episodes", "1",
            "--log-every", "100", "--checkpoint-every", "100000", "--no-progress", "--compile-cache", "",
            "--update-every", "25"]  # safe points 25 pool steps apart: the signal lands between them
    proc = subprocess.Popen(args, cwd=REPO, env=_env_no_key(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    metrics = out / "metrics.jsonl"
    deadline = time.monotonic() + 300
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            # past step 1000's evaluation and reward training: plain env steps, between safe points
            # the run may be writing a row right now: the tolerant reader skips a torn last line
            if any(r["step"] >= 1100 for r in run_io.read_jsonl(metrics)):
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the run ended before it could be interrupted"
        os.killpg(proc.pid, sig)  # the run and its env workers
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err[-2000:]
    assert "writing a checkpoint" in err and "continue with --resume" in err
    step = int((out / "checkpoints" / "LATEST").read_text().strip().removeprefix("step_"))
    assert 1100 <= step < STEPS
    event = read_jsonl(out / "events.jsonl")[-1]
    assert (event["step"], event["event"], event["signal"]) == (step, "interrupted", signal.Signals(sig).name)
    summary = run_cli.main(small_cfg(out, "pebble", resume=True, checkpoint_every=100_000))
    assert summary["steps"] == STEPS
    # the summary's wall time and rate are this process's; wall_s_total adds the interrupted one's loop
    assert summary["resumed_at"] == step and summary["wall_s"] > 0
    assert summary["steps_per_s"] == pytest.approx((STEPS - step) / summary["wall_s"])
    assert summary["wall_s_total"] > summary["wall_s"]
    written = json.loads((out / "summary.json").read_text())
    assert written["wall_s_total"] == pytest.approx(summary["wall_s_total"])
    events = [e["event"] for e in read_jsonl(out / "events.jsonl")]
    assert events == ["interrupted", "resumed", "episodes_restored"]
    steps = [r["step"] for r in read_jsonl(metrics)]
    assert steps == sorted(steps) and len(steps) == len(set(steps))  # no step logged twice


_SLOW_SESSION = """
import dataclasses, os, pathlib
import varp_jax.launch as launch
import varp_jax.train as T

_resolve, _session = launch.resolve, T.Trainer.feedback_session


def resolve(cfg):  # no early stop: the reward model trains for all of --reward-epochs (1e6: hours)
    r = _resolve(cfg)
    pathlib.Path(os.environ["IN_SESSION"] + ".resolved").touch()  # the test checks this one was used
    return dataclasses.replace(r, reward=dataclasses.replace(r.reward, early_stop_acc=2.0))


def feedback_session(self):
    pathlib.Path(os.environ["IN_SESSION"]).touch()
    return _session(self)


# the run resolves its config in varp_jax.launch (patched there: else the early stop ends the session)
launch.resolve, T.Trainer.feedback_session = resolve, feedback_session
if __name__ == "__main__":
    from experiments.run import cli

    cli()
"""


def test_second_interrupt_in_a_long_feedback_session_stops_at_once(tmp_path: Path) -> None:
    """A first Ctrl-C inside a feedback session that would take hours says what the checkpoint waits
    for and how to stop at once; the second stops the run within seconds (it used to wait for the
    reward model's device call in flight, here for ever), exit code 130, no worker process left, the
    latest checkpoint (step 1000) untouched and named as where --resume continues."""
    import psutil

    script, out, mark, errf = (tmp_path / "slow.py", tmp_path / "run", tmp_path / "in_session",
                               tmp_path / "err.txt")
    script.write_text(_SLOW_SESSION)
    args = [sys.executable, str(script), "--task", "cheetah", "--method", "varp", "--labeller", "scripted",
            "--small", "--steps", str(STEPS), "--out", str(out), "--eval-episodes", "1", "--log-every",
            "500", "--checkpoint-every", "1000", "--reward-epochs", "1000000", "--no-progress",
            "--compile-cache", ""]
    with open(errf, "w") as err:
        proc = subprocess.Popen(args, cwd=REPO, env={**_env_no_key(), "IN_SESSION": str(mark)},
                                stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
    try:
        deadline = time.monotonic() + 400
        while not mark.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        assert mark.exists() and proc.poll() is None, errf.read_text()[-2000:]
        assert Path(f"{mark}.resolved").exists()  # no early stop: the session lasts for hours
        time.sleep(2)  # into the reward-model epochs
        kids = psutil.Process(proc.pid).children(recursive=True)
        assert kids  # the env pool's workers
        os.killpg(proc.pid, signal.SIGINT)
        while "is under way" not in errf.read_text() and time.monotonic() < deadline:
            time.sleep(0.1)
        first = errf.read_text()
        assert "the feedback session at step 2,000 is under way" in first, first[-2000:]
        assert "continues from the checkpoint at step 1,000" in first
        time.sleep(2)
        assert proc.poll() is None, errf.read_text()[-2000:]  # the first signal waits for the session
        t0 = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=60)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    err = errf.read_text()
    assert proc.returncode == 130, err[-2000:]
    assert took < 30, took
    assert "stopped at once without a checkpoint; --resume continues from the checkpoint at step 1,000" in err
    assert (out / "checkpoints" / "LATEST").read_text().strip() == "step_000001000"
    alive = lambda: [k for k in kids if k.is_running() and k.status() != psutil.STATUS_ZOMBIE]  # noqa: E731
    gone = time.monotonic() + 10
    while alive() and time.monotonic() < gone:
        time.sleep(0.2)
    assert not alive()


def _assert_same(a: Any, b: Any, where: str = "") -> None:
    """Recursive exact equality of nested dicts/lists/arrays (a checkpoint's host state)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), where
        for k in a:
            _assert_same(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        np.testing.assert_array_equal(a, b, err_msg=where)
    elif hasattr(a, "__dict__") and not isinstance(a, type):
        _assert_same(vars(a), vars(b), where)
    else:
        assert a == b or (a != a and b != b), where  # NaN == NaN here


def test_resume_mid_episode_continues_the_episodes_exactly(run_method, tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """Interrupted at step 1500 (750 steps into both envs' first episodes) and resumed, a run ends
    exactly as the uninterrupted run: the same replay buffer, stored episodes (the two that were in
    progress at the checkpoint complete with their full 1000 steps), preferences and final env states."""
    import pickle

    from varp_jax.run_io import RunInterrupted
    from varp_jax.train import loop

    out_a, _ = run_method("pebble")
    out = tmp_path / "run"
    real_stop = loop.stop_if_asked

    def stop_at_1500(learners: list, stop: Any) -> None:
        if learners[0].step >= 1500 and stop.signame is None:
            stop.signame = "SIGINT"  # as GracefulStop records a Ctrl-C
        real_stop(learners, stop)

    monkeypatch.setattr(loop, "stop_if_asked", stop_at_1500)
    with pytest.raises(RunInterrupted):
        run_cli.main(small_cfg(out))
    monkeypatch.setattr(loop, "stop_if_asked", real_stop)
    ckpt = out / "checkpoints" / "step_000001500" / "host.pkl"
    with open(ckpt, "rb") as f:
        mid = pickle.load(f)
    assert len(mid["envs"]) == 2 and [len(e["rewards"]) for e in mid["envs"]] == [750, 750]
    assert len(mid["store"]["episodes"]) == 0
    capsys.readouterr()
    summary = run_cli.main(small_cfg(out, resume=True))
    assert "restored the 2 episodes in progress at step 1,500" in capsys.readouterr().out
    assert summary["steps"] == STEPS
    last = read_jsonl(out / "events.jsonl")[-1]
    assert (last["step"], last["event"], last["num_envs"]) == (1500, "episodes_restored", 2)

    def final(o: Path) -> dict[str, Any]:
        with open(o / "checkpoints" / f"step_{STEPS:09d}" / "host.pkl", "rb") as f:
            return pickle.load(f)

    a, b = final(out_a), final(out)
    eps = b["store"]["episodes"]
    assert len(eps) == 2 and all(len(e["true_rewards"]) == 1000 for e in eps)
    # the track spans both sides of the checkpoint: its first 751 points are those saved at step 1500
    for e, m in zip(eps, mid["envs"], strict=True):
        np.testing.assert_array_equal(e["extras"]["track"][:751], np.asarray(m["track"]))
        assert len(e["extras"]["track"]) == 1001
    for k in ("replay", "store", "envs", "prefs", "schedule", "rng", "episodes", "step", "pending", "eval"):
        _assert_same(a[k], b[k], k)
    # the evaluation pool continues too: the evaluations at 2000 and 3000 are those without the interruption
    evals = lambda o: [(r["step"], r["eval_return"]) for r in read_jsonl(o / "eval.jsonl")]
    assert evals(out) == evals(out_a) and [s for s, _ in evals(out)] == [1000, 2000, 3000]
    assert b["eval"]["envs"] is not None and b["eval"]["resets"] == 1
    keys = lambda o: [r["key"] for r in read_jsonl(o / "labels.jsonl")]
    assert keys(out_a) == keys(out) and len(keys(out)) > 0


@pytest.mark.unit
def test_reward_epochs_flag_overrides_the_preset(tmp_path: Path) -> None:
    from varp_jax.train import resolve

    assert resolve(small_cfg(tmp_path / "a", "pebble")).reward_epochs == 3  # the --small preset
    assert resolve(RunConfig(task="soccer", method="varp")).reward_epochs == 10  # B-Pref MetaWorld
    assert resolve(small_cfg(tmp_path / "b", "pebble", reward_epochs=50)).reward_epochs == 50
    cfg = tyro.cli(RunConfig, args=["--task", "cheetah", "--reward-epochs", "7"])
    assert resolve(cfg).reward_epochs == 7
    with pytest.raises(SystemExit, match="reward-epochs must be >= 1"):
        run_cli.check(small_cfg(tmp_path / "c", "pebble", reward_epochs=0))


@pytest.mark.unit
def test_pool_workers_default_and_flag(tmp_path: Path, monkeypatch) -> None:
    from varp_jax.train import pool_workers, resolve

    monkeypatch.setattr("os.cpu_count", lambda: 4)
    r = resolve(RunConfig(task="walker", method="sac", num_envs=128))
    assert pool_workers(r, 128) == 4  # one per core, not 128 processes
    assert pool_workers(r, 3) == 3  # never more workers than environments
    r = resolve(RunConfig(task="walker", method="sac", num_envs=16, num_workers=8))
    assert pool_workers(r, 16) == 8 and pool_workers(r, 5) == 5
    with pytest.raises(SystemExit, match="num-workers must be >= 1"):
        run_cli.check(small_cfg(tmp_path / "c", "pebble", num_workers=0))


@pytest.mark.unit
def test_eval_workers_default_and_flag(tmp_path: Path, monkeypatch) -> None:
    from varp_jax.train import eval_workers, resolve

    monkeypatch.setattr("os.cpu_count", lambda: 16)
    assert eval_workers(resolve(RunConfig(task="walker", method="sac"))) == 10  # one per episode
    assert eval_workers(resolve(RunConfig(task="walker", method="sac", eval_episodes=32))) == 15  # cores - 1
    monkeypatch.setattr("os.cpu_count", lambda: 2)
    assert eval_workers(resolve(RunConfig(task="walker", method="sac"))) == 4  # at least 4, as before
    assert eval_workers(resolve(RunConfig(task="walker", method="sac", eval_episodes=3))) == 3
    monkeypatch.setattr("os.cpu_count", lambda: None)
    assert eval_workers(resolve(RunConfig(task="walker", method="sac"))) == 4
    r = resolve(RunConfig(task="walker", method="sac", eval_workers=6, eval_episodes=4))
    assert eval_workers(r) == 4  # never more workers than episodes
    with pytest.raises(SystemExit, match="eval-workers must be >= 1"):
        run_cli.check(small_cfg(tmp_path / "c", "pebble", eval_workers=0))
