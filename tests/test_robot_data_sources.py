"""Robot demonstrations in: LeRobot v3 folders (mp4 videos and parquet images) and plain npz/HDF5
episodes, converted by the data area's converter and read back by its dataset."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

from robobert.data import DataConfig, WindowShape, build_datasets, convert, detect_source, open_source  # noqa: E402
from robobert.data.robot_sources import (LeRobotSource, PlainEpisodesSource, RobotDataError,  # noqa: E402
                                         RobotSourceOptions, read_video_frames, task_name)
from robobert.data.store import Store  # noqa: E402

FPS = 10
TASKS = ["pick up the red cube", "open the drawer"]


def frame_colour(ep: int, i: int, cam: int) -> np.ndarray:
    """A flat colour that encodes (episode, frame, camera), far enough apart to survive video coding."""
    return np.array([40 + 30 * ep, 20 + 12 * i, 60 + 100 * cam], dtype=np.uint8)


def episode_arrays(ep: int, n: int, size=(32, 48)):
    h, w = size
    images = [np.broadcast_to(frame_colour(ep, i, 0), (h, w, 3)).copy() for i in range(n)]
    wrist = [np.broadcast_to(frame_colour(ep, i, 1), (16, 16, 3)).copy() for i in range(n)]
    actions = np.stack([np.full(7, ep + 0.01 * i, np.float32) for i in range(n)])
    state = np.stack([np.arange(4, dtype=np.float32) + ep * 10 + i for i in range(n)])
    return np.stack(images), np.stack(wrist), actions, state


def write_mp4(path: Path, frames: np.ndarray, fps: int = FPS) -> None:
    av = pytest.importorskip("av")
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", rate=fps)
        stream.width, stream.height = frames.shape[2], frames.shape[1]
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "10", "g": "4"}
        for f in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)


def png_bytes(img: np.ndarray) -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def make_lerobot_v3(root: Path, lengths=(6, 8, 5), wrist_as_image: bool = True, per_file: int = 100) -> Path:
    """A LeRobot v3 dataset: ``per_file`` episodes per data file and per mp4 (back to back, in files
    file-000, file-001, ...); the wrist camera stored as PNG images inside the parquet files when
    ``wrist_as_image``."""
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    features = {
        "observation.images.top": {"dtype": "video", "shape": [32, 48, 3], "names": ["height", "width", "channels"],
                                   "info": {"video.fps": FPS, "video.codec": "h264"}},
        "observation.images.wrist": {"dtype": "image" if wrist_as_image else "video", "shape": [16, 16, 3],
                                     "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": [4], "names": None},
        "action": {"dtype": "float32", "shape": [7], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    info = {"codebase_version": "v3.0", "robot_type": "test_arm", "fps": FPS, "total_episodes": len(lengths),
            "total_frames": sum(lengths), "total_tasks": len(TASKS), "chunks_size": 1000,
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": features, "splits": {"train": f"0:{len(lengths)}"}}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    pq.write_table(pa.table({"task_index": list(range(len(TASKS))), "__index_level_0__": TASKS}),
                   root / "meta" / "tasks.parquet")
    cols = ["observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index"]
    if wrist_as_image:
        cols.append("observation.images.wrist")
    video_keys = ["observation.images.top"] + ([] if wrist_as_image else ["observation.images.wrist"])
    files: dict[int, dict] = {}
    ep_rows, start = [], 0
    for ep, n in enumerate(lengths):
        fi = ep // per_file
        f = files.setdefault(fi, {"rows": {k: [] for k in cols}, "top": [], "wrist": [], "t0": 0.0})
        top, wrist, actions, state = episode_arrays(ep, n)
        f["top"].append(top)
        f["wrist"].append(wrist)
        rows = f["rows"]
        for i in range(n):
            rows["observation.state"].append(state[i].tolist())
            rows["action"].append(actions[i].tolist())
            rows["timestamp"].append(i / FPS)
            rows["frame_index"].append(i)
            rows["episode_index"].append(ep)
            rows["index"].append(start + i)
            rows["task_index"].append(ep % len(TASKS))
            if wrist_as_image:
                rows["observation.images.wrist"].append({"bytes": png_bytes(wrist[i]), "path": None})
        row = {"episode_index": ep, "tasks": [TASKS[ep % len(TASKS)]], "length": n,
               "data/chunk_index": 0, "data/file_index": fi, "dataset_from_index": start,
               "dataset_to_index": start + n}
        for key in video_keys:
            row.update({f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": fi,
                        f"videos/{key}/from_timestamp": f["t0"], f"videos/{key}/to_timestamp": f["t0"] + n / FPS})
        ep_rows.append(row)
        start += n
        f["t0"] += n / FPS
    for fi, f in files.items():
        pq.write_table(pa.table(f["rows"]), root / "data" / "chunk-000" / f"file-{fi:03d}.parquet")
        for key, frames in (("observation.images.top", f["top"]), ("observation.images.wrist", f["wrist"])):
            if key in video_keys:
                write_mp4(root / "videos" / key / "chunk-000" / f"file-{fi:03d}.mp4", np.concatenate(frames))
    pq.write_table(pa.Table.from_pylist(ep_rows), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    return root


def make_lerobot_v21(root: Path, lengths=(4, 5)) -> Path:
    """A LeRobot v2.1 dataset: one parquet and one mp4 per episode, tasks.jsonl."""
    (root / "meta").mkdir(parents=True)
    info = {"codebase_version": "v2.1", "fps": FPS, "chunks_size": 1000, "total_episodes": len(lengths),
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
            "features": {"observation.images.top": {"dtype": "video", "shape": [32, 48, 3]},
                         "action": {"dtype": "float32", "shape": [7]},
                         "task_index": {"dtype": "int64", "shape": [1]}}}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n"
                                                       for i, t in enumerate(TASKS)))
    for ep, n in enumerate(lengths):
        top, _, actions, _ = episode_arrays(ep, n)
        (root / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table({"action": actions.tolist(), "timestamp": [i / FPS for i in range(n)],
                                 "frame_index": list(range(n)), "episode_index": [ep] * n,
                                 "task_index": [(ep + 1) % len(TASKS)] * n}),
                       root / "data" / "chunk-000" / f"episode_{ep:06d}.parquet")
        write_mp4(root / "videos" / "chunk-000" / "observation.images.top" / f"episode_{ep:06d}.mp4", top)
    return root


def make_plain(root: Path, lengths=(5, 7), fmt: str = "npz") -> Path:
    root.mkdir(parents=True)
    for ep, n in enumerate(lengths):
        top, wrist, actions, state = episode_arrays(ep, n)
        sentence = TASKS[ep % len(TASKS)]
        if fmt == "npz":
            np.savez_compressed(root / f"episode_{ep:03d}.npz", rgb_static=top, rgb_gripper=wrist,
                                actions=actions, proprio=state, instruction=np.array(sentence))
        else:
            h5py = pytest.importorskip("h5py")
            with h5py.File(root / f"episode_{ep:03d}.h5", "w") as f:
                f["observations/images/top"] = top
                f["observations/images/wrist"] = wrist
                f["observations/qpos"] = state
                f["action"] = actions
                f.attrs["instruction"] = sentence
    return root


def test_task_name_is_the_sentence_in_snake_case():
    assert task_name("Pick up the red cube.") == "pick_up_the_red_cube"
    with pytest.raises(RobotDataError):
        task_name("?!")


def test_video_frames_are_found_by_timestamp_across_episodes(tmp_path):
    frames = np.stack([np.full((16, 16, 3), 10 * i, np.uint8) for i in range(20)])
    write_mp4(tmp_path / "v.mp4", frames)
    got = read_video_frames(tmp_path / "v.mp4", np.arange(7, 12) / FPS, tolerance=0.5 / FPS)
    assert got.shape == (5, 16, 16, 3)
    np.testing.assert_allclose(got.mean(axis=(1, 2, 3)), 10 * np.arange(7, 12), atol=3)
    with pytest.raises(RobotDataError, match="no frame within"):
        read_video_frames(tmp_path / "v.mp4", np.array([5.0]), tolerance=0.05)


def test_lerobot_v3_converts_and_reads_back(tmp_path):
    src = make_lerobot_v3(tmp_path / "lerobot")
    assert detect_source(src) == "lerobot"
    opts = RobotSourceOptions(cameras={"observation.images.top": "rgb_static", "observation.images.wrist": "rgb_gripper"})
    source = open_source(src, "lerobot", options=opts)
    assert source.cameras == ("rgb_static", "rgb_gripper")
    assert source.episodes() == [(0, 5), (6, 13), (14, 18)]
    anns = source.annotations()
    assert [a.sentence for a in anns] == [TASKS[0], TASKS[1], TASKS[0]]
    assert anns[1].task == "open_the_drawer" and (anns[1].start, anns[1].end) == (6, 13)
    store = convert(src, tmp_path / "store", source=source, progress=False)
    assert store.n_frames == 19 and len(store.annotations) == 3
    # frames land where they belong: decode the colour code of episode 1, frame 3 back
    static = np.asarray(Store(tmp_path / "store").array("rgb_static"))
    np.testing.assert_allclose(static[6 + 3].reshape(-1, 3).mean(0), frame_colour(1, 3, 0), atol=4)
    wrist = np.load(tmp_path / "store" / "rgb_gripper.npy")
    np.testing.assert_array_equal(wrist[14 + 2, 0, 0], frame_colour(2, 2, 1))  # PNG: lossless
    actions = np.load(tmp_path / "store" / "actions.npy")
    np.testing.assert_allclose(actions[6 + 3], 1 + 0.03, atol=1e-6)
    robot_obs = np.load(tmp_path / "store" / "robot_obs.npy")
    np.testing.assert_allclose(robot_obs[14], np.arange(4) + 20)
    train, _ = build_datasets(DataConfig(path=str(tmp_path / "store"), val_fraction=0.0),
                              WindowShape(cameras=("rgb_static", "rgb_gripper"), n_obs_steps=2, horizon=4),
                              language="natural")
    item = train[0]
    assert item["images"]["rgb_static"].shape == (2, 32, 48, 3)
    assert item["actions"].shape == (4, 7)
    assert item["instruction"] in TASKS


def test_lerobot_video_only_cameras_auto_named_and_resized(tmp_path):
    src = make_lerobot_v3(tmp_path / "lerobot", lengths=(4, 5), wrist_as_image=False)
    source = LeRobotSource(src, RobotSourceOptions(image_size={"top": (24, 24)}, proprio_key=""))
    assert source.cameras == ("top", "wrist")
    spec = source.frame_spec()
    assert spec["top"].shape == (24, 24, 3) and "robot_obs" not in spec
    frame = source.read_frame(4 + 2)
    np.testing.assert_allclose(frame["wrist"].reshape(-1, 3).mean(0), frame_colour(1, 2, 1), atol=4)


def test_lerobot_v3_episodes_spread_over_several_files(tmp_path):
    src = make_lerobot_v3(tmp_path / "lr", lengths=(3, 4, 5, 2), wrist_as_image=False, per_file=2)
    assert sorted(p.name for p in (src / "data" / "chunk-000").iterdir()) == ["file-000.parquet", "file-001.parquet"]
    source = LeRobotSource(src)
    assert source.episodes() == [(0, 2), (3, 6), (7, 11), (12, 13)]
    # episode 3 is the second one of file-001: its video segment starts 0.5 s into that mp4
    frame = source.read_frame(12 + 1)
    np.testing.assert_allclose(frame["top"].reshape(-1, 3).mean(0), frame_colour(3, 1, 0), atol=4)
    np.testing.assert_allclose(frame["actions"], 3 + 0.01, atol=1e-6)


def test_lerobot_v21_per_episode_files(tmp_path):
    src = make_lerobot_v21(tmp_path / "v21")
    source = open_source(src, "auto", options=RobotSourceOptions(cameras={"observation.images.top": "rgb_static"}))
    assert [a.sentence for a in source.annotations()] == [TASKS[1], TASKS[0]]
    assert "robot_obs" not in source.frame_spec()
    frame = source.read_frame(4 + 3)
    np.testing.assert_allclose(frame["rgb_static"].reshape(-1, 3).mean(0), frame_colour(1, 3, 0), atol=4)


def test_plain_npz_and_hdf5_convert(tmp_path):
    npz = make_plain(tmp_path / "npz")
    assert detect_source(npz) == "plain"
    store = convert(npz, tmp_path / "store_npz", progress=False)
    assert store.n_frames == 12 and set(store.cameras) == {"rgb_static", "rgb_gripper"}
    np.testing.assert_array_equal(np.load(tmp_path / "store_npz" / "rgb_static.npy")[5 + 4, 0, 0], frame_colour(1, 4, 0))
    h5 = make_plain(tmp_path / "h5", fmt="h5")
    opts = RobotSourceOptions(cameras={"observations/images/top": "rgb_static", "observations/images/wrist": "rgb_gripper"},
                              action_key="action", proprio_key="observations/qpos")
    src = PlainEpisodesSource(h5, opts)
    assert [a.sentence for a in src.annotations()] == TASKS
    store = convert(h5, tmp_path / "store_h5", source=src, progress=False)
    assert store.n_frames == 12
    train, _ = build_datasets(DataConfig(path=str(tmp_path / "store_h5"), val_fraction=0.0),
                              WindowShape(cameras=("rgb_static", "rgb_gripper"), n_obs_steps=2, horizon=4),
                              language="standard")
    assert {train[i]["instruction"] for i in range(len(train))} == set(TASKS)


@pytest.mark.parametrize("breakage, message", [
    ("nan", "NaN"), ("pickle", "pickle"), ("no_actions", "no 'actions'"), ("no_sentence", "--task"),
    ("frames", "frames but there are"),
])
def test_plain_bad_episodes_name_the_problem(tmp_path, breakage, message):
    root = make_plain(tmp_path / "bad", lengths=(4,))
    f = root / "episode_000.npz"
    z = dict(np.load(f))
    if breakage == "nan":
        z["actions"][1, 2] = np.nan
    elif breakage == "pickle":
        z["instruction"] = np.array([{"a": 1}], dtype=object)
    elif breakage == "no_actions":
        del z["actions"]
    elif breakage == "no_sentence":
        del z["instruction"]
    elif breakage == "frames":
        z["rgb_static"] = z["rgb_static"][:3]
    np.savez(f, **z)
    with pytest.raises(RobotDataError, match=message):
        src = PlainEpisodesSource(root)
        src.annotations()
        src.read_frame(0)


def test_lerobot_errors_name_the_problem(tmp_path):
    src = make_lerobot_v3(tmp_path / "lr", lengths=(3,))
    with pytest.raises(RobotDataError, match="not a video/image feature"):
        LeRobotSource(src, RobotSourceOptions(cameras={"observation.images.side": "rgb_static"}))
    with pytest.raises(RobotDataError, match="action key"):
        LeRobotSource(src, RobotSourceOptions(action_key="act"))
    (src / "videos" / "observation.images.top" / "chunk-000" / "file-000.mp4").write_bytes(b"not a video")
    with pytest.raises(RobotDataError, match="file-000.mp4"):
        LeRobotSource(src).read_frame(0)
    with pytest.raises(RobotDataError, match="info.json"):
        LeRobotSource(tmp_path)


def test_convert_cli_maps_cameras_and_task(tmp_path):
    src = make_lerobot_v3(tmp_path / "lr", lengths=(3, 4))
    cmd = [sys.executable, "-m", "robobert.cli", "convert", str(src), str(tmp_path / "store"), "--format", "lerobot",
           "--camera", "observation.images.top=rgb_static", "--camera", "observation.images.wrist=rgb_gripper",
           "--task", "stack the blocks", "--image-size", "rgb_static=16x16", "--quiet"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    manifest = json.loads((tmp_path / "store" / "manifest.json").read_text())
    assert manifest["cameras"] == ["rgb_static", "rgb_gripper"]
    assert {a["sentence"] for a in manifest["annotations"]} == {"stack the blocks"}
    assert manifest["arrays"]["rgb_static"]["shape"] == [7, 16, 16, 3]
    bad = subprocess.run(cmd[:-6] + ["--camera", "nonsense", "--quiet"], capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "KEY=NAME" in bad.stderr
    from robobert.data import SyntheticSpec, make_calvin_dataset

    calvin = make_calvin_dataset(tmp_path / "calvin", SyntheticSpec(n_episodes=1, frames_per_episode=8, static_size=16,
                                                                    gripper_size=16, full_keys=False))
    wrong = subprocess.run([sys.executable, "-m", "robobert.cli", "convert", str(calvin), str(tmp_path / "s2"),
                            "--task", "x y", "--quiet"], capture_output=True, text=True, timeout=120)
    assert wrong.returncode == 2 and "not 'calvin'" in wrong.stderr


def test_parquet_images_stored_as_files_next_to_the_dataset(tmp_path):
    src = make_lerobot_v3(tmp_path / "lr", lengths=(3,))
    data = src / "data" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(data)
    cells = table.column("observation.images.wrist").to_pylist()
    (src / "images").mkdir()
    for i, cell in enumerate(cells):
        (src / "images" / f"{i}.png").write_bytes(cell["bytes"])
    moved = [{"bytes": None, "path": f"images/{i}.png"} for i in range(len(cells))]
    idx = table.column_names.index("observation.images.wrist")
    pq.write_table(table.set_column(idx, "observation.images.wrist", pa.array(moved, type=pa.struct([("bytes", pa.binary()), ("path", pa.string())]))), data)
    frame = LeRobotSource(src).read_frame(2)
    np.testing.assert_array_equal(frame["wrist"][0, 0], frame_colour(0, 2, 1))
    (src / "images" / "1.png").unlink()
    with pytest.raises(RobotDataError, match="1.png not found"):
        LeRobotSource(src).read_frame(1)
