"""PNG previews of the play table: both cameras of each scene variant, and a side-by-side sheet."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from robobert.sim.env import PlayTableEnv


def write_previews(out: Path, scenes: list[str], seed: int = 0, static_size: tuple[int, int] = (200, 200),
                   gripper_size: tuple[int, int] = (84, 84)) -> list[Path]:
    """Write ``scene_X_static.png``, ``scene_X_gripper.png`` per scene and ``scenes.png`` -> the paths."""
    from PIL import Image

    out.mkdir(parents=True, exist_ok=True)
    paths, tiles = [], []
    for name in scenes:
        with PlayTableEnv(name, seed=seed, static_size=static_size, gripper_size=gripper_size) as env:
            images = env.render()
        for cam, img in images.items():
            path = out / f"scene_{name}_{cam.removeprefix('rgb_')}.png"
            Image.fromarray(img).save(path)
            paths.append(path)
        static = images["rgb_static"]
        grip = np.asarray(Image.fromarray(images["rgb_gripper"]).resize((static.shape[0], static.shape[0])))
        tiles.append(np.concatenate([static, grip], axis=1) if static.shape[0] == grip.shape[0] else static)
    if tiles and all(t.shape == tiles[0].shape for t in tiles):
        sheet = out / "scenes.png"
        Image.fromarray(np.concatenate(tiles, axis=0)).save(sheet)
        paths.append(sheet)
    return paths
