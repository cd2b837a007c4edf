"""Plugins: modules outside auxrl that register auxiliary tasks and agents when imported, the way gymnasium
names envs. ``load_plugins`` imports them (once per process) and says what each registered and which code
it is (its ``__version__``, else a hash of its source), so a result names the code that made it.

A module is looked up on ``sys.path`` and in the current directory (``--plugin examples.kstep_forward`` from
the repository's root). A plugin that is missing, fails to import or registers a taken name is a
``PluginError`` naming the module and the reason in one line.

A plugin is first imported in a process of its own, with a time limit (``AUXRL_PLUGIN_TIMEOUT``, seconds): one
that hangs, ends the process (``sys.exit``, ``os._exit``) or registers nothing is refused before auxrl imports it.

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
import json
import os
import signal
import subprocess
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from workers.registry import DEFINED_IN, importing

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
    if not isinstance(module, str) or not all(part.isidentifier() for part in module.split(".")):
        raise PluginError(f"plugin {module!r}: not a module name (dotted Python identifiers, e.g. mylab.tasks)")
    if module.endswith(".py"):  # import_module("evil.py") would run evil.py, then fail to find its submodule py
        raise PluginError(f"plugin {module!r}: a file name; give the module's name ({module[:-3]}), which is looked up "
                          "on the Python path and in the current directory")
    here = os.getcwd()
    if here not in sys.path:
        sys.path.append(here)
    if module not in sys.modules and module not in os.environ.get(PROBED, "").split():
        _probe(module)
    imported, tasks, agents = _import(module)
    if not tasks and not agents:
        raise PluginError(_registers_nothing(module))
    source = _source(module)
    plugin = Plugin(module, _version(imported, source), source, tasks, agents)
    LOADED[module] = plugin
    os.environ[PROBED] = " ".join(dict.fromkeys([*os.environ.get(PROBED, "").split(), module]))
    return plugin


PROBED = "AUXRL_PLUGINS_PROBED"
"""Modules a process above this one imported in a probe already (processes it starts, Ray's workers among
them, inherit it and do not probe again)."""
PROBE_MARK = "auxrl-plugin-probe "


def _import(module: str):
    """Import ``module`` here: the module and the task and agent names it registered, else a PluginError."""
    from workers.agents import AGENTS
    from workers.auxiliary import TASKS

    tasks, agents = set(TASKS), set(AGENTS)
    try:
        with importing(module):
            imported = importlib.import_module(module)
    except ModuleNotFoundError as err:
        if err.name and (module == err.name or module.startswith(err.name + ".")):
            raise PluginError(f"plugin {module}: no such module on the Python path or in the current directory "
                              f"({os.getcwd()}); install it, or run from the folder that holds it") from None
        raise PluginError(f"plugin {module}: failed to import: {_first_line(err)}") from None
    except SystemExit as err:
        raise PluginError(f"plugin {module}: its import called sys.exit({err.code!r}); a plugin's import may only "
                          "define and register") from None
    except Exception as err:  # a plugin's own error, e.g. a name registered twice: one line, naming it
        raise PluginError(f"plugin {module}: failed to import: {_first_line(err)}") from None
    def mine(kind, registry, before):  # new here, or registered by this module's code in an import before (by
        # another plugin that imports it, or a test)
        return tuple(n for n, entry in registry.items() if n not in before or getattr(entry, "origin", "") == module
                     or DEFINED_IN.get((kind, n), "") in (module, f"{module}.__init__")
                     or DEFINED_IN.get((kind, n), "").startswith(module + "."))

    return imported, mine("auxiliary task", TASKS, tasks), mine("agent", AGENTS, agents)


def _probe(module: str) -> None:
    """Import ``module`` in a Python process of its own first (its own session, killed whole at the time limit):
    a PluginError where it does not return in time, ends that process, fails, or registers nothing (its own
    line), before auxrl's own process imports it."""
    limit = float(os.environ.get("AUXRL_PLUGIN_TIMEOUT") or 120)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p), PROBED: module}
    proc = subprocess.Popen([sys.executable, "-c", f"from workers.plugins import probe_main; probe_main({module!r})"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL,
                            text=True, start_new_session=True)
    try:
        out, _ = proc.communicate(timeout=limit)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # the probe and anything its import started
        proc.communicate()
        raise PluginError(f"plugin {module}: its import did not return within {limit:g} s (does it wait on the "
                          "network, a lock or input?); fix it, or raise AUXRL_PLUGIN_TIMEOUT (seconds)") from None
    marks = [line[len(PROBE_MARK):] for line in out.splitlines() if line.startswith(PROBE_MARK)]
    if not marks:
        raise PluginError(f"plugin {module}: its import ended the Python process (exit code {proc.returncode}: "
                          "sys.exit or os._exit at import?); a plugin's import may only define and register")
    problem = json.loads(marks[-1]).get("error")
    if problem:
        raise PluginError(problem)


def probe_main(module: str) -> None:
    """The probe's process (``_probe``): import ``module``, say what came of it on one marked line of the real
    stdout (a plugin may replace sys.stdout), and end at once (a thread the import left running keeps no one)."""
    try:
        _, tasks, agents = _import(module)
        result = {} if tasks or agents else {"error": _registers_nothing(module)}
    except PluginError as err:
        result = {"error": str(err)}
    sys.__stdout__.write(PROBE_MARK + json.dumps(result) + "\n")
    sys.__stdout__.flush()
    os._exit(0)


def _registers_nothing(module: str) -> str:
    """Why a module that registered nothing is refused, naming the submodules that would register, if any."""
    found = []
    source = _source(module)
    if source.is_dir():
        for file in sorted(source.rglob("*.py")):
            if "register_task" in (text := file.read_text(errors="replace")) or "register_agent" in text:
                parts = file.relative_to(source.parent).with_suffix("").parts
                found.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    hint = (f"; {', '.join(found[:3])} registers: name {'it' if len(found) == 1 else 'one of them'} instead, or "
            "import it in the package's __init__" if found else
            " (a module of the standard library or an unrelated package?); a plugin calls "
            "workers.auxiliary.register_task or workers.agents.register_agent when imported")
    return f"plugin {module}: imported, but it registered no auxiliary task and no agent{hint}"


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
