"""The one atomic write of files and folders (``prob3d_plugins.common.files``): a writer that raises leaves the old
content and no temporary sibling; a writer that finishes replaces the target whole."""

from __future__ import annotations

import json

import pytest
import torch

from prob3d_plugins.common.files import (
    CheckpointError,
    atomic_file,
    atomic_folder,
    atomic_save,
    atomic_write_json,
    atomic_write_text,
)


def _siblings(path):
    return sorted(p.name for p in path.parent.iterdir() if p.name != path.name)


def test_atomic_file_replaces_only_when_the_writer_finishes(tmp_path):
    path = tmp_path / "out" / "result.json"
    atomic_write_text(path, "old")  # creates the folder
    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_file(path) as tmp:
            tmp.write_text("half of the new cont")
            assert tmp.parent == path.parent and tmp != path
            raise RuntimeError("disk full")
    assert path.read_text() == "old" and _siblings(path) == []
    with atomic_file(path) as tmp:
        tmp.write_text("new")
        assert path.read_text() == "old"  # not visible before the block ends
    assert path.read_text() == "new" and _siblings(path) == []


def test_atomic_file_keeps_the_suffix_for_writers_that_read_it(tmp_path):
    with atomic_file(tmp_path / "video.mp4") as tmp:
        assert tmp.suffix == ".mp4"
        tmp.write_bytes(b"x")
    with atomic_file(tmp_path / "figure", suffix=".png") as tmp:
        assert tmp.suffix == ".png"
        tmp.write_bytes(b"y")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["figure", "video.mp4"]


def test_json_and_torch_writes_are_atomic(tmp_path):
    path = tmp_path / "run.json"
    atomic_write_json(path, {"step": 1})
    with pytest.raises(TypeError):
        atomic_write_json(path, {"step": object()})  # not JSON: nothing is written
    assert json.loads(path.read_text()) == {"step": 1} and _siblings(path) == []
    weights = tmp_path / "latest.pt"
    atomic_save({"w": torch.ones(2)}, weights)

    class Unpicklable:
        def __reduce__(self):
            raise RuntimeError("cannot pickle")

    with pytest.raises(RuntimeError, match="cannot pickle"):
        atomic_save({"w": torch.zeros(2), "bad": Unpicklable()}, weights)
    assert torch.equal(torch.load(weights, weights_only=True)["w"], torch.ones(2))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latest.pt", "run.json"]


def test_atomic_folder_swaps_in_a_complete_folder_or_nothing(tmp_path):
    target = tmp_path / "dataset"
    with atomic_folder(target) as tmp:
        (tmp / "a.txt").write_text("1")
        assert not target.exists()
    assert (target / "a.txt").read_text() == "1"
    with pytest.raises(KeyboardInterrupt):
        with atomic_folder(target) as tmp:
            (tmp / "b.txt").write_text("2")
            raise KeyboardInterrupt
    assert sorted(p.name for p in target.iterdir()) == ["a.txt"] and _siblings(target) == []
    with atomic_folder(target) as tmp:
        (tmp / "c.txt").write_text("3")
    assert sorted(p.name for p in target.iterdir()) == ["c.txt"] and _siblings(target) == []
    # a file of that name is replaced too; a folder that may not be replaced is refused before anything is written
    (tmp_path / "file").write_text("x")
    with atomic_folder(tmp_path / "file") as tmp:
        (tmp / "d.txt").write_text("4")
    assert (tmp_path / "file" / "d.txt").is_file()
    with pytest.raises(CheckpointError, match="not ours"):
        with atomic_folder(target, may_replace=lambda d: (d / "marker").is_file(), refusal="not ours"):
            raise AssertionError("the block must not run")
    assert (target / "c.txt").is_file() and sorted(p.name for p in tmp_path.iterdir()) == ["dataset", "file"]


def test_progress_bar_label_comes_first(capsys):
    from prob3d_plugins.common.progress import progress_bar

    with progress_bar(label="rendering") as bar:
        task = bar.add_task("frames", total=2)
        bar.advance(task, 2)
    out = capsys.readouterr().out
    assert "rendering" in out and out.index("rendering") < out.index("frames") and "2/2" in out


def test_atomic_folder_has_the_permissions_of_a_folder_made_in_place(tmp_path):
    import stat

    with atomic_folder(tmp_path / "atomic") as tmp:
        (tmp / "x").write_text("1")
    (tmp_path / "plain").mkdir()
    mode = [stat.S_IMODE((tmp_path / name).stat().st_mode) for name in ("atomic", "plain")]
    assert mode[0] == mode[1], [oct(m) for m in mode]
