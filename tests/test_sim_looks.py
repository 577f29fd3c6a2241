"""Random looks of the play table: ``robobert.sim.looks.paint`` and ``robobert collect --random-looks``."""

import json

import numpy as np
import pytest

from robobert.config import ConfigError
from robobert.sim.env import PlayTableEnv
from robobert.sim.looks import is_painted, paint
from robobert.sim.objects import frame_labels
from robobert.sim.recorder import CollectConfig, collect
from robobert.task_model import OBJECTS

from pixels import reddish

SIZE = (48, 48)


def test_paint_changes_the_table_and_the_fixture_bodies_but_not_what_names_an_object():
    with PlayTableEnv("B", static_size=SIZE, gripper_size=(32, 32)) as env:
        assert not is_painted(env)
        before = env.render()["rgb_static"]
        lab = frame_labels(env.spec, env.scene_obs(), env.robot_obs(), {"rgb_static": SIZE})["rgb_static"]
        paint(env, np.random.default_rng(0))
        assert is_painted(env)
        painted = env.render()["rgb_static"]
        cap = OBJECTS.index("button")
        x, y = int(lab[cap, 0]), int(lab[cap, 1])
        assert np.array_equal(painted[y, x], before[y, x]) and reddish(painted[y, x])  # the cap keeps its red
        assert np.abs(painted.astype(int) - before.astype(int)).mean() > 5  # the table and the bodies changed
        paint(env, None)
        assert not is_painted(env)
        assert np.array_equal(env.render()["rgb_static"], before)  # the scene's own colours back


def _episodes(root):
    """-> one dict of stacked arrays per recorded unit (its frames in order)."""
    out = []
    for first, last in np.load(root / "ep_start_end_ids.npy"):
        frames = [np.load(root / f"episode_{i:07d}.npz") for i in range(first, last + 1)]
        out.append({k: np.stack([f[k] for f in frames]) for k in ("rgb_static", "rgb_gripper", "rel_actions",
                                                                  "robot_obs", "scene_obs")})
    return out


def test_collect_with_random_looks_paints_some_units_and_keeps_what_they_do(tmp_path):
    common = dict(scenes=["B"], tasks=["turn_on_led"], episodes_per_task=4, static_size=SIZE, gripper_size=(16, 16),
                  max_steps=200)
    runs = {p: _episodes(collect(CollectConfig(out=str(tmp_path / str(p)), random_looks=p, **common), progress=False))
            for p in (0.0, 0.5, 1.0)}
    labels = {p: np.load(tmp_path / str(p) / "training" / "object_labels_rgb_static.npy") for p in runs}
    assert all(np.allclose(labels[p], labels[0.0], atol=1e-3) for p in runs)  # a look moves no object
    kinds = []
    for plain, half, painted in zip(runs[0.0], runs[0.5], runs[1.0]):
        # the same states and the same expert in another look (PyBullet's contacts are not bit for bit the same once
        # the visual shapes change: a few frames differ by about 1e-5)
        for k in ("rel_actions", "robot_obs", "scene_obs"):
            assert np.allclose(plain[k], half[k], atol=1e-3) and np.allclose(plain[k], painted[k], atol=1e-3), k
        diff = np.abs(painted["rgb_static"].astype(int) - plain["rgb_static"].astype(int)).mean()
        assert diff > 5  # every unit of the run at 1.0 is painted
        same = {name: np.array_equal(half["rgb_static"], run["rgb_static"]) for name, run in
                (("plain", plain), ("painted", painted))}
        assert sum(same.values()) == 1  # a unit at 0.5 is either in its scene's own look or in its painted one
        kinds.append("plain" if same["plain"] else "painted")
    recorded = {p: [u["painted"] for u in json.loads((tmp_path / str(p) / "training" / "object_layout.json")
                                                     .read_text())["units"]] for p in runs}
    assert recorded == {0.0: [False] * 4, 0.5: [k == "painted" for k in kinds], 1.0: [True] * 4}  # what was painted
    # both kinds, in the order they were recorded in one process: a painted unit does not leave its look behind
    assert set(kinds) == {"plain", "painted"}, kinds
    # a collection without looks after one with them, in the same process (the same cached worker env)
    again = _episodes(collect(CollectConfig(out=str(tmp_path / "again"), **common), progress=False))
    assert all(np.array_equal(a["rgb_static"], b["rgb_static"]) for a, b in zip(again, runs[0.0]))
    with pytest.raises(ValueError, match="random_looks"):  # a resumed collection keeps its looks
        collect(CollectConfig(out=str(tmp_path / "0.5"), random_looks=0.25, **common), progress=False)


def test_bad_random_looks_are_refused():
    for bad in (-0.1, 1.5):
        with pytest.raises(ConfigError, match="random_looks"):
            CollectConfig(random_looks=bad)
