"""Run groups: runs of one task, schedule and network shapes that differ only in their seed, ``lam`` and
agent-term form, trained together in one process, as ``--seeds`` trains seeds: one environment pool
with every run's environments, every run's SAC state updated in one vmapped device call (or, with
``--backend mjx``, every run's device loop as one vmapped program). Each run keeps its own reward
model, labels, run directory, logs, evaluations and checkpoints, as if it ran alone.

This module is the group's configuration: :func:`expand` turns a command line's ``--seeds``,
``--lams``, ``--agent-terms`` and ``--run-names`` into one :class:`RunConfig` per run, and
:func:`differences` says why two configurations cannot share a process (the study runner groups its
cells with it). No JAX here: the study runner's ``--dry-run`` imports it.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any

from varp_jax.config import RunConfig

#: Fields in which the runs of one group may differ (besides their run directories).
PER_RUN = ("seed", "lam", "agent_term")
#: Fields that describe the group itself, not a run.
GROUP_ONLY = ("seeds", "lams", "agent_terms", "run_names", "out", "resume")
#: The agent-term forms (``varp_jax.reward_model.AGENT_TERMS``, repeated here to keep JAX out).
FORMS = ("paper", "penalise", "relative")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]*$")


class GroupError(ValueError):
    """A run group that cannot be built; the message says what to change."""


def _items(text: str | None, flag: str) -> list[str] | None:
    if text is None:
        return None
    items = [x.strip() for x in str(text).split(",")]
    if not items or any(x == "" for x in items):
        raise GroupError(f"{flag} takes comma-separated values without empty entries, got {text!r}")
    return items


def seeds_of(cfg: RunConfig) -> list[int]:
    """``--seeds`` as integers (``[cfg.seed]`` without it)."""
    raw = _items(cfg.seeds, "--seeds")
    if raw is None:
        return [cfg.seed]
    try:
        seeds = [int(x) for x in raw]
    except ValueError:
        raise GroupError(f"--seeds takes comma-separated integers, got {cfg.seeds!r}") from None
    if len(set(seeds)) != len(seeds):
        raise GroupError(f"--seeds must list distinct seeds, got {cfg.seeds!r}")
    return seeds


def _lam(x: str) -> float | None:
    if x.lower() in ("none", "preset"):
        return None
    try:
        v = float(x)
    except ValueError:
        raise GroupError(f"--lams takes numbers (or 'none' for the method's preset), got {x!r}") from None
    if not v >= 0:
        raise GroupError(f"--lams must be >= 0, got {x!r}")
    return v


def variants(cfg: RunConfig) -> list[tuple[str, float | None, str]]:
    """The group's ``(name, lam, agent_term)`` variants: ``--lams`` zipped with ``--agent-terms`` (a
    list of one is repeated to the other's length), named by ``--run-names`` or ``lam<lam>-<form>``."""
    lams = [_lam(x) for x in _items(cfg.lams, "--lams") or []] or [cfg.lam]
    forms = _items(cfg.agent_terms, "--agent-terms") or [cfg.agent_term]
    for f in forms:
        if f not in FORMS:
            raise GroupError(f"--agent-terms: unknown form {f!r}; known: {', '.join(FORMS)}")
    n = max(len(lams), len(forms))
    if len(lams) not in (1, n) or len(forms) not in (1, n):
        raise GroupError(f"--lams ({len(lams)} values) and --agent-terms ({len(forms)}) are zipped: give "
                         f"the same number of each, or one of either")
    lams, forms = lams * (n // len(lams)), forms * (n // len(forms))
    names = _items(cfg.run_names, "--run-names")
    if names is None:
        names = [f"lam{'-preset' if lam is None else f'{lam:g}'}-{f}"
                 for lam, f in zip(lams, forms, strict=True)]
    elif len(names) != n:
        raise GroupError(f"--run-names names {len(names)} runs; the group has {n} (--lams x --agent-terms)")
    for name in names:
        if not _NAME.match(name):
            raise GroupError(f"--run-names: {name!r} is not a folder name (letters, digits and ._+-)")
    if len(set(names)) != n:
        raise GroupError(f"--run-names must be distinct; two variants share a name in {names}")
    return list(zip(names, lams, forms, strict=True))


def is_group(cfg: RunConfig) -> bool:
    """Whether ``cfg`` names variants (``--lams``, ``--agent-terms`` or ``--run-names``)."""
    return any(v is not None for v in (cfg.lams, cfg.agent_terms, cfg.run_names))


def expand(cfg: RunConfig) -> list[RunConfig]:
    """One config per run of the group ``cfg``: each variant (:func:`variants`) crossed with each
    seed, variant by variant, into ``<out>/<name>/s<seed>``. Without variants, ``--seeds`` alone gives
    ``<out>/s<seed>`` (the default run names without ``--out``), and a plain config itself."""
    seeds = seeds_of(cfg)
    clear = dict(seeds=None, lams=None, agent_terms=None, run_names=None)
    if not is_group(cfg):
        if cfg.seeds is None:
            return [cfg]
        return [dataclasses.replace(cfg, seed=s, out=f"{cfg.out}/s{s}" if cfg.out else None, **clear)
                for s in seeds]
    if not cfg.out:
        raise GroupError("a run group (--lams / --agent-terms / --run-names) needs --out DIR: its runs go "
                         "to DIR/<name>/s<seed>")
    if cfg.method == "sac" and cfg.lams is not None:
        raise GroupError("method 'sac' has no reward model: --lams and --agent-terms are for the "
                         "preference-based methods")
    return [dataclasses.replace(cfg, seed=s, lam=lam, agent_term=form, out=f"{cfg.out}/{name}/s{s}", **clear)
            for name, lam, form in variants(cfg) for s in seeds]


def differences(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """The fields (other than :data:`PER_RUN` and :data:`GROUP_ONLY`) in which two sets of
    :class:`RunConfig` fields differ, with RunConfig's default for a field one of them leaves out:
    empty when the two can train in one process."""
    defaults = {f.name: f.default for f in dataclasses.fields(RunConfig)}
    out = []
    for k in sorted(set(a) | set(b)):
        if k in PER_RUN or k in GROUP_ONLY:
            continue
        va, vb = a.get(k, defaults.get(k)), b.get(k, defaults.get(k))
        if va != vb:
            out.append(f"{k} ({va!r} / {vb!r})")
    return out
