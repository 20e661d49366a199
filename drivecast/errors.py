"""The command line's one error form and its exit codes, shared by every verb.

A verb raises ``UsageError`` for a user's mistake (exit 2) and ``RunFailed`` for a run that
failed (exit 1); the dispatcher (drivecast/cli.py) prints either as one line,
``drivecast VERB: message``, as it prints argparse's refusals (exit 2), an interrupt (exit 130)
and an unexpected error (exit 1). ``line`` is that form, for a verb that reports a problem and
goes on (``inspect``'s bad records). A leaf: it imports nothing of the project, so every
package may use it.
"""

from __future__ import annotations

import argparse

FAILURE = 1  # the run failed: the environment, the data, or a bug
USAGE = 2  # the user's mistake: a flag, a path, a name
INTERRUPTED = 130  # 128 + SIGINT: Ctrl-C


def line(verb: str | None, message: object) -> str:
    """The one error form: ``drivecast VERB: message`` (``drivecast: message`` with no verb)."""
    return f"drivecast {verb}: {message}" if verb else f"drivecast: {message}"


class CommandError(Exception):
    """A verb's end with one line on stderr and the exit status ``code``."""

    code = FAILURE

    def __init__(self, message: object, code: int | None = None) -> None:
        super().__init__(str(message))
        if code is not None:
            self.code = code


class UsageError(CommandError):
    """A mistake of the command line or of what it names: one line, exit 2."""

    code = USAGE


class RunFailed(CommandError):
    """The run failed (not the user's mistake): one line, exit 1."""

    code = FAILURE


def _integer(text: str, least: int) -> int:
    try:
        value = int(text)
    except ValueError:
        value = None
    if value is None or value < least:
        more = "at least 1" if least == 1 else f"{least} or more"
        raise argparse.ArgumentTypeError(f"must be a whole number, {more}, not {text!r}")
    return value


def positive_int(text: str) -> int:
    """argparse ``type``: a whole number of at least 1."""
    return _integer(text, 1)


def count(text: str) -> int:
    """argparse ``type``: a whole number of 0 or more."""
    return _integer(text, 0)


def _number(text: str, positive: bool) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (value > 0 if positive else value >= 0):  # NaN fails both
        more = "above 0" if positive else "0 or more"
        raise argparse.ArgumentTypeError(f"must be a number {more}, not {text!r}")
    return value


def positive_number(text: str) -> float:
    """argparse ``type``: a number above 0."""
    return _number(text, True)


def non_negative_number(text: str) -> float:
    """argparse ``type``: a number of 0 or more."""
    return _number(text, False)
