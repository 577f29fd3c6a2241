"""Training windows, the episode split, language pools and build_datasets on a converted store."""

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from robobert.data import (DataConfig, DataError, LanguagePool, Store, SyntheticSpec, WindowShape, build_datasets,
                           convert, make_calvin_dataset, split_by_episode, standard_sentence, window_index)
from robobert.data.store import StoredAnnotation
from robobert.data.synthetic import SYNTHETIC_TASKS

CAMS = ("rgb_static", "rgb_gripper")
W = WindowShape(cameras=CAMS, n_obs_steps=2, horizon=16)

SPEC = SyntheticSpec(n_episodes=6, frames_per_episode=30, window=12, stride=10, static_size=20,
                     gripper_size=10, scenes=("A", "B", "C"))


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Store:
    root = tmp_path_factory.mktemp("w")
    src = make_calvin_dataset(root / "training", SPEC)
    return convert(src, root / "store", progress=False)


def _ann(start, length, episode=0, task="open_drawer"):
    return StoredAnnotation(start=start, length=length, task=task, sentence="s", episode=episode, scene=None,
                            frame_start=start)


def test_window_index_pad_and_drop():
    a = [_ann(10, 12)]
    pad = window_index(a, n_obs_steps=2, horizon=5, window_end="pad")
    assert pad[:, 1].tolist() == list(range(11, 22))  # t from s+To-1 to e
    drop = window_index(a, n_obs_steps=2, horizon=5, window_end="drop")
    assert drop[:, 1].tolist() == list(range(11, 19))  # t-To+T <= e  ->  t <= 21-5+2
    assert len(window_index([_ann(0, 3)], 2, 16, "drop")) == 0
    with pytest.raises(ValueError, match="window_end"):
        window_index(a, 2, 5, "wrap")


def test_sample_follows_the_index_convention(store):
    cfg = DataConfig(path=str(store.path), val_fraction=0.0)
    train, val = build_datasets(cfg, WindowShape(cameras=CAMS, n_obs_steps=2, horizon=16))
    assert val is None
    rows = {int(t): k for k, (_, t) in enumerate(train.index)}
    a = train.annotations[0]
    t = a.start + 3
    item = train[rows[t]]
    np.testing.assert_array_equal(item["images"]["rgb_static"].numpy(), store.array("rgb_static")[t - 1:t + 1])
    np.testing.assert_array_equal(item["images"]["rgb_gripper"].numpy(), store.array("rgb_gripper")[t - 1:t + 1])
    np.testing.assert_array_equal(item["proprio"].numpy(), store.array("robot_obs")[t - 1:t + 1])
    n_real = a.end - (t - 1) + 1  # 12-frame window: only 10 actions left from t-1
    assert n_real == 10
    np.testing.assert_array_equal(item["actions"][:n_real].numpy(), store.array("actions")[t - 1:t - 1 + n_real])
    np.testing.assert_array_equal(item["actions"][n_real:].numpy(),
                                  np.repeat(store.array("actions")[a.end][None], 16 - n_real, 0))
    assert item["action_is_pad"].tolist() == [False] * n_real + [True] * (16 - n_real)
    assert item["task"] == a.task and item["instruction"] == standard_sentence(a.task)


def test_the_proprio_is_the_policys_selection_of_robot_obs(store):
    """A policy with proprio_dim P sees robot_obs[:P], or the values its proprio_indices name, in training as
    in the evaluation (``env_obs_to_policy_obs``)."""
    from robobert.evaluate.policies import env_obs_to_policy_obs
    from robobert.policy import PolicyConfig
    from robobert.train.config import data_for_policy
    robot_obs = store.array("robot_obs")
    for policy, index in ((PolicyConfig(cameras=CAMS, proprio_dim=7), [0, 1, 2, 3, 4, 5, 6]),
                          (PolicyConfig(cameras=CAMS, proprio_dim=3, proprio_indices=(2, 6, 14)), [2, 6, 14])):
        cfg = data_for_policy(DataConfig(path=str(store.path), val_fraction=0.0, use_proprio=False), policy)
        assert cfg.use_proprio and list(cfg.proprio_indices) == index
        train, _ = build_datasets(cfg, W)
        t = int(train.index[5][1])
        np.testing.assert_array_equal(train[5]["proprio"].numpy(), robot_obs[t - 1:t + 1][:, index])
        obs = {"rgb_obs": {c: np.zeros((4, 4, 3), np.uint8) for c in CAMS}, "robot_obs": robot_obs[t]}
        np.testing.assert_array_equal(env_obs_to_policy_obs(obs, CAMS, policy.proprio_selection())["proprio"],
                                      robot_obs[t][index])
    with pytest.raises(ValueError, match="must lie in"):
        build_datasets(cfg.replace(proprio_indices=(2, 15)), W)
    with pytest.raises(Exception, match="proprio_indices"):
        PolicyConfig(cameras=CAMS, proprio_dim=2, proprio_indices=(2, 3, 4))


def test_drop_keeps_only_complete_windows(store):
    cfg = DataConfig(path=str(store.path), window_end="drop", val_fraction=0.0)
    train, _ = build_datasets(cfg, WindowShape(cameras=CAMS, n_obs_steps=2, horizon=8))
    assert len(train) == len(train.annotations) * (12 - 8 + 1)
    assert not any(bool(train[i]["action_is_pad"].any()) for i in range(len(train)))


def test_episode_split_is_disjoint_and_deterministic(store):
    anns = store.annotations
    tr, va = split_by_episode(anns, 0.34, seed=3)
    assert sorted(tr + va) == list(range(len(anns)))
    assert {anns[i].episode for i in tr}.isdisjoint({anns[i].episode for i in va})
    assert len({anns[i].episode for i in va}) == 2  # round(0.34 * 6)
    assert split_by_episode(anns, 0.34, seed=3) == (tr, va)
    others = {tuple(split_by_episode(anns, 0.34, seed=s)[1]) for s in range(8)}
    assert len(others) > 1  # the seed matters
    assert split_by_episode(anns, 0.0, seed=0) == (list(range(len(anns))), [])


def test_build_datasets_contract_layout_through_dataloader(store):
    cfg = DataConfig(path=str(store.path), val_fraction=0.34, seed=1)
    train, val = build_datasets(cfg, W, language="natural")
    assert {a.episode for a in train.annotations}.isdisjoint({a.episode for a in val.annotations})
    batch = next(iter(DataLoader(train, batch_size=4, shuffle=True, num_workers=2)))
    assert batch["images"]["rgb_static"].shape == (4, 2, 20, 20, 3)
    assert batch["images"]["rgb_static"].dtype == torch.uint8
    assert batch["images"]["rgb_gripper"].shape == (4, 2, 10, 10, 3)
    assert batch["actions"].shape == (4, 16, 7) and batch["actions"].dtype == torch.float32
    assert batch["action_is_pad"].shape == (4, 16) and batch["action_is_pad"].dtype == torch.bool
    assert batch["proprio"].shape == (4, 2, 15)
    assert isinstance(batch["instruction"], list) and len(batch["instruction"]) == 4
    assert isinstance(batch["task"], list) and all(t in SYNTHETIC_TASKS for t in batch["task"])
    for k in ("min", "max", "mean", "std"):
        np.testing.assert_array_equal(train.action_stats[k], store.action_stats[k])


def test_language_pools():
    anns = [("rotate_red_block_left", "turn the red block left"), ("rotate_red_block_left", "rotate it left"),
            ("open_drawer", "open the drawer")]
    std = LanguagePool(anns, "standard")
    assert std["rotate_red_block_left"] == ("rotate red block left",)
    nat = LanguagePool(anns, "natural")
    assert nat["rotate_red_block_left"] == ("rotate it left", "turn the red block left")
    both = LanguagePool(anns, "natural+standard")
    assert set(both["rotate_red_block_left"]) == {"rotate it left", "turn the red block left",
                                                  "rotate red block left"}
    ex = LanguagePool(anns, "natural", exclude=["rotate it left"])
    assert ex["rotate_red_block_left"] == ("turn the red block left",)
    with pytest.raises(ValueError, match="every sentence of task 'open_drawer' is excluded"):
        LanguagePool(anns, "natural", exclude=["open the drawer"])
    with pytest.raises(ValueError, match="unknown language mode"):
        LanguagePool(anns, "fancy")
    with pytest.raises(KeyError, match="close_drawer"):
        nat["close_drawer"]


def test_natural_pool_comes_from_training_annotations_and_respects_exclusion(store):
    cfg = DataConfig(path=str(store.path), val_fraction=0.34, seed=1)
    train, val = build_datasets(cfg, W, language="natural")
    train_sentences = {(a.task, a.sentence) for a in train.annotations}
    for task in train.pool.tasks:
        assert set(train.pool[task]) == {s for t, s in train_sentences if t == task}
    banned = sorted(train.pool.sentences())[0]
    train2, val2 = build_datasets(cfg, W, language="natural+standard", exclude=[banned])
    assert banned not in train2.pool.sentences() and (val2 is None or banned not in val2.pool.sentences())
    seen = {train2[i]["instruction"] for i in range(len(train2))}
    assert banned not in seen and seen <= train2.pool.sentences()
    assert any(s == standard_sentence(t) for t in train2.pool.tasks for s in train2.pool[t])


def test_scene_filter_at_load_time(store):
    train, _ = build_datasets(DataConfig(path=str(store.path), scenes=("A", "C"), val_fraction=0.0), W)
    assert {a.scene for a in train.annotations} == {"calvin_scene_A", "calvin_scene_C"}


def test_clear_errors(store, tmp_path):
    with pytest.raises(DataError, match="not a converted store"):
        build_datasets(DataConfig(path=str(tmp_path)), W)
    with pytest.raises(DataError, match="store not found"):
        build_datasets(DataConfig(path=str(tmp_path / "missing")), W)
    with pytest.raises(ValueError, match="cameras"):
        build_datasets(DataConfig(path=str(store.path)), W.replace(cameras=("rgb_static", "depth")))
    with pytest.raises(DataError, match="no training window fits"):
        build_datasets(DataConfig(path=str(store.path), window_end="drop", val_fraction=0.0),
                       W.replace(horizon=20))
    from robobert.config import ConfigError

    with pytest.raises(ConfigError, match="horizon"):
        WindowShape(cameras=CAMS, n_obs_steps=4, horizon=2)


def test_data_config_round_trips_json(tmp_path):
    cfg = DataConfig(path="x", scenes=("A", "B"), exclude_sentences=("a b",))
    cfg.save(tmp_path / "d.json")
    assert DataConfig.load(tmp_path / "d.json") == cfg
    old = {**cfg.to_dict(), "cameras": ["rgb_static"], "n_obs_steps": 3, "horizon": 8}  # saved by older versions
    assert DataConfig.from_dict(old) == cfg


def test_windows_are_read_from_the_policy_config(store):
    from robobert.policy import make_preset

    policy = make_preset("tiny", cameras=("rgb_static",), n_obs_steps=3, horizon=12, n_action_steps=4)
    assert WindowShape.of(policy) == WindowShape(cameras=("rgb_static",), n_obs_steps=3, horizon=12)
    train, _ = build_datasets(DataConfig(path=str(store.path), val_fraction=0.0), policy)
    item = train[0]
    assert set(item["images"]) == {"rgb_static"} and item["images"]["rgb_static"].shape[0] == 3
    assert item["actions"].shape[0] == 12 and (train.n_obs_steps, train.horizon) == (3, 12)


def test_store_pickles_without_its_arrays(store):
    import pickle

    store.array("rgb_static")  # opened in this process
    blob = pickle.dumps(store)
    assert len(blob) < 100_000 < store.array("rgb_static").nbytes
    again = pickle.loads(blob)
    np.testing.assert_array_equal(again.get("rgb_static", 3, 5), store.array("rgb_static")[3:5])


def test_dataloader_with_spawned_workers(store):
    train, _ = build_datasets(DataConfig(path=str(store.path), val_fraction=0.0), W)
    loader = DataLoader(train, batch_size=3, num_workers=1, multiprocessing_context="spawn")
    batch = next(iter(loader))
    np.testing.assert_array_equal(batch["actions"][0].numpy(), train[0]["actions"].numpy())


def test_separate_validation_store(store, tmp_path):
    val_src = make_calvin_dataset(tmp_path / "validation", SyntheticSpec(n_episodes=1, frames_per_episode=30,
                                                                         window=12, stride=10, static_size=20,
                                                                         gripper_size=10, seed=5))
    val_store = convert(val_src, tmp_path / "val_store", progress=False)  # one scene, no scene_info
    cfg = DataConfig(path=str(store.path), val_path=str(val_store.path), scenes=("A", "B"), val_fraction=0.5)
    train, val = build_datasets(cfg, W)
    assert len(train.annotations) == sum(a.scene in ("calvin_scene_A", "calvin_scene_B") for a in store.annotations)
    assert val.frames is not train.frames and len(val.annotations) == len(val_store.annotations)
    np.testing.assert_array_equal(val[0]["actions"][0].numpy(), val_store.array("actions")[0])


def test_boundary_windows_of_a_subtask_after_another_are_repeated():
    from robobert.data.windows import follows_another, repeat_boundaries
    # episode 0: two subtasks back to back, then one after a gap; episode 1 starts where episode 0's first ends
    anns = [_ann(0, 10), _ann(10, 10), _ann(25, 10), _ann(10, 10, episode=1)]
    assert follows_another(anns).tolist() == [False, True, False, False]
    idx = window_index(anns, n_obs_steps=2, horizon=4, window_end="pad")
    out = repeat_boundaries(idx, anns, n_obs_steps=2, frames=3, repeats=3)
    extra = out[len(idx):]
    # the 2nd annotation's windows whose first observation row is 10, 11 or 12 come twice more
    assert len(out) == len(idx) + 2 * 3 and set(extra[:, 0].tolist()) == {1}
    assert sorted((extra[:, 1] - 1).tolist()) == [10, 10, 11, 11, 12, 12]
    np.testing.assert_array_equal(out[:len(idx)], idx)
    np.testing.assert_array_equal(repeat_boundaries(idx, anns, 2, frames=3, repeats=1), idx)
    np.testing.assert_array_equal(repeat_boundaries(idx, anns, 2, frames=0, repeats=3), idx)
    with pytest.raises(ValueError, match="repeats"):
        repeat_boundaries(idx, anns, 2, frames=3, repeats=0)
    with pytest.raises(Exception, match="boundary_repeats"):
        DataConfig(path="x", boundary_repeats=0)


def test_build_datasets_repeats_boundary_windows_in_training_only(tmp_path):
    spec = SyntheticSpec(n_episodes=4, frames_per_episode=30, window=10, stride=10, static_size=20,
                         gripper_size=10, scenes=("A",))  # annotations back to back: [0, 9], [10, 19], [20, 29]
    store = convert(make_calvin_dataset(tmp_path / "training", spec), tmp_path / "store", progress=False)
    shape = WindowShape(cameras=CAMS, n_obs_steps=1, horizon=4)
    base_cfg = DataConfig(path=str(store.path), val_fraction=0.25, use_proprio=False)
    base, base_val = build_datasets(base_cfg, shape)
    more, more_val = build_datasets(base_cfg.replace(boundary_frames=4, boundary_repeats=3), shape)
    follows = sum(1 for a in base.annotations if any(b.episode == a.episode and b.end == a.start - 1
                                                     for b in base.annotations))
    assert follows > 0 and len(more) == len(base) + follows * 4 * 2
    assert len(more_val) == len(base_val)  # validation windows are never repeated
    t = int(more.index[len(base)][1])  # a repeated window is an ordinary sample of its row
    np.testing.assert_array_equal(more[len(base)]["images"]["rgb_static"].numpy(),
                                  store.array("rgb_static")[t:t + 1])


def test_the_train_command_line_sets_the_boundary_repeats(tmp_path):
    import argparse

    from robobert.train.commands import build_run_config, register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["train", "--out", str(tmp_path), "--data", str(tmp_path), "--boundary-repeats", "3"])
    assert build_run_config(args).data.boundary_repeats == 3
    args = parser.parse_args(["train", "--out", str(tmp_path), "--data", str(tmp_path)])
    assert build_run_config(args).data.boundary_repeats == 1


def test_the_train_command_line_sets_the_proprio_dim(tmp_path):
    """``--proprio-dim P`` gives the policy P proprio values and the data the same prefix of robot_obs."""
    import argparse

    from robobert.train.commands import build_run_config, register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    cfg = build_run_config(parser.parse_args(["train", "--out", str(tmp_path), "--data", str(tmp_path),
                                              "--proprio-dim", "7"]))
    assert cfg.policy.proprio_dim == 7 and cfg.data.use_proprio and list(cfg.data.proprio_indices) == list(range(7))
    cfg = build_run_config(parser.parse_args(["train", "--out", str(tmp_path), "--data", str(tmp_path),
                                              "--proprio-indices", "2,3,4,5,6"]))
    assert cfg.policy.proprio_dim == 5 and list(cfg.data.proprio_indices) == [2, 3, 4, 5, 6]
    cfg = build_run_config(parser.parse_args(["train", "--out", str(tmp_path), "--data", str(tmp_path)]))
    assert cfg.policy.proprio_dim == 0 and not cfg.data.use_proprio
