import json

import pytest

from jaxnav.fileio import atomic_write, atomic_write_json, atomic_write_text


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
    assert path.read_text() == "new" and not (tmp_path / "doc.md.tmp").exists()
