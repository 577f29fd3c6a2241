"""The CALVIN-format reader and the source registry, on synthetic CALVIN-format datasets."""

from pathlib import Path

import numpy as np
import pytest

from robobert.data import (CalvinSource, DataError, SyntheticSpec, detect_source, make_calvin_dataset,
                           open_source, source_formats)
from robobert.data.calvin import frame_path

SPEC = SyntheticSpec(n_episodes=3, frames_per_episode=30, window=12, stride=10, static_size=24,
                     gripper_size=12, scenes=("A", "B", "C"), first_frame=1000)


@pytest.fixture(scope="module")
def calvin(tmp_path_factory) -> Path:
    return make_calvin_dataset(tmp_path_factory.mktemp("calvin") / "training", SPEC)


def test_exact_on_disk_layout(calvin):
    files = sorted(p.name for p in calvin.glob("episode_*.npz"))
    assert files[0] == "episode_0001000.npz" and len(files) == 90
    with np.load(calvin / "episode_0001000.npz") as npz:
        assert npz["rgb_static"].shape == (24, 24, 3) and npz["rgb_static"].dtype == np.uint8
        assert npz["rel_actions"].shape == (7,) and npz["robot_obs"].shape == (15,)
        assert npz["scene_obs"].shape == (24,) and npz["rgb_tactile"].shape == (160, 120, 6)
    ann = np.load(calvin / "lang_annotations" / "auto_lang_ann.npy", allow_pickle=True).item()
    assert len(ann["info"]["indx"]) == len(ann["language"]["ann"]) == len(ann["language"]["task"])
    assert ann["language"]["emb"].shape == (len(ann["info"]["indx"]), 1, 384)
    scenes = np.load(calvin / "scene_info.npy", allow_pickle=True).item()
    assert scenes == {"calvin_scene_A": [1000, 1029], "calvin_scene_B": [1030, 1059],
                      "calvin_scene_C": [1060, 1089]}


def test_reader_episodes_annotations_scenes(calvin):
    src = CalvinSource(calvin)
    assert src.episodes() == [(1000, 1029), (1030, 1059), (1060, 1089)]
    anns = src.annotations()
    assert [(a.start, a.end) for a in anns[:3]] == [(1000, 1011), (1010, 1021), (1030, 1041)]
    assert all(a.end - a.start + 1 == 12 for a in anns)
    assert src.scenes()["calvin_scene_B"] == (1030, 1059)
    assert src.cameras == ("rgb_static", "rgb_gripper")


def test_read_frame_matches_npz_and_maps_rel_actions(calvin):
    src = CalvinSource(calvin)
    frame = src.read_frame(1042)
    with np.load(frame_path(calvin, 1042)) as npz:
        np.testing.assert_array_equal(frame["rgb_static"], npz["rgb_static"])
        np.testing.assert_array_equal(frame["rgb_gripper"], npz["rgb_gripper"])
        np.testing.assert_array_equal(frame["actions"], npz["rel_actions"])  # relative, not absolute
        assert not np.array_equal(frame["actions"], npz["actions"])
        np.testing.assert_array_equal(frame["robot_obs"], npz["robot_obs"])
    # and the object labels a CALVIN frame allows (robobert.data.labels: the blocks in the static camera)
    assert set(frame) == {"rgb_static", "rgb_gripper", "actions", "robot_obs", "scene_obs", "labels_rgb_static",
                          "labels_rgb_gripper"}


def test_registry_detects_calvin(calvin, tmp_path):
    assert "calvin" in source_formats()
    assert detect_source(calvin) == "calvin"
    assert isinstance(open_source(calvin), CalvinSource)
    with pytest.raises(DataError, match="not a recognised dataset"):
        detect_source(tmp_path)
    with pytest.raises(DataError, match="not found"):
        open_source(tmp_path / "nope")
    with pytest.raises(DataError, match="unknown source format 'zarrx'"):
        open_source(calvin, format="zarrx")


def _copy(calvin: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(calvin, dst)
    return dst


def test_missing_annotations_names_the_file(calvin, tmp_path):
    d = _copy(calvin, tmp_path / "t")
    (d / "lang_annotations" / "auto_lang_ann.npy").unlink()
    with pytest.raises(DataError, match="auto_lang_ann.npy"):
        CalvinSource(d)


def test_missing_and_corrupt_npz_name_the_file(calvin, tmp_path):
    d = _copy(calvin, tmp_path / "t")
    frame_path(d, 1005).unlink()
    frame_path(d, 1006).write_bytes(b"PK\x03\x04 definitely not a zip archive")
    src = CalvinSource(d)
    with pytest.raises(DataError, match="episode_0001005.npz"):
        src.read_frame(1005)
    with pytest.raises(DataError, match=r"episode_0001006.npz: corrupt npz"):
        src.read_frame(1006)


def test_shape_mismatch_and_nan_name_the_file(calvin, tmp_path):
    d = _copy(calvin, tmp_path / "t")
    with np.load(frame_path(d, 1007)) as npz:
        arrays = dict(npz)
    bad = dict(arrays, rgb_static=np.zeros((20, 24, 3), np.uint8))
    np.savez_compressed(frame_path(d, 1007), **bad)
    nan = dict(arrays, rel_actions=np.full(7, np.nan, np.float32))
    np.savez_compressed(frame_path(d, 1008), **nan)
    src = CalvinSource(d)
    with pytest.raises(DataError, match=r"episode_0001007.npz.*'rgb_static' has shape \(20, 24, 3\)"):
        src.read_frame(1007)
    with pytest.raises(DataError, match=r"episode_0001008.npz.*NaN"):
        src.read_frame(1008)


def test_pickle_where_array_expected(calvin, tmp_path):
    d = _copy(calvin, tmp_path / "t")
    np.save(d / "ep_start_end_ids.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(DataError, match="ep_start_end_ids.npy"):
        CalvinSource(d)


def test_dataset_root_points_to_its_split(calvin):
    with pytest.raises(DataError, match="convert one split folder.*training"):
        detect_source(calvin.parent)
