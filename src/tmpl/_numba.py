"""numba, imported so that ``cache=True`` works wherever tmpl is installed.

numba caches compiled kernels beside the source (``__pycache__``) or, when that folder is not
writable (a system-wide install run by a service user), under ``~/.cache/numba``; with neither
writable it refuses to decorate any cached function, and every command that detects or trains
fails.  Importing numba through this module first points ``NUMBA_CACHE_DIR`` at a private folder of
the user's temporary directory in that case (a user's own choice of ``NUMBA_CACHE_DIR`` stands).
"""

from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path

__all__ = ["numba", "njit", "prange", "choose_cache_dir"]


def _writable_dir(path):
    """True when `path` is (or can be made) a folder this process may create files in."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
        return True
    except OSError:
        return False


def _user_cache(environ):
    """numba's user-wide cache folder (``$XDG_CACHE_HOME/numba`` or ``~/.cache/numba``)."""
    base = environ.get("XDG_CACHE_HOME")
    if not base:
        home = environ.get("HOME")
        if not home:
            try:
                home = Path.home()
            except RuntimeError:  # no HOME and no passwd entry
                return None
        base = Path(home) / ".cache"
    return Path(base) / "numba"


def _private_temp_dir():
    """``<tmp>/tmpl-numba-<uid>``, created 0700; refused if another user owns it or may write in it
    (numba's cache holds pickled code)."""
    path = Path(tempfile.gettempdir()) / f"tmpl-numba-{os.getuid()}"
    try:
        path.mkdir(mode=0o700, exist_ok=True)
        st = path.lstat()
    except OSError:
        return None
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o022:
        return None
    return path


def choose_cache_dir(source_dir=Path(__file__).parent, environ=os.environ):
    """Where numba must cache, when its own choices fail; None when they work.

    Parameters
    ----------
    source_dir : Path
        The folder of the modules with cached kernels (numba tries its ``__pycache__`` first).
    environ : mapping
        Read for ``NUMBA_CACHE_DIR``, ``XDG_CACHE_HOME`` and ``HOME``.

    Returns
    -------
    str or None
        A folder for ``NUMBA_CACHE_DIR``, or None to leave numba's choice alone.
    """
    if environ.get("NUMBA_CACHE_DIR"):
        return None
    if _writable_dir(source_dir / "__pycache__"):
        return None
    user = _user_cache(environ)
    if user is not None and _writable_dir(user):
        return None
    private = _private_temp_dir()
    return str(private if private is not None else tempfile.mkdtemp(prefix="tmpl-numba-"))


_dir = choose_cache_dir()
if _dir is not None:
    os.environ["NUMBA_CACHE_DIR"] = _dir

import numba  # noqa: E402  (after NUMBA_CACHE_DIR is settled: numba reads it on import)
from numba import njit, prange  # noqa: E402

if _dir is not None:
    numba.core.config.reload_config()  # numba was imported before tmpl: let it see the new folder
