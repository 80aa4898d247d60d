"""The choices of the config dataclasses: a field annotated with a ``Literal`` (or ``Literal | None``)
refuses any other value when the dataclass is constructed, with the message the command line gives
(``invalid choice 'relatve' for argument '--agent-term'. Expected one of ('paper', 'penalise',
'relative').``), so a typo fails where it is made, not when training starts (or never, where the field
is unused, e.g. ``agent_term`` at ``lam = 0``). No JAX here: :mod:`varp_jax.config` uses it.
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from typing import Any


def _literal_values(tp: Any) -> tuple[Any, ...] | None:
    """The values a ``Literal[...]`` annotation (or a union of Literals and ``None``) allows; ``None``
    for any other annotation."""
    origin = typing.get_origin(tp)
    if origin is typing.Literal:
        return typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if any(typing.get_origin(a) is typing.Literal for a in args) and all(
                typing.get_origin(a) is typing.Literal or a is type(None) for a in args):
            return tuple(v for a in args for v in (typing.get_args(a) if a is not type(None) else (None,)))
    return None


@functools.cache
def choices(cls: type) -> dict[str, tuple[Any, ...]]:
    """``{field: allowed values}`` of the Literal-typed fields of the dataclass ``cls``."""
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        allowed = _literal_values(hints.get(f.name))
        if allowed is not None:
            out[f.name] = allowed
    return out


def check_choices(obj: Any, *, cli: bool = False) -> None:
    """Raise ``ValueError`` for the first Literal-typed field of the dataclass ``obj`` whose value is
    not one of its choices. ``cli``: name the field as its command-line flag (``--agent-term``, as for
    :class:`~varp_jax.config.RunConfig`), else as ``Class.field``."""
    for name, allowed in choices(type(obj)).items():
        value = getattr(obj, name)
        if not any(value == a and isinstance(value, type(a)) for a in allowed):
            where = f"argument '--{name.replace('_', '-')}'" if cli else f"{type(obj).__name__}.{name}"
            shown = tuple(a for a in allowed if a is not None)
            none = " (or None)" if None in allowed else ""
            raise ValueError(f"invalid choice {value!r} for {where}. Expected one of {shown!r}{none}.")
