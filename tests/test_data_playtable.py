"""The CALVIN reader serves the built-in play table's recordings (real PyBullet collection)."""

import numpy as np
import pytest

from robobert.data import DataConfig, WindowShape, build_datasets, convert
from robobert.data.calvin import frame_path
from robobert.sim import recorder
from robobert.sim import tasks as tasks_mod


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("play")
    cfg = recorder.CollectConfig(out=str(out), scenes=["A", "B"], tasks=["turn_on_led"], episodes_per_task=1,
                                 static_size=(48, 48), gripper_size=(24, 24), max_steps=150)
    return recorder.collect(cfg, progress=False)


def test_play_table_recording_converts_and_trains(recording, tmp_path):
    store = convert(recording, tmp_path / "store", scenes=("B",), progress=False)
    assert store.annotations and {a.scene for a in store.annotations} == {"calvin_scene_B"}
    ids = np.load(store.path / "frame_ids.npy")
    with np.load(frame_path(recording, int(ids[0]))) as npz:
        assert store.array("rgb_static")[0].tobytes() == npz["rgb_static"].tobytes()
        assert store.array("actions")[0].tobytes() == npz["rel_actions"].tobytes()
    train, _ = build_datasets(DataConfig(path=str(store.path), val_fraction=0.0),
                              WindowShape(cameras=("rgb_static", "rgb_gripper"), n_obs_steps=2, horizon=16),
                              language="natural")
    item = train[0]
    assert item["images"]["rgb_static"].shape == (2, 48, 48, 3)
    assert item["task"] == "turn_on_led"
    assert item["instruction"] in tasks_mod.train_sentences("turn_on_led")
    assert tasks_mod.eval_sentence("turn_on_led") not in train.pool.sentences()
