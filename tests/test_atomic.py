"""Atomic output: all or nothing, and ordinary permissions."""

import os
import stat

import pytest

from tmpl.atomic import atomic_output


def test_written_file_has_umask_permissions_not_0600(tmp_path):
    old = os.umask(0o022)
    try:
        with atomic_output(tmp_path / "a.txt") as tmp:
            tmp.write_text("done")
    finally:
        os.umask(old)
    assert (tmp_path / "a.txt").read_text() == "done"
    assert stat.S_IMODE((tmp_path / "a.txt").stat().st_mode) == 0o644


def test_failed_write_keeps_the_previous_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "db.h5"
    target.write_text("previous")
    with pytest.raises(RuntimeError):
        with atomic_output(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted")
    assert target.read_text() == "previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["db.h5"]


def test_stale_temporary_folders_of_dead_writers_are_swept(tmp_path):
    import subprocess
    import sys

    from tmpl import atomic

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    host = atomic.temp_prefix(tmp_path / "rec").split("-")[1]
    stale = tmp_path / f"rec.tmp-{host}-{dead.pid}-abcd"
    (stale / "000001" / "rgb").mkdir(parents=True)
    (stale / "000001" / "rgb" / "000000.png").write_bytes(b"half")
    new = atomic.make_temporary_folder(tmp_path / "rec")
    assert not stale.exists() and new.is_dir() and new.name.startswith(atomic.temp_prefix(tmp_path / "rec"))


def test_a_folder_replaces_an_older_one_in_one_commit(tmp_path):
    from tmpl import atomic

    target = tmp_path / "errors"
    (target / "old").mkdir(parents=True)
    with atomic.atomic_outputs([tmp_path / "scores.json"], folders=[target]) as (scores, folder):
        scores.write_text("{}")
        (folder / "new").mkdir()
        assert not (tmp_path / "scores.json").exists() and (target / "old").is_dir()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["errors", "scores.json"]
    assert [p.name for p in target.iterdir()] == ["new"]
    with pytest.raises(RuntimeError):
        with atomic.atomic_outputs([], folders=[target]) as (folder,):
            (folder / "half").mkdir()
            raise RuntimeError("writer failed")
    assert [p.name for p in target.iterdir()] == ["new"] and sorted(p.name for p in tmp_path.iterdir()) == [
        "errors", "scores.json"]
