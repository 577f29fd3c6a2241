"""The two-stage recipe end to end on the micro policy and a synthetic store (real files, real loop)."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file

from robobert.data import build_datasets, standard_sentence
from robobert.policy import RoboBERTPolicy
from robobert.train import NonFiniteLossError, latest_checkpoint, load_run_config, train
from robobert.train.config import STAGE_FREEZING
from robobert.train.testing import micro_run_config, micro_setup

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    return micro_setup(tmp_path_factory.mktemp("train_data"))


def _weights(folder):
    return RoboBERTPolicy.from_pretrained(folder).state_dict()


def _fresh_policy_folder(cfg, folder, seed=123):
    torch.manual_seed(seed)
    policy = RoboBERTPolicy(cfg.policy)
    policy.save_pretrained(folder)
    return policy.state_dict()


def test_two_stage_run_freezes_stage1_unfreezes_stage2_and_chains_weights(setup, tmp_path, monkeypatch):
    cfg = micro_run_config(setup, tmp_path / "run", steps=4, checkpoint_every=2, vision="clip")
    init = _fresh_policy_folder(cfg, tmp_path / "init")
    cfg = cfg.replace(stage1=cfg.stage1.replace(init_from=str(tmp_path / "init")))

    loaded_from = []
    original = RoboBERTPolicy.from_pretrained.__func__

    def spy(cls, folder, device=None):
        policy = original(cls, folder, device)
        loaded_from.append((str(folder), {k: v.clone() for k, v in policy.state_dict().items()}))
        return policy

    monkeypatch.setattr(RoboBERTPolicy, "from_pretrained", classmethod(spy))
    result = train(cfg, progress=False)
    monkeypatch.undo()
    assert result.completed and [s.name for s in result.stages] == ["stage1", "stage2"]

    s1, s2 = _weights(tmp_path / "run" / "stage1" / "policy"), _weights(tmp_path / "run" / "stage2" / "policy")
    policy = RoboBERTPolicy(cfg.policy)
    policy.freeze(STAGE_FREEZING["stage1"])
    frozen1 = [n for n, p in policy.named_parameters() if not p.requires_grad]
    vision_frozen = [n for n in frozen1 if n.startswith("vision.")]
    trained1 = [n for n, p in policy.named_parameters() if p.requires_grad]
    assert vision_frozen and trained1
    # stage 1: frozen parameters bit-identical to the initial weights, the rest moved
    for n in frozen1:
        assert torch.equal(s1[n], init[n]), n
    assert all(not torch.equal(s1[n], init[n]) for n in trained1 if n.startswith(("head.", "fusion.")))
    # stage 2 started from exactly stage 1's exported (EMA) policy ...
    folder, start = loaded_from[-1]
    assert folder.endswith("stage1/policy")
    for n, v in s1.items():
        assert torch.equal(start[n], v), n
    # ... and moved the vision blocks stage 1 had frozen; the frozen text encoder stays as it was
    for n in ("vision.model.embeddings.patch_embedding.weight", "vision.model.encoder.layers.0.mlp.fc1.weight"):
        assert n in vision_frozen and not torch.equal(s2[n], s1[n]), n
    for n in frozen1:
        if n.startswith("text_encoder."):
            assert torch.equal(s2[n], init[n])
    assert _weights(tmp_path / "run" / "policy").keys() == s2.keys()
    assert all(torch.equal(v, s2[k]) for k, v in _weights(tmp_path / "run" / "policy").items())
    for stage in ("stage1", "stage2"):
        assert (tmp_path / "run" / stage / "loss_curve.png").is_file()
        assert (tmp_path / "run" / stage / "metrics.csv").read_text().count("\n") >= 5
    assert (tmp_path / "run" / "run_config.json").is_file()


def test_stages_read_their_language_pool(setup, tmp_path, monkeypatch):
    seen: list[list[str]] = []
    original = RoboBERTPolicy.encode_instructions

    def spy(self, sentences):
        if self.training:
            seen.append(list(sentences))
        return original(self, sentences)

    monkeypatch.setattr(RoboBERTPolicy, "encode_instructions", spy)
    cfg = micro_run_config(setup, tmp_path / "run", steps=3)
    train(cfg, progress=False)
    per_stage = len(seen) // 2
    stage1 = {s for batch in seen[:per_stage] for s in batch}
    stage2 = {s for batch in seen[per_stage:] for s in batch}
    train_ds, _ = build_datasets(cfg.data, cfg.policy, language="natural")
    standard = {standard_sentence(t) for t in train_ds.tasks}
    assert stage1 <= standard
    assert stage2 and not stage2 & standard and stage2 <= train_ds.pool.sentences()


def test_ema_differs_from_raw_and_is_what_is_exported(setup, tmp_path):
    cfg = micro_run_config(setup, tmp_path / "run", recipe="direct", steps=8, checkpoint_every=4)
    result = train(cfg, progress=False)
    stage = tmp_path / "run" / "direct"
    ckpt = latest_checkpoint(stage / "checkpoints")
    assert ckpt.name == "step_0000008"
    raw = load_file(str(ckpt / "state" / "model.safetensors"))
    ema = load_file(str(ckpt / "state" / "ema.safetensors"))
    exported = RoboBERTPolicy.from_pretrained(result.policy_dir).state_dict()
    moved = [k for k in raw if raw[k].is_floating_point() and not torch.equal(raw[k], ema[k])]
    assert moved, "the EMA weights equal the raw weights"
    for k, v in exported.items():
        if k.startswith("text_encoder."):      # frozen: reloaded from its reference, not stored in the state
            assert k not in ema and k not in raw
        else:
            assert torch.equal(v, ema[k]), k
    assert set(exported) - set(ema) and all(k.startswith("text_encoder.") for k in set(exported) - set(ema))
    import json
    assert json.loads((ckpt / "state" / "trainer.json").read_text())["ema_updates"] == 8   # one per step
    # action statistics of the training set went into the policy before training
    train_ds, _ = build_datasets(cfg.data, cfg.policy)
    stats = RoboBERTPolicy.from_pretrained(result.policy_dir).action_stats()
    assert torch.allclose(torch.as_tensor(stats["min"]), torch.as_tensor(train_ds.action_stats["min"]))
    assert "val/action_mse" in result.stages[0].metrics


def test_direct_recipe_trains_vision_from_the_start(setup, tmp_path):
    cfg = micro_run_config(setup, tmp_path / "run", recipe="direct", steps=3, vision="clip")
    init = _fresh_policy_folder(cfg, tmp_path / "init")
    cfg = cfg.replace(direct=cfg.direct.replace(init_from=str(tmp_path / "init")))
    train(cfg, progress=False)
    out = _weights(tmp_path / "run" / "direct" / "policy")
    policy = RoboBERTPolicy(cfg.policy)
    policy.freeze(STAGE_FREEZING["stage1"])
    stage1_frozen_vision = [n for n, p in policy.named_parameters() if not p.requires_grad and n.startswith("vision.")]
    assert "vision.model.embeddings.patch_embedding.weight" in stage1_frozen_vision
    for n in ("vision.model.embeddings.patch_embedding.weight", "vision.model.encoder.layers.0.mlp.fc1.weight"):
        assert not torch.equal(out[n], init[n]), n


def test_nan_loss_stops_with_step_and_keeps_last_good_checkpoint(setup, tmp_path, monkeypatch):
    cfg = micro_run_config(setup, tmp_path / "run", recipe="stage1", steps=8, checkpoint_every=2)
    original = RoboBERTPolicy.loss
    calls = {"n": 0}

    def poisoned(self, batch):
        loss, logs = original(self, batch)
        if self.training:
            calls["n"] += 1
            if calls["n"] == 5:
                return loss * float("nan"), logs
        return loss, logs

    monkeypatch.setattr(RoboBERTPolicy, "loss", poisoned)
    with pytest.raises(NonFiniteLossError, match=r"loss is nan at optimizer step 5.*step_0000004"):
        train(cfg, progress=False)
    ckpts = tmp_path / "run" / "stage1" / "checkpoints"
    assert latest_checkpoint(ckpts).name == "step_0000004"
    assert not (tmp_path / "run" / "stage1" / "DONE.json").exists()
    weights = load_file(str(ckpts / "step_0000004" / "state" / "model.safetensors"))
    assert all(torch.isfinite(v).all() for v in weights.values() if v.is_floating_point())
    monkeypatch.undo()
    result = train(cfg, resume=True, progress=False)          # the run continues from step 4
    assert result.completed and result.stages[0].resumed_from == 4


def test_stopped_run_resumes_to_exactly_the_uninterrupted_parameters(setup, tmp_path):
    common = dict(steps=9, checkpoint_every=4, grad_accum=2, batch_size=8)
    full = micro_run_config(setup, tmp_path / "full", recipe="stage1", **common)
    train(full, progress=False)
    part = micro_run_config(setup, tmp_path / "part", recipe="stage1", **common)
    first = train(part, stop_after=5, progress=False)
    assert not first.completed and first.stages[0].step == 5
    second = train(part, resume=True, progress=False)
    assert second.completed and second.stages[0].resumed_from == 5
    a = tmp_path / "full" / "stage1" / "checkpoints" / "step_0000009" / "state"
    b = tmp_path / "part" / "stage1" / "checkpoints" / "step_0000009" / "state"
    for name in ("model.safetensors", "ema.safetensors", "optimizer.safetensors"):
        ta, tb = load_file(str(a / name)), load_file(str(b / name))
        assert ta.keys() == tb.keys()
        for k in ta:
            assert torch.equal(ta[k], tb[k]), (name, k)
    ds, _ = build_datasets(full.data, full.policy)
    assert len(ds) // 8 < 9 * 2, "the test should cross an epoch boundary"


def test_a_run_saved_with_windows_in_its_data_config_still_resumes(setup, tmp_path):
    import json

    cfg = micro_run_config(setup, tmp_path / "run", recipe="stage1", steps=4, checkpoint_every=2)
    first = train(cfg, stop_after=2, progress=False)
    assert not first.completed
    p = cfg.policy  # the older versions saved the policy's windows in the data config too
    old = {"cameras": list(p.cameras), "n_obs_steps": p.n_obs_steps, "horizon": p.horizon}
    saved = tmp_path / "run" / "run_config.json"
    data = json.loads(saved.read_text())
    data["data"].update(old)
    saved.write_text(json.dumps(data))
    state = latest_checkpoint(tmp_path / "run" / "stage1" / "checkpoints") / "state" / "trainer.json"
    trainer = json.loads(state.read_text())
    trainer["extra"]["run_config"]["data"].update(old)
    state.write_text(json.dumps(trainer))
    second = train(load_run_config(tmp_path / "run"), resume=True, progress=False)
    assert second.completed and second.stages[0].resumed_from == 2


def test_bf16_autocast_run_trains_with_finite_loss(setup, tmp_path):
    cfg = micro_run_config(setup, tmp_path / "run", recipe="stage1", steps=2, precision="bf16")
    result = train(cfg, progress=False)
    from robobert.train.logging import read_metrics

    rows = [r for r in read_metrics(tmp_path / "run" / "stage1" / "metrics.csv") if "train/loss" in r]
    assert result.completed and len(rows) == 2 and all(torch.isfinite(torch.tensor(r["train/loss"])) for r in rows)


def test_policy_action_dim_must_match_the_data(setup, tmp_path):
    from robobert.config import ConfigError

    cfg = micro_run_config(setup, tmp_path / "run", recipe="stage1", steps=1)
    cfg = cfg.replace(policy=cfg.policy.replace(action_dim=4))
    with pytest.raises(ConfigError, match="actions have 7 dimensions"):
        train(cfg, progress=False)


def test_stage_length_in_epochs(setup, tmp_path):
    import json
    import math

    cfg = micro_run_config(setup, tmp_path / "run", recipe="stage1", epochs=0.2, batch_size=4)
    train(cfg, progress=False)
    n = len(build_datasets(cfg.data, cfg.policy)[0])
    done = json.loads((tmp_path / "run" / "stage1" / "DONE.json").read_text())
    assert done["steps"] == math.ceil(0.2 * (n // 4)) > 1


def test_proprioception_is_standardised_with_the_datas_statistics(setup, tmp_path):
    import numpy as np

    from robobert.data.store import Store

    cfg = micro_run_config(setup, tmp_path / "run", recipe="stage1", steps=1)
    cfg = cfg.replace(policy=cfg.policy.replace(proprio_dim=15), data=cfg.data.replace(use_proprio=True))
    train(cfg, progress=False)
    robot_obs = Store(setup.store).array("robot_obs").astype(np.float64)
    saved = RoboBERTPolicy.from_pretrained(tmp_path / "run" / "policy").action_stats()
    assert np.abs(robot_obs.mean(0)).max() > 0.01  # the default (zero mean, unit std) would not pass below
    np.testing.assert_allclose(saved["proprio_mean"], robot_obs.mean(0), rtol=1e-5, atol=1e-6)
    std = robot_obs.std(0)
    np.testing.assert_allclose(saved["proprio_std"], np.where(std < 1e-6, 1.0, std), rtol=1e-4, atol=1e-6)
