"""Task names -> environment constructors.

Short names: ``drawer-open``, ``soccer``, ``sweep-into`` (MetaWorld v3), ``walker`` (DMC
walker-walk), ``cheetah`` (DMC cheetah-run). Also accepted: any MetaWorld v3 single-task name
(``"pick-place-v3"`` or ``"pick-place"``) and any dm_control suite ``"domain-task"``
(``"hopper-hop"``), and any gymnasium environment built on MuJoCo as ``"gym:<env_id>"``
(``"gym:Hopper-v5"``, see :mod:`varp_jax.envs.gym_env`). Users add their own with :func:`register`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from varp_jax.envs.base import Env, UnknownTaskError

ALIASES: dict[str, str] = {
    "drawer-open": "drawer-open-v3",
    "soccer": "soccer-v3",
    "sweep-into": "sweep-into-v3",
    "walker": "walker-walk",
    "cheetah": "cheetah-run",
}
PAPER_TASKS = ("drawer-open", "soccer", "sweep-into", "walker", "cheetah")
_CUSTOM: dict[str, Callable[..., Env] | str] = {}
GYM_PREFIX = "gym:"


def register(name: str, constructor: Callable[..., Env] | str, *, overwrite: bool = False) -> None:
    """Register ``constructor(**kwargs) -> Env`` under ``name`` (e.g. a user's own MuJoCo task).

    ``constructor`` is a callable (usually an :class:`~varp_jax.envs.base.Env` subclass) or a
    ``"package.module:attr"`` string naming one (imported when the task is first made), or a
    ``"gym:<env_id>"`` string (the gymnasium adapter under another name).
    :func:`make_env` passes it the keyword arguments it was given (``width``, ``height``,
    ``camera``, ``shadows``, ...).

    An :class:`~varp_jax.envs.pool.EnvPool` starts its workers with ``spawn``, so they do not see
    this process's registry: the pool sends each worker the constructor itself, which must
    therefore be picklable -- a class or function defined at the top level of an importable module
    or of the script being run (not a lambda, not a class defined inside a function). A
    ``"module:attr"`` string always works.
    """
    if isinstance(constructor, str):
        if constructor.startswith(GYM_PREFIX):
            from varp_jax.envs.gym_env import check_gym_id

            check_gym_id(constructor[len(GYM_PREFIX):])
        elif constructor.count(":") != 1 or not all(constructor.split(":")):
            raise ValueError(f"a constructor string must look like 'package.module:attr' or "
                             f"'gym:<gymnasium env id>', got {constructor!r}")
    elif not callable(constructor):
        raise TypeError(f"constructor must be callable or a 'module:attr' string, got {constructor!r}")
    if name in _CUSTOM and not overwrite:
        raise ValueError(f"task {name!r} is already registered (pass overwrite=True)")
    _CUSTOM[name] = constructor


def registered(name: str) -> Callable[..., Env] | str | None:
    """What ``name`` was registered with (a callable or a ``"module:attr"`` string), else ``None``."""
    return _CUSTOM.get(name)


def _load(constructor: Callable[..., Env] | str) -> Callable[..., Env]:
    if not isinstance(constructor, str):
        return constructor
    if constructor.startswith(GYM_PREFIX):
        import functools

        from varp_jax.envs.gym_env import from_gymnasium

        return functools.partial(from_gymnasium, constructor[len(GYM_PREFIX):])
    module, attr = constructor.split(":")
    obj: Any = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def canonical_name(name: str) -> str:
    """The registry's full name for ``name`` (alias resolved, ``-v3`` added for MetaWorld)."""
    if name in _CUSTOM:
        return name
    if name.startswith(GYM_PREFIX):
        from varp_jax.envs.gym_env import check_gym_id

        check_gym_id(name[len(GYM_PREFIX):])
        return name
    name = ALIASES.get(name, name)
    from varp_jax.envs.metaworld_env import metaworld_names

    mw = metaworld_names()
    if name in mw:
        return name
    if f"{name}-v3" in mw:
        return f"{name}-v3"
    from varp_jax.envs.dmc_env import dmc_names

    if name in dmc_names():
        return name
    import difflib

    names = [*ALIASES, *mw, *(m.removesuffix("-v3") for m in mw), *dmc_names(), *_CUSTOM]
    close = difflib.get_close_matches(name, list(dict.fromkeys(names)), n=3, cutoff=0.6)
    close = [c for c in close if c.removesuffix("-v3") == c or c.removesuffix("-v3") not in close]
    hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else "."
    raise UnknownTaskError(
        f"unknown task {name!r}{hint} Known: {', '.join(PAPER_TASKS)} (the paper's tasks); any MetaWorld v3 "
        f"task ({', '.join(mw[:5])}, ... {len(mw)} in all); any dm_control suite domain-task "
        f"({', '.join(dmc_names()[:5])}, ...); any gymnasium MuJoCo env as gym:<id> (gym:Hopper-v5, "
        f"gym:Pusher-v5, ...)" + (f"; registered: {', '.join(sorted(_CUSTOM))}"
                                                 if _CUSTOM else ""))


def family(name: str) -> str:
    """``"metaworld"``, ``"dmc"``, ``"gym"`` or ``"custom"`` for a task name."""
    full = canonical_name(name)
    if full in _CUSTOM:
        return "custom"
    if full.startswith(GYM_PREFIX):
        return "gym"
    return "metaworld" if full.endswith("-v3") else "dmc"


def make_env(name: str, **kwargs: Any) -> Env:
    """Build the environment for task ``name``.

    Keyword arguments: ``width``, ``height`` (render size, default 224), ``camera`` (a
    :class:`~varp_jax.envs.base.CameraSpec`, default: the task's sketch camera), ``shadows``
    (default False: 3x faster rendering), ``action_repeat`` (DMC only, default 1). ``gym:`` tasks
    also take ``track`` (the body to sketch) and ``gymnasium.make``'s arguments
    (:func:`~varp_jax.envs.gym_env.from_gymnasium`).
    """
    full = canonical_name(name)
    if full in _CUSTOM:
        return _load(_CUSTOM[full])(**kwargs)
    if full.startswith(GYM_PREFIX):
        from varp_jax.envs.gym_env import from_gymnasium

        kwargs.pop("action_repeat", None)
        return from_gymnasium(full[len(GYM_PREFIX):], **kwargs)
    if full.endswith("-v3"):
        from varp_jax.envs.metaworld_env import MetaWorldEnv

        kwargs.pop("action_repeat", None)
        return MetaWorldEnv(full, **kwargs)
    from varp_jax.envs.dmc_env import DMCEnv

    domain, task = full.split("-", 1)
    return DMCEnv(domain, task, **kwargs)
