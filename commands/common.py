"""Pieces every command shares: the one-line usage error, the help formatter, the log."""

from __future__ import annotations

import argparse
import logging
import signal

from orchestrator.rules.errors import UserError

log = logging.getLogger("auxrl")


class InertStream:
    """A terminal stream whose text is made inert (orchestrator.rules.errors.inert) on its way out: names, tags and
    messages read from a store or a plugin cannot retitle, clear or move the user's terminal. ``control`` writes
    auxrl's own sequences (``status --watch`` clearing the screen) unchanged."""

    def __init__(self, stream):
        self.stream = stream

    def write(self, text: str) -> int:
        from orchestrator.rules.errors import inert

        return self.stream.write(inert(text))

    def control(self, code: str) -> None:
        self.stream.write(code)

    def __getattr__(self, name):  # flush, isatty, fileno, encoding ... as the stream's
        return getattr(self.stream, name)


def write_control(code: str) -> None:
    """One of auxrl's own terminal sequences, to stdout as it is."""
    import sys

    (sys.stdout.control if isinstance(sys.stdout, InertStream) else sys.stdout.write)(code)


class UsageError(UserError):
    """Bad input: reported as one line, exit status 2, nothing started."""


class Stopped(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised where Ctrl-C's KeyboardInterrupt would be, so that every signal that ends a
    command ends it the way Ctrl-C does (its runs KILLED with a resume hint, its services stopped)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signal = signal.Signals(signum).name
        self.exit_code = 128 + signum


def stop_on_signals() -> None:
    """From now on SIGTERM and SIGHUP raise ``Stopped`` in the main thread."""
    def stop(signum, frame):
        raise Stopped(signum)

    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, stop)


class _Invalid:
    """A flag's value that did not parse (its reason is kept by the parser, which says every one at the end)."""


class Parser(argparse.ArgumentParser):
    """argparse's parser, but a wrong flag or value is one line and a pointer to --help (argparse prints the
    whole usage first: 30 lines for ``auxrl run``), and every wrong value is named in it, not only the first
    (argparse stops at the first). Its subcommands' parsers are of this class too."""

    def parse_known_args(self, args=None, namespace=None):
        self._invalid: list[str] = []
        parsed = super().parse_known_args(args, namespace)
        if self._invalid:
            self.error("")
        return parsed

    def _get_value(self, action, arg_string):
        try:
            return super()._get_value(action, arg_string)
        except argparse.ArgumentError as err:
            getattr(self, "_invalid", []).append(str(err))
            return _Invalid()

    def _check_value(self, action, value):
        if isinstance(value, _Invalid):
            return
        try:
            super()._check_value(action, value)
        except argparse.ArgumentError as err:
            getattr(self, "_invalid", []).append(str(err))

    def error(self, message: str):
        said = list(dict.fromkeys([*getattr(self, "_invalid", []), *([message] if message else [])]))
        self.exit(2, f"{self.prog}: error: {'; '.join(said)} (see `{self.prog} --help`)\n")


class HelpFormatter(argparse.HelpFormatter):
    """Shows an option's default once, and only a default worth reading: none for required options,
    flags and unset (None) defaults, none where the help text already says it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if ("default" in text or action.required or default in (None, False, argparse.SUPPRESS)
                or not action.option_strings or action.nargs == 0):
            return text
        return f"{text} (default: %(default)s)"


TAG_HELP = ("a tag KEY=VALUE set on the runs (repeatable; beside a spec's tags:); keys of MLflow's or auxrl's own "
            "tags are refused")


def parse_tags(values: list[str] | None) -> dict[str, str]:
    """``--tag KEY=VALUE`` flags as a dict, each checked as a spec's ``tags:`` are (one line where one is not)."""
    from orchestrator.rules.spec import check_tags

    tags = {}
    for value in values or []:
        key, sep, text = value.partition("=")
        if not sep or not key:
            raise UsageError(f"--tag {value!r}: give KEY=VALUE")
        tags[key.strip()] = text
    try:
        return check_tags(tags, "--tag")
    except ValueError as err:
        raise UsageError(str(err)) from None
