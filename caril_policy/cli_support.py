"""Conventions shared by the ``caril-*`` commands and by our LeRobot configs: how a bad input or a failure
of the system reaches the person at the terminal.

* Each command's ``main()`` parses its arguments and validates everything it can before any work starts
  (a :class:`UsageError` becomes argparse's usage message and exit code 2), then runs and prints.
* The console scripts run ``main()`` under :func:`run_command`: a failure of the system (read-only or full
  disk, a path through a regular file, a missing file, a killed worker: :class:`StoppedError`) or a broken
  file (:class:`BrokenFileError`) ends in
  one sentence naming the path and what to do, exit code 1; ``CARIL_DEBUG=1`` shows the traceback instead.
* ``CarilConfig`` and the ``caril_driving`` env config raise :class:`ConfigError` naming the
  ``--policy.*`` / ``--env.*`` flag, which ``lerobot-train`` and ``lerobot-eval`` print before any work.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import logging
import os
import sys
from collections.abc import Callable, Sequence

from draccus.utils import DecodingError

DEBUG_ENV = "CARIL_DEBUG"


class UsageError(ValueError):
    """Bad command-line input, reported before any work starts."""


class BrokenFileError(ValueError):
    """A file that exists but cannot be used (invalid JSON, missing keys); the message names it and what to do."""


class StoppedError(RuntimeError):
    """A run stopped by something outside the command (a killed worker process); the message says what
    happened and what to do."""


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


def run_command(
    prog: str,
    main: Callable[[list[str] | None], int],
    argv: list[str] | None = None,
    output_flags: Sequence[str] = ("--output",),
) -> int:
    """``main(argv)``; a system failure or broken file ends in one sentence on stderr and exit code 1.

    ``output_flags`` name where the command writes: the path reported when the error carries none (a full
    disk fails a ``write()``, which names no file).
    """
    _FIRST_IMAGE_WRITE_ERROR.seen = False
    logging.getLogger("lerobot.datasets.image_writer").addFilter(_FIRST_IMAGE_WRITE_ERROR)
    try:
        return main(argv)
    except Exception as error:
        problem = describe_failure(error, argv if argv is not None else sys.argv[1:], output_flags)
        if problem is None or os.environ.get(DEBUG_ENV, "") not in ("", "0"):
            raise
        print(f"{prog}: {problem} (set {DEBUG_ENV}=1 to see the traceback)", file=sys.stderr)
        return 1


class _FirstErrorOnly(logging.Filter):
    """Lets only the first error through: LeRobot's image writer logs every image it fails to write and carries
    on, so a full disk would print one line per frame before the one sentence."""

    seen = False

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno < logging.ERROR:
            return True
        first, self.seen = not self.seen, True
        return first


_FIRST_IMAGE_WRITE_ERROR = _FirstErrorOnly()


def describe_failure(error: BaseException, argv: Sequence[str], output_flags: Sequence[str]) -> str | None:
    """One sentence for the first OSError, :class:`BrokenFileError` or :class:`StoppedError` in ``error``'s chain,
    else None."""
    while error is not None and not isinstance(error, OSError | BrokenFileError | StoppedError):
        error = error.__cause__ or error.__context__
    if error is None:
        return None
    # Hugging Face datasets checks the free space itself and raises a bare OSError saying so.
    code = errno.ENOSPC if str(error).startswith("Not enough disk space") else getattr(error, "errno", None)
    if code is None:
        return str(error)
    path = error.filename or next(filter(None, (_flag_value(argv, flag) for flag in output_flags)), None)
    where = str(path) if path is not None else "the output path (" + "/".join(output_flags) + ")"
    if code in (errno.ENOSPC, errno.EDQUOT):
        return f"no space left on the disk of {where}: free some space there or write elsewhere"
    if code == errno.EROFS:
        return f"{where} is on a read-only file system: choose a writable location"
    if code in (errno.EACCES, errno.EPERM):
        return f"permission denied for {where}: fix its permissions or choose another location"
    if code == errno.ENOTDIR:
        return f"{where}: part of this path is a regular file, not a directory; choose another path"
    if code == errno.ENOENT:
        return f"{where} does not exist: check the path"
    return f"{where}: {error.strerror or error}"


def _flag_value(argv: Sequence[str], flag: str) -> str | None:
    for index, arg in enumerate(argv):
        if arg == flag and index + 1 < len(argv):
            return argv[index + 1]
        if arg.startswith(flag + "="):
            return arg.removeprefix(flag + "=")
    return None


def _console_script(prog: str, module: str, output_flags: Sequence[str] = ("--output",)) -> Callable[[], int]:
    def script(argv: list[str] | None = None) -> int:
        return run_command(prog, importlib.import_module(module).main, argv, output_flags=output_flags)

    script.__doc__ = f"The ``{prog}`` console script: ``{module}.main`` under :func:`run_command`."
    return script


# The console scripts of pyproject.toml.
caril_collect = _console_script("caril-collect", "caril_policy.data.collect.cli")
caril_prepare = _console_script("caril-prepare", "caril_policy.data.prepare.cli")
caril_eval = _console_script("caril-eval", "caril_policy.evaluation.cli")
caril_hub = _console_script("caril-hub", "caril_policy.data.hub.cli", ("--output", "--root"))
caril_calibrate = _console_script("caril-calibrate", "caril_policy.evaluation.offline.calibrate", ("--checkpoint",))
caril_dagger = _console_script("caril-dagger", "caril_policy.dagger.cli")
caril_rover_sim = _console_script("caril-rover-sim", "caril_policy.rover.cli", ("--log",))
