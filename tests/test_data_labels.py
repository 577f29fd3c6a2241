"""Object labels through the pipeline: recorded layout -> CALVIN folder -> convert -> store -> samples."""

import json

import numpy as np
import pytest

from robobert.data import DataConfig, WindowShape, build_datasets, convert

WINDOWS = WindowShape(cameras=("rgb_static", "rgb_gripper"), n_obs_steps=2, horizon=16)
from robobert.data.calvin import CalvinSource, frame_path
from robobert.data.labels import (CALVIN_STATIC_PROJECTION, CALVIN_STATIC_VIEW, LAYOUT_FILE, label_key, mirror_labels,
                                  project)
from robobert.sim.objects import frame_labels
from robobert.task_model import OBJECTS
from robobert.sim.recorder import CollectConfig, collect
from robobert.sim.scenes import get_scene, random_layout, with_layout

SIZES = {"rgb_static": (48, 48), "rgb_gripper": (32, 32)}


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("labelled")
    cfg = CollectConfig(out=str(out), scenes=["A", "C"], tasks=["turn_on_led"], episodes_per_task=1,
                        static_size=SIZES["rgb_static"], gripper_size=SIZES["rgb_gripper"], max_steps=150,
                        fixture_jitter=0.08, fixture_swap=1.0)
    return collect(cfg, progress=False)


def test_the_recording_keeps_each_units_layout(recording):
    data = json.loads((recording / LAYOUT_FILE).read_text())
    ids = np.load(recording / "ep_start_end_ids.npy")
    assert [u["frames"] for u in data["units"]] == ids.tolist()
    for unit in data["units"]:
        base = get_scene(unit["scene"])
        spec = with_layout(base, unit["layout"])
        assert spec.button_xy != base.button_xy  # jittered and swapped: near the scene's switch place
        assert np.hypot(*np.subtract(spec.button_xy, base.switch_xy)) <= 0.08 * np.sqrt(2) + 1e-9


def test_labels_survive_convert(recording, tmp_path):
    source = CalvinSource(recording)
    assert source.label_objects() == OBJECTS
    store = convert(recording, tmp_path / "store", progress=False)
    assert store.objects == OBJECTS
    layout = json.loads((recording / LAYOUT_FILE).read_text())["units"]
    ids = np.load(store.path / "frame_ids.npy")
    for cam, (h, w) in SIZES.items():
        labels = store.array(label_key(cam))
        assert labels.shape == (store.n_frames, len(OBJECTS), 3) and labels.dtype == np.float32
    for row in (0, store.n_frames // 2, store.n_frames - 1):
        fid = int(ids[row])
        unit = next(u for u in layout if u["frames"][0] <= fid <= u["frames"][1])
        spec = with_layout(get_scene(unit["scene"]), unit["layout"])
        with np.load(frame_path(recording, fid)) as npz:
            want = frame_labels(spec, npz["scene_obs"], npz["robot_obs"], SIZES)
        for cam in SIZES:
            assert np.allclose(store.array(label_key(cam))[row], want[cam], atol=1e-3)
    static = store.array(label_key("rgb_static"))
    assert (static[:, :, 2] == 1).mean() > 0.9  # the static camera sees nearly everything
    # the button's label moves with the layout: it differs from where the scene's own button projects
    base = frame_labels(get_scene("A"), np.zeros(24), np.zeros(15), {"rgb_static": SIZES["rgb_static"]})
    assert np.abs(static[0, OBJECTS.index("button"), :2] - base["rgb_static"][OBJECTS.index("button"), :2]).max() > 3


def test_samples_carry_labels_and_the_instructions_object(recording, tmp_path):
    store = convert(recording, tmp_path / "store", progress=False)
    train, _ = build_datasets(DataConfig(path=str(store.path), val_fraction=0.0, use_proprio=False), WINDOWS, "natural")
    item = train[5]
    assert item["object_labels"]["rgb_static"].shape == (2, len(OBJECTS), 3)
    assert OBJECTS[int(item["target_object"])] == "button"  # turn_on_led names the button
    lab = np.array([[[10.0, 5.0, 1.0], [0.0, 0.0, -1.0]]], np.float32)
    assert mirror_labels(lab, 48).tolist() == [[[38.0, 5.0, 1.0], [0.0, 0.0, -1.0]]]


def test_a_calvin_folder_gets_the_blocks_and_the_gripper_in_the_static_camera_and_nothing_else(recording, tmp_path):
    import shutil

    import pybullet

    copy = tmp_path / "calvin_like"
    shutil.copytree(recording, copy)
    for extra in (LAYOUT_FILE, "object_labels_rgb_static.npy", "object_labels_rgb_gripper.npy"):
        (copy / extra).unlink()
    store = convert(copy, tmp_path / "store", progress=False)
    assert store.objects == OBJECTS
    static, gripper = store.array(label_key("rgb_static")), store.array(label_key("rgb_gripper"))
    blocks = [OBJECTS.index(b) for b in ("red_block", "blue_block", "pink_block")]
    hand = OBJECTS.index("gripper")
    others = [i for i in range(len(OBJECTS)) if i not in (*blocks, hand)]
    assert (static[:, others, 2] == -1).all() and (gripper[..., 2] == -1).all()
    # the constants are PyBullet's matrices of CALVIN's static camera configuration
    view = pybullet.computeViewMatrix((2.871459009488717, -2.166602199425597, 2.555159848480571),
                                      (-0.026242351159453392, -0.0302329882979393, 0.3920000493526459),
                                      (0.4041403970338857, 0.22629790978217404, 0.8862616969685161))
    assert np.allclose(view, CALVIN_STATIC_VIEW, atol=1e-6)
    assert np.allclose(pybullet.computeProjectionMatrixFOV(10.0, 1.0, 0.01, 10.0), CALVIN_STATIC_PROJECTION, atol=1e-6)
    scene = store.array("scene_obs")
    want = project(scene[:, 12:15], CALVIN_STATIC_VIEW, CALVIN_STATIC_PROJECTION, SIZES["rgb_static"])
    assert np.array_equal(static[:, blocks[1]], want)
    tcp = project(store.array("robot_obs")[:, :3], CALVIN_STATIC_VIEW, CALVIN_STATIC_PROJECTION, SIZES["rgb_static"])
    assert np.array_equal(static[:, hand], tcp) and tcp[:, 2].all()  # the play table's hand stays in view


def test_a_source_without_labels_converts_and_samples_without_them(recording, tmp_path):
    store = convert(recording, tmp_path / "store", progress=False, source=CalvinSource(recording, labels=False))
    assert store.objects == () and not any(k.startswith("labels_") for k in store.keys)
    train, _ = build_datasets(DataConfig(path=str(store.path), val_fraction=0.0), WINDOWS, "natural")
    assert "object_labels" not in train[0]


def test_the_augmenter_says_which_frames_its_geometry_moved():
    import torch

    from robobert.data import AugmentConfig, Augmenter

    batch = {"images": {"rgb_static": torch.zeros(3, 2, 16, 16, 3, dtype=torch.uint8)}}
    gen = torch.Generator().manual_seed(0)
    plain = Augmenter(AugmentConfig.none()).images(batch, gen)
    assert "warped" not in plain and "translate_shift" not in plain
    cfg = AugmentConfig.none().replace(rotate=True, rotate_prob=1.0, translate=True)
    out = Augmenter(cfg).images(batch, gen)
    assert out["warped"]["rgb_static"].shape == (3, 2) and bool(out["warped"]["rgb_static"].all())
    assert out["translate_shift"]["rgb_static"].shape == (3, 2)
