"""The study file: its types (:class:`Study`, :class:`Cell`, :class:`Claim`, :data:`METRICS`) and its
parser. The runner (``experiments/study.py``), its Ray dispatch (``experiments/study_ray.py``) and the
report (``experiments/study_report.py``) import them from here; this module imports none of them.

A study names its cells explicitly (``[[cells]]``, one table per cell) or as grids (``[[grids]]``: the
product of the list-valued fields, e.g. task x method x lam x agent_term), or both; ``docs/studies.md``
has the format. A grid cell's name is made from its values (:func:`grid_name`), so the folders
``results/<study>/<cell>/seed<k>`` stay the same when the grid grows.
"""

from __future__ import annotations

import itertools
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from varp_jax.config import RunConfig

#: Top-level keys of a study file (anything else is refused, so a typo is not silently ignored).
STUDY_KEYS = {"name", "description", "seeds", "min_seeds", "final_evals", "defaults", "cells", "grids",
              "claims", "ray"}
#: Keys of a cell besides RunConfig fields.
CELL_KEYS = {"name", "label"}
#: Keys of a grid besides RunConfig fields (``label``: a prefix of its cells' labels).
GRID_KEYS = {"label"}
#: RunConfig fields the runner sets itself.
RUNNER_FIELDS = {"seed", "seeds", "out", "resume", "lams", "agent_terms", "run_names"}
#: Keys of the ``[ray]`` table (``experiments/study_ray.py``).
RAY_KEYS = {"gpus_per_trial", "cpus_per_trial", "env", "max_retries", "runtime_env"}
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
#: The axes of a grid that lead its cells' names and order, in this order; other list-valued fields
#: follow in the order the grid gives them.
GRID_ORDER = ("task", "method", "lam", "agent_term")


class StudyError(SystemExit):
    """Bad study file or request; the message starts with ``error:`` (exit code 1 from the CLI)."""

    def __init__(self, msg: str):
        super().__init__(msg if msg.startswith("error:") else f"error: {msg}")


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


# ---------------------------------------------------------------------------------- field checks


def type_ok(value: Any, tp: Any) -> bool:
    """Whether ``value`` (from TOML) fits the annotation ``tp`` of a RunConfig field."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return any(type_ok(value, t) for t in typing.get_args(tp))
    if origin is typing.Literal:
        return value in typing.get_args(tp)
    if origin is tuple:
        return isinstance(value, list | tuple) and all(
            type_ok(v, typing.get_args(tp)[0]) for v in value)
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


def _check_field(where: str, k: str, v: Any, hints: dict[str, Any]) -> Any:
    if k in RUNNER_FIELDS:
        raise StudyError(f"{where}.{k} is set by the study runner (seeds come from 'seeds', run "
                         f"directories from the cell name)")
    if k not in hints:
        raise StudyError(f"{where}.{k}: RunConfig has no field {k!r} (python -m experiments.run --help "
                         f"lists them)")
    if not type_ok(v, hints[k]):
        raise StudyError(f"{where}.{k} = {v!r} does not fit the field's type {hints[k]}")
    return tuple(v) if isinstance(v, list) else v


def check_fields(where: str, d: dict[str, Any], *, extra: set[str] = frozenset()) -> dict[str, Any]:
    """``d`` without the keys in ``extra``, each a RunConfig field with a value of its type (lists as
    tuples); raises :class:`StudyError` naming ``where``."""
    hints = typing.get_type_hints(RunConfig)
    return {k: _check_field(where, k, v, hints) for k, v in d.items() if k not in extra}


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


# ---------------------------------------------------------------------------------- grids


def _name_part(key: str, v: Any) -> str:
    """A grid value as a piece of a cell name: ``lam0.01``, a form or task as it is, ``utd0.5``."""
    if key == "lam":
        text = f"lam{float(v):g}"
    elif isinstance(v, str) and key in GRID_ORDER:
        text = v
    elif isinstance(v, bool):
        text = key if v else f"no_{key}"
    elif isinstance(v, float):
        text = f"{key}{v:g}"
    else:
        text = f"{key}{v}"
    return re.sub(r"[^A-Za-z0-9._+-]", "_", text)


def grid_name(values: dict[str, Any], named: typing.Sequence[str]) -> str:
    """A grid cell's name: its task and method, then the values of the fields ``named`` (``lam`` as
    ``lam<lam>``, ``agent_term`` as the form, any other field as ``<field><value>``), joined by ``-``:
    e.g. ``soccer-varp-lam0.01-relative``."""
    keys = ["task", "method", *(k for k in named if k not in ("task", "method"))]
    return "-".join(_name_part(k, values[k]) for k in keys)


def expand_grid(i: int, raw: Any, defaults: dict[str, Any]) -> list[Cell]:
    """The cells of ``grids[i]``: the product of its list-valued fields (its axes), in the order task,
    method, lam, agent_term, then the grid's other axes. Scalar fields apply to every cell of the
    grid."""
    where = f"grids[{i}]"
    if not isinstance(raw, dict):
        raise StudyError(f"{where} must be a table")
    label = raw.get("label", "")
    if not isinstance(label, str):
        raise StudyError(f"{where}.label must be a string")
    if "name" in raw:
        raise StudyError(f"{where}.name: a grid names its cells from their values (<task>-<method>-"
                         f"lam<lam>-<form>...); give explicit names with [[cells]]")
    hints = typing.get_type_hints(RunConfig)
    fixed: dict[str, Any] = {}
    axes: dict[str, list[Any]] = {}
    for k, v in raw.items():
        if k in GRID_KEYS:
            continue
        if isinstance(v, list):  # an axis (RunConfig has no list-valued field)
            if not v:
                raise StudyError(f"{where}.{k} is an empty list (an axis needs at least one value)")
            vals = [_check_field(where, k, x, hints) for x in v]
            if len(set(map(repr, vals))) != len(vals):
                raise StudyError(f"{where}.{k} lists a value twice: {v!r}")
            axes[k] = vals
        else:
            fixed[k] = _check_field(where, k, v, hints)
    if not axes:
        raise StudyError(f"{where} has no list-valued field: a grid is the product of lists, e.g. "
                         f"lam = [0.0, 0.01] (one cell: use [[cells]])")
    rest = [k for k in axes if k not in GRID_ORDER]
    order = [k for k in GRID_ORDER if k in axes] + rest
    named = [k for k in GRID_ORDER[2:] if k in axes or k in fixed] + rest  # task, method: always
    cells = []
    for combo in itertools.product(*(axes[k] for k in order)):
        f = dict(defaults, **fixed, **dict(zip(order, combo, strict=True)))
        if "task" not in f or "method" not in f:
            raise StudyError(f"{where} needs a task and a method (in the grid or in [defaults])")
        name = grid_name(f, named)
        cells.append(Cell(name=name, fields=f, label=f"{label} {name}".strip() if label else name))
    return cells


# ---------------------------------------------------------------------------------- claims and study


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


def _parse_ray(ray: Any) -> dict[str, Any]:
    if not isinstance(ray, dict) or set(ray) - RAY_KEYS:
        raise StudyError(f"'ray' must be a table with keys among {', '.join(sorted(RAY_KEYS))}, got {ray!r}")
    for k in ("gpus_per_trial", "cpus_per_trial"):
        if k in ray and (_number(f"ray.{k}", ray[k]) < 0 or (k == "cpus_per_trial" and ray[k] == 0)):
            raise StudyError(f"ray.{k} must be a number {'> 0' if k == 'cpus_per_trial' else '>= 0'}, "
                             f"got {ray[k]!r}")
    env = ray.get("env", {})
    if not isinstance(env, dict) or not all(isinstance(v, str) for v in env.values()):
        raise StudyError(f"ray.env must map variable names to strings, got {env!r}")
    retries = ray.get("max_retries", 0)
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise StudyError(f"ray.max_retries must be an integer >= 0, got {retries!r}")
    if not isinstance(ray.get("runtime_env", {}), dict):
        raise StudyError(f"ray.runtime_env must be a table (Ray's runtime_env), got {ray['runtime_env']!r}")
    return dict(ray)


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
    defaults = check_fields("defaults", defaults)
    cells_raw = raw.get("cells", [])
    grids_raw = raw.get("grids", [])
    if not isinstance(cells_raw, list) or not isinstance(grids_raw, list) or not (cells_raw or grids_raw):
        raise StudyError("a study needs at least one [[cells]] table (name, task, method, ...) or "
                         "[[grids]] table (lists of tasks, methods, lams, ...)")
    cells: list[Cell] = []

    def add(c: Cell) -> None:
        if c.name in {x.name for x in cells}:
            raise StudyError(f"two cells are named {c.name!r}")
        cells.append(c)

    for i, c in enumerate(cells_raw):
        if not isinstance(c, dict):
            raise StudyError(f"cells[{i}] must be a table")
        cname = c.get("name")
        if not isinstance(cname, str) or not NAME_RE.match(cname):
            raise StudyError(f"cells[{i}].name must be a name of letters, digits and ._+- (a folder name), "
                             f"got {cname!r}")
        label = c.get("label", "")
        if not isinstance(label, str):
            raise StudyError(f"cells[{i}].label must be a string")
        f = dict(defaults, **check_fields(f"cells[{i}] ({cname})", c, extra=CELL_KEYS))
        if "task" not in f or "method" not in f:
            raise StudyError(f"cell {cname} needs a task and a method (in the cell or in [defaults])")
        add(Cell(name=cname, fields=f, label=label or cname))
    for i, g in enumerate(grids_raw):
        for c in expand_grid(i, g, defaults):
            add(c)
    names = {c.name for c in cells}
    claims_raw = raw.get("claims", [])
    if not isinstance(claims_raw, list):
        raise StudyError("'claims' must be a list of [[claims]] tables")
    claims = tuple(_parse_claim(i, c, names) for i, c in enumerate(claims_raw))
    desc = raw.get("description", "")
    if not isinstance(desc, str):
        raise StudyError("'description' must be a string")
    return Study(name=name, seeds=seeds, min_seeds=min_seeds, cells=tuple(cells), claims=claims,
                 description=desc, final_evals=final_evals, ray=_parse_ray(raw.get("ray", {})), path=path)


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
