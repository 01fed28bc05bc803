"""Atomic file output: write to a temporary file beside the target, rename into place when done.

An interrupted or failed write never leaves a half-written file, and never clobbers the previous
one.  Every file tmpl writes goes through :func:`atomic_output`.  The file gets the permissions a
plainly created one would (0666 less the umask), not the owner-only 0600 of a temporary file: a
database trained by one user is read by the cell's detection service running as another.
"""

from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from pathlib import Path

from .errors import InputError

__all__ = ["atomic_output"]


@contextmanager
def atomic_output(path, suffix=""):
    """Yield a temporary path beside `path`; on success rename it onto `path`, else delete it.

    Parameters
    ----------
    path : path-like
    suffix : str
        Suffix of the temporary file (some writers choose the format from it, e.g. ``.png``).

    Raises
    ------
    InputError
        When the folder cannot be created or written.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".tmp-", suffix=suffix, dir=path.parent)
        os.close(fd)
    except OSError as e:
        raise InputError(f"{path}: cannot write output ({e.strerror or e})") from None
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


def _umask():
    """The process umask (read by setting and restoring it: there is no getter)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask
