import json
import os
import signal

import pytest

from jaxnav.fileio import DirectoryBusy, atomic_write, atomic_write_json, atomic_write_text, directory_lock


def test_a_writer_that_dies_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "summary.json"
    atomic_write_json(path, {"success_rate": 0.5})

    def dies(f):
        f.write(b'{"success_rate": 0.')
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(path, dies)
    assert json.loads(path.read_text()) == {"success_rate": 0.5}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


def test_replaces_the_content(tmp_path):
    path = tmp_path / "doc.md"
    atomic_write_text(path, "old")
    atomic_write_text(path, "new")
    assert path.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["doc.md"]


def test_two_writers_of_one_path_do_not_share_a_temporary(tmp_path):
    """A second writer starting while the first is mid-write must not truncate the first's
    temporary: each rename moves a whole file, and the last one wins."""
    path = tmp_path / "run.json"

    def first(f):
        f.write(b'{"writer": ')
        atomic_write_json(path, {"writer": 2})  # a second writer of the same path, meanwhile
        f.write(b"1}")

    atomic_write(path, first)
    assert json.loads(path.read_text()) == {"writer": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.json"]


def test_a_locked_directory_refuses_a_second_process_and_names_the_holder(tmp_path, lock_holder):
    holder = lock_holder(tmp_path / "run")
    with pytest.raises(DirectoryBusy, match=f"in use by another run \\(pid {holder.pid}\\)"):
        with directory_lock(tmp_path / "run"):
            pass


def test_a_killed_holder_leaves_no_stale_lock(tmp_path, lock_holder):
    holder = lock_holder(tmp_path)
    os.kill(holder.pid, signal.SIGKILL)
    holder.wait()
    with directory_lock(tmp_path) as d:
        assert d == tmp_path and (tmp_path / ".lock").read_text() == str(os.getpid())
    with directory_lock(tmp_path):  # released on exit: the same process takes it again
        pass
