"""A real-robot workflow end to end: a LeRobot v3 dataset -> convert -> train (unchanged) -> serve."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("av")

from robobert.client import PolicyClient  # noqa: E402
from robobert.data import convert, open_source  # noqa: E402
from robobert.data.robot_sources import RobotSourceOptions  # noqa: E402
from robobert.serve import BackgroundServer, ServeConfig  # noqa: E402
from test_robot_data_sources import TASKS, make_lerobot_v3  # noqa: E402

torch.set_num_threads(1)


def test_lerobot_demonstrations_train_and_serve(tmp_path):
    from robobert.policy import RoboBERTPolicy
    from robobert.policy.testing import make_tiny_bert, make_tiny_clip
    from robobert.train import train
    from robobert.train.testing import MicroSetup, micro_run_config

    src = make_lerobot_v3(tmp_path / "lerobot", lengths=(12, 14, 10, 12))
    opts = RobotSourceOptions(cameras={"observation.images.top": "rgb_static", "observation.images.wrist": "rgb_gripper"},
                              proprio_key="")
    convert(src, tmp_path / "store", source=open_source(src, "lerobot", options=opts), progress=False)
    setup = MicroSetup(store=tmp_path / "store", bert=make_tiny_bert(tmp_path / "bert"), clip=make_tiny_clip(tmp_path / "clip"))
    cfg = micro_run_config(setup, tmp_path / "run", recipe="direct", steps=3, checkpoint_every=3)
    result = train(cfg, progress=False)
    policy = RoboBERTPolicy.from_pretrained(result.policy_dir)
    assert policy.config.cameras == ("rgb_static", "rgb_gripper")
    with BackgroundServer(policy, ServeConfig(port=0)) as srv, PolicyClient(srv.url, instruction=TASKS[1]) as c:
        frame = {"rgb_static": np.full((32, 48, 3), 80, np.uint8), "rgb_gripper": np.full((16, 16, 3), 160, np.uint8)}
        chunk = c.infer(frame, timestamps=0.0)
    assert chunk.actions.shape == (policy.config.n_action_steps, 7) and np.isfinite(chunk.actions).all()
