"""The command-line frame every entry point of transfusor_agents shares: parse, run, report a user's error.

    def main(argv: list[str] | None = None) -> int:
        parser = argparse.ArgumentParser(prog="python -m agents.X", description=...)
        ...
        return run_command("agents.X", parser, _run, argv, user_errors=(ValueError, OSError))

A user's error (one of ``user_errors``) is one line on stderr, ``agents.X: error: <message>``, and
exit status 2, never a traceback; a :class:`UsageError` is argparse's usage line and message,
also exit 2; a :class:`CommandFailed` is its message on the same line and its own exit status (a
failed write, told with what is left of it). The namespace ``run`` receives carries ``command``,
the command line as a user would retype it (``python -m agents.X ...``), for the run's records.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from collections.abc import Callable, Sequence

# What most entry points report as a user's error: a bad value, a path that is not there.
USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, FileNotFoundError)


class UsageError(ValueError):
    """An option's value refused after parsing: told with the usage line, as argparse tells its own."""


class CommandFailed(Exception):
    """A command that failed after its checks (e.g. a full disk), with the exit status to return.

    :param message: the whole line after ``prog: error: ``
    :param exit_status: the command's exit status (1 for a failed write)
    """

    def __init__(self, message: str, exit_status: int = 1):
        super().__init__(message)
        self.exit_status = exit_status


def command_line(prog: str, argv: Sequence[str] | None) -> str:
    """The command as a user would retype it: ``python -m <prog>`` and its arguments, shell-quoted.

    :param prog: the module run, e.g. ``agents.train``
    :param argv: the arguments (None: this process's own, ``sys.argv[1:]``)
    """
    arguments = sys.argv[1:] if argv is None else list(argv)
    return shlex.join(["python", "-m", prog, *arguments])


def run_command(
    prog: str,
    parser: argparse.ArgumentParser,
    run: Callable[[argparse.Namespace], int],
    argv: Sequence[str] | None = None,
    *,
    user_errors: tuple[type[BaseException], ...] = USER_ERRORS,
) -> int:
    """Parse ``argv`` with ``parser``, run ``run`` on the namespace, and return its exit status.

    :param prog: the module's name in messages and in the recorded command, e.g. ``agents.train``
    :param parser: the entry point's parser (argparse's own errors exit 2 with the usage line)
    :param run: the command: the parsed namespace (with ``command`` added) to an exit status
    :param argv: the arguments (None: ``sys.argv[1:]``)
    :param user_errors: the exceptions reported as a user's error, one line and exit status 2
    :return: ``run``'s exit status, 2 for a user's error, a :class:`CommandFailed`'s own status
    """
    if not isinstance(prog, str) or not prog:
        raise ValueError(f"prog must be a non-empty module name such as 'agents.train', got {prog!r}")
    args = parser.parse_args(None if argv is None else list(argv))
    args.command = command_line(prog, argv)
    try:
        return run(args)
    except UsageError as error:
        parser.error(str(error))  # exits 2 with the usage line, as argparse reports its own checks
    except CommandFailed as error:
        print(f"{prog}: error: {error}", file=sys.stderr)
        return error.exit_status
    except user_errors as error:
        print(f"{prog}: error: {error}", file=sys.stderr)
        return 2
