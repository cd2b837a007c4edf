"""The one rule for registering a name (an auxiliary task, an agent): who registers it, and when a name is refused.

A name registered while ``workers.plugins`` imports a plugin module belongs to that module (``origin``), so a
result, a clash or a bad target can name the code it came from; everything else belongs to ``auxrl``.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Any

BUILT_IN = "auxrl"
NAME = re.compile(r"[a-z][a-z0-9_]*")  # a name that is a spec value, a flag prefix, a tag and part of a trial key
_importing: list[str] = []


DEFINED_IN: dict[tuple[str, str], str] = {}
"""(kind, name) -> the module whose code called the register function: the plugin that defines the name, even
when another plugin's import imported it (its ``origin`` is then that other plugin)."""


def defined_here(kind: str, name: str, depth: int = 2) -> None:
    """Note the module ``depth`` frames up (the register function's caller) as where ``name`` is defined."""
    import sys

    DEFINED_IN[(kind, name)] = sys._getframe(depth).f_globals.get("__name__", "")


def origin() -> str:
    """The module registering now: the plugin being imported, else auxrl itself."""
    return _importing[-1] if _importing else BUILT_IN


@contextmanager
def importing(module: str) -> Iterator[None]:
    """Names registered inside belong to plugin ``module``."""
    _importing.append(module)
    try:
        yield
    finally:
        _importing.pop()


def check_new_name(kind: str, name: str, taken: Mapping[str, Any], reserved: Mapping[str, str] | None = None) -> str:
    """``name`` if a new ``kind`` ('auxiliary task', 'agent') may take it, else a ValueError saying why: not a
    lowercase identifier, registered already (by which module: a plugin cannot shadow a built-in), or reserved."""
    if not isinstance(name, str) or not NAME.fullmatch(name):
        raise ValueError(f"cannot register {kind} {name!r}: a name is a lowercase identifier (letters, digits, '_', "
                         "starting with a letter)")
    if name in taken:
        owner = getattr(taken[name], "origin", BUILT_IN)
        whose = "a built-in one" if owner == BUILT_IN else f"one registered by plugin {owner}"
        raise ValueError(f"cannot register {kind} {name!r}: {whose} has that name; choose another")
    if reserved and name in reserved:
        raise ValueError(f"cannot register {kind} {name!r}: {reserved[name]}")
    return name
