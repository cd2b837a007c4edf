"""Pieces every command shares: the one-line usage error, the help formatter, the log."""

from __future__ import annotations

import argparse
import logging

from orchestrator.errors import UserError

log = logging.getLogger("auxrl")


class UsageError(UserError):
    """Bad input: reported as one line, exit status 2, nothing started."""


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
