"""One concept, one name: renamed config fields and flags, and the old names still read."""

from __future__ import annotations

import json

import pytest

from robobert.cli import build_parser
from robobert.config import ConfigError
from robobert.evaluate.runner import EvalConfig
from robobert.quickstart import QuickstartConfig
from robobert.sim.recorder import CollectConfig


def test_old_saved_keys_map_to_the_new_names(tmp_path):
    old = {**EvalConfig(policy="noop").to_dict(), "video": 3}
    del old["video_chains"]
    (tmp_path / "eval_config.json").write_text(json.dumps(old))
    assert EvalConfig.load(tmp_path / "eval_config.json").video_chains == 3
    q = QuickstartConfig().to_dict()
    q["chain"] = q.pop("follow_up_tasks") + 2
    assert QuickstartConfig.from_dict(q).follow_up_tasks == 3
    c = CollectConfig().to_dict()
    c["chain"] = c.pop("follow_up_tasks") + 1
    assert CollectConfig.from_dict(c).follow_up_tasks == 1
    # a value under the new name wins; other unknown keys are still refused
    assert EvalConfig.from_dict({"policy": "noop", "video": 1, "video_chains": 2}).video_chains == 2
    with pytest.raises(ConfigError, match="unknown field"):
        EvalConfig.from_dict({"policy": "noop", "videos": 1})


def test_old_flags_still_work():
    parser = build_parser()
    for argv in (["quickstart", "--chain", "2"], ["quickstart", "--follow-up-tasks", "2"]):
        assert parser.parse_args(argv).follow_up_tasks == 2
    for argv in (["collect", "out", "--chain", "2"], ["collect", "out", "--follow-up-tasks", "2"]):
        assert parser.parse_args(argv).follow_up_tasks == 2
    for argv in (["eval", "ckpt", "--video", "3"], ["eval", "ckpt", "--video-chains", "3"]):
        assert parser.parse_args(argv).video_chains == 3
    assert not hasattr(parser.parse_args(["quickstart"]), "chain")
