"""Conventions shared by the ``caril-*`` commands and by our LeRobot configs: how a bad input or a failure
of the system reaches the person at the terminal.

* Each command's ``main()`` parses its arguments and validates everything it can before any work starts
  (a :class:`UsageError` becomes argparse's usage message and exit code 2), then runs and prints.
* ``CarilConfig`` and the ``caril_driving`` env config raise :class:`ConfigError` naming the
  ``--policy.*`` / ``--env.*`` flag, which ``lerobot-train`` and ``lerobot-eval`` print before any work.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence

from draccus.utils import DecodingError


class UsageError(ValueError):
    """Bad command-line input, reported before any work starts."""


class BrokenFileError(ValueError):
    """A file that exists but cannot be used (invalid JSON, missing keys); the message names it and what to do."""


class ConfigError(DecodingError):
    """A bad value in a LeRobot config of ours, raised from its ``__post_init__``; the message names the flag.

    draccus turns a ``ValueError`` raised while it builds a config into "Couldn't instantiate class ... using
    the given arguments", dropping the message, but passes its own ``DecodingError`` through, which LeRobot's
    parser prints as ``error: ...`` (exit code 1). So this is not a ``ValueError``: catch ``ConfigError``.
    """

    def __init__(self, message: str):
        super().__init__((), message)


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
