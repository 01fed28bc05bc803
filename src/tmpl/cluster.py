"""Executors: where independent work runs -- local worker processes (default) or Ray (optional extra).

Training chunks of views, detecting the images of a dataset, scoring them, detecting the cameras of
a tracking step: each is the same shape of work.  A :class:`Task` is a setup, a work function and a
context; ``setup(context) -> state`` runs once per worker process (a renderer for a part's mesh, a
Detector holding the databases), ``work(state, item) -> result`` once per item.  The context goes to
the workers once per task, never per item:

- :class:`LocalExecutor` -- today's process pool: spawned workers (a fresh interpreter each, so no
  OpenGL state is shared) that get the context in their start-up and are tied to this process
  (:func:`tmpl.interrupt.tie_to_parent`: they die with it, even by SIGKILL, and leave Ctrl-C to it).
  One worker runs the items here, in this process.
- :class:`RayExecutor` -- Ray tasks: the context is put in Ray's object store once
  (``ray.put``), each worker process sets its state up on its first item of the task and keeps it
  for the next (a later task replaces it); ``ray.init()`` starts a local instance, ``address``
  joins a cluster.  A worker that dies mid-item is replaced and the item retried by Ray
  (``max_retries``); the result is the same, as every item is independent.  Ray is imported here
  and nowhere else, only when this executor is made.

Both return results in item order, so a run's output does not depend on the executor nor on the
number of workers.  Functions given to an executor must be importable module-level functions (they
are pickled by reference); with Ray on a cluster, tmpl must be installed on every node and the files
items name (a dataset's images) must be at the same path there.

Close an executor (``with`` or :meth:`close`) when done: the local workers are stopped, a Ray
instance started here is shut down (its raylet and workers with it).
"""

from __future__ import annotations

import os
import pickle
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing import get_context
from typing import Any, Callable

from . import interrupt
from .errors import InputError

__all__ = ["Task", "LocalExecutor", "RayExecutor", "DetectorPool", "make_executor", "check_executor", "detector_setup", "default_workers", "EXECUTORS",
           "RAY_MISSING"]

EXECUTORS = ("local", "ray")
RAY_MISSING = "--executor ray: Ray is not installed (pip install 'tmpl[cluster]', or pip install ray)"


@dataclass(eq=False)
class Task:
    """Work that shares one context across many items.

    Attributes
    ----------
    setup : callable
        ``setup(context) -> state``, once per worker process (module-level, importable).
    work : callable
        ``work(state, item) -> result``, once per item (module-level, importable).
    context : object
        Picklable; sent to each worker once.
    """

    setup: Callable
    work: Callable
    context: Any


def default_workers():
    """The cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def check_executor(name, address=None):
    """Refuse, before any work, an unknown executor, ``address`` without Ray, or Ray not installed
    (one line naming what to install)."""
    if name not in EXECUTORS:
        raise InputError(f"--executor: expected one of {', '.join(EXECUTORS)}, got {name!r}")
    if name != "ray":
        if address is not None:
            raise InputError("--address: only with --executor ray")
        return
    try:
        import ray  # noqa: F401
    except ImportError:
        raise InputError(RAY_MISSING) from None


def make_executor(name="local", workers=None, address=None):
    """The executor called `name` ('local' or 'ray'); InputError (one line) when Ray is missing.

    Parameters
    ----------
    name : {'local', 'ray'}
    workers : int, optional
        Local: worker processes (default all cores; 1 runs here).  Ray: CPUs of a local instance
        (default all cores; ignored with `address`).
    address : str, optional
        Ray only: the cluster to join (``ray://host:10001``, ``host:6379`` or ``auto``).
    """
    check_executor(name, address)
    return LocalExecutor(workers) if name == "local" else RayExecutor(address, workers)


class _Executor:
    """What both executors share: ``with`` closes them; :meth:`map_many` runs batches in order."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def map_many(self, batches, on_result=None):
        """Run batches of items, each with its own task; yield ``(tag, results)`` per batch, in order.

        Parameters
        ----------
        batches : iterable of (tag, Task or None, items)
            Consumed lazily (a catalogue plans each part when its turn comes).  A batch whose task
            is None carries an exception as its items (a part that could not be planned): it is
            yielded as it is, in its place.
        on_result : callable, optional
            Called with every item's result as it comes.

        Yields
        ------
        tag, list or Exception
            The batch's results in item order, or the exception that failed it (the other batches
            still run).  Interrupts (BaseException) are raised.
        """
        for tag, task, items in batches:
            if task is None:
                yield tag, items
                continue
            try:
                res = self.map(task, items, on_result)
            except Exception as e:  # noqa: BLE001 - this batch failed; the others go on
                interrupt.check()  # unless an interrupt is what failed it
                res = e
            yield tag, res


def _close_state(state):
    close = getattr(state, "close", None)
    if callable(close):
        close()


def single_threaded():
    """One thread per worker for OpenCV and numba: the parallelism comes from the workers."""
    import cv2

    from ._numba import numba

    cv2.setNumThreads(1)
    numba.set_num_threads(1)


# --- local processes -----------------------------------------------------------------------------

_LOCAL = {}  # in a pool worker: its task's state


def _init_spawned(parent_pid, payload):
    """A pool worker's start: tie it to its parent before the slow imports that unpickling the task
    brings (trimesh, OpenCV, numba), then set the task's state up."""
    interrupt.tie_to_parent(parent_pid)
    single_threaded()
    setup, context = pickle.loads(payload)
    try:
        _LOCAL["state"] = setup(context)
    except InputError as e:  # raised from the first item instead: the parent's one line, not a broken pool
        _LOCAL["error"] = e


def _call_local(work, item):
    if "error" in _LOCAL:
        raise _LOCAL["error"]
    return work(_LOCAL["state"], item)


class LocalExecutor(_Executor):
    """Worker processes on this machine (:mod:`concurrent.futures`), or this process alone.

    Parameters
    ----------
    workers : int, optional
        Processes (default: the cores this process may use); 1 runs every item here.

    The pool of one task is kept for the next :meth:`map` of the same task (a tracker's steps) and
    replaced when another task comes.  An exception (an interrupt) kills the workers at once: their
    work is stateless, there is nothing to wait for.
    """

    name = "local"

    def __init__(self, workers=None):
        self.workers = default_workers() if workers is None else max(1, int(workers))
        self._task = self._pool = self._state = None

    def map(self, task, items, on_result=None):
        """``[task.work(state, item) for item in items]``, in item order, in parallel.

        Parameters
        ----------
        task : Task
        items : sequence
        on_result : callable, optional
            Called with each result as it comes, in item order (a progress bar).
        """
        items = list(items)
        on_result = on_result or (lambda r: None)
        if self.workers == 1:
            state = self._inline_state(task)
            out = []
            for it in items:
                out.append(task.work(state, it))
                on_result(out[-1])
            return out
        pool = self._pool_for(task)
        out = []
        try:
            with interrupt.blocked():  # workers start with SIGINT/SIGTERM blocked, until tied to us
                results = pool.map(_call_local, [task.work] * len(items), items)
            for r in results:
                out.append(r)
                on_result(r)
        except BrokenProcessPool:
            self._drop_pool(kill=True)
            interrupt.check()  # a SIGTERM sent to the whole group killed the workers too
            raise
        except BaseException:
            self._drop_pool(kill=True)
            raise
        return out

    def _inline_state(self, task):
        if self._task is not task:
            self.close()
            self._task, self._state = task, task.setup(task.context)
        return self._state

    def _pool_for(self, task):
        if self._task is not task or self._pool is None:
            self.close()
            payload = pickle.dumps((task.setup, task.context))
            self._pool = ProcessPoolExecutor(self.workers, mp_context=get_context("spawn"),
                                             initializer=_init_spawned, initargs=(os.getpid(), payload))
            self._task = task
        return self._pool

    def _drop_pool(self, kill):
        pool, self._pool, self._task = self._pool, None, None
        if pool is None:
            return
        with interrupt.deferred():  # a second Ctrl-C must not cut the shutdown short
            if kill:
                for p in list((getattr(pool, "_processes", None) or {}).values()):  # CPython keeps them there
                    p.kill()
            pool.shutdown(wait=True, cancel_futures=True)

    def close(self):
        """Stop the workers (or close this process's state)."""
        state, self._state = self._state, None
        if state is not None:
            self._task = None
            _close_state(state)
        self._drop_pool(kill=False)


# --- Ray ------------------------------------------------------------------------------------------

_RAY = {}  # in a Ray worker: the key of the task whose state it holds, and that state


def _call_ray(setup, work, context_ref, item):
    """A Ray task: the worker's state for this context (set up on its first item), then the work.

    `context_ref` comes wrapped in a list so that Ray does not fetch it for every item."""
    import ray

    key = context_ref[0].hex()
    if _RAY.get("key") != key:
        old = _RAY.pop("state", None)
        _RAY.pop("key", None)
        if old is not None:
            _close_state(old)
        single_threaded()
        _RAY["state"] = setup(ray.get(context_ref[0]))
        _RAY["key"] = key
    return work(_RAY["state"], item)


class RayExecutor(_Executor):
    """Ray tasks on a local instance or a cluster.

    Parameters
    ----------
    address : str, optional
        The cluster to join; None starts a local instance (``ray.init()``, no dashboard), shut down
        by :meth:`close`.
    num_cpus : int, optional
        CPUs of a local instance (default: the cores this process may use).
    max_retries : int
        Times Ray reruns an item whose worker died.

    Raises
    ------
    InputError
        Ray is not installed (one line naming what to install), or the cluster cannot be reached.
    """

    name = "ray"

    def __init__(self, address=None, num_cpus=None, max_retries=3):
        try:
            import ray
        except ImportError:
            raise InputError(RAY_MISSING) from None
        self._ray = ray
        self.max_retries = int(max_retries)
        self._refs = {}  # id(task) -> (task, ObjectRef of its context)
        self._owns = not ray.is_initialized()
        if self._owns:
            kw = {"address": address} if address else {"num_cpus": num_cpus or default_workers()}
            try:
                with interrupt.deferred():  # a Ctrl-C while Ray starts waits for it: a half-started
                    ray.init(include_dashboard=False, log_to_driver=False,  # instance leaves processes
                             configure_logging=False, **kw)
            except (ConnectionError, RuntimeError, ValueError) as e:
                ray.shutdown()
                raise InputError(f"--address {address}: cannot join the Ray cluster ({e})") from None
            except BaseException:
                with interrupt.deferred():
                    ray.shutdown()
                raise
        self._remote = ray.remote(_call_ray)

    @property
    def workers(self):
        """CPUs of the cluster."""
        return int(self._ray.cluster_resources().get("CPU", 1))

    def _context(self, task):
        got = self._refs.get(id(task))
        if got is None or got[0] is not task:
            with interrupt.deferred():
                got = self._refs[id(task)] = (task, self._ray.put(task.context))
        return got[1]

    def submit(self, task, item):
        """Start one item; an ObjectRef to its result."""
        ref = self._context(task)
        with interrupt.deferred():  # a signal raised inside Ray's Cython calls would be a SystemError
            return self._remote.options(max_retries=self.max_retries).remote(task.setup, task.work, [ref], item)

    def map(self, task, items, on_result=None):
        """Like :meth:`LocalExecutor.map`: results in item order, `on_result` called in that order."""
        refs = [self.submit(task, it) for it in items]
        out = []
        try:
            for r in refs:
                out.append(self._get(r))
                if on_result:
                    on_result(out[-1])
        except BaseException:
            self.cancel(refs)
            raise
        return out

    def _get(self, ref):
        """``ray.get`` that a signal interrupts (it waits in short steps) and that raises the task's
        own exception (an InputError from a worker stays one)."""
        ray = self._ray
        while True:
            with interrupt.deferred():  # the signal is raised on leaving, not inside Ray's Cython code
                ready, _ = ray.wait([ref], timeout=0.2)
            if ready:
                try:
                    with interrupt.deferred():
                        return ray.get(ref)
                except ray.exceptions.RayTaskError as e:
                    if isinstance(getattr(e, "cause", None), InputError):
                        raise InputError(str(e.cause)) from None
                    raise

    def map_many(self, batches, on_result=None, lookahead=2):
        """As :meth:`_Executor.map_many`, with the items of the next batches already submitted: at
        least `lookahead` batches, and more while fewer than four items per CPU of the cluster are in
        flight (a big cluster works on many parts at once).  The workers go on while the caller takes
        one batch's results (writes a database)."""
        batches = iter(batches)
        pending = []  # (tag, task, refs or exception)
        enough = 4 * self.workers

        def fill():
            while len(pending) < lookahead or sum(len(p[2]) for p in pending if p[1] is not None) < enough:
                b = next(batches, None)
                if b is None:
                    return
                tag, task, items = b
                pending.append((tag, task, items if task is None else [self.submit(task, it) for it in items]))

        try:
            fill()
            while pending:
                tag, task, refs = pending.pop(0)
                if task is None:
                    res = refs
                else:
                    try:
                        res = []
                        for r in refs:
                            res.append(self._get(r))
                            if on_result:
                                on_result(res[-1])
                    except Exception as e:  # noqa: BLE001 - this batch failed; the others go on
                        interrupt.check()  # unless an interrupt is what failed it
                        self.cancel(refs)
                        res = e
                    self.release(task)
                fill()
                yield tag, res
        except BaseException:
            for _, task, refs in pending:
                if task is not None:
                    self.cancel(refs)
            raise

    def cancel(self, refs):
        """Cancel the items of `refs` that still run (their workers are killed)."""
        with interrupt.deferred():
            for r in refs:
                try:
                    self._ray.cancel(r, force=True)
                except Exception:  # noqa: BLE001 - finished or gone already
                    pass

    def release(self, task):
        """Drop the object-store copy of a finished task's context."""
        self._refs.pop(id(task), None)

    def close(self):
        """Shut down the Ray instance started here (a joined cluster: disconnect); a Ray session the
        caller had started before is left running."""
        self._refs.clear()
        if self._owns:
            with interrupt.deferred():
                self._ray.shutdown()


# --- a Detector on every worker ------------------------------------------------------------------

def detector_setup(context):
    """A worker's Detector: ``context = (list of TemplateDB, DetectParams)``, warmed up (kernels
    loaded) so that every later detection is timed and served like the others."""
    from .detect import Detector

    dbs, params = context
    return Detector(dbs, params).warm_up()


def _detect_request(detector, request):
    image, camera, kw = request
    return detector.detect(image, camera, **kw)


class DetectorPool:
    """A tracker's ``detect_many``: one step's cameras detected in parallel on an executor's workers,
    each holding a copy of `detector` (its databases sent once, not per frame).

    Parameters
    ----------
    executor : LocalExecutor or RayExecutor
    detector : tmpl.detect.Detector
    """

    def __init__(self, executor, detector):
        self.executor = executor
        self.task = Task(detector_setup, _detect_request, ([p.db for p in detector.parts], detector.params))

    def __call__(self, requests):
        """``[detector.detect(image, camera, **kw) for image, camera, kw in requests]``, in parallel."""
        return self.executor.map(self.task, requests)
