"""The shared file mechanics: atomic writes, installing a folder's files, ownership markers."""

import json

import pytest

from robobert.files import (FolderBusyError, FolderLock, atomic_write_json, is_owned, mark_owned,
                            move_files_into)


def test_atomic_write_replaces_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "sub" / "a.json"
    atomic_write_json(path, {"x": 1})
    atomic_write_json(path, {"x": 2})
    assert json.loads(path.read_text()) == {"x": 2} and [p.name for p in path.parent.iterdir()] == ["a.json"]


def test_move_files_into_keeps_what_the_source_lacks(tmp_path):
    src, dst = tmp_path / "src", tmp_path / "dst"
    (src / "nested").mkdir(parents=True)
    (src / "model.safetensors").write_text("new")
    (src / "nested" / "x.json").write_text("n")
    (dst / "eval-playtable-D").mkdir(parents=True)
    (dst / "eval-playtable-D" / "results.json").write_text("keep")
    (dst / "model.safetensors").write_text("old")
    assert move_files_into(src, dst) == ["model.safetensors", "nested/x.json"]
    assert (dst / "model.safetensors").read_text() == "new" and (dst / "nested" / "x.json").read_text() == "n"
    assert (dst / "eval-playtable-D" / "results.json").read_text() == "keep" and not src.exists()


def test_markers_name_their_kind(tmp_path):
    mark_owned(tmp_path, "convert-partial")
    assert is_owned(tmp_path, "convert-partial") and not is_owned(tmp_path, "training-run")
    (tmp_path / ".robobert").write_text("not json")
    assert not is_owned(tmp_path, "convert-partial")


def test_a_lock_is_exclusive_until_released(tmp_path):
    first = FolderLock(tmp_path, "training").acquire()
    with pytest.raises(FolderBusyError, match="in use by another training process"):
        FolderLock(tmp_path, "training").acquire()
    first.release()
    with FolderLock(tmp_path, "training"):
        pass


def test_install_folder_replaces_whole_or_keeps_others(tmp_path):
    from robobert.files import copy_folder, install_folder, staging_folder, writing_folder

    dest = tmp_path / "policy"
    (dest / "eval-D").mkdir(parents=True)
    (dest / "eval-D" / "results.json").write_text("keep")
    (dest / "model.safetensors").write_text("old")
    with writing_folder(dest, keep_others=True) as tmp:
        assert tmp.name == ".tmp-policy" and not any(tmp.iterdir())
        (tmp / "model.safetensors").write_text("new")
    assert (dest / "model.safetensors").read_text() == "new" and (dest / "eval-D" / "results.json").read_text() == "keep"
    copy_folder(dest, tmp_path / "copy")
    assert (tmp_path / "copy" / "eval-D" / "results.json").read_text() == "keep"
    staged = staging_folder(dest)
    (staged / "config.json").write_text("{}")
    install_folder(staged, dest)  # whole: what the new folder lacks is gone
    assert sorted(p.name for p in dest.iterdir()) == ["config.json"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["copy", "policy"]  # no temporary or old folder left


def test_writing_folder_leaves_the_destination_alone_on_error(tmp_path):
    from robobert.files import staging_folder, writing_folder

    dest = tmp_path / "run"
    dest.mkdir()
    (dest / "a.txt").write_text("old")
    with pytest.raises(RuntimeError):
        with writing_folder(dest) as tmp:
            (tmp / "a.txt").write_text("half")
            raise RuntimeError("killed")
    assert (dest / "a.txt").read_text() == "old"
    assert not any(staging_folder(dest).iterdir())  # the left-over is cleared before the next write


def test_finished_run_finds_a_training_folder_and_a_quickstart_folder(tmp_path):
    """A ``robobert train`` folder and a quickstart folder both give their run config and final policy;
    a bare policy folder, or a run whose policy is not written yet, is not a finished run."""
    from robobert.files import RUN_CONFIG, finished_run

    train = tmp_path / "train_run"
    (train / "policy").mkdir(parents=True)
    (train / RUN_CONFIG).write_text("{}")
    assert finished_run(train) == (train / RUN_CONFIG, train / "policy")

    quick = tmp_path / "quick"
    (quick / "train").mkdir(parents=True)
    (quick / "train" / RUN_CONFIG).write_text("{}")
    assert finished_run(quick) is None  # training not finished: no final policy
    (quick / "policy").mkdir()
    assert finished_run(str(quick)) == (quick / "train" / RUN_CONFIG, quick / "policy")

    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "config.json").write_text("{}")
    assert finished_run(bare) is None
