"""How a run ends, as an exception and as a CLI's exit status.

* `UserError`: a problem the user caused and can fix (a config value, a file, a path). Its
  message is one line naming the file, key or value and what is wrong with it.
* `OutputError`: an output could not be written (a full disk, a quota); its message names
  the path and what was kept.
* `Interrupted` (a `KeyboardInterrupt`): Ctrl-C, or SIGTERM under `terminate_as_interrupt`
  (then `Terminated`), so a killed run still writes its outputs on the way out.

`cli_main` turns them into one `error:` line (or one line saying what stopped the run) and the
exit status: 0 completed, 1 a fault (`OutputError`; any other exception is a bug and keeps its
traceback, which Python also ends with 1), 2 a user error, 130 interrupted by SIGINT, 143 by
SIGTERM (128 + the signal's number, as a shell reports a process a signal ended).

`UserError` subclasses `ValueError`, so code that already catches `ValueError` for bad values
keeps working.
"""

import contextlib
import errno
import functools
import signal
import sys
import threading
from typing import Callable, Iterator, Optional

EXIT_OK = 0
EXIT_FAULT = 1
USAGE_EXIT_CODE = 2  # Like argparse's usage errors.
EXIT_SIGINT = 128 + signal.SIGINT  # 130
EXIT_SIGTERM = 128 + signal.SIGTERM  # 143
# A write failed because the storage is full, not because of the path.
DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})


class UserError(ValueError):
    """Bad user input: one-line message, no traceback in a CLI."""


class OutputError(Exception):
    """An output could not be written (a full disk, a quota): the message names the path and
    what was kept. A CLI prints it as one `error:` line and exits with status 1."""


class Interrupted(KeyboardInterrupt):
    """The run was stopped by a signal (`signal_name`: SIGINT or SIGTERM); its outputs are
    written before this is raised on."""

    signal_name = "SIGINT"

    @property
    def exit_code(self) -> int:
        return EXIT_SIGTERM if self.signal_name == "SIGTERM" else EXIT_SIGINT


class Terminated(Interrupted):
    """SIGTERM, raised like Ctrl-C's KeyboardInterrupt (see `terminate_as_interrupt`)."""

    signal_name = "SIGTERM"


def interrupt_signal(e: BaseException) -> str:
    """'SIGTERM' or 'SIGINT': the signal that raised the KeyboardInterrupt `e` (a plain one
    comes from Python's own Ctrl-C handler)."""
    return getattr(e, "signal_name", "SIGINT")


def interrupt_exit_code(e: BaseException) -> int:
    """130 for SIGINT, 143 for SIGTERM."""
    return EXIT_SIGTERM if interrupt_signal(e) == "SIGTERM" else EXIT_SIGINT


def raise_terminated(signum: int, frame: object) -> None:
    """The SIGTERM handler of `terminate_as_interrupt`."""
    raise Terminated(f"signal {signum}")


@contextlib.contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM stops the run like Ctrl-C (raises `Terminated`), so a killed
    run still writes its outputs. Only the main thread can install signal handlers; elsewhere
    this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def is_disk_full(e: BaseException) -> bool:
    """`e` says the storage is full (ENOSPC, EDQUOT; pyarrow's errors carry only the text)."""
    if not isinstance(e, OSError):
        return False
    if e.errno in DISK_FULL_ERRNOS:
        return True
    text = str(e)
    return "No space left on device" in text or "Disk quota exceeded" in text


def one_line(message: object) -> str:
    """The message on one line (multi-line library messages joined with '; ')."""
    return "; ".join(part.strip() for part in str(message).splitlines() if part.strip())


def cli_main(main: Callable[[Optional[list]], Optional[int]]) -> Callable:
    """Decorates a CLI's `main(argv=None)`: SIGTERM stops it like Ctrl-C; a `UserError` (or a
    missing file) becomes `error: <one line>` on stderr and exit status 2, an `OutputError` or
    a full disk `error: <one line>` and status 1, an interrupt that `main` did not handle one
    line and status 130 (SIGINT) or 143 (SIGTERM). `main` returning None is status 0."""

    @functools.wraps(main)
    def wrapped(argv: Optional[list] = None) -> int:
        try:
            with terminate_as_interrupt():
                code = main(argv)
            return EXIT_OK if code is None else code
        except (UserError, FileNotFoundError) as e:
            print(f"error: {one_line(e)}", file=sys.stderr, flush=True)
            return USAGE_EXIT_CODE
        except OutputError as e:
            print(f"error: {one_line(e)}", file=sys.stderr, flush=True)
            return EXIT_FAULT
        except OSError as e:
            if not is_disk_full(e):
                raise
            where = f" writing {e.filename}" if e.filename else ""
            print(f"error: no space left on device{where} ({one_line(e)})", file=sys.stderr)
            return EXIT_FAULT
        except KeyboardInterrupt as e:
            print(f"interrupted by {interrupt_signal(e)}", file=sys.stderr, flush=True)
            return interrupt_exit_code(e)

    return wrapped
