"""Studies: ``python -m experiments.study run studies/NAME.toml`` and ``... report results/NAME``.

A study file (TOML, ``docs/studies.md`` has the format) names its cells (task x method x agent
form x lam x segment kind x steps, plus any other :class:`~varp_jax.config.RunConfig` field), the
seeds, and the paper's claims that the report checks.

``run`` trains the cells that are not complete yet. A cell is complete when
``results/NAME/CELL/seed<k>/summary.json`` exists for every requested seed. Each cell runs as one
``python -m experiments.run --seeds ...`` subprocess (its missing seeds) into
``runs/study/NAME/CELL/s<k>``; a killed cell resumes from its checkpoints. After each process ends
(success, error or signal) its small files (config.json, eval.jsonl, metrics.jsonl, summary.json;
never checkpoints) are copied into ``results/NAME/CELL/seed<k>/``, with the provenance (commit,
hardware, date, command) added to that config.json under ``"study"``. ``--jobs N`` runs N cells
at once; ``--ray`` dispatches the seeds through ``experiments.sweep``'s Ray runner instead.
SIGINT/SIGTERM is forwarded to the running cells (they checkpoint and exit 130), their files are
harvested, and the command exits 130.

``report`` (``experiments/study_report.py``) builds ``report.md`` and PNGs from ``results/NAME``
alone.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import math
import os
import platform
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
import tomllib
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import tyro

from varp_jax.config import RunConfig

#: Top-level keys of a study file (anything else is refused, so a typo is not silently ignored).
STUDY_KEYS = {"name", "description", "seeds", "min_seeds", "final_evals", "defaults", "cells", "claims",
              "ray"}
#: Keys of a cell besides RunConfig fields.
CELL_KEYS = {"name", "label"}
#: RunConfig fields the runner sets itself.
RUNNER_FIELDS = {"seed", "seeds", "out", "resume", "lams", "agent_terms", "run_names"}
#: Keys of the ``[ray]`` table.
RAY_KEYS = {"gpus_per_trial", "cpus_per_trial", "env", "max_retries"}
#: Small files of a run directory copied into results/ (checkpoints never are).
HARVEST_FILES = ("config.json", "eval.jsonl", "metrics.jsonl", "summary.json")
#: Claim kinds and their required keys (``docs/studies.md`` gives the verdict rules).
CLAIM_KINDS: dict[str, set[str]] = {
    "relative_gain": {"treatment", "baseline", "metric", "low"},
    "lower": {"treatment", "baseline", "metric"},
    "less_than": {"cell", "metric", "value"},
    "value": {"cell", "metric", "low", "high"},
}
CLAIM_KEYS = {"kind", "text", "treatment", "baseline", "cell", "metric", "low", "high", "value"}
#: Metrics a claim may name: (source file, column, how a seed's value is taken from its rows):
#: ``final`` the mean of the last ``final_evals`` rows, ``drop`` the largest fall below the running
#: maximum (a measure of instability).
METRICS: dict[str, tuple[str, str, str]] = {
    "return": ("eval", "eval_return", "final"),
    "success": ("eval", "eval_success", "final"),
    "misalignment": ("metrics", "misalignment", "final"),
    "episode_return": ("metrics", "episode_return", "final"),
    "return_drop": ("eval", "eval_return", "drop"),
    "success_drop": ("eval", "eval_success", "drop"),
}
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]*$")


class StudyError(SystemExit):
    """Bad study file or request; the message starts with ``error:`` (exit code 1 from the CLI)."""

    def __init__(self, msg: str):
        super().__init__(msg if msg.startswith("error:") else f"error: {msg}")


# ---------------------------------------------------------------------------------- study file


@dataclass(frozen=True)
class Cell:
    """One configuration of a study: RunConfig fields (``fields``) trained for every seed."""

    name: str
    fields: dict[str, Any]
    label: str = ""

    @property
    def task(self) -> str:
        return str(self.fields.get("task", RunConfig.task))


@dataclass(frozen=True)
class Claim:
    kind: str
    text: str
    metric: str
    treatment: str | None = None
    baseline: str | None = None
    cell: str | None = None
    low: float | None = None
    high: float | None = None
    value: float | None = None


@dataclass(frozen=True)
class Study:
    name: str
    seeds: tuple[int, ...]
    min_seeds: int
    cells: tuple[Cell, ...]
    claims: tuple[Claim, ...] = ()
    description: str = ""
    final_evals: int = 1
    """The final value of a seed: the mean of its last ``final_evals`` evaluations."""
    ray: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    def cell(self, name: str) -> Cell:
        for c in self.cells:
            if c.name == name:
                return c
        raise StudyError(f"study {self.name} has no cell {name!r}; its cells: {', '.join(self.cell_names)}")

    @property
    def cell_names(self) -> list[str]:
        return [c.name for c in self.cells]


def _check_fields(where: str, d: dict[str, Any], *, extra: set[str] = frozenset()) -> dict[str, Any]:
    from experiments.sweep import _type_ok

    hints = typing.get_type_hints(RunConfig)
    out = {}
    for k, v in d.items():
        if k in extra:
            continue
        if k in RUNNER_FIELDS:
            raise StudyError(f"{where}.{k} is set by the study runner (seeds come from 'seeds', run "
                             f"directories from the cell name)")
        if k not in hints:
            raise StudyError(f"{where}.{k}: RunConfig has no field {k!r} (python -m experiments.run --help "
                             f"lists them)")
        if not _type_ok(v, hints[k]):
            raise StudyError(f"{where}.{k} = {v!r} does not fit the field's type {hints[k]}")
        out[k] = tuple(v) if isinstance(v, list) else v
    return out


def _int_list(raw: dict[str, Any], key: str) -> tuple[int, ...]:
    v = raw.get(key)
    if (not isinstance(v, list) or not v
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in v)):
        raise StudyError(f"'{key}' must be a non-empty list of integers >= 0, got {v!r}")
    if len(set(v)) != len(v):
        raise StudyError(f"'{key}' lists a seed twice: {v!r}")
    return tuple(v)


def _number(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise StudyError(f"{where} must be a number, got {v!r}")
    return float(v)


def _parse_claim(i: int, raw: Any, cells: set[str]) -> Claim:
    where = f"claims[{i}]"
    if not isinstance(raw, dict):
        raise StudyError(f"{where} must be a table")
    unknown = sorted(set(raw) - CLAIM_KEYS)
    if unknown:
        raise StudyError(f"{where}: unknown key(s) {', '.join(unknown)}; known: "
                         f"{', '.join(sorted(CLAIM_KEYS))}")
    kind = raw.get("kind")
    if kind not in CLAIM_KINDS:
        raise StudyError(f"{where}.kind = {kind!r}; known kinds: {', '.join(CLAIM_KINDS)}")
    missing = sorted(CLAIM_KINDS[kind] - set(raw))
    if missing:
        raise StudyError(f"{where} ({kind}) needs {', '.join(missing)}")
    if raw["metric"] not in METRICS:
        raise StudyError(f"{where}.metric = {raw['metric']!r}; known: {', '.join(METRICS)}")
    for k in ("treatment", "baseline", "cell"):
        if k in raw and raw[k] not in cells:
            raise StudyError(f"{where}.{k} = {raw[k]!r} is not a cell of the study; cells: "
                             f"{', '.join(sorted(cells))}")
    text = raw.get("text", "")
    if not isinstance(text, str):
        raise StudyError(f"{where}.text must be a string")
    nums = {k: _number(f"{where}.{k}", raw[k]) for k in ("low", "high", "value") if k in raw}
    if "low" in nums and "high" in nums and nums["low"] > nums["high"]:
        raise StudyError(f"{where}: low {nums['low']} > high {nums['high']}")
    return Claim(kind=kind, text=text, metric=raw["metric"], treatment=raw.get("treatment"),
                 baseline=raw.get("baseline"), cell=raw.get("cell"), **nums)


def parse_study(raw: dict[str, Any], *, path: Path | None = None) -> Study:
    """Check a raw study dict and turn it into a :class:`Study`; raises :class:`StudyError`."""
    unknown = sorted(set(raw) - STUDY_KEYS)
    if unknown:
        raise StudyError(f"unknown study key(s) {', '.join(unknown)}; known: {', '.join(sorted(STUDY_KEYS))}")
    name = raw.get("name")
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise StudyError(f"'name' must be a name of letters, digits and ._+- , got {name!r}")
    seeds = _int_list(raw, "seeds")
    min_seeds = raw.get("min_seeds", len(seeds))
    if isinstance(min_seeds, bool) or not isinstance(min_seeds, int) or not 1 <= min_seeds <= len(seeds):
        raise StudyError(f"'min_seeds' must be an integer from 1 to the number of seeds ({len(seeds)}), "
                         f"got {min_seeds!r}")
    final_evals = raw.get("final_evals", 1)
    if isinstance(final_evals, bool) or not isinstance(final_evals, int) or final_evals < 1:
        raise StudyError(f"'final_evals' must be an integer >= 1, got {final_evals!r}")
    defaults = raw.get("defaults", {})
    if not isinstance(defaults, dict):
        raise StudyError("'defaults' must be a table of RunConfig fields")
    defaults = _check_fields("defaults", defaults)
    cells_raw = raw.get("cells")
    if not isinstance(cells_raw, list) or not cells_raw:
        raise StudyError("a study needs at least one [[cells]] table (name, task, method, ...)")
    cells: list[Cell] = []
    for i, c in enumerate(cells_raw):
        if not isinstance(c, dict):
            raise StudyError(f"cells[{i}] must be a table")
        cname = c.get("name")
        if not isinstance(cname, str) or not NAME_RE.match(cname):
            raise StudyError(f"cells[{i}].name must be a name of letters, digits and ._+- (a folder name), "
                             f"got {cname!r}")
        if cname in {x.name for x in cells}:
            raise StudyError(f"two cells are named {cname!r}")
        label = c.get("label", "")
        if not isinstance(label, str):
            raise StudyError(f"cells[{i}].label must be a string")
        f = dict(defaults, **_check_fields(f"cells[{i}] ({cname})", c, extra=CELL_KEYS))
        if "task" not in f or "method" not in f:
            raise StudyError(f"cell {cname} needs a task and a method (in the cell or in [defaults])")
        cells.append(Cell(name=cname, fields=f, label=label or cname))
    names = {c.name for c in cells}
    claims_raw = raw.get("claims", [])
    if not isinstance(claims_raw, list):
        raise StudyError("'claims' must be a list of [[claims]] tables")
    claims = tuple(_parse_claim(i, c, names) for i, c in enumerate(claims_raw))
    ray = raw.get("ray", {})
    if not isinstance(ray, dict) or set(ray) - RAY_KEYS:
        raise StudyError(f"'ray' must be a table with keys among {', '.join(sorted(RAY_KEYS))}, got {ray!r}")
    desc = raw.get("description", "")
    if not isinstance(desc, str):
        raise StudyError("'description' must be a string")
    return Study(name=name, seeds=seeds, min_seeds=min_seeds, cells=tuple(cells), claims=claims,
                 description=desc, final_evals=final_evals, ray=dict(ray), path=path)


def load_study(path: str | Path) -> Study:
    """Read and check a study file (TOML)."""
    p = Path(path)
    if not p.is_file():
        raise StudyError(f"no study file at {p} (the study files are in studies/*.toml)")
    if p.suffix.lower() != ".toml":
        raise StudyError(f"{p}: a study file is a .toml file")
    try:
        raw = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise StudyError(f"{p} does not parse as TOML: {e}") from None
    return parse_study(raw, path=p)


def validate_cells(study: Study, cells: Sequence[Cell], *, small: bool = False) -> None:
    """Build and resolve every cell's RunConfig (task names, presets), so a typo fails before any run."""
    from varp_jax.envs import UnknownTaskError
    from varp_jax.train import resolve

    problems = []
    for c in cells:
        try:
            resolve(cell_config(c, seeds=study.seeds, out="x", small=small))
        except (UnknownTaskError, ValueError, TypeError) as e:
            problems.append(f"cell {c.name}: {e}")
    if problems:
        raise StudyError("the study's cells do not resolve:\n  " + "\n  ".join(problems))


def select_cells(study: Study, names: Sequence[str] | None) -> list[Cell]:
    if not names:
        return list(study.cells)
    unknown = [n for n in names if n not in study.cell_names]
    if unknown:
        raise StudyError(f"unknown cell(s) {', '.join(unknown)} in study {study.name}; its cells: "
                         f"{', '.join(study.cell_names)}")
    return [c for c in study.cells if c.name in names]


def parse_seeds(text: str | None, study: Study) -> tuple[int, ...]:
    if text is None:
        return study.seeds
    try:
        seeds = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise StudyError(f"--seeds takes comma-separated integers, e.g. 0,1; got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise StudyError(f"--seeds must list distinct integers >= 0, got {text!r}")
    return seeds


# ---------------------------------------------------------------------------------- cells and seeds


def cell_config(cell: Cell, *, seeds: Sequence[int], out: str, small: bool = False,
                resume: bool = False) -> RunConfig:
    kw = dict(cell.fields, progress=False)
    if small:
        kw["small"] = True
    return RunConfig(**kw, seeds=",".join(map(str, seeds)), out=out, resume=resume)


def cli_args(cfg: RunConfig, keep: typing.Iterable[str] = ()) -> list[str]:
    """The ``experiments.run`` flags of the fields of ``cfg`` that differ from RunConfig's defaults or
    are named in ``keep`` (a cell's own fields: a command keeps meaning the same if a default changes)."""
    args: list[str] = []
    keep = set(keep)
    for f in dataclasses.fields(RunConfig):
        v = getattr(cfg, f.name)
        if v == f.default and f.name not in keep:
            continue
        flag = "--" + f.name.replace("_", "-")
        if isinstance(v, bool) and "None" in str(f.type):  # bool | None: tyro takes a value
            args += [flag, str(v)]
        elif isinstance(v, bool):
            args.append(flag if v else "--no-" + f.name.replace("_", "-"))
        elif v is None:
            args += [flag, "None"]
        elif isinstance(v, tuple):
            args += [flag, *map(str, v)]
        else:
            args += [flag, repr(v) if isinstance(v, float) else str(v)]
    return args


def ckpt_step(run_dir: Path) -> int | None:
    """The step of the latest checkpoint of a run directory (None: no checkpoint)."""
    d = run_dir / "checkpoints"
    steps = [int(p.name.removeprefix("step_")) for p in d.glob("step_*") if p.name[5:].isdigit()]
    return max(steps) if steps else None


@dataclass(frozen=True)
class SeedState:
    seed: int
    state: str
    """``done`` (results hold summary.json), ``harvest`` (the run finished; its files are not in
    results yet), ``resume`` (a started run: continue it), or ``new``."""
    step: int = 0
    """The checkpoint step a ``resume`` continues from (0: none, the run restarts)."""


@dataclass(frozen=True)
class Paths:
    results: Path
    runs: Path

    def result(self, cell: str, seed: int) -> Path:
        return self.results / cell / f"seed{seed}"

    def cell_run(self, cell: str) -> Path:
        return self.runs / cell

    def run(self, cell: str, seed: int) -> Path:
        return self.runs / cell / f"s{seed}"


def seed_states(paths: Paths, cell: Cell, seeds: Sequence[int]) -> list[SeedState]:
    out = []
    for s in seeds:
        run = paths.run(cell.name, s)
        if (paths.result(cell.name, s) / "summary.json").exists():
            out.append(SeedState(s, "done"))
        elif (run / "summary.json").exists():
            out.append(SeedState(s, "harvest"))
        elif (run / "config.json").exists():
            out.append(SeedState(s, "resume", ckpt_step(run) or 0))
        else:
            out.append(SeedState(s, "new"))
    return out


@dataclass
class Launch:
    """One ``experiments.run`` process: seeds (of one cell, or of a group of cells) that resume from
    the same step."""

    seeds: tuple[int, ...]
    resume: bool
    step: int
    argv: list[str]
    cells: tuple[Cell, ...] = ()
    """The cells it trains (several: a run group, each cell's seeds in ``<runs>/<cell>/s<k>``)."""


def launches(paths: Paths, cell: Cell, states: Sequence[SeedState], *, small: bool = False) -> list[Launch]:
    """The processes that train a cell's missing seeds. Seeds that continue from the same step share
    one process (``--seeds``); ``experiments.run`` trains the seeds of one process in lockstep and
    refuses seeds resumed at different steps, so a cell whose seeds stopped at different steps (e.g.
    MJX, which runs them one after another) gets one process per step, run one after another.
    ``--resume`` is passed when one of the process's seed directories already holds a run."""
    groups: dict[int, list[SeedState]] = {}
    for st in states:
        if st.state in ("new", "resume"):
            groups.setdefault(st.step, []).append(st)
    out = []
    for step in sorted(groups, reverse=True):  # the furthest first: its seeds finish soonest
        g = groups[step]
        seeds = tuple(st.seed for st in g)
        resume = any(st.state == "resume" for st in g)
        cfg = cell_config(cell, seeds=seeds, out=str(paths.cell_run(cell.name)), small=small, resume=resume)
        argv = [sys.executable, "-m", "experiments.run", *cli_args(cfg, cell.fields)]
        out.append(Launch(seeds, resume, step, argv))
    return out


def group_cells(cells: Sequence[Cell]) -> list[list[Cell]]:
    """The cells that can train in one process (a run group: the same fields but for ``lam`` and
    ``agent_term``; :func:`varp_jax.train.group.differences`), in the study's order: each group sits
    where its first cell does."""
    from varp_jax.train.group import differences

    groups: list[list[Cell]] = []
    for c in cells:
        for g in groups:
            if not differences(g[0].fields, c.fields):
                g.append(c)
                break
        else:
            groups.append([c])
    return groups


def why_apart(groups: Sequence[Sequence[Cell]]) -> list[str]:
    """For ``--dry-run``: why each group of a task could not join the task's groups before it."""
    from varp_jax.train.group import differences

    lines = []
    for i, g in enumerate(groups):
        for h in groups[:i]:
            if h[0].task == g[0].task:
                diff = ", ".join(differences(h[0].fields, g[0].fields))
                lines.append(f"{g[0].name} not with {h[0].name}: {diff}")
    return lines


def group_config(cells: Sequence[Cell], *, seeds: Sequence[int], out: str, small: bool = False,
                 resume: bool = False) -> RunConfig:
    """One ``experiments.run`` config that trains ``cells`` x ``seeds`` as one run group: the cells'
    common fields, their ``lam`` (``none``: the method's preset) and ``agent_term`` as ``--lams`` /
    ``--agent-terms``, their names as ``--run-names`` (so run directories are ``out/<cell>/s<k>``)."""
    kw = {k: v for k, v in cells[0].fields.items() if k not in ("lam", "agent_term")}
    kw["progress"] = False
    if small:
        kw["small"] = True
    lams = ",".join("none" if c.fields.get("lam") is None else repr(float(c.fields["lam"])) for c in cells)
    forms = ",".join(str(c.fields.get("agent_term", RunConfig.agent_term)) for c in cells)
    return RunConfig(**kw, seeds=",".join(map(str, seeds)), out=out, resume=resume, lams=lams,
                     agent_terms=forms, run_names=",".join(c.name for c in cells))


def group_launches(paths: Paths, cells: Sequence[Cell], states: dict[str, Sequence[SeedState]], *,
                   small: bool = False) -> list[Launch]:
    """The processes that train the missing seeds of a group of cells (:func:`group_cells`). The
    runs of one process must resume at one step, and a process trains every seed of its cells (a
    product), so the seeds are split by checkpoint step (furthest first) and, within a step, the cells
    that miss the same seeds share a process. A group of one cell is :func:`launches`."""
    if len(cells) == 1:
        alone = launches(paths, cells[0], states[cells[0].name], small=small)
        return [dataclasses.replace(la, cells=(cells[0],)) for la in alone]
    by_step: dict[int, dict[str, list[SeedState]]] = {}
    for c in cells:
        for st in states[c.name]:
            if st.state in ("new", "resume"):
                by_step.setdefault(st.step, {}).setdefault(c.name, []).append(st)
    out = []
    for step in sorted(by_step, reverse=True):
        by_seeds: dict[tuple[int, ...], list[Cell]] = {}
        for c in cells:
            sts = by_step[step].get(c.name)
            if sts:
                by_seeds.setdefault(tuple(st.seed for st in sts), []).append(c)
        for seeds, cs in by_seeds.items():
            resume = any(st.state == "resume" for c in cs for st in by_step[step][c.name])
            if len(cs) == 1:
                cfg = cell_config(cs[0], seeds=seeds, out=str(paths.cell_run(cs[0].name)), small=small,
                                  resume=resume)
                keep: set[str] = set(cs[0].fields)
            else:
                cfg = group_config(cs, seeds=seeds, out=str(paths.runs), small=small, resume=resume)
                keep = (set(cs[0].fields) - {"lam", "agent_term"}) | {"lams", "agent_terms", "run_names"}
            argv = [sys.executable, "-m", "experiments.run", *cli_args(cfg, keep)]
            out.append(Launch(seeds, resume, step, argv, cells=tuple(cs)))
    return out


# ---------------------------------------------------------------------------------- provenance


def git_info(cwd: str | Path = ".") -> dict[str, Any]:
    def git(*a: str) -> str | None:
        try:
            r = subprocess.run(["git", *a], cwd=cwd, capture_output=True, text=True, timeout=30)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return r.stdout.strip() if r.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no")
    if commit is None and os.environ.get("VARP_JAX_COMMIT"):  # a copy of the tree without .git
        return {"commit": os.environ["VARP_JAX_COMMIT"], "dirty": None, "commit_from": "VARP_JAX_COMMIT"}
    return {"commit": commit, "dirty": None if status is None else bool(status)}


_HARDWARE: dict[str, Any] | None = None


def hardware() -> dict[str, Any]:
    """This machine: JAX's default device (asked in a subprocess, so that this process never takes
    GPU memory), CPU count, platform. Computed once per process."""
    global _HARDWARE
    if _HARDWARE is None:
        code = ("import json, jax; d = jax.devices(); "
                "print(json.dumps({'jax_platform': d[0].platform, 'jax_device_kind': d[0].device_kind, "
                "'jax_device_count': len(d), 'jax_version': jax.__version__}))")
        env = dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false")
        info: dict[str, Any] = {}
        try:
            r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                               env=env)
            info = json.loads(r.stdout.strip().splitlines()[-1]) if r.returncode == 0 else {}
        except (OSError, subprocess.TimeoutExpired, ValueError, IndexError):
            pass
        _HARDWARE = dict(info, cpu_count=os.cpu_count(), platform=platform.platform(),
                         machine=platform.machine(), python=platform.python_version())
    return _HARDWARE


def steps_reached(run_dir: Path) -> int:
    """The last step logged in a run's metrics.jsonl or eval.jsonl (0 when none)."""
    from varp_jax.run_io import read_jsonl

    steps = [int(r["step"]) for n in ("metrics.jsonl", "eval.jsonl") for r in read_jsonl(run_dir / n)
             if isinstance(r.get("step"), int | float)]
    return max(steps, default=0)


def harvest(paths: Paths, cell: Cell, seeds: Sequence[int], provenance: dict[str, Any] | None) -> list[str]:
    """Copy each seed's small files into ``results/NAME/CELL/seed<k>/`` and add ``provenance`` (one
    entry per process that trained it) to that config.json under ``"study"``. Returns a line per seed."""
    lines = []
    for s in seeds:
        run, dst = paths.run(cell.name, s), paths.result(cell.name, s)
        if not (run / "config.json").exists():
            continue
        if (dst / "summary.json").exists():
            continue  # complete already; never overwritten
        old_study = {}
        if (dst / "config.json").exists():
            try:
                old_study = json.loads((dst / "config.json").read_text()).get("study", {})
            except (OSError, ValueError):
                old_study = {}
        dst.mkdir(parents=True, exist_ok=True)
        for n in HARVEST_FILES:
            if (run / n).exists():
                shutil.copyfile(run / n, dst / n)
            elif (dst / n).exists():
                (dst / n).unlink()
        conf = json.loads((dst / "config.json").read_text())
        history = list(old_study.get("processes", []))
        if provenance is not None:
            history.append(provenance)
        done = (dst / "summary.json").exists()
        conf["study"] = {"cell": cell.name, "seed": s, "status": "done" if done else "partial",
                         "steps_reached": steps_reached(dst), "processes": history}
        (dst / "config.json").write_text(json.dumps(conf, indent=2, default=str))
        lines.append(f"seed {s}: {conf['study']['status']} at step {conf['study']['steps_reached']:,}")
    return lines


def provenance(argv: Sequence[str], rc: int | None, started: float, *, via: str = "subprocess"
               ) -> dict[str, Any]:
    """What a harvested seed records about the process that trained it."""
    date = dt.datetime.fromtimestamp(started, dt.UTC).isoformat(timespec="seconds")
    return {**git_info(), "hardware": hardware(), "date": date, "wall_s": round(time.time() - started, 1),
            "command": shlex.join(argv), "returncode": rc, "via": via}


# ---------------------------------------------------------------------------------- running


@dataclass
class CellJob:
    """A cell being trained: its processes, run one after another."""

    cell: Cell
    seeds: tuple[int, ...]
    todo: list[Launch]
    log: Path
    proc: subprocess.Popen | None = None
    launch: Launch | None = None
    t0: float = 0.0
    cell_t0: float = 0.0
    failed: int | None = None
    cells: tuple[Cell, ...] = ()
    """Every cell of the job (a run group: several); ``()``: ``cell`` alone."""

    @property
    def name(self) -> str:
        return "+".join(c.name for c in self.cells) if len(self.cells) > 1 else self.cell.name


class Runner:
    """Runs cells as subprocesses, at most ``jobs`` at once, and harvests each when its process ends."""

    def __init__(self, study: Study, paths: Paths, *, jobs: int = 1, log: Callable[[str], None] = print,
                 env: dict[str, str] | None = None):
        self.study, self.paths, self.jobs, self.log = study, paths, max(1, jobs), log
        self.env = dict(os.environ if env is None else env)
        self.env.setdefault("MUJOCO_GL", "egl")
        root = str(Path(__file__).resolve().parents[1])  # experiments.run importable from any folder
        self.env["PYTHONPATH"] = os.pathsep.join(x for x in (root, self.env.get("PYTHONPATH")) if x)
        if self.jobs > 1:  # several JAX processes on one GPU: none may reserve 75% of its memory
            self.env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
        self.signals = 0
        self.running: list[CellJob] = []

    def _on_signal(self, signum: int, _frame: Any) -> None:
        self.signals += 1
        name = signal.Signals(signum).name
        what = "first: they checkpoint and stop" if self.signals == 1 else "again: they stop at once"
        self.log(f"study: {name}: forwarding it to {len(self.running)} running cell(s) ({what})")
        for j in self.running:
            if j.proc is not None and j.proc.poll() is None:
                try:
                    j.proc.send_signal(signal.SIGTERM)
                except ProcessLookupError:
                    pass

    def _start(self, job: CellJob) -> None:
        job.launch = job.todo.pop(0)
        job.t0 = time.time()
        job.log.parent.mkdir(parents=True, exist_ok=True)
        with job.log.open("a") as f:
            f.write(f"\n$ {shlex.join(job.launch.argv)}\n")
            f.flush()
            # a session of its own: a Ctrl-C in the terminal reaches only this runner, which forwards
            # one SIGTERM (a second signal would stop the run without a checkpoint)
            job.proc = subprocess.Popen(job.launch.argv, stdout=f, stderr=subprocess.STDOUT, env=self.env,
                                        start_new_session=True)
        how = f"resume from step {job.launch.step:,}" if job.launch.resume else "new"
        who = "+".join(c.name for c in job.launch.cells) if job.launch.cells else job.cell.name
        self.log(f"[start] {who}: seeds {','.join(map(str, job.launch.seeds))} ({how}); log {job.log}")

    def _finish(self, job: CellJob, rc: int) -> None:
        assert job.launch is not None
        prov = provenance(job.launch.argv, rc, job.t0)
        cells = job.launch.cells or (job.cell,)
        lines = [f"{c.name} " + line if len(cells) > 1 else line
                 for c in cells for line in harvest(self.paths, c, job.launch.seeds, prov)]
        el = time.time() - job.t0
        word = "done" if rc == 0 else "stopped" if rc == 130 else f"FAILED (exit {rc})"
        who = "+".join(c.name for c in cells)
        self.log(f"[{word}] {who}: seeds {','.join(map(str, job.launch.seeds))} in {el:.0f} s; "
                 + "; ".join(lines))
        if rc != 0:
            job.failed = rc
            if rc != 130:
                tail = job.log.read_text().splitlines()[-8:] if job.log.exists() else []
                for t in tail:
                    self.log(f"    | {t}")
        job.proc = None

    def run(self, jobs: Sequence[CellJob]) -> dict[str, int]:
        """Run ``jobs``; returns ``{cell: exit code}`` of the cells whose process did not succeed."""
        queue = list(jobs)
        failed: dict[str, int] = {}
        old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            while queue or self.running:
                while queue and len(self.running) < self.jobs and not self.signals:
                    job = queue.pop(0)
                    job.cell_t0 = time.time()
                    self._start(job)
                    self.running.append(job)
                if self.signals and queue:
                    queue.clear()
                time.sleep(0.2)
                for job in list(self.running):
                    assert job.proc is not None
                    rc = job.proc.poll()
                    if rc is None:
                        continue
                    self._finish(job, rc)
                    if rc == 0 and job.todo and not self.signals:
                        self._start(job)
                        continue
                    self.running.remove(job)
                    if job.failed is not None:
                        failed.update({c.name: job.failed for c in job.cells or (job.cell,)})
                    else:
                        self.log(f"[cell] {job.name} complete in {time.time() - job.cell_t0:.0f} s")
        finally:
            for s, h in old.items():
                signal.signal(s, h)
        return failed


def run_ray(study: Study, paths: Paths, plan: Sequence[tuple[Cell, list[SeedState]]], *, small: bool,
            address: str | None, log: Callable[[str], None] = print) -> dict[str, int]:
    """Dispatch every missing seed as one ``experiments.sweep`` trial (a Ray task running
    ``experiments.run.main``), then harvest. Returns ``{cell: 1}`` for cells with a failed seed."""
    from experiments import sweep

    trials = []
    for cell, states in plan:
        for st in states:
            if st.state not in ("new", "resume"):
                continue
            cfg = dataclasses.replace(cell_config(cell, seeds=[st.seed], out="", small=small), seeds=None,
                                      seed=st.seed, out=str(paths.run(cell.name, st.seed)),
                                      resume=st.state == "resume")
            trials.append(sweep.Trial(name=f"{cell.name}/s{st.seed}", task=cell.task,
                                      method=str(cell.fields["method"]), lam=float(cfg.lam or 0.0),
                                      seed=st.seed, cfg=cfg))
    r = study.ray
    spec = sweep.SweepSpec(name=study.name, tasks=tuple({c.task for c, _ in plan}),
                           methods=tuple({str(c.fields["method"]) for c, _ in plan}), seeds=study.seeds,
                           out=paths.runs, gpus_per_trial=float(r.get("gpus_per_trial", 0.0)),
                           cpus_per_trial=float(r.get("cpus_per_trial", 1.0)), env=dict(r.get("env", {})),
                           max_retries=int(r.get("max_retries", 0)))
    t0 = time.time()
    errors = sweep.run_trials(spec, trials, address=address, log=log) if trials else {}
    failed: dict[str, int] = {}
    for t in trials:
        cell = study.cell(t.name.split("/")[0])
        argv = [sys.executable, "-m", "experiments.run", *cli_args(t.cfg, cell.fields)]
        prov = provenance(argv, 1 if t.name in errors else 0, t0, via="ray")
        lines = harvest(paths, cell, [t.seed], prov)
        log(f"[{'FAILED' if t.name in errors else 'done'}] {t.name}: " + "; ".join(lines))
        if t.name in errors:
            failed[cell.name] = 1
    return failed


def plan_study(study: Study, paths: Paths, cells: Sequence[Cell], seeds: Sequence[int]
               ) -> list[tuple[Cell, list[SeedState]]]:
    return [(c, seed_states(paths, c, seeds)) for c in cells]


def run_study(study: Study, *, cells: Sequence[str] | None = None, seeds: str | None = None, jobs: int = 1,
              small: bool = False, dry_run: bool = False, ray: bool = False, address: str | None = None,
              results: str | Path = "results", runs: str | Path = "runs/study",
              log: Callable[[str], None] = print, groups: bool = True) -> int:
    """``study run``: train the missing cells and harvest them. Returns the exit code (0: every
    requested seed of every requested cell is complete; 130 after a signal; 1 otherwise).
    ``groups``: cells that differ only in ``lam`` and ``agent_term`` train in one process (a run
    group, :func:`group_cells`); ``False``: one process per cell."""
    groups_ = groups and not ray
    chosen = select_cells(study, cells)
    want = parse_seeds(seeds, study)
    validate_cells(study, chosen, small=small)
    paths = Paths(Path(results) / study.name, Path(runs) / study.name)
    plan = plan_study(study, paths, chosen, want)
    log(f"study {study.name}: {len(chosen)} cell(s) x seeds {','.join(map(str, want))}; results in "
        f"{paths.results}, runs in {paths.runs}")
    jobs_: list[CellJob] = []
    states = {c.name: sts for c, sts in plan}
    groups = group_cells(chosen) if groups_ else [[c] for c in chosen]
    for cells_ in groups:
        for cell in cells_:
            marks = ", ".join(f"s{st.seed} {st.state}" + (f"@{st.step}" if st.state == "resume" else "")
                              for st in states[cell.name])
            log(f"  {cell.name}: {marks}")
            harvestable = [st.seed for st in states[cell.name] if st.state == "harvest"]
            if harvestable and not dry_run:  # finished runs whose files never reached results/
                for line in harvest(paths, cell, harvestable, None):
                    log(f"    harvested {line}")
        ls = group_launches(paths, cells_, states, small=small)
        if dry_run:
            if len(cells_) > 1:
                names = ", ".join(c.name for c in cells_)
                log(f"    run group of {len(cells_)} cells: {names} (one process)")
            for la in ls:
                log("    " + shlex.join(la.argv))
        if ls:
            jobs_.append(CellJob(cells_[0], tuple(want), ls, paths.cell_run(cells_[0].name) / "study.log",
                                 cells=tuple(cells_)))
    if dry_run:
        if groups_:
            for line in why_apart(groups):
                log(f"  apart: {line}")
        return 0
    if not jobs_:
        log(f"study {study.name}: every requested cell is complete; nothing to run")
        return 0
    t0 = time.time()
    if ray:
        failed = run_ray(study, paths, [(c, s) for c, s in plan if any(j.cell is c for j in jobs_)],
                         small=small, address=address, log=log)
        signalled = False
    else:
        runner = Runner(study, paths, jobs=jobs, log=log)
        failed = runner.run(jobs_)
        signalled = runner.signals > 0
    left = [c.name for c, _ in plan if any(st.state != "done" for st in seed_states(paths, c, want))]
    log(f"study {study.name}: {len(jobs_)} cell(s) run in {time.time() - t0:.0f} s; "
        + (f"incomplete: {', '.join(left)} (run the same command again to continue)" if left else
           "every requested cell is complete"))
    if signalled:
        return 130
    return 1 if failed or left else 0


# ---------------------------------------------------------------------------------- CLI


@dataclass(frozen=True)
class RunArgs:
    """Train the cells of a study that are not complete yet and copy their small files to results/."""

    study: Annotated[str, tyro.conf.Positional]
    """Study file, e.g. studies/ci_small.toml."""
    cells: tuple[str, ...] = ()
    """Only these cells (default: all)."""
    seeds: str | None = None
    """Comma-separated seeds, e.g. 0,1 (default: the study's)."""
    jobs: int = 1
    """Cells run at once (several processes may share one GPU)."""
    small: bool = False
    """Tiny networks and schedule in every cell (experiments.run --small; for CI)."""
    dry_run: bool = False
    """Print the plan and the commands, run nothing."""
    ray: bool = False
    """Dispatch the seeds through Ray with experiments.sweep's runner (the [ray] table sizes them)."""
    address: str | None = None
    """Ray cluster address (with --ray; default RAY_ADDRESS, else a local Ray)."""
    results: str = "results"
    """Folder of the harvested results (results/<study>/<cell>/seed<k>)."""
    runs: str = "runs/study"
    """Folder of the run directories (runs/study/<study>/<cell>/s<k>; git-ignored)."""
    groups: bool = True
    """Train the cells that differ only in lam and agent_term in one process (a run group: one
    environment pool, their SAC updates vmapped); --no-groups: one process per cell."""


@dataclass(frozen=True)
class ReportArgs:
    """Build report.md and its PNGs from results/<study> alone."""

    results: Annotated[str, tyro.conf.Positional]
    """The study's results folder, e.g. results/ci_small."""
    out: str | None = None
    """Output folder (default docs/results/<study>)."""
    study: str | None = None
    """Study file (default studies/<name of the results folder>.toml)."""


Command = (Annotated[RunArgs, tyro.conf.subcommand("run")]
           | Annotated[ReportArgs, tyro.conf.subcommand("report")])


def main(args: RunArgs | ReportArgs) -> int:
    if isinstance(args, RunArgs):
        if args.jobs < 1:
            raise StudyError(f"--jobs must be >= 1, got {args.jobs}")
        if args.address and not args.ray:
            raise StudyError("--address is for --ray")
        return run_study(load_study(args.study), cells=args.cells, seeds=args.seeds, jobs=args.jobs,
                         small=args.small, dry_run=args.dry_run, ray=args.ray, address=args.address,
                         results=args.results, runs=args.runs, groups=args.groups)
    from experiments.study_report import write_report

    res = Path(args.results)
    study_file = Path(args.study) if args.study else Path("studies") / f"{res.name}.toml"
    out = Path(args.out) if args.out else Path("docs/results") / res.name
    path = write_report(load_study(study_file), res, out)
    print(f"report: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Command, description=__doc__)))
