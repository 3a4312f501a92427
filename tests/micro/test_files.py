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


PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(2, 2))
    ax.plot([0, 1], [0, 1])
    return plt, fig


def test_save_figure_writes_a_png_atomically(tmp_path):
    plt, fig = _figure()
    try:
        path = files.save_figure(fig, tmp_path / "curve.png", dpi=50)
        assert path == tmp_path / "curve.png"
        # no suffix: PNG, with ".png" appended as savefig does
        assert files.save_figure(fig, tmp_path / "plain") == tmp_path / "plain.png"
    finally:
        plt.close(fig)
    for name in ("curve.png", "plain.png"):
        assert (tmp_path / name).read_bytes()[:8] == PNG_MAGIC
    assert sorted(os.listdir(tmp_path)) == ["curve.png", "plain.png"]


def test_save_figure_bytes_are_those_of_savefig(tmp_path):
    plt, fig = _figure()
    try:
        fig.savefig(tmp_path / "direct.png", dpi=50)
        files.save_figure(fig, tmp_path / "atomic.png", dpi=50)
    finally:
        plt.close(fig)
    assert (tmp_path / "atomic.png").read_bytes() == (tmp_path / "direct.png").read_bytes()


def test_a_failing_savefig_keeps_the_old_figure(tmp_path):
    plt, fig = _figure()
    path = tmp_path / "curve.png"
    try:
        files.save_figure(fig, path)
        old = path.read_bytes()

        def broken_savefig(fname, **kwargs):
            with open(fname, "wb") as fh:
                fh.write(b"half a figure")
            raise RuntimeError("renderer failed")

        fig.savefig = broken_savefig
        with pytest.raises(RuntimeError, match="renderer failed"):
            files.save_figure(fig, path)
    finally:
        plt.close(fig)
    assert path.read_bytes() == old
    assert os.listdir(tmp_path) == ["curve.png"]
