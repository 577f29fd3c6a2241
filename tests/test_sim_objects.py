"""Object labels of the play table: world points from the state and layout, pixels from the camera matrices."""

import numpy as np
import pytest

from robobert.sim import assets
from robobert.data.labels import project
from robobert.sim.cameras import (euler_to_matrix, gripper_projection, gripper_view, gripper_view_from_tcp,
                                  static_projection, static_view)
from robobert.sim.env import PlayTableEnv
from robobert.sim.objects import frame_labels, object_points
from robobert.task_model import OBJECTS, task_object
from robobert.sim.scenes import get_scene, random_layout
from robobert.sim.tasks import TASKS

SIZES = {"rgb_static": (96, 96), "rgb_gripper": (84, 84)}


@pytest.fixture(scope="module")
def env():
    e = PlayTableEnv("B", seed=3, static_size=SIZES["rgb_static"], gripper_size=SIZES["rgb_gripper"])
    yield e
    e.close()


def _layouts():
    base = get_scene("B")
    return {"jittered": random_layout(base, np.random.default_rng(5), jitter=0.1),
            "swapped": random_layout(base, np.random.default_rng(5), jitter=0.03, swap=1.0)}


def _marker_centroid(env, point, camera):
    """Render ``camera`` with and without a small magenta sphere at ``point``: centroid of the changed pixels
    in continuous pixel coordinates."""
    p, c = env.p, env.client

    def shot():
        if camera == "rgb_static":
            return env.cameras.static()[0].astype(int)
        return env.cameras.gripper(*env.arm.hand_pose())[0].astype(int)

    before = shot()
    vis = p.createVisualShape(p.GEOM_SPHERE, radius=0.012, rgbaColor=(1, 0, 1, 1), physicsClientId=c)
    body = p.createMultiBody(baseMass=0, baseVisualShapeIndex=vis, basePosition=list(point), physicsClientId=c)
    try:
        after = shot()
    finally:
        p.removeBody(body, physicsClientId=c)
    changed = np.abs(after - before).sum(-1) > 30
    assert changed.sum() >= 2, "the marker is not visible"
    ys, xs = np.nonzero(changed)
    return np.array([xs.mean() + 0.5, ys.mean() + 0.5])


@pytest.mark.parametrize("layout", ["jittered", "swapped"])
def test_labels_land_on_a_rendered_marker_in_both_cameras(env, layout):
    env.set_layout(_layouts()[layout])
    env.reset()
    obs = env.get_obs()
    pos, rot = env.arm.hand_pose()
    points = {"rgb_static": [np.array([0.25, 0.45, 0.05]), np.array([-0.3, 0.3, 0.02])],
              "rgb_gripper": [pos + 0.30 * rot[:, 2] + 0.03 * rot[:, 1], pos + 0.35 * rot[:, 2] - 0.05 * rot[:, 1]]}
    for cam, pts in points.items():
        if cam == "rgb_static":
            view, proj = static_view(), static_projection(SIZES[cam])
        else:  # the wrist camera's pose as the labels recover it: from robot_obs alone
            ro = obs["robot_obs"].astype(np.float64)
            view, proj = gripper_view_from_tcp(ro[:3], ro[3:6]), gripper_projection(SIZES[cam])
        for pt in pts:
            label = project(pt, view, proj, SIZES[cam])
            assert label[2] == 1.0
            centroid = _marker_centroid(env, pt, cam)
            assert np.abs(label[:2] - centroid).max() < 1.5, (cam, label, centroid)


def test_wrist_camera_pose_follows_from_robot_obs(env):
    env.reset()
    for _ in range(5):
        env.step(np.array([0.6, -0.4, -0.5, 0.3, -0.2, 0.5, 1.0]))
    ro = env.get_obs()["robot_obs"].astype(np.float64)
    assert np.allclose(gripper_view_from_tcp(ro[:3], ro[3:6]), gripper_view(*env.arm.hand_pose()), atol=2e-4)
    quat = env.p.getQuaternionFromEuler(ro[3:6].tolist())
    assert np.allclose(euler_to_matrix(ro[3:6]), np.array(env.p.getMatrixFromQuaternion(quat)).reshape(3, 3),
                       atol=1e-6)


@pytest.mark.parametrize("layout", ["jittered", "swapped"])
def test_object_points_follow_the_layout_and_the_joints(env, layout):
    spec = _layouts()[layout]
    env.set_layout(spec)
    env.reset()
    p, c, h = env.p, env.client, env.handles
    # move every joint away from zero, then read where the parts really are
    for uid, q in ((h.shelf, 0.11), (h.drawer, 0.13), (h.switch, 0.05), (h.button, -0.006)):
        p.resetJointState(uid, 0, q, physicsClientId=c)
    pts = object_points(spec, env.scene_obs())
    link = {name: np.array(p.getLinkState(uid, 0, physicsClientId=c)[4]) for name, uid in
            (("button", h.button), ("switch", h.switch), ("slider", h.shelf), ("drawer", h.drawer),
             ("bulb", h.lightbulb))}
    want = {
        "button": link["button"] + [0, 0, assets.BUTTON_CAP[2]],
        "switch": link["switch"] + [0, 0, assets.SWITCH_KNOB[2] / 2],
        "slider_handle": link["slider"] + [0, 0, assets.DOOR_HEIGHT + assets.KNOB_SIZE[2] / 2],
        "drawer_handle": link["drawer"] + [0, -assets.TRAY_HALF - assets.HANDLE_GAP, assets.HANDLE_Z],
        "lightbulb": link["bulb"],
        "led": np.array(p.getBasePositionAndOrientation(h.led, physicsClientId=c)[0]) + [0, 0, 0.005],
    }
    for name in ("red_block", "blue_block", "pink_block"):
        want[name] = np.array(p.getBasePositionAndOrientation(h.blocks[name], physicsClientId=c)[0])
    for name, w in want.items():
        assert np.allclose(pts[OBJECTS.index(name)], w, atol=2e-3), (layout, name, pts[OBJECTS.index(name)], w)
    assert np.allclose(pts[OBJECTS.index("button"), :2], spec.button_xy)


def test_the_button_label_lands_on_the_red_cap_after_a_swap(env):
    spec = _layouts()["swapped"]
    env.set_layout(spec)
    env.reset()
    obs = env.get_obs()
    labels = frame_labels(spec, obs["scene_obs"], obs["robot_obs"], SIZES)
    x, y, seen = labels["rgb_static"][OBJECTS.index("button")]
    assert seen == 1.0
    r, g, b = obs["rgb_obs"]["rgb_static"][int(y), int(x)].astype(int)
    assert r > 2 * g and r > 2 * b  # the cap is red
    x, y, _ = labels["rgb_static"][OBJECTS.index("switch")]
    assert obs["rgb_obs"]["rgb_static"][int(y), int(x)].max() < 90  # the knob is near black


def test_the_gripper_label_sits_on_the_arm_in_the_static_camera(env):
    """The gripper's row is its TCP (robot_obs[:3]) projected: within 2 px of the arm's own pixels (the id
    mask), wherever the arm goes; in the wrist camera it stays at one pixel (the camera rides on the hand)."""
    env.set_layout(get_scene("B"))
    env.reset()
    k = OBJECTS.index("gripper")
    wrist = []
    for action in ([0.8, 0.3, -0.6, 0, 0, 0, 1], [-0.9, 0.6, -0.2, 0, 0, 0.4, 1], [0.2, -0.9, 0.4, 0, 0, -0.6, -1]):
        for _ in range(6):
            env.step(np.array(action, np.float32))
        obs = env.get_obs()
        labels = frame_labels(env.spec, obs["scene_obs"], obs["robot_obs"], SIZES)
        assert np.allclose(project(obs["robot_obs"][:3], static_view(), static_projection(SIZES["rgb_static"]),
                                   SIZES["rgb_static"]), labels["rgb_static"][k])
        x, y, seen = labels["rgb_static"][k]
        assert seen == 1.0
        ids = env.cameras.with_masks(*env.arm.hand_pose())["rgb_static"][1]
        near = ids[max(int(y) - 2, 0):int(y) + 3, max(int(x) - 2, 0):int(x) + 3]
        assert (near == env.handles.robot).any(), (x, y)
        wrist.append(labels["rgb_gripper"][k])
    assert np.allclose(wrist, wrist[0], atol=1e-3) and wrist[0][2] == 1.0


def test_in_view_flag_and_task_objects():
    size = (96, 96)
    behind = project(np.array([0.0, 2.0, 1.0]), static_view(), static_projection(size), size)
    assert behind[2] == 0.0
    aside = project(np.array([3.0, 0.4, 0.0]), static_view(), static_projection(size), size)
    assert aside[2] == 0.0 and aside[0] < 0  # the camera faces the robot: +x is the image's left
    assert OBJECTS[task_object("turn_on_led")] == "button"
    assert OBJECTS[task_object("turn_off_lightbulb")] == "switch"
    assert OBJECTS[task_object("lift_pink_block_drawer")] == "pink_block"
    assert OBJECTS[task_object("open_drawer")] == "drawer_handle"
    assert OBJECTS[task_object("move_slider_left")] == "slider_handle"
    assert [t for t in TASKS if task_object(t) < 0] == ["place_in_slider", "place_in_drawer", "stack_block",
                                                          "unstack_block"]
