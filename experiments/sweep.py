"""Sweeps: ``python -m experiments.sweep CONFIG [--dry-run] [--resume] [--max-concurrent N] [--address A]``.

``CONFIG`` is a JSON or TOML file naming the grid (tasks x methods x lams x seeds) and the
:class:`~varp_jax.config.RunConfig` fields every trial shares (``docs/seeds.md`` has the
format). Every trial is one run of ``experiments.run.main`` in a Ray task (Ray core; no Tune),
written to ``<out>/<task>-<method>-lam<lam>-s<seed>``. Without a cluster address (``--address``
or ``RAY_ADDRESS``) a local Ray is started on this machine; with one, the same command runs the
trials on the cluster. Every trial is validated before Ray starts, so a typo fails at once.

When the trials have finished, ``<out>/results.csv``, ``<out>/summary.csv`` (mean and std over
seeds) and ``<out>/results.md`` (both tables) are written and the runs are plotted into
``<out>/plots`` with ``experiments.plot``. Exit code 0 if every trial completed, 1 otherwise (the
tables still list what finished).

Ray is an optional dependency: ``pip install -e '.[sweep]'``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import socket
import sys
import time
import tomllib
import types
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import tyro

from varp_jax.config import RunConfig

RAY_MISSING = ("error: the sweep runner needs Ray, which is not installed; install it with "
               "pip install -e '.[sweep]'  (or: pip install 'ray==2.61.0')")

#: Config keys of a sweep file (anything else is refused, so a typo is not silently ignored).
SWEEP_KEYS = {"name", "tasks", "methods", "seeds", "lams", "lam_methods", "base", "gpus_per_trial",
              "cpus_per_trial", "out", "env", "runtime_env", "max_retries", "imports"}
#: RunConfig fields the sweep sets itself (one value per trial), so ``base`` may not.
TRIAL_FIELDS = {"task", "method", "seed", "seeds", "out", "resume"}
#: Files of a run directory returned by the worker (written by the driver when it does not see
#: them, i.e. when the cluster's nodes do not share the sweep's ``out`` folder).
RUN_FILES = ("config.json", "metrics.jsonl", "eval.jsonl", "summary.json", "pref_accuracy.json")
#: Columns of ``results.csv``.
COLUMNS = ("task", "method", "lam", "seed", "status", "steps", "wall_s", "eval_step", "eval_success",
           "eval_return", "episode_return", "labels_used", "misalignment", "run_dir")
#: Columns averaged over seeds in ``summary.csv``.
METRICS = ("eval_success", "eval_return", "episode_return", "labels_used", "misalignment", "wall_s")


class SweepError(SystemExit):
    """Bad sweep config or grid; the message starts with ``error:`` (exit code 1 from the CLI)."""

    def __init__(self, msg: str):
        super().__init__(msg if msg.startswith("error:") else f"error: {msg}")


# ---------------------------------------------------------------------------------- config


@dataclass(frozen=True)
class SweepSpec:
    """A parsed sweep config (see ``docs/seeds.md``)."""

    name: str
    tasks: tuple[str, ...]
    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    out: Path
    lams: tuple[float, ...] | None = None
    """Values of ``lam`` swept for the methods in ``lam_methods``; the others keep their preset."""
    lam_methods: tuple[str, ...] = ("varp",)
    base: dict[str, Any] = field(default_factory=dict)
    gpus_per_trial: float = 0.0
    cpus_per_trial: float = 1.0
    env: dict[str, str] = field(default_factory=dict)
    """Extra environment variables of every trial (override the defaults of :func:`trial_env`)."""
    runtime_env: dict[str, Any] | None = None
    """Job-level Ray runtime_env (e.g. ``{"working_dir": "."}`` for a cluster without the package)."""
    max_retries: int = 0
    imports: tuple[str, ...] = ()
    """Modules imported (in the driver and in every worker) before the trials are built, e.g. one
    that registers custom tasks with ``varp_jax.register``."""


@dataclass(frozen=True)
class Trial:
    """One cell of the grid: a run directory and the config that trains it."""

    name: str
    task: str
    method: str
    lam: float
    seed: int
    cfg: RunConfig

    @property
    def out(self) -> Path:
        return Path(str(self.cfg.out))

    @property
    def status(self) -> str:
        """``done`` (summary.json), ``partial`` (config.json only: started, not finished) or ``new``."""
        if (self.out / "summary.json").exists():
            return "done"
        return "partial" if (self.out / "config.json").exists() else "new"


def read_config(path: str | Path) -> dict[str, Any]:
    """The raw dict of a ``.json`` or ``.toml`` sweep file."""
    p = Path(path)
    if not p.is_file():
        raise SweepError(f"no sweep config at {p}")
    try:
        if p.suffix.lower() == ".toml":
            return tomllib.loads(p.read_text())
        if p.suffix.lower() == ".json":
            data = json.loads(p.read_text())
        else:
            raise SweepError(f"{p}: a sweep config is a .json or .toml file")
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise SweepError(f"{p} does not parse: {e}") from None
    if not isinstance(data, dict):
        raise SweepError(f"{p}: the top level must be an object/table")
    return data


def _type_ok(value: Any, tp: Any) -> bool:
    """Whether ``value`` (from JSON/TOML) fits the annotation ``tp`` of a RunConfig field."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return any(_type_ok(value, t) for t in typing.get_args(tp))
    if origin is typing.Literal:
        return value in typing.get_args(tp)
    if origin is tuple:
        return isinstance(value, list | tuple) and all(
            _type_ok(v, typing.get_args(tp)[0]) for v in value)
    if tp is type(None):
        return value is None
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if isinstance(tp, type):
        return isinstance(value, tp)
    return True


def _check_base(base: Any) -> dict[str, Any]:
    if not isinstance(base, dict):
        raise SweepError("'base' must be an object/table of RunConfig fields")
    hints = typing.get_type_hints(RunConfig)
    for k, v in base.items():
        if k in TRIAL_FIELDS:
            raise SweepError(f"base.{k} is set by the sweep for each trial; use the sweep's "
                             f"'tasks'/'methods'/'seeds'/'out' instead")
        if k not in hints:
            raise SweepError(f"base.{k}: RunConfig has no field {k!r} (python -m experiments.run --help "
                             f"lists them)")
        if not _type_ok(v, hints[k]):
            raise SweepError(f"base.{k} = {v!r} does not fit the field's type {hints[k]}")
    return {k: (tuple(v) if isinstance(v, list) else v) for k, v in base.items()}


def _str_list(raw: dict[str, Any], key: str) -> tuple[str, ...]:
    v = raw.get(key)
    if isinstance(v, str):
        v = [v]
    if not isinstance(v, list) or not v or not all(isinstance(x, str) and x for x in v):
        raise SweepError(f"'{key}' must be a non-empty list of names, got {v!r}")
    if len(set(v)) != len(v):
        raise SweepError(f"'{key}' lists a name twice: {v!r}")
    return tuple(v)


def _num(raw: dict[str, Any], key: str, default: float) -> float:
    v = raw.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
        raise SweepError(f"'{key}' must be a number >= 0, got {v!r}")
    return float(v)


def parse_spec(raw: dict[str, Any], *, out: str | Path | None = None) -> SweepSpec:
    """Check a raw sweep dict and turn it into a :class:`SweepSpec` (``out`` overrides the file's)."""
    unknown = sorted(set(raw) - SWEEP_KEYS)
    if unknown:
        raise SweepError(f"unknown sweep key(s) {', '.join(unknown)}; known: {', '.join(sorted(SWEEP_KEYS))}")
    name = raw.get("name")
    if not isinstance(name, str) or not name or "/" in name:
        raise SweepError(f"'name' must be a non-empty string without '/', got {name!r}")
    seeds = raw.get("seeds", [0])
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        seeds = [seeds]
    if (not isinstance(seeds, list) or not seeds
            or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds)):
        raise SweepError(f"'seeds' must be a non-empty list of integers, got {seeds!r}")
    if len(set(seeds)) != len(seeds):
        raise SweepError(f"'seeds' lists a seed twice: {seeds!r}")
    lams = raw.get("lams")
    if lams is not None:
        if (not isinstance(lams, list) or not lams or not all(
                isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in lams)):
            raise SweepError(f"'lams' must be a non-empty list of numbers, got {lams!r}")
        if len(set(lams)) != len(lams):
            raise SweepError(f"'lams' lists a value twice: {lams!r}")
        lams = tuple(float(x) for x in lams)
    base = _check_base(raw.get("base", {}))
    if lams is not None and "lam" in base:
        raise SweepError("give either 'lams' (swept) or base.lam (one value for every method), not both")
    methods = _str_list(raw, "methods")
    known = typing.get_args(typing.get_type_hints(RunConfig)["method"])
    for m in methods:
        if m not in known:
            raise SweepError(f"unknown method {m!r} in 'methods'; known: {', '.join(known)}")
    lam_methods = _str_list(raw, "lam_methods") if "lam_methods" in raw else ("varp",)
    env = raw.get("env", {})
    if not isinstance(env, dict) or not all(isinstance(v, str) for v in env.values()):
        raise SweepError(f"'env' must map variable names to strings, got {env!r}")
    rt = raw.get("runtime_env")
    if rt is not None and not isinstance(rt, dict):
        raise SweepError(f"'runtime_env' must be an object/table (Ray's runtime_env), got {rt!r}")
    retries = raw.get("max_retries", 0)
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise SweepError(f"'max_retries' must be an integer >= 0, got {retries!r}")
    imports = raw.get("imports", [])
    if not isinstance(imports, list) or not all(isinstance(m, str) and m for m in imports):
        raise SweepError(f"'imports' must be a list of module names, got {imports!r}")
    out_dir = out if out is not None else raw.get("out", f"runs/sweeps/{name}")
    if not isinstance(out_dir, str | Path) or not str(out_dir):
        raise SweepError(f"'out' must be a path, got {out_dir!r}")
    cpus = _num(raw, "cpus_per_trial", 1.0)
    if cpus == 0:
        raise SweepError("'cpus_per_trial' must be > 0 (each trial runs its own environment processes)")
    return SweepSpec(name=name, tasks=_str_list(raw, "tasks"), methods=methods, seeds=tuple(seeds),
                     out=Path(out_dir).expanduser().resolve(), lams=lams, lam_methods=lam_methods,
                     base=base, gpus_per_trial=_num(raw, "gpus_per_trial", 0.0), cpus_per_trial=cpus,
                     env=dict(env), runtime_env=rt, max_retries=retries, imports=tuple(imports))


def load_spec(path: str | Path, *, out: str | Path | None = None) -> SweepSpec:
    """Read and check a sweep file."""
    return parse_spec(read_config(path), out=out)


def trial_name(task: str, method: str, lam: float, seed: int) -> str:
    return f"{task}-{method}-lam{lam:g}-s{seed}"


def expand(spec: SweepSpec) -> list[Trial]:
    """The grid, in order task, method, lam, seed (seeds of one configuration are adjacent).

    ``lams`` applies to the methods in ``lam_methods`` (default: varp); the other methods run once
    per seed with their preset lam (or ``base.lam``). Task and method names are checked with
    :func:`varp_jax.train.resolve` (a typo raises :class:`SweepError`); the run directories are
    ``<out>/<task>-<method>-lam<lam>-s<seed>`` (the task as the config spells it; the ``task`` of
    the trial and of the tables is the canonical name, e.g. ``soccer-v3``).
    """
    from varp_jax.envs import UnknownTaskError
    from varp_jax.train import resolve

    _import_modules(spec.imports)
    base = {"progress": False, **spec.base}
    trials: list[Trial] = []
    for task in spec.tasks:
        for method in spec.methods:
            lams: Sequence[float | None] = spec.lams if (spec.lams and method in spec.lam_methods) else [None]
            for lam in lams:
                for seed in spec.seeds:
                    kw = dict(base, task=task, method=method, seed=seed)
                    if lam is not None:
                        kw["lam"] = lam
                    try:
                        r = resolve(RunConfig(**kw))
                    except (UnknownTaskError, ValueError, TypeError) as e:
                        raise SweepError(f"trial {task}/{method} (seed {seed}): {e}") from None
                    name = trial_name(task, method, r.lam, seed)
                    cfg = RunConfig(**dict(kw, out=str(spec.out / name)))
                    trials.append(Trial(name=name, task=r.task, method=method, lam=float(r.lam), seed=seed,
                                        cfg=cfg))
    keys = [(t.task, t.method, t.lam, t.seed) for t in trials]
    dups = sorted({t.name for t, k in zip(trials, keys, strict=True) if keys.count(k) > 1})
    if dups:
        raise SweepError(f"several trials share a run directory: {', '.join(dups)} (two task names for "
                         f"the same task?)")
    return trials


def plan(trials: Sequence[Trial], *, resume: bool) -> list[Trial]:
    """The trials to run, each checked with ``experiments.run.check``; raises :class:`SweepError`
    listing every problem. With ``resume``: trials with ``summary.json`` are skipped and started
    ones continue (``resume=True``); without it, a trial whose run directory already holds a run
    is an error."""
    from experiments.run import check

    todo: list[Trial] = []
    problems: list[str] = []
    for t in trials:
        st = t.status
        if st == "done" and resume:
            continue
        if st != "new" and not resume:
            problems.append(f"{t.out} already holds a run ({st})")
            continue
        if st == "partial":
            t = dataclasses.replace(t, cfg=dataclasses.replace(t.cfg, resume=True))
        try:
            check(t.cfg)
        except SystemExit as e:
            problems.append(f"{t.name}: {str(e.code).removeprefix('error: ')}")
            continue
        todo.append(t)
    if problems:
        hint = "\n(pass --resume to skip finished trials and continue started ones)" if not resume and any(
            "already holds" in p for p in problems) else ""
        raise SweepError("the sweep cannot start:\n  " + "\n  ".join(problems) + hint)
    return todo


def trial_env(spec: SweepSpec) -> dict[str, str]:
    """Environment variables of every trial's Ray worker (set before JAX is imported there).

    * ``XLA_PYTHON_CLIENT_PREALLOCATE=false`` when a trial gets a fraction of a GPU: JAX would
      otherwise reserve 75% of the GPU in the first process and the next one would run out of memory.
      (Set ``XLA_PYTHON_CLIENT_MEM_FRACTION`` in ``env`` instead if you prefer a fixed share.)
    * ``JAX_PLATFORMS=cpu`` when trials ask for no GPU: Ray does not hide the GPUs from such tasks.
    * ``MUJOCO_GL=egl`` (headless rendering) unless set.
    * everything in the sweep's ``env`` (wins over the above).
    """
    env: dict[str, str] = {}
    if spec.gpus_per_trial == 0:
        env["JAX_PLATFORMS"] = "cpu"
    elif spec.gpus_per_trial < 1 and "XLA_PYTHON_CLIENT_MEM_FRACTION" not in spec.env:
        env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
    if "MUJOCO_GL" in os.environ:
        env["MUJOCO_GL"] = os.environ["MUJOCO_GL"]
    env.update(spec.env)
    return env


# ---------------------------------------------------------------------------------- worker


def _import_modules(names: Sequence[str]) -> None:
    import importlib

    for m in names:
        try:
            importlib.import_module(m)
        except ImportError as e:
            raise SweepError(f"'imports': cannot import {m!r}: {e}") from None


def train_trial(cfg: dict[str, Any], env: dict[str, str], imports: Sequence[str] = ()) -> dict[str, Any]:
    """Body of the Ray task: train one trial with ``experiments.run.main`` and return its summary
    and the small files of its run directory (so a driver on another machine can write them)."""
    os.environ.update(env)  # runtime_env already did this; kept for workers started without it
    from experiments.run import main

    _import_modules(imports)
    t0 = time.time()
    try:
        summary = main(RunConfig(**cfg))
    except SystemExit as e:  # a SystemExit would take the Ray worker down with it
        raise RuntimeError(str(e.code)) from None
    out = Path(cfg["out"])
    files = {n: (out / n).read_text() for n in RUN_FILES if (out / n).exists()}
    return {"summary": summary, "files": files, "host": socket.gethostname(), "trial_s": time.time() - t0}


def _import_ray():
    try:
        import ray
    except ImportError:
        raise SystemExit(RAY_MISSING) from None
    return ray


def _write_back(t: Trial, result: dict[str, Any]) -> None:
    """Write the run files the worker returned when this machine does not see them."""
    if (t.out / "summary.json").exists():
        return
    t.out.mkdir(parents=True, exist_ok=True)
    for n, text in result.get("files", {}).items():
        (t.out / n).write_text(text)
    if not (t.out / "summary.json").exists():
        (t.out / "summary.json").write_text(json.dumps(result["summary"], indent=2, default=str))


def run_trials(spec: SweepSpec, todo: Sequence[Trial], *, address: str | None = None,
               num_cpus: int | None = None, num_gpus: float | None = None, max_concurrent: int | None = None,
               init_kwargs: dict[str, Any] | None = None, log: Callable[[str], None] = print
               ) -> dict[str, str]:
    """Run ``todo`` as Ray tasks; returns ``{trial name: error}`` of the failed ones.

    Connects to ``address`` (or ``RAY_ADDRESS``) when given, else starts a local Ray with
    ``num_cpus``/``num_gpus``; a Ray that is already initialised is used as it is (and not shut
    down). At most ``max_concurrent`` trials are in flight (default: as many as the resources
    allow). Every task runs in a fresh worker process (``max_calls=1``), so each trial's JAX sees
    only the GPU share Ray gave it and its memory is released when it ends.
    """
    ray = _import_ray()
    started = False
    if not ray.is_initialized():
        addr = address or os.environ.get("RAY_ADDRESS") or None
        kw: dict[str, Any] = dict(init_kwargs or {})
        if spec.runtime_env:
            kw["runtime_env"] = spec.runtime_env
        if addr:
            if num_cpus is not None or num_gpus is not None:
                raise SweepError("--num-cpus/--num-gpus size a local Ray; a cluster has its own resources")
            log(f"ray: connecting to the cluster at {addr}")
            ray.init(address=addr, **kw)
        else:
            log("ray: starting a local Ray instance")
            ray.init(num_cpus=num_cpus, num_gpus=num_gpus, **kw)
        started = True
    try:
        res = ray.cluster_resources()
        if spec.gpus_per_trial > 0 and res.get("GPU", 0) < spec.gpus_per_trial:
            msg = (f"trials ask for {spec.gpus_per_trial:g} GPU each but the Ray cluster has "
                   f"{res.get('GPU', 0):g}")
            if not addr_given(address):
                raise SweepError(msg + "; set gpus_per_trial = 0 to train on the CPU")
            log(f"warning: {msg}; the trials wait until GPU nodes join")
        if res.get("CPU", 0) < spec.cpus_per_trial and not addr_given(address):
            raise SweepError(f"trials ask for {spec.cpus_per_trial:g} CPUs each but this Ray has "
                             f"{res.get('CPU', 0):g}; lower cpus_per_trial or raise --num-cpus")
        env = trial_env(spec)
        remote = ray.remote(max_calls=1)(train_trial).options(
            num_cpus=spec.cpus_per_trial, num_gpus=spec.gpus_per_trial, max_retries=spec.max_retries,
            runtime_env={"env_vars": env} if env else None)
        log(f"ray: {len(todo)} trial(s), {spec.cpus_per_trial:g} CPU / {spec.gpus_per_trial:g} GPU each; "
            f"cluster {res.get('CPU', 0):g} CPU / {res.get('GPU', 0):g} GPU")
        queue = list(todo)
        flying: dict[Any, tuple[Trial, float]] = {}
        errors: dict[str, str] = {}
        done = 0
        limit = max_concurrent if max_concurrent and max_concurrent > 0 else len(queue)
        try:
            while queue or flying:
                while queue and len(flying) < limit:
                    t = queue.pop(0)
                    flying[remote.remote(dataclasses.asdict(t.cfg), env, spec.imports)] = (t, time.time())
                ready, _ = ray.wait(list(flying), num_returns=1)
                for ref in ready:
                    t, t0 = flying.pop(ref)
                    done += 1
                    try:
                        result = ray.get(ref)
                    except Exception as e:  # a failed trial does not stop the others
                        errors[t.name] = f"{type(e).__name__}: {e}".strip()
                        log(f"[{done}/{len(todo)}] FAILED {t.name}: {errors[t.name].splitlines()[-1]}")
                        continue
                    _write_back(t, result)
                    s = result["summary"]
                    log(f"[{done}/{len(todo)}] done {t.name} on {result['host']} in {time.time() - t0:.0f} s "
                        f"({s.get('steps')} steps)")
        except KeyboardInterrupt:
            log("interrupted: cancelling the running trials (continue later with --resume)")
            for ref in flying:
                ray.cancel(ref, force=True)
            raise
        return errors
    finally:
        if started:
            ray.shutdown()


def addr_given(address: str | None) -> bool:
    return bool(address or os.environ.get("RAY_ADDRESS"))


# ---------------------------------------------------------------------------------- results


def _last_eval(path: Path) -> dict[str, Any]:
    from varp_jax.run_io import read_jsonl

    rows = [r for r in read_jsonl(path) if "eval_return" in r]
    return rows[-1] if rows else {}


def result_rows(trials: Sequence[Trial], errors: dict[str, str] | None = None) -> list[dict[str, Any]]:
    """One row per trial (``COLUMNS``): the final numbers of ``summary.json`` and the last
    evaluation in ``eval.jsonl``. ``status``: done, failed, partial or missing."""
    rows = []
    for t in trials:
        row: dict[str, Any] = dict(task=t.task, method=t.method, lam=t.lam, seed=t.seed, run_dir=str(t.out))
        st = t.status
        row["status"] = "done" if st == "done" else "failed" if t.name in (errors or {}) else (
            "partial" if st == "partial" else "missing")
        if st == "done":
            s = json.loads((t.out / "summary.json").read_text())
            for k in ("steps", "wall_s", "episode_return", "labels_used", "misalignment"):
                row[k] = s.get(k)
            ev = _last_eval(t.out / "eval.jsonl")
            row.update(eval_step=ev.get("step"), eval_success=ev.get("eval_success"),
                       eval_return=ev.get("eval_return"))
        rows.append({c: row.get(c) for c in COLUMNS})
    return rows


def _finite(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def grouped(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Mean and sample standard deviation (ddof=1; 0 for one seed) over the finished seeds of each
    (task, method, lam)."""
    groups: dict[tuple[str, str, float], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["task"], r["method"], r["lam"]), []).append(r)
    out = []
    for (task, method, lam), rs in groups.items():
        ok = [r for r in rs if r["status"] == "done"]
        g: dict[str, Any] = dict(task=task, method=method, lam=lam, seeds=len(ok), of=len(rs))
        for m in METRICS:
            vals = [float(r[m]) for r in ok if _finite(r[m])]
            n = len(vals)
            mean = sum(vals) / n if n else None
            std = math.sqrt(sum((v - mean) ** 2 for v in vals) / (n - 1)) if n > 1 else (0.0 if n else None)
            g[f"{m}_mean"], g[f"{m}_std"] = mean, std
        out.append(g)
    return out


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _md_table(header: Sequence[str], body: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cells) + " |" for cells in body]
    return "\n".join(lines)


def write_results(spec: SweepSpec, rows: Sequence[dict[str, Any]], groups: Sequence[dict[str, Any]],
                  errors: dict[str, str] | None = None) -> dict[str, Path]:
    """``results.csv`` (one row per trial), ``summary.csv`` (per configuration) and ``results.md``."""
    spec.out.mkdir(parents=True, exist_ok=True)
    paths = {"csv": spec.out / "results.csv", "summary": spec.out / "summary.csv",
             "md": spec.out / "results.md"}
    with paths["csv"].open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(COLUMNS))
        w.writeheader()
        w.writerows([{k: ("" if v is None else v) for k, v in r.items()} for r in rows])
    if groups:
        with paths["summary"].open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(groups[0]))
            w.writeheader()
            w.writerows([{k: ("" if v is None else v) for k, v in g.items()} for g in groups])
    pm = lambda g, m: ("" if g[f"{m}_mean"] is None else f"{g[f'{m}_mean']:.4g} ± {g[f'{m}_std']:.2g}")
    md = [f"# Sweep {spec.name}", "", f"{len(rows)} trials, "
          f"{sum(r['status'] == 'done' for r in rows)} done. Run directories under `{spec.out}`.", "",
          "## Mean ± std over seeds", "",
          _md_table(["task", "method", "lam", "seeds", *METRICS],
                    [[g["task"], g["method"], f"{g['lam']:g}", f"{g['seeds']}/{g['of']}",
                      *(pm(g, m) for m in METRICS)] for g in groups]),
          "", "## Trials", "",
          _md_table([c for c in COLUMNS if c != "run_dir"],
                    [[_fmt(r[c]) for c in COLUMNS if c != "run_dir"] for r in rows])]
    if errors:
        md += ["", "## Failed trials", ""] + [f"* `{n}`: {e.splitlines()[-1] if e else ''}"
                                               for n, e in errors.items()]
    paths["md"].write_text("\n".join(md) + "\n")
    return paths


def plot_trials(spec: SweepSpec, trials: Sequence[Trial], log: Callable[[str], None] = print) -> list[Path]:
    """``experiments.plot`` over every trial with a run directory, into ``<out>/plots``."""
    from experiments.plot import make_plots

    dirs = [t.out for t in trials if (t.out / "config.json").exists()]
    if not dirs:
        return []
    try:
        return make_plots(dirs, spec.out / "plots", band="std")
    except Exception as e:  # the tables are written already; a plotting problem should not hide them
        log(f"warning: plotting failed: {type(e).__name__}: {e}")
        return []


# ---------------------------------------------------------------------------------- entry points


def run_sweep(spec: SweepSpec, *, resume: bool = False, dry_run: bool = False, address: str | None = None,
              num_cpus: int | None = None, num_gpus: float | None = None, max_concurrent: int | None = None,
              init_kwargs: dict[str, Any] | None = None, log: Callable[[str], None] = print
              ) -> dict[str, Any]:
    """Expand, validate, run (unless ``dry_run``), then tabulate and plot. Returns a dict with
    ``trials``, ``todo``, ``errors``, ``rows``, ``groups``, ``files`` and ``plots``."""
    trials = expand(spec)
    todo = plan(trials, resume=resume)
    skipped = len(trials) - len(todo)
    log(f"sweep {spec.name}: {len(trials)} trials ({len(spec.tasks)} tasks x {len(spec.methods)} methods"
        f"{f' x lams {list(spec.lams)} for {list(spec.lam_methods)}' if spec.lams else ''} x "
        f"{len(spec.seeds)} seeds) in {spec.out}" + (f"; {skipped} finished already" if skipped else ""))
    todo_by_name = {t.name: t for t in todo}
    for t in trials:
        q = todo_by_name.get(t.name)
        mark = "done" if q is None else "resume" if q.cfg.resume else "run"
        log(f"  [{mark:>6}] {t.name}  (task={t.task} method={t.method} lam={t.lam:g} seed={t.seed})")
    result: dict[str, Any] = dict(trials=trials, todo=todo, errors={}, rows=[], groups=[], files={}, plots=[])
    if dry_run:
        return result
    errors = run_trials(spec, todo, address=address, num_cpus=num_cpus, num_gpus=num_gpus,
                        max_concurrent=max_concurrent, init_kwargs=init_kwargs, log=log) if todo else {}
    rows = result_rows(trials, errors)
    groups = grouped(rows)
    files = write_results(spec, rows, groups, errors)
    plots = plot_trials(spec, trials, log)
    log(f"results: {files['csv']}, {files['md']}; plots: {spec.out / 'plots'} ({len(plots)} files)")
    if errors:
        log(f"{len(errors)} trial(s) failed: {', '.join(errors)} (rerun with --resume to retry them)")
    result.update(errors=errors, rows=rows, groups=groups, files=files, plots=plots)
    return result


@dataclass(frozen=True)
class SweepArgs:
    """Run a sweep of experiments.run trials on Ray (local or a cluster)."""

    config: Annotated[str, tyro.conf.Positional]
    """Sweep config, a .json or .toml file (docs/seeds.md)."""
    dry_run: bool = False
    """Print the grid (and validate it) without running anything."""
    resume: bool = False
    """Skip trials that have summary.json and continue started ones from their checkpoints."""
    max_concurrent: int | None = None
    """At most this many trials at once (default: as many as the Ray resources allow)."""
    address: str | None = None
    """Ray cluster address (e.g. auto or HOST:6379); default: RAY_ADDRESS, else a local Ray."""
    num_cpus: int | None = None
    """CPUs of the local Ray (default: all of this machine's)."""
    num_gpus: float | None = None
    """GPUs of the local Ray (default: those Ray detects)."""
    out: str | None = None
    """Sweep folder, overriding the config's out (default there: runs/sweeps/<name>)."""


def main(args: SweepArgs) -> int:
    spec = load_spec(args.config, out=args.out)
    if not args.dry_run and not (args.resume and all(t.status == "done" for t in expand(spec))):
        _import_ray()  # refuse early, before any validation output, when Ray is missing
    res = run_sweep(spec, resume=args.resume, dry_run=args.dry_run, address=args.address,
                    num_cpus=args.num_cpus, num_gpus=args.num_gpus, max_concurrent=args.max_concurrent)
    if not args.dry_run and res["files"]:
        print(res["files"]["md"].read_text())
    return 1 if res["errors"] else 0


if __name__ == "__main__":
    sys.exit(main(tyro.cli(SweepArgs, description=__doc__)))
