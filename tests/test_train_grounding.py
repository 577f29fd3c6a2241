"""The grounding objective in the training loop: beside the action loss, grounding-only steps, stores
with and without object labels."""

from __future__ import annotations

import csv

import pytest
import torch

from robobert.config import ConfigError
from robobert.data import convert
from robobert.data.calvin import CalvinSource
from robobert.policy import RoboBERTPolicy
from robobert.policy.configuration import GroundingConfig
from robobert.task_model import OBJECTS
from robobert.sim.recorder import CollectConfig, collect
from robobert.train import train
from robobert.train.testing import micro_run_config, micro_setup

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("ground")
    base = micro_setup(root / "micro", n_episodes=2, frames_per_episode=30)
    unlabelled = convert(root / "micro" / "calvin", root / "unlabelled", progress=False,
                         source=CalvinSource(root / "micro" / "calvin", labels=False))
    rec = collect(CollectConfig(out=str(root / "rec"), scenes=["A"], tasks=["turn_on_led", "open_drawer"],
                                episodes_per_task=1, static_size=(32, 32), gripper_size=(32, 32), max_steps=150),
                  progress=False)
    labelled = convert(rec, root / "store", progress=False)
    return base, labelled.path, unlabelled.path


def _config(setup, out, store=None, **train):
    base, labelled, _ = setup
    cfg = micro_run_config(base, out, recipe="stage1", steps=4, checkpoint_every=4, **train)
    policy = cfg.policy.replace(grounding=GroundingConfig(objects=OBJECTS))
    data = cfg.data.replace(path=str(store or labelled), use_proprio=False)
    return cfg.replace(policy=policy.replace(proprio_dim=0), data=data)


def _rows(run):
    with open(run / "stage1" / "metrics.csv") as f:
        return [r for r in csv.DictReader(f) if r.get("train/loss")]  # training rows (not validation)


def test_grounding_only_steps_leave_the_action_head_alone(setup, tmp_path):
    cfg = _config(setup, tmp_path / "run", grounding_weight=1.0, grounding_only_steps=2)
    torch.manual_seed(0)
    init = RoboBERTPolicy(cfg.policy)
    init.save_pretrained(tmp_path / "init")
    tc = cfg.stage1.train.replace(steps=2, ema=cfg.stage1.train.ema.replace(enabled=False))  # export raw weights
    cfg = cfg.replace(stage1=cfg.stage1.replace(init_from=str(tmp_path / "init"), train=tc))
    assert train(cfg, progress=False).completed
    after = RoboBERTPolicy.from_pretrained(tmp_path / "run" / "policy").state_dict()
    before = init.state_dict()
    assert all(torch.equal(after[k], before[k]) for k in before if k.startswith("head."))
    assert any(not torch.equal(after[k], before[k]) for k in before if k.startswith("grounding."))
    assert any(not torch.equal(after[k], before[k]) for k in before if k.startswith("vision."))
    rows = _rows(tmp_path / "run")
    assert len(rows) == 2 and all(r["train/grounding"] != "" and r.get("train/action", "") == "" for r in rows)


def test_beside_the_action_loss_both_are_logged(setup, tmp_path):
    cfg = _config(setup, tmp_path / "run", grounding_weight=0.5)
    assert train(cfg, progress=False).completed
    rows = _rows(tmp_path / "run")
    assert float(rows[-1]["train/grounding"]) > 0 and float(rows[-1]["train/action"]) > 0


def test_condition_and_proprio_dropout_reach_the_loss_and_are_validated(setup, tmp_path, monkeypatch):
    seen = []
    original = RoboBERTPolicy.loss

    def spy(self, batch, *a, **kw):
        if self.training:  # validation passes are not dropped
            seen.append((kw.get("condition_dropout", 0.0), kw.get("proprio_dropout", 0.0)))
        return original(self, batch, *a, **kw)

    monkeypatch.setattr(RoboBERTPolicy, "loss", spy)
    cfg = _config(setup, tmp_path / "run", condition_dropout=0.4, proprio_dropout=0.3)
    assert train(cfg, progress=False).completed
    assert seen and set(seen) == {(0.4, 0.3)}
    with pytest.raises(ConfigError, match="condition_dropout"):
        _config(setup, tmp_path / "run2", condition_dropout=1.0)
    with pytest.raises(ConfigError, match="proprio_dropout"):
        _config(setup, tmp_path / "run2", proprio_dropout=1.5)


def test_a_store_without_labels_trains_as_before(setup, tmp_path):
    _, _, unlabelled = setup
    cfg = _config(setup, tmp_path / "run", store=unlabelled, grounding_weight=1.0)
    assert train(cfg, progress=False).completed
    assert "train/grounding" not in _rows(tmp_path / "run")[-1]
    with pytest.raises(ConfigError, match="no labels"):
        train(_config(setup, tmp_path / "run2", store=unlabelled, grounding_weight=1.0, grounding_only_steps=2),
              progress=False)


def test_a_store_recorded_before_the_gripper_label_is_refused_with_what_to_do(setup, tmp_path):
    cfg = _config(setup, tmp_path / "run", grounding_weight=1.0)
    old = cfg.replace(policy=cfg.policy.replace(grounding=GroundingConfig(objects=OBJECTS[:-1])))
    with pytest.raises(ConfigError, match="the policy's grounding head") as err:
        train(old, progress=False)  # the head without the gripper: a store with it does not match either ...
    assert "record them again" not in str(err.value)  # ... and the hint is only for a store that lacks it
    from robobert.train.stage import check_grounding

    class Store:
        objects = OBJECTS[:-1]

    with pytest.raises(ConfigError, match="record them again"):
        check_grounding(cfg.stage1.train, RoboBERTPolicy(cfg.policy), Store())


def test_a_policy_started_from_init_from_keeps_its_saved_configuration_and_names_what_is_not_applied(
        setup, tmp_path, capsys):
    cfg = _config(setup, tmp_path / "run", grounding_weight=1.0)
    saved = cfg.policy.replace(grounding=cfg.policy.grounding.replace(condition="target"))
    RoboBERTPolicy(saved).save_pretrained(tmp_path / "init")
    cfg = cfg.replace(stage1=cfg.stage1.replace(init_from=str(tmp_path / "init")))  # run's policy: condition none
    assert train(cfg, progress=False).completed
    assert RoboBERTPolicy.from_pretrained(tmp_path / "run" / "policy").config.grounding.condition == "target"
    out = capsys.readouterr().out
    assert "grounding.condition='none' (kept 'target')" in out and "not applied" in out


def test_a_policy_started_from_init_from_trains_on_windows_cut_for_its_saved_cameras_and_timing(setup, tmp_path):
    cfg = _config(setup, tmp_path / "run", grounding_weight=0.5)
    p = cfg.policy
    assert len(p.cameras) == 2
    saved = p.replace(cameras=p.cameras[:1], horizon=p.horizon + 2)
    RoboBERTPolicy(saved).save_pretrained(tmp_path / "init")
    cfg = cfg.replace(stage1=cfg.stage1.replace(init_from=str(tmp_path / "init")))  # the run's: two cameras
    assert train(cfg, progress=False).completed
    out = RoboBERTPolicy.from_pretrained(tmp_path / "run" / "policy").config
    assert out.cameras == saved.cameras and out.horizon == saved.horizon
    assert float(_rows(tmp_path / "run")[-1]["train/action"]) > 0
