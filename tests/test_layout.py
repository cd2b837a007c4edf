"""Rooms with one job (issue 36, item 6): every module says its job in its docstring's first line and none is
over MAX_LINES; no import circle (an import inside a function counts: it is the same arrow, taken later)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAX_LINES = 450
FLOORS = ("workers", "orchestrator", "dashboards", "commands", "auxrl", "benchmarks")
SIZED = ACYCLIC = FLOORS


def modules() -> dict[str, Path]:
    out = {}
    for floor in FLOORS:
        for path in (ROOT / floor).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def imports(name: str, path: Path, known: dict[str, Path], ancestors: bool = False) -> set[str]:
    """The repository's modules ``name`` imports (a benchmark script imports its siblings by their bare name);
    a package's own ``__init__`` above ``name`` counts only with ``ancestors``."""
    siblings = {m.rsplit(".", 1)[-1] for m in known if m.startswith("benchmarks.")}
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            wanted = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            wanted = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
        else:
            continue
        for target in wanted:
            if name.startswith("benchmarks.") and target.split(".")[0] in siblings:
                target = f"benchmarks.{target}"
            while target and target not in known:
                target = target.rpartition(".")[0]
            if target and target != name and (ancestors or not name.startswith(f"{target}.")):
                out.add(target)
    return out


def test_every_module_says_its_job_and_none_is_too_long():
    found = []
    for path in modules().values():
        rel = path.relative_to(ROOT).as_posix()
        if path.name == "__init__.py" and not path.read_text().strip():
            continue
        doc = ast.get_docstring(ast.parse(path.read_text()))
        if not doc or not doc.splitlines()[0].strip():
            found.append(f"{rel}: no docstring saying its job")
        if rel.startswith(SIZED) and (lines := len(path.read_text().splitlines())) > MAX_LINES:
            found.append(f"{rel}: {lines} lines")
    assert found == []


def test_no_import_circle():
    known = modules()
    graph = {name: imports(name, path, known) for name, path in known.items() if name.startswith(ACYCLIC)}
    circles, done = [], set()

    def visit(name: str, trail: list[str]) -> None:
        if name in trail:
            circles.append(" -> ".join([*trail[trail.index(name):], name]))
            return
        if name in done or name not in graph:
            return
        for target in sorted(graph[name]):
            visit(target, [*trail, name])
        done.add(name)

    for name in sorted(graph):
        visit(name, [])
    assert circles == []


def folder_of(name: str, known: dict[str, Path]) -> str:
    """The folder a module sits in, as a dotted name (a package's ``__init__`` sits in its own folder)."""
    return name if known[name].name == "__init__.py" else name.rpartition(".")[0]


def test_no_import_circle_between_folders():
    """At every level: ``orchestrator/`` and its ``rules/``, ``tracking/`` and ``cluster/`` are floors too (issue
    48), so no folder imports one that imports it back, however many folders the circle passes through."""
    known = modules()
    arrows: dict[str, set[str]] = {}
    for name, path in known.items():
        for target in imports(name, path, known, ancestors=True):
            if (here := folder_of(name, known)) != (there := folder_of(target, known)):
                arrows.setdefault(here, set()).add(there)
    circles, done = [], set()

    def visit(folder: str, trail: list[str]) -> None:
        if folder in trail:
            circles.append(" -> ".join([*trail[trail.index(folder):], folder]))
            return
        if folder in done:
            return
        for target in sorted(arrows.get(folder, ())):
            visit(target, [*trail, folder])
        done.add(folder)

    for folder in sorted(arrows):
        visit(folder, [])
    assert circles == []
    assert arrows["orchestrator.rules"] <= {"workers"}  # the floor every other orchestrator folder stands on


def test_the_orchestrators_rules_import_neither_ray_nor_mlflow():
    found = []
    for path in (ROOT / "orchestrator" / "rules").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            found += [f"{path.name}: {n}" for n in names if n.split(".")[0] in ("ray", "mlflow")]
    assert found == []


# The record protocol's literals, each spelled in its one module (issue 48): a metric name, the cell's her tag
# written or read, a SQLite URI taken apart. Elsewhere the code names the constant or calls the function.
SPELLED_ONCE = {
    "workers/records.py": ('"eval/return"', '"eval/success_rate"', '"eval/success_any"', '"aux/loss"',
                           '"aux/target_var"', '"time/steps_per_sec"', '.her).lower()', 'get("her"', '== "true"'),
    "orchestrator/tracking/uri.py": ('startswith("sqlite:///")', "uri[len(SQLITE):]"),
}
LITERAL_EXCEPTIONS = {('get("her"', "workers/presets.py"),  # a spec's own her: key, not a run's tag
                      ('get("her"', "benchmarks/throughput.py"),  # a benchmark job's
                      ('== "true"', "orchestrator/tracking/trial_state.py"),  # auxrl.scored
                      ('== "true"', "dashboards/tables.py")}  # auxrl.commit_dirty


PACKAGE_FLOORS = ("workers", "orchestrator", "dashboards", "commands", "auxrl")


def test_the_built_in_agents_are_named_only_in_their_own_modules():
    """TD3 and SAC register as a plugin's agent does (issue 48): their names, presets, digest fields and styles in
    their own modules, their rates in benchmarks/results/rates.json; no other module of the package names them
    (the benchmarks choose what they measure by name)."""
    own = {"workers/td3.py": ('"td3"', "'td3'"), "workers/sac.py": ('"sac"', "'sac'")}
    found = []
    for path in (p for floor in PACKAGE_FLOORS for p in (ROOT / floor).rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        text = path.read_text()
        found += [f"{rel}: {literal}" for owner, literals in own.items() if rel != owner
                  for literal in literals if literal in text]
    assert found == []


def test_the_record_protocols_literals_are_spelled_in_their_one_module():
    found = []
    for owner, literals in SPELLED_ONCE.items():
        for path in (p for floor in FLOORS for p in (ROOT / floor).rglob("*.py")):
            rel = str(path.relative_to(ROOT))
            if rel == owner:
                continue
            text = path.read_text()
            found += [f"{rel}: {literal}" for literal in literals
                      if literal in text and (literal, rel) not in LITERAL_EXCEPTIONS]
    assert found == []
