"""``robobert sim-preview`` writes both cameras of each scene, and the scenes really differ."""

import numpy as np
from PIL import Image

from robobert.cli import main


def test_sim_preview_writes_pngs_of_distinct_scenes(tmp_path, capsys):
    assert main(["sim-preview", str(tmp_path), "--scenes", "A,D", "--static-size", "64", "--gripper-size", "32"]) == 0
    names = {p.name for p in tmp_path.glob("*.png")}
    assert {"scene_A_static.png", "scene_A_gripper.png", "scene_D_static.png", "scene_D_gripper.png",
            "scenes.png"} <= names
    a = np.asarray(Image.open(tmp_path / "scene_A_static.png"))
    d = np.asarray(Image.open(tmp_path / "scene_D_static.png"))
    assert a.shape == d.shape == (64, 64, 3)
    assert np.abs(a.astype(int) - d.astype(int)).mean() > 10  # colours, textures, layout differ
    assert "scene_A_static.png" in capsys.readouterr().out
