"""Writing output files so that a failed write (a full disk) leaves no half file behind.

* `atomic_writer(path)`: a temporary file beside `path`, renamed over it when the block ends
  without an exception; on any exception (a full disk included) the temporary file is removed,
  so a failed write neither leaves a torn `path` nor keeps the space it took.
* `write_text_atomic(path, text)`: the same for one string.
* `SpaceReserve(path, size)`: a file of `size` bytes held on the output's filesystem while a
  run writes its log, released just before the run's small summary (metrics.json) is written,
  so that the summary fits even when the log filled the disk.
* `full_disk_says(path, kept)`: a full disk within the block becomes a one-line
  `errors.OutputError` naming the path and what was kept.
"""

import contextlib
import os
import tempfile
from pathlib import Path
from types import TracebackType
from typing import IO, Iterator, Optional, Type, Union

from nerfcbf_drake.errors import OutputError, is_disk_full

PathLike = Union[str, "os.PathLike[str]"]


class atomic_writer:
    """`with atomic_writer(path) as f:` writes a temporary file beside `path` and renames it
    over `path` on success (readers never see half a file); on an exception, removes it."""

    def __init__(self, path: PathLike, mode: str = "w") -> None:
        self.path = Path(path)
        self.mode = mode

    def __enter__(self) -> IO:
        fd, self.tmp = tempfile.mkstemp(
            dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp"
        )
        self.file = os.fdopen(fd, self.mode, newline=None if "b" in self.mode else "")
        return self.file

    def __exit__(
        self,
        kind: Optional[Type[BaseException]],
        value: Optional[BaseException],
        traceback: Optional[TracebackType],
    ) -> None:
        try:
            self.file.close()  # Flushes: on a full disk this is where the write fails.
        except BaseException:
            os.unlink(self.tmp)
            if kind is None:
                raise
            return
        if kind is None:
            try:
                os.chmod(self.tmp, 0o644)
                os.replace(self.tmp, self.path)
            except BaseException:
                os.unlink(self.tmp)
                raise
        else:
            os.unlink(self.tmp)


def write_text_atomic(path: PathLike, text: str) -> Path:
    """Writes `text` to `path` atomically (`atomic_writer`); returns the path."""
    with atomic_writer(path) as f:
        f.write(text)
    return Path(path)


class SpaceReserve:
    """Holds `size` bytes in a hidden file at `path` until `release()` (best effort: on a disk
    already too full to hold it, nothing is reserved)."""

    def __init__(self, path: PathLike, size: int = 8 * 1024) -> None:
        self.path = Path(path)
        try:
            with open(self.path, "wb") as f:
                f.write(b"\0" * size)  # Written, not sparse: the blocks are taken now.
                f.flush()
                os.fsync(f.fileno())
        except OSError:
            self.path.unlink(missing_ok=True)

    def release(self) -> None:
        self.path.unlink(missing_ok=True)


@contextlib.contextmanager
def full_disk_says(path: PathLike, kept: str) -> Iterator[None]:
    """Within: an OSError of a full disk becomes an `OutputError` "no space left on device
    writing `path`; kept `kept`" (one line, for the CLI); other errors pass unchanged."""
    try:
        yield
    except OSError as e:
        if is_disk_full(e):
            raise OutputError(f"no space left on device writing {path}; kept {kept}") from None
        raise
