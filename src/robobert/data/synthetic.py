"""Small synthetic datasets in CALVIN's exact on-disk format, for tests and benchmarks.

Frames are deterministic functions of the seed and frame index (a moving square over a per-scene
background, with seeded noise), so a conversion can be checked byte for byte against the npz files.
The annotations cover chosen windows of each episode; tasks and sentences are the generator's own.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from robobert.data.calvin import ANNOTATION_FILE, frame_path

SYNTHETIC_TASKS: dict[str, tuple[str, ...]] = {
    "open_drawer": ("open the drawer", "pull the handle to open the drawer", "grasp the drawer and open it"),
    "close_drawer": ("close the drawer", "push the drawer shut", "slide the drawer in"),
    "turn_on_led": ("turn on the led", "press the button to light the led", "switch the led on"),
    "lift_red_block_table": ("lift the red block", "pick up the red block from the table", "grab the red block"),
    "move_slider_left": ("move the slider to the left", "slide the door left", "push the sliding door left"),
}


@dataclasses.dataclass
class SyntheticSpec:
    """What :func:`make_calvin_dataset` writes."""

    n_episodes: int = 4
    frames_per_episode: int = 40
    window: int = 16
    """Frames per annotation window."""
    stride: int = 20
    """Frame gap between the starts of consecutive annotation windows of an episode."""
    static_size: int = 200
    gripper_size: int = 84
    scenes: tuple[str, ...] = ()
    """Scene letters; episodes are spread over them in order and ``scene_info.npy`` is written."""
    full_keys: bool = True
    """Also write the keys training ignores (tactile, depth, absolute actions), as CALVIN does."""
    compressed: bool = True
    """``np.savez_compressed`` frames (small test data); False: ``np.savez``, uncompressed, as CALVIN writes them."""
    first_frame: int = 0
    """Global index of the first frame (CALVIN splits do not start at 0)."""
    seed: int = 0


def _image(rng: np.random.Generator, size: int, frame: int, scene: int) -> np.ndarray:
    """``(size, size, 3) uint8``: scene-coloured background, a square moving with ``frame``, noise."""
    img = np.empty((size, size, 3), np.uint8)
    img[...] = np.array([40 + 50 * scene, 90, 160 - 30 * scene], np.uint8)
    s = max(2, size // 8)
    y = (frame * 3) % (size - s)
    x = (frame * 5 + 7 * scene) % (size - s)
    img[y:y + s, x:x + s] = (230, 60, 50)
    img ^= rng.integers(0, 16, size=img.shape, dtype=np.uint8)
    return img


def write_frame(root: Path, f: int, spec: SyntheticSpec, scene_idx: int) -> None:
    """Write ``episode_{f:07d}.npz``; its content depends only on ``(spec.seed, f, scene_idx)``."""
    rng = np.random.default_rng((spec.seed, f))
    robot_obs = rng.normal(size=15).astype(np.float32)
    rel = np.clip(rng.normal(scale=0.5, size=7), -1, 1).astype(np.float32)
    rel[6] = 1.0 if (f // 7) % 2 == 0 else -1.0
    arrays = {
        "rgb_static": _image(rng, spec.static_size, f, scene_idx),
        "rgb_gripper": _image(rng, spec.gripper_size, f + 11, scene_idx),
        "rel_actions": rel,
        "robot_obs": robot_obs,
        "scene_obs": rng.normal(size=24).astype(np.float32),
    }
    if spec.full_keys:
        arrays["actions"] = np.concatenate([robot_obs[:6], rel[6:]]).astype(np.float32)
        arrays["rgb_tactile"] = np.zeros((160, 120, 6), np.uint8)
        arrays["depth_static"] = np.full((spec.static_size,) * 2, 1.5, np.float32)
        arrays["depth_gripper"] = np.full((spec.gripper_size,) * 2, 0.2, np.float32)
    (np.savez_compressed if spec.compressed else np.savez)(frame_path(root, f), **arrays)


def make_calvin_dataset(root: str | Path, spec: SyntheticSpec | None = None, workers: int = 1,
                        progress: bool = False) -> Path:
    """Write a CALVIN-format split folder at ``root`` and return it.

    Layout: ``episode_XXXXXXX.npz`` per frame, ``ep_start_end_ids.npy``, ``lang_annotations/
    auto_lang_ann.npy`` and, when ``spec.scenes`` is set, ``scene_info.npy``. ``workers`` threads
    compress frames in parallel (the output does not depend on it).
    """
    from concurrent.futures import ThreadPoolExecutor

    from tqdm.auto import tqdm

    spec = spec or SyntheticSpec()
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    tasks = list(SYNTHETIC_TASKS)
    episodes, windows, sentences, task_names, jobs = [], [], [], [], []
    scene_ranges: dict[str, list[int]] = {}
    frame = spec.first_frame
    for ep in range(spec.n_episodes):
        scene_idx = ep * len(spec.scenes) // spec.n_episodes if spec.scenes else 0
        start = frame
        end = start + spec.frames_per_episode - 1
        jobs += [(f, scene_idx) for f in range(start, end + 1)]
        episodes.append((start, end))
        if spec.scenes:
            name = f"calvin_scene_{spec.scenes[scene_idx]}"
            r = scene_ranges.setdefault(name, [start, end])
            r[1] = end
        w0 = start
        while w0 + spec.window - 1 <= end:
            task = tasks[len(windows) % len(tasks)]
            pool = SYNTHETIC_TASKS[task]
            windows.append((w0, w0 + spec.window - 1))
            sentences.append(pool[len(windows) % len(pool)])
            task_names.append(task)
            w0 += spec.stride
        frame = end + 1
    with ThreadPoolExecutor(max(1, workers)) as ex, \
            tqdm(total=len(jobs), desc="synthetic CALVIN", unit="frame", disable=not progress) as bar:
        for _ in ex.map(lambda j: write_frame(root, j[0], spec, j[1]), jobs):
            bar.update()
    np.save(root / "ep_start_end_ids.npy", np.array(episodes, dtype=np.int64))
    (root / ANNOTATION_FILE).parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(spec.seed)
    ann = {
        "info": {"episodes": [], "indx": windows},
        "language": {"ann": sentences, "task": task_names,
                     "emb": rng.normal(size=(len(windows), 1, 384)).astype(np.float32)},
    }
    np.save(root / ANNOTATION_FILE, ann, allow_pickle=True)
    if spec.scenes:
        np.save(root / "scene_info.npy", {k: list(v) for k, v in scene_ranges.items()}, allow_pickle=True)
    return root
