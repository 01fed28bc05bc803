"""Legitimate but unusual surroundings: a read-only install run by a user without a writable HOME,
a CAD file whose comments are not UTF-8."""

import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from tmpl._numba import choose_cache_dir

SRC = Path(__file__).resolve().parents[1] / "src"


def test_numba_keeps_its_own_choice_when_it_works(tmp_path):
    assert choose_cache_dir(tmp_path, {"HOME": "/proc/no-such-home"}) is None  # beside the source
    assert choose_cache_dir(Path("/proc/no-such-src"), {"HOME": str(tmp_path)}) is None  # ~/.cache/numba
    assert choose_cache_dir(Path("/proc/no-such-src"), {"NUMBA_CACHE_DIR": "/x", "HOME": "/proc/x"}) is None


def test_numba_gets_a_private_folder_when_neither_source_nor_home_is_writable():
    d = Path(choose_cache_dir(Path("/proc/no-such-src"), {"HOME": "/proc/no-such-home"}))
    st = d.lstat()
    assert stat.S_ISDIR(st.st_mode) and st.st_uid == os.getuid() and stat.S_IMODE(st.st_mode) & 0o077 == 0


def _read_only_run(tmp_path, code):
    """Run `code` with a read-only copy of tmpl's source and an unwritable HOME (a system-wide install
    run by a service user); as root (who may write anywhere) in a mount namespace with a read-only bind."""
    ro = tmp_path / "ro"
    shutil.copytree(SRC, ro / "src", ignore=shutil.ignore_patterns("__pycache__"))
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME")}
    env.update(HOME=str(ro / "home"), PYTHONPATH=str(ro / "src"))
    cmd = [sys.executable, "-c", code]
    if os.geteuid() == 0:
        if shutil.which("unshare") is None:
            pytest.skip("running as root without unshare: cannot make a folder read-only for root")
        probe = subprocess.run(["unshare", "-m", "true"], capture_output=True)
        if probe.returncode != 0:
            pytest.skip(f"running as root, and unshare -m is not permitted here ({probe.stderr.decode().strip()})")
        script = f'mount --bind "{ro}" "{ro}" && mount -o remount,bind,ro "{ro}" && exec "$@"'
        cmd = ["unshare", "-m", "sh", "-c", script, "sh", *cmd]
    else:
        for p in [ro, *ro.rglob("*")]:
            p.chmod(p.stat().st_mode & ~0o222)
    try:
        return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    finally:
        for p in [ro, *ro.rglob("*")]:
            p.chmod(p.stat().st_mode | 0o200)


def test_detection_kernels_load_from_a_read_only_install_with_no_writable_home(tmp_path):
    code = ("import os, tmpl.features, tmpl.match, tmpl.detect\n"  # numba decorates cached kernels on import
            "print(os.environ.get('NUMBA_CACHE_DIR'))")
    res = _read_only_run(tmp_path, code)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "cannot cache function" not in res.stderr
    assert Path(res.stdout.strip()).name == f"tmpl-numba-{os.getuid()}"


def latin1_obj(path):
    from conftest import make_fixture_part

    text = make_fixture_part().export(file_type="obj")
    path.write_bytes(b"# Pi\xe8ce ma\xeetresse \xa9 Soci\xe9t\xe9 (latin-1, not UTF-8)\n" + text.encode())
    return path


def test_obj_with_a_latin1_comment_loads_and_trains(tmp_path):
    from conftest import make_fixture_part

    from tmpl.cad import load_part
    from tmpl.train import TrainConfig, train

    p = latin1_obj(tmp_path / "part.obj")
    with pytest.raises(UnicodeDecodeError):
        p.read_bytes().decode("utf-8")
    part = load_part(p, "mm")
    assert len(part.mesh.faces) == len(make_fixture_part().faces)
    res = train(p, TrainConfig(level=0, distances=(0.3,), inplane_range_deg=0.0), tmp_path / "part.h5", workers=1)
    assert len(res.db) == 8
