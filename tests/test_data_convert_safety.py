"""``convert`` never deletes what it did not write and never returns a store of other data."""

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from robobert.cli import main
from robobert.data import DataError, Store, SyntheticSpec, convert, make_calvin_dataset
from robobert.data.calvin import frame_path

SPEC = SyntheticSpec(n_episodes=2, frames_per_episode=24, window=12, stride=10, static_size=16,
                     gripper_size=12, first_frame=0)


@pytest.fixture
def calvin(tmp_path) -> Path:
    return make_calvin_dataset(tmp_path / "training", SPEC)


class Boom(Exception):
    pass


@pytest.mark.parametrize("value", ["0", "-5"])
def test_non_positive_chunk_frames_is_a_one_line_error(calvin, tmp_path, capsys, value):
    rc = main(["convert", str(calvin), str(tmp_path / "s"), "--chunk-frames", value, "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "--chunk-frames" in err and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "s").exists() and not (tmp_path / "s.partial").exists()


def test_a_changed_frame_file_is_not_answered_with_the_old_store(calvin, tmp_path):
    first = convert(calvin, tmp_path / "s", chunk_frames=8, progress=False, workers=1)
    old_row = np.array(first.array("actions")[3])
    path = frame_path(calvin, 3)
    with np.load(path) as npz:
        arrays = dict(npz)
    arrays["rel_actions"] = arrays["rel_actions"] + 0.5
    np.savez_compressed(path, **arrays)
    with pytest.raises(DataError, match="already exists"):
        convert(calvin, tmp_path / "s", chunk_frames=8, progress=False, workers=1)
    new = convert(calvin, tmp_path / "s", chunk_frames=8, progress=False, workers=1, overwrite=True)
    assert np.allclose(np.asarray(new.array("actions")[3]), old_row + 0.5)


def test_a_users_partial_folder_is_left_alone(calvin, tmp_path, capsys):
    mine = tmp_path / "s.partial"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    rc = main(["convert", str(calvin), str(tmp_path / "s"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "not written by robobert convert" in err and err.count("\n") == 1
    assert (mine / "notes.txt").read_text() == "mine" and not (tmp_path / "s").exists()


def test_own_unfinished_conversion_of_another_plan_starts_over_with_a_note(calvin, tmp_path, capsys):
    def stop(c):
        raise Boom

    with pytest.raises(Boom):
        convert(calvin, tmp_path / "s", chunk_frames=8, progress=False, on_chunk=stop, workers=1)
    assert json.loads((tmp_path / "s.partial" / ".robobert").read_text())["kind"] == "convert-partial"
    store = convert(calvin, tmp_path / "s", chunk_frames=16, progress=True, workers=1)
    assert "starting over" in capsys.readouterr().err
    assert not (store.path / ".robobert").exists() and not (tmp_path / "s.partial").exists()
    Store(store.path, verify=True)


def test_overwrite_says_what_goes_and_keeps_a_users_old_folder(calvin, tmp_path, capsys):
    convert(calvin, tmp_path / "s", progress=False, workers=1)
    backup = tmp_path / "s.old"
    backup.mkdir()
    (backup / "keep.txt").write_text("backup")
    convert(calvin, tmp_path / "s", chunk_frames=16, overwrite=True, progress=True, workers=1)
    err = capsys.readouterr().err
    assert "--overwrite: the store" in err and "is replaced" in err
    assert (backup / "keep.txt").read_text() == "backup"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s", "s.old", "training"]


def test_a_store_parked_by_a_killed_install_is_cleaned_up(calvin, tmp_path, monkeypatch):
    import robobert.files

    convert(calvin, tmp_path / "s", progress=False, workers=1)
    real_replace = os.replace

    def killed_between_the_renames(src, dst):
        if Path(dst) == tmp_path / "s":  # the old store went aside, the new one is not in place yet
            raise KeyboardInterrupt
        real_replace(src, dst)

    monkeypatch.setattr(robobert.files.os, "replace", killed_between_the_renames)
    with pytest.raises(KeyboardInterrupt):
        convert(calvin, tmp_path / "s", chunk_frames=16, overwrite=True, progress=False, workers=1)
    monkeypatch.setattr(robobert.files.os, "replace", real_replace)
    parked = tmp_path / ".old-s"
    assert (parked / "s" / "manifest.json").is_file()
    convert(calvin, tmp_path / "s", chunk_frames=16, overwrite=True, progress=False, workers=1)
    assert not parked.exists() and (tmp_path / "s" / "manifest.json").is_file()


def test_a_folder_of_that_name_that_robobert_did_not_park_is_kept(calvin, tmp_path):
    convert(calvin, tmp_path / "s", progress=False, workers=1)
    mine = tmp_path / ".old-s"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not left there by robobert"):
        convert(calvin, tmp_path / "s", chunk_frames=16, overwrite=True, progress=False, workers=1)
    assert (mine / "notes.txt").read_text() == "mine" and (tmp_path / "s" / "manifest.json").is_file()
