"""`UserError`: a problem the user caused and can fix (a config value, a file, a path).

Everything a user can get wrong raises a `UserError` whose message is one line naming the file,
key or value and what is wrong with it. Command-line tools print that line as
`error: <message>` and exit with status 2 (`cli_main`; their parsers are `ArgumentParser`s,
whose usage errors read the same); any other exception is a bug and keeps its traceback.

`UserError` subclasses `ValueError`, so code that already catches `ValueError` for bad values
keeps working.
"""

import argparse
import functools
import sys
from collections.abc import Callable
from typing import NoReturn, Optional

# A CLI's entry point: main(argv=None) -> exit status (None: 0).
CliMain = Callable[[Optional[list[str]]], Optional[int]]

USAGE_EXIT_CODE = 2  # Like argparse's usage errors.


class UserError(ValueError):
    """Bad user input: one-line message, no traceback in a CLI."""


def one_line(message: object) -> str:
    """The message on one line (multi-line library messages joined with '; ')."""
    return "; ".join(part.strip() for part in str(message).splitlines() if part.strip())


def cli_main(main: CliMain) -> CliMain:
    """Decorates a CLI's `main(argv=None)`: a `UserError` (or a missing file) becomes
    `error: <one line>` on stderr and exit status 2."""

    @functools.wraps(main)
    def wrapped(argv: Optional[list[str]] = None) -> Optional[int]:
        try:
            return main(argv)
        except (UserError, FileNotFoundError) as e:
            print(f"error: {one_line(e)}", file=sys.stderr, flush=True)
            return USAGE_EXIT_CODE

    return wrapped


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser whose usage errors (an unknown flag, `--batch-size 1.5`, a choice
    not offered) are one `error:` line too, exit status 2, instead of the usage and a line."""

    def error(self, message: str) -> NoReturn:
        print(f"error: {one_line(message)} (--help lists the options)", file=sys.stderr, flush=True)
        sys.exit(USAGE_EXIT_CODE)
