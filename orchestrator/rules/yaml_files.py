"""Reading the YAML files auxrl is given (grid specs, trial configs): their text, encoding and YAML, each problem
(a directory, an oversized or binary file, UTF-16, tab indentation, invalid YAML, a key given twice, an alias bomb)
refused in one line naming the file; and where a field sits in the file, for the errors that name its line."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from orchestrator.rules.errors import UserError
from workers.config import cut


class SpecError(UserError, ValueError):
    """A spec (or a file auxrl reads like one) that cannot be run; the message names the field (and line) and
    the reason."""


MAX_VALUES = 100_000  # scalars a spec may expand to (YAML aliases can make a few lines into billions)
MAX_BYTES = 1 << 20  # a spec file: the paper's full grid is 2 KB
# libyaml where PyYAML was built with it (10x faster on large files), else the pure-Python loader: the same YAML.
LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def locate(root: yaml.Node | None, loc: tuple) -> tuple[str, int | None]:
    """Dotted path and line (1-based) of ``loc`` in the YAML document, as deep as it goes.

    An index into a node that is a mapping in the document (``grid`` given as one block, which
    the model holds as a list of one) is skipped, so paths read as the user wrote them.
    """
    node, path = root, ""
    line = root.start_mark.line + 1 if root is not None else None
    for part in loc:
        if isinstance(part, int) and not isinstance(node, yaml.SequenceNode) and node is not None:
            continue
        path += f"[{part}]" if isinstance(part, int) else (f".{part}" if path else str(part))
        match = None
        if isinstance(node, yaml.MappingNode):
            match = next((v for k, v in node.value if k.value == str(part)), None)
        elif isinstance(node, yaml.SequenceNode) and isinstance(part, int) and part < len(node.value):
            match = node.value[part]
        if match is not None:
            line = match.start_mark.line + 1
        node = match
    return path, line


def _repeated_key(root: yaml.Node | None) -> str | None:
    """The first mapping key given twice (YAML would silently keep the last), as 'path (line N): ...'."""
    seen: set[int] = set()
    stack: list[tuple[yaml.Node, str]] = [(root, "")] if root is not None else []
    while stack:
        node, path = stack.pop()
        if id(node) in seen:  # an alias: its node was checked where it was defined
            continue
        seen.add(id(node))
        if isinstance(node, yaml.MappingNode):
            lines: dict[str, int] = {}
            for key, value in node.value:
                name = str(key.value)
                if name in lines:
                    here = f"{path}.{name}" if path else name
                    return (f"{cut(here, 100)} (line {key.start_mark.line + 1}): given twice (first at line "
                            f"{lines[name]}); YAML would keep only the last")
                lines[name] = key.start_mark.line + 1
                stack.append((value, f"{path}.{name}" if path else name))
        elif isinstance(node, yaml.SequenceNode):
            stack.extend((item, f"{path}[{i}]") for i, item in enumerate(node.value))
    return None


def _expands_beyond(data: Any, limit: int = MAX_VALUES) -> bool:
    """Whether ``data`` holds more than ``limit`` values once its aliases are expanded (stops at the limit)."""
    count, stack = 0, [data]
    while stack:
        item = stack.pop()
        count += 1
        if count > limit:
            return True
        if isinstance(item, dict):
            stack.extend(item.values())
        elif isinstance(item, list):
            stack.extend(item)
    return False


def _longest_list(data: Any, limit: int = MAX_VALUES) -> tuple[str, int] | None:
    """The longest list in ``data`` by its dotted place (``grid.seed``) and length; the walk stops after ``limit``
    containers, so aliases cannot make it long."""
    best: tuple[str, int] | None = None
    stack, seen = [("", data)], 0
    while stack and seen < limit:
        where, item = stack.pop()
        seen += 1
        if isinstance(item, dict):
            stack.extend((f"{where}.{k}" if where else str(k), v) for k, v in item.items()
                         if isinstance(v, dict | list))
        elif isinstance(item, list):
            if best is None or len(item) > best[1]:
                best = (where or "the top level", len(item))
            stack.extend((where, v) for v in item if isinstance(v, dict))
    return best


def read_yaml_text(path: str | Path, kind: str = "spec", example: str = "experiments/smoke.yaml") -> str:
    """The text of a YAML file of ``kind`` (a spec, a trial config), refused in one line when it is a
    directory, missing, oversized or not text."""
    path = Path(path)
    if path.is_dir():
        raise SpecError(f"{path}: a directory, not a {kind} file (give the YAML file, e.g. {example})")
    if not path.is_file():
        raise SpecError(f"{path}: no such {kind} file")
    if (size := path.stat().st_size) > MAX_BYTES:
        raise SpecError(f"{path}: {size:,} bytes; a {kind} is at most {MAX_BYTES:,} (a grid description is a few KB)")
    data = path.read_bytes()
    if data.startswith((b"\xff\xfe", b"\xfe\xff")) or _utf16_without_bom(data):
        raise SpecError(f"{path}: UTF-16 text (what PowerShell's `>` and Out-File write); a {kind} is UTF-8: save "
                        "it as UTF-8 (PowerShell: `Get-Content FILE | Set-Content -Encoding utf8 NEW`; an editor: "
                        "save with encoding UTF-8)")
    data = data.removeprefix(b"\xef\xbb\xbf")  # UTF-8 with a byte-order mark (Notepad's) is UTF-8
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise SpecError(f"{path}: not a text file (byte {err.start} is not UTF-8): a {kind} is YAML text") from None
    if "\x00" in text:
        raise SpecError(f"{path}: not a text file (it holds NUL bytes): a {kind} is a YAML text file")
    return text


def _utf16_without_bom(data: bytes) -> bool:
    """Text of mostly ASCII characters in UTF-16: every other byte of its start is NUL."""
    head = data[:64]
    if len(head) < 4:
        return False
    evens, odds = head[0::2], head[1::2]
    return (odds.count(0) == len(odds) and evens.count(0) == 0) or (evens.count(0) == len(evens) and odds.count(0) == 0)


def _tab_indented(text: str) -> int | None:
    """The first line (1-based) whose indentation holds a tab: YAML indents with spaces only."""
    for number, line in enumerate(text.splitlines(), 1):
        indent = line[:len(line) - len(line.lstrip(" \t"))]
        if "\t" in indent and line.strip():
            return number
    return None


def parse_yaml_mapping(text: str, path: str | Path, kind: str = "spec",
                       expected: str = "at least 'name', 'grid' and 'train'") -> tuple[yaml.Node | None, dict]:
    """The YAML mapping in ``text`` and its node tree (for error lines); invalid YAML, a non-mapping, a key
    given twice or an alias bomb is refused in one line naming ``path``."""
    try:
        root = yaml.compose(text, Loader=LOADER)
        data = yaml.load(text, Loader=LOADER)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        problem = getattr(err, "problem", None) or str(err)
        if (line := _tab_indented(text)) is not None:
            raise SpecError(f"{path}: line {line} is indented with a tab; YAML indents with spaces only (replace "
                            "the tabs by spaces: most editors have 'convert indentation to spaces')") from None
        raise SpecError(f"{path}: not valid YAML{where}: {cut(problem, 200)}") from None
    if not isinstance(data, dict):
        raise SpecError(f"{path}: a {kind} is a YAML mapping with {expected}")
    if repeated := _repeated_key(root):
        raise SpecError(f"{path}: {repeated}")
    if _expands_beyond(data):
        if (longest := _longest_list(data)) is not None and longest[1] > MAX_VALUES // 2:
            raise SpecError(f"{path}: {longest[0]} lists {longest[1]:,} values, more than a {kind} may hold (a grid "
                            "runs at most 10,000 trials): split it into several specs")
        raise SpecError(f"{path}: expands to more than {MAX_VALUES:,} values (YAML aliases?): a {kind} this large "
                        "is not a grid description")
    return root, data
