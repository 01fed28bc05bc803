"""Interrupted runs: the old database or a complete new one, one line, no temporary file, no process left.

The subprocess tests signal a real `tmpl train` with two workers at seeded random moments; the
in-process tests put the signal exactly where it hurts most (inside the HDF5 write, right after the
rename) by sending it from a wrapped library function.
"""

import filecmp
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from tmpl import atomic, interrupt, templates
from tmpl.templates import load_db, save_db

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")

TRAIN = ["--level", "0", "--distances", "0.3", "--inplane-range", "0", "--no-progress"]
ENV = dict(os.environ, PYTHONPATH=str(__import__("pathlib").Path(__file__).resolve().parents[1] / "src"))


def _stat(pid):
    """(state, ppid, start time) of a process from /proc, or None when it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return fields[0], int(fields[1]), int(fields[19])


def _alive(proc):
    """Whether `proc` = (pid, start time) still runs (the start time tells a reused pid apart)."""
    st = _stat(proc[0])
    return st is not None and st[0] != "Z" and st[2] == proc[1]


def _descendants(pid):
    """Every descendant of `pid`, as (pid, start time)."""
    kids = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            st = _stat(d)
            if st is not None:
                kids.setdefault(st[1], []).append((int(d), st[2]))
    out, todo = [], [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            out.append(c)
            todo.append(c[0])
    return out


def _temporaries(folder):
    return sorted(p.name for p in folder.iterdir() if ".tmp-" in p.name)


@pytest.fixture
def old_db(trained):
    """A database of the part that the interrupted runs cannot reproduce (other sampling: 75 views)."""
    return trained.path


def _signalled_run(part_stl, target, sig, delay_s, group, after_workers=False, train_args=TRAIN):
    """Run `tmpl train` with 2 workers, send `sig` after `delay_s` (counted from when both workers and
    the resource tracker run, if `after_workers`); (rc, stdout, stderr, every descendant seen)."""
    p = subprocess.Popen([sys.executable, "-m", "tmpl", "train", str(part_stl), "-o", str(target), "--workers", "2",
                          *train_args], env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    seen = set()
    t_end = time.monotonic() + delay_s
    while after_workers and len(seen) < 3 and p.poll() is None:
        seen.update(_descendants(p.pid))
        t_end = time.monotonic() + delay_s
        time.sleep(0.01)
    while time.monotonic() < t_end and p.poll() is None:
        seen.update(_descendants(p.pid))
        time.sleep(0.01)
    seen.update(_descendants(p.pid))
    try:
        (os.killpg if group else os.kill)(p.pid, sig)
    except ProcessLookupError:
        pass
    try:
        out, err = p.communicate(timeout=60)  # hangs if a survivor holds the pipes
    except subprocess.TimeoutExpired:
        p.kill()
        for proc in seen:
            if _alive(proc):
                os.kill(proc[0], signal.SIGKILL)
        raise AssertionError(f"{signal.Signals(sig).name}: a process kept the pipes open for 60 s")
    return p.returncode, out, err, seen


def _no_survivors(pids, wait_s=3.0):
    t_end = time.monotonic() + wait_s
    while time.monotonic() < t_end and any(_alive(p) for p in pids):
        time.sleep(0.05)
    left = [p for p in pids if _alive(p)]
    for p in left:
        os.kill(p[0], signal.SIGKILL)
    return left


# Seeded moments across the whole run: start-up (imports), workers starting, rendering, the save.
_RNG = np.random.default_rng(8)
CASES = [(signal.SIGINT, True, round(float(_RNG.uniform(0.1, 4.5)), 2)),
         (signal.SIGINT, True, round(float(_RNG.uniform(0.1, 4.5)), 2)),
         (signal.SIGTERM, False, round(float(_RNG.uniform(0.1, 4.5)), 2)),
         (signal.SIGTERM, True, round(float(_RNG.uniform(0.1, 4.5)), 2))]


@pytest.mark.parametrize("sig, group, delay_s", CASES,
                         ids=[f"{signal.Signals(s).name}-{'group' if g else 'parent'}-{d}s" for s, g, d in CASES])
def test_signal_at_a_random_moment_of_training_with_workers(part_stl, old_db, tmp_path, sig, group, delay_s):
    target = tmp_path / "block.h5"
    shutil.copy(old_db, target)
    rc, out, err, seen = _signalled_run(part_stl, target, sig, delay_s, group)
    assert not _no_survivors(seen), "worker or resource tracker outlived the run"
    assert _temporaries(tmp_path) == []
    if rc == 0:  # the signal came after the new database was in place
        assert out.strip().splitlines()[-1].startswith(f"wrote {target}: 8 templates")
        assert err.strip() == ""
        assert not filecmp.cmp(old_db, target, shallow=False)
        assert len(load_db(target)) == 8
    else:
        assert rc == 128 + sig, (rc, err)
        assert err.strip() == ("tmpl: interrupted" if sig == signal.SIGINT else "tmpl: interrupted by SIGTERM")
        assert filecmp.cmp(old_db, target, shallow=False)


def test_sigkill_leaves_no_process_and_the_next_run_removes_its_temporary(part_stl, trained, tmp_path):
    target = tmp_path / "block.h5"
    # Enough views (~450) that the workers are still rendering 0.5 s after they start, even on an
    # idle machine with warm kernel caches (with TRAIN's 8 views the run could end first).
    busy = ["--level", "2", "--distances", "0.3", "--inplane-range", "30", "--no-progress"]
    rc, out, err, seen = _signalled_run(part_stl, target, signal.SIGKILL, 0.5, False, after_workers=True,
                                        train_args=busy)
    assert rc == -signal.SIGKILL and len(seen) >= 3  # two workers and the resource tracker
    assert not _no_survivors(seen), "worker or resource tracker outlived its SIGKILLed parent"
    # What SIGKILL leaves when it strikes during the save: a temporary file of a writer that is gone.
    code = ("import os, sys; from tmpl.atomic import atomic_output\n"
            "with atomic_output(sys.argv[1]) as tmp:\n    tmp.write_bytes(b'half'); os.kill(os.getpid(), 9)")
    assert subprocess.run([sys.executable, "-c", code, str(target)], env=ENV).returncode == -signal.SIGKILL
    stale = _temporaries(tmp_path)
    assert len(stale) == 1 and stale[0].startswith("block.h5.tmp-")
    save_db(trained.db, target)  # the next run's save
    assert _temporaries(tmp_path) == []
    assert len(load_db(target)) == len(trained.db)


def test_only_temporaries_of_dead_writers_on_this_host_are_removed(tmp_path):
    target = tmp_path / "db.h5"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        host = atomic.temp_prefix(target).split("-")[1]
        names = {"dead": f"db.h5.tmp-{host}-{dead.pid}-abcd1234", "live": f"db.h5.tmp-{host}-{live.pid}-abcd1234",
                 "other_host": f"db.h5.tmp-elsewhere-{dead.pid}-abcd1234", "other_target": f"x.h5.tmp-{host}-{dead.pid}-a",
                 "no_pid": "db.h5.tmp-abcd1234"}
        for n in names.values():
            (tmp_path / n).write_text("x")
        with atomic.atomic_output(target) as tmp:
            tmp.write_text("new")
        left = set(p.name for p in tmp_path.iterdir())
    finally:
        live.kill()
        live.wait()
    assert target.read_text() == "new"
    assert left == {"db.h5"} | {names[k] for k in ("live", "other_host", "other_target", "no_pid")}


def test_temporary_name_carries_host_and_pid(tmp_path):
    with atomic.atomic_output(tmp_path / "a.json") as tmp:
        assert tmp.name.startswith(f"a.json.tmp-{atomic.temp_prefix('a.json').split('-')[1]}-{os.getpid()}-")
        tmp.write_text("{}")


# --- in-process: the signal exactly where it hurts ---------------------------------------------------

@pytest.fixture
def handlers():
    """The CLI's signal handling, for one test."""
    interrupt.uninstall()
    interrupt.install()
    yield
    interrupt.uninstall()


def _sigint():
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(0.01)  # the Python-level handler runs at the next bytecode


@pytest.fixture
def db_on_disk(trained, tmp_path):
    target = tmp_path / "block.h5"
    shutil.copy(trained.path, target)
    return trained.db, target, target.read_bytes()


def test_signal_while_the_database_is_written_keeps_the_old_one(handlers, db_on_disk, monkeypatch):
    db, target, old = db_on_disk
    real_write = templates._write
    seen = []

    def write_then_signal(f, d):
        _sigint()
        seen.append("after signal")  # the write goes on: h5py's clean-up is not cut short
        real_write(f, d)

    monkeypatch.setattr(templates, "_write", write_then_signal)
    with pytest.raises(interrupt.Interrupted) as e:
        save_db(db, target)
    assert e.value.exit_status == 130 and seen == ["after signal"]
    assert target.read_bytes() == old
    assert _temporaries(target.parent) == []


def test_signal_right_after_the_rename_lets_the_run_succeed(handlers, db_on_disk, monkeypatch):
    db, target, old = db_on_disk
    real_replace = os.replace

    def replace_then_signal(a, b):
        real_replace(a, b)
        _sigint()

    monkeypatch.setattr(os, "replace", replace_then_signal)
    db.meta["created"] = "2000-01-01T00:00:00+00:00"
    assert save_db(db, target) == target  # no exception: the new database is in place, the run is done
    assert target.read_bytes() != old and len(load_db(target)) == len(db)
    assert _temporaries(target.parent) == []
    interrupt.check()  # committed: the recorded signal no longer interrupts


def test_signal_before_the_rename_wins(handlers, db_on_disk):
    db, target, old = db_on_disk
    with pytest.raises(interrupt.Interrupted):
        with atomic.atomic_output(target) as tmp, interrupt.deferred():
            shutil.copy(db.path, tmp)
            _sigint()  # held back by deferred(), raised on leaving it, before any rename
    assert target.read_bytes() == old
    assert _temporaries(target.parent) == []


def test_library_mode_turns_a_signal_during_the_write_into_keyboardinterrupt(db_on_disk, monkeypatch):
    interrupt.uninstall()
    db, target, old = db_on_disk
    real_write = templates._write
    monkeypatch.setattr(templates, "_write", lambda f, d: (_sigint(), real_write(f, d)))
    with pytest.raises(KeyboardInterrupt):
        save_db(db, target)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert target.read_bytes() == old
    assert _temporaries(target.parent) == []


def test_ctrl_c_swallowed_by_a_dependency_still_stops_training(handlers, part_stl, small_config, tmp_path,
                                                                monkeypatch):
    from tmpl import train as train_module

    rendered = []
    monkeypatch.setattr(train_module, "_run_pool", lambda *a: rendered.append(1))
    try:  # what trimesh does around its optional imports
        _sigint()
    except BaseException:
        pass
    with pytest.raises(interrupt.Interrupted):
        train_module.train(part_stl, small_config, tmp_path / "db.h5", workers=1)
    assert rendered == []  # stopped before rendering
    assert not (tmp_path / "db.h5").exists() and _temporaries(tmp_path) == []


_SWALLOWING_LOAD = """
import os, signal, sys, time
import tmpl.train
from tmpl.errors import InputError

def load_part(path, units):  # as trimesh: the Ctrl-C lands in an import that catches BaseException ...
    try:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)
    except BaseException:
        pass
    raise {exc}  # ... and the half-imported module fails later

tmpl.train.load_part = load_part
from tmpl.cli import main
sys.argv = ["tmpl", "train", sys.argv[1], "-o", sys.argv[2], "--workers", "1", "--no-progress"]
main()
"""


@pytest.mark.parametrize("exc", ["TypeError('unsupported operand type(s) for |: ExceptionWrapper and NoneType')",
                                 "InputError(f'{path}: cannot parse mesh (TypeError)')"], ids=["traceback", "input error"])
def test_an_error_caused_by_a_swallowed_ctrl_c_is_reported_as_the_interrupt(part_stl, tmp_path, exc):
    res = subprocess.run([sys.executable, "-c", _SWALLOWING_LOAD.format(exc=exc), str(part_stl), str(tmp_path / "db.h5")],
                         env=ENV, capture_output=True, text=True)
    assert (res.returncode, res.stderr) == (130, "tmpl: interrupted\n")


_FINALIZER = """
import os, signal, sys, time
from tmpl import interrupt
interrupt.install()
if sys.argv[1] == "default-hook":
    sys.unraisablehook = sys.__unraisablehook__
class Finalized:
    def __del__(self):
        if sys.argv[2] == "signal":
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(2000):  # the handler runs here, inside the finalizer
                time.sleep(0.001)
        else:
            raise ValueError("a bug in a finalizer")
obj = Finalized()
del obj
try:
    interrupt.check()
except interrupt.Interrupted as e:
    print(e.message, file=sys.stderr)
    sys.exit(e.exit_status)
print("went on")
"""


@pytest.mark.parametrize("hook", ["tmpl", "default-hook"])
def test_a_signal_swallowed_by_a_finalizer_ends_the_run_with_its_one_line(hook):
    r = subprocess.run([sys.executable, "-c", _FINALIZER, hook, "signal"], env=ENV, capture_output=True, text=True)
    assert r.returncode == 128 + signal.SIGTERM, r.stderr
    lines = r.stderr.strip().splitlines()
    assert lines[-1] == "tmpl: interrupted by SIGTERM"
    if hook == "tmpl":
        assert lines == ["tmpl: interrupted by SIGTERM"], r.stderr
    else:  # without tmpl's hook Python reports the swallowed copy: the case the hook is for
        assert "Exception ignored" in r.stderr


def test_other_exceptions_in_finalizers_are_still_reported():
    r = subprocess.run([sys.executable, "-c", _FINALIZER, "tmpl", "bug"], env=ENV, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == "went on"
    assert "Exception ignored" in r.stderr and "a bug in a finalizer" in r.stderr
