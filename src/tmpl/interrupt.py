"""Interruption: SIGINT and SIGTERM stop a run cleanly, never half-way through putting an output in place.

The ``tmpl`` command calls :func:`install` first.  From then on the first SIGINT or SIGTERM raises
:class:`Interrupted` in the main thread, so that every ``finally`` runs (temporary files deleted,
worker processes stopped); later signals are only recorded, so that the clean-up itself cannot be
cut short.  Three more pieces keep that promise where plain exceptions cannot:

- :func:`deferred` holds signals back over a section that must not be cut (writing an HDF5 file,
  renaming outputs into place); a signal that came meanwhile is raised on leaving it.
- :func:`check` raises a signal that was recorded but whose exception got lost: some dependencies
  catch ``BaseException`` around their imports (trimesh wraps every optional import so), which
  would otherwise swallow a Ctrl-C at start-up and let the run go on to the end.
- :func:`mark_committed` is called once the outputs are in place: the run has then succeeded, and a
  signal after it no longer turns it into a failure.

Worker processes call :func:`tie_to_parent` first: they leave SIGINT to the parent (a Ctrl-C reaches
the whole process group) and die with it, even when it is killed with SIGKILL.

Without :func:`install` (tmpl used as a library) signals keep Python's defaults, except inside
:func:`deferred`, which then holds SIGINT back and raises ``KeyboardInterrupt`` on leaving.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from contextlib import contextmanager

__all__ = ["Interrupted", "install", "uninstall", "check", "deferred", "mark_committed", "settle", "blocked",
           "tie_to_parent"]

_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(BaseException):
    """A SIGINT or SIGTERM stopped the run.

    A `BaseException` like `KeyboardInterrupt` (``except Exception`` does not catch it), but not
    one: click turns a KeyboardInterrupt into a silent exit, and the CLI prints one line instead.

    Attributes
    ----------
    signum : int
    exit_status : int
        ``128 + signum``, the shell's convention (130 for SIGINT, 143 for SIGTERM).
    """

    def __init__(self, signum):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)

    @property
    def exit_status(self):
        return 128 + self.signum

    @property
    def message(self):
        """The CLI's one line."""
        by = "" if self.signum == signal.SIGINT else f" by {signal.Signals(self.signum).name}"
        return "tmpl: interrupted" + by


class _State:
    installed = False   # install() was called: signals raise Interrupted
    pending = None      # the first signal received (int) or None
    raised = False      # an Interrupted was raised by the handler already: later signals only record
    depth = 0           # nesting of deferred()
    committed = False   # the run's outputs are in place
    unraisablehook = staticmethod(sys.__unraisablehook__)  # the hook `_unraisable` hands others to


_S = _State()


def install():
    """Make SIGINT and SIGTERM raise `Interrupted` in the main thread (the CLI calls this first).

    A second call keeps what the first recorded.
    """
    if not _S.installed:
        _S.installed, _S.pending, _S.raised, _S.depth, _S.committed = True, None, False, 0, False
    for s in _SIGNALS:
        signal.signal(s, _handler)
    if sys.unraisablehook is not _unraisable:
        _S.unraisablehook, sys.unraisablehook = sys.unraisablehook, _unraisable


def _unraisable(unraisable):
    """Keep quiet about an `Interrupted` that Python had to swallow.

    A signal that arrives while a finalizer runs (a ``__del__``, a weakref callback) raises there,
    and Python prints "Exception ignored in ..." and goes on.  The signal is still pending, so the
    next checkpoint raises it again and the run ends with its one line; the swallowed copy is not
    worth a second one.  Anything else goes to the hook that was there before.
    """
    if isinstance(unraisable.exc_value, Interrupted) and _S.pending is not None:
        return
    _S.unraisablehook(unraisable)


def uninstall():
    """Give SIGINT and SIGTERM back their defaults and forget what was recorded."""
    _S.installed, _S.pending, _S.raised, _S.depth, _S.committed = False, None, False, 0, False
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _handler(signum, frame):
    if _S.pending is None:
        _S.pending = signum
    if not _S.installed:  # library mode, inside deferred(): record only
        return
    if _S.depth or _S.committed or _S.raised:
        return
    _S.raised = True
    raise Interrupted(signum)


def check():
    """Raise the pending interrupt, if one came and the run is not committed (outside `deferred`)."""
    if _S.depth == 0:
        _raise_pending()


def _raise_pending():
    if _S.pending is None or _S.committed:
        return
    if not _S.installed:
        _S.pending = None
        raise KeyboardInterrupt
    _S.raised = True
    raise Interrupted(_S.pending)


def mark_committed():
    """The run's outputs are in place: from now on a signal no longer interrupts it (CLI only)."""
    if _S.installed:
        _S.committed = True
        settle()


def settle():
    """The run's outcome is decided: ignore SIGINT/SIGTERM from now on (CLI only).

    Python restores the default actions while it shuts down, so a signal then would kill the
    process and lose the exit status that was decided.
    """
    if _S.installed and threading.current_thread() is threading.main_thread():
        for s in _SIGNALS:
            signal.signal(s, signal.SIG_IGN)


@contextmanager
def deferred(check_first=False):
    """Hold SIGINT/SIGTERM back inside; raise the one that came, if any, on leaving normally.

    Parameters
    ----------
    check_first : bool
        Raise an interrupt that is already pending before entering (a commit: the interrupt wins
        over a rename that has not started).
    """
    restore = _hold_sigint_in_library_mode() if _S.depth == 0 else None
    if check_first:
        try:
            check()
        except BaseException:
            _restore(restore)
            raise
    _S.depth += 1
    try:
        yield
    except BaseException:
        if _S.depth == 1 and not _S.installed:
            _S.pending = None  # library mode: the exception that is leaving stands for the interrupt
        raise
    finally:
        _S.depth -= 1
        if _S.depth == 0:
            _restore(restore)
    if _S.depth == 0 and not _S.raised:  # a clean-up inside `finally` must not raise a second time
        _raise_pending()


def _hold_sigint_in_library_mode():
    if _S.installed or threading.current_thread() is not threading.main_thread():
        return None
    if signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        return None
    signal.signal(signal.SIGINT, _handler)
    return signal.default_int_handler


def _restore(previous):
    if previous is not None:
        signal.signal(signal.SIGINT, previous)


@contextmanager
def blocked():
    """Block SIGINT/SIGTERM in this thread inside (POSIX).

    Processes started inside inherit the block, so a spawned worker cannot be hit by a Ctrl-C
    before :func:`tie_to_parent` has set its signals up; the parent still gets its signals through
    its other threads, or when the block ends.
    """
    if not hasattr(signal, "pthread_sigmask"):  # pragma: no cover - not POSIX
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, _SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


_PR_SET_PDEATHSIG = 1


def tie_to_parent(parent_pid):
    """Call first in a worker process: die with the parent, leave Ctrl-C to it.

    On Linux the kernel sends SIGKILL when the parent dies (``prctl(PR_SET_PDEATHSIG)``), which
    holds even when the parent is killed with SIGKILL; elsewhere a daemon thread polls the parent's
    pid.  A parent that died before this call is noticed here and the worker exits at once.

    Parameters
    ----------
    parent_pid : int
        ``os.getpid()`` of the parent, taken before it started the worker.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, _SIGNALS)
    if not _set_pdeathsig(signal.SIGKILL):
        threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True, name="tmpl-parent-watch").start()
    if os.getppid() != parent_pid:
        os._exit(1)


def _set_pdeathsig(signum):
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_PDEATHSIG, int(signum), 0, 0, 0) == 0
    except (OSError, AttributeError):  # pragma: no cover - no prctl
        return False


def _watch_parent(parent_pid, interval_s=0.5):  # pragma: no cover - only where prctl is missing
    import time

    while os.getppid() == parent_pid:
        time.sleep(interval_s)
    os._exit(1)
