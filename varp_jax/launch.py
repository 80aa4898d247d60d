"""Start training: pick the trainer of a resolved config's backend and run it.

It stands above both backends (:mod:`varp_jax.train`, the CPU environment pool, and
:mod:`varp_jax.mjx.loop`, the jitted MJX loop, which builds on the first), so the CPU trainer's
module no longer imports the MJX loop to pick it. :func:`train` is the library
entry point (``varp_jax.run_training``); :func:`plan` (a config's runs: its seeds and run group, each
checked by :func:`check`, the refusals of bad input and of a run directory that already holds a run),
:func:`finished` and :func:`train_runs` are what the
command line (``experiments/run.py``) shares with it, so a run made either way is the same runs with
the same files.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

from varp_jax.config import RunConfig
from varp_jax.run_io import run_dir_lock
from varp_jax.train.learner import Trainer
from varp_jax.train.settings import Resolved, resolve, with_labeller

# what means a run directory holds a run: a recorded step (a row of metrics.jsonl or eval.jsonl, or a
# checkpoint). config.json alone does not: a start that stopped before its first step (a worker that did not
# start, a setting refused by a trainer) leaves it, and the corrected retry may use the folder.
ROW_FILES = ("metrics.jsonl", "eval.jsonl")


class RunRefused(ValueError):
    """Input a run refuses before any work starts; the command line prints it after ``error:``."""


def check(cfg: RunConfig, *, labeller: Any = None) -> Resolved:
    """Resolve ``cfg`` and refuse bad input before any work starts: ``ValueError`` (an unknown task,
    a bad combination of settings, :class:`RunRefused`: no API key for ``--labeller vlm``, no goal text,
    a run directory that already holds a run without ``resume``, or one of another task or method, or
    a ``resume`` whose ``steps`` fall short of the step the run has reached).
    ``labeller``: the user's labeller object, when one is given (then no API key or goal text is
    needed). Returns the resolved config."""
    r = resolve(cfg)
    if labeller is None and r.labeller == "vlm":
        if not os.environ.get(cfg.api_key_env):
            raise RunRefused(f"--labeller vlm needs an API key in the environment variable "
                             f"{cfg.api_key_env} (set it, or name another with --api-key-env); "
                             f"or run offline with --labeller scripted (ground-truth preferences).")
        from varp_jax.labelling.prompts import UnknownTaskError as NoGoalText
        from varp_jax.labelling.prompts import load_goal

        try:
            load_goal(r.task, cfg.goal, cfg.goal_file)
        except (NoGoalText, OSError, ValueError) as e:
            raise RunRefused(f"{e}; give the task's goal text with --goal TEXT or --goal-file PATH") from None
    out = Path(r.out)
    if not cfg.resume and holds_run(out):
        raise RunRefused(f"{out} already holds a run; pass --resume to continue it or choose another "
                         f"--out (in the library: RunConfig(resume=True) or another out)")
    if cfg.resume and (out / "config.json").exists():
        old = json.loads((out / "config.json").read_text())
        if old.get("task") != r.task or old.get("run", {}).get("method") != cfg.method:
            was = f"{old.get('task')}/{old.get('run', {}).get('method')}"
            raise RunRefused(f"{out} holds a run of {was}, not {r.task}/{cfg.method}")
    if cfg.resume:
        check_horizon(r)
    return r


def holds_run(out: Path) -> bool:
    """Whether the run directory ``out`` holds a run: a step is recorded there (a row of
    ``metrics.jsonl`` or ``eval.jsonl``, or a checkpoint). A folder a start left before its first step
    (``config.json``, an empty log) does not, so the retry needs no ``--resume``."""
    if (out / "checkpoints" / "LATEST").exists():
        return True
    from varp_jax.run_io import read_jsonl

    return any((out / f).exists() and read_jsonl(out / f) for f in ROW_FILES)


def reached_step(out: Path) -> int | None:
    """The step of the latest checkpoint in ``out`` (where ``--resume`` continues), else ``None``."""
    latest = out / "checkpoints" / "LATEST"
    if not latest.exists():
        return None
    name = latest.read_text().strip()
    try:
        return int(name.removeprefix("step_"))
    except ValueError:
        return None


def check_horizon(r: Resolved) -> None:
    """``--resume --steps N``: refuse an ``N`` short of the step the run's checkpoint reached (a longer
    ``N`` continues the run to ``N``; the same ``N`` as reached finds the run finished)."""
    at = reached_step(Path(r.out))
    if at is not None and r.steps < at:
        raise RunRefused(f"--steps {r.steps:,} is shorter than the {at:,} steps the run in {r.out} has "
                         f"reached; resume with --steps {at:,} or more (without --steps: its own horizon)")


def with_old_horizon(cfg: RunConfig) -> RunConfig:
    """``--resume`` without ``--steps``: the horizon the run's ``config.json`` records (not the preset's),
    so a resume continues the run to its own end; ``--steps N`` continues it to ``N``."""
    path = Path(resolve(cfg).out) / "config.json"
    if not cfg.resume or cfg.steps is not None or not path.exists():
        return cfg
    steps = json.loads(path.read_text()).get("steps")
    return cfg if steps is None else dataclasses.replace(cfg, steps=int(steps))


def finished(rs: list[Resolved]) -> list[dict[str, Any]] | None:
    """When every run of ``rs`` resumes a run that already reached its ``steps`` (a checkpoint at that
    step and its ``summary.json``): their summaries as written, else ``None``. A resume of a finished run
    then changes nothing (no row, no checkpoint, no new ``summary.json``). A run whose final checkpoint
    is damaged is not finished: its resume restores the checkpoint before and writes the final one again.
    """
    from varp_jax.checkpoint import CheckpointDamaged, Checkpointer

    out = []
    for r in rs:
        path = Path(r.out) / "summary.json"
        if not r.run.resume or reached_step(Path(r.out)) != r.steps or not path.exists():
            return None
        ckpts = Path(r.out) / "checkpoints"
        try:
            Checkpointer(ckpts).verify(ckpts / f"step_{r.steps:09d}")
        except CheckpointDamaged:
            return None
        out.append(json.loads(path.read_text()))
    return out


def plan(cfg: RunConfig, *, labeller: Any = None) -> list[Resolved]:
    """The runs ``cfg`` asks for, each resolved and checked (:func:`check`): one, or with ``seeds``
    a run per seed, or a run group's variants crossed with the seeds
    (:func:`varp_jax.train.group.expand`). What the command line and the library both train. With a
    user's ``labeller`` object (one run only), the run is set up for it
    (:func:`~varp_jax.train.settings.with_labeller`), as the trainers expect."""
    from varp_jax.train.group import expand

    rs = [check(with_old_horizon(c), labeller=labeller) for c in expand(cfg)]
    if labeller is None:
        return rs
    if len(rs) > 1:
        raise RunRefused(f"a labeller object labels one run; this config makes {len(rs)} (seeds or a run "
                         f"group): call run_training once per seed, or leave labeller out")
    return [with_labeller(rs[0], labeller)]


def write_config(r: Resolved) -> Path:
    """``<out>/config.json``: the resolved config (what ``experiments.plot``, ``--resume`` and
    :func:`varp_jax.load_policy` read). Creates the run directory."""
    out = Path(r.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(r.to_json(), indent=2))
    return out / "config.json"


def train(cfg: RunConfig, *, labeller: Any = None, reward_net: Any = None) -> dict[str, Any]:
    """Resolve ``cfg``, train, and return a summary (the library entry point); with ``seeds`` or a run
    group (``lams``, ``agent_terms``, ``run_names``) every run of it, as the command line trains them
    (:func:`plan`), and a list of their summaries.

    Extension points (both default to what ``cfg`` asks for):

    * ``labeller``: your own :class:`~varp_jax.labelling.base.Labeller` object (see
      :class:`Trainer`), e.g. a VLM labeller built with
      :func:`~varp_jax.labelling.vlm.make_vlm_labeller` and a custom goal text.
    * ``reward_net``: a zero-argument factory of a ``flax.linen.Module`` mapping
      ``[..., obs_dim + act_dim] -> [..., 1]``, used for every reward-model member instead of the
      MLP (:attr:`~varp_jax.reward_model.RewardConfig.net`).

    It applies the command line's checks (:func:`check`: bad input, and a run directory that already
    holds a run unless ``cfg.resume``, raise ``ValueError`` before any work starts; with a VLM labeller
    its endpoint must answer one cheap request, else
    :class:`~varp_jax.labelling.vlm_client.VLMPreflightError`, a ``ValueError``) and writes its
    files (``config.json`` first; the training loop writes ``summary.json`` at the end), so a library
    run is plotted, resumed and loaded (:func:`varp_jax.load_policy`) as a command-line run is. The
    run directory is locked for the run (:func:`~varp_jax.run_io.run_dir_lock`): while another
    process writes it, this raises :class:`~varp_jax.run_io.RunDirBusy` before anything is written.

    A VLM that gives no usable answer to ``--vlm-max-failures`` queries in a row stops the run after
    a checkpoint with :class:`~varp_jax.labelling.vlm_client.VLMUnavailable` (``resume=True`` continues).

    Environments run in worker processes started with ``spawn``, which import the calling script
    again: in a script, call this under ``if __name__ == "__main__":``.
    """
    for field, default in (("reward_dtype", "float32"), ("reward_init", "lecun")):
        if reward_net is not None and (value := getattr(cfg, field)) != default:
            raise ValueError(f"{field}={value!r} applies to the built-in reward MLP; set it inside your "
                             "own reward_net instead")
    check_caller()
    rs = plan(cfg, labeller=labeller)
    if reward_net is not None:
        rs = [dataclasses.replace(r, reward=dataclasses.replace(r.reward, net=reward_net)) for r in rs]
    done = finished(rs)
    if done is not None:
        print(finished_line(rs))
        return done[0] if len(rs) == 1 else done
    from varp_jax.labelling.run_guard import preflight_run

    preflight_run(rs[0], labeller)  # a VLM's endpoint answers one cheap request, else VLMPreflightError
    with run_dir_lock([r.out for r in rs]):  # RunDirBusy if another process is writing a run directory
        summaries = train_runs(rs, labeller=labeller)  # config.json first; summary.json at the end
        return summaries[0] if len(rs) == 1 else summaries


def finished_line(rs: list[Resolved]) -> str:
    """What a resume of finished runs prints: nothing was trained, nothing written."""
    where = ", ".join(r.out for r in rs)
    return (f"{where}: already finished at step {rs[0].steps:,}; nothing to do (summary.json unchanged; "
            f"--steps N with a larger N continues it)")


def train_runs(rs: list[Resolved], labeller: Any = None) -> list[dict[str, Any]]:
    """Train the runs ``rs`` (:func:`plan`) in this process and return their summaries: each run's
    ``config.json`` first (:func:`write_config`), then one run alone (:func:`make_trainer`), several as
    one group (``MultiSeedTrainer``; on MJX the vmapped ``MJXSeedsTrainer``), whose loop writes each
    run's ``summary.json``. The command line and the library both call it."""
    for r in rs:
        write_config(r)
    if len(rs) == 1:
        return [make_trainer(rs[0], labeller=labeller).run()]
    if rs[0].backend == "mjx":  # the runs' device loops as one vmapped program
        from varp_jax.mjx.loop import MJXSeedsTrainer

        print(f"MJX: the {len(rs)} seeds run as one vmapped program (each its own run directory)")
        return MJXSeedsTrainer(rs).run()
    from varp_jax.train import MultiSeedTrainer

    return MultiSeedTrainer(rs).run()


def check_caller() -> None:
    """Refuse a call of ``run_training`` from the top level of the ``__main__`` script outside
    ``if __name__ == "__main__":`` before anything is written: the environment workers start with
    ``spawn``, which imports the script again in each worker, and each would start the run again."""
    import ast
    import inspect
    import sys

    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    if main is None or not path or not str(path).endswith(".py"):
        return  # python -c, a REPL, a notebook: nothing imports it again
    frame = inspect.currentframe()
    while frame is not None and not (frame.f_globals is vars(main) and frame.f_code.co_name == "<module>"):
        frame = frame.f_back
    if frame is None:
        return  # called from a function: the guard is the caller's business
    line = frame.f_lineno
    try:
        tree = ast.parse(Path(path).read_text())
    except (OSError, SyntaxError):
        return
    for node in tree.body:
        if node.lineno <= line <= (node.end_lineno or node.lineno):
            if isinstance(node, ast.If) and "__main__" in ast.unparse(node.test):
                return
            break
    raise RunRefused(f"{path}, line {line}: run_training is called outside `if __name__ == \"__main__\":`; "
                     f"the environment workers start with spawn, which imports the script again in each "
                     f"worker, so put the call under that guard")


def make_trainer(r: Resolved, labeller: Any = None) -> Trainer:
    """The trainer of ``r.backend``: :class:`Trainer` (CPU pools) or
    :class:`varp_jax.mjx.loop.MJXTrainer` (the jitted MJX loop)."""
    if r.backend == "mjx":
        from varp_jax.mjx.loop import MJXTrainer  # imported when used: MJX adds ~0.7 s to the import

        return MJXTrainer(r, labeller=labeller)
    return Trainer(r, labeller=labeller)
