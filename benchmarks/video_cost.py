"""What a rollout video adds to an evaluation step on the play table: the render-only view, the frame
composition and the GIF palette, beside one ``env.step`` with the policy's cameras.

    python benchmarks/video_cost.py --repeats 30

Prints the median of each (ms) and the CPU it ran on. Only the chains given to ``--video`` pay this, and
only on the steps kept (one in two by default).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine_line  # noqa: E402


def _median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--static-size", type=int, default=96)
    ap.add_argument("--gripper-size", type=int, default=84)
    ap.add_argument("--view", default="360x480", help="HxW of the render-only view")
    args = ap.parse_args()

    from robobert.evaluate.envs import PlayTableEvalEnv
    from robobert.evaluate.video import Caption, FrameLayout, _palette_frame, compose_frame
    from robobert.task_model import PLAYTABLE

    view_size = tuple(int(v) for v in args.view.split("x"))
    env = PlayTableEvalEnv("D", static_size=(args.static_size,) * 2, gripper_size=(args.gripper_size,) * 2,
                           view_size=view_size)
    try:
        env.reset_to(PLAYTABLE.initial_states[0], 0)
        action = np.array([0.1, 0, 0, 0, 0, 0, 1], np.float32)
        step = _median_ms(lambda: env.step(action), args.repeats)
        view = env.render()
        render = _median_ms(env.render, args.repeats)
        obs = env.get_obs()
        tasks = ("open_drawer", "turn_on_led", "move_slider_left", "stack_block", "lift_red_block_table")
        sentences = [env.eval_sentence(t) for t in tasks]
        layout = FrameLayout(view.shape[:2], {k: v.shape[:2] for k, v in obs["rgb_obs"].items()}, sentences, tasks)
        caption = Caption(0, tasks, sentence=sentences[0], step=10, max_steps=360)
        compose = _median_ms(lambda: compose_frame(layout, view, obs["rgb_obs"], caption), args.repeats)
        frame = compose_frame(layout, view, obs["rgb_obs"], caption)
        palette = _median_ms(lambda: _palette_frame(frame), args.repeats)
    finally:
        env.close()
    print(f"machine: {machine_line()}")
    print(f"env.step with cameras {args.static_size} + {args.gripper_size}: {step:.1f} ms (median of {args.repeats})")
    print(f"render-only view {view_size[0]}x{view_size[1]}: {render:.1f} ms")
    print(f"compose one {layout.width}x{layout.height} frame: {compose:.1f} ms; GIF palette: {palette:.1f} ms")
    print(f"per kept frame: {render + compose + palette:.1f} ms = {(render + compose + palette) / step:.2f} env steps")


if __name__ == "__main__":
    main()
