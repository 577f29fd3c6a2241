"""``robobert collect``: CALVIN's on-disk layout, parallel workers, resume, read back by robobert.data."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from robobert.sim.calvin_format import load_unit, sentence_embeddings
from robobert.sim.recorder import CollectConfig, collect, plan_units
from robobert.sim.tasks import train_sentences

TASKS = "open_drawer,place_in_slider,turn_on_led"


def _run_collect(out, *extra):
    cmd = [sys.executable, "-m", "robobert.cli", "collect", str(out), "--scenes", "A,D", "--tasks", TASKS,
           "--episodes-per-task", "1", "--static-size", "48", "--gripper-size", "24", "--workers", "2", *extra]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("playtable")
    proc = _run_collect(out, "--follow-up-tasks", "1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc


def test_calvin_layout(recording):
    out, proc = recording
    root = out / "training"
    ids = np.load(root / "ep_start_end_ids.npy")
    assert ids.ndim == 2 and ids.shape[1] == 2 and len(ids) == 6  # 2 scenes x 3 tasks
    n_frames = int(ids[-1, 1]) + 1
    files = sorted(root.glob("episode_*.npz"))
    assert len(files) == n_frames and files[0].name == "episode_0000000.npz"
    assert np.all(ids[1:, 0] == ids[:-1, 1] + 1)
    scenes = np.load(root / "scene_info.npy", allow_pickle=True).item()
    assert set(scenes) == {"calvin_scene_A", "calvin_scene_D"}
    assert scenes["calvin_scene_A"][0] == 0 and scenes["calvin_scene_D"][1] == n_frames - 1
    with np.load(files[3]) as z:
        assert z["rgb_static"].shape == (48, 48, 3) and z["rgb_static"].dtype == np.uint8
        assert z["rgb_gripper"].shape == (24, 24, 3)
        assert z["actions"].shape == (7,) and z["rel_actions"].shape == (7,)
        assert z["robot_obs"].shape == (15,) and z["scene_obs"].shape == (24,)
        assert np.all(np.abs(z["rel_actions"]) <= 1) and z["rel_actions"][6] in (-1.0, 1.0)
    stats = (root / "statistics.yaml").read_text()
    assert "robot_obs:" in stats and "scene_obs:" in stats and "act_min_bound:" in stats
    ann = np.load(root / "lang_annotations" / "auto_lang_ann.npy", allow_pickle=True).item()
    indx, sentences, tasks = ann["info"]["indx"], ann["language"]["ann"], ann["language"]["task"]
    assert len(indx) == len(sentences) == len(tasks) >= 6 + 2 * 1  # place_in_slider needs a lift first
    assert ann["language"]["emb"].shape == (len(indx), 1, 384)
    for (s, e), sentence, task in zip(indx, sentences, tasks):
        assert 0 <= s <= e < n_frames
        assert sentence in train_sentences(task)
    assert {"open_drawer", "place_in_slider", "turn_on_led", "lift_red_block_table"} & set(tasks) >= {
        "open_drawer", "place_in_slider", "turn_on_led"}


def test_recorded_actions_replay_the_demo(recording):
    """rel_actions are exactly what was executed: replaying them from the first frame reproduces the scene."""
    from robobert.sim import PlayTableEnv

    out, _ = recording
    root = out / "training"
    ids = np.load(root / "ep_start_end_ids.npy")
    s, e = (int(v) for v in ids[0])
    frames = [np.load(root / f"episode_{i:07d}.npz") for i in range(s, e + 1)]
    with PlayTableEnv("A", seed=0, render=False) as env:
        env.reset(robot_obs=frames[0]["robot_obs"], scene_obs=frames[0]["scene_obs"])
        for i, f in enumerate(frames[:-1]):
            obs, _, _, _ = env.step(f["rel_actions"])
            np.testing.assert_allclose(env.target_pos, f["actions"][:3], atol=1e-5)
        np.testing.assert_allclose(obs["scene_obs"][:4], frames[-1]["scene_obs"][:4], atol=0.02)


def test_resume_skips_finished_units(recording):
    out, _ = recording
    units = sorted((out / ".units" / "training").glob("*.npz"))
    frames = sorted((out / "training").glob("episode_*.npz"))
    stamps = {u: u.stat().st_mtime_ns for u in units + frames}
    proc = _run_collect(out, "--follow-up-tasks", "1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert {u: u.stat().st_mtime_ns for u in units + frames} == stamps  # nothing re-recorded or rewritten
    # resuming with settings that change what a unit records is refused
    proc = _run_collect(out, "--follow-up-tasks", "1", "--noise", "0.2")
    assert proc.returncode != 0 and "noise=0.05" in proc.stderr


def test_data_reader_reads_the_recording(recording):
    from robobert.data.calvin import CalvinSource

    out, _ = recording
    src = CalvinSource(out / "training")
    assert len(src.episodes()) == 6
    anns = src.annotations()
    assert anns and {a.task for a in anns} >= {"open_drawer", "turn_on_led"}
    frame = src.read_frame(anns[0].start)
    assert frame["rgb_static"].shape == (48, 48, 3) and frame["actions"].shape == (7,)
    assert set(src.scenes()) == {"calvin_scene_A", "calvin_scene_D"}


def test_collect_config_is_validated(tmp_path):
    with pytest.raises(ValueError, match="unknown task"):
        CollectConfig(out=str(tmp_path), tasks=["dance"])
    with pytest.raises(ValueError, match="unknown scene"):
        CollectConfig(out=str(tmp_path), scenes=["Z"])
    proc = subprocess.run([sys.executable, "-m", "robobert.cli", "collect", str(tmp_path), "--tasks", "fly"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "unknown task 'fly'" in proc.stderr


def test_in_process_collect_with_depth_and_minilm(tmp_path):
    cfg = CollectConfig(out=str(tmp_path), scenes=["B"], tasks=["turn_off_lightbulb"], episodes_per_task=1,
                        static_size=(32, 32), gripper_size=(16, 16), depth=True, lang_emb="minilm")
    root = collect(cfg, progress=False)
    with np.load(root / "episode_0000000.npz") as z:
        assert z["depth_static"].shape == (32, 32) and z["depth_gripper"].shape == (16, 16)
    ann = np.load(root / "lang_annotations" / "auto_lang_ann.npy", allow_pickle=True).item()
    emb = ann["language"]["emb"]
    assert emb.shape == (1, 1, 384) and abs(float(np.linalg.norm(emb[0, 0])) - 1) < 1e-4
    unit = load_unit(tmp_path / ".units" / "training" / f"{plan_units(cfg)[0].name}.npz")
    assert unit["annotations"][-1][2] == "turn_off_lightbulb"
    # similar sentences get similar real embeddings
    e = sentence_embeddings(["open the drawer", "pull the drawer open", "turn on the led"], "minilm")[:, 0]
    assert e[0] @ e[1] > e[0] @ e[2]


def test_interrupted_collect_resumes(tmp_path):
    import signal
    import time

    # five units of about a second each: the signal lands while four are still to record
    tasks = ["turn_on_led", "turn_off_led", "open_drawer", "close_drawer", "turn_on_lightbulb"]
    cmd = [sys.executable, "-m", "robobert.cli", "collect", str(tmp_path), "--scenes", "C",
           "--tasks", ",".join(tasks), "--episodes-per-task", "1", "--static-size", "32",
           "--gripper-size", "16", "--workers", "1"]
    # a shell's background job inherits an ignored SIGINT; Ctrl-C is what this test is about, so restore it
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, OMP_NUM_THREADS="1"),
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    units = tmp_path / ".units" / "training"
    deadline = time.time() + 300
    while time.time() < deadline and not (units.is_dir() and list(units.glob("C_*.npz"))):
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    done = sorted(units.glob("C_*.npz"))
    assert proc.returncode != 0, "collection finished before the signal: the units are too short to interrupt"
    assert proc.returncode == 130 and "resume" in err
    assert 1 <= len(done) < len(tasks) and not (tmp_path / "training" / "ep_start_end_ids.npy").exists()
    stamps = {u: u.stat().st_mtime_ns for u in done}
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert again.returncode == 0, again.stderr[-2000:]
    assert {u: u.stat().st_mtime_ns for u in done} == stamps
    ids = np.load(tmp_path / "training" / "ep_start_end_ids.npy")
    assert len(ids) == len(tasks)


def test_collections_with_other_camera_sizes_in_one_process_do_not_share_an_env(tmp_path):
    """A worker's cached env must match the collection's settings (sizes were once ignored)."""
    small = CollectConfig(out=str(tmp_path / "small"), scenes=["A"], tasks=["turn_on_led"],
                                   episodes_per_task=1, static_size=(32, 32), gripper_size=(16, 16), max_steps=150)
    large = small.replace(out=str(tmp_path / "large"), static_size=(40, 40), gripper_size=(20, 20))
    for cfg in (small, large):
        split = collect(cfg, progress=False)
        with np.load(sorted(split.glob("episode_*.npz"))[0]) as frame:
            assert frame["rgb_static"].shape == (*cfg.static_size, 3)
            assert frame["rgb_gripper"].shape == (*cfg.gripper_size, 3)


def test_a_unit_being_written_never_looks_like_a_finished_unit(tmp_path, monkeypatch):
    """A write interrupted before its rename leaves no file that unit-name patterns (scene_*.npz) see."""
    from robobert import files
    from robobert.sim import calvin_format

    def interrupted(src, dst):
        assert Path(src).name.startswith(".") and Path(src).is_file()  # written under a hidden name first
        raise KeyboardInterrupt

    monkeypatch.setattr(files.os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        calvin_format.save_unit(tmp_path / "C_0003.npz", None)
    assert not list(tmp_path.glob("C_*.npz"))
    assert not list(tmp_path.iterdir()), "the temporary file is removed"


def test_collect_refuses_a_split_folder_it_did_not_write(tmp_path, capsys):
    from robobert.data import SyntheticSpec, make_calvin_dataset

    split = make_calvin_dataset(tmp_path / "data" / "training", SyntheticSpec(n_episodes=1, frames_per_episode=12,
                                                                            window=8, static_size=16, gripper_size=12))
    before = {p: p.read_bytes() for p in split.rglob("*") if p.is_file()}
    proc = _run_collect(tmp_path / "data")
    assert proc.returncode == 2 and "did not write" in proc.stderr and "--overwrite" in proc.stderr
    assert {p: p.read_bytes() for p in split.rglob("*") if p.is_file()} == before
    cfg = CollectConfig(out=str(tmp_path / "data"), scenes=("A",), tasks=("open_drawer",), episodes_per_task=1,
                        static_size=(32, 32), gripper_size=(16, 16))
    with pytest.raises(ValueError, match="holds a CALVIN split this recorder did not write"):
        collect(cfg, progress=False)
    root = collect(cfg, progress=False, overwrite=True)
    assert "--overwrite: deleting" in capsys.readouterr().err and (root / ".written.json").is_file()
    with np.load(root / "episode_0000000.npz") as npz:
        assert "rgb_tactile" not in npz.files and npz["rgb_static"].shape == (32, 32, 3)  # recorded anew
    assert collect(cfg, progress=False) == root  # its own folder: resumes without --overwrite
