import json
import os

import pytest

from micro_worker import files


def test_write_json_replaces_atomically_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "result.json"
    files.write_json(path, {"a": 1})
    files.write_json(path, {"a": 2}, indent=1)
    assert json.loads(path.read_text()) == {"a": 2}
    assert os.listdir(tmp_path) == ["result.json"]


def test_a_failed_write_keeps_the_old_file_and_removes_the_temporary(tmp_path):
    path = tmp_path / "record.json"
    files.write_json(path, {"state": "committed"})
    with pytest.raises(TypeError):
        files.write_json(path, {"bad": object()})
    assert json.loads(path.read_text()) == {"state": "committed"}
    assert os.listdir(tmp_path) == ["record.json"]
    with pytest.raises(RuntimeError), files.atomic_path(path) as tmp:
        tmp.write_text("half")
        raise RuntimeError("crash while writing")
    assert json.loads(path.read_text()) == {"state": "committed"}
    assert os.listdir(tmp_path) == ["record.json"]


def test_commit_into_a_missing_folder_fails_loudly(tmp_path):
    with pytest.raises(FileNotFoundError):
        files.write_text(tmp_path / "missing" / "x.txt", "x")
