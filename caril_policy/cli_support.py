"""Conventions shared by the ``caril-*`` commands: usage errors, help text and the start of ``main()``.

Each command's ``main()`` parses its arguments, validates everything it can before any work starts
(a :class:`UsageError` becomes argparse's usage message and exit code 2), then runs and prints.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence


class UsageError(ValueError):
    """Bad command-line input, reported before any work starts."""


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows ``(default: ...)`` only for real defaults: not for None / False, nor when the help text
    already says what the default is."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.default in (None, False, "", argparse.SUPPRESS) or "default" in text:
            return text
        return super()._get_help_string(action)


def parse_and_validate[Checked](
    parser: argparse.ArgumentParser,
    argv: Sequence[str] | None,
    validate: Callable[[argparse.Namespace], Checked],
) -> tuple[argparse.Namespace, Checked]:
    """``(args, validate(args))``; a :class:`UsageError` from ``validate`` exits via ``parser.error``."""
    args = parser.parse_args(argv)
    try:
        return args, validate(args)
    except UsageError as error:
        parser.error(str(error))
