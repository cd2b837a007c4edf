"""Plugins: modules outside auxrl that register auxiliary tasks and agents when imported, the way gymnasium
names envs. ``load_plugins`` imports them (once per process) and says what each registered and which code
it is (its ``__version__``, else a hash of its source), so a result names the code that made it.

A module is looked up on ``sys.path`` and in the current directory (``--plugin examples.kstep_forward`` from
the repository's root). A plugin that is missing, fails to import or registers a taken name is a
``PluginError`` naming the module and the reason in one line.

No code runs from data: while auxrl reads what someone else may have written (a store's runs and specs, a
tag, an export, a report folder: ``reading_data()``), a module that data names is never imported. Only the
plugins the user names (``--plugin``, or a spec or config file they run) are imported; the data's others
are refused with a line that says how to trust them.
"""

from __future__ import annotations

import contextlib
import contextvars
import hashlib
import importlib
import importlib.util
import os
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from workers.registry import importing

PLUGINS_HELP = ("modules to import before the trial is built, each registering auxiliary tasks or agents "
                "(workers.auxiliary.register_task, workers.agents.register_agent); looked up on the Python path "
                "and in the current directory")


class PluginError(ValueError):
    """A plugin that cannot be used; the message names the module and the reason."""


@dataclass(frozen=True)
class Plugin:
    module: str
    version: str
    """Its ``__version__``, else ``sha256:<12 hex digits>`` of its source (a package: every .py file in it)."""
    source: Path
    """What a Ray job ships for it: the top-level package's directory, or the module's one file."""
    tasks: tuple[str, ...]
    agents: tuple[str, ...]

    @property
    def label(self) -> str:
        """``module version`` as the runs' ``auxrl.plugins`` tag lists it."""
        return f"{self.module} {self.version}"


LOADED: dict[str, Plugin] = {}
_READING_DATA = contextvars.ContextVar("auxrl_reading_data", default=False)


@contextlib.contextmanager
def reading_data() -> Iterator[None]:
    """While data from outside is read: plugins (and env modules) it names are not imported (the module's rule)."""
    token = _READING_DATA.set(True)
    try:
        yield
    finally:
        _READING_DATA.reset(token)


def refuses_imports() -> bool:
    """Whether data is being read now (``reading_data``): nothing it names may be imported."""
    return _READING_DATA.get()


def load_plugins(modules: Iterable[str]) -> list[Plugin]:
    """Import each module (those imported already are not imported again) and return them as Plugins. While data
    is read (``reading_data``) only modules imported already are returned; another is a PluginError."""
    out = []
    for module in modules:
        if module not in LOADED and refuses_imports():
            raise PluginError(f"plugin {str(module)[:100]!r}: named by the data being read (a store, a tag or an "
                              f"export), so not imported: auxrl runs no code from data; pass --plugin "
                              f"{str(module)[:100]} to trust it")
        out.append(LOADED.get(module) or _load(module))
    return out


def _load(module: str) -> Plugin:
    from workers.agents import AGENTS
    from workers.auxiliary import TASKS

    if not isinstance(module, str) or not all(part.isidentifier() for part in module.split(".")):
        raise PluginError(f"plugin {module!r}: not a module name (dotted Python identifiers, e.g. mylab.tasks)")
    if module.endswith(".py"):  # import_module("evil.py") would run evil.py, then fail to find its submodule py
        raise PluginError(f"plugin {module!r}: a file name; give the module's name ({module[:-3]}), which is looked up "
                          "on the Python path and in the current directory")
    here = os.getcwd()
    if here not in sys.path:
        sys.path.append(here)
    tasks, agents = set(TASKS), set(AGENTS)
    try:
        with importing(module):
            imported = importlib.import_module(module)
    except ModuleNotFoundError as err:
        if err.name and (module == err.name or module.startswith(err.name + ".")):
            raise PluginError(f"plugin {module}: no such module on the Python path or in the current directory "
                              f"({here}); install it, or run from the folder that holds it") from None
        raise PluginError(f"plugin {module}: failed to import: {_first_line(err)}") from None
    except Exception as err:  # a plugin's own error, e.g. a name registered twice: one line, naming it
        raise PluginError(f"plugin {module}: failed to import: {_first_line(err)}") from None
    source = _source(module)
    plugin = Plugin(module, _version(imported, source), source, tuple(n for n in TASKS if n not in tasks),
                    tuple(n for n in AGENTS if n not in agents))
    LOADED[module] = plugin
    return plugin


def _first_line(err: BaseException) -> str:
    text = (str(err).strip().splitlines() or [""])[0]
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def _version(module, source: Path | None = None) -> str:
    """Its ``__version__``, else a hash of the code a Ray job ships for it (``source``): every .py file of its
    top-level package (a helper module beside it included, so a changed helper is a changed plugin), or its one
    file."""
    version = getattr(module, "__version__", None)
    if isinstance(version, str) and version:
        return version
    path = source if source is not None else Path(getattr(module, "__file__", "") or "")
    files = sorted(path.rglob("*.py")) if path.is_dir() else [path] if path.is_file() else []
    digest = hashlib.sha256()
    for file in files:
        digest.update(str(file.relative_to(path) if path.is_dir() else file.name).encode())
        digest.update(file.read_bytes())
    return f"sha256:{digest.hexdigest()[:12]}"


def _source(module: str) -> Path:
    top = module.split(".")[0]
    spec = importlib.util.find_spec(top)
    if spec is not None and spec.submodule_search_locations:
        return Path(next(iter(spec.submodule_search_locations))).resolve()
    return Path(spec.origin).resolve() if spec is not None and spec.origin else Path(top)


def plugins_label(modules: Iterable[str]) -> str:
    """The runs' ``auxrl.plugins`` tag: ``module version`` per plugin, comma-separated."""
    return ", ".join(plugin.label for plugin in load_plugins(modules))


def label_modules(label: str) -> list[str]:
    """The modules a ``plugins_label`` names, in its order."""
    return [part.rsplit(" ", 1)[0] for part in label.split(", ") if part]
