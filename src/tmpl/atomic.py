"""Atomic file output: write to a temporary file beside the target, rename into place when done.

An interrupted or failed write never leaves a half-written file, and never clobbers the previous
one.  Every file tmpl writes goes through :func:`atomic_output`.  The file gets the permissions a
plainly created one would (0666 less the umask), not the owner-only 0600 of a temporary file: a
database trained by one user is read by the cell's detection service running as another.

A temporary file is named ``<name>.tmp-<host>-<pid>-<random>``: the writer's host and process id.
SIGINT and SIGTERM delete it on the way out (:mod:`tmpl.interrupt`); a writer killed with SIGKILL
cannot, so the next write to the same target deletes the temporary files of this host whose process
no longer exists (live writers' files, and other hosts', are left alone).

A command that writes a folder of many files (a recording, an exported BOP scene) stages the whole
folder the same way (:func:`make_temporary_folder`, or the `folders` of :func:`atomic_outputs`) and
renames it into place in the same commit as its other outputs; stale temporary folders are swept
like files.
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import tempfile
from contextlib import contextmanager
from pathlib import Path

from . import interrupt
from .errors import InputError

__all__ = ["atomic_output", "atomic_outputs", "replace_all", "temp_prefix", "remove_stale_temporaries",
           "make_temporary_folder", "remove_temporary", "remove_empty_folders"]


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
    tmp, created, done = None, [], False
    try:
        with interrupt.deferred():  # the temporary file exists only once `finally` will delete it
            tmp = _create_temporary(path, suffix, created)
        yield tmp
        replace_all([(tmp, path)])
        done = True
    finally:
        with interrupt.deferred():
            if tmp is not None:
                remove_temporary(tmp)
            if not done:
                remove_empty_folders(created)


@contextmanager
def atomic_outputs(paths, folders=()):
    """Yield temporary paths beside each of `paths` (and `folders`); on success rename them all in
    one commit.

    The several-file form of :func:`atomic_output`: a failure or an interrupt before the commit
    leaves every target as it was and deletes every temporary file and folder.

    Parameters
    ----------
    paths : list of path-like
        The target files; each temporary file keeps the target's suffix (writers choose formats by it).
    folders : list of path-like
        Target folders: each gets an empty temporary folder to fill; an existing target folder is
        replaced by it at the commit (see :func:`replace_all`).

    Yields
    ------
    list of Path
        The temporary files in the order of `paths`, then the temporary folders in that of `folders`.
    """
    targets = [Path(p) for p in paths] + [Path(p) for p in folders]
    tmps, created, done = [], [], False
    try:
        for i, path in enumerate(targets):
            with interrupt.deferred():
                tmps.append(_create_temporary(path, path.suffix, created) if i < len(paths)
                            else make_temporary_folder(path, created))
        yield list(tmps)
        replace_all(list(zip(tmps, targets)))
        done = True
    finally:
        with interrupt.deferred():
            for tmp in tmps:
                remove_temporary(tmp)
            if not done:
                remove_empty_folders(created)


def replace_all(pairs):
    """Rename each finished temporary file (or folder) onto its target: the commit of a run's outputs.

    A SIGINT/SIGTERM that came before renames nothing (it is raised here); one that comes during
    the renames waits for them, and after them the run has succeeded
    (:func:`tmpl.interrupt.mark_committed`).

    Parameters
    ----------
    pairs : list of (path-like, path-like)
        ``(temporary, target)``; each temporary file gets the permissions of a plainly created one
        (0666 less the umask; 0777 less the umask for a folder).  A temporary folder whose target
        folder exists replaces it: the old folder is renamed aside (a temporary name of this
        process), the new one renamed in, and the old one deleted after the commit.
    """
    mask = _umask()
    old = []
    try:
        with interrupt.deferred(check_first=True):
            for tmp, path in pairs:
                tmp, path = Path(tmp), Path(path)
                is_dir = tmp.is_dir()
                os.chmod(tmp, (0o777 if is_dir else 0o666) & ~mask)
                if is_dir and path.is_dir():
                    aside = path.with_name(temp_prefix(path) + "old")
                    os.replace(path, aside)
                    old.append(aside)
                os.replace(tmp, path)
            interrupt.mark_committed()
    finally:
        for aside in old:
            shutil.rmtree(aside, ignore_errors=True)


def make_temporary_folder(path, created=None):
    """Create an empty temporary folder beside the folder `path` (named as the temporary files are,
    so that a SIGKILLed writer's folder is swept by the next write); returns it.  The folders made
    above it are appended to `created` (deepest first) for :func:`remove_empty_folders`."""
    path = Path(path)
    try:
        _make_parents(path, created)
        remove_stale_temporaries(path)
        return Path(tempfile.mkdtemp(prefix=temp_prefix(path), dir=path.parent))
    except OSError as e:
        raise InputError(f"{path}: cannot write output ({e.strerror or e})") from None


def remove_temporary(tmp):
    """Delete a temporary file or folder if it is still there."""
    tmp = Path(tmp)
    if tmp.is_dir() and not tmp.is_symlink():
        shutil.rmtree(tmp, ignore_errors=True)
    else:
        tmp.unlink(missing_ok=True)


def temp_prefix(path):
    """``<name>.tmp-<host>-<pid>-``: the prefix of this process's temporary files for `path`."""
    return f"{Path(path).name}.tmp-{_host()}-{os.getpid()}-"


def remove_stale_temporaries(path):
    """Delete the temporary files and folders for `path` left by writers of this host that no longer run.

    Returns
    -------
    list of Path
        The files and folders deleted.
    """
    path = Path(path)
    stem = f"{path.name}.tmp-{_host()}-"
    pid_re = re.compile(r"(\d+)-")
    removed = []
    try:
        names = [n for n in os.listdir(path.parent) if n.startswith(stem)]
    except OSError:
        return removed
    for name in names:
        m = pid_re.match(name, len(stem))
        if m and not _running(int(m.group(1))):
            try:
                remove_temporary(path.parent / name)
                removed.append(path.parent / name)
            except OSError:
                pass
    return removed


def remove_empty_folders(folders):
    """Remove each of `folders` (deepest first) that is empty: the folders a failed or interrupted
    write created for its outputs, so that it leaves nothing behind."""
    for d in sorted(folders, key=lambda p: len(Path(p).parts), reverse=True):
        try:
            os.rmdir(d)
        except OSError:  # not empty (another writer's file), or gone
            pass


def _make_parents(path, created=None):
    """``path.parent.mkdir(parents=True)``, appending the folders it makes (deepest first) to `created`."""
    new, folder = [], path.parent
    while not folder.exists() and folder != folder.parent:
        new.append(folder)
        folder = folder.parent
    path.parent.mkdir(parents=True, exist_ok=True)
    if created is not None:
        created.extend(new)


def _create_temporary(path, suffix, created=None):
    try:
        _make_parents(path, created)
        remove_stale_temporaries(path)
        fd, tmp = tempfile.mkstemp(prefix=temp_prefix(path), suffix=suffix, dir=path.parent)
        os.close(fd)
    except OSError as e:
        raise InputError(f"{path}: cannot write output ({e.strerror or e})") from None
    return Path(tmp)


def _running(pid):
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _host():
    """This host's name, reduced to letters, digits and dots (no '-': it separates the fields)."""
    return re.sub(r"[^A-Za-z0-9.]", "_", socket.gethostname()) or "host"


def _umask():
    """The process umask (read by setting and restoring it: there is no getter)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask
