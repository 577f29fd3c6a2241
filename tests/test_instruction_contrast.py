"""The instruction contrast: its loss, the sentences it is computed on, and its place in the training loop."""

from __future__ import annotations

import csv
import math

import pytest
import torch

from robobert.config import ConfigError
from robobert.data.language import InstructionContrastSampler, LanguagePool
from robobert.policy import RoboBERTPolicy
from robobert.policy.instruction_contrast import supervised_contrast
from robobert.policy.testing import make_tiny_bert, micro_config
from robobert.train import train
from robobert.train.testing import micro_run_config, micro_setup

torch.set_num_threads(1)

DIRECTIONS = [("push_pink_block_left", "push the pink block to the left"),
              ("push_pink_block_left", "slide the pink block leftwards"),
              ("push_pink_block_right", "push the pink block to the right"),
              ("push_pink_block_right", "slide the pink block rightwards"),
              ("push_red_block_left", "push the red block to the left"),
              ("push_red_block_right", "push the red block to the right")]


def test_the_loss_is_log_n_for_collapsed_sentences_and_falls_as_tasks_part():
    labels = torch.arange(4)
    same = torch.ones(4, 8)
    assert float(supervised_contrast(same, labels, 0.1)) == pytest.approx(math.log(4), rel=1e-5)
    apart = torch.eye(4, 8)
    assert float(supervised_contrast(apart, labels, 0.1)) < 1e-3
    # the phrasings of one task count as positives: grouping them together lowers the loss
    pairs = torch.tensor([0, 0, 1, 1])
    grouped = torch.tensor([[1.0, 0], [1.0, 0], [0, 1.0], [0, 1.0]])
    mixed = torch.tensor([[1.0, 0], [0, 1.0], [1.0, 0], [0, 1.0]])
    assert supervised_contrast(grouped, pairs, 0.1) < supervised_contrast(mixed, pairs, 0.1)
    assert float(supervised_contrast(torch.randn(3, 5), torch.zeros(3, dtype=torch.int64), 0.1)) == pytest.approx(0)


def test_the_loss_refuses_bad_shapes_and_temperatures():
    with pytest.raises(ValueError, match="labels"):
        supervised_contrast(torch.randn(3, 4), torch.arange(2), 0.1)
    with pytest.raises(ValueError, match="at least two"):
        supervised_contrast(torch.randn(1, 4), torch.arange(1), 0.1)
    with pytest.raises(ValueError, match="temperature"):
        supervised_contrast(torch.randn(3, 4), torch.arange(3), 0.0)


def test_the_sampler_gives_every_pair_or_a_repeatable_draw():
    pool = LanguagePool(DIRECTIONS, mode="natural+standard")
    everything = InstructionContrastSampler(pool, 128)
    sentences, labels = everything(0)
    assert len(sentences) == len(pool.sentences()) == 10  # 6 natural + the 4 tasks' standard sentences
    assert everything(5)[0] == sentences
    assert sorted(sentences) == sorted(pool.sentences())
    for s, i in zip(sentences, labels.tolist()):
        assert s in pool[pool.tasks[i]]
    some = InstructionContrastSampler(pool, 4, seed=3)
    a, la = some(7, 0, 0)
    assert len(a) == 4 and len(set(a)) == 4
    assert some(7, 0, 0)[0] == a and torch.equal(some(7, 0, 0)[1], la)
    assert any(some(s, 0, 0)[0] != a for s in range(8, 14))  # other steps draw others
    with pytest.raises(ValueError, match="two tasks"):
        InstructionContrastSampler(LanguagePool(DIRECTIONS[:2]), 8)
    with pytest.raises(ValueError, match="at least 2"):
        InstructionContrastSampler(pool, 1)


def test_it_parts_two_instructions_that_differ_in_their_direction_word(tmp_path):
    """The paper-free lever this exists for: the connector's outputs of "... to the left" and "... to the right"
    move apart when the contrast trains it, while the frozen BERT stays as it was."""
    torch.manual_seed(0)
    policy = RoboBERTPolicy(micro_config(text_encoder_path=make_tiny_bert(tmp_path / "bert")))
    pool = LanguagePool(DIRECTIONS, mode="natural")
    sentences, labels = InstructionContrastSampler(pool, 64)(0)
    left, right = "push the pink block to the left", "push the pink block to the right"

    def cosine() -> float:
        with torch.no_grad():
            q = [policy.connector(*policy.encode_instructions([s]))[0].flatten() for s in (left, right)]
            return float(torch.nn.functional.cosine_similarity(q[0], q[1], dim=0))

    bert = {k: v.clone() for k, v in policy.text_encoder.state_dict().items()}
    params = [p for p in policy.connector.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=3e-3)
    before, first = cosine(), None
    for _ in range(60):
        loss = policy.instruction_contrast_loss(sentences, labels, temperature=0.1)
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.5 * first
    assert cosine() < before - 0.2
    assert all(torch.equal(v, bert[k]) for k, v in policy.text_encoder.state_dict().items())


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    return micro_setup(tmp_path_factory.mktemp("contrast"), n_episodes=3, frames_per_episode=30)


def _rows(run):
    with open(run / "stage1" / "metrics.csv") as f:
        return [r for r in csv.DictReader(f) if r.get("train/loss")]


def test_the_training_loop_adds_it_logs_it_and_validates_it(setup, tmp_path, monkeypatch):
    seen = []
    original = RoboBERTPolicy.instruction_contrast_loss

    def spy(self, sentences, labels, temperature=0.1):
        seen.append((len(sentences), temperature))
        return original(self, sentences, labels, temperature)

    monkeypatch.setattr(RoboBERTPolicy, "instruction_contrast_loss", spy)
    cfg = micro_run_config(setup, tmp_path / "run", recipe="stage1", steps=3, checkpoint_every=3,
                           instruction_contrast=0.5, instruction_contrast_temperature=0.2)
    assert train(cfg, progress=False).completed
    rows = _rows(tmp_path / "run")
    assert len(rows) == 3 and all(float(r["train/instruction"]) >= 0 for r in rows)
    assert len(seen) == 3 and {t for _, t in seen} == {0.2} and all(n >= 2 for n, _ in seen)
    off = micro_run_config(setup, tmp_path / "off", recipe="stage1", steps=2, checkpoint_every=2)
    seen.clear()
    assert train(off, progress=False).completed
    assert not seen and "train/instruction" not in _rows(tmp_path / "off")[-1]
    for bad in ({"instruction_contrast": -1.0}, {"instruction_contrast_sentences": 1},
                {"instruction_contrast_temperature": 0.0}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            micro_run_config(setup, tmp_path / "bad", **bad)
