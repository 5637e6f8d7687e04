"""How a run ends, as an exception and as a CLI's exit status.

* `UserError`: a problem the user caused and can fix (a config value, a file, a path). Its
  message is one line naming the file, key or value and what is wrong with it.
* `OutputError`: an output could not be written (a full disk, a quota); its message names
  the path and what was kept.
* `Interrupted` (a `KeyboardInterrupt`): Ctrl-C, or SIGTERM (then `Terminated`) or SIGHUP
  under `terminate_as_interrupt`, so a killed run still writes its outputs on the way out.

`cli_main` turns them into one `error:` line (or one line saying what stopped the run) and the
exit status: 0 completed, 1 a fault (`OutputError`; any other exception is a bug and keeps its
traceback, which Python also ends with 1), 2 a user error, 130 interrupted by SIGINT, 143 by
SIGTERM, 129 by SIGHUP (128 + the signal's number, as a shell reports a process a signal
ended).

CLI parsers are `ArgumentParser`s, whose usage errors read as one `error:` line too.

`UserError` subclasses `ValueError`, so code that already catches `ValueError` for bad values
keeps working.
"""

import argparse
import contextlib
import errno
import functools
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from typing import NoReturn, Optional

# A CLI's entry point: main(argv=None) -> exit status (None: 0).
CliMain = Callable[[Optional[list[str]]], Optional[int]]

EXIT_OK = 0
EXIT_FAULT = 1
USAGE_EXIT_CODE = 2  # Like argparse's usage errors.
# A write failed because the storage is full, not because of the path.
DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})


class UserError(ValueError):
    """Bad user input: one-line message, no traceback in a CLI."""


class OutputError(Exception):
    """An output could not be written (a full disk, a quota): the message names the path and
    what was kept. A CLI prints it as one `error:` line and exits with status 1."""


class Interrupted(KeyboardInterrupt):
    """The run was stopped by a signal (`signal_name`: SIGINT, SIGTERM or SIGHUP); its outputs
    are written before this is raised on."""

    signal_name = "SIGINT"

    def __init__(self, message: str = "", signal_name: Optional[str] = None) -> None:
        super().__init__(message)
        if signal_name is not None:
            self.signal_name = signal_name

    @property
    def exit_code(self) -> int:
        return interrupt_exit_code(self)


class Terminated(Interrupted):
    """SIGTERM, raised like Ctrl-C's KeyboardInterrupt (see `terminate_as_interrupt`)."""

    signal_name = "SIGTERM"


def interrupt_signal(e: BaseException) -> str:
    """'SIGINT', 'SIGTERM' or 'SIGHUP': the signal that raised the KeyboardInterrupt `e`. A
    plain KeyboardInterrupt is the last signal `terminate_as_interrupt`'s handler saw (Ray's
    `ray.get` / `ray.wait` turn the handler's `Terminated` into a plain KeyboardInterrupt),
    else Python's own Ctrl-C."""
    name = getattr(e, "signal_name", None)
    if name is not None:
        return name
    if _deferral.last is not None:
        return signal.Signals(_deferral.last).name
    return "SIGINT"


def interrupt_exit_code(e: BaseException) -> int:
    """128 + the signal's number: 130 for SIGINT, 143 for SIGTERM, 129 for SIGHUP."""
    return 128 + int(signal.Signals[interrupt_signal(e)])


class _Deferral:
    """`signals_deferred` blocks open (`depth`) and the signal held meanwhile (`pending`)."""

    depth = 0
    pending: Optional[int] = None
    last: Optional[int] = None  # The last signal the handler raised, for `interrupt_signal`.


_deferral = _Deferral()


def raise_terminated(signum: int, frame: object) -> None:
    """The handler of `terminate_as_interrupt`: raises the signal's `Interrupted` (held
    until the end of a `signals_deferred` block)."""
    if _deferral.depth:
        _deferral.pending = signum
        return
    _deferral.last = signum
    if signum == signal.SIGTERM:
        raise Terminated(f"signal {signum}")
    raise Interrupted(f"signal {signum}", signal.Signals(signum).name)


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """Within: a signal that `terminate_as_interrupt` handles is held and raised when the
    block ends, for code that would swallow the interrupt (trimesh's imports catch
    BaseException, so a Ctrl-C or SIGTERM during them was lost)."""
    _deferral.depth += 1
    try:
        yield
    finally:
        _deferral.depth -= 1
        pending = _deferral.pending
        if not _deferral.depth and pending is not None:
            _deferral.pending = None
            raise_terminated(pending, None)


@contextlib.contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM and SIGHUP (a closed terminal) stop the run like Ctrl-C
    (raise `Interrupted`), so a killed run still writes its outputs; Ctrl-C itself raises
    through the same handler (so `signals_deferred` holds it too). A signal that is ignored
    (`nohup`, a background job's SIGINT) stays ignored. Only the main thread can install
    signal handlers; elsewhere this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {}
    _deferral.last = None
    for signum in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT):
        current = signal.getsignal(signum)
        if current is signal.SIG_IGN or (
            signum == signal.SIGINT and current is not signal.default_int_handler
        ):
            continue
        previous[signum] = signal.signal(signum, raise_terminated)
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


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


def cli_main(main: CliMain) -> Callable[[Optional[list[str]]], int]:
    """Decorates a CLI's `main(argv=None)`: SIGTERM stops it like Ctrl-C; a `UserError` (or a
    missing file) becomes `error: <one line>` on stderr and exit status 2, an `OutputError` or
    a full disk `error: <one line>` and status 1, an interrupt that `main` did not handle one
    line and status 130 (SIGINT), 143 (SIGTERM) or 129 (SIGHUP). `main` returning None is
    status 0."""

    @functools.wraps(main)
    def wrapped(argv: Optional[list[str]] = None) -> int:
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


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser whose usage errors (an unknown flag, `--batch-size 1.5`, a choice
    not offered) are one `error:` line too, exit status 2, instead of the usage and a line."""

    def error(self, message: str) -> NoReturn:
        print(f"error: {one_line(message)} (--help lists the options)", file=sys.stderr, flush=True)
        sys.exit(USAGE_EXIT_CODE)
