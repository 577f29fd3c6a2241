"""Rollout videos: frame layout and size, the caption of a long instruction, and the render-only view
of the play table (which must not change what the policy sees)."""

from __future__ import annotations

import numpy as np
import pytest

from robobert.evaluate.video import (BACKGROUND, GAP, Caption, FrameLayout, VideoRecorder, compose_frame, font,
                                     upscale_nearest, wrap_text)

LONG = ("pick up the small pink block that is lying on the table next to the sliding cabinet, lift it high above "
        "the drawer, turn it slowly to the left twice and then put it down again exactly where it was before")
TASKS = ("lift_pink_block_table", "open_drawer", "turn_on_led", "move_slider_left", "stack_block")


def _cameras(rng, static=96, gripper=84):
    return {"rgb_static": rng.integers(0, 255, (static, static, 3), dtype=np.uint8),
            "rgb_gripper": rng.integers(0, 255, (gripper, gripper, 3), dtype=np.uint8)}


def test_frame_size_and_the_long_instruction_wrapped_in_full():
    rng = np.random.default_rng(0)
    view = rng.integers(0, 255, (360, 480, 3), dtype=np.uint8)
    cams = _cameras(rng)
    layout = FrameLayout(view.shape[:2], {k: v.shape[:2] for k, v in cams.items()}, [LONG, "open the drawer"], TASKS)
    # the policy's 96 and 84 px cameras at twice their size beside the 480x360 view
    assert layout.camera_scale == 2 and layout.view_scale == 1
    assert layout.width == 480 + GAP + 2 * 96
    lines = wrap_text(f"\u201c{LONG}\u201d", layout.text_width, font())
    assert len(lines) >= 2 and layout.instruction_lines == len(lines)
    assert " ".join(lines) == f"\u201c{LONG}\u201d"  # every word kept: nothing cut off
    assert all(font().getlength(line) <= layout.text_width for line in lines)
    frame = compose_frame(layout, view, cams, Caption(7, TASKS, index=0, sentence=LONG, step=12, max_steps=360))
    assert frame.shape == (layout.height, layout.width, 3) and frame.dtype == np.uint8
    assert layout.height % 2 == 0 and layout.width % 2 == 0  # H.264 wants even sizes
    assert np.array_equal(frame[:360, :480], view)
    x, y, w, h = layout.camera_boxes["rgb_gripper"]
    label_rows = 20  # the camera's name is printed over its top rows
    assert (w, h) == (168, 168)
    assert np.array_equal(frame[y + label_rows:y + h, x:x + w], upscale_nearest(cams["rgb_gripper"], 2)[label_rows:])
    # each wrapped line of the instruction is drawn: every text row band of the caption holds bright pixels
    top = layout.caption_top + 6 + layout.line_height
    for i in range(len(lines)):
        band = frame[top + i * layout.line_height: top + (i + 1) * layout.line_height]
        assert (band.max(axis=2) > 200).sum() > 20, f"instruction line {i} is empty"
    # the caption is as tall as the longest instruction of the chain needs, whichever subtask is shown
    short = compose_frame(layout, view, cams, Caption(7, TASKS, index=1, sentence="open the drawer", step=3))
    assert short.shape == frame.shape


def test_caption_names_the_subtask_its_outcome_and_the_chain():
    cap = Caption(3, TASKS, index=1, sentence="open the drawer", step=40, max_steps=360, outcomes=[True])
    head, _ = cap.status()
    assert head == "chain 3  ·  subtask 2/5: open_drawer  ·  step 40/360"
    cap.outcomes.append(False)
    assert cap.status()[0].endswith("FAILED")
    cap.index = 0
    assert cap.status()[0].endswith("SUCCESS")


def test_small_views_are_scaled_up_without_smoothing():
    """--env calvin shows its 200x200 static camera as the view: scaled up by a whole factor, pixel for pixel."""
    rng = np.random.default_rng(1)
    view = rng.integers(0, 255, (200, 200, 3), dtype=np.uint8)
    cams = {"rgb_static": view, "rgb_gripper": rng.integers(0, 255, (84, 84, 3), dtype=np.uint8)}
    layout = FrameLayout((200, 200), {k: v.shape[:2] for k, v in cams.items()}, ["go"], TASKS[:1])
    assert layout.view_scale == 2 and layout.view_box == (0, 0, 400, 400)
    frame = compose_frame(layout, view, cams, Caption(0, TASKS[:1], sentence="go"))
    assert np.array_equal(frame[:400, :400], upscale_nearest(view, 2))
    assert np.array_equal(frame[:400:2, :400:2], view)
    with pytest.raises(ValueError, match="view"):
        compose_frame(layout, view[:100], cams, Caption(0, TASKS[:1], sentence="go"))


def test_wrap_breaks_a_word_longer_than_the_line():
    lines = wrap_text("a " + "x" * 80 + " b", 100, font())
    assert "".join(lines).replace(" ", "") == "a" + "x" * 80 + "b"
    assert all(font().getlength(line) <= 100 for line in lines)


def test_recorder_writes_a_gif_of_the_composed_frames(tmp_path):
    import imageio.v3 as iio

    rng = np.random.default_rng(2)
    rec = VideoRecorder(tmp_path / "v.gif", fps=15, stride=1, max_steps=4)
    rec.begin_chain(0, TASKS[:2], [LONG, "open the drawer"])
    rec.begin_subtask(0, TASKS[0], LONG)
    for step in range(3):
        rec.frame(rng.integers(0, 255, (360, 480, 3), dtype=np.uint8), {"rgb_obs": _cameras(rng)}, step)
    rec.end_subtask(False, 4)
    rec.close()
    frames = iio.imread(tmp_path / "v.gif", index=None)
    assert frames.shape[1:3] == (rec.layout.height, rec.layout.width)
    assert frames.shape[0] == 3 + 1  # the held outcome frame is stored once
    assert not np.all(frames[-1][rec.layout.caption_top:] == BACKGROUND)


def test_render_view_changes_nothing_the_policy_sees():
    """Two identical play tables, the same actions; one renders its view after every step: the observations
    (both cameras, proprioception, scene) stay bit-identical."""
    from robobert.evaluate.envs import PlayTableEvalEnv, playtable_protocol
    from robobert.evaluate.sequences import first_chains

    chain = first_chains(1, 1000, playtable_protocol())[0]
    envs = [PlayTableEvalEnv("D", static_size=(48, 48), gripper_size=(32, 32), view_size=(120, 160))
            for _ in range(2)]
    try:
        obs = [env.reset_to(chain.initial_state, 0) for env in envs]
        rng = np.random.default_rng(0)
        for _ in range(6):
            action = np.concatenate([rng.uniform(-1, 1, 6), [1.0]]).astype(np.float32)
            view = envs[1].render()
            assert view.shape == (120, 160, 3) and view.dtype == np.uint8
            obs = [env.step(action)[0] for env in envs]
            for key in ("rgb_static", "rgb_gripper"):
                assert np.array_equal(obs[0]["rgb_obs"][key], obs[1]["rgb_obs"][key])
            assert np.array_equal(obs[0]["robot_obs"], obs[1]["robot_obs"])
            assert np.array_equal(obs[0]["scene_obs"], obs[1]["scene_obs"])
        assert obs[0]["rgb_obs"]["rgb_static"].shape == (48, 48, 3)
        assert not np.array_equal(envs[1].render(), np.zeros((120, 160, 3), np.uint8))
    finally:
        for env in envs:
            env.close()
