"""The data verbs through the real command line (subprocesses)."""

import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from robobert.data import Store, SyntheticSpec, make_calvin_dataset


def run(*args):
    return subprocess.run([sys.executable, "-m", "robobert.cli", *args], capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def calvin(tmp_path_factory):
    spec = SyntheticSpec(n_episodes=2, frames_per_episode=30, window=12, stride=10, static_size=24,
                         gripper_size=12, scenes=("A", "B"))
    return make_calvin_dataset(tmp_path_factory.mktemp("cli") / "training", spec)


def test_convert_and_preview(calvin, tmp_path):
    r = run("convert", str(calvin), str(tmp_path / "st"), "--scenes", "B", "--quiet")
    assert r.returncode == 0, r.stderr
    assert "2 annotated windows" in r.stdout
    store = Store(tmp_path / "st", verify=True)
    assert {a.scene for a in store.annotations} == {"calvin_scene_B"}
    r = run("augment-preview", str(tmp_path / "st"), "--out", str(tmp_path / "grid.png"))
    assert r.returncode == 0, r.stderr
    img = np.asarray(Image.open(tmp_path / "grid.png"))
    assert img.shape[0] > 5 * 100 and img.shape[1] == 4 * 160  # 5 rows, 2 cameras x 2 frames
    rows = [img[r * 176 + 16:(r + 1) * 176] for r in range(5)]
    assert all(not np.array_equal(rows[0], rows[i]) for i in range(1, 5))  # each augmentation changes it


def test_convert_errors_exit_nonzero_naming_the_file(calvin, tmp_path, capsys):
    from robobert.cli import main

    bad = tmp_path / "bad"
    import shutil

    shutil.copytree(calvin, bad)
    (bad / "episode_0000005.npz").write_bytes(b"garbage")
    assert main(["convert", str(bad), str(tmp_path / "st"), "--quiet"]) == 2
    assert "episode_0000005.npz" in capsys.readouterr().err
    assert main(["convert", str(tmp_path / "nowhere"), str(tmp_path / "st2"), "--quiet"]) == 2
    assert "nowhere" in capsys.readouterr().err
    assert main(["augment-preview", str(tmp_path / "st"), "--out", str(tmp_path / "g.png")]) == 2
    assert "interrupted" in capsys.readouterr().err
    assert main(["convert", str(calvin), str(tmp_path / "st3"), "--scenes", "Q", "--quiet"]) == 2
    assert "scene 'Q'" in capsys.readouterr().err
