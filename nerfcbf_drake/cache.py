"""The cache directory: converted scene files, built NeRF maps, grids.

One environment variable names the cache root, `NERFCBF_CACHE_DIR` (default
`$XDG_CACHE_HOME/nerfcbf_drake`, i.e. `~/.cache/nerfcbf_drake`). The older
`NERFCBF_DRAKE_CACHE` is still read, with a deprecation warning, when the new one is unset.

`cache_dir(sub)` creates and returns a writable subdirectory, or raises a `UserError` naming
the directory and the variable when it cannot (a file in the way, a read-only directory), so a
long build learns before it starts that it could not keep its result.
"""

import logging
import os
import tempfile
from pathlib import Path
from typing import Union

from nerfcbf_drake.errors import UserError

CACHE_ENV = "NERFCBF_CACHE_DIR"
DEPRECATED_CACHE_ENV = "NERFCBF_DRAKE_CACHE"  # Read only when CACHE_ENV is unset.

_log = logging.getLogger(__name__)
_warned: set[str] = set()


def cache_root() -> Path:
    """The cache root directory (not created)."""
    root = os.environ.get(CACHE_ENV)
    if not root and os.environ.get(DEPRECATED_CACHE_ENV):
        root = os.environ[DEPRECATED_CACHE_ENV]
        if root not in _warned:
            _warned.add(root)
            _log.warning("%s is deprecated; set %s instead", DEPRECATED_CACHE_ENV, CACHE_ENV)
    if not root:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        root = os.path.join(base, "nerfcbf_drake")
    return Path(root)


def check_writable(directory: Union[str, Path], what: str = "directory") -> Path:
    """Creates `directory` if needed and proves it writable with a temporary file.

    Raises:
        UserError: a file is in the way, or the directory cannot be created or written.
    """
    directory = Path(directory)
    for parent in [directory, *directory.parents]:
        if parent.exists() and not parent.is_dir():
            if parent == directory:
                raise UserError(f"{what} {directory} exists and is a file, not a directory")
            raise UserError(f"{what} {directory} cannot be created: {parent} is a file")
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=directory):
            pass
    except OSError as e:
        raise UserError(f"{what} {directory} is not writable ({e.strerror or e})") from None
    return directory


def cache_dir(sub: str = "") -> Path:
    """A writable directory under the cache root (created on demand).

    Raises:
        UserError: the directory cannot be created or written; the message names CACHE_ENV.
    """
    path = cache_root() / sub if sub else cache_root()
    try:
        return check_writable(path, "cache directory")
    except UserError as e:
        raise UserError(f"{e}; set {CACHE_ENV} to a writable directory") from None
