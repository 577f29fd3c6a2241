"""The fast store: byte-identical conversion, checksums, resume after interruption, atomicity, errors."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from robobert.data import CalvinSource, DataError, Store, SyntheticSpec, convert, is_store, make_calvin_dataset
from robobert.data.calvin import frame_path

SPEC = SyntheticSpec(n_episodes=4, frames_per_episode=30, window=12, stride=10, static_size=24,
                     gripper_size=12, scenes=("A", "B"), first_frame=500)


@pytest.fixture(scope="module")
def calvin(tmp_path_factory) -> Path:
    return make_calvin_dataset(tmp_path_factory.mktemp("calvin") / "training", SPEC)


@pytest.fixture(scope="module")
def store(calvin, tmp_path_factory) -> Store:
    return convert(calvin, tmp_path_factory.mktemp("st") / "store", chunk_frames=16, progress=False)


def test_raw_source_frames_give_the_stores_statistics(calvin, store):
    from robobert.data.datasets import SourceFrames

    frames = SourceFrames(CalvinSource(calvin))
    for key in ("min", "max", "mean", "std"):
        np.testing.assert_allclose(frames.action_stats[key], store.action_stats[key], rtol=1e-6, atol=1e-7)
    robot_obs = store.array("robot_obs").astype(np.float64)
    for frame_stats in (frames.proprio_stats, store.proprio_stats):
        np.testing.assert_allclose(frame_stats["proprio_mean"], robot_obs.mean(0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(frame_stats["proprio_std"], robot_obs.std(0), rtol=1e-4, atol=1e-6)


def _digests(store: Store) -> dict:
    return {k: v["sha256"] for k, v in store.manifest["arrays"].items()}


def test_convert_keeps_only_annotated_frames_byte_identical(calvin, store):
    src = CalvinSource(calvin)
    ids = np.load(store.path / "frame_ids.npy")
    expected = sorted({f for a in src.annotations() for f in range(a.start, a.end + 1)})
    assert ids.tolist() == expected and store.n_frames == len(expected) < 120
    for row in (0, 7, store.n_frames - 1):
        with np.load(frame_path(calvin, int(ids[row]))) as npz:
            assert store.array("rgb_static")[row].tobytes() == npz["rgb_static"].tobytes()
            assert store.array("rgb_gripper")[row].tobytes() == npz["rgb_gripper"].tobytes()
            assert store.array("actions")[row].tobytes() == npz["rel_actions"].tobytes()
            assert store.array("robot_obs")[row].tobytes() == npz["robot_obs"].tobytes()
            assert store.array("scene_obs")[row].tobytes() == npz["scene_obs"].tobytes()
    # annotation windows are contiguous row ranges holding the same frames
    for a, s in zip(src.annotations(), store.annotations):
        assert (s.task, s.sentence, s.length) == (a.task, a.sentence, a.end - a.start + 1)
        assert ids[s.start] == a.start and ids[s.end] == a.end


def test_manifest_action_stats_and_checksums(store):
    acts = np.asarray(store.array("actions"), np.float64)
    st = store.action_stats
    np.testing.assert_allclose(st["min"], acts.min(0), rtol=1e-6)
    np.testing.assert_allclose(st["max"], acts.max(0), rtol=1e-6)
    np.testing.assert_allclose(st["mean"], acts.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(st["std"], acts.std(0), rtol=1e-5)
    Store(store.path, verify=True)
    assert not (store.path / "progress.json").exists()
    assert not Path(str(store.path) + ".partial").exists()


def test_tampered_store_is_rejected(store, tmp_path):
    d = shutil.copytree(store.path, tmp_path / "s")
    arr = np.load(d / "actions.npy", mmap_mode="r+")
    arr[3, 0] += 0.5
    arr.flush()
    del arr
    Store(d)  # shapes still agree
    with pytest.raises(DataError, match="actions.npy: checksum mismatch"):
        Store(d, verify=True)
    np.save(d / "robot_obs.npy", np.zeros((3, 15), np.float32))
    with pytest.raises(DataError, match="robot_obs.npy: shape"):
        Store(d)
    np.save(d / "robot_obs.npy", np.array([object()] * 3), allow_pickle=True)
    with pytest.raises(DataError, match="robot_obs.npy: not a valid .npy"):
        Store(d)


def test_scene_selection(calvin, tmp_path):
    sb = convert(calvin, tmp_path / "b", scenes=("B",), progress=False)
    assert {a.scene for a in sb.annotations} == {"calvin_scene_B"}
    ids = np.load(sb.path / "frame_ids.npy")
    assert ids.min() >= 560 and ids.max() <= 619  # episodes 3-4 are scene B
    assert sb.manifest["source"]["scenes"] == ["B"]
    with pytest.raises(DataError, match="scene 'D' matches none"):
        convert(calvin, tmp_path / "d", scenes=("D",), progress=False)


class Boom(RuntimeError):
    pass


def test_injected_failure_then_resume_gives_the_same_store(calvin, store, tmp_path, monkeypatch):
    dst = tmp_path / "store"

    def fail_after_two(c):
        if c == 2:
            raise Boom

    with pytest.raises(Boom):
        convert(calvin, dst, chunk_frames=16, progress=False, on_chunk=fail_after_two)
    assert not dst.exists() and not is_store(dst)
    partial = Path(str(dst) + ".partial")
    assert json.loads((partial / "progress.json").read_text())["done"] == [0, 1, 2]
    with pytest.raises(DataError, match="interrupted"):
        Store(dst)
    with pytest.raises(DataError, match="manifest.json is missing"):
        Store(partial)  # a half-written store never reads as valid
    reads = []
    orig = CalvinSource.read_frame
    monkeypatch.setattr(CalvinSource, "read_frame", lambda self, i: reads.append(i) or orig(self, i))
    resumed = convert(calvin, dst, chunk_frames=16, progress=False)
    assert len(reads) == resumed.n_frames - 3 * 16  # finished chunks were not read again
    assert _digests(resumed) == _digests(store)
    assert not partial.exists()


def test_killed_subprocess_resumes_to_the_same_store(calvin, store, tmp_path):
    dst = tmp_path / "killed"
    code = ("import sys, time; from robobert.data import convert; "
            "convert(sys.argv[1], sys.argv[2], chunk_frames=8, workers=1, progress=False, "
            "on_chunk=lambda c: time.sleep(0.25))")
    proc = subprocess.Popen([sys.executable, "-c", code, str(calvin), str(dst)])
    progress = Path(str(dst) + ".partial") / "progress.json"
    deadline = time.time() + 60
    while time.time() < deadline:
        try:
            if len(json.loads(progress.read_text())["done"]) >= 2:
                break
        except (OSError, ValueError):
            pass
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = json.loads(progress.read_text())["done"]
    assert 2 <= len(done) < (store.n_frames + 7) // 8 and not dst.exists()
    resumed = convert(calvin, dst, chunk_frames=8, progress=False)
    assert _digests(resumed) == _digests(store)


def test_changed_plan_restarts_instead_of_resuming(calvin, store, tmp_path):
    dst = tmp_path / "s"

    def stop(c):
        raise Boom

    with pytest.raises(Boom):
        convert(calvin, dst, chunk_frames=16, progress=False, on_chunk=stop)
    resumed = convert(calvin, dst, chunk_frames=32, progress=False)  # other chunking: fresh start
    assert _digests(resumed) == _digests(store)


def _broken_copy(calvin: Path, dst: Path, how: str) -> Path:
    d = shutil.copytree(calvin, dst)
    if how == "missing":
        frame_path(d, 515).unlink()
    elif how == "corrupt":
        frame_path(d, 515).write_bytes(b"\x00" * 100)
    elif how == "shape":
        with np.load(frame_path(d, 515)) as npz:
            arrays = dict(npz)
        arrays["rgb_gripper"] = np.zeros((12, 13, 3), np.uint8)
        np.savez_compressed(frame_path(d, 515), **arrays)
    elif how == "annotations":
        (d / "lang_annotations" / "auto_lang_ann.npy").unlink()
    return d


@pytest.mark.parametrize("how,pattern", [("missing", "episode_0000515.npz"), ("corrupt", "episode_0000515.npz"),
                                         ("shape", "episode_0000515.npz.*rgb_gripper"),
                                         ("annotations", "auto_lang_ann.npy")])
def test_bad_source_names_the_file_and_leaves_the_store_untouched(calvin, store, tmp_path, how, pattern):
    dst = shutil.copytree(store.path, tmp_path / "existing")
    before = {p.name: p.read_bytes() for p in dst.iterdir()}
    bad = _broken_copy(calvin, tmp_path / "bad", how)
    with pytest.raises(DataError, match=pattern):
        convert(bad, dst, overwrite=True, chunk_frames=16, progress=False)
    assert {p.name: p.read_bytes() for p in dst.iterdir()} == before
    Store(dst, verify=True)


def test_existing_destination_needs_overwrite(calvin, store, tmp_path):
    dst = shutil.copytree(store.path, tmp_path / "s")
    assert _digests(convert(calvin, dst, chunk_frames=16, progress=False)) == _digests(store)  # idempotent
    with pytest.raises(DataError, match="already exists"):
        convert(calvin, dst, scenes=("A",), progress=False)
    new = convert(calvin, dst, scenes=("A",), overwrite=True, progress=False)
    assert new.manifest["source"]["scenes"] == ["A"] and Store(dst).n_frames < store.n_frames
    other = tmp_path / "not_a_store"
    other.mkdir()
    (other / "precious.txt").write_text("keep me")
    with pytest.raises(DataError, match="not a store"):
        convert(calvin, other, overwrite=True, progress=False)
    assert (other / "precious.txt").read_text() == "keep me"


def test_sequential_sources_are_read_through_iter_frames(calvin, store, tmp_path):
    calls = []

    class Sequential(CalvinSource):
        def iter_frames(self, frame_ids):
            ids = list(frame_ids)
            calls.append(len(ids))
            for i in ids:
                yield i, self.read_frame(i)

    out = convert(calvin, tmp_path / "seq", chunk_frames=32, progress=False, source=Sequential(calvin))
    assert sum(calls) == out.n_frames and len(calls) == (out.n_frames + 31) // 32
    assert _digests(out) == _digests(store)


def test_annotation_outside_its_episode_is_an_error(calvin, tmp_path):
    d = shutil.copytree(calvin, tmp_path / "t")
    path = d / "lang_annotations" / "auto_lang_ann.npy"
    ann = np.load(path, allow_pickle=True).item()
    ann["info"]["indx"][1] = (520, 535)  # crosses the end of episode 500..529
    np.save(path, ann, allow_pickle=True)
    with pytest.raises(DataError, match=r"annotation 1 \(520..535.*not inside one episode"):
        convert(d, tmp_path / "s", progress=False)
    assert not (tmp_path / "s").exists()


def test_resume_restarts_when_an_array_file_is_missing(calvin, store, tmp_path):
    dst = tmp_path / "s"

    def stop(c):
        if c == 1:
            raise Boom

    with pytest.raises(Boom):
        convert(calvin, dst, chunk_frames=16, progress=False, on_chunk=stop)
    (Path(str(dst) + ".partial") / "rgb_gripper.npy").unlink()
    assert _digests(convert(calvin, dst, chunk_frames=16, progress=False)) == _digests(store)


def test_killed_after_the_manifest_finishes_on_rerun(calvin, store, tmp_path, monkeypatch):
    conv = sys.modules["robobert.data.convert"]  # the package exports the function under the same name
    dst = tmp_path / "s"
    monkeypatch.setattr(conv, "_install", lambda tmp, dst: (_ for _ in ()).throw(Boom()))
    with pytest.raises(Boom):
        convert(calvin, dst, chunk_frames=16, progress=False)
    monkeypatch.undo()
    reads = []
    orig = CalvinSource.read_frame
    monkeypatch.setattr(CalvinSource, "read_frame", lambda self, i: reads.append(i) or orig(self, i))
    out = convert(calvin, dst, chunk_frames=16, progress=False)
    assert _digests(out) == _digests(store)
    assert reads == []  # every chunk was reused


def test_manifest_with_out_of_range_annotation_is_rejected(store, tmp_path):
    d = shutil.copytree(store.path, tmp_path / "s")
    m = json.loads((d / "manifest.json").read_text())
    m["annotations"][0]["length"] = store.n_frames + 5
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DataError, match="annotation 0 .* outside the store"):
        Store(d)
