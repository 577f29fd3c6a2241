"""CALVIN's pickled annotation files are read without running code from them."""

import os
import pickle
from pathlib import Path

import numpy as np
import pytest
from numpy.lib import format as npy_format

from robobert.cli import main
from robobert.data import CalvinSource, DataError, SyntheticSpec, make_calvin_dataset
from robobert.data.pickles import load_pickled_npy

SPEC = SyntheticSpec(n_episodes=2, frames_per_episode=20, window=12, stride=10, static_size=16,
                     gripper_size=12, scenes=("A", "B"), first_frame=0)


def _calvin_annotations(n: int = 3) -> dict:
    """The layout of CALVIN's own ``auto_lang_ann.npy`` (task_D_D, ABC_D, ABCD_D)."""
    return {"info": {"episodes": [], "indx": [(i * 10, i * 10 + 11) for i in range(n)]},
            "language": {"ann": [f"open the drawer {i}" for i in range(n)],
                         "task": ["open_drawer"] * n,
                         "emb": np.random.default_rng(0).standard_normal((n, 1, 384)).astype(np.float32)}}


def _save_protocol2(path: Path, obj, old_numpy: bool) -> None:
    """A .npy whose pickle is protocol 2 and, with ``old_numpy``, names ``numpy.core`` as numpy 1.x did."""
    arr = np.empty((), dtype=object)
    arr[()] = obj
    payload = pickle.dumps(arr, protocol=2)
    if old_numpy:
        payload = payload.replace(b"cnumpy._core.multiarray\n", b"cnumpy.core.multiarray\n")
        assert b"numpy._core" not in payload
    with open(path, "wb") as f:
        npy_format.write_array_header_1_0(f, {"descr": "|O", "fortran_order": False, "shape": ()})
        f.write(payload)


@pytest.mark.parametrize("how", ["np.save", "protocol2-numpy1"])
def test_real_calvin_annotation_layout_loads(tmp_path, how):
    ann = _calvin_annotations()
    path = tmp_path / "auto_lang_ann.npy"
    if how == "np.save":
        np.save(path, ann, allow_pickle=True)
    else:
        _save_protocol2(path, ann, old_numpy=True)
    got = load_pickled_npy(path)
    assert got["info"]["indx"] == ann["info"]["indx"] and got["language"]["ann"] == ann["language"]["ann"]
    assert got["language"]["emb"].dtype == np.float32 and np.array_equal(got["language"]["emb"], ann["language"]["emb"])
    scenes = {"calvin_scene_A": np.array([0, 19]), "calvin_scene_B": [np.int64(20), np.int64(39)]}
    np.save(tmp_path / "scene_info.npy", scenes, allow_pickle=True)
    got = load_pickled_npy(tmp_path / "scene_info.npy")
    assert [int(v) for v in got["calvin_scene_B"]] == [20, 39] and list(got["calvin_scene_A"]) == [0, 19]


class _Payload:
    """Pickles as a call of ``os.system`` that would create ``marker``."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("file", ["lang_annotations/auto_lang_ann.npy", "scene_info.npy"])
def test_crafted_pickle_runs_nothing_and_is_refused(tmp_path, capsys, file):
    src = make_calvin_dataset(tmp_path / "training", SPEC)
    marker = tmp_path / "pwned"
    ann = _calvin_annotations()
    ann["info"]["evil"] = _Payload(marker)
    np.save(src / file, ann if "auto" in file else {"calvin_scene_A": _Payload(marker)}, allow_pickle=True)
    assert not marker.exists()
    with pytest.raises(DataError, match=r"refused global 'posix.system'|refused global 'os.system'"):
        CalvinSource(src)
    rc = main(["convert", str(src), str(tmp_path / "store"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and file.split("/")[-1] in err and "unsafe" in err and err.count("\n") == 1
    assert not marker.exists() and not (tmp_path / "store").exists()


def test_refuses_classes_and_builtins_it_does_not_know(tmp_path):
    for obj in ({"a": slice(1, 2)}, {"a": Path("x")}, {"f": eval}):
        np.save(tmp_path / "x.npy", obj, allow_pickle=True)
        with pytest.raises(DataError, match="refused global"):
            load_pickled_npy(tmp_path / "x.npy")
    (tmp_path / "x.npy").write_bytes((tmp_path / "x.npy").read_bytes()[:-20])
    with pytest.raises(DataError, match="x.npy"):
        load_pickled_npy(tmp_path / "x.npy")
